"""Exact resume of sharded runs on 2 CPU ranks: DeepSpeed ZeRO-2 (engine checkpoint: fp32 master partitions +
Adam moments) and FSDP2 (torch.distributed.checkpoint of the sharded optimizer). N steps in one run ==
k steps, a checkpoint, and a fresh 2-rank job resumed from it to N: the losses bitwise, and every rank's
optimizer state (exp_avg, exp_avg_sq, step; ZeRO's fp32 master partition) bitwise equal to the uninterrupted
run's, right after the resume and at the end. Plus the refusal of a strategy whose model state cannot fit."""

from __future__ import annotations

import json
import math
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
from ervla.train.strategies import DeepSpeed, inner_optimizer
from ervla.train.trainer import Trainer

def opt_state(tr):
    # this rank's optimizer tensors: AdamW under accelerate (DDP / FSDP: DTensor shards), or the torch AdamW
    # inside DeepSpeed's ZeRO optimizer (flat fp32 partitions) plus its fp32 master partition
    extra = []
    zero3 = isinstance(tr.strategy, DeepSpeed) and tr.strategy.partitions_weights
    if isinstance(tr.strategy, DeepSpeed):
        zo = tr.model.optimizer
        opt = zo.optimizer
        extra = list(getattr(zo, "single_partition_of_fp32_groups", None)
                     or getattr(zo, "fp32_partitioned_groups_flat", None) or [])
        rec["master_dtype"] = str(extra[0].dtype)
        rec["master_is_bf16"] = all(torch.equal(t, t.bfloat16().float()) for t in extra)
        rec["engine_dtype"] = str(next(tr.model.module.parameters()).dtype)
    else:
        opt = inner_optimizer(tr.optimizer)
    out = {}
    # ZeRO-3 empties the torch optimizer's param groups between its per-group steps: its state is keyed by
    # the fp32 master partitions themselves
    groups = [[t] for t in extra] if zero3 else [g["params"] for g in opt.param_groups]
    for gi, params in enumerate(groups):
        for pi, p in enumerate(params):
            for n, v in opt.state.get(p, {}).items():
                if isinstance(v, torch.Tensor):
                    out[f"{gi}.{pi}.{n}"] = v.to_local() if hasattr(v, "to_local") else v
    for i, t in enumerate(extra):
        out[f"master.{i}"] = t
    if zero3:  # drop the alignment padding of ZeRO-3's flat partitions (never-written memory)
        zo = tr.model.optimizer
        for k, v in out.items():
            if v.numel() > 1:
                i = int(k.split(".")[1] if k.startswith("master.") else k.split(".")[0])
                lean = zo._get_lean_tensors(v, zo.fp16_partitioned_groups[i], zo.groups_padding[i])
                out[k] = torch.cat(lean)
    return {k: [hashlib.sha256(v.detach().cpu().float().contiguous().numpy().tobytes()).hexdigest(),
                float(v.detach().double().abs().sum()), v.numel()]
            for k, v in out.items()}

cfg = TrainConfig.from_dict(json.loads(open(sys.argv[1]).read()))
resume = sys.argv[2] or None
tr = Trainer(cfg, resume=resume)
rec = {"rank": tr.rank, "world": tr.world, "start": tr.start_step, "saved": {}}
rec["at_start"] = opt_state(tr)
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
    rec["weights_finite"] = all(bool(torch.isfinite(p).all()) for p in tr.unwrapped.state_dict().values())
rec["weights"] = h.hexdigest()
# ZeRO-3 outside a gather: a partitioned parameter is empty, its ds_tensor holds this rank's slice
ps = list(tr.unwrapped.parameters())
rec["partitioned"] = sum(p.numel() == 0 and getattr(p, "ds_numel", 0) > 0 for p in ps)
rec["local_numel"] = sum(p.ds_tensor.numel() if p.numel() == 0 and hasattr(p, "ds_tensor") else p.numel()
                         for p in ps)
