"""Post-training from a pre-trained ERVLA (issue 26 item 6): `ervla train --init-from CHECKPOINT` carries the
backbone (with its added tokens), the DiT and the choice head across a horizon change, strictly; the
optimizer and step start fresh. Before, a post-training run could only start from the base VLM with fresh
heads (the backbone refused a horizon change), which is the paper's no-pre-training setting."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from ervla.cli import main

TASK = "clearing/basic/empty_can"
PX = 32
PRE_T, POST_T = 6, 4  # the pre-training horizon and the post-training one (the paper: 30 -> 10)
QUICK = ["--episodes", "1", "--max-steps", "6", "--image-size", "24", "24", "--no-progress"]


def _flags(tiny_backbone_dir: Path, corpus: Path, out: Path) -> list[str]:
    """`ervla train` flags of a post-training run: debug-cpu (horizon POST_T) on the simulator corpus."""
    return [
        "--preset", "debug-cpu", "--corpus", str(corpus), "--output-dir", str(out), "--steps", "2",
        "--set", *_sets(tiny_backbone_dir),
    ]  # fmt: skip


def _sets(tiny_backbone_dir: Path) -> list[str]:
    return [
        f"model.backbone.model_id={tiny_backbone_dir}", f"model.processor.max_image_pixels={PX * PX}",
        'model.processor.views=["front"]', "val.every=0", "checkpoint.every=2", "log.tensorboard=false",
        "log.progress=false",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def pretrained(tiny_backbone_dir, tmp_path_factory):
    """A simulator corpus (widths the tabletop evaluates) and a 'pre-training' run at horizon PRE_T."""
    import ervla.envs.tabletop as sim
    from ervla.data.corpus import write_corpus
    from ervla.envs.tabletop.record import RecordConfig, rollout_expert
    from ervla.train.config import CorpusEntry, apply_overrides, debug_cpu
    from ervla.train.trainer import Trainer

    root = tmp_path_factory.mktemp("init_from")
    env = sim.make(TASK, layout_spread=0.0, cameras=("front",), image_size=(PX, PX))
    ep, _ = rollout_expert(env, 0, expert_seed=3, config=RecordConfig(boxes=False, max_steps=12))
    corpus = Path(write_corpus([ep], str(root / "corpus"), "sim"))
    cfg = apply_overrides(debug_cpu(), [*_sets(tiny_backbone_dir), f"output_dir={root / 'pre'}", "steps=2"])
    model = replace(cfg.model, backbone=replace(cfg.model.backbone, action_horizon=PRE_T))
    data = replace(cfg.data, corpora=(CorpusEntry("sim", str(corpus), 1.0),),
                   sample=replace(cfg.data.sample, horizon=PRE_T))  # fmt: skip
    Trainer(replace(cfg, model=model, data=data)).fit()
    return root, corpus, root / "pre" / "checkpoints" / "step-00000002"


def _post_config(tiny_backbone_dir, corpus, out, pre, horizon=POST_T):
    from ervla.train.cli import TrainArgs, resolve_config

    args = TrainArgs(corpus=(str(corpus),), output_dir=str(out), steps=2,
                     set=(tuple(_sets(tiny_backbone_dir)),), init_from=str(pre))  # fmt: skip
    cfg = resolve_config(args)
    if horizon != POST_T:  # both horizons at once (one --set at a time would fail the equality check)
        model = replace(cfg.model, backbone=replace(cfg.model.backbone, action_horizon=horizon))
        cfg = replace(
            cfg, model=model, data=replace(cfg.data, sample=replace(cfg.data.sample, horizon=horizon))
        )
    return cfg


def test_pretrain_init_from_posttrain_eval_end_to_end(pretrained, tiny_backbone_dir, tmp_path, caplog):
    root, corpus, pre = pretrained
    post = tmp_path / "post"
    argv = ["train", *_flags(tiny_backbone_dir, corpus, post), "--init-from", str(root / "pre")]
    with caplog.at_level(logging.INFO):
        assert main(argv) == 0
    assert "not a resume" in caplog.text and f"horizon {PRE_T} -> {POST_T}" in caplog.text
    ckpt = post / "checkpoints" / "step-00000002"
    state = json.loads((ckpt / "train_state" / "trainer.json").read_text())
    rec = state["init_from"]
    assert rec["path"] == str(pre) and rec["horizon"] == [PRE_T, POST_T] and rec["fingerprint"]
    assert rec["dropped"] == [f"action_queries (steps {POST_T}..{PRE_T - 1})", "dit.pos (steps 4..5)"]
    assert json.loads((ckpt / "train_config.json").read_text())["init_from"] == str(root / "pre")
    # the post-trained checkpoint is a policy of the new horizon, and evaluates
    assert json.loads((ckpt / "ervla_config.json").read_text())["backbone"]["action_horizon"] == POST_T
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(post), "--tasks", TASK, *QUICK, "--references", "",
                 "--out", str(out)]) == 0  # fmt: skip
    assert (out / "report.json").is_file()


def test_the_posttraining_model_starts_from_the_pretrained_weights(pretrained, tiny_backbone_dir, tmp_path):
    from ervla.model.ervla.model import ERVLA
    from ervla.train.trainer import Trainer

    _, corpus, pre = pretrained
    cfg = _post_config(tiny_backbone_dir, corpus, tmp_path / "post", pre)
    trainer = Trainer(cfg)  # before the first step
    assert trainer.start_step == 0 and not trainer.optimizer.state_dict()["state"]  # a fresh optimizer
    new = trainer.unwrapped.state_dict()
    old = ERVLA.from_pretrained(pre, torch_dtype="float32").state_dict()
    assert set(new) == set(old)
    ns = cfg.model.dit.num_state_tokens
    for k, v in old.items():
        if k == "backbone.action_queries":  # (T, H): the first POST_T steps
            assert torch.equal(new[k], v[:POST_T]), k
        elif k == "dit.pos":  # (1, 1 + ns + T, H): sink, state, then the first POST_T steps
            assert torch.equal(new[k], v[:, : 1 + ns + POST_T]), k
        else:
            assert torch.equal(new[k], v), k
    assert any("vlm" in k for k in old) and any(k.startswith("choice_head.") for k in old)


def test_a_longer_horizon_keeps_the_pretrained_steps_and_starts_the_new_ones_fresh(
    pretrained, tiny_backbone_dir, tmp_path
):
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import action_query_token
    from ervla.train.init_from import init_from_checkpoint

    _, corpus, pre = pretrained
    cfg = _post_config(tiny_backbone_dir, corpus, tmp_path / "post", pre, horizon=PRE_T + 2)
    model, rec = init_from_checkpoint(pre, cfg.model)
    old = ERVLA.from_pretrained(pre, torch_dtype="float32")
    q_new, q_old = model.backbone.action_queries, old.backbone.action_queries
    assert q_new.shape[0] == PRE_T + 2 and torch.equal(q_new[:PRE_T], q_old)
    assert not torch.equal(q_new[PRE_T:], torch.zeros_like(q_new[PRE_T:]))  # initialized, not zeros
    assert model.backbone.tokenizer.convert_tokens_to_ids(action_query_token(PRE_T + 1)) != (
        model.backbone.tokenizer.unk_token_id
    )
    assert rec["reinitialized"] == [f"action_queries (steps {PRE_T}..{PRE_T + 1})", "dit.pos (steps 6..7)"]
    assert torch.equal(model.dit.pos[:, : 2 + PRE_T], old.dit.pos)


def _action_dim_7(cfg):
    return replace(cfg, model=replace(cfg.model, action_dim=7),
                   data=replace(cfg.data, sample=replace(cfg.data.sample, width=7)))  # fmt: skip


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_action_dim_7, r"model\.action_dim=7 \(the checkpoint: 60\)"),
        (lambda c: replace(c, model=replace(c.model, choice=False)),
         r"model\.choice=False \(the checkpoint: True\)"),
        (lambda c: replace(c, model=replace(c.model, dit=replace(c.model.dit, num_layers=3))),
         r"model\.dit\.num_layers=3 \(the checkpoint: 2\)"),
    ],
    ids=["action_dim", "choice", "dit"],
)  # fmt: skip
def test_a_checkpoint_that_does_not_fit_the_run_is_refused_by_name(
    pretrained, tiny_backbone_dir, tmp_path, change, message
):
    from ervla.train.trainer import Trainer

    _, corpus, pre = pretrained
    cfg = change(_post_config(tiny_backbone_dir, corpus, tmp_path / "post", pre))
    with pytest.raises(ValueError, match=message):
        Trainer(cfg)


def test_another_backbone_family_is_refused_by_name_before_any_model_loads(
    pretrained, tiny_backbone_dir, tmp_path, caplog
):
    from ervla.model.vlm.tiny import build_tiny_family

    _, corpus, pre = pretrained
    other = build_tiny_family(tmp_path / "qwen25", "qwen2_5_vl")
    argv = ["train", *_flags(other, corpus, tmp_path / "post"), "--init-from", str(pre)]
    assert main(argv) != 0
    assert "is another backbone than the one in --init-from" in caplog.text
    assert "model_type qwen2_5_vl vs qwen3_vl" in caplog.text
    assert not (tmp_path / "post" / "checkpoints").exists()


def test_init_from_with_resume_is_refused(pretrained, tmp_path):
    from ervla.train.cli import TrainArgs, resolve_config

    with pytest.raises(ValueError, match="starts a new one from pre-trained weights; give one"):
        resolve_config(TrainArgs(resume="latest", init_from=str(pretrained[2]), output_dir=str(tmp_path)))


def test_resuming_an_init_from_run_keeps_its_record(pretrained, tiny_backbone_dir, tmp_path):
    from ervla.train.trainer import Trainer

    _, corpus, pre = pretrained
    cfg = _post_config(tiny_backbone_dir, corpus, tmp_path / "post", pre)
    cfg = replace(cfg, steps=1, checkpoint=replace(cfg.checkpoint, every=1))
    Trainer(cfg).fit()
    resumed = Trainer(replace(cfg, steps=2), resume="latest")
    assert resumed.start_step == 1 and resumed.init_record["path"] == str(pre)


def test_init_from_into_its_own_run_folder_is_refused(pretrained, tiny_backbone_dir):
    """Attack: a new run written into the pre-trained run's folder restarts at step 0, so keep_last would
    prune the new checkpoints (the pre-trained ones have higher step numbers) and `latest` mix the runs."""
    from ervla.train.trainer import Trainer

    root, corpus, pre = pretrained
    cfg = _post_config(tiny_backbone_dir, corpus, root / "pre", pre)
    with pytest.raises(ValueError, match=r"lies inside output_dir .*give another --output-dir"):
        Trainer(cfg)
    assert pre.is_dir()
