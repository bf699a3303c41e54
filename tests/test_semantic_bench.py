"""benchmarks/semantic.py's "target picked up": only the episode's own targets count, every one of them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from ervla.eval.metrics import wilson

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "semantic.py"
_spec = importlib.util.spec_from_file_location("semantic_bench", _PATH)
semantic = importlib.util.module_from_spec(_spec)
sys.modules["semantic_bench"] = semantic  # its dataclass resolves its module by name
_spec.loader.exec_module(semantic)


def test_the_target_counts_only_when_every_pick_of_the_task_was_reached():
    picked = {"pick up the red can": True, "put the red can into the basket": False}
    assert semantic.target_picked({"subtasks": picked})
    assert not semantic.target_picked({"subtasks": {**picked, "pick up the red can": False}})
    two = {"pick up the a": True, "put the a into the basket": True, "pick up the b": False}
    assert not semantic.target_picked({"subtasks": two})  # a long-horizon task half done
    assert not semantic.target_picked({"subtasks": {}}) and not semantic.target_picked({})  # older records


def test_every_setting_is_evaluated_on_its_tier():
    table = semantic.settings("clearing", 4, 8, 0.0)
    assert tuple(table) == semantic.SETTINGS
    assert table["long horizon"][0].tasks == "clearing/long_horizon"
    assert table["semantic, shuffled"] == (table["semantic"][0], "shuffled")
    assert table["paraphrased"][0].perturbations == "language=1" and table["trained"][0].perturbations == ""


def test_every_setting_starts_at_the_folders_seed():
    table = semantic.settings("clearing", 4, 8, 0.0, eval_seed=4_242_424)
    assert {st.eval_seed for st, _ in table.values()} == {4_242_424}
    assert {st.eval_seed for st, _ in semantic.settings("clearing", 4, 8, 0.0).values()} == {None}


def test_paper_delta_reads_table_2_for_the_rows_it_has():
    assert abs(semantic.paper_delta("full", "no-choice") - (86.9 - 61.9)) < 1e-9
    assert abs(semantic.paper_delta("no-choice-insulation", "no-choice") - (76.5 - 61.9)) < 1e-9
    assert semantic.paper_delta("full", "full-insulation") is None  # not a row of the paper


def test_row_differences_name_the_better_row_and_the_retention_gap(capsys):
    """Row a places every episode and keeps every answer, row b none: the differences are +1 with an interval
    that excludes 0; pairs whose rows did not both run are not printed."""
    ok, bad = [[True] * 6, [True] * 6], [[False] * 6, [False] * 6]
    runs = {}
    for name in semantic.SETTINGS:
        runs[("full", "knowledge", name)] = ok
        runs[("no-choice", "knowledge", name)] = bad
    asked = [f"scenes{i // 4:06d}/{i}" for i in range(20)]  # knowledge()'s ids: "<scene>/<n>"
    answers = {s: {"correct": [1] * 20, "questions": asked} for s in ("scenes", "compositions")}
    forgot = {s: {"correct": [0] * 15 + [1] * 5, "questions": asked} for s in ("scenes", "compositions")}
    kept = {("full", "knowledge"): [answers, answers], ("no-choice", "knowledge"): [forgot, forgot]}
    report: dict = {}
    semantic.print_row_differences(["full", "no-choice"], ["knowledge"], runs, kept, report)
    cell = report["row_differences"]["full-no-choice/knowledge"]
    assert cell["semantic"][0] == 1.0 and cell["semantic"][1] > 0
    assert abs(cell["retention_scenes"][0] - 0.75) < 1e-9 and cell["retention_scenes"][1] > 0
    assert abs(cell["paper_libero_plus_points"] - 25.0) < 1e-9
    assert "full - no-choice" in capsys.readouterr().out
    report = {}
    semantic.print_row_differences(["full"], ["knowledge"], runs, kept, report)
    assert report == {}


def test_the_cot_names_the_target_of_the_first_pick():
    rec = {"subtasks": {"pick up the red can": False, "put the red can into the basket": False}}
    assert semantic.cot_names_target({**rec, "cot": ["subtask: pick up the Red Can"]})
    assert not semantic.cot_names_target({**rec, "cot": ["subtask: pick up the blue bottle", "the red can"]})
    assert semantic.cot_names_target(rec) is None  # /no_cot, or a record from before the field
    assert semantic.cot_names_target({"cot": ["x"], "subtasks": {"open the drawer": True}}) is None
    assert (
        semantic.column("semantic", "no_cot") == "semantic"
        and semantic.column("semantic", "cot") != "semantic"
    )


def test_cot_mode_refuses_a_checkpoint_trained_without_cot(tmp_path):
    import json

    import pytest

    (tmp_path / "ervla_config.json").write_text(json.dumps({"cot": False, "processor": {"p_cot": 0.0}}))
    with pytest.raises(SystemExit, match=r"model\.cot=true"):
        semantic.check_cot_trained(tmp_path)
    (tmp_path / "ervla_config.json").write_text(json.dumps({"cot": True, "processor": {"p_cot": 0.5}}))
    semantic.check_cot_trained(tmp_path)


def test_a_difference_with_a_side_not_evaluated_is_left_out(capsys):
    """--cached-only: a setting one side never ran prints nothing; one both ran prints its interval."""
    metric = {
        ("full", "knowledge", "semantic"): [[True, False]],
        ("full", "random", "semantic"): [[False, False]],
    }
    rows: dict = {}
    semantic.show_difference("x", metric, ("full", "knowledge", "semantic"), ("full", "random", "trained"),
                             rows, "full/knowledge", "f")  # fmt: skip
    assert rows == {} and capsys.readouterr().out == ""
    semantic.show_difference("x", metric, ("full", "knowledge", "semantic"), ("full", "random", "semantic"),
                             rows, "full/knowledge", "f")  # fmt: skip
    assert rows["full/knowledge"]["f"][0] == 0.5 and capsys.readouterr().out.startswith("x: +0.50")


def _vlm_folder(path: Path) -> Path:
    """An `ervla vlm pretrain` folder as far as semantic.py's argument checks look: both backbones' config."""
    for name in ("backbone", "base"):
        (path / name).mkdir(parents=True)
        (path / name / "config.json").write_text("{}")
    return path


def _refused(monkeypatch, capsys, argv: list[str]) -> str:
    """semantic.py's main on argv must exit 2 (a usage error): its stderr."""
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exc:
        semantic.main()
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_an_unknown_setting_is_refused_by_name(tmp_path, monkeypatch, capsys):
    # the check runs before any backbone, corpus or training is touched
    _vlm_folder(tmp_path)
    argv = ["semantic.py", "--vlm", str(tmp_path), "--settings", "semantic,shuffled", "--out", str(tmp_path)]
    assert [semantic.setting_key(n) for n in semantic.SETTINGS] == [
        "trained", "paraphrased", "semantic", "long-horizon", "semantic-shuffled"
    ]  # fmt: skip
    err = _refused(monkeypatch, capsys, argv)
    assert "--settings 'semantic,shuffled'" in err and "semantic-shuffled" in err
    assert not (tmp_path / "train_data").exists()


