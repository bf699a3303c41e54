"""LoRA on the VLM backbone (`model.backbone.lora`, ervla.model.vlm.lora) at tiny scale: what trains, what is
frozen, the adapter folder, merging into a plain backbone."""

from __future__ import annotations

import random
from dataclasses import replace

import pytest
import torch

from ervla.model.base import BACKBONE_DIR
from ervla.model.config import ERVLAConfig, tiny
from ervla.model.ervla.model import ERVLA
from ervla.model.vlm.backbone import COT_CLOSE, BackboneConfig, VLMBackbone, special_tokens
from ervla.model.vlm.lora import (
    LORA_CONFIG,
    LORA_WEIGHTS,
    LoRAConfig,
    has_lora,
    is_adapter_param,
    merge_backbone,
)
from ervla.overrides import OverrideError, apply_overrides

B, T, D = 2, 4, 60


@pytest.fixture
def batch(tiny_processor, make_sample):
    samples = [make_sample(0, force_cot=True), make_sample(1, force_cot=False, sizes={"cam0": (32, 32)})]
    return tiny_processor(samples, train=True, rng=random.Random(0))


def lora_model(backbone_cfg: BackboneConfig, **lora) -> ERVLA:
    cfg = replace(backbone_cfg, lora=LoRAConfig(enabled=True, rank=4, **lora))
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=cfg), VLMBackbone.from_pretrained(cfg))
    with torch.no_grad():  # a fresh AdaLN-zero DiT sends no gradient into the VLM: perturb it
        for p in model.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, D, generator=g), torch.randn(B, D, generator=g)


