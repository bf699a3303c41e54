"""`--executor ray` on a tiny dataset gives the same output as the local run."""

from __future__ import annotations

import pytest

from ervla.annotate.runner import annotate_dataset


def test_ray_executor_matches_the_local_run(synthetic_dataset, tmp_path):
    pytest.importorskip("ray")
    local = annotate_dataset(synthetic_dataset, out=tmp_path / "local", workers=1, progress=False)
    s = annotate_dataset(synthetic_dataset, out=tmp_path / "ray", executor="ray", workers=2, progress=False)
    assert s.complete and s.annotated == local.annotated == 4
    for p in sorted((tmp_path / "local" / "episodes").glob("*.json")):
        assert (tmp_path / "ray" / "episodes" / p.name).read_bytes() == p.read_bytes()


def _on(plan_device: str | None = None, detector_device: str | None = None):
    from dataclasses import replace

    from ervla.annotate.config import (
        AnnotateConfig,
        DetectorConfig,
        GroundConfig,
        PlanConfig,
        TransformersConfig,
    )

    cfg = AnnotateConfig()
    if plan_device is not None:
        tf = TransformersConfig(device=plan_device)
        cfg = replace(cfg, plan=PlanConfig(backend="transformers", transformers=tf))
    if detector_device is not None:
        det = DetectorConfig(device=detector_device)
        cfg = replace(cfg, ground=GroundConfig(backend="detector", detector=det))
    return cfg


def test_ray_tasks_request_a_gpu_exactly_when_a_model_runs_on_cuda():
    """Ray hides the GPUs from a task that requests none: a planner or detector on CUDA must request one,
    and a device index other than 0 (the task's own GPU) is refused by its field."""
    from ervla.annotate.executors import ray_gpus_per_task

    assert ray_gpus_per_task(_on()) == 0.0  # rule planner, simulator boxes
    assert ray_gpus_per_task(_on(plan_device="cpu", detector_device="cpu")) == 0.0
    assert ray_gpus_per_task(_on(plan_device="cuda")) == 1.0
    assert ray_gpus_per_task(_on(detector_device="cuda:0")) == 1.0
    with pytest.raises(
        ValueError, match=r"plan\.transformers\.device='cuda:1'.*use plan\.transformers\.device=cuda"
    ):
        ray_gpus_per_task(_on(plan_device="cuda:1"))


def test_a_gpu_task_on_a_cluster_without_gpus_is_refused_not_left_waiting(synthetic_dataset, tmp_path):
    """A task that requests a GPU on a GPU-less Ray cluster would stay pending forever: refused, naming the
    fields to change, before any episode is annotated."""
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    with pytest.raises(ValueError, match=r"0 GPU\(s\).*plan\.transformers\.device"):
        annotate_dataset(synthetic_dataset, _on(plan_device="cuda"), out=out, executor="ray", workers=1,
                         progress=False)  # fmt: skip
    assert not any(out.glob("episodes/*.json"))
