"""`ervla eval --checkpoint C --workers N` (the tabletop over Ray): the driver loads no weights. It keys
the records, picks the cameras and writes the protocol record from the checkpoint's small files
(`ervla.eval.distributed.CheckpointView`); only the workers load the policy, and the report equals a
one-process run's."""

from __future__ import annotations

import json

import pytest

QUICK = ["--tasks", "clearing/basic/empty_can", "--episodes", "2", "--max-steps", "4", "--image-size", "24",
         "24", "--references", "", "--no-progress"]  # fmt: skip


@pytest.fixture
def guarded_weights(monkeypatch):
    """ERVLA.from_pretrained (where a checkpoint's weights are read) raises while `state["driver"]`, and
    counts the loads otherwise."""
    from ervla.model.ervla.model import ERVLA

    real = ERVLA.from_pretrained.__func__
    state = {"driver": True, "loads": 0}

    def from_pretrained(cls, path, torch_dtype=None):
        if state["driver"]:
            raise AssertionError(f"the --workers driver loaded the weights of {path}")
        state["loads"] += 1
        return real(cls, path, torch_dtype)

    monkeypatch.setattr(ERVLA, "from_pretrained", classmethod(from_pretrained))
    return state


def test_the_workers_driver_loads_no_weights_and_reports_as_one_process(
    tiny_policy_dir, tmp_path, monkeypatch, guarded_weights
):
    """--workers 2: the driver hands the workers a policy source and the key, and loads nothing itself (the
    old driver loaded the policy for its cost probe and report); the report (records, protocol record,
    policy settings, cameras) equals the one a --workers 1 run of the same command writes. The Ray
    executor is replaced by one in-process worker (the same two runs over a local Ray, 2 workers: 38 s on
    this shared machine, the reports equal and the driver guarded the same way; checked by hand)."""
    import ervla.eval.distributed as dist
    from ervla.cli import main

    real = dist.evaluate_distributed
    seen = {}

    def one_worker(source, cfg, record_dir, workers, executor, address, policy_key=None):
        seen.update(workers=workers, executor=executor, key=policy_key, cameras=cfg.cameras)
        guarded_weights["driver"] = False  # what runs from here is the workers' part
        try:
            return real(source, cfg, record_dir, 1, "local", None, policy_key=policy_key)
        finally:
            guarded_weights["driver"] = True

    monkeypatch.setattr(dist, "evaluate_distributed", one_worker)
    flags = ["--checkpoint", str(tiny_policy_dir), *QUICK, "--noise-scale", "0.5"]
    assert main(["eval", *flags, "--workers", "2", "--out", str(tmp_path / "ray")]) == 0
    assert guarded_weights["loads"] == 1  # once, in the worker
    assert (seen["workers"], seen["executor"]) == (2, "ray") and seen["cameras"] == ("front",)
    guarded_weights["driver"] = False
    assert main(["eval", *flags, "--out", str(tmp_path / "one")]) == 0
    ray, one = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("ray", "one"))
    assert seen["key"]["fingerprint"] == one["protocol"]["fingerprint"]
    for k in ("records", "summary", "protocol", "policy", "config"):
        assert ray[k] == one[k], k
    assert one["protocol"]["noise_scale"] == 0.5 and len(one["protocol"]["fingerprint"]) == 64


def test_a_checkpoint_view_reads_what_the_loaded_policy_reports(tiny_policy_dir):
    """CheckpointView, from the folder's files, gives the loaded policy's views, settings, key and protocol
    record, with the flags over the saved config."""
    from ervla.eval.args import EvalArgs, load_policy, policy_config, policy_settings
    from ervla.eval.config import EvalConfig
    from ervla.eval.distributed import CheckpointView
    from ervla.eval.protocol import tabletop_protocol
    from ervla.eval.records import checkpoint_identity, policy_identity
    from ervla.eval.runner import policy_views

    cfg = EvalConfig(tasks="clearing/basic/empty_can", episodes=2, progress=False)
    flagged = EvalArgs(checkpoint=tiny_policy_dir, noise_scale=0.5, head="choice", snap_binary=True)
    for args in (EvalArgs(checkpoint=tiny_policy_dir), flagged):
        view = CheckpointView.read(tiny_policy_dir, policy_config(args), args.embodiment)
        loaded = load_policy(args)
        assert policy_views(view) == policy_views(loaded) == ("front",)
        assert policy_settings(view) == policy_settings(loaded)
        assert tabletop_protocol(cfg, view) == tabletop_protocol(cfg, loaded)
        assert (view.fingerprint, view.embodiment) == (loaded.fingerprint, loaded.embodiment)
        assert checkpoint_identity(view.source, view.cfg, args.embodiment) == policy_identity(loaded)
