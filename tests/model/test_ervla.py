"""The whole ERVLA model on the tiny random Qwen3-VL: ablation switches, losses, sampling, persistence."""

from __future__ import annotations

import dataclasses
import random

import pytest
import torch

from ervla.model.config import ERVLAConfig, get_preset, tiny
from ervla.model.ervla.dit import ActionDiT
from ervla.model.ervla.flow import action_mask
from ervla.model.ervla.model import ERVLA, LOSS_KEYS

B, T, D = 2, 4, 60  # batch, the tiny backbone's horizon, padded action width
REAL_DIMS = 7  # a 7-d arm inside the 60-wide padding


@pytest.fixture
def batch(tiny_processor, make_sample):
    # sample 0 reasons (/cot, long prefix), sample 1 does not (/no_cot, shorter, right padded)
    samples = [make_sample(0, force_cot=True), make_sample(1, force_cot=False, sizes={"cam0": (32, 32)})]
    out = tiny_processor(samples, train=True, rng=random.Random(0))
    assert out["prefix_len"][0] > out["prefix_len"][1]
    return out


def make_model(backbone, backbone_cfg, randomize_dit: bool = True, **overrides) -> ERVLA:
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=backbone_cfg, **overrides), backbone)
    if randomize_dit:
        # a fresh AdaLN-zero DiT outputs v = 0 whatever it reads (so no gradient reaches the VLM either);
        # perturb it so the checks below can see a dependence when there is one
        with torch.no_grad():
            for p in model.dit.parameters():
                p.add_(0.05 * torch.randn_like(p))
    return model


def data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    actions, state = torch.randn(B, T, D, generator=g), torch.randn(B, D, generator=g)
    dims = torch.arange(D) < REAL_DIMS
    horizon = torch.tensor([[True] * T, [True] * (T - 1) + [False]])  # sample 1's episode ends early
    return actions, state, action_mask((B, T, D), dims, horizon)