def test_the_cost_line_sums_training_and_the_timed_evaluations(tmp_path, capsys):
    import json

    runs = []
    for i, (train_s, walls) in enumerate(((1800.0, [600.0, None]), (3600.0, [1200.0]))):
        t = tmp_path / f"run{i}" / "train"
        (t / "eval").mkdir(parents=True)
        (t / "train_wall_s.json").write_text(json.dumps({"wall_s": train_s, "steps": 10}))
        for j, w in enumerate(walls):
            rec = {"records": []} if w is None else {"records": [], "wall_s": w}
            (t / "eval" / f"e{j}.json").write_text(json.dumps(rec))
        runs.append(t)
    cost = semantic.print_cost(runs)
    assert cost == {"training_runs": 2, "train_wall_h": 1.5, "evaluations": 3, "evaluations_timed": 2,
                    "eval_wall_h": 0.5}  # fmt: skip
    assert "2 training runs, 1.5 h of training wall time; 3 evaluations, 2 of them timed: 0.5 h" in (
        capsys.readouterr().out
    )


def test_the_picture_has_a_bar_per_backbone_and_mode_and_leaves_out_what_was_not_run(tmp_path):
    from ervla.eval.learning_plot import draw_panels

    def cell(sr: float) -> dict:
        return {"success_rate": sr, "success_rate_ci95": [sr / 2, sr * 2], "episodes": 60}

    report = {"rows": {
        "full/knowledge": {"semantic": cell(0.2), "semantic [cot]": cell(0.3), "trained": cell(0.5)},
        "full/random": {"semantic": cell(0.05)},
    }}  # fmt: skip
    panels = semantic.study_panels(report, ["full", "no-cot"], ["knowledge", "random"],
                                   ["trained", "semantic", "long horizon"], ["no_cot", "cot"])  # fmt: skip
    assert [p.title for p in panels] == ["full: SR by setting"]  # no-cot never ran
    groups = {g.label: [name for name, _ in g.bars] for g in panels[0].groups}
    assert groups == {"trained": ["knowledge"], "semantic": ["knowledge", "knowledge, cot", "random"]}
    semantic_bars = dict(panels[0].groups[1].bars)
    assert semantic_bars["knowledge, cot"] == {"success_rate": 0.3, "ci95": [0.15, 0.6], "episodes": 60}
    out = draw_panels(panels, tmp_path / "s.png", "t", "sub")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_set_that_overrides_a_rows_own_switch_is_refused(tmp_path, monkeypatch, capsys):
    """--rows no-cot --set model.cot=true would train the no-cot row with CoT: refused by name."""
    argv = ["semantic.py", "--vlm", str(tmp_path), "--rows", "full,no-cot", "--set", "model.cot=true",
            "--out", str(tmp_path)]  # fmt: skip
    err = _refused(monkeypatch, capsys, argv)
    assert "overrides row 'no-cot''s own switch ('model.cot=false',)" in err
    assert not (tmp_path / "train_data").exists()


