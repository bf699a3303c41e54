"""Exact resume of sharded runs on 2 CPU ranks: DeepSpeed ZeRO-2 (engine checkpoint: fp32 master partitions +
Adam moments) and FSDP2 (torch.distributed.checkpoint of the sharded optimizer). N steps in one run ==
k steps, a checkpoint, and a fresh 2-rank job resumed from it to N: the losses bitwise, and every rank's
optimizer state (exp_avg, exp_avg_sq, step; ZeRO's fp32 master partition) bitwise equal to the uninterrupted
run's, right after the resume and at the end. Plus the refusal of a strategy whose model state cannot fit."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ervla.train.config import CheckpointConfig, ValConfig, apply_overrides

N, K = 4, 2  # steps of the whole run; the step the interrupted run's checkpoint holds

WORKER = """
import hashlib, json, sys
import torch
torch.set_num_threads(1)
from ervla.train.config import TrainConfig
from ervla.train.trainer import Trainer

def opt_state(tr):
    # this rank's optimizer tensors: AdamW under accelerate (DDP / FSDP: DTensor shards), or the torch AdamW
    # inside DeepSpeed's ZeRO optimizer (flat fp32 partitions) plus its fp32 master partition
    extra = []
    if tr._deepspeed:
        zo = tr.model.optimizer
        opt = zo.optimizer
        extra = list(getattr(zo, "single_partition_of_fp32_groups", None)
                     or getattr(zo, "fp32_partitioned_groups_flat", None) or [])
    else:
        opt = tr._torch_optimizer
    out = {}
    for gi, g in enumerate(opt.param_groups):
        for pi, p in enumerate(g["params"]):
            for n, v in opt.state.get(p, {}).items():
                if isinstance(v, torch.Tensor):
                    out[f"{gi}.{pi}.{n}"] = v.to_local() if hasattr(v, "to_local") else v
    for i, t in enumerate(extra):
        out[f"master.{i}"] = t
    return {k: [hashlib.sha256(v.detach().cpu().float().contiguous().numpy().tobytes()).hexdigest(),
                float(v.detach().double().abs().sum()), v.numel()]
            for k, v in out.items()}

cfg = TrainConfig.from_dict(json.loads(open(sys.argv[1]).read()))
resume = sys.argv[2] or None
tr = Trainer(cfg, resume=resume)
rec = {"rank": tr.rank, "world": tr.world, "start": tr.start_step, "at_start": opt_state(tr), "saved": {}}
save = tr.save
def save_and_record(step):
    rec["saved"][str(step)] = opt_state(tr)
    return save(step)
tr.save = save_and_record
hist = tr.fit()
rec["losses"] = [r["loss"] for r in hist]
rec["grad_norms"] = [r["grad_norm"] for r in hist]
rec["end"] = opt_state(tr)
with tr.full_params():
    h = hashlib.sha256()
    for name, p in sorted(tr.unwrapped.state_dict().items()):
        h.update(p.detach().cpu().float().numpy().tobytes())
rec["weights"] = h.hexdigest()
open(f"{cfg.output_dir}/rank{tr.rank}.json", "w").write(json.dumps(rec))
"""


def _config(train_config, tmp_path: Path, name: str, **kw) -> Path:
    cfg = train_config(
        steps=N,
        batch_size=2,
        val=ValConfig(every=0),
        checkpoint=CheckpointConfig(every=K, keep_last=5),
        output_dir=str(tmp_path / name),
        **kw,
    )
    cfg = apply_overrides(cfg, ["model.processor.p_cot=0.0", "data.sample.truncation=repeat"])
    path = tmp_path / f"{name}.json"
    path.write_text(cfg.to_json())
    return path


def _torchrun(tmp_path: Path, port: int, cfg: Path, resume: str = "", ext: Path | None = None) -> None:
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    cmd = [torchrun, "--nproc_per_node", "2", "--master_port", str(port), "worker.py", str(cfg), resume]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCH_EXTENSIONS_DIR": str(ext or tmp_path / "torch_ext")}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]


def _ranks(run: Path) -> list[dict]:
    return [json.loads((run / f"rank{r}.json").read_text()) for r in range(2)]


def _full_then_resumed(train_config, tmp_path: Path, port: int, ext: Path | None = None, **kw):
    """One uninterrupted N-step 2-rank run (checkpoints at K and N) and a second 2-rank job resumed from the
    first one's step-K checkpoint into its own folder; returns (full ranks, resumed ranks, checkpoint K)."""
    (tmp_path / "worker.py").write_text(WORKER)
    full_cfg = _config(train_config, tmp_path, "full", **kw)
    res_cfg = _config(train_config, tmp_path, "resumed", **kw)
    _torchrun(tmp_path, port, full_cfg, ext=ext)
    ckpt = tmp_path / "full/checkpoints" / f"step-{K:08d}"
    _torchrun(tmp_path, port, res_cfg, resume=str(ckpt), ext=ext)
    return _ranks(tmp_path / "full"), _ranks(tmp_path / "resumed"), ckpt


