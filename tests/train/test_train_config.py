"""TrainConfig presets mirror appendix C; ablations are one flag; JSON round trip; CLI args resolve."""

from __future__ import annotations

import dataclasses
import itertools
import re

import pytest

from ervla.train.build import lr_lambda
from ervla.train.cli import TrainArgs, resolve_config
from ervla.train.config import ABLATIONS, TRAIN_PRESETS, TrainConfig, apply_overrides, get_train_preset


def test_pretrain_preset_is_the_paper_table():
    c = get_train_preset("pretrain-mixture")
    assert (c.steps, c.batch_size, c.optim.lr, c.optim.warmup_steps, c.optim.grad_clip) == (
        120_000, 64, 5e-5, 2000, 1.0,
    )  # fmt: skip
    assert (c.optim.betas, c.optim.weight_decay, c.mixed_precision) == ((0.9, 0.95), 0.1, "bf16")
    assert (c.checkpoint.every, c.val.every, c.distributed) == (20_000, 10_000, "deepspeed-zero2")
    assert (c.model.horizon, c.model.action_dim, c.model.choice_head.num_choices, c.model.dit.num_layers) == (
        30, 60, 5, 36,
    )  # fmt: skip
    assert c.model.processor.p_cot == 0.5 and c.model.processor.max_image_pixels == 90_000
    weights = {e.name: e.weight for e in c.data.corpora}
    robots = {"agibot": 0.518, "droid": 0.180, "fractal": 0.120, "bridge": 0.100, "molmoact": 0.082}
    assert weights == {**robots, "ecot-vqa": 0.05}  # + the auxiliary VQA (issue 26 item 6)
    assert {e.name for e in c.data.val_corpora} == set(robots)  # validation measures actions


def test_post_training_presets():
    lib, vla = get_train_preset("libero-post"), get_train_preset("vlabench-post")
    assert lib.model.horizon == lib.sample_config().horizon == 10 and len(lib.data.corpora) == 4
    assert not lib.data.sample.delta.enabled and lib.checkpoint.every == 10_000
    assert vla.data.sample.use_ideal_length and vla.data.sample.delta.wrap_dims == (3, 4, 5)


@pytest.mark.parametrize("name", sorted(TRAIN_PRESETS))
def test_only_the_cpu_learning_recipe_clips_its_targets(name):
    """The paper trains on plain z-scores: its presets must not inherit learn-cpu's target clip (5 std,
    measured against its rare wrist-limit outliers, docs/results/learning.md)."""
    clip = get_train_preset(name).sample_config().target_clip
    assert clip == (5.0 if name == "learn-cpu" else 0.0)
    assert get_train_preset("learn-cpu", ["data.sample.target_clip=0"]).sample_config().target_clip == 0.0


@pytest.mark.parametrize("name", sorted(TRAIN_PRESETS))
def test_the_data_config_is_created_from_the_model_config(name):
    """Horizon, width and views are the model's, read once: no preset restates them, and changing the
    model's alone changes what the loader builds (before, a new model.backbone.action_horizon or
    model.action_dim without the matching data.sample copy was a ValueError). The image cap has no copy in
    the data config at all (the processor resizes; it was mirrored as augment.max_pixels)."""
    cfg = get_train_preset(name)
    s = cfg.data.sample
    assert (s.horizon, s.width) == (None, None)
    got = cfg.sample_config()
    assert (got.horizon, got.width) == (cfg.model.horizon, cfg.model.action_dim)
    assert "max_pixels" not in dataclasses.asdict(got.augment) and "max_pixels" not in cfg.to_json()
    assert got.views == (s.views if s.views is not None else cfg.model.processor.views)
    other = apply_overrides(
        cfg, [f"model.backbone.action_horizon={cfg.model.horizon + 3}", "model.action_dim=32"]
    )
    assert (other.sample_config().horizon, other.sample_config().width) == (cfg.model.horizon + 3, 32)