def randomize_adapters(model: ERVLA) -> None:
    """lora_B and the token delta start at zero (an identity adapter): give them values to merge."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for name, p in model.backbone.named_parameters():
            if ".lora_B." in name or name.startswith("token_delta."):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))


def test_only_adapters_control_rows_and_heads_train(tiny_backbone_cfg, batch):
    model = lora_model(tiny_backbone_cfg).train()
    frozen = {
        n: p.detach().clone() for n, p in model.backbone.vlm.named_parameters() if not is_adapter_param(n)
    }
    trained = [n for n, p in model.named_parameters() if p.requires_grad]
    assert any(".lora_A." in n for n in trained) and any(".lora_B." in n for n in trained)
    assert all(
        is_adapter_param(n)
        or n.startswith(("backbone.state_proj", "backbone.token_delta", "dit.", "choice_head."))
        or n in ("backbone.action_queries", "backbone.score_query")
        for n in trained
    ), trained
    assert any(n.startswith("dit.") for n in trained) and any(n.startswith("choice_head.") for n in trained)
    # the text model's q/k/v/o, gate/up/down carry adapters, the vision tower (lora.vision off) none
    adapted = {n.split(".lora_")[0] for n in trained if is_adapter_param(n)}
    assert all(".language_model." in n for n in adapted)
    assert {n.rsplit(".", 1)[-1] for n in adapted} == set(LoRAConfig().target_modules)

    actions, state = data()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(2):  # step 1 moves lora_B off zero, step 2 lets lora_A's gradient through
        losses = model(batch, state, actions)
        opt.zero_grad()
        losses["loss"].backward()
        for n, p in model.backbone.vlm.named_parameters():
            assert (p.grad is None) != is_adapter_param(n), n  # every frozen weight: no gradient at all
        opt.step()
    for n, p in model.backbone.vlm.named_parameters():
        if not is_adapter_param(n):
            assert torch.equal(p, frozen[n]), f"{n} is a frozen base weight and moved"
    # the new tokens train through their delta rows: </cot> is a CoT label, its (tied) row moved
    delta = model.backbone.token_delta
    close = special_tokens(T).index(COT_CLOSE)
    assert delta.weight[close].abs().max() > 0
    assert delta.head is None  # the tiny Qwen3-VL ties its head to the table, as Qwen3-VL-4B


def test_merged_backbone_gives_the_same_actions_and_cot_loss(tiny_backbone_cfg, batch):
    model = lora_model(tiny_backbone_cfg).eval()
    randomize_adapters(model)
    _, state = data()
    noise = torch.randn(B, T, D, generator=torch.Generator().manual_seed(5))
    before = model.predict(batch, state, noise=noise)
    lm_before = model.backbone(batch, state).lm_loss
    merge_backbone(model.backbone)
    assert not has_lora(model.backbone) and not model.backbone.cfg.lora.enabled
    assert not any(is_adapter_param(n) for n, _ in model.named_parameters())
    after = model.predict(batch, state, noise=noise)
    for k in ("actions", "choice_actions", "scores"):
        torch.testing.assert_close(after[k], before[k], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(model.backbone(batch, state).lm_loss, lm_before, atol=1e-5, rtol=1e-5)
    # and the merge really did something: without the adapters the actions differ
    plain = lora_model(tiny_backbone_cfg).eval()
    merge_backbone(plain.backbone)
    assert (plain.predict(batch, state, noise=noise)["actions"] - before["actions"]).abs().max() > 1e-4


def test_adapter_folder_is_small_and_reloads_exactly(tiny_backbone_cfg, batch, tmp_path):
    model = lora_model(tiny_backbone_cfg).eval()
    randomize_adapters(model)
    _, state = data()
    noise = torch.randn(B, T, D, generator=torch.Generator().manual_seed(5))
    want = model.predict(batch, state, noise=noise)["actions"]
    model.save_pretrained(tmp_path / "lora")
    folder = tmp_path / "lora" / BACKBONE_DIR
    assert (folder / LORA_WEIGHTS).is_file() and (folder / LORA_CONFIG).is_file()
    assert not list(folder.glob("model*.safetensors"))  # the frozen base is named, not copied
    back = ERVLA.from_pretrained(tmp_path / "lora").eval()
    assert has_lora(back.backbone) and back.backbone.base_model_id == tiny_backbone_cfg.model_id
    torch.testing.assert_close(back.predict(batch, state, noise=noise)["actions"], want, atol=0, rtol=0)
    # the merged model saves as a plain backbone that loads with no LoRA machinery at all
    merge_backbone(back.backbone)
    back.cfg = replace(back.cfg, backbone=replace(back.cfg.backbone, lora=back.backbone.cfg.lora))
    back.save_pretrained(tmp_path / "merged")
    plain = tmp_path / "merged" / BACKBONE_DIR
    assert (plain / "model.safetensors").is_file() and not (plain / LORA_CONFIG).exists()
    merged = ERVLA.from_pretrained(tmp_path / "merged").eval()
    assert not has_lora(merged.backbone) and not merged.cfg.backbone.lora.enabled
    torch.testing.assert_close(
        merged.predict(batch, state, noise=noise)["actions"], want, atol=1e-5, rtol=1e-4
    )


def test_an_adapter_folder_loaded_with_another_lora_config_is_refused(tiny_backbone_cfg, tmp_path):
    model = lora_model(tiny_backbone_cfg)
    model.backbone.save_pretrained(tmp_path / "bb")
    wrong = replace(tiny_backbone_cfg, model_id=str(tmp_path / "bb"), lora=LoRAConfig(enabled=True, rank=8))
    with pytest.raises(ValueError, match=r"saved with model\.backbone\.lora=.*rank=4"):
        VLMBackbone.from_pretrained(wrong)
    assert VLMBackbone.load(tmp_path / "bb").cfg.lora.rank == 4  # its own saved config loads it


def test_lora_config_from_the_command_line_and_saved_json():
    cfg = apply_overrides(
        ERVLAConfig(),
        ["backbone.lora.enabled=true", "backbone.lora.rank=8", "backbone.lora.target_modules=q_proj,v_proj"],
    )
    assert cfg.backbone.lora == LoRAConfig(enabled=True, rank=8, target_modules=("q_proj", "v_proj"))
    assert ERVLAConfig.from_dict(cfg.to_dict()).backbone.lora == cfg.backbone.lora
    with pytest.raises(OverrideError, match="rank"):
        apply_overrides(ERVLAConfig(), ["backbone.lora.rank=1.5"])
    with pytest.raises(ValueError, match=r"lora\.rank=0"):
        LoRAConfig(rank=0)
    with pytest.raises(ValueError, match="target_modules is empty"):
        LoRAConfig(target_modules=())


def test_lora_on_the_vision_tower_too(tiny_backbone_cfg):
    model = lora_model(tiny_backbone_cfg, vision=True)
    adapted = {n.split(".lora_")[0] for n, _ in model.backbone.vlm.named_parameters() if is_adapter_param(n)}
    assert any(".visual." in n for n in adapted) and any(".language_model." in n for n in adapted)


def test_an_adapter_folder_whose_base_moved_is_one_line_naming_it(tiny_backbone_dir, tmp_path):
    import shutil

    from ervla.model.vlm.tiny import tiny_backbone_cfg

    base = tmp_path / "base"
    shutil.copytree(tiny_backbone_dir, base)
    cfg = replace(tiny_backbone_cfg(base, action_horizon=T), lora=LoRAConfig(enabled=True, rank=4))
    VLMBackbone.from_pretrained(cfg).save_pretrained(tmp_path / "adapters")
    shutil.rmtree(base)
    with pytest.raises(
        ValueError, match=rf"the base VLM '{base}' the adapters were trained on cannot be loaded"
    ):
        VLMBackbone.load(tmp_path / "adapters")


def test_a_bf16_frozen_base_with_fp32_adapters_trains_under_cpu_autocast(tiny_backbone_cfg, batch):
    """The GPU recipe (bf16 base, fp32 trained weights, bf16 autocast) on the CPU: no dtype mismatch."""
    from ervla.train.build import trained_in_fp32

    model = lora_model(replace(tiny_backbone_cfg, torch_dtype="bfloat16")).train()
    assert trained_in_fp32(model) > 0
    dtypes = {p.dtype for n, p in model.backbone.vlm.named_parameters() if not is_adapter_param(n)}
    assert dtypes == {torch.bfloat16}
    assert all(p.dtype == torch.float32 for p in model.parameters() if p.requires_grad)
    actions, state = data()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        losses = model(batch, state, actions)
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    grads = [p.grad for n, p in model.backbone.named_parameters() if ".lora_B." in n]
    assert grads and all(g is not None and g.dtype == torch.float32 and g.abs().sum() > 0 for g in grads)


def test_target_names_that_match_nothing_and_the_ar_baseline_are_refused(tiny_backbone_cfg):
    with pytest.raises(ValueError, match=r"lora\.target_modules=\['qproj'\]: no nn\.Linear of"):
        lora_model(tiny_backbone_cfg, target_modules=("qproj",))
    with pytest.raises(ValueError, match=r"lora\.vision_target_modules=\['attn_qkv'\]: no nn\.Linear"):
        lora_model(tiny_backbone_cfg, vision=True, vision_target_modules=("attn_qkv",))
    with pytest.raises(ValueError, match="FAST action tokens would stay frozen"):
        ERVLAConfig(model_type="ar_fast", backbone=BackboneConfig(lora=LoRAConfig(enabled=True)))


def test_gradient_checkpointing_keeps_the_lora_gradients(tiny_backbone_cfg, batch):
    """The 24 GB recipe checkpoints the VLM: the same loss and adapter gradients as without."""
    losses, grads = [], []
    for ckpt in (False, True):
        model = lora_model(replace(tiny_backbone_cfg, gradient_checkpointing=ckpt)).train()
        randomize_adapters(model)
        actions, state = data()
        torch.manual_seed(1)
        loss = model(batch, state, actions, generator=torch.Generator().manual_seed(2))["loss"]
        loss.backward()
        losses.append(loss.detach())
        grads.append({n: p.grad for n, p in model.named_parameters() if is_adapter_param(n)})
    torch.testing.assert_close(losses[1], losses[0])
    assert grads[0].keys() == grads[1].keys() and any(g.abs().sum() > 0 for g in grads[0].values())
    for n, g in grads[0].items():
        torch.testing.assert_close(grads[1][n], g, atol=1e-6, rtol=1e-4, msg=n)


def test_an_untied_lm_head_gets_its_own_rows_and_merges_exactly(tmp_path):
    """Qwen3-VL-4B ties its head to the table; families that do not get a head delta of their own."""
    from ervla.model.vlm.tiny import TinyVLMConfig, build_tiny_checkpoint, tiny_backbone_cfg

    folder = build_tiny_checkpoint(tmp_path / "untied", TinyVLMConfig(tie_word_embeddings=False))
    cfg = replace(tiny_backbone_cfg(folder, action_horizon=T), lora=LoRAConfig(enabled=True, rank=4))
    bb = VLMBackbone.from_pretrained(cfg).eval()
    assert bb.token_delta.head is not None
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in bb.named_parameters():
            if ".lora_B." in name or name.startswith("token_delta."):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
        hidden = torch.randn(3, bb.hidden_size, generator=g)
        ids = torch.tensor([[bb.token_ids[COT_CLOSE], 5, 7]])
        logits, rows = bb.logits(hidden), bb.vlm.get_input_embeddings()(ids)
        merge_backbone(bb)
        torch.testing.assert_close(bb.logits(hidden), logits, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(bb.vlm.get_input_embeddings()(ids), rows, atol=0, rtol=0)


def test_a_replaced_base_is_refused_and_a_dtype_change_is_not(tiny_backbone_dir, tmp_path):
    """The adapter folder's manifest cannot see its base: the recorded base fingerprint does."""
    import shutil

    from transformers import AutoModelForImageTextToText

    from ervla.integrity import CheckpointError
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    base = tmp_path / "base"
    shutil.copytree(tiny_backbone_dir, base)
    cfg = replace(
        tiny_backbone_cfg(base, action_horizon=T),
        torch_dtype="bfloat16",
        lora=LoRAConfig(enabled=True, rank=4),
    )
    VLMBackbone.from_pretrained(cfg).save_pretrained(tmp_path / "adapters")
    back = VLMBackbone.load(tmp_path / "adapters", torch_dtype="float32")  # the same base in another dtype
    assert back.vlm.dtype == torch.float32
    vlm = AutoModelForImageTextToText.from_pretrained(base)
    with torch.no_grad():  # "retrained" under the same folder name: every weight moved a little
        for p in vlm.parameters():
            p.add_(1e-2 * torch.randn_like(p))
    vlm.save_pretrained(base)
    with pytest.raises(CheckpointError, match=r"is not the one these adapters were trained on"):
        VLMBackbone.load(tmp_path / "adapters")
