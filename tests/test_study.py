"""`ervla study ablations --quick`: every paper row trains and evaluates through the real CLI, one table."""

from __future__ import annotations

import json

import pytest

from ervla.cli import EXIT_USAGE, main
from ervla.eval.metrics import wilson
from ervla.experiments.ablations import PAPER_LIBERO_PLUS, ROWS, format_table


def test_quick_ablation_study_writes_one_table(tmp_path):
    out = tmp_path / "study"
    assert main(["study", "ablations", "--quick", "--out", str(out)]) == 0
    result = json.loads((out / "study.json").read_text())
    assert list(result["rows"]) == list(ROWS)  # all six rows, AR baseline included
    for row, modes in result["rows"].items():
        s = modes["no_cot"]
        assert s["episodes"] == 1 and 0.0 <= s["ci95"][0] <= s["success_rate"] <= s["ci95"][1] <= 1.0
        run = next((out / "runs").glob(f"*{row.split()[0].lower()}*/seed-0"))
        assert (run / "study_done.json").exists()  # each row really trained
    table = (out / "table.md").read_text()
    for row, paper in PAPER_LIBERO_PLUS.items():
        assert f"| {row} | no_cot |" in table and f"{paper:.1f}" in table
    # the AR row is not Table 2's ECoT (24.3) nor pi0-FAST (61.6): no paper figure beside it
    ar = next(line for line in table.splitlines() if line.startswith("| AR CoT+FAST | no_cot |"))
    assert "24.3" not in ar and "61.6" not in ar and "| - |" in ar
    assert "Resolved at 95%" in table
    # the paper's headline comparisons as differences with an interval, beside the paper's difference
    assert (
        "- ERVLA (no_cot) - No Choice (E2E) (no_cot): " in table
        and "paper (LIBERO-Plus total): +25.0 points" in table
    )
    # the protocol of every evaluation (row, mode, seed) and the deviations of them all, the table's last line
    proto = result["protocol"]
    assert proto["benchmark"] == "tabletop" and proto["standard"] is False
    ervla = proto["runs"]["ERVLA"]["no_cot"][0]
    assert ervla["head"] == "flow" and ervla["mode"] == "no_cot" and ervla["euler_steps"] == 10
    assert ervla["snap_binary"] and ervla["clip_actions"] and len(ervla["fingerprint"]) == 64
    assert ervla["post_processing"].startswith("the checkpoint recipe's own: snapping and clipping")
    # episodes from the folder's drawn range (recorded), never the former fixed 100,000
    seed = json.loads((out / "eval_seed.json").read_text())["seed"]
    assert (
        seed >= 1_000_000
        and ervla["seeds"] == f"{seed}-{seed}"
        and ervla["tasks"] == "clearing/basic/red_can"
    )
    ar = proto["runs"]["AR CoT+FAST"]["no_cot"][0]
    assert ar["head"] == "fast tokens" and ar["euler_steps"] is None and ar["noise_scale"] is None
    assert "4 actions executed per query (standard: the whole chunk)" in proto["deviations"]
    assert "gripper snapping on (standard off: the paper and openpi do neither)" in proto["deviations"]
    assert table.rstrip().splitlines()[-1] == proto["line"]
    assert proto["line"].startswith("protocol: NOT the embedded benchmark's standard: tasks clearing/basic/")


def test_rows_without_cot_are_evaluated_only_in_no_cot():
    """ "No CoT" never learned to write a CoT (the policy refuses a cot mode for it): its cot / refresh=k
    entries are left out rather than filled with generated noise; --set model.cot=false does it for all."""
    from ervla.experiments.ablations import StudyArgs, row_modes

    args = StudyArgs("ablations", modes=("no_cot", "cot", "refresh=4"))
    assert row_modes("No CoT", args) == ("no_cot",)
    assert row_modes("ERVLA", args) == row_modes("AR CoT+FAST", args) == ("no_cot", "cot", "refresh=4")
    off = StudyArgs("ablations", modes=("no_cot", "cot"), set=("model.cot=false",))
    assert all(row_modes(row, off) == ("no_cot",) for row in ROWS)
    on_again = StudyArgs("ablations", modes=("cot",), set=("model.cot=false", "model.cot=true"))
    assert row_modes("ERVLA", on_again) == row_modes("No CoT", on_again) == ("cot",)  # --set comes last
    assert row_modes("No CoT", StudyArgs("ablations", modes=("cot",))) == ()  # not trained, not in the table


