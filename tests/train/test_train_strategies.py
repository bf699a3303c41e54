"""The strategy interface (ervla.train.strategies): which object each config and launch gets, where each
keeps its optimizer in a checkpoint, and a save -> load round trip of a sharded optimizer through the
strategy's own checkpoint hooks (FSDP2 over a one-rank gloo group) that continues the run bitwise."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from types import SimpleNamespace

import pytest
from accelerate.utils import DistributedType

from ervla.train.checkpoint_sharded import DCP_DIR, DEEPSPEED_DIR
from ervla.train.strategies import DDP, FSDP, CpuFSDP, DeepSpeed, select_strategy, strategy_of


def _acc(kind=DistributedType.NO, world=1, stage=None):
    plugin = SimpleNamespace(zero_stage=stage) if stage is not None else None
    return SimpleNamespace(
        state=SimpleNamespace(deepspeed_plugin=plugin), distributed_type=kind, num_processes=world
    )


DS = DistributedType.DEEPSPEED


@pytest.mark.parametrize(
    ("distributed", "acc", "cls", "name", "state_dir"),
    [
        ("auto", _acc(), DDP, "ddp", None),
        ("ddp", _acc(DistributedType.MULTI_GPU, 8), DDP, "ddp", None),
        ("auto", _acc(DistributedType.MULTI_CPU, 2), DDP, "ddp", None),
        ("fsdp", _acc(DistributedType.MULTI_CPU, 2), CpuFSDP, "fsdp", DCP_DIR),
        ("fsdp", _acc(DistributedType.FSDP, 8), FSDP, "fsdp", DCP_DIR),
        (
            "deepspeed-zero2",
            _acc(DS, 2, 2),
            DeepSpeed,
            "deepspeed-zero2",
            DEEPSPEED_DIR,
        ),
        (
            "deepspeed-zero3",
            _acc(DS, 2, 3),
            DeepSpeed,
            "deepspeed-zero3",
            DEEPSPEED_DIR,
        ),
        ("auto", _acc(DS, 4, 1), DeepSpeed, "deepspeed-zero1", DEEPSPEED_DIR),
    ],
)
def test_each_launch_gets_its_strategy_and_checkpoint_layout(distributed, acc, cls, name, state_dir):
    s = select_strategy(SimpleNamespace(distributed=distributed), acc)
    assert type(s) is cls and s.name == name == strategy_of(acc, cls is CpuFSDP)
    assert s.state_dir == state_dir  # train_state/<state_dir>/, or None: optimizer.safetensors
    opt = object()
    assert s.whole_optimizer(opt) is (opt if state_dir is None else None)
    assert s.whole_params is (cls is DDP)  # an EMA needs whole parameters on every rank
    assert s.steps_in_backward is (cls is DeepSpeed)  # the non-finite guard cannot undo DeepSpeed's step
    if cls is DeepSpeed:
        assert s.partitions_weights is (name == "deepspeed-zero3")


def test_a_strategy_other_than_the_config_asks_for_is_refused(caplog):
    with pytest.raises(RuntimeError, match=r"distributed='deepspeed-zero2' but accelerate set up"):
        select_strategy(SimpleNamespace(distributed="deepspeed-zero2"), _acc(DistributedType.MULTI_CPU, 2))
    with pytest.raises(RuntimeError, match=r"distributed='fsdp' but accelerate set up"):
        select_strategy(SimpleNamespace(distributed="fsdp"), _acc(DistributedType.MULTI_GPU, 2))
    with caplog.at_level(logging.WARNING):  # one process: nothing to shard, trained unsharded
        assert type(select_strategy(SimpleNamespace(distributed="fsdp"), _acc())) is DDP
    assert "nothing to shard" in caplog.text


def test_a_whole_optimizer_stages_nothing(tmp_path):
    s = DDP(acc=None, distributed="ddp")  # touches no rank: nothing is sharded
    assert s.save_sharded(None, None, tmp_path / "checkpoints", 2) is None
    s.load_sharded(None, None, tmp_path)  # optimizer.safetensors is load_train_state's
    assert not (tmp_path / "checkpoints").exists()


ROUND_TRIP = """
import json, shutil, sys
from pathlib import Path
from types import SimpleNamespace
import torch, torch.distributed as dist
from ervla.train.strategies import CpuFSDP

root = Path(sys.argv[1])
dist.init_process_group("gloo", init_method=f"file://{root / 'pg'}", rank=0, world_size=1)
acc = SimpleNamespace(is_main_process=True, process_index=0, num_processes=1,
                      wait_for_everyone=lambda: None, prepare=lambda o: o,
                      backward=lambda loss: loss.backward())
s = CpuFSDP(acc, "fsdp")

def build():
    torch.manual_seed(0)
    model = s.shard(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Linear(8, 2)))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    return s.prepare(model, opt, 2)

def step(model, opt, k):
    x = torch.randn(3, 4, generator=torch.Generator().manual_seed(k))
    s.backward((model(x) ** 2).sum())
    opt.step()
    opt.zero_grad(set_to_none=True)

def local(model):
    return [p.to_local().clone() for p in model.parameters()]

def opt_state(opt):
    return [(float(st["step"]), st["exp_avg"].to_local().clone(), st["exp_avg_sq"].to_local().clone())
            for st in opt.state.values()]

a, a_opt = build()
for k in range(2):
    step(a, a_opt, k)
name, staged = s.save_sharded(a, a_opt, root / "checkpoints", 2)
ckpt = root / "ckpt"
(ckpt / "train_state").mkdir(parents=True)
shutil.move(str(staged), str(ckpt / "train_state" / name))  # what save_checkpoint does with it
with s.full_params(a):
    whole = [not hasattr(p, "to_local") for p in a.parameters()]
b, b_opt = build()
with torch.no_grad():  # the weights come back through the policy's safetensors
    for p, q in zip(b.parameters(), a.parameters()):
        p.to_local().copy_(q.to_local())
empty_before = len(b_opt.state) == 0
s.load_sharded(b, b_opt, ckpt)
rec = {"name": name, "empty_before": empty_before, "whole_inside": whole}
rec["sharded_after"] = [hasattr(p, "to_local") for p in a.parameters()]
rec["state_equal"] = len(b_opt.state) == len(a_opt.state) == 4 and all(
    sa == sb and torch.equal(x, y) and torch.equal(u, v)
    for (sa, x, u), (sb, y, v) in zip(opt_state(a_opt), opt_state(b_opt)))
rec["steps"] = [st[0] for st in opt_state(b_opt)]
step(a, a_opt, 2)
step(b, b_opt, 2)
rec["continues"] = all(torch.equal(x, y) for x, y in zip(local(a), local(b)))
dist.destroy_process_group()
print(json.dumps(rec))
"""


def test_fsdp_optimizer_round_trips_through_the_strategy_and_the_run_continues(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", ROUND_TRIP, str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    assert rec["name"] == DCP_DIR
    assert (
        rec["whole_inside"] == [True] * 4 and rec["sharded_after"] == [True] * 4
    )  # gathered, then resharded
    assert rec["empty_before"] and rec["steps"] == [2.0] * 4  # the Adam state (and step counts) came back
    assert rec["state_equal"] and rec["continues"]  # moments bitwise, and the next update is the same
