"""`ervla eval` as a user meets it: one-line errors with exit code 2, no overwriting, a cost estimate,
references in the report and the plot, and `--head choice` acting with the choice head."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from PIL import Image

from ervla.cli import main
from ervla.eval import load_report

CAN = "clearing/basic/empty_can"
QUICK = ["--episodes", "1", "--max-steps", "6", "--image-size", "24", "24", "--no-progress"]


def _errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--expert", "--tasks", "drawr"],
         "--tasks 'drawr' is not a task: did you mean 'drawer'? use 'all', a family (drawer, clearing), "
         "'<family>/<tier>' (tiers basic, distractors, semantic, long_horizon) or a task id "
         "(`ervla sim tasks` lists them)"),
        (["--expert", "--tasks", "drawer/basics"],
         "--tasks 'drawer/basics' is not a task: did you mean 'drawer/basic'? use 'all', a family (drawer, "
         "clearing), '<family>/<tier>' (tiers basic, distractors, semantic, long_horizon) or a task id "
         "(`ervla sim tasks` lists them)"),
        (["--expert", "--max-steps", "abc"],
         "--max-steps 'abc' is not a step count; use a number of steps like 400, or per tier like "
         "basic=300,long_horizon=900"),
        (["--expert", "--mode", "cot"],
         "--mode cot applies to a checkpoint; the scripted expert (--expert) reads simulator state and has "
         "no reasoning mode: drop --mode or evaluate --checkpoint PATH"),
        (["--expert", "--head", "choice"], "--head choice applies to a checkpoint; drop it with --expert"),
        (["--expert", "--noise-scale", "0"],
         "--noise-scale 0.0 applies to a checkpoint; drop it with --expert"),
        (["--expert", "--episodes", "0"], "--episodes 0: use an integer >= 1"),
        (["--expert", "--cameras", "top"],
         "--cameras 'top': unknown views ['top']; use 'auto' or of ('front', 'side', 'wrist')"),
        (["--expert", "--references", "oracle"],
         "--references oracle: unknown; use some of expert,random or ''"),
        ([], "give exactly one of --checkpoint PATH or --expert"),
    ],
)  # fmt: skip
def test_user_mistakes_are_one_line_errors(argv, message, caplog, tmp_path):
    assert main(["eval", *argv, "--out", str(tmp_path / "o")]) == 2
    assert _errors(caplog) == [message]
    assert not (tmp_path / "o").exists()  # refused before any work


def test_bad_int_names_the_flag(capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", "--expert", "--episodes", "abc"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--episodes" in err and "Traceback" not in err


def test_runs_get_their_own_folder_and_out_is_not_overwritten(tmp_path, monkeypatch, caplog):
    import ervla.eval.args as eval_args

    monkeypatch.setattr(eval_args, "DEFAULT_OUT_ROOT", tmp_path / "runs")
    argv = ["eval", "--expert", "--tasks", CAN, *QUICK, "--references", ""]
    assert main(argv) == 0 and main(argv) == 0
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 2 and all((r / "report.json").is_file() for r in runs)
    assert all(r.name.startswith("expert-") for r in runs)
    out = tmp_path / "mine"
    assert main([*argv, "--out", str(out)]) == 0
    caplog.clear()
    assert main([*argv, "--out", str(out)]) == 2
    assert _errors(caplog) == [
        f"--out {out} already holds report.json from an earlier run; pass --overwrite to replace it, or "
        f"leave --out out to get a new folder under {tmp_path / 'runs'}/"
    ]
    assert main([*argv, "--out", str(out), "--overwrite"]) == 0


def test_report_and_plot_show_references_budget_and_perturbations(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    argv = ["eval", "--expert", "--tasks", CAN, "--episodes", "1",
            "--max-steps", "basic=240", "--perturbations", "none;robot_init=1", "--no-progress",
            "--references", "random", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 0
    assert any(m.startswith("cost estimate: 2 episodes, at most 480 steps") for m in caplog.messages)
    rep = load_report(tmp_path)
    assert set(rep["references"]) == {"random"}
    ref = rep["references"]["random"]
    key = [(r["task_id"], r["seed"], r["perturbations"], r["budget"]) for r in rep["records"]]
    assert [(r["task_id"], r["seed"], r["perturbations"], r["budget"]) for r in ref["records"]] == key
    assert all(b == 240 for *_, b in key)
    assert rep["summary"]["overall"]["success_rate"] == 1.0 and ref["summary"]["overall"]["success_rate"] == 0
    assert list(rep["summary"]["by_perturbation"]) == ["none", "robot_init=1"]
    assert rep["stops"]["success"] == 2
    img = Image.open(tmp_path / "sr_ps_by_tier.png").convert("RGB")
    assert img.width >= 860 and img.height > 500  # two panels: tiers and perturbations
    px = np.asarray(img).reshape(-1, 3)
    for colour in ((59, 111, 182), (227, 146, 58), (150, 150, 150)):  # SR, PS, random-reference line
        assert (px == colour).all(axis=1).sum() > 50


def test_checkpoint_default_references_include_the_expert(tiny_policy_dir, tmp_path):
    argv = ["eval", "--checkpoint", str(tiny_policy_dir), "--tasks", CAN, *QUICK, "--out", str(tmp_path)]
    assert main(argv) == 0
    rep = load_report(tmp_path)
    assert set(rep["references"]) == {"expert", "random"}
    assert rep["config"]["cameras"] == ["front"]  # the policy's own views, from its processor
    assert rep["records"][0]["budget"] == 6


def test_head_choice_executes_the_choice_heads_chunk(tiny_policy_dir, tmp_path, monkeypatch):
    from ervla.envs.tabletop.env import TabletopEnv
    from ervla.model.ervla.model import ERVLA
    from ervla.policy import ErvlaPolicy

    loaded, preds, sent = [], [], []
    orig_load, orig_predict, orig_step = ErvlaPolicy.load.__func__, ERVLA.predict, TabletopEnv.step

    def load(cls, *a, **k):
        loaded.append(orig_load(cls, *a, **k))
        return loaded[-1]

    def predict(self, *a, **k):
        preds.append(orig_predict(self, *a, **k))
        return preds[-1]

    monkeypatch.setattr(ErvlaPolicy, "load", classmethod(load))
    monkeypatch.setattr(ERVLA, "predict", predict)
    monkeypatch.setattr(TabletopEnv, "step", lambda self, a: sent.append(np.array(a)) or orig_step(self, a))
    argv = ["eval", "--checkpoint", str(tiny_policy_dir), "--tasks", CAN, *QUICK, "--references", "",
            "--stall-steps", "0", "--head", "choice", "--noise-scale", "0.5",
            "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 0
    (pol,) = loaded
    assert pol.cfg.head == "choice" and pol.cfg.noise_scale == 0.5
    out = preds[-1]  # the last query of the run (estimate probe queries come first)
    state = np.zeros(pol.model.cfg.backbone.state_dim)  # no deltas in this policy: the state is unused
    choice = pol._guard_chunk(out["choice_actions"][0].float().numpy(), state)[0]
    flow = pol._guard_chunk(out["actions"][0].float().numpy(), state)[0]
    assert not np.allclose(choice, flow)
    # 6 steps of 4-action chunks: the last query's chunk executed its first 2 actions, the choice head's
    np.testing.assert_allclose(np.stack(sent[-2:]), choice[:2], rtol=1e-5, atol=1e-7)


def test_head_choice_refused_without_a_choice_head(tiny_policy_dir, tmp_path, monkeypatch, caplog):
    from ervla.policy import ErvlaPolicy

    orig_load = ErvlaPolicy.load.__func__

    def load(cls, *a, **k):
        p = orig_load(cls, *a, **k)
        p.model.choice_head = None
        return p

    monkeypatch.setattr(ErvlaPolicy, "load", classmethod(load))
    argv = ["eval", "--checkpoint", str(tiny_policy_dir), "--tasks", CAN, *QUICK, "--head", "choice",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert main(argv) == 2
    assert _errors(caplog) == [
        f"{tiny_policy_dir} has no choice head (trained with model.choice=false), so "
        "PolicyConfig.head='choice' (--head choice) has no chunk to return; use the flow head "
        "(head='flow', --head flow)"
    ]


def test_a_checkpoint_without_a_choice_head_refuses_the_choice_head_at_load(tiny_policy_dir, monkeypatch):
    """The policy itself refuses, naming the folder (ervla serve, the studies and Python callers too), where
    it used to return the flow chunk silently."""
    from ervla.model.ervla.model import ERVLA
    from ervla.policy import ErvlaPolicy, PolicyConfig

    orig = ERVLA.from_pretrained.__func__

    def headless(cls, *a, **k):
        model = orig(cls, *a, **k)
        model.choice_head = None
        return model

    monkeypatch.setattr(ERVLA, "from_pretrained", classmethod(headless))
    with pytest.raises(ValueError, match="has no choice head") as e:
        ErvlaPolicy.load(tiny_policy_dir, cfg=PolicyConfig(head="choice"))
    assert str(e.value).startswith(f"{tiny_policy_dir} has no choice head")
    assert ErvlaPolicy.load(tiny_policy_dir).cfg.head == "flow"  # the flow head still loads


def test_report_json_is_plain(tmp_path):
    assert main(["eval", "--expert", "--tasks", CAN, *QUICK, "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    assert set(rep) >= {"format", "config", "summary", "records", "references", "stops", "wall_s"}


def test_snapping_and_clipping_are_flags_and_the_report_records_them(tiny_policy_dir, tmp_path):
    """Snapping and clipping act as the checkpoint saved unless --snap-binary / --clip-actions say
    otherwise, and report.json records what the policy acted with (head, mode, noise, snapping, clipping)."""
    base = ["eval", "--checkpoint", str(tiny_policy_dir), "--tasks", CAN, *QUICK, "--references", ""]
    assert main([*base, "--out", str(tmp_path / "saved")]) == 0
    saved = load_report(tmp_path / "saved")["policy"]
    assert saved["snap_binary"] is True and saved["clip_actions"] is True  # the fixture saved the defaults
    assert saved["head"] == "flow" and saved["mode"] == "no_cot"
    argv = [*base, "--out", str(tmp_path / "off"), "--snap-binary", "False", "--clip-actions", "False"]
    assert main(argv) == 0
    off = load_report(tmp_path / "off")["policy"]
    assert off["snap_binary"] is False and off["clip_actions"] is False


def test_paper_presets_write_no_snapping_or_clipping_and_cpu_recipes_keep_theirs():
    """policy.json defaults come from the run's `deploy` section: the paper presets neither snap nor clip
    (as the paper and openpi), the CPU recipes keep both; a config from before the section keeps both."""
    import json

    from ervla.train.checkpoint import policy_of_train_config
    from ervla.train.config import get_train_preset

    for name in ("libero-post", "vlabench-post", "pretrain-mixture", "ar-fast", "transfer-libero"):
        p = policy_of_train_config(get_train_preset(name).to_json())
        assert not p.snap_binary and not p.clip_actions, name
    for name in ("learn-cpu", "debug-cpu"):
        p = policy_of_train_config(get_train_preset(name).to_json())
        assert p.snap_binary and p.clip_actions, name
    old = json.loads(get_train_preset("libero-post").to_json())
    del old["deploy"]
    p = policy_of_train_config(json.dumps(old))
    assert p.snap_binary and p.clip_actions