rec["full_numel"] = sum(getattr(p, "ds_numel", p.numel()) for p in ps)
open(f"{cfg.output_dir}/rank{tr.rank}.json", "w").write(json.dumps(rec))
"""


def _config(train_config, tmp_path: Path, name: str, **kw) -> Path:
    cfg = train_config(
        steps=N,
        batch_size=2,
        val=kw.pop("val", ValConfig(every=0)),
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


def _assert_policy_holds_the_trained_weights(run: Path, ranks: list[dict]) -> None:
    """The last checkpoint's deployable part loads as a policy holding the final (gathered) weights."""
    import hashlib

    from ervla.policy import ErvlaPolicy

    policy = ErvlaPolicy.load(run / "checkpoints" / f"step-{N:08d}")
    h = hashlib.sha256()
    for _, t in sorted(policy.model.state_dict().items()):
        h.update(t.detach().cpu().float().numpy().tobytes())
    assert h.hexdigest() == ranks[0]["weights"] == ranks[1]["weights"]


def _ds_shm_leftovers(port: int) -> list[Path]:
    shm = Path("/dev/shm")
    return sorted(shm.glob(f"deepspeed_allreduce_buffer_{os.getuid()}_*_{port}_*")) if shm.is_dir() else []


@pytest.mark.slow
def test_deepspeed_zero2_resume_restores_master_weights_and_adam(train_config, tmp_path, request):
    """bf16 autocast: the engine's weights are bf16, the fp32 master lives in each rank's ZeRO partition;
    a resume that rebuilt the master from the bf16 weights would differ from step K+2 on."""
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
            train_config, tmp_path, port, ext=ext, distributed="deepspeed-zero2", mixed_precision="bf16"
        )
    finally:
        for left in _ds_shm_leftovers(port):
            left.unlink(missing_ok=True)
    _assert_exact_resume(full, resumed)
    _assert_policy_holds_the_trained_weights(tmp_path / "full", full)
    assert any(k.startswith("master.") for k in full[0]["saved"][str(K)])  # the fp32 master is compared
    for r in full:  # and it holds more than the bf16 engine weights do
        assert (r["engine_dtype"], r["master_dtype"], r["master_is_bf16"]) == (
            "torch.bfloat16",
            "torch.float32",
            False,
        )
    engine = ckpt / "train_state/deepspeed/engine"
    names = sorted(p.name for p in engine.iterdir())
    assert "mp_rank_00_model_states.pt" in names
    assert sum(n.endswith("_optim_states.pt") for n in names) == 2  # one ZeRO partition per rank
    assert not (ckpt / "train_state/optimizer.safetensors").exists()
    assert (ckpt / "ervla_heads.safetensors").is_file()  # the deployable policy part is unchanged
    assert not list(ckpt.parent.glob(".shards-*"))  # the staging folders were moved in


@pytest.mark.slow
def test_deepspeed_zero3_trains_and_resumes_exactly(train_config, tmp_path, request):
    """ZeRO-3 partitions the weights themselves (every rank holds 1/2 of each): it trains on 2 CPU ranks
    (the backbone's own query parameters are gathered by ZeRO-3's hooks), its engine checkpoint resumes
    bitwise (fp32 master partitions + Adam moments), and the deployable policy holds the gathered weights."""
    pytest.importorskip("deepspeed")
    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("DeepSpeed's CPU backend compiles a shared-memory op and needs a C++ compiler")
    port = 29543
    cache = getattr(request.config, "cache", None)
    ext = cache.mkdir("torch_extensions") if cache is not None else tmp_path / "torch_extensions"
    for stale in _ds_shm_leftovers(port):
        stale.unlink(missing_ok=True)
    try:
        full, resumed, ckpt = _full_then_resumed(
            train_config,
            tmp_path,
            port,
            ext=ext,
            distributed="deepspeed-zero3",
            mixed_precision="bf16",
            val=ValConfig(every=N, batches=1),  # validation forwards with ZeRO-3's hooks gathering
        )
    finally:
        for left in _ds_shm_leftovers(port):
            left.unlink(missing_ok=True)
    assert full[0]["losses"] == full[1]["losses"]  # the logged loss is the all-reduced mean
    assert all(math.isfinite(x) for x in full[0]["losses"])
    _assert_exact_resume(full, resumed)
    _assert_policy_holds_the_trained_weights(tmp_path / "full", full)
    lines = [json.loads(x) for x in (tmp_path / "full/metrics.jsonl").read_text().splitlines()]
    val = [x for x in lines if "val/action_mae" in x]
    assert val and math.isfinite(val[0]["val/action_mae"]) and math.isfinite(val[0]["val/loss"])
    for r in full:  # the weights themselves are partitioned: each rank holds about half of every tensor
        assert 0 < r["local_numel"] < r["full_numel"] and r["local_numel"] * 2 >= r["full_numel"]
        assert r["partitioned"] > 0 and r["weights_finite"]
        assert (r["engine_dtype"], r["master_dtype"], r["master_is_bf16"]) == (
            "torch.bfloat16",
            "torch.float32",
            False,
        )
    assert full[0]["local_numel"] + full[1]["local_numel"] >= full[0]["full_numel"]
    engine = ckpt / "train_state/deepspeed/engine"
    names = sorted(p.name for p in engine.iterdir())
    assert sum(n.endswith("_optim_states.pt") for n in names) == 2, names  # one ZeRO partition per rank
    # ZeRO-3 has no whole module file: each rank's model states are its own (small) part
    assert [f"zero_pp_rank_{r}_mp_rank_00_model_states.pt" in names for r in range(2)] == [True, True], names
    assert not (ckpt / "train_state/optimizer.safetensors").exists()
    assert (ckpt / "ervla_heads.safetensors").is_file()
    assert not list(ckpt.parent.glob(".shards-*"))


