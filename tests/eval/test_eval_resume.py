"""A killed evaluation continues from its finished episodes: each episode's record is written at once
(atomically) to a record folder, and the same evaluation rerun runs only what is missing."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ervla.eval import EvalConfig, ExpertPolicy, evaluate
from ervla.eval.records import policy_identity

EXPERT = policy_identity(ExpertPolicy)  # the key's policy where a test's factories stand for the expert
CFG = EvalConfig(
    tasks="clearing/basic/red_can", episodes=3, seed=40, render=False, progress=False, max_steps=30
)


class Killed(RuntimeError):
    pass


def test_an_evaluation_killed_halfway_and_rerun_gives_the_uninterrupted_report(tmp_path):
    whole = evaluate(ExpertPolicy, CFG)
    built = []

    def dies_in_the_second_episode(env):
        built.append(env)
        if len(built) == 2:
            raise Killed("the process was killed here")
        return ExpertPolicy(env)

    folder = tmp_path / "episodes"
    with pytest.raises(Killed):
        evaluate(dies_in_the_second_episode, CFG, record_dir=folder, policy_key=EXPERT)
    assert len(list(folder.glob("episode-*.json"))) == 1  # the finished episode survived
    ran = []

    def counting(env):
        ran.append(env)
        return ExpertPolicy(env)

    resumed = evaluate(counting, CFG, record_dir=folder, policy_key=EXPERT)
    assert len(ran) == 2  # only the two missing episodes ran
    assert [r.to_dict() for r in resumed.records] == [r.to_dict() for r in whole.records]
    assert resumed.summary() == whole.summary()
    again = evaluate(counting, CFG, record_dir=folder, policy_key=EXPERT)  # everything recorded: nothing runs
    assert len(ran) == 2 and [r.to_dict() for r in again.records] == [r.to_dict() for r in whole.records]


def test_records_of_another_evaluation_are_refused_by_name(tmp_path):
    folder = tmp_path / "episodes"
    evaluate(ExpertPolicy, replace(CFG, episodes=1), record_dir=folder)
    with pytest.raises(ValueError, match="records another evaluation") as err:
        evaluate(ExpertPolicy, replace(CFG, episodes=1, seed=41), record_dir=folder)
    assert "seed 40 there, 41 here" in str(err.value) and str(folder) in str(err.value)  # what differs, where


def test_episodes_spread_over_a_local_ray_merge_into_the_one_process_report(tmp_path):
    """Two Ray workers, each with its own policy, share the episodes; the merged report equals the
    one-process run's, and a rerun over the same record folder runs nothing."""
    from ervla.eval.distributed import evaluate_distributed

    cfg = replace(CFG, episodes=4)
    whole = evaluate(ExpertPolicy, cfg)
    folder = tmp_path / "episodes"
    merged = evaluate_distributed(ExpertPolicy, cfg, folder, workers=2, executor="ray")
    assert [r.to_dict() for r in merged.records] == [r.to_dict() for r in whole.records]
    assert len(list(folder.glob("episode-*.json"))) == 4
    stamp = {f.name: f.stat().st_mtime_ns for f in folder.iterdir()}
    again = evaluate_distributed(ExpertPolicy, cfg, folder, workers=2, executor="ray")
    assert {f.name: f.stat().st_mtime_ns for f in folder.iterdir()} == stamp  # nothing ran again
    assert again.summary() == whole.summary()


