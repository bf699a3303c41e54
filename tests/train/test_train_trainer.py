"""Trainer: exact resume, the non-finite guard, checkpoints that load as policies, logs and keep-last-k."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ervla.train.checkpoint import list_checkpoints
from ervla.train.config import CheckpointConfig, ValConfig
from ervla.train.trainer import Trainer

LOSS_KEYS = ("loss", "vlm", "flow", "choice", "score", "grad_norm", "lr")


def _curve(history):
    return [tuple(r[k] for k in LOSS_KEYS) for r in history]


def test_resume_gives_the_bitwise_same_loss_curve(train_config, tmp_path):
    N, k = 6, 3
    full = Trainer(
        train_config(
            steps=N,
            checkpoint=CheckpointConfig(every=100, keep_last=2),
            val=ValConfig(every=0),
            output_dir=str(tmp_path / "full"),
        )
    ).fit()
    part_cfg = train_config(
        steps=N,
        checkpoint=CheckpointConfig(every=k, keep_last=2),
        val=ValConfig(every=0),
        output_dir=str(tmp_path / "part"),
    )

    def stop_at_k(step, m, batch):  # the interrupted run dies right after checkpoint k
        if step == k:
            raise KeyboardInterrupt
        return batch

    with pytest.raises(KeyboardInterrupt):
        Trainer(part_cfg, batch_hook=stop_at_k).fit()
    first = json.loads((tmp_path / "part/checkpoints/step-00000003/train_state/trainer.json").read_text())
    resumed = Trainer(part_cfg, resume="latest").fit()
    assert [r["step"] for r in resumed] == list(range(k + 1, N + 1))
    assert first["step"] == k
    assert _curve(full[k:]) == _curve(resumed)  # bitwise: exact float equality of every logged value
    assert len({r["loss"] for r in full}) > 1  # it did train


def test_nonfinite_batch_is_skipped_and_weights_survive(train_config, tmp_path, caplog):
    def poison(step, m, batch):
        if step == 1:
            batch["state"] = batch["state"].clone()
            batch["state"][0, 0] = float("nan")
        return batch

    cfg = train_config(steps=2, val=ValConfig(every=0), checkpoint=CheckpointConfig(every=100))
    clean = Trainer(
        train_config(
            steps=1,
            val=ValConfig(every=0),
            checkpoint=CheckpointConfig(every=100),
            output_dir=str(tmp_path / "clean"),
        )
    )
    clean.fit()
    poisoned = Trainer(cfg, batch_hook=poison)
    with caplog.at_level("ERROR"):
        hist = poisoned.fit()
    assert hist[1]["skipped"] and not hist[0]["skipped"] and poisoned.skipped == [1]
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "step 1: non-finite" in msg and "global slots [2, 3]" in msg and "synthetic[row" in msg
    a, b = clean.unwrapped.state_dict(), poisoned.unwrapped.state_dict()
    assert all(torch.isfinite(v).all() for v in b.values() if v.is_floating_point())
    assert all(torch.equal(a[n], b[n]) for n in a)  # the poisoned step changed nothing
    for pa, pb in zip(clean.optimizer.state.values(), poisoned.optimizer.state.values(), strict=True):
        assert torch.equal(pa["exp_avg"], pb["exp_avg"])

    with pytest.raises(FloatingPointError, match="step 1: non-finite"):
        Trainer(
            train_config(
                steps=2, nonfinite="raise", val=ValConfig(every=0), output_dir=str(tmp_path / "raise")
            ),
            batch_hook=poison,
        ).fit()


def test_checkpoint_is_a_policy_with_identical_actions(train_config, tmp_path):
    from ervla.policy import ErvlaPolicy, PolicyConfig

    trainer = Trainer(
        train_config(
            steps=2, val=ValConfig(every=2, batches=1), checkpoint=CheckpointConfig(every=1, keep_last=1)
        )
    )
    trainer.fit()
    ckpts = list_checkpoints(trainer.out)
    assert [p.name for p in ckpts] == ["step-00000002"]  # keep_last=1 pruned step 1
    lines = [json.loads(x) for x in (trainer.out / "metrics.jsonl").read_text().splitlines()]
    val = [x for x in lines if "val/action_mae" in x]
    assert val and all(np.isfinite(val[0][k]) for k in ("val/action_mae", "val/choice_mae", "val/score_err"))
    assert 0.0 <= val[0]["val/cot_token_acc"] <= 1.0  # the corpus has CoT frames: accuracy is defined
    cfg = json.loads((ckpts[0] / "train_config.json").read_text())
    assert cfg["steps"] == 2 and cfg["model"]["choice"] is True

    rng = np.random.default_rng(0)
    obs = {
        "images": {v: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for v in ("front", "side")},
        "instruction": "put the red block next to the green bowl",
        "state": rng.normal(size=3 + 6 + 1),  # [pos, rot6d, gripper]: the corpus default
    }
    loaded = ErvlaPolicy.load(ckpts[0], cfg=PolicyConfig(seed=5))
    live = ErvlaPolicy(trainer.unwrapped, trainer.processor, trainer.data.stats, cfg=PolicyConfig(seed=5))
    np.testing.assert_array_equal(loaded.infer(obs)["actions"], live.infer(obs)["actions"])


def test_cpu_training_leaves_a_core_per_loader_worker_and_restores_the_threads(
    train_config, tmp_path, monkeypatch
):
    """Threads beyond cores - workers contend with the loader processes (1 thread + 1 worker 0.43 s/step
    against 2 + 1 at 0.51 on 2 cores): fit() lowers them for the run, and only for the run."""
    from dataclasses import replace

    from ervla.train.loader import cpu_threads_beside_loader

    before = torch.get_num_threads()
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    seen = []
    try:
        torch.set_num_threads(4)
        cfg = train_config(
            steps=2, checkpoint=CheckpointConfig(every=100, keep_last=1), val=ValConfig(every=0)
        )
        cfg = replace(cfg, data=replace(cfg.data, num_workers=1))

        def record(step, m, batch):
            seen.append(torch.get_num_threads())
            return batch

        Trainer(cfg, batch_hook=record).fit()
        assert seen == [3, 3]  # 4 cores, one for the worker
        assert torch.get_num_threads() == 4  # evaluation after training has every core again
        cpu = torch.device("cpu")
        with cpu_threads_beside_loader(cpu, 0, 1):  # no workers: nothing to leave room for
            assert torch.get_num_threads() == 4
        with cpu_threads_beside_loader(cpu, 1, 2):  # multi-process: the launcher's business
            assert torch.get_num_threads() == 4
        torch.set_num_threads(2)
        with cpu_threads_beside_loader(cpu, 1, 1):  # never raised above the caller's setting
            assert torch.get_num_threads() == 2
        with cpu_threads_beside_loader(cpu, 9, 1):  # more workers than cores: still one thread
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