def dit_velocity(model: ERVLA, batch, vlm_state, dit_state, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x, t = torch.randn(B, T, D, generator=g), torch.rand(B, generator=g)
    with torch.no_grad():
        out = model.backbone(batch, vlm_state, compute_lm_loss=False)
        return model.dit(x, t, dit_state, model.dit_context(out, batch["attention_mask"]))


CONTROL_EDITS = ["state", "action_queries", "score_query"]


@pytest.mark.parametrize("truncation", [True, False])
@pytest.mark.parametrize("edit", CONTROL_EDITS)
def test_knowledge_truncation_hides_the_control_query_turn(
    tiny_backbone, tiny_backbone_cfg, batch, truncation, edit
):
    model = make_model(tiny_backbone, tiny_backbone_cfg, knowledge_truncation=truncation).eval()
    _, state, _ = data()
    base = dit_velocity(model, batch, state, state)
    vlm_state = state
    with torch.no_grad():
        if edit == "state":  # the VLM's <state> embedding changes; the DiT's own state tokens do not
            vlm_state = state + 2.0
        elif edit == "action_queries":
            model.backbone.action_queries.add_(1.0)
        else:
            model.backbone.score_query.add_(1.0)
    moved = dit_velocity(model, batch, vlm_state, state)
    if truncation:
        torch.testing.assert_close(moved, base, atol=1e-6, rtol=0)
    else:
        assert (moved - base).abs().max() > 1e-4, "without truncation the DiT must see the control turn"


@pytest.mark.parametrize("truncation", [True, False])
def test_the_dit_reads_the_cot_with_or_without_truncation(
    tiny_backbone, tiny_backbone_cfg, tiny_processor, make_sample, truncation
):
    # the paper's semantic prefix is "images, instruction, and optional CoT" (its App. C): truncation cuts
    # the control-query turn after it, not the CoT, so two CoT texts of equal token length (same positions
    # for everything after them) must reach the DiT as two contexts
    model = make_model(tiny_backbone, tiny_backbone_cfg, knowledge_truncation=truncation).eval()
    words = ("left", "right", "up", "down", "back", "forward")
    cands = [f"movement: move {w} 3 cm, keep gripper open" for w in words]
    n = {t: len(tiny_processor.cot_ids(t)) for t in cands}
    texts = next((a, b) for a in cands for b in cands if a < b and n[a] == n[b])
    batches = [
        tiny_processor([make_sample(0, cot_text=t, force_cot=True)] * B, train=False, rng=random.Random(0))
        for t in texts
    ]
    assert torch.equal(batches[0]["prefix_len"], batches[1]["prefix_len"])
    _, state, _ = data()
    a, b = (dit_velocity(model, x, state, state) for x in batches)
    assert (a - b).abs().max() > 1e-4, "the CoT is part of the semantic prefix the DiT reads"


def _vlm_grads(model: ERVLA) -> dict[str, float]:
    return {
        n: 0.0 if p.grad is None else float(p.grad.abs().max())
        for n, p in model.backbone.named_parameters()
        if p.requires_grad
    }


@pytest.mark.parametrize("insulation", [True, False])
def test_knowledge_insulation_blocks_the_flow_gradient(tiny_backbone, tiny_backbone_cfg, batch, insulation):
    model = make_model(tiny_backbone, tiny_backbone_cfg, knowledge_insulation=insulation).train()
    actions, state, mask = data()
    losses = model(batch, state, actions, mask, generator=torch.Generator().manual_seed(0))
    losses["flow"].backward()
    grads = _vlm_grads(model)
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in model.dit.parameters())
    if insulation:
        assert all(g == 0.0 for g in grads.values()), {n: g for n, g in grads.items() if g}
    else:
        llm = [g for n, g in grads.items() if ".language_model." in n]
        vision = [g for n, g in grads.items() if ".visual." in n]
        assert llm and vision and max(llm) > 0 and max(vision) > 0  # end to end, images included
        # and truncation still keeps the control-token parameters out of the DiT's gradient
        for name in ("action_queries", "score_query", "state_proj.0.weight"):
            assert grads[name] == 0.0, name


def test_losses_are_weighted_masked_and_complete(tiny_backbone, tiny_backbone_cfg, batch):
    weights = {"vlm": 0.5, "flow": 2.0, "choice": 0.25, "score": 3.0}
    model = make_model(
        tiny_backbone, tiny_backbone_cfg, loss_weights=dataclasses.replace(tiny().loss_weights, **weights)
    )
    actions, state, mask = data()
    g = torch.Generator().manual_seed(3)
    noise, t = torch.randn(B, T, D, generator=g), torch.rand(B, generator=g)
    with torch.no_grad():
        losses = model(batch, state, actions, mask, noise=noise, t=t)
        assert tuple(losses) == LOSS_KEYS and all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
        assert losses["vlm"] > 0 and losses["choice"] > 0 and losses["score"] > 0
        total = sum(w * losses[k] for k, w in weights.items())
        torch.testing.assert_close(losses["loss"], total)
        padded_dims = ~mask.any(dim=1, keepdim=True).expand_as(mask)
        junk = actions.clone()
        junk[padded_dims] = 100.0  # padding of the action width: invisible to every loss and to the DiT
        for k, v in model(batch, state, junk, mask, noise=noise, t=t).items():
            torch.testing.assert_close(v, losses[k], msg=f"padded dims leaked into {k}")
        junk = actions.clone()
        junk[~mask & ~padded_dims] = 100.0  # steps past the episode end: DiT input, never a target
        moved = model(batch, state, junk, mask, noise=noise, t=t)
        for k in ("vlm", "choice", "score"):
            torch.testing.assert_close(moved[k], losses[k], msg=f"padded steps leaked into {k}")


ABLATIONS = {
    "full": {},
    "no_choice": {"choice": False},
    "no_choice_insulated": {"choice": False, "knowledge_insulation": True},
    "choice_no_truncation": {"knowledge_truncation": False},
}