def test_rows_train_the_ablations_of_the_one_table():
    """Each row's overrides come from ervla.train.config.ABLATIONS (what `ervla train --ablation` reads), in
    the order earlier runs recorded in their study_done.json recipes, so their caches stay valid."""
    from ervla.experiments.ablations import StudyArgs, _row_overrides
    from ervla.experiments.stages import BASE_OVERRIDES
    from ervla.train.config import ABLATIONS

    args = StudyArgs("ablations", set=("optim.lr=0.01",))
    expected = {
        "ERVLA": (),
        "No Choice (E2E)": ("model.choice=false",),
        "No CoT": ("model.cot=false",),
        "No Choice + KI": ("model.choice=false", "model.knowledge_insulation=true"),
        "Choice w/o KT": ("model.knowledge_truncation=false",),
        "AR CoT+FAST": ("model.model_type=ar_fast",),
    }
    assert {row: _row_overrides(row, args) for row in ROWS} == {
        row: [*BASE_OVERRIDES, *ov, "optim.lr=0.01"] for row, ov in expected.items()
    }
    assert {r: v for r, v in ROWS.items() if isinstance(v, str)} == {
        "ERVLA": "full", "No Choice (E2E)": "no-choice", "No CoT": "no-cot",
        "No Choice + KI": "no-choice-insulation", "Choice w/o KT": "no-truncation",
    }  # fmt: skip
    assert {v for v in ROWS.values() if isinstance(v, str)} <= set(ABLATIONS)


def test_table_resolves_only_non_overlapping_intervals():
    def s(k, n):
        return {"no_cot": {"success_rate": k / n, "ci95": wilson(k, n), "progress": 0.0, "by_tier": {}}}

    result = {"rows": {"ERVLA": s(19, 20), "No CoT": s(2, 20), "Choice w/o KT": s(17, 20)}, "note": ""}
    table = format_table(result)
    assert "ERVLA > No CoT" in table and "Choice w/o KT > No CoT" in table
    assert "ERVLA > Choice w/o KT" not in table  # 19/20 vs 17/20 overlap at n = 20
    assert "| ERVLA | no_cot | 0.95 |" in table and "| 1 / 1 |" in table
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35  # the rule of three-ish upper bound, not a zero-width interval


def test_sim_corpus_keeps_the_experts_rare_saturated_corrections(tmp_path):
    """The scripted expert's real but rare motions are robust outliers of their column: in 120 random
    clearing/basic demonstrations the wrist rolled back at the 0.15 rad/step limit for ~10 of ~12,000 rows
    (a finger pushing on a bottle), in a column that is ~0 everywhere else, and the corpus refused to
    build (it stopped `benchmarks/learning.py --target random`). Here one such row among ~200."""
    import numpy as np
    import pandas as pd

    from ervla.data.corpus import Corpus, convert_dataset
    from ervla.data.outliers import OutlierError
    from ervla.envs.tabletop.generate import GenerateArgs, generate
    from ervla.experiments.stages import build_sim_corpus

    demos = tmp_path / "sim" / "demos"
    generate(GenerateArgs(tasks="clearing/basic/red_can", episodes=2, out=demos, image_size=(32, 32)))
    (part,) = sorted((demos / "data").rglob("*.parquet"))
    df = pd.read_parquet(part)
    rows = np.flatnonzero(df["episode_index"].to_numpy() == 0)[20:21]
    actions = np.stack(df["action"].to_numpy())
    actions[rows, 3] = 0.15
    df["action"] = list(actions)
    df.to_parquet(part)
    with pytest.raises(OutlierError, match=r"action\[3\]"):  # the default refuses them
        convert_dataset(demos, str(tmp_path / "plain"), "demos")
    corpus = Corpus(build_sim_corpus(tmp_path / "sim", "clearing/basic/red_can", 0.0, 2))
    assert corpus.num_episodes == 2