def test_the_eval_command_rerun_after_a_kill_continues_from_its_recorded_episodes(tmp_path):
    """`ervla eval --out X` records every episode in X/episodes/ as it finishes; the same command rerun
    after a kill (no report yet) runs only the missing episodes and writes the uninterrupted report."""
    import json

    from ervla.cli import main

    out = tmp_path / "e"
    argv = ["eval", "--expert", "--tasks", "clearing/basic/red_can", "--episodes", "3", "--seed", "40",
            "--max-steps", "30", "--references", "", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    whole = json.loads((out / "report.json").read_text())
    (out / "report.json").unlink()  # killed before the report: two episodes done, one not
    (out / "episodes" / "episode-000002.json").unlink()
    kept = {f.name: f.stat().st_mtime_ns for f in (out / "episodes").iterdir()}
    assert main(argv) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["records"] == whole["records"] and again["summary"] == whole["summary"]
    assert {n: (out / "episodes" / n).stat().st_mtime_ns for n in kept} == kept  # not run again
    assert (out / "episodes" / "episode-000002.json").is_file()


def test_left_out_episodes_image_size_and_execute_steps_follow_the_benchmark():
    from ervla.eval.args import EvalArgs, with_benchmark_defaults

    lib = with_benchmark_defaults(EvalArgs(tasks="libero_object"), libero=True)
    assert (lib.episodes, lib.image_size, lib.execute_steps) == (50, (256, 256), 5)  # LIBERO's standard
    tab = with_benchmark_defaults(EvalArgs(tasks="clearing"), libero=False)
    assert (tab.episodes, tab.image_size, tab.execute_steps) == (10, (128, 128), None)
    mine = with_benchmark_defaults(EvalArgs(tasks="libero_object", episodes=3, image_size=(128, 128)), True)
    assert (mine.episodes, mine.image_size, mine.execute_steps) == (3, (128, 128), 5)  # given ones stay


QUICK = ["--tasks", "clearing/basic/empty_can", "--episodes", "2", "--max-steps", "4", "--image-size", "24",
         "24", "--references", "", "--no-progress"]  # fmt: skip


def test_the_key_read_from_a_checkpoints_files_is_the_loaded_policys(tiny_policy_dir):
    """The --workers driver keys the records without loading the policy (`policy_key`: the manifest's
    fingerprint, the saved PolicyConfig with the flags over it, the embodiment the loader picks); it equals
    the key a loaded policy gives, so one --out resumes with or without --workers."""
    from ervla.eval.args import EvalArgs, load_policy, policy_key

    flagged = EvalArgs(checkpoint=tiny_policy_dir, noise_scale=0.5, snap_binary=False, head="choice")
    for args in (EvalArgs(checkpoint=tiny_policy_dir), flagged):
        key = policy_key(args)
        assert key == policy_identity(load_policy(args))
        assert len(key["fingerprint"]) == 64 and key["config"]["noise_scale"] == (args.noise_scale or 1.0)
    assert policy_key(EvalArgs(expert=True)) == EXPERT


def test_an_out_folder_of_another_checkpoint_or_policy_setting_is_refused_and_the_same_one_resumes(
    tiny_policy_dir, tmp_path, caplog
):
    """`ervla eval --checkpoint C --out X` keys each episode by C's fingerprint and PolicyConfig: the same
    command rerun after a kill continues; another --noise-scale, or another checkpoint, over the same X is
    refused (exit 2) naming the folder and what differs, and nothing is mixed in."""
    import json
    import shutil

    from ervla.cli import main
    from ervla.integrity import write_manifest

    out = tmp_path / "e"
    argv = ["eval", "--checkpoint", str(tiny_policy_dir), *QUICK, "--out", str(out)]
    assert main(argv) == 0
    whole = json.loads((out / "report.json").read_text())
    (out / "report.json").unlink()  # killed before the report, the second episode not recorded
    (out / "episodes" / "episode-000001.json").unlink()
    kept = (out / "episodes" / "episode-000000.json").stat().st_mtime_ns
    assert main(argv) == 0  # the same command: resumes
    again = json.loads((out / "report.json").read_text())
    assert again["records"] == whole["records"]
    assert (out / "episodes" / "episode-000000.json").stat().st_mtime_ns == kept  # not run again
    (out / "report.json").unlink()
    files = {f.name: f.read_bytes() for f in (out / "episodes").iterdir()}
    assert main([*argv, "--noise-scale", "0.5"]) == 2
    assert f"{out / 'episodes'}" in caplog.text
    assert "policy.config.noise_scale 1.0 there, 0.5 here" in caplog.text
    assert "another --out" in caplog.text and "--overwrite" in caplog.text
    other = tmp_path / "other"  # another checkpoint: the same config, one more file, so another fingerprint
    shutil.copytree(tiny_policy_dir, other)
    (other / "README.md").write_text("a copy that is another checkpoint\n")
    write_manifest(other)
    caplog.clear()
    assert main(["eval", "--checkpoint", str(other), *QUICK, "--out", str(out)]) == 2
    assert "policy.fingerprint" in caplog.text and str(out / "episodes") in caplog.text
    assert {f.name: f.read_bytes() for f in (out / "episodes").iterdir()} == files  # nothing mixed in
    assert main([*argv, "--noise-scale", "0.5", "--overwrite"]) == 0  # the fix the message names


def test_records_written_before_the_key_named_the_policy_are_refused(tmp_path):
    """A record folder of the old format (its key the EvalConfig alone) cannot say which checkpoint ran it,
    so it is refused with that reason, the folder and the fix, never resumed."""
    import json

    from ervla.eval.records import job_key, settings_digest, write_episode_record

    folder = tmp_path / "episodes"
    one = replace(CFG, episodes=1)
    evaluate(ExpertPolicy, one, record_dir=folder)
    f = folder / "episode-000000.json"
    entry = json.loads(f.read_text())
    old = {k: v for k, v in entry["settings"].items() if k != "policy"}  # what the old code stored
    from ervla.eval.config import EpisodeRecord

    key = job_key(0, entry["job"]["task_id"], entry["job"]["seed"], entry["job"]["setting"],
                  settings_digest(old))  # fmt: skip
    write_episode_record(folder, key, EpisodeRecord(**entry["record"]), old)
    with pytest.raises(ValueError, match="written before a record named its policy") as err:
        evaluate(ExpertPolicy, one, record_dir=folder)
    assert str(folder) in str(err.value) and "--overwrite" in str(err.value)


def test_the_distributed_driver_needs_the_key_of_a_policy_it_does_not_load(tmp_path):
    import functools

    from ervla.eval.distributed import evaluate_distributed

    with pytest.raises(ValueError, match="needs policy_key"):
        evaluate_distributed(functools.partial(ExpertPolicy), CFG, tmp_path / "episodes", workers=2)