def test_a_config_written_with_the_sample_copies_still_loads_and_a_contradiction_names_both_fields():
    """train_config.json files written before the derivation hold data.sample.horizon / width: equal to the
    model's they load (and train alike); different, the error names both fields and the fix."""
    import json

    cfg = get_train_preset("debug-cpu")
    d = json.loads(cfg.to_json())
    d["data"]["sample"] |= {"horizon": cfg.model.horizon, "width": cfg.model.action_dim}
    old = TrainConfig.from_dict(d)
    assert old.sample_config() == cfg.sample_config()
    d["data"]["sample"]["horizon"] = cfg.model.horizon + 1
    with pytest.raises(ValueError, match=r"data\.sample\.horizon=\d+ != model\.backbone\.action_horizon=\d+"):
        TrainConfig.from_dict(d)
    with pytest.raises(
        ValueError, match=r"data\.sample\.width=7 != model\.action_dim=60; set only model\.action_dim"
    ):
        apply_overrides(get_train_preset("libero-post"), ["data.sample.width=7"])


def test_a_config_written_with_the_cap_copy_still_loads_and_a_contradiction_names_both_fields():
    """train_config.json files written before the processor owned the resize hold
    data.sample.augment.max_pixels (the cap's mirror, or None): such a file loads as the same config; one
    whose copy contradicts model.processor.max_image_pixels is refused naming both."""
    import json

    cfg = get_train_preset("learn-cpu")
    cap = cfg.model.processor.max_image_pixels
    for copy in (None, cap):
        d = json.loads(cfg.to_json())
        d["data"]["sample"]["augment"]["max_pixels"] = copy
        assert TrainConfig.from_dict(d) == cfg
    d["data"]["sample"]["augment"]["max_pixels"] = cap // 4
    with pytest.raises(
        ValueError, match=rf"augment\.max_pixels={cap // 4} != model\.processor\.max_image_pixels={cap}"
    ):
        TrainConfig.from_dict(d)


@pytest.mark.parametrize("name", sorted(TRAIN_PRESETS))
def test_every_preset_round_trips_through_json(name):
    import json

    cfg = get_train_preset(name)
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_ablations_are_one_flag():
    base = get_train_preset("libero-post")
    assert get_train_preset("libero-post", ablation="no-choice").model.choice is False
    assert get_train_preset("libero-post", ablation="no-truncation").model.knowledge_truncation is False
    ins = get_train_preset("libero-post", ablation="no-choice-insulation").model
    assert not ins.choice and ins.knowledge_insulation
    assert get_train_preset("libero-post", ablation="full") == base and set(ABLATIONS) >= {"no-cot"}
    c = apply_overrides(
        base, ["model.processor.p_cot=0.0", "optim.lr=1e-4", "data.sample.delta.wrap_dims=[]"]
    )
    assert (c.model.processor.p_cot, c.optim.lr) == (0.0, 1e-4)
    with pytest.raises(ValueError, match="has no field 'choise'"):
        apply_overrides(base, ["model.choise=false"])
    with pytest.raises(ValueError, match="horizon"):
        apply_overrides(base, ["data.sample.horizon=5"])


def test_schedule_warms_up_then_decays_to_min_lr():
    c = get_train_preset("debug-cpu")
    f = lr_lambda(c)
    assert f(0) == pytest.approx(1 / c.optim.warmup_steps) and f(c.optim.warmup_steps - 1) == 1.0
    assert f(c.steps) == pytest.approx(c.optim.min_lr / c.optim.lr)
    vals = [f(s) for s in range(c.optim.warmup_steps, c.steps + 1)]
    assert all(a >= b for a, b in itertools.pairwise(vals))


def test_cli_args_resolve():
    cfg = resolve_config(TrainArgs(preset="debug-cpu", corpus=("a/x", "b/y"), steps=3, output_dir="o",
                                   set=("model.choice=false",)))  # fmt: skip
    assert [e.name for e in cfg.data.corpora] == ["x", "y"] and cfg.steps == 3 and not cfg.model.choice
    with pytest.raises(ValueError, match="not divisible"):
        TrainConfig(batch_size=3, grad_accum=2)


# ---- typed --set overrides (issue 15 item 2; issue 9: data.corpora JSON, repeated --set) ----