def test_study_caches_runs_and_evaluations_and_refuses_a_changed_recipe(tmp_path, monkeypatch, caplog):
    """A rerun of a finished study trains and evaluates nothing (a stopped study resumes where it was);
    the same runs read with another recipe are refused instead of silently reused; --jobs 2 trains the
    runs in processes of their own and gives the table of the in-process study."""
    import ervla.eval.runner as runner

    out = tmp_path / "study"
    argv = ["study", "ablations", "--quick", "--out", str(out), "--rows", "No CoT", "No Choice (E2E)"]
    assert main(argv) == 0
    first = json.loads((out / "study.json").read_text())
    caches = sorted((out / "runs").rglob("eval/no-cot-*.json"))
    assert len(caches) == 2  # one evaluation per run, beside it

    def no_eval(*a, **k):
        raise AssertionError("a cached run was evaluated again")

    monkeypatch.setattr(runner, "evaluate", no_eval)
    assert main(argv) == 0
    assert json.loads((out / "study.json").read_text())["rows"] == first["rows"]
    # a later command on fewer rows keeps the folder's finished rows in its table, read from their caches
    assert main(argv[:-1]) == 0  # --rows "No CoT" alone
    assert json.loads((out / "study.json").read_text())["rows"] == first["rows"]
    assert "join the table from their caches: No Choice (E2E)" in caplog.text
    assert "| No Choice (E2E) | no_cot |" in (out / "table.md").read_text()
    assert main([*argv, "--set", "optim.lr=0.01"]) == EXIT_USAGE
    assert "trained with another recipe" in caplog.text and "--out" in caplog.text
    assert main([*argv, "--noise-scale", "-1"]) == EXIT_USAGE
    assert "--noise-scale -1" in caplog.text
    monkeypatch.undo()
    # another flow noise is another evaluation of the same runs (its own cache), and reaches the policy
    import ervla.policy as policy_mod

    scales = []
    load = policy_mod.ErvlaPolicy.load.__func__

    def spy(cls, ckpt, cfg=None):  # the study changes fields of the saved config
        scales.append(cfg.noise_scale)
        return load(cls, ckpt, cfg=cfg)

    monkeypatch.setattr(policy_mod.ErvlaPolicy, "load", classmethod(spy))
    # a row evaluated at another noise only does not join a noise-0 table: its evaluation is another one
    assert main([*argv[:-1], "--noise-scale", "0"]) == 0
    assert scales == [0.0] and list(json.loads((out / "study.json").read_text())["rows"]) == ["No CoT"]
    assert main([*argv, "--noise-scale", "0"]) == 0
    assert scales == [0.0, 0.0]
    zero = sorted((out / "runs").rglob("eval/no-cot-*.json"))
    assert len(zero) == 4 and json.loads((out / "study.json").read_text())["noise_scale"] == 0.0
    assert all(
        json.loads(c.read_text())["setting"].get("noise_scale") == 0.0 for c in set(zero) - set(caches)
    )
    monkeypatch.undo()

    par = tmp_path / "par"
    assert main([*argv[:4], str(par), *argv[5:], "--jobs", "2"]) == 0
    rows = json.loads((par / "study.json").read_text())["rows"]
    assert rows.keys() == first["rows"].keys()
    for row, modes in rows.items():
        assert modes["no_cot"]["episodes"] == first["rows"][row]["no_cot"]["episodes"] == 1