def test_this_table_against_a_baseline_table_per_column_with_the_papers_no_cot_delta(tmp_path, capsys):
    import json

    for name, cot, p_cot in (("with", True, 0.5), ("without", False, 0.5)):
        (tmp_path / name).mkdir()
        model = {"cot": cot, "processor": {"p_cot": p_cot}}
        (tmp_path / name / "train_config.json").write_text(json.dumps({"model": model}))
    assert semantic.trained_with_cot(tmp_path / "with") and not semantic.trained_with_cot(
        tmp_path / "without"
    )
    runs = {("full", "knowledge", "semantic"): [[True] * 30 + [False] * 30],
            ("full", "knowledge", "semantic [cot]"): [[True] * 45 + [False] * 15]}  # fmt: skip
    versus = {("full", "knowledge", "semantic"): [[True] * 6 + [False] * 54]}
    report: dict = {}
    cols = [("semantic", "semantic"), ("semantic [cot]", "semantic"), ("trained", "trained")]
    semantic.print_versus(
        ["full"], ["knowledge"], runs, {}, versus, {}, {"full": True}, {}, ["none"], report, cols
    )
    out = capsys.readouterr().out
    paper = semantic.paper_delta("full", "no-cot")
    assert paper is not None and f"paper's ERVLA - No CoT, LIBERO-Plus: {paper:+.1f} points" in out
    d = report["versus"]["full/knowledge"]
    assert d["semantic"][0] == pytest.approx(0.4) and d["semantic [cot]"][0] == pytest.approx(0.65)
    assert d["semantic"][1] > 0.2 and "trained" not in d  # resolved; a column the baseline lacks is left out


def test_vqa_co_training_gets_a_folder_of_its_own_and_leaves_the_old_ones_named_as_before(tmp_path):
    """A run without VQA keeps the folder it always had (its cache stays valid); with VQA it is another run,
    and another weight is another run again."""
    sets = ["optim.vlm_lr_scale=0.1"]
    plain = semantic.run_folder(tmp_path, "full", True, "knowledge", 0, sets)
    assert plain == semantic.run_folder(tmp_path, "full", True, "knowledge", 0, sets, 0.0)
    from ervla.eval.cache import cache_key

    assert plain.name == f"full-readout-knowledge-s0-{cache_key(sorted(sets))[:8]}"
    with_vqa = {semantic.run_folder(tmp_path, "full", True, "knowledge", 0, sets, w) for w in (0.3, 0.5)}
    assert plain not in with_vqa and len(with_vqa) == 2
    # no --set at all: VQA alone still names the run
    assert (
        semantic.run_folder(tmp_path, "full", True, "knowledge", 0, [], 0.3).name
        != "full-readout-knowledge-s0"
    )


def test_vqa_co_training_needs_the_pretraining_split(tmp_path, monkeypatch, capsys):
    """--vqa-weight with a --vlm folder that has no corpora/train/vqa.json is refused before any work."""
    argv = [
        "semantic.py",
        "--vlm",
        str(_vlm_folder(tmp_path)),
        "--vqa-weight",
        "0.3",
        "--out",
        str(tmp_path / "out"),
    ]
    assert "corpora/train holds no vqa.json" in _refused(monkeypatch, capsys, argv)
    assert not (tmp_path / "out").exists()


