"""The ERVLA-prompt knowledge probe: its exact match is greedy decoding of the CoT span, it asks the chat
probe's questions (so the two pair question for question), and it sees what VQA co-training in the ERVLA
format teaches while the chat format does not."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ervla.data.vqa import VqaCorpus, build_vqa_sample
from ervla.vlm.corpus import KnowledgeDataConfig, build_split
from ervla.vlm.pretrain import PretrainConfig, Vlm, evaluate
from ervla.vlm.prompt_probe import prompt_knowledge

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def knowledge(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("knowledge") / "scenes"
    build_split(out, "scenes", KnowledgeDataConfig(eval_scenes=2, seed=5))
    return out


def _model(tiny_backbone_dir: Path):
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    bcfg = tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=bcfg, choice=False, cot=True), VLMBackbone.from_pretrained(bcfg))
    proc = ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(p_cot=1.0), 4)
    return model, proc


def _vqa_samples(corpus: VqaCorpus, n: int) -> list[dict]:
    """The first n single-turn questions of record 0 as VQA co-training builds them (the ERVLA format)."""
    from ervla.data.samples import SampleConfig

    rec = corpus.record(0)
    cfg = SampleConfig(horizon=4)
    out = []
    for (q, a), t in list(zip(rec["qa"], rec["types"], strict=True)):
        if t != "box" and len(out) < n:
            out.append(
                build_vqa_sample({"images": rec["images"], "question": q, "answer": a}, cfg, None, False)
            )
    return out


def _cotrain(model, proc, samples: list[dict], steps: int) -> None:
    """VLM loss only on VQA samples in the ERVLA format (what --vqa-weight mixes in, without actions)."""
    opt = torch.optim.AdamW(model.backbone.parameters(), lr=3e-3)
    model.train()
    batch = proc(samples, train=True)
    state = torch.zeros(len(samples), model.cfg.backbone.state_dim)
    for _ in range(steps):
        out = model.backbone(batch, state, compute_lm_loss=True)
        opt.zero_grad()
        out.lm_loss.backward()
        opt.step()
    model.eval()


def test_prompt_exact_match_is_greedy_decoding_of_the_cot_span(tiny_backbone_dir, knowledge):
    """A question counts right iff greedy generation from the /cot prompt writes its answer and stops:
    checked question by question on a model co-trained on some of them (some right, some not)."""
    model, proc = _model(tiny_backbone_dir)
    corpus = VqaCorpus(knowledge)
    _cotrain(model, proc, _vqa_samples(corpus, 6), steps=25)
    res = prompt_knowledge(model, proc, corpus, questions=10, majority={})
    short = [q for q in res["questions"] if q.startswith(corpus.record(0, images=False)["id"] + "/")]
    assert short, "the subset should hold questions of record 0"
    rec = corpus.record(0)
    agree = []
    for qid, ok in zip(res["questions"], res["correct"], strict=True):
        rid, k = qid.rsplit("/", 1)
        r = next(i for i in range(corpus.num_records) if corpus.record(i, images=False)["id"] == rid)
        rec = corpus.record(r)
        q, a = rec["qa"][int(k)]
        prompt = proc.generation_prompt(
            [{"images": rec["images"], "views": tuple(rec["views"]), "instruction": q}]
        )
        text = proc.decode_cot(model.backbone.generate_cot(prompt, max_new_tokens=24)[0])
        assert bool(ok) == (text == a), (q, a, text)
        agree.append(bool(ok))
    assert any(agree) and not all(agree), "the co-trained model should answer some questions and miss some"


def test_prompt_probe_asks_the_chat_probes_questions(tiny_backbone_dir, knowledge):
    model, proc = _model(tiny_backbone_dir)
    corpus = VqaCorpus(knowledge)
    vlm = Vlm.from_backbone(model.backbone, proc.image_processor)
    chat = evaluate(vlm, corpus, PretrainConfig(eval_questions=12, eval_boxes=0, seed=0), {})
    prompt = prompt_knowledge(model, proc, corpus, questions=12, majority={})
    assert prompt["questions"] == chat["questions"]
    assert len(prompt["correct"]) == prompt["short_n"] == 12
    assert sum(t["n"] for t in prompt["types"].values()) == 12


def test_cotraining_in_the_ervla_format_is_seen_by_the_prompt_probe_not_by_chat(tiny_backbone_dir, knowledge):
    """The format mismatch the probe exists for: the two formats start level on a fresh tiny model (answer
    NLL 6.25 / 6.26 per token); VLM-loss steps on VQA in ERVLA's prompt open a gap of over one nat in
    favour of that prompt (measured: 2.33 against 3.98 for the chat format of pre-training)."""
    model, proc = _model(tiny_backbone_dir)
    corpus = VqaCorpus(knowledge)
    vlm = Vlm.from_backbone(model.backbone, proc.image_processor)
    ecfg = PretrainConfig(eval_questions=12, eval_boxes=0, seed=0)
    before = (
        prompt_knowledge(model, proc, corpus, 12, {})["answer_nll"],
        evaluate(vlm, corpus, ecfg, {})["answer_nll"],
    )
    _cotrain(model, proc, _vqa_samples(corpus, 12), steps=15)
    after = (
        prompt_knowledge(model, proc, corpus, 12, {})["answer_nll"],
        evaluate(vlm, corpus, ecfg, {})["answer_nll"],
    )
    assert abs(before[1] - before[0]) < 0.3, before
    assert after[0] < before[0] - 1.0, (before, after)
    assert after[1] - after[0] > 1.0, (before, after)


def test_prompt_retention_benchmark_prints_and_caches_both_formats(tiny_backbone_dir, tmp_path, capsys):
    """benchmarks/prompt_retention.py end to end on a saved tiny checkpoint: four accuracies per split,
    the report, and a second call served from its caches (identical report)."""
    import importlib.util
    import json

    model, proc = _model(tiny_backbone_dir)
    run = tmp_path / "run"
    model.save_pretrained(run / "train" / "checkpoints" / "step-00000001")
    proc.save_pretrained(run / "train" / "checkpoints" / "step-00000001" / "backbone")  # as the trainer does
    (run / "train" / "checkpoints" / "latest").write_text("step-00000001")
    vlm = tmp_path / "vlm"
    data = KnowledgeDataConfig(train_scenes=2, eval_scenes=1, seed=9)
    for split in ("train", "scenes", "compositions"):
        build_split(vlm / "corpora" / split, split, data)
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "prompt_retention.py"
    spec = importlib.util.spec_from_file_location("prompt_retention", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    argv = ["--vlm", str(vlm), "--runs", str(run), "--questions", "4", "--out", str(tmp_path / "out")]
    assert bench.main(argv) == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "out" / "prompt_retention.json").read_text())
    row = report["runs"]["run"]
    for split in ("scenes", "compositions"):
        assert set(row[split]) >= {"chat before", "chat after", "prompt before", "prompt after"}
        # nothing trained between the saved model and its start: the chat format agrees exactly
        assert row[split]["chat before"] == row[split]["chat after"]
        assert "run" in printed and split in printed
    assert bench.main(argv) == 0
    assert json.loads((tmp_path / "out" / "prompt_retention.json").read_text()) == report

    # the same probe as a command: `ervla vlm eval --prompt policy` on the checkpoint, the same accuracy
    from ervla.cli import main

    ckpt = run / "train" / "checkpoints" / "step-00000001"
    common = ["vlm", "eval", "--out", str(vlm), "--eval-questions", "4"]
    assert main([*common, "--backbone", str(ckpt), "--prompt", "policy"]) == 0
    table = capsys.readouterr().out
    acc = row["scenes"]["prompt after"]
    assert f"short answers overall: {acc:.3f} on 4" in table
    assert main([*common, "--backbone", str(vlm), "--prompt", "policy"]) == 2
    assert "--prompt policy" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no ERVLA checkpoint"):
        bench.main(["--vlm", str(vlm), "--runs", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")])


def test_paired_scene_interval_resamples_scenes_and_pairs_questions():
    """Same answers, two layouts: every question its own scene gives the per-question paired interval
    (within bootstrap noise); ten questions decided together per scene give a wider one. A pairing of
    other lengths is refused."""
    from ervla.vlm.retention import paired_ci, paired_scene_ci

    n = 120
    before = [1] * n
    after = [int(i // 10 % 2 == 0) for i in range(n)]  # the scene decides: half the scenes forgotten
    own = [f"s{i}/0" for i in range(n)]
    grouped = [f"s{i // 10}/{i % 10}" for i in range(n)]
    d, lo, hi = paired_scene_ci(before, after, own)
    d0, lo0, hi0 = paired_ci(before, after)
    assert d == d0 == pytest.approx(-0.5)
    assert abs((hi - lo) - (hi0 - lo0)) < 0.03
    _, glo, ghi = paired_scene_ci(before, after, grouped)
    assert ghi - glo > 2 * (hi - lo)
    with pytest.raises(ValueError, match="paired answers"):
        paired_scene_ci(before, after[:-1], own)
