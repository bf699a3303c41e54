"""--resume onto a corpus rebuilt since the run started is refused by name (issue 28 item 2): the
checkpoint's normalization stats and the sampler's size belong to the corpus the run started on."""

from __future__ import annotations

import shutil
from dataclasses import replace

import pytest

from ervla.data.corpus import write_corpus
from ervla.data.synthetic import make_episode
from ervla.train.config import CheckpointConfig, CorpusEntry, ValConfig
from ervla.train.trainer import Trainer


def test_resume_onto_a_rebuilt_corpus_is_a_named_error(train_config, corpus_dir, tmp_path):
    corpus = str(tmp_path / "corpus")
    shutil.copytree(corpus_dir, corpus)
    cfg = train_config(steps=1, checkpoint=CheckpointConfig(every=1, keep_last=1), val=ValConfig(every=0))
    cfg = replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("synthetic", corpus, 1.0),)))
    Trainer(cfg).fit()
    Trainer(replace(cfg, steps=2), resume="latest").fit()  # the same corpus resumes
    eps = [make_episode(seed=s, length=12, image_size=(32, 32)) for s in range(3)]  # one episode more
    for ep in eps:
        ep.frames.pop("wrist")
    write_corpus(eps, corpus, "synthetic", image_format="png", frames_per_shard=10, row_group_size=4)
    # the old code resumed with the checkpoint's stats and a sampler over 36 instead of 24 frames
    with pytest.raises(ValueError, match=r"corpus .synthetic. .* changed since .*Start a new run"):
        Trainer(replace(cfg, steps=3), resume="latest")