def test_row_differences_resample_shared_layouts_together(capsys):
    """Episodes of a shared-seed evaluation (one seed = one layout for every task) are clustered by seed: the
    same successes give a wider interval than when each episode is its own layout."""
    win = [[j % 2 == 0 for j in range(6) for _ in range(5)]]  # 30 episodes: 5 tasks on 6 layouts
    runs = {("full", "knowledge", "semantic"): win, ("no-cot", "knowledge", "semantic"): [[False] * 30]}
    shared = {k: [[j for j in range(6) for _ in range(5)]] for k in runs}
    own = {k: [list(range(30))] for k in runs}
    widths = []
    for layouts in (own, shared):
        report: dict = {}
        semantic.print_row_differences(
            ["full", "no-cot"], ["knowledge"], {}, {}, report, ["semantic"], layouts
        )
        assert report == {}  # no runs given: nothing printed or kept
        semantic.print_row_differences(
            ["full", "no-cot"], ["knowledge"], runs, {}, report, ["semantic"], layouts
        )
        d = report["row_differences"]["full-no-cot/knowledge"]["semantic"]
        assert d[0] == pytest.approx(0.5)
        widths.append(d[2] - d[1])
    assert widths[1] > 1.8 * widths[0]
    capsys.readouterr()


def test_retention_differences_resample_the_questions_of_one_scene_together():
    """Ten questions on one held-out image are not ten independent draws: the scene is the cluster, so an
    after-accuracy decided scene by scene gets a wider interval than the same answers spread over scenes."""
    n = 60
    by_scene = [f"scenes{i // 10:06d}/{i}" for i in range(n)]  # 6 scenes, 10 questions each
    spread = [f"scenes{i:06d}/{i}" for i in range(n)]  # every question its own scene
    right = [int(i // 10 % 2 == 0) for i in range(n)]  # the scene decides: 3 of 6 scenes answered
    widths = []
    for ids in (spread, by_scene):
        a = [{"scenes": {"correct": right, "questions": ids}}]
        b = [{"scenes": {"correct": [0] * n, "questions": ids}}]
        d, lo, hi = semantic.retention_difference(a, b, "scenes")
        assert d == pytest.approx(0.5)
        widths.append(hi - lo)
    assert widths[1] > 1.8 * widths[0]


def test_retention_asked_in_the_prompt_is_a_block_and_a_report_key_of_its_own(capsys):
    """--vqa-weight rows get a second retention block: the chat-format before against the prompt-format
    after, paired question for question, kept apart from the chat-format retention in the report."""
    ids = [f"scenes{i // 4:06d}/{i}" for i in range(8)]
    before = {"knowledge": {s: {"correct": [1] * 8, "questions": ids, "short_accuracy": 1.0,
                                "answer_nll": 0.2} for s in ("scenes", "compositions")}}  # fmt: skip
    chat = {s: {"correct": [0] * 8, "questions": ids, "short_accuracy": 0.0, "answer_nll": 3.0}
            for s in ("scenes", "compositions")}  # fmt: skip
    prompt = {s: {"correct": [1] * 6 + [0] * 2, "questions": ids, "short_accuracy": 0.75, "answer_nll": 0.4}
              for s in ("scenes", "compositions")}  # fmt: skip
    report = {"rows": {}}
    semantic.print_retention(["full"], ["knowledge"], before, {("full", "knowledge"): [chat]}, report)
    semantic.print_retention(
        ["full"], ["knowledge"], before, {("full", "knowledge"): [prompt]}, report, prompt=True
    )
    out = capsys.readouterr().out
    assert "asked in the policy's /cot prompt" in out
    cell = report["rows"]["full/knowledge"]
    assert cell["retention"]["scenes"]["after"] == 0.0
    assert cell["retention_prompt"]["scenes"]["after"] == 0.75
    assert cell["retention_prompt"]["scenes"]["delta"] == pytest.approx(-0.25)
    # the answers' NLL is kept per format: no change is computed across the two formats
    assert cell["retention"]["scenes"]["nll_delta"] == pytest.approx(2.8)
    assert "nll_delta" not in cell["retention_prompt"]["scenes"]
    assert cell["retention_prompt"]["scenes"]["answer_nll_after"] == pytest.approx(0.4)


def test_what_was_lifted_first_against_whom_the_cot_named():
    """`follows_cot`: the first CoT's object (the longest catalog name in it) against the first object
    lifted; `print_following` splits the counts by whether the CoT named the target."""
    rec = {"subtasks": {"pick up the red toy car": False, "put the red toy car into the drawer": False}}
    assert semantic.cot_object({"cot": ["subtask: approach the red toy car"]}) == "red toy car"
    assert semantic.cot_object({"cot": ["subtask: approach the table"]}) is None
    told_target = {**rec, "cot": ["subtask: approach the red toy car"]}
    told_other = {**rec, "cot": ["subtask: approach the apple", "subtask: grasp the red toy car"]}
    assert semantic.follows_cot({**told_target, "lifted": ["red toy car"]}) == ("target", "named")
    assert semantic.follows_cot({**told_target, "lifted": []}) == ("target", "nothing")
    assert semantic.follows_cot({**told_other, "lifted": ["apple", "red toy car"]}) == ("other", "named")
    assert semantic.follows_cot({**told_other, "lifted": ["red toy car"]}) == ("other", "target")
    assert semantic.follows_cot({**told_other, "lifted": ["pear"]}) == ("other", "another")
    assert semantic.follows_cot(told_other) is None  # a record from before `lifted`
    assert semantic.follows_cot({**rec, "lifted": []}) is None  # /no_cot: no CoT
    pairs = [("other", "named")] * 3 + [("other", "target"), ("target", "named")]
    report = {"rows": {"full/knowledge": {"semantic [cot]": {}}}}
    semantic.print_following({("full", "knowledge", "semantic [cot]"): pairs}, report)
    got = report["rows"]["full/knowledge"]["semantic [cot]"]["first_lifted_by_cot"]
    assert got["other"]["named"] == 3 and got["other"]["target"] == 1 and got["other"]["episodes"] == 4
    assert got["target"] == {"named": 1, "target": 0, "another": 0, "nothing": 0, "episodes": 1,
                             "named_rate_ci95": list(wilson(1, 1))}  # fmt: skip


def test_the_cot_naming_difference_against_the_shuffled_control(capsys):
    """The VLM resolves the reference when its first CoT names the target more often told the semantic
    instruction than told another task's; the difference lands in the report, for /cot columns only."""
    named = {("full", "knowledge", "semantic [cot]"): [True] * 30 + [False] * 30,
             ("full", "knowledge", "semantic, shuffled [cot]"): [True] * 6 + [False] * 54}  # fmt: skip
    report = {"rows": {"full/knowledge": {"semantic [cot]": {}, "semantic, shuffled [cot]": {}}}}
    semantic.print_naming_difference(named, report)
    d = report["rows"]["full/knowledge"]["semantic [cot]"]["cot_names_target_vs_shuffled"]
    assert abs(d[0] - 0.4) < 1e-9 and 0.2 < d[1] < 0.4 < d[2] < 0.6
    assert "cot_names_target_vs_shuffled" not in report["rows"]["full/knowledge"]["semantic, shuffled [cot]"]
    assert "semantic - shuffled: +0.40" in capsys.readouterr().out


def test_the_cot_drift_of_an_episode():
    """`cot_drift`: a CoT that switches objects across queries, and one that releases an object in an
    episode that never lifted one (the CoT ran ahead of the robot)."""
    steady = {"cot": ["subtask: approach the red can", "subtask: grasp the red can"], "lifted": ["red can"]}
    assert semantic.cot_drift(steady) == (False, False)
    switching = {"cot": ["subtask: approach the red can", "subtask: approach the blue bottle"], "lifted": []}
    assert semantic.cot_drift(switching) == (True, False)
    ahead = {"cot": ["subtask: approach the red can", "subtask: release the red can and retreat"]}
    ahead["lifted"] = []
    assert semantic.cot_drift(ahead) == (False, True)
    assert semantic.cot_drift({**ahead, "lifted": ["red can"]}) == (False, False)  # it did lift: in order
    assert semantic.cot_drift({"cot": [], "lifted": []}) is None
    assert semantic.cot_drift({"cot": ["x"]}) is None  # a record from before `lifted`
    report = {"rows": {"full/knowledge": {"trained [cot]": {}}}}
    drift = {
        ("full", "knowledge", "trained [cot]"): [semantic.cot_drift(r) for r in (steady, switching, ahead)]
    }
    semantic.print_drift(drift, report)
    assert report["rows"]["full/knowledge"]["trained [cot]"]["cot_drift"] == {
        "episodes": 3, "objects_2plus": 1, "release_without_lift": 1}  # fmt: skip


def test_the_modes_a_checkpoint_can_be_judged_in():
    assert all(semantic.known_mode(m) for m in ("no_cot", "cot", "refresh=8", "refresh=1000"))
    assert not any(semantic.known_mode(m) for m in ("refresh=0", "refresh=x", "cots", ""))
    assert semantic.column("trained", "refresh=8") == "trained [refresh=8]"