@pytest.mark.parametrize("ablation", list(ABLATIONS))
def test_every_trainable_parameter_is_in_the_graph(tiny_backbone, tiny_backbone_cfg, batch, ablation):
    # what DDP needs without find_unused_parameters: each trainable parameter gets a gradient tensor
    # (with truncation the control-query parameters get exact zeros: the cache slice still covers them)
    model = make_model(tiny_backbone, tiny_backbone_cfg, randomize_dit=False, **ABLATIONS[ablation]).train()
    actions, state, mask = data()
    model(batch, state, actions, mask, generator=torch.Generator().manual_seed(0))["loss"].backward()
    unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not unused, unused


def test_no_choice_ablation_has_no_choice_parameters(tiny_backbone, tiny_backbone_cfg, batch):
    model = make_model(tiny_backbone, tiny_backbone_cfg, choice=False)
    assert model.choice_head is None
    actions, state, mask = data()
    losses = model(batch, state, actions, mask, generator=torch.Generator().manual_seed(0))
    assert float(losses["choice"]) == 0.0 and float(losses["score"]) == 0.0
    assert "choice_actions" not in model.predict(batch, state, generator=torch.Generator().manual_seed(0))


def test_cot_switch_removes_all_cot_supervision(tiny_processor, make_sample):
    off = tiny(cot=False)
    assert off.processor_config().p_cot == 0.0 and tiny().processor_config().p_cot == 0.5
    proc = type(tiny_processor)(
        tiny_processor.tokenizer, tiny_processor.image_processor, off.processor_config(), T
    )
    out = proc([make_sample(i) for i in range(8)], train=True, rng=random.Random(0))
    assert not out["cot_mask"].any() and bool((out["labels"] == -100).all())