def test_set_values_are_parsed_by_field_type():
    c = apply_overrides(
        get_train_preset("debug-cpu"),
        [
            "model.choice=False",  # was the truthy string 'False'
            "optim.lr=1e-4",
            "steps=7",
            "log.wandb=yes",
            "model.processor.cot_fields=plan,movement",
            "optim.betas=[0.8, 0.9]",
            "val.num_steps=null",
            "data.sample.truncation=repeat",
            "output_dir=runs/x",
        ],
    )
    assert c.model.choice is False and c.log.wandb is True
    assert (c.optim.lr, c.steps, c.optim.betas, c.val.num_steps) == (1e-4, 7, (0.8, 0.9), None)
    assert c.model.processor.cot_fields == ("plan", "movement") and c.data.sample.truncation == "repeat"
    assert c.output_dir == "runs/x" and isinstance(c.steps, int) and isinstance(c.optim.lr, float)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lr=1e-4x", "--set optim.lr=1e-4x: expected float, got '1e-4x'"),
        ("steps=1.5", "--set steps=1.5: expected int, got '1.5'"),
        ("model.choice=maybe", "--set model.choice=maybe: expected bool, got 'maybe' (write true or false)"),
        ("data.sample.truncation=cut", "--set data.sample.truncation=cut: expected one of 'pad', 'repeat'"),
        ("optim.betas=[0.9]", "optim.betas=[0.9]: expected tuple[float, float] (a JSON list), got [0.9]"),
        ("val.num_steps=ten", "--set val.num_steps=ten: expected int | None, got 'ten'"),
        ('data.corpora=[{"name":"d"}]', "CorpusEntry needs field(s) ['path']"),
        ("model.dit=3", "names a whole section; set one of its fields instead"),
        ("data.row_group_cache_mib=-1", "data.row_group_cache_mib=-1.0; use MiB >= 0 (0 = keep one group)"),
    ],
)
def test_bad_set_value_names_key_value_and_type(override, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        apply_overrides(get_train_preset("debug-cpu"), [override])


def test_set_data_corpora_json_builds_corpus_entries():
    # documented in train/cli.py; crashed with "'dict' object has no attribute 'path'"
    args = TrainArgs(set=(('data.corpora=[{"name":"d","path":"runs/c","weight":2}]',),))
    (entry,) = resolve_config(args).data.corpora
    assert (entry.name, entry.path, entry.weight) == ("d", "runs/c", 2.0)
    assert type(entry).__name__ == "CorpusEntry"


def test_repeated_set_flags_all_apply():
    import tyro

    argv = ["--set", "model.choice=false", "optim.lr=1e-4", "--set", "steps=3", "--set", "optim.lr=2e-4"]
    cfg = resolve_config(tyro.cli(TrainArgs, args=argv))
    assert (cfg.model.choice, cfg.steps, cfg.optim.lr) == (False, 3, 2e-4)  # later ones win


def test_the_row_group_cache_budget_is_split_over_the_corpora(tiny_backbone_dir, tmp_path, monkeypatch):
    """One budget per loader process: each of n corpora keeps data.row_group_cache_mib / n."""
    import ervla.train.build as build
    import ervla.train.trainer as trainer

    opened = []
    monkeypatch.setattr(build, "open_corpus", lambda url, mib: opened.append(mib) or 1 / 0)
    cfg = apply_overrides(
        get_train_preset("debug-cpu"),
        ['data.corpora=[{"name":"a","path":"x"},{"name":"b","path":"y"}]', "data.row_group_cache_mib=300",
         f"output_dir={tmp_path}", f"model.backbone.model_id={tiny_backbone_dir}"],
    )  # fmt: skip
    with pytest.raises(ZeroDivisionError):
        trainer.Trainer(cfg)
    assert opened == [150.0]


def test_an_override_of_a_moved_field_names_its_new_home():
    """The image cap left the data config (one resize, one cap): `--set data.sample.augment.max_pixels`
    says where it lives now instead of a bare unknown-field error."""
    with pytest.raises(
        ValueError, match=r"augment\.max_pixels: the field moved; set model\.processor\.max_image_pixels"
    ):
        get_train_preset("learn-cpu", ["data.sample.augment.max_pixels=4096"])
    assert (
        get_train_preset(
            "learn-cpu", ["model.processor.max_image_pixels=4096"]
        ).model.processor.max_image_pixels
        == 4096
    )
