"""Auxiliary vision-language data (issue 11 item 8): the LLaVA-style VQA corpus kind, the ECoT -> embodied
VQA builder, mixing by weight, packing with the action samples, and the VLM loss only (no flow / choice /
score loss and no DiT or choice-head gradient from a VQA sample)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from ervla.data.corpus import Corpus, MixtureDataset, open_corpus, write_corpus
from ervla.data.samples import SampleConfig
from ervla.data.synthetic import make_episode
from ervla.data.vqa import VqaCorpus, build_ecot_vqa, ecot_questions

COT = {
    "Understanding": {"goal": "put the red block next to the green bowl"},
    "Grounding": {
        "visible_objects": {"front": {"red_block": [100, 200, 300, 400], "green_bowl": [5, 6, 7, 8]}}
    },
    "Planning": {"plan": [{"id": 1, "subtask": "grasp block"}], "subtask_name": "grasp block"},
    "Acting": {"movement_description": "move left", "gripper_pose": {"front": [508, 234], "side": [-1, -1]}},
}


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    eps = []
    for s in range(2):
        ep = make_episode(seed=40 + s, length=10, image_size=(32, 32))
        ep.frames.pop("wrist")
        eps.append(ep)
    ann = {(ep.episode_id, t): COT for ep in eps for t in range(0, 10, 2)}
    root = tmp_path_factory.mktemp("vqa")
    corpus = write_corpus(eps, str(root / "actions"), "actions", annotations=ann, image_format="png")
    return corpus, root


@pytest.fixture(scope="module")
def ecot_vqa(annotated):
    corpus, root = annotated
    counts = build_ecot_vqa([corpus], root / "ecot-vqa", every=2)
    return root / "ecot-vqa", counts


def test_ecot_annotations_become_embodied_vqa(annotated, ecot_vqa):
    folder, counts = ecot_vqa
    # frames 0, 2, .. of 2 x 10 frames: all 10 seen are annotated; objects, 2 boxes, subtask, 1 gripper
    assert counts == {"frames_seen": 10, "annotated": 10, "records": 10, "samples": 50}
    qa = ecot_questions(COT, "put the red block next to the green bowl", ["front", "side"])
    assert qa == [
        ("Which objects are visible in the front view?", "red block, green bowl"),
        (
            "Where is the red block in the front view? Give its box [x1, y1, x2, y2] on a 0-1000 grid.",
            "[100, 200, 300, 400]",
        ),
        (
            "Where is the green bowl in the front view? Give its box [x1, y1, x2, y2] on a 0-1000 grid.",
            "[5, 6, 7, 8]",
        ),
        (
            "The task is: put the red block next to the green bowl. What should the robot do next?",
            "grasp block",
        ),
        (
            "Where is the robot's gripper in the front view? Give the point [x, y] on a 0-1000 grid.",
            "[508, 234]",
        ),
    ]  # the side view's [-1, -1] (not visible) asks nothing
    vqa = open_corpus(folder)
    assert isinstance(vqa, VqaCorpus) and len(vqa) == 50 and vqa.name == "ecot-vqa"
    s = vqa.vqa_sample(1)
    assert set(s["images"]) == {"front", "side"} and s["images"]["front"].shape == (32, 32, 3)
    # the second turn carries the first as context; its answer is the box
    assert s["question"].splitlines()[:2] == [
        "Which objects are visible in the front view?",
        "red block, green bowl",
    ]
    assert s["answer"] == "[100, 200, 300, 400]"
    src = Corpus(annotated[0]).frame(0)["images"]["front"]
    assert np.abs(s["images"]["front"].astype(int) - src).mean() < 8  # the frame itself (JPEG)


def test_llava_layout_reads_and_errors_name_the_record(tmp_path):
    (tmp_path / "img").mkdir()
    Image.fromarray(np.full((20, 24, 3), 200, np.uint8)).save(tmp_path / "img" / "a.png")
    recs = [
        {
            "id": "r1",
            "image": "img/a.png",
            "conversations": [
                {"from": "human", "value": "<image>\nWhat colour is it?"},
                {"from": "gpt", "value": "grey"},
                {"from": "human", "value": "Is it bright?"},
                {"from": "gpt", "value": "yes"},
            ],
        }
    ]
    (tmp_path / "vqa.json").write_text(json.dumps(recs))
    c = VqaCorpus(tmp_path)
    assert len(c) == 2 and list(c.sample_rows()) == [0, 1]
    a, b = c.vqa_sample(0), c.vqa_sample(1)
    assert list(a["images"]) == ["image"] and a["images"]["image"].shape == (20, 24, 3)
    assert a["question"] == "What colour is it?" and a["answer"] == "grey"
    assert b["question"] == "What colour is it?\ngrey\nIs it bright?" and b["answer"] == "yes"
    bad = [{"id": "r2", "image": "img/a.png", "conversations": [{"from": "gpt", "value": "x"}]}]
    (tmp_path / "vqa.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"record 'r2': conversations\[0\] is an answer with no question"):
        VqaCorpus(tmp_path)
    (tmp_path / "vqa.json").write_text(json.dumps([{"id": "r3", "conversations": recs[0]["conversations"]}]))
    with pytest.raises(ValueError, match=r"record 'r3': 'image' must be a path"):
        VqaCorpus(tmp_path)


def test_mixture_draws_vqa_by_weight_and_it_has_no_action(annotated, ecot_vqa):
    cfg = SampleConfig(horizon=4)
    ds = MixtureDataset([Corpus(annotated[0]), open_corpus(ecot_vqa[0])], [0.75, 0.25], cfg, seed=2)
    assert ds.embodiment_stats.names == ["actions"] and ds.embodiment_of == ["actions", None]
    kinds = [ds.sample(g)["embodiment"] for g in range(400)]
    frac = kinds.count(None) / len(kinds)
    assert 0.18 < frac < 0.32  # weight 0.25
    g = kinds.index(None)
    s = ds.sample(g)
    assert s["kind"] == "vqa" and s["force_cot"] and s["cot_text"] and s["views"] == ("front", "side")
    assert s["actions"].shape == (4, 60) and not s["actions"].any() and not s["action_mask"].any()
    assert s["state"].shape == (60,) and not s["state"].any()
    with pytest.raises(ValueError, match="only action-free"):
        MixtureDataset([open_corpus(ecot_vqa[0])], [1.0], cfg)


def _trainer(tiny_backbone_dir, annotated, ecot_vqa, tmp_path, weights=(0.5, 0.5), **kw):
    from ervla.train.config import CheckpointConfig, CorpusEntry, ValConfig, debug_cpu
    from ervla.train.trainer import Trainer

    cfg = debug_cpu()
    model = replace(cfg.model, backbone=replace(cfg.model.backbone, model_id=str(tiny_backbone_dir)))
    entries = (
        CorpusEntry("actions", annotated[0], weights[0]),
        CorpusEntry("vqa", str(ecot_vqa[0]), weights[1]),
    )
    cfg = replace(
        cfg,
        model=model,
        data=replace(cfg.data, corpora=entries, **kw),
        steps=2,
        batch_size=4,
        output_dir=str(tmp_path / "run"),
        log=replace(cfg.log, tensorboard=False, progress=False),
        val=ValConfig(every=2, batches=1),
        checkpoint=CheckpointConfig(every=100),
    )
    return Trainer(cfg)


def test_vqa_samples_train_the_vlm_only(tiny_backbone_dir, annotated, ecot_vqa, tmp_path):
    from ervla.train.loader import MODEL_KEYS, MicroBatches

    trainer = _trainer(tiny_backbone_dir, annotated, ecot_vqa, tmp_path, weights=(0.0, 1.0))
    model = trainer.unwrapped
    batch = MicroBatches(trainer.data, trainer.processor, 0, 1, 4, train=True)[0]
    assert all("[vqa " in s for s in batch["sources"])
    inputs = {k: v for k, v in batch.items() if k not in MODEL_KEYS}
    # labels cover exactly the answer (+ </cot>) of each sample
    tok = trainer.processor.tokenizer
    for b, src in enumerate(batch["sources"]):
        lab = inputs["labels"][b][inputs["labels"][b] != -100]
        answer = trainer.data.corpora[1].vqa_sample(int(src.split("[vqa ")[1].rstrip("]")))["answer"]
        assert tok.decode(lab[:-1]) == answer
    model.zero_grad(set_to_none=True)
    out = model(inputs, batch["state"], batch["actions"], batch["action_mask"], per_sample=True)
    assert [float(out[k].detach()) for k in ("flow", "choice", "score")] == [0.0, 0.0, 0.0]
    assert not out["flow/sample"].detach().any() and not out["choice/sample"].detach().any()
    assert float(out["vlm"]) > 0 and torch.equal(out["loss"], model.cfg.loss_weights.vlm * out["vlm"])
    out["loss"].backward()
    heads = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    assert heads and all(p.grad is None or not p.grad.any() for p in heads)  # no DiT / choice gradient
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.backbone.parameters())


def test_mixed_action_and_vqa_batches_train_packed(tiny_backbone_dir, annotated, ecot_vqa, tmp_path):
    from ervla.train.config import PackConfig

    packing = PackConfig(enabled=True, max_tokens=4096)
    trainer = _trainer(tiny_backbone_dir, annotated, ecot_vqa, tmp_path, packing=packing)
    hist = trainer.fit()
    assert len(hist) == 2 and all(np.isfinite(r["loss"]) for r in hist)
    assert all(r["pack/samples"] == 4 and r["pack/skipped"] == 0 for r in hist)
    assert hist[0]["flow"] > 0 and hist[0]["vlm"] > 0  # both kinds in the packed rows
    slots = range(0, 8)
    kinds = {trainer.data.sample(g)["embodiment"] for g in slots}
    assert kinds == {"actions", None}
    lines = [json.loads(x) for x in (trainer.out / "metrics.jsonl").read_text().splitlines()]
    val = [x for x in lines if "val/action_mae" in x]  # validation runs on the mixture, VQA included
    assert val and np.isfinite(val[0]["val/action_mae"])


def test_cli_builds_embodied_vqa(annotated, tmp_path, capsys):
    from ervla.cli import main

    out = tmp_path / "v"
    assert main(["corpus", "vqa", annotated[0], "--out", str(out), "--every", "4", "--views", "front"]) == 0
    assert "VQA samples" in capsys.readouterr().out
    c = VqaCorpus(out)
    assert list(c.vqa_sample(0)["images"]) == ["front"] and len(c) == 5 * 5  # 5 frames x 5 questions
    assert main(["corpus", "vqa", str(tmp_path / "missing"), "--out", str(tmp_path / "w")]) == 2


def test_single_image_llava_samples_pack_beside_two_view_action_samples(
    annotated, tiny_backbone_dir, tmp_path
):
    from ervla.model.config import tiny
    from ervla.model.vlm.packing import PackingConfig, pack_batch
    from ervla.model.vlm.processor import ErvlaProcessor
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    Image.fromarray(np.full((40, 40, 3), 90, np.uint8)).save(tmp_path / "a.png")
    conv = [{"from": "human", "value": "<image>\nWhat is this?"}, {"from": "gpt", "value": "a grey square"}]
    (tmp_path / "vqa.json").write_text(json.dumps([{"id": "g", "image": "a.png", "conversations": conv}]))
    cfg = SampleConfig(horizon=4, views=("front", "side"))
    ds = MixtureDataset([Corpus(annotated[0]), VqaCorpus(tmp_path)], [0.5, 0.5], cfg, seed=0)
    samples = [ds.sample(g) for g in range(8)]
    assert {s["embodiment"] for s in samples} == {"actions", None}
    mcfg = tiny(backbone=tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4))
    proc = ErvlaProcessor.from_pretrained(
        tiny_backbone_dir, replace(mcfg.processor, views=("front", "side")), 4
    )
    batch = proc(samples, train=True, rng=np.random.default_rng(0))
    n_img = [2 if s["embodiment"] else 1 for s in samples]  # the VQA sample keeps its one image
    assert batch["image_sample"].tolist() == [i for i, k in enumerate(n_img) for _ in range(k)]
    extras = {
        k: torch.as_tensor(np.stack([s[k] for s in samples])) for k in ("state", "actions", "action_mask")
    }
    _, stats = pack_batch(batch, PackingConfig(max_tokens=4096), extras=extras)
    assert stats.n_packed == 8 and not stats.skipped and stats.n_rows < 8


def test_train_preflight_accepts_a_vqa_corpus(annotated, ecot_vqa, tmp_path):
    from ervla.train.cli import check_inputs
    from ervla.train.config import CorpusEntry, debug_cpu

    cfg = debug_cpu()
    ok = (CorpusEntry("actions", annotated[0]), CorpusEntry("vqa", str(ecot_vqa[0]), 0.2))
    check_inputs(replace(cfg, data=replace(cfg.data, corpora=ok)), resuming=True)
    bad = (*ok, CorpusEntry("gone", str(tmp_path / "gone")))
    with pytest.raises(FileNotFoundError, match=r"data.corpora\[2\] \('gone'\)"):
        check_inputs(replace(cfg, data=replace(cfg.data, corpora=bad)), resuming=True)
