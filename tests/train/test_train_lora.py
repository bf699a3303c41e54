"""LoRA runs of the trainer (`model.backbone.lora`): small checkpoints, exact resume, `ervla merge-lora` into
a plain policy folder that ErvlaPolicy loads unchanged."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ervla.cli import main
from ervla.model.base import BACKBONE_DIR, CONFIG_FILE
from ervla.model.vlm.lora import LORA_CONFIG, LORA_WEIGHTS, LoRAConfig, is_adapter_param
from ervla.policy import ErvlaPolicy, PolicyConfig
from ervla.train.build import trained_in_fp32
from ervla.train.checkpoint import STATE_DIR
from ervla.train.config import CheckpointConfig, ValConfig
from ervla.train.lora_cli import merge_checkpoint
from ervla.train.memory import check_lora_strategy, check_strategy_fits
from ervla.train.trainer import Trainer


def lora_config(train_config, out, **kw):
    cfg = train_config(val=ValConfig(every=0), output_dir=str(out), **kw)
    lora = LoRAConfig(enabled=True, rank=4, dropout=0.1)  # dropout: resume must replay its masks too
    return replace(cfg, model=replace(cfg.model, backbone=replace(cfg.model.backbone, lora=lora)))


def trained_params(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in trainer.unwrapped.named_parameters() if p.requires_grad}


def test_resume_of_a_lora_run_matches_the_uninterrupted_run(train_config, tmp_path):
    N, k = 4, 2
    full = Trainer(lora_config(train_config, tmp_path / "full", steps=N))
    full_hist = full.fit()
    part_cfg = lora_config(train_config, tmp_path / "part", steps=N, checkpoint=CheckpointConfig(every=k))

    def stop_at_k(step, m, batch):  # the interrupted run dies right after checkpoint k
        if step == k:
            raise KeyboardInterrupt
        return batch

    with pytest.raises(KeyboardInterrupt):
        Trainer(part_cfg, batch_hook=stop_at_k).fit()
    ckpt = tmp_path / "part/checkpoints/step-00000002"
    # the checkpoint names its base and holds only adapters + token rows + control params + heads
    bb = ckpt / BACKBONE_DIR
    assert (bb / LORA_WEIGHTS).is_file() and not list(bb.glob("model*.safetensors"))
    assert json.loads((bb / LORA_CONFIG).read_text())["base_model_id"] == part_cfg.model.backbone.model_id
    saved = load_file(bb / LORA_WEIGHTS)
    assert saved and all(is_adapter_param(n) or n.startswith("token_delta.") for n in saved)
    # the optimizer holds state for the trained parameters only (the frozen base has none)
    opt = load_file(ckpt / STATE_DIR / "optimizer.safetensors")
    resumed = Trainer(part_cfg, resume="latest")
    n_trained = sum(1 for p in resumed.unwrapped.parameters() if p.requires_grad)
    assert len({key.split(".")[1] for key in opt}) == n_trained
    resumed_hist = resumed.fit()
    assert [r["loss"] for r in resumed_hist] == [r["loss"] for r in full_hist[k:]]
    want, got = trained_params(full), trained_params(resumed)
    assert want.keys() == got.keys() and any(".lora_B." in n for n in want)
    for n in want:
        torch.testing.assert_close(got[n], want[n], atol=0, rtol=0, msg=n)
    assert any(float(want[n].abs().max()) > 0 for n in want if ".lora_B." in n)  # the adapters did train


def test_merge_lora_writes_a_plain_policy_folder_with_the_same_actions(train_config, tmp_path):
    cfg = lora_config(train_config, tmp_path / "run", steps=3, checkpoint=CheckpointConfig(every=3))
    cfg = replace(cfg, optim=replace(cfg.optim, lr=3e-2))  # adapters far enough from identity to matter
    Trainer(cfg).fit()
    ckpt = tmp_path / "run/checkpoints/step-00000003"
    out = tmp_path / "merged"
    assert main(["merge-lora", "--checkpoint", str(tmp_path / "run"), "--out", str(out)]) == 0
    assert not json.loads((out / CONFIG_FILE).read_text())["backbone"]["lora"]["enabled"]
    assert (out / BACKBONE_DIR / "model.safetensors").is_file()
    assert not (out / BACKBONE_DIR / LORA_CONFIG).exists() and not (out / STATE_DIR).exists()
    merged = ErvlaPolicy.load(out, cfg=PolicyConfig(seed=1))  # verifies the folder's manifest too
    adapter = ErvlaPolicy.load(ckpt, cfg=PolicyConfig(seed=1))
    assert not any(is_adapter_param(n) for n, _ in merged.model.named_parameters())
    rng = np.random.default_rng(0)
    views = ("front", "side")  # the corpus fixture's cameras
    obs = {
        "images": {v: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for v in views},
        "instruction": "put the red block next to the green bowl",
        "state": rng.normal(size=merged.observation.state_dim),
    }
    np.testing.assert_allclose(
        merged.infer(obs)["actions"], adapter.infer(obs)["actions"], atol=1e-4, rtol=1e-4
    )
    with pytest.raises(ValueError, match="not a LoRA checkpoint"):
        merge_checkpoint(out, tmp_path / "again")


def test_lora_refuses_sharded_strategies_and_keeps_a_frozen_base_in_its_dtype(train_config, tmp_path):
    cfg = lora_config(train_config, tmp_path / "x", steps=1)
    with pytest.raises(ValueError, match=r"LoRA trains in one process or under DDP"):
        check_lora_strategy(replace(cfg, distributed="fsdp"), "fsdp")
    check_lora_strategy(cfg, "ddp")
    frozen = torch.nn.Linear(2, 2).to(torch.bfloat16).requires_grad_(False)
    trained = torch.nn.Linear(2, 2).to(torch.bfloat16)
    assert trained_in_fp32(torch.nn.Sequential(frozen, trained)) == 2
    assert frozen.weight.dtype == torch.bfloat16 and trained.weight.dtype == torch.float32


def test_a_lora_run_too_big_for_its_card_names_the_planner_not_a_sharded_strategy():
    n, trained, card = 5_100_000_000, 724_000_000, 16e9  # libero-post with LoRA on a 16 GB card
    weights = 2 * (n - trained) + 4 * trained
    with pytest.raises(ValueError, match=r"model\.backbone\.lora on L4: .*`ervla plan --gpus 1 --gpu-mem 16"):
        check_strategy_fits(n, trained, "ddp", 1, True, card, "L4", weight_bytes=weights)
    check_strategy_fits(n, trained, "ddp", 1, True, 24e9, "RTX 4090", weight_bytes=weights)  # 19.1 GiB fits