def _assert_exact_resume(full: list[dict], resumed: list[dict]) -> None:
    for f, r in zip(full, resumed, strict=True):
        assert (f["world"], r["world"], f["start"], r["start"]) == (2, 2, 0, K)
        assert len(f["losses"]) == N and len({*f["losses"]}) > 1  # it trains
        # bitwise: the resumed job's losses and gradient norms are the uninterrupted run's steps K+1..N
        assert r["losses"] == f["losses"][K:], (f["losses"], r["losses"])
        assert r["grad_norms"] == f["grad_norms"][K:]
        saved = f["saved"][str(K)]
        assert saved and any(k.endswith(".exp_avg") for k in saved)
        assert any(v[1] > 0 for k, v in saved.items() if k.endswith(".exp_avg_sq"))  # real moments, not 0
        assert r["at_start"] == saved  # every Adam moment / step counter / master shard restored bitwise
        assert r["end"] == f["end"]  # and they evolve identically
        assert r["weights"] == f["weights"]
    assert full[0]["saved"][str(K)] != full[1]["saved"][str(K)]  # each rank holds its own shard


def _ds_shm_leftovers(port: int) -> list[Path]:
    shm = Path("/dev/shm")
    return sorted(shm.glob(f"deepspeed_allreduce_buffer_{os.getuid()}_*_{port}_*")) if shm.is_dir() else []


@pytest.mark.slow
def test_deepspeed_zero2_resume_restores_master_weights_and_adam(train_config, tmp_path, request):
    pytest.importorskip("deepspeed")
    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("DeepSpeed's CPU backend compiles a shared-memory op and needs a C++ compiler")
    port = 29541
    cache = getattr(request.config, "cache", None)  # the op compiled by test_train_distributed is reused
    ext = cache.mkdir("torch_extensions") if cache is not None else tmp_path / "torch_extensions"
    for stale in _ds_shm_leftovers(port):
        stale.unlink(missing_ok=True)
    try:
        full, resumed, ckpt = _full_then_resumed(
            train_config, tmp_path, port, ext=ext, distributed="deepspeed-zero2"
        )
    finally:
        for left in _ds_shm_leftovers(port):
            left.unlink(missing_ok=True)
    _assert_exact_resume(full, resumed)
    assert any(k.startswith("master.") for k in full[0]["saved"][str(K)])  # the fp32 master is compared
    engine = ckpt / "train_state/deepspeed/engine"
    names = sorted(p.name for p in engine.iterdir())
    assert "mp_rank_00_model_states.pt" in names
    assert sum(n.endswith("_optim_states.pt") for n in names) == 2  # one ZeRO partition per rank
    assert not (ckpt / "train_state/optimizer.safetensors").exists()
    assert (ckpt / "ervla_heads.safetensors").is_file()  # the deployable policy part is unchanged
    assert not list(ckpt.parent.glob(".shards-*"))  # the staging folders were moved in


@pytest.mark.slow
def test_fsdp_resume_restores_sharded_adam_through_dcp(train_config, tmp_path):
    full, resumed, ckpt = _full_then_resumed(train_config, tmp_path, 29542, distributed="fsdp")
    _assert_exact_resume(full, resumed)
    dcp = ckpt / "train_state/dcp"
    shards = sorted(p.name for p in dcp.glob("*.safetensors"))
    assert len(shards) == 2, shards  # each rank wrote its own shard of the moments
    groups = json.loads((dcp / "param_groups.json").read_text())
    assert groups and all(k.startswith("param_groups.") for k in groups)
    assert not (ckpt / "train_state/optimizer.safetensors").exists()
    assert not list(ckpt.parent.glob(".shards-*"))
