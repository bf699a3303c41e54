"""Linear probes of a VLM's vision tokens and hidden states: where does perception fail?

Why: the tiny VLM of `ervla vlm pretrain` learns every language type (category, attribute, fact) but stays
at chance on identity, colour, spatial and count, whatever the image resolution (docs/results/knowledge.md).
Either the information is absent from the vision tokens (the tower is the wall) or it is there and the LM
does not read it out (the LM / the training is the wall). A linear probe on held-out scenes tells the two
apart:

    source      features                                            per
    pixels      the cell's mean RGB on a 4 x 4 sub-grid (48)        image cell (a probe of the input)
    tower       the vision tower's last block, the merge window's   image cell
                patches concatenated (what the merger reads)
    lm0         the merger's output = the LM's input token          image cell
    lm1, lm2    the LM's hidden states after layer 1, 2 ...         image cell
    lmN         the LM's last (normed) hidden state                 image cell
    answer      the LM's last hidden state where the answer starts  question

An image cell is one LM image token (the merged patch window, 32 x 32 pixels for patch 16 and merge 2); its
label is the object owning most of its pixels in the simulator's segmentation (at least `min_pixels`), so
labels are exact. Scene-level targets (object count) read the view's cells concatenated.

The probe is closed-form ridge regression on standardised features (one-vs-rest on one-hot targets for
classes, argmax), its penalty chosen on a held-out part of the training scenes, refitted on all of them and
scored on other scenes; splits are by scene, never by cell, so no scene is on both sides.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ervla.vlm.segmentation import LabelledScene

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProbeConfig:
    """How a linear probe is fitted and scored."""

    # ridge penalties tried, in units of the number of training rows (features are standardised, so a
    # penalty of n weighs like one more unit-variance feature direction); the largest collapses a probe to
    # the training mean (the majority class / the mean target)
    lambdas: tuple[float, ...] = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
    val_frac: float = 0.25  # share of the training groups (scenes) held out to choose the penalty
    seed: int = 0  # which groups are held out for the penalty

    def __post_init__(self) -> None:
        if not self.lambdas or min(self.lambdas) <= 0:
            raise ValueError(f"lambdas={self.lambdas}; give one or more penalties > 0")
        if not 0 < self.val_frac < 1:
            raise ValueError(f"val_frac={self.val_frac}; use a fraction in (0, 1)")


@dataclass(frozen=True)
class ProbeResult:
    """A probe's held-out score beside the constant predictor's."""

    kind: str  # "class" (score = accuracy) or "value" (score = mean Euclidean error, lower is better)
    score: float  # accuracy, or mean error of the predicted vector
    baseline: float  # majority class accuracy, or mean error of the training mean
    n_train: int  # training rows
    n_test: int  # held-out rows
    lam: float  # chosen penalty (units of training rows)
    classes: int = 0  # distinct training classes (0 for values)


def split_groups(groups: np.ndarray, test_frac: float, seed: int) -> np.ndarray:
    """A boolean mask of training rows: a `test_frac` share of the distinct groups (scenes) goes to test."""
    uniq = np.unique(groups)
    if len(uniq) < 2:
        raise ValueError(f"{len(uniq)} group(s); a held-out split needs at least 2 scenes")
    rng = np.random.default_rng(seed)
    n_test = min(len(uniq) - 1, max(1, round(test_frac * len(uniq))))
    test = rng.choice(uniq, n_test, replace=False)
    return ~np.isin(groups, test)


class Ridge:
    """Closed-form ridge regression with an intercept, on features standardised with the training rows;
    one SVD serves every penalty."""

    def __init__(self, X: np.ndarray, Y: np.ndarray) -> None:
        X = np.asarray(X, np.float64)
        self.mu, sd = X.mean(0), X.std(0)
        self.sd = np.where(sd > 1e-8, sd, 1.0)  # a constant feature stays 0 after centring
        self.ymu = Y.mean(0)
        Xs = (X - self.mu) / self.sd
        self.U, self.s, self.Vt = np.linalg.svd(Xs, full_matrices=False)
        self.UtY = self.U.T @ (Y - self.ymu)
        self.n = len(X)

    def weights(self, lam: float) -> np.ndarray:
        """(D, K) weights for penalty `lam` (units of training rows)."""
        shrink = self.s / (self.s**2 + lam * self.n)
        return self.Vt.T @ (shrink[:, None] * self.UtY)

    def predict(self, X: np.ndarray, lam: float) -> np.ndarray:
        return ((np.asarray(X, np.float64) - self.mu) / self.sd) @ self.weights(lam) + self.ymu


def _choose(X: np.ndarray, Y: np.ndarray, groups: np.ndarray, cfg: ProbeConfig, score: Any) -> float:
    """The penalty whose fit on part of the training groups scores best on the rest (ties: the larger
    penalty, the simpler probe)."""
    uniq = np.unique(groups)
    if len(uniq) < 2:
        return max(cfg.lambdas)
    fit = split_groups(groups, cfg.val_frac, cfg.seed)
    model = Ridge(X[fit], Y[fit])
    best, best_lam = -np.inf, max(cfg.lambdas)
    for lam in sorted(cfg.lambdas, reverse=True):
        s = score(model.predict(X[~fit], lam), ~fit)
        if s > best + 1e-12:
            best, best_lam = s, lam
    return best_lam


def probe_classes(
    X: np.ndarray, y: np.ndarray, groups: np.ndarray, train: np.ndarray, cfg: ProbeConfig = ProbeConfig()
) -> ProbeResult:
    """Fit a ridge classifier on rows `train` (penalty chosen within them), score accuracy on the others
    beside the training majority class."""
    X, y, groups, train = np.asarray(X), np.asarray(y), np.asarray(groups), np.asarray(train, bool)
    if len(X) != len(y) or len(y) != len(groups) or len(y) != len(train):
        raise ValueError(f"probe_classes: {len(X)} rows, {len(y)} labels, {len(groups)} groups, {len(train)}")
    if train.all() or not train.any():
        raise ValueError("probe_classes: the split leaves no training or no test rows")
    classes, codes = np.unique(y[train], return_inverse=True)
    onehot = np.eye(len(classes))[codes]
    Xtr, gtr = X[train], groups[train]

    def acc(pred: np.ndarray, rows: np.ndarray) -> float:
        return float((pred.argmax(1) == codes[rows]).mean())

    lam = _choose(Xtr, onehot, gtr, cfg, acc)
    pred = classes[Ridge(Xtr, onehot).predict(X[~train], lam).argmax(1)]
    majority = classes[np.bincount(codes).argmax()]
    return ProbeResult(
        "class",
        float((pred == y[~train]).mean()),
        float((y[~train] == majority).mean()),
        int(train.sum()),
        int((~train).sum()),
        lam,
        len(classes),
    )


def probe_values(
    X: np.ndarray, Y: np.ndarray, groups: np.ndarray, train: np.ndarray, cfg: ProbeConfig = ProbeConfig()
) -> ProbeResult:
    """Fit a ridge regression of the vectors `Y` (e.g. a box centre) on rows `train`, score the mean
    Euclidean error on the others beside the error of the training mean."""
    X, groups, train = np.asarray(X), np.asarray(groups), np.asarray(train, bool)
    Y = np.asarray(Y, np.float64).reshape(len(X), -1)
    if train.all() or not train.any():
        raise ValueError("probe_values: the split leaves no training or no test rows")
    Xtr, Ytr, gtr = X[train], Y[train], groups[train]

    def neg_err(pred: np.ndarray, rows: np.ndarray) -> float:
        return -float(np.linalg.norm(pred - Ytr[rows], axis=1).mean())

    lam = _choose(Xtr, Ytr, gtr, cfg, neg_err)
    pred = Ridge(Xtr, Ytr).predict(X[~train], lam)
    err = float(np.linalg.norm(pred - Y[~train], axis=1).mean())
    base = float(np.linalg.norm(Ytr.mean(0) - Y[~train], axis=1).mean())
    return ProbeResult("value", err, base, int(train.sum()), int((~train).sum()), lam)


# ---------------------------------------------------------------------------------------------------------
# labelled scenes


BOX_Q = re.compile(r"^Where is the (.+) in the (\S+) view\? Give its box")
WHERE_Q = re.compile(r"^Where is the (.+)\?$")
BOX_A = re.compile(r"^\[(\d+), (\d+), (\d+), (\d+)\]$")


def labelled_from_record(rec: dict[str, Any], split: str = "scenes") -> LabelledScene:
    """A record of a held-out knowledge split (`ervla.vlm.corpus`, every question a scene supports) -> a
    LabelledScene without re-rendering: objects from "Where is the X?" (location), their boxes per view
    from the box questions (the simulator's segmentation boxes), owner maps painted from the boxes, largest
    first (a box over-covers its object, so a smaller object in front keeps its pixels). A split that keeps
    only some questions (train, compositions) names only some objects: its cells would be mislabelled."""
    from ervla.envs.tabletop.catalog import CATALOG
    from ervla.vlm.scenes import Scene, SceneObject

    kinds = {k.name: k for k in CATALOG.values()}
    objects: dict[str, SceneObject] = {}
    boxes: dict[str, dict[str, list[int]]] = {}
    closed = False
    for question, answer in rec["qa"]:
        closed |= question == "Is the gripper open or closed?" and answer == "closed"
        m = BOX_Q.match(question)
        if m and BOX_A.match(answer):
            boxes.setdefault(m.group(1), {})[m.group(2)] = [int(v) for v in BOX_A.match(answer).groups()]
            continue
        m = WHERE_Q.match(question)
        if m and " at [" not in question:
            name = m.group(1)
            if name not in kinds:
                raise ValueError(f"record {rec.get('id')!r}: object {name!r} is not in the catalog")
            objects[name] = SceneObject(name, kinds[name], (float("nan"), float("nan")), answer)
    for name, b in boxes.items():
        if name not in objects:
            raise ValueError(f"record {rec.get('id')!r}: {name!r} has a box but no 'Where is the {name}?'")
        objects[name].boxes = b
    images = {v: np.asarray(rec["images"][v]) for v in rec["views"]}
    scene_objects = list(objects.values())
    owners = {}
    for v, img in images.items():
        H, W = img.shape[:2]
        own = np.full((H, W), -1, np.int16)
        painted = [(i, o.boxes[v]) for i, o in enumerate(scene_objects) if v in o.boxes]
        for i, (x1, y1, x2, y2) in sorted(painted, key=lambda t: -(t[1][2] - t[1][0]) * (t[1][3] - t[1][1])):
            own[y1 * H // 1000 : -(-y2 * H // 1000), x1 * W // 1000 : -(-x2 * W // 1000)] = i
        owners[v] = own
    return LabelledScene(Scene(-1, split, images, scene_objects, closed), owners)


def cell_pixels(image: np.ndarray, grid: tuple[int, int], sub: int = 4) -> np.ndarray:
    """(gh * gw, sub * sub * 3) raster-order mean RGB of every cell on a `sub` x `sub` sub-grid (0-1)."""
    H, W, _ = image.shape
    gh, gw = grid
    ys = np.linspace(0, H, gh * sub + 1).astype(int)
    xs = np.linspace(0, W, gw * sub + 1).astype(int)
    img = np.asarray(image, np.float64) / 255.0
    means = np.array(
        [
            [img[ys[i] : ys[i + 1], xs[j] : xs[j + 1]].mean((0, 1)) for j in range(gw * sub)]
            for i in range(gh * sub)
        ]
    )  # (gh*sub, gw*sub, 3)
    cells = means.reshape(gh, sub, gw, sub, 3).transpose(0, 2, 1, 3, 4)
    return cells.reshape(gh * gw, sub * sub * 3)


# ---------------------------------------------------------------------------------------------------------
# features of a VLM


def box_text(box: Sequence[int]) -> str:
    """ "[x1, y1, x2, y2]" as the knowledge questions write a box."""
    return "[" + ", ".join(str(int(v)) for v in box) + "]"


@dataclass(frozen=True)
class Question:
    """One probe question about one scene: the knowledge corpus's wording, its answer and probe target."""

    scene: int  # index into the scene list
    type: str  # "colour", "identity", "count" or "box"
    question: str  # the user turn, worded as in `ervla.vlm.scenes`
    answer: str  # the exact answer (what the model's own readout is scored on)
    target: Any  # class label, or (cx, cy) on the 0-1000 grid for "box"


def probe_questions(scenes: Sequence[Any], view: str, seed: int) -> list[Question]:
    """Per scene: colour and identity of one object at its box, its box, and the object count (the
    wordings of `ervla.vlm.scenes.scene_questions`; answers read from the scene's labels)."""
    from ervla.data.vqa import box_question

    rng = np.random.default_rng(seed)
    out: list[Question] = []
    for i, s in enumerate(scenes):
        seen = [o for o in s.objects if view in o.boxes]
        if seen:
            o = seen[int(rng.integers(len(seen)))]
            b = o.boxes[view]
            where = f"the object at {box_text(b)} in the {view} view"
            out.append(Question(i, "colour", f"What colour is {where}?", o.kind.color, o.kind.color))
            out.append(Question(i, "identity", f"What is {where}?", o.name, o.name))
            centre = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
            out.append(Question(i, "box", box_question(o.name, view), box_text(b), centre))
        n = sum(o.location == "table" for o in s.objects)
        out.append(Question(i, "count", "How many objects are on the table?", str(n), n))
    return out


@dataclass
class Features:
    """What a VLM computes for a list of probe questions."""

    cells: dict[str, np.ndarray]  # source -> (scenes, views, cells, D) at the image tokens (one per scene)
    grid: tuple[int, int]  # (gh, gw) image tokens per view
    answer: np.ndarray  # (questions, D) last hidden state where each answer starts
    correct: np.ndarray  # (questions,) bool: the model's own teacher-forced exact match


def cell_sources(num_layers: int) -> tuple[str, ...]:
    """Image-token feature sources of an LM with `num_layers` layers (see the module docstring)."""
    return ("tower", *(f"lm{k}" for k in range(num_layers + 1)))


def vlm_features(
    vlm: Any, scenes: Sequence[Any], questions: Sequence[Question], max_pixels: int, batch: int = 32
) -> Features:
    """Run `vlm` on every question (its scene's views, then the question, then the answer) and collect the
    vision tower's output per image token, the LM's hidden states at the image tokens and at the answer's
    start, and the model's own exact match. Image-token features are taken from each scene's first
    question (images precede the question, so causal attention makes them question-independent)."""
    import torch

    from ervla.vlm.pretrain import collate

    model = vlm.model
    was_training = model.training
    model.eval()
    visual = model.model.visual
    merge = int(visual.spatial_merge_size)
    captured: dict[str, Any] = {}
    hook = visual.register_forward_hook(lambda m, i, o: captured.__setitem__("v", o))
    image_id = int(vlm.adapter.image_token_id)
    first: dict[int, int] = {}
    for k, q_ in enumerate(questions):
        first.setdefault(q_.scene, k)
    cells: dict[str, dict[int, np.ndarray]] = {}  # source -> scene -> (views, cells, D)
    answers, correct, grid = [], [], None
    try:
        with torch.no_grad():
            for start in range(0, len(questions), batch):
                chunk = questions[start : start + batch]
                recs = [
                    {
                        "images": scenes[q_.scene].images,
                        "views": tuple(scenes[q_.scene].images),
                        "qa": [(q_.question, q_.answer)],
                    }
                    for q_ in chunk
                ]
                b = collate(vlm, recs, max_pixels)
                out = model(
                    input_ids=b["input_ids"],
                    attention_mask=b["attention_mask"],
                    **vlm.adapter.model_inputs(b),
                    use_cache=False,
                    output_hidden_states=True,
                )
                hs = out.hidden_states
                labels = b["labels"]
                pred = out.logits[:, :-1].argmax(-1)
                target = labels[:, 1:]
                correct += ((pred == target) | (target == -100)).all(-1).tolist()
                start_pos = (labels != -100).int().argmax(1) - 1  # the position that predicts the answer
                answers.append(hs[-1][torch.arange(len(chunk)), start_pos].float().numpy())
                thw = b["image_grid_thw"].tolist()
                g = (thw[0][1] // merge, thw[0][2] // merge)
                if any((t[1] // merge, t[2] // merge) != g for t in thw) or (grid and g != grid):
                    raise ValueError(f"views of different token grids {thw}; render every view at one size")
                grid = g
                n_views, n_cells = len(recs[0]["views"]), g[0] * g[1]
                tower = captured["v"].last_hidden_state.float().reshape(len(chunk), n_views, n_cells, -1)
                is_img = b["input_ids"] == image_id
                for j, q_ in enumerate(chunk):
                    if first[q_.scene] != start + j:
                        continue
                    cells.setdefault("tower", {})[q_.scene] = tower[j].numpy()
                    for d, h in enumerate(hs):
                        rows = h[j][is_img[j]].float().reshape(n_views, n_cells, -1)
                        cells.setdefault(f"lm{d}", {})[q_.scene] = rows.numpy()
    finally:
        hook.remove()
        model.train(was_training)
    if grid is None or len(first) != len(scenes):
        raise ValueError(f"{len(first)} of {len(scenes)} scenes have a question; every scene needs one")
    stacked = {k: np.stack([v[i] for i in range(len(scenes))]) for k, v in cells.items()}
    return Features(stacked, grid, np.concatenate(answers), np.asarray(correct, bool))