@pytest.mark.slow
def test_fsdp_resume_restores_sharded_adam_through_dcp(train_config, tmp_path):
    full, resumed, ckpt = _full_then_resumed(train_config, tmp_path, 29542, distributed="fsdp")
    _assert_exact_resume(full, resumed)
    _assert_policy_holds_the_trained_weights(tmp_path / "full", full)
    dcp = ckpt / "train_state/dcp"
    shards = sorted(p.name for p in dcp.glob("*.safetensors"))
    assert len(shards) == 2, shards  # each rank wrote its own shard of the moments
    groups = json.loads((dcp / "param_groups.json").read_text())
    assert groups and all(k.startswith("param_groups.") for k in groups)
    assert not (ckpt / "train_state/optimizer.safetensors").exists()
    assert not list(ckpt.parent.glob(".shards-*"))


# ---------------------------------------------------------------------------------------------------------
# refusing a strategy that cannot hold the model (applied by the Trainer on CUDA devices only)

H100 = 85_031_714_816  # torch.cuda.get_device_properties(...).total_memory of an H100 80GB HBM3


@pytest.fixture(scope="module")
def paper_params() -> int:
    from ervla.train.config import get_train_preset
    from ervla.train.plan import count_parameters

    return sum(count_parameters(get_train_preset("pretrain-mixture").model))  # Qwen3-VL-4B + DiT + choice


def test_ddp_of_the_paper_model_is_refused_with_the_numbers(paper_params):
    from ervla.train.memory import check_strategy_fits, model_state_bytes

    n = paper_params
    need = model_state_bytes(n, n, "ddp", 8, bf16=True)
    assert need == 16 * n and 75 * 2**30 < need < 78 * 2**30  # the issue's ~76 GiB per GPU
    with pytest.raises(ValueError, match="GiB per GPU") as err:
        check_strategy_fits(n, n, "ddp", 8, True, H100, "NVIDIA H100 80GB HBM3")
    msg = str(err.value)
    assert "distributed='ddp' on 8 GPU(s)" in msg and f"{need / 2**30:.1f} GiB per GPU" in msg
    assert "79.2 GiB of NVIDIA H100 80GB HBM3" in msg and "90%" in msg
    fsdp = model_state_bytes(n, n, "fsdp", 8, bf16=True)
    assert f"distributed='fsdp' ({fsdp / 2**30:.1f} GiB per GPU)" in msg and "'deepspeed-zero3'" in msg
    for strategy in ("fsdp", "deepspeed-zero2", "deepspeed-zero3"):  # what the message proposes does fit
        check_strategy_fits(n, n, strategy, 8, True, H100, "H100")


