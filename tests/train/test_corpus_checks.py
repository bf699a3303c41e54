"""A recipe's state convention is checked against its corpora at train start (issue 26 item 7): vlabench-post
subtracts the state's Euler angles from Euler targets, and `ervla corpus build` wrote rot6d states with
nothing checking, so the deltas trained as targets minus rot6d components without a word."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from ervla.cli import main
from ervla.data.lerobot import write_lerobot_dataset
from ervla.data.synthetic import make_episode
from ervla.train.cli import check_inputs
from ervla.train.config import CorpusEntry, get_train_preset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("rotation") / "ds"
    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=str(i)) for i in range(2)]
    return write_lerobot_dataset(eps, root)


def _vlabench_on(corpus) -> object:
    cfg = get_train_preset("vlabench-post")
    return replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("vlabench", str(corpus), 1.0),)))


def test_vlabench_post_refuses_a_rot6d_corpus_by_name_and_takes_an_euler_one(dataset, tmp_path, caplog):
    rot6d, euler = tmp_path / "rot6d", tmp_path / "euler"
    assert main(["corpus", "build", str(dataset), "--out", str(rot6d), "--image-format", "png"]) == 0
    argv = ["corpus", "build", str(dataset), "--out", str(euler), "--state-rotation", "euler_xyz"]
    assert main(argv) == 0
    assert json.loads((euler / "corpus.json").read_text())["state_rotation"] == "euler_xyz"
    assert get_train_preset("vlabench-post").data.state_rotation == "euler_xyz"
    with pytest.raises(ValueError, match=r"data\.state_rotation") as err:
        check_inputs(_vlabench_on(rot6d), resuming=True)  # resuming: the backbone is not looked up
    assert str(err.value) == (
        f"data.state_rotation='euler_xyz' (this recipe's deltas read the state in that format) but corpus "
        f"'vlabench' ({rot6d}) records state_rotation='rot6d'; rebuild it with `ervla corpus build DATASET "
        f"--out {rot6d} --state-rotation euler_xyz`"
    )
    check_inputs(_vlabench_on(euler), resuming=True)
    # a recipe without a convention takes either
    check_inputs(replace(_vlabench_on(rot6d), data=replace(_vlabench_on(rot6d).data, state_rotation=None)),
                 resuming=True)  # fmt: skip


def test_the_trainer_checks_it_too(dataset, tmp_path, tiny_backbone_dir):
    """A Trainer built in Python (no CLI pre-flight) refuses the corpus as well."""
    from ervla.train.config import debug_cpu
    from ervla.train.trainer import Trainer

    out = tmp_path / "rot6d"
    assert main(["corpus", "build", str(dataset), "--out", str(out), "--image-format", "png"]) == 0
    cfg = debug_cpu()
    model = replace(cfg.model, backbone=replace(cfg.model.backbone, model_id=str(tiny_backbone_dir)))
    data = replace(cfg.data, corpora=(CorpusEntry("c", str(out), 1.0),), state_rotation="euler_xyz")
    with pytest.raises(ValueError, match=r"corpus 'c' .* records state_rotation='rot6d'"):
        Trainer(replace(cfg, model=model, data=data, output_dir=str(tmp_path / "run")))


def test_rule_written_plans_are_counted_flagged_and_recorded(tmp_path, tiny_backbone_dir, caplog):
    """Plans the rule planner wrote (the annotator's offline default; a VLM's failures fall back to it) are
    counted into corpus.json, warned about at train start and recorded per corpus in trainer.json; before,
    the provenance stopped at the annotation files and such plans trained as if a VLM had written them."""
    import logging

    from ervla.train.config import CheckpointConfig, ValConfig, debug_cpu
    from ervla.train.trainer import Trainer

    eps = [make_episode(seed=i, length=8, image_size=(32, 32), episode_id=str(i)) for i in range(2)]
    ds = write_lerobot_dataset(eps, tmp_path / "ds")
    assert main(["annotate", str(ds), "--workers", "1"]) == 0  # the default planner: the rule backend
    out = tmp_path / "corpus"
    assert main(["corpus", "build", str(ds), "--out", str(out), "--image-format", "png"]) == 0
    assert json.loads((out / "corpus.json").read_text())["source"]["plan_sources"] == {"rule": 2}
    cfg = debug_cpu()
    cfg = replace(
        cfg,
        model=replace(cfg.model, backbone=replace(cfg.model.backbone, model_id=str(tiny_backbone_dir))),
        data=replace(cfg.data, corpora=(CorpusEntry("c", str(out), 1.0),)),
        log=replace(cfg.log, tensorboard=False, progress=False),
        output_dir=str(tmp_path / "run"),
        steps=1,
        val=ValConfig(every=0),
        checkpoint=CheckpointConfig(every=1, keep_last=1),
    )
    with caplog.at_level(logging.WARNING):
        Trainer(cfg).fit()
    assert (
        "corpus 'c': the plans (Planning fields) of 2 of 2 episodes were written by the rule" in caplog.text
    )
    state = json.loads((tmp_path / "run" / "checkpoints" / "step-00000001" / "train_state" / "trainer.json")
                       .read_text())  # fmt: skip
    assert state["corpora"][0]["plan_sources"] == {"rule": 2}


def test_a_corpus_whose_source_is_a_list_has_no_plan_sources():
    """A VQA corpus records its sources as a list of corpora (it broke the mixed VQA + action trainer)."""
    from ervla.train.corpus_checks import plan_sources

    assert plan_sources({"source": [{"corpus": "a"}, {"corpus": "b"}]}) is None
    assert plan_sources({"source": {"plan_sources": {"vlm": 3, "rule": 1}}}) == {"vlm": 3, "rule": 1}
    assert plan_sources(None) is None