def test_sampling_encodes_the_prefix_once_and_is_seeded(tiny_backbone, tiny_backbone_cfg, batch):
    model = make_model(tiny_backbone, tiny_backbone_cfg).eval()
    calls = {"backbone": 0, "dit": 0}
    hooks = [
        model.backbone.register_forward_hook(lambda *_: calls.__setitem__("backbone", calls["backbone"] + 1)),
        model.dit.register_forward_hook(lambda *_: calls.__setitem__("dit", calls["dit"] + 1)),
    ]
    _, state, _ = data()
    a = model.sample_actions(batch, state, num_steps=7, generator=torch.Generator().manual_seed(5))
    assert calls == {"backbone": 1, "dit": 7}
    for h in hooks:
        h.remove()
    assert a.shape == (B, T, D) and torch.isfinite(a).all()
    b = model.sample_actions(batch, state, num_steps=7, generator=torch.Generator().manual_seed(5))
    c = model.sample_actions(batch, state, num_steps=7, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    pred = model.predict(batch, state, num_steps=7, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(pred["actions"], a)
    assert pred["candidates"].shape == (B, 5, T, D) and pred["choice_actions"].shape == (B, T, D)
    dims = torch.arange(D) < REAL_DIMS
    pred = model.predict(batch, state, dim_mask=dims, generator=torch.Generator().manual_seed(5))
    assert torch.all(pred["actions"][..., ~dims] == 0) and torch.all(pred["choice_actions"][..., ~dims] == 0)
    assert torch.all(pred["actions"][..., dims] != 0)


def test_save_load_gives_identical_actions(tiny_backbone, tiny_backbone_cfg, batch, tmp_path):
    model = make_model(tiny_backbone, tiny_backbone_cfg).eval()
    _, state, _ = data()
    before = model.sample_actions(batch, state, generator=torch.Generator().manual_seed(9))
    model.save_pretrained(tmp_path / "ckpt")
    loaded = ERVLA.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.cfg.choice == model.cfg.choice and loaded.cfg.dit == model.cfg.dit
    after = loaded.sample_actions(batch, state, generator=torch.Generator().manual_seed(9))
    assert torch.equal(before, after)


@pytest.mark.slow
def test_tiny_model_overfits_one_batch(tiny_backbone, tiny_backbone_cfg, tiny_processor, make_sample):
    # one fixed batch (both samples with CoT so L_vlm is live); fresh noise and t every step, so the flow
    # loss has to learn the velocity field, not one point; evaluated on fixed draws before and after
    small = {"cam0": (32, 32), "cam1": (32, 32)}  # short sequences keep the 500 steps fast
    samples = [
        make_sample(
            0, force_cot=True, sizes=small, cot_text="subtask: approach stove knob\nmovement: move left"
        ),
        make_sample(1, force_cot=True, sizes=small, cot_text="subtask: open the drawer\nmovement: pull back"),
    ]
    batch = tiny_processor(samples, train=True, rng=random.Random(0))
    model = make_model(tiny_backbone, tiny_backbone_cfg, randomize_dit=False).train()
    actions, state, mask = data()
    steps = 500
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def evaluate() -> dict[str, float]:
        with torch.no_grad():
            runs = [
                model(batch, state, actions, mask, generator=torch.Generator().manual_seed(100 + s))
                for s in range(8)
            ]
        return {k: sum(float(r[k]) for r in runs) / len(runs) for k in LOSS_KEYS}

    start = evaluate()
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        losses = model(batch, state, actions, mask, generator=g)
        opt.zero_grad()
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
    end = evaluate()
    for k in ("vlm", "flow", "choice", "score"):
        assert end[k] < start[k] / 10, f"{k}: {start[k]:.4f} -> {end[k]:.4f}"
    model.eval()
    dims = mask.any(dim=1)  # the training batch's real dims, as the policy passes them
    sampled = model.sample_actions(batch, state, dim_mask=dims, generator=torch.Generator().manual_seed(0))
    err = float(((sampled - actions).abs() * mask).sum() / mask.sum())
    assert err < 0.2, f"sampled chunk MAE {err:.3f} (an untrained model gives ~0.8; trained ~0.04)"


def test_presets_mirror_the_paper():
    cfg = get_preset("pretrain-mixture")
    assert cfg.backbone.model_id == "Qwen/Qwen3-VL-4B-Instruct"
    assert (cfg.horizon, cfg.action_dim, cfg.backbone.state_dim) == (30, 60, 60)
    assert (cfg.choice_head.num_choices, cfg.dit.num_layers, cfg.processor.p_cot) == (5, 36, 0.5)
    assert cfg.choice and cfg.knowledge_truncation and not cfg.knowledge_insulation and cfg.cot
    # on Qwen3-VL-4B's cache (36 layers, 8 KV heads x 128) the DiT maps layers 1:1 and needs no projection
    with torch.device("meta"):
        dit = ActionDiT(cfg.dit, 60, 60, 30, vlm_num_layers=36, vlm_num_kv_heads=8, vlm_head_dim=128)
    assert dit.layer_map == list(range(36)) and not dit.project_kv
    ablation = get_preset("pretrain-mixture", choice=False, knowledge_insulation=True)
    assert not ablation.choice and ablation.knowledge_insulation
    with pytest.raises(ValueError, match="unknown model preset"):
        get_preset("huge")


def test_config_round_trip_and_errors(tmp_path):
    cfg = tiny(knowledge_truncation=False)
    cfg.save(tmp_path / "c.json")
    assert ERVLAConfig.load(tmp_path / "c.json") == cfg
    bad = cfg.to_dict()
    bad["dit"]["widht"] = 3
    with pytest.raises(ValueError, match="widht"):
        ERVLAConfig.from_dict(bad)


def test_backbone_and_config_must_agree(tiny_backbone, tiny_backbone_cfg):
    with pytest.raises(ValueError, match="action_horizon"):
        ERVLA(tiny(backbone=dataclasses.replace(tiny_backbone_cfg, action_horizon=5)), tiny_backbone)