def test_one_gpu_is_told_how_many_it_needs_and_small_models_pass(paper_params):
    from ervla.train.memory import check_strategy_fits, model_state_bytes

    n = paper_params
    with pytest.raises(ValueError, match=r"'fsdp' on >= 2 GPUs .*'deepspeed-zero3' on >= 2 GPUs"):
        check_strategy_fits(n, n, "ddp", 1, True, H100, "H100")
    check_strategy_fits(n, n, "fsdp", 2, True, H100, "H100")  # the proposed count is enough
    frozen = model_state_bytes(n, 0, "ddp", 8, bf16=True)  # frozen weights need no grads / Adam state
    assert frozen == 4 * n
    check_strategy_fits(n, 0, "ddp", 8, True, H100, "H100")
    check_strategy_fits(10**8, 10**8, "ddp", 1, False, H100, "H100")
    # ZeRO-2 under bf16: bf16 weights replicated, bf16 grads + fp32 master + Adam (14 B) sharded
    assert model_state_bytes(n, n, "deepspeed-zero2", 8, bf16=True) == n * (2 + 14 / 8)
    with pytest.raises(ValueError, match="'fsdp' on >= 210 GPUs") as err:  # 1T parameters
        check_strategy_fits(10**12, 10**12, "ddp", 1, True, H100, "H100")
    assert "zero2" not in str(err.value)  # its replicated bf16 weights alone exceed the card


def test_strategy_of_reads_what_accelerate_set_up():
    from types import SimpleNamespace

    from accelerate.utils import DistributedType

    from ervla.train.strategies import strategy_of

    def acc(plugin=None, kind=DistributedType.MULTI_GPU):
        return SimpleNamespace(state=SimpleNamespace(deepspeed_plugin=plugin), distributed_type=kind)

    assert strategy_of(acc(), cpu_fsdp=False) == "ddp"
    assert strategy_of(acc(kind=DistributedType.NO), cpu_fsdp=False) == "ddp"
    assert strategy_of(acc(kind=DistributedType.FSDP), cpu_fsdp=False) == "fsdp"
    assert strategy_of(acc(kind=DistributedType.MULTI_CPU), cpu_fsdp=True) == "fsdp"
    ds = acc(SimpleNamespace(zero_stage=3), DistributedType.DEEPSPEED)
    assert strategy_of(ds, cpu_fsdp=False) == "deepspeed-zero3"


# ---------------------------------------------------------------------------------------------------------
# a checkpoint's optimizer state is read only by the strategy that wrote it (never silently dropped)


def _state_dir(tmp_path: Path, *entries: str) -> Path:
    sd = tmp_path / "ckpt/train_state"
    sd.mkdir(parents=True)
    for e in entries:
        (sd / e).mkdir() if "." not in e else (sd / e).write_bytes(b"")
    return sd.parent


def test_whole_optimizer_runs_refuse_a_sharded_checkpoint(tmp_path):
    import torch

    from ervla.train.checkpoint import load_train_state

    ckpt = _state_dir(tmp_path, "dcp")
    (ckpt / "train_state/trainer.json").write_text('{"step": 2, "world_size": 2}')
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))])
    with pytest.raises(ValueError, match=r"train_state/dcp/.*of 2 ranks.*distributed='fsdp' on several"):
        load_train_state(ckpt, opt, None, 0)


def test_sharded_runs_refuse_another_format_and_warn_on_none(tmp_path, caplog):
    from ervla.train.strategies import CpuFSDP

    fsdp = CpuFSDP(acc=None, distributed="fsdp")  # refuses or warns before it touches a rank
    ddp_ckpt = _state_dir(tmp_path / "a", "optimizer.safetensors")
    with pytest.raises(ValueError, match=r"train_state/optimizer.safetensors, not the train_state/dcp/"):
        fsdp.load_sharded(None, None, ddp_ckpt)
    zero_ckpt = _state_dir(tmp_path / "b", "deepspeed")
    with pytest.raises(ValueError, match=r"train_state/deepspeed"):
        fsdp.load_sharded(None, None, zero_ckpt)
    old = _state_dir(tmp_path / "c")  # written before sharded runs kept their optimizer
    fsdp.load_sharded(None, None, old)
    assert "no optimizer state; the optimizer starts fresh" in caplog.text


def test_zero3_query_writer_keeps_the_parameter_names_and_checkpoint_keys(tiny_backbone_dir):
    """ZeRO-3's fix reads the control queries inside a parameter-free child module: the parameter names
    (EMA, DCP optimizer keys) and the saved extras are still those the existing checkpoints hold."""
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    bb = VLMBackbone.from_pretrained(tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4))
    assert {"action_queries", "score_query"} <= {n for n, _ in bb.named_parameters()}
    assert not [k for k in bb.state_dict() if k.startswith("query_writer")]
    state_proj = {f"state_proj.{i}.{w}" for i in (0, 2) for w in ("weight", "bias")}
    assert set(bb.extra_state_dict()) == {"action_queries", "score_query", *state_proj}
