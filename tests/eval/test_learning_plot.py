"""learning.png: the bars, whiskers and reference lines drawn are the report's rates, intervals and panels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ervla.eval.learning_plot import (
    GRID_COLOR,
    INTERVAL_COLOR,
    PLOT_FILE,
    REF_STYLE,
    head_colors,
    learning_panels,
    plot_learning,
)
from ervla.eval.metrics import wilson

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "learning.py"
FAMS = ("clearing/basic", "drawer/basic")
HEADS = ("choice head", "flow (DiT)", "flow, noise 0", "choice head, shuffled instructions")


def _rate(k: int, n: int) -> dict:
    return {"success_rate": k / n, "ci95": list(wilson(k, n)), "episodes": n, "progress": k / n}


def _entry(per_fam: dict[str, tuple[int, int]]) -> dict:
    k, n = sum(v[0] for v in per_fam.values()), sum(v[1] for v in per_fam.values())
    by = {g: _rate(*v) for g, v in per_fam.items()} if len(per_fam) > 1 else {}
    return {**_rate(k, n), "wall_s": 1.0, "by_family_tier": by}


# successes out of 30 per family: each head's bar well above 0, its interval clear of the expert's line
HITS = {HEADS[0]: (21, 12), HEADS[1]: (9, 15), HEADS[2]: (24, 18), HEADS[3]: (8, 6)}
EXPERT, RANDOM = (29, 28), (3, 2)


def _report(axes: bool) -> dict:
    table = {h: _entry(dict(zip(FAMS, [(a, 30), (b, 30)], strict=True))) for h, (a, b) in HITS.items()}
    table["expert"] = _entry(dict(zip(FAMS, [(EXPERT[0], 30), (EXPERT[1], 30)], strict=True)))
    table["random"] = _entry(dict(zip(FAMS, [(RANDOM[0], 30), (RANDOM[1], 30)], strict=True)))
    cl = {"": table}
    if axes:  # learning.py --axes: the choice head and the references alone on each axis
        for axis, (k, e) in {"camera": (15, 58), "lighting": (40, 57)}.items():
            cl[f"{axis}=0.5"] = {
                "choice head": _entry({"all": (k, 60)}),
                "expert": _entry({"all": (e, 60)}),
                "random": _entry({"all": (4, 60)}),
            }
    return {"target": "multi-basic", "tasks": ",".join(FAMS), "layout_spread": 1.0, "steps": 100,
            "evals": [""], "eval_seed": 1, "eval_episodes_per_task": 5, "closed_loop": cl}  # fmt: skip


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the True runs of a 1-D mask."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _panels(img: np.ndarray) -> list[tuple[int, float]]:
    """(baseline row, px per unit SR) of each panel, top to bottom: a baseline is a black row unbroken
    across the plot, the unit its distance to the topmost grid line (1.0) above it."""
    black = (img == 0).all(-1)
    base = [y for y in range(img.shape[0]) if max((b - a for a, b in _runs(black[y])), default=0) > 700]
    grid = (img == GRID_COLOR).all(-1).mean(1) > 0.3
    out, prev = [], 0
    for b in base:
        top = min(y for y in range(prev, b) if grid[y])
        out.append((b, float(b - top)))
        prev = b + 1
    return out


def _bars(img: np.ndarray, colour, base: int, unit: float, top: int) -> list[tuple[float, float, float]]:
    """(SR, interval low, interval high) of each bar of `colour` standing on `base`, left to right."""
    part = img[top : base + 1]
    mask = (part == colour).all(-1)
    whisker = np.abs(part - INTERVAL_COLOR).max(-1) <= 2
    out = []
    for a, b in _runs(mask[-2]):  # the bars' columns just above the baseline
        edge = np.flatnonzero(mask[:, a])  # the bar's left edge: no whisker on it
        centre = a + int(whisker[:, a:b].sum(0).argmax())
        start, stop = max(_runs(whisker[:, centre]), key=lambda r: r[1] - r[0])
        bar_top = edge.min()
        out.append(
            ((len(part) - 1 - bar_top) / unit, (len(part) - 1 - stop) / unit, (len(part) - 1 - start) / unit)
        )
    return out


def _groups(panel) -> list[str]:
    return [g.label for g in panel.groups]


def test_the_panels_hold_the_reports_groups_and_heads():
    panels = learning_panels(_report(axes=True))
    assert [_groups(p) for p in panels] == [["all", *FAMS], ["none", "camera", "lighting"]]
    assert [h for h, _ in panels[0].groups[1].bars] == list(HEADS)
    assert [r for r, _ in panels[0].groups[1].refs] == ["expert", "random"]
    assert [h for g in panels[1].groups for h, _ in g.bars] == ["choice head"] * 3
    assert len(learning_panels(_report(axes=False))) == 1
    # one family: one group, named by the report's tasks
    one = _report(axes=False)
    for r in one["closed_loop"][""].values():
        r["by_family_tier"] = {}
    one["tasks"] = "clearing/basic"
    assert [_groups(p) for p in learning_panels(one)] == [["clearing/basic"]]


@pytest.mark.parametrize("axes", [True, False])
def test_drawn_bars_whiskers_and_references_are_the_reports(tmp_path, axes):
    rep = _report(axes)
    path = plot_learning(rep, tmp_path / PLOT_FILE)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pil = Image.open(path)
    img = np.asarray(pil.convert("RGB")).astype(int)
    panels = _panels(img)
    assert len(panels) == (2 if axes else 1)
    assert pil.size[0] >= 860
    colours = head_colors(learning_panels(rep))
    assert len(set(colours.values())) == len(HEADS)  # each head its own colour
    cl = rep["closed_loop"]
    (b0, u0) = panels[0]
    top = b0 - int(u0) - 30  # the plot area: no legend swatch above it
    assert u0 == pytest.approx(230, abs=1)
    for h in HEADS:
        want = [cl[""][h]] + [cl[""][h]["by_family_tier"][f] for f in FAMS]
        got = _bars(img, colours[h], b0, u0, top)
        assert len(got) == 3, h  # "all" and each family
        for (sr, lo, hi), w in zip(got, want, strict=True):
            assert sr == pytest.approx(w["success_rate"], abs=0.01), h
            assert lo == pytest.approx(w["ci95"][0], abs=0.015), h
            assert hi == pytest.approx(w["ci95"][1], abs=0.015), h
    # the references: a line across each group at their rate (random's dashed grey)
    W = img.shape[1]
    slot = (W - 84 - 20) / 3
    for i, want in enumerate([cl[""]["random"]] + [cl[""]["random"]["by_family_tier"][f] for f in FAMS]):
        span = img[top : b0 - 1, int(84 + i * slot + 10) : int(84 + (i + 1) * slot - 10)]
        rows = np.flatnonzero((span == REF_STYLE["random"][0]).all(-1).sum(1) > 20)
        assert (b0 - top - rows.mean()) / u0 == pytest.approx(want["success_rate"], abs=0.01)
    if axes:
        (b1, u1) = panels[1]
        top1 = b1 - int(u1) - 2  # from the 1.0 grid line down: no title text
        got = _bars(img, colours["choice head"], b1, u1, top1)
        want = [cl[s]["choice head"] for s in ("", "camera=0.5", "lighting=0.5")]
        assert [round(g[0], 2) for g in got] == [round(w["success_rate"], 2) for w in want]
        for (_, lo, hi), w in zip(got, want, strict=True):
            assert (lo, hi) == pytest.approx(tuple(w["ci95"]), abs=0.015)
        # the expert's solid line at its rate on each axis, in the group's margin left of the bar
        for i, s in enumerate(("", "camera=0.5", "lighting=0.5")):
            col = int(84 + i * (W - 104) / 3 + 14)
            rows = np.flatnonzero(np.abs(img[top1:b1, col] - REF_STYLE["expert"][0]).max(-1) <= 2)
            assert (b1 - top1 - rows.mean()) / u1 == pytest.approx(cl[s]["expert"]["success_rate"], abs=0.01)


def test_plot_only_redraws_from_learning_json(tmp_path, monkeypatch):
    import runpy
    import sys

    (tmp_path / "learning.json").write_text(json.dumps(_report(axes=True)))
    monkeypatch.setattr(sys, "argv", ["learning.py", "--plot-only", "--out", str(tmp_path)])
    runpy.run_path(str(SCRIPT), run_name="__main__")
    drawn = np.asarray(Image.open(tmp_path / PLOT_FILE).convert("RGB"))
    direct = np.asarray(Image.open(plot_learning(_report(axes=True), tmp_path / "d.png")).convert("RGB"))
    assert np.array_equal(drawn, direct)
    monkeypatch.setattr(sys, "argv", ["learning.py", "--plot-only", "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit, match="does not exist"):
        runpy.run_path(str(SCRIPT), run_name="__main__")
