"""pretrain-mixture co-trains with the auxiliary VQA that `ervla corpus vqa` builds (issue 26 item 6), as the
paper mixes VLM data into pre-training; before, the preset mixed robot corpora only."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ervla.data.corpus import write_corpus
from ervla.data.synthetic import make_episode
from ervla.data.vqa import build_ecot_vqa, is_vqa_corpus
from ervla.train.cli import check_inputs
from ervla.train.config import PRETRAIN_VQA, get_train_preset

COT = {
    "Understanding": {"goal": "put the red block next to the green bowl"},
    "Planning": {"plan": [{"id": 1, "subtask": "grasp block"}], "subtask_name": "grasp block"},
}


def _preset_on(tmp_path, vqa_built: bool):
    """pretrain-mixture with every robot corpus pointed at one tiny shard folder and its VQA entry at the
    folder `ervla corpus vqa` writes (built or not)."""
    ep = make_episode(seed=1, length=6, image_size=(32, 32))
    ann = {(ep.episode_id, t): COT for t in range(6)}
    shards = write_corpus([ep], str(tmp_path / "robot"), "robot", annotations=ann)
    vqa = tmp_path / "ecot-vqa"
    if vqa_built:
        build_ecot_vqa([shards], vqa, every=1)
    cfg = get_train_preset("pretrain-mixture")

    def moved(entries):
        return tuple(replace(e, path=str(vqa) if e.name == PRETRAIN_VQA.name else shards) for e in entries)

    return replace(
        cfg, data=replace(cfg.data, corpora=moved(cfg.data.corpora), val_corpora=moved(cfg.data.val_corpora))
    )


def test_the_pretraining_mixture_names_the_vqa_corpus_and_how_to_build_it(tmp_path):
    cfg = _preset_on(tmp_path, vqa_built=False)
    vqa = [e for e in cfg.data.corpora if e.name == PRETRAIN_VQA.name]
    assert len(vqa) == 1 and vqa[0].weight == PRETRAIN_VQA.weight == 0.05
    with pytest.raises(FileNotFoundError, match=r"\('ecot-vqa'\).*`ervla corpus vqa SHARDS\.\.\. --out "):
        check_inputs(cfg, resuming=True)  # resuming: the backbone is not looked up


def test_the_built_vqa_corpus_enters_the_mixture(tmp_path):
    cfg = _preset_on(tmp_path, vqa_built=True)
    check_inputs(cfg, resuming=True)
    assert is_vqa_corpus(tmp_path / "ecot-vqa")
    assert all(e.name != PRETRAIN_VQA.name for e in cfg.data.val_corpora)
