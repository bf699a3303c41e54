"""sr_ps_by_tier.png: SR with its 95% Wilson interval, SR / PS spelled out, a y label."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from ervla.eval.metrics import wilson
from ervla.eval.report import INTERVAL_COLOR, PS_COLOR, SR_COLOR, Y_LABEL, plot_report


def _report(k: int, n: int) -> dict:
    group = {"episodes": n, "successes": k, "success_rate": k / n, "progress_score": 0.9}
    return {"summary": {"overall": group, "by_tier": {"basic": group}, "by_perturbation": {}}}


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the True runs of a 1-D mask."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2], strict=True))


@pytest.mark.parametrize(("k", "n"), [(5, 10), (0, 4), (20, 20)])
def test_the_sr_bar_carries_its_wilson_interval(tmp_path, k, n):
    img = np.asarray(Image.open(plot_report(_report(k, n), tmp_path / "p.png")).convert("RGB")).astype(int)
    img = img[img.shape[0] // 4 :]  # below the header and its legend swatches
    sr = (img == SR_COLOR).all(-1)
    ps_rows = np.flatnonzero((img == PS_COLOR).all(-1).any(1))
    base = ps_rows.max() + 1  # the bars stand on one baseline; PS (0.9) is always drawn
    height = (base - ps_rows.min()) / 0.9  # pixels per unit
    cols = np.flatnonzero(sr.any(0)) if sr.any() else None
    whisker = np.abs(img - INTERVAL_COLOR).max(-1) <= 2
    if cols is not None:
        centre = int(cols.mean().round())
    else:  # SR 0: no bar; the whisker stands left of the PS bar
        centre = int(np.flatnonzero(whisker[base - int(height * 0.3) : base].any(0)).mean().round())
    start, stop = max(_runs(whisker[:, centre]), key=lambda r: r[1] - r[0])
    lo, hi = wilson(k, n)
    assert abs((base - start) / height - hi) < 0.03  # the whisker's top is the interval's upper end
    assert abs((base - stop) / height - lo) < 0.03


def test_the_plot_spells_out_sr_and_ps_and_has_a_y_label(tmp_path, monkeypatch):
    import PIL.ImageDraw

    written: list[str] = []
    real = PIL.ImageDraw.ImageDraw.text

    def text(self, xy, t, *a, **kw):
        written.append(t)
        return real(self, xy, t, *a, **kw)

    monkeypatch.setattr(PIL.ImageDraw.ImageDraw, "text", text)
    plot_report(_report(5, 10), tmp_path / "p.png", title="demo: clearing/basic/red_can")
    assert {"SR = success rate", "PS = progress score", "95% interval of SR (Wilson)", Y_LABEL} <= set(
        written
    )
