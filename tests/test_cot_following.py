"""benchmarks/cot_following.py: the text-swap measurement reads 1 for a policy whose chunk is whatever its
CoT names and 0 for one that ignores the text (and the image swap the other way round), on a corpus whose
frames each hold their own CoT."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "cot_following.py"
spec = importlib.util.spec_from_file_location("cot_following_under_test", _PATH)
cot_following = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = cot_following
spec.loader.exec_module(cot_following)

STEPS = 4


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> str:
    """Two synthetic 24-step episodes, every frame annotated with a movement text naming its frame."""
    from ervla.data.corpus import write_corpus
    from ervla.data.synthetic import make_episode

    eps = [make_episode(seed=s, length=24, image_size=(32, 32)) for s in range(2)]
    for e, ep in enumerate(eps):  # a pixel that names the frame: no two frames share their images
        for video in ep.frames.values():
            video[:, 0, 0] = [(100 * e, t, 7) for t in range(len(video))]
    ann = {
        (ep.episode_id, t): {"Acting": {"movement_description": f"frame {ep.episode_id} {t}"}}
        for ep in eps
        for t in range(24)
    }
    out = str(tmp_path_factory.mktemp("corpus") / "synthetic")
    return write_corpus(eps, out, "synthetic", annotations=ann, image_format="png", frames_per_shard=30)


class Stub:
    """A policy whose chunk is the ground truth of the frame its CoT names (reads="text") or of the frame
    its images show (reads="images")."""

    def __init__(self, corpus: str, reads: str) -> None:
        from ervla.data.shards import Corpus

        self.c, self.reads = Corpus(corpus), reads
        self.model = SimpleNamespace(
            cfg=SimpleNamespace(cot=True, model_type="ervla", knowledge_truncation=False)
        )
        self.processor = SimpleNamespace(cfg=SimpleNamespace(cot_fields=("movement",)))
        self.observation = SimpleNamespace(views=None)
        self.gt = {}
        for e in range(self.c.num_episodes):
            actions, _ = self.c.episode_arrays(e)
            for t in range(len(actions) - STEPS):
                f = self.c.frame(int(self.c.offsets[e] + t))
                key = f["images"]["front"].tobytes()
                self.gt[f"movement: frame {f['episode']} {f['frame']}"] = self.gt[key] = actions[
                    t : t + STEPS
                ]

    def reset(self) -> None:
        pass

    def infer(self, obs: dict, cot: str) -> dict:
        key = cot if self.reads == "text" else obs["images"]["front"].tobytes()
        return {"actions": np.asarray(self.gt[key], dtype=np.float32)}


@pytest.mark.parametrize(("reads", "text", "images"), [("text", 1.0, 0.0), ("images", 0.0, 1.0)])
def test_the_swaps_read_what_the_chunk_follows(corpus, monkeypatch, reads, text, images):
    import ervla.policy as policy_pkg
    import ervla.train.checkpoint as ckpt_mod

    monkeypatch.setattr(policy_pkg, "read_saved_config", lambda ckpt: policy_pkg.PolicyConfig())
    monkeypatch.setattr(
        policy_pkg.ErvlaPolicy, "load", classmethod(lambda cls, ckpt, cfg: Stub(corpus, reads))
    )
    monkeypatch.setattr(ckpt_mod, "resolve_checkpoint", lambda resume, run: run)
    out = cot_following.follow(Path("ckpt"), Path(corpus), frames=10, steps=STEPS, seed=0, min_gap_mm=0.0)
    assert out["pairs"] == 10 and out["cot_fields"] == ["movement"]
    assert out["head"] == "flow" and out["knowledge_truncation"] is False
    assert out["follow_text"][0] == pytest.approx(text, abs=1e-5)
    assert out["follow_images"][0] == pytest.approx(images, abs=1e-5)
    assert all(r["u"] != r["t"] for r in out["rows"])


def test_projection_and_bootstrap():
    gap = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert cot_following.projection(0.5 * gap, gap) == pytest.approx(0.5)
    assert cot_following.projection(np.array([[0.0, 1.0, 0.0]] * 2), gap) == pytest.approx(0.0)
    mean, lo, hi = cot_following.bootstrap([1.0, 1.0, 1.0])
    assert mean == lo == hi == 1.0
    mean, lo, hi = cot_following.bootstrap([0.0, 1.0] * 20)
    assert mean == pytest.approx(0.5) and lo < 0.5 < hi


def test_paired_differences_are_frame_by_frame_and_need_the_same_frames(caplog):
    def result(name: str, text: list[float], frames: list[int]) -> dict:
        rows = [{"episode": 0, "t": t, "u": t + 5, "follow_text": x, "follow_images": 0.5}
                for t, x in zip(frames, text, strict=True)]  # fmt: skip
        return {"checkpoint": name, "rows": rows}

    a = result("a", [0.0, 1.0, 0.0, 1.0], [1, 2, 3, 4])
    b = result("b", [0.5, 1.5, 0.5, 1.5], [1, 2, 3, 4])  # +0.5 on every frame: an interval of one point
    c = result("c", [0.5, 1.5, 0.5, 1.5], [1, 2, 3, 9])  # other frames: not comparable pair by pair
    diffs = cot_following.paired_differences([a, b, c])
    assert list(diffs) == ["b"] and "other frame pairs" in caplog.text
    assert diffs["b"]["follow_text"] == pytest.approx((0.5, 0.5, 0.5))
    assert diffs["b"]["follow_images"] == pytest.approx((0.0, 0.0, 0.0))
    assert cot_following.paired_differences([a]) == {}