def test_quick_study_reports_knowledge_retention_per_row(tmp_path, tiny_backbone_dir):
    """--knowledge: the rows start from a `vlm pretrain` folder's backbone and each reports its held-out VQA
    accuracy before -> after action training, paired over the same questions; end-to-end flow gradients
    move the backbone's answers (the NLL changes), and the table shows the column."""
    from ervla.vlm.corpus import KnowledgeDataConfig
    from ervla.vlm.pretrain import PretrainConfig, pretrain

    vlm = tmp_path / "vlm"
    data = KnowledgeDataConfig(train_scenes=3, eval_scenes=2, seed=5)
    pretrain(PretrainConfig(
        out=str(vlm), base=str(tiny_backbone_dir), data=data, steps=1, batch_size=2, warmup_steps=1,
        eval_every=0, eval_questions=8, eval_boxes=0, eval_batch=8,
    ))  # fmt: skip
    out = tmp_path / "study"
    argv = ["study", "ablations", "--quick", "--out", str(out), "--rows", "No Choice (E2E)",
            "--knowledge", str(vlm), "--knowledge-questions", "12"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads((out / "study.json").read_text())
    before = json.loads((out / "knowledge_before-q12.json").read_text())
    after = json.loads(next((out / "runs").glob("*/seed-0/knowledge_after-q12.json")).read_text())
    r = result["retention"]["No Choice (E2E)"]
    for split in ("scenes", "compositions"):
        assert after[split]["questions"] == before[split]["questions"]  # paired: the same questions
        assert r[split]["before"] == before[split]["short_accuracy"]
        assert r[split]["after"] == after[split]["short_accuracy"]
        assert r[split]["delta"] == pytest.approx(r[split]["after"] - r[split]["before"])
        assert r[split]["delta_ci95"][0] <= r[split]["delta"] <= r[split]["delta_ci95"][1]
    assert r["scenes"]["nll_delta"] != 0.0  # end-to-end action gradients reached the VLM
    assert "VQA scenes before -> after" in (out / "table.md").read_text()
    bad = ["study", "ablations", "--quick", "--out", str(tmp_path / "s2"), "--knowledge", str(tmp_path)]
    assert main([*bad, "--rows", "ERVLA"]) != 0
    assert not (tmp_path / "s2" / "data").exists()  # refused before any work


def test_quick_fields_study_trains_the_ar_model_on_each_rows_cot_fields(tmp_path, capsys):
    """`study fields`: every row is the AR CoT+FAST model trained on its CoT fields (read back from the run's
    train_config.json); a dropout row is evaluated with and without CoT, an always-reasoning row with it;
    the table gives the change against No CoT with an interval and the paper's change for those fields."""
    from ervla.experiments.fields import FIELD_ROWS, PAPER_DROPOUT_DELTA, PAPER_NO_PRETRAIN

    out = tmp_path / "fields"
    rows = ["No CoT", "Movement + dropout", "Point traj."]
    assert main(["study", "fields", "--quick", "--out", str(out), "--rows", *rows]) == 0
    result = json.loads((out / "study.json").read_text())
    assert {r: sorted(m) for r, m in result["rows"].items()} == {
        "No CoT": ["no_cot"], "Movement + dropout": ["cot", "no_cot"], "Point traj.": ["cot"],
    }  # fmt: skip
    want = {
        "no-cot": (False, None),
        "movement-plus-dropout": (True, ["movement"]),
        "point-traj": (True, ["trajectory"]),
    }
    for slug, (cot, fields) in want.items():
        cfg = json.loads((out / "runs" / slug / "seed-0" / "train_config.json").read_text())["model"]
        assert cfg["model_type"] == "ar_fast" and cfg["cot"] is cot
        if fields:
            assert cfg["processor"]["cot_fields"] == fields
            assert cfg["processor"]["p_cot"] == (0.5 if "dropout" in slug else 1.0)
    assert len(result["successes"]["Movement + dropout"]["cot"]) == 1  # one list per training seed
    table = (out / "table.md").read_text()
    assert f"{PAPER_DROPOUT_DELTA['Movement']:+.1f}" in table
    assert f"{PAPER_NO_PRETRAIN['Point traj.'] - PAPER_NO_PRETRAIN['No CoT']:+.1f}" in table
    assert "| Point traj. | cot |" in table and "change vs No CoT" in capsys.readouterr().out
    assert result["protocol"]["runs"]["Point traj."]["cot"][0]["mode"] == "cot"
    assert table.rstrip().splitlines()[-1] == result["protocol"]["line"] != ""
    assert len(FIELD_ROWS) == 29  # No CoT + 14 field settings, each with and without dropout


def test_sr_difference_widens_with_seed_to_seed_variation():
    from ervla.eval.metrics import sr_difference

    same = [[True] * 10 + [False] * 10] * 3
    d, lo, hi = sr_difference(same, same)
    assert d == 0.0 and lo <= 0.0 <= hi
    steady = [[True] * 14 + [False] * 6] * 3  # three seeds at 0.7
    swinging = [[True] * 20, [True] * 14 + [False] * 6, [True] * 8 + [False] * 12]  # 1.0, 0.7, 0.4
    base = [[True] * 6 + [False] * 14] * 3  # 0.3
    d1, lo1, hi1 = sr_difference(steady, base)
    d2, lo2, hi2 = sr_difference(swinging, base)
    assert d1 == pytest.approx(0.4) and d2 == pytest.approx(0.4) and lo1 > 0
    assert hi2 - lo2 > 1.3 * (hi1 - lo1)  # the same mean, a wider interval when seeds disagree
    with pytest.raises(ValueError, match="needs >= 1 seed"):
        sr_difference([], base)


def test_sr_difference_resamples_clustered_episodes_together():
    """Episodes that share a layout (shared episode seeds: 5 tasks on 6 layouts) are resampled as clusters:
    the interval widens to what 6 independent layouts can say; one label per episode is the plain bootstrap,
    to the digit."""
    from ervla.eval.metrics import sr_difference

    layouts = [[j for j in range(6) for _ in range(5)]]  # 30 episodes, 5 per layout
    a = [[j % 2 == 0 for j in range(6) for _ in range(5)]]  # the layout decides: 3 of 6 layouts succeed
    b = [[False] * 30]
    plain = sr_difference(a, b)
    clustered = sr_difference(a, b, clusters_a=layouts, clusters_b=layouts)
    assert plain[0] == clustered[0] == pytest.approx(0.5)
    assert clustered[2] - clustered[1] > 1.8 * (plain[2] - plain[1])  # ~sqrt(5) wider
    assert sr_difference(a, b, clusters_a=[list(range(30))], clusters_b=[list(range(30))]) == plain
    with pytest.raises(ValueError, match="clusters_a must give one label per episode"):
        sr_difference(a, b, clusters_a=[[0] * 29])


def test_rows_are_ranked_in_one_mode_not_each_in_its_best():
    """A row evaluated in more modes gets no extra chances: ranks read every row in no_cot."""

    def s(sr):
        return {"success_rate": sr, "ci95": list(wilson(round(sr * 20), 20)), "progress": sr, "by_tier": {}}

    result = {
        "rows": {"ERVLA": {"no_cot": s(0.3), "cot": s(0.9)}, "No CoT": {"no_cot": s(0.6)}},
        "note": "",
    }
    table = format_table(result)
    ervla = next(line for line in table.splitlines() if line.startswith("| ERVLA | cot |"))
    no_cot = next(line for line in table.splitlines() if line.startswith("| No CoT | no_cot |"))
    assert ervla.endswith("| 2 / 1 |") and no_cot.endswith("| 1 / 2 |")


def test_study_set_takes_repeated_flags_as_train_does():
    """`--set a --set b` and `--set a b` both give every override (the study took only the last flag)."""
    import tyro

    from ervla.experiments.ablations import StudyArgs

    two = tyro.cli(StudyArgs, args=["ablations", "--set", "optim.lr=0.01", "--set", "seed=3", "steps=5"])
    assert two.set == ("optim.lr=0.01", "seed=3", "steps=5")
    assert StudyArgs("ablations", set=("a=1",)).set == ("a=1",)  # a Python caller's flat tuple


def test_a_libero_study_is_refused_by_name_before_training(tmp_path, caplog, monkeypatch):
    """--benchmark libero trains on LIBERO data and evaluates LIBERO suites: without --corpus, with tabletop
    tasks, or where LIBERO does not run, it stops with one line naming the fix, before any corpus is built
    or row trained."""
    out = tmp_path / "s"
    base = ["study", "ablations", "--quick", "--benchmark", "libero", "--out", str(out), "--rows", "ERVLA"]
    assert main([*base, "--tasks", "libero_object"]) == EXIT_USAGE
    assert "--benchmark libero trains every row on LIBERO data: give --corpus" in caplog.text
    assert main([*base, "--corpus", str(tmp_path)]) == EXIT_USAGE
    assert "--tasks 'clearing/basic/red_can' is not a LIBERO selector" in caplog.text
    import ervla.eval.libero.protocol as lp

    def no_libero(self):
        raise RuntimeError("LIBERO worker (/usr/bin/python3) could not list tasks:\nNo module named 'libero'")

    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", no_libero)
    assert main([*base, "--corpus", str(tmp_path), "--tasks", "libero_object"]) == EXIT_USAGE
    assert (
        "--benchmark libero: LIBERO does not run in this environment (LIBERO worker (/usr/bin/python3) could "
        "not list tasks:); it needs its side environment .libero/venv (scripts/setup_libero.sh builds it)"
    ) in caplog.text
    assert not (out / "data").exists() and not (out / "runs").exists()


def test_a_libero_study_evaluates_every_row_through_evaluate_libero(tmp_path, monkeypatch):
    """--benchmark libero: each row's checkpoint is evaluated by `evaluate_libero` (the call behind `ervla
    eval --tasks libero_*`) with LIBERO's standard init states, 256 px and 5 actions per query, acting with
    the snapping / clipping its checkpoint saved; study.json records LIBERO's protocol and the table ends
    with its line. LIBERO itself is faked here (its own tests run it)."""
    import ervla.eval.libero.protocol as lp
    from ervla.envs.libero.suites import LiberoTask
    from ervla.eval.config import EvalResult
    from ervla.experiments.stages import build_sim_corpus

    corpus = build_sim_corpus(tmp_path / "data", "clearing/basic/red_can", 0.0, 1, image_size=(64, 64))
    task = LiberoTask("libero_object", 0, "pick", "pick up the soup", "x.bddl", "x.npz")
    seen = []

    def fake_evaluate(policy, cfg):
        seen.append((policy.cfg, cfg))
        out = {
            "success": True,
            "progress": 1.0,
            "max_progress": 1.0,
            "steps": 3,
            "queries": 1,
            "stop": "success",
        }
        return EvalResult(cfg, [lp.make_record(task, j, out) for j in range(cfg.episodes)])

    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", lambda self: (task,))
    monkeypatch.setattr(lp, "evaluate_libero", fake_evaluate)
    out = tmp_path / "study"
    argv = ["study", "ablations", "--quick", "--benchmark", "libero", "--tasks", "libero_object/0",
            "--corpus", corpus, "--out", str(out), "--rows", "ERVLA"]  # fmt: skip
    assert main(argv) == 0
    ((pcfg, cfg),) = seen
    assert (cfg.tasks, cfg.first_init, cfg.image_size, cfg.execute_steps) == ("libero_object/0", 0, 256, 5)
    assert pcfg.snap_binary and pcfg.clip_actions  # learn-cpu's checkpoint saved both (the CPU recipe's own)
    result = json.loads((out / "study.json").read_text())
    assert result["rows"]["ERVLA"]["no_cot"]["success_rate"] == 1.0 and result["benchmark"] == "libero"
    proto = result["protocol"]
    rec = proto["runs"]["ERVLA"]["no_cot"][0]
    assert proto["benchmark"] == rec["benchmark"] == "libero" and rec["init_states"].startswith("the suite's")
    assert "1 episodes per task (standard 50)" in proto["deviations"]
    assert "gripper snapping on (standard off: the paper and openpi do neither)" in proto["deviations"]
    assert len(rec["fingerprint"]) == 64
    line = (out / "table.md").read_text().rstrip().splitlines()[-1]
    assert line == proto["line"] and line.startswith("protocol: NOT libero's standard: 1 episodes per task")


def test_a_libero_plus_study_evaluates_through_the_policy_server_call(tmp_path, monkeypatch):
    """--benchmark libero-plus: `evaluate_libero_plus` (behind `ervla eval --benchmark libero-plus`) gets
    the suite, the --perturbations families, 5 actions per query and the policy's own camera / state
    layout; the protocol is LIBERO-Plus's record (`plus_protocol`: the suite, the families run and those
    not, tasks per family, init states, image size, steps per query) with the checkpoint's fingerprint."""
    import ervla.eval.libero.plus as plus
    from ervla.envs.libero.suites import LiberoTask
    from ervla.eval.config import EvalResult
    from ervla.eval.libero.protocol import make_record
    from ervla.experiments.stages import build_sim_corpus

    corpus = build_sim_corpus(tmp_path / "data", "clearing/basic/red_can", 0.0, 1, image_size=(64, 64))
    task = LiberoTask("libero_object", 0, "pick", "pick up the soup", "x.bddl", "x.npz")
    seen = []

    def fake_plus(policy, cfg, work_dir, timeout_s=None):
        seen.append((cfg, work_dir))
        out = {
            "success": False,
            "progress": 0.0,
            "max_progress": 0.5,
            "steps": 3,
            "queries": 1,
            "stop": "budget",
        }
        return EvalResult(cfg, [make_record(task, 0, out)]), {}

    monkeypatch.setattr(plus, "plus_python", lambda explicit=None: "/bin/true")
    monkeypatch.setattr(plus, "policy_layout", lambda policy: ((("agentview", "front"),), "ervla"))
    monkeypatch.setattr(plus, "evaluate_libero_plus", fake_plus)
    out = tmp_path / "study"
    argv = ["study", "ablations", "--quick", "--benchmark", "libero-plus", "--tasks", "libero_object",
            "--perturbations", "camera=2,robot", "--corpus", corpus, "--out", str(out),
            "--rows", "ERVLA"]  # fmt: skip
    assert main(argv) == 0
    ((cfg, work),) = seen
    assert (cfg.suite, cfg.families, cfg.execute_steps) == ("libero_object", (("camera", 2), ("robot", 1)), 5)
    assert cfg.views == (("agentview", "front"),) and work.is_relative_to(out / "runs")
    result = json.loads((out / "study.json").read_text())
    assert result["rows"]["ERVLA"]["no_cot"]["success_rate"] == 0.0
    proto = result["protocol"]
    assert proto["benchmark"] == "libero-plus" and proto["standard"] is False
    assert not any("no standard protocol record" in d for d in proto["deviations"])
    assert "families noise, language, light, background, layout not run" in " ".join(proto["deviations"])
    assert any(d.startswith("one suite, libero_object") for d in proto["deviations"])
    assert any(d.startswith("camera=2,robot=1 task(s) per family") for d in proto["deviations"])
    ((rec,),) = proto["runs"]["ERVLA"].values()  # the one evaluation's record
    assert (rec["suite"], rec["execute_steps"]) == ("libero_object", 5)
    assert rec["families"] == {"camera": 2, "robot": 1}
    assert rec["deviations"] == proto["deviations"] and len(rec["fingerprint"]) == 64
    assert rec["head"] == "flow" and rec["mode"] == "no_cot"


def test_the_backbones_study_checks_noise_scale_before_any_training(monkeypatch):
    """PolicyConfig's check of --noise-scale runs for both studies, not only the ablations."""
    import ervla.experiments.backbones as backbones
    from ervla.experiments.ablations import StudyArgs, run_study

    def started(args):
        raise AssertionError("the backbones study started with a bad --noise-scale")

    monkeypatch.setattr(backbones, "run_backbone_study", started)
    with pytest.raises(ValueError, match=r"--noise-scale -1\.0: policy\.noise_scale=-1\.0"):
        run_study(StudyArgs(study="backbones", noise_scale=-1.0))
