"""The picture of a `benchmarks/learning.py` report (its learning.json): closed-loop success rate (SR) with
its 95% Wilson interval per family/tier, one bar per head, the scripted expert and the random policy as
lines across each group; and, when the report judged the suite's perturbation axes, a second panel with
the choice head on each axis beside the expert and random on that axis. Drawn in the evaluation plot's
style (`ervla.eval.report.plot_report`: its colours, whiskers, reference lines and fonts), with PIL.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ervla.eval.metrics import wilson
from ervla.eval.report import INTERVAL_COLOR, PS_COLOR, REF_STYLE, SR_COLOR, fit_text, hline, y_label
from ervla.io_utils import atomic_path

PLOT_FILE = "learning.png"
REFERENCES = ("expert", "random")  # the rows of a closed-loop table that are references, not heads
AXIS_HEAD = "choice head"  # the head learning.py judges under each perturbation axis
# one colour per head, the same in every panel and every run (the choice head and the DiT keep the
# evaluation plot's SR / PS colours); a head not named here takes the next of OTHER_COLORS
HEAD_COLORS = {
    "choice head": SR_COLOR,
    "flow (DiT)": PS_COLOR,
    "flow, noise 0": (84, 158, 90),
    "choice head, shuffled instructions": (168, 128, 204),
}
OTHER_COLORS = ((196, 78, 82), (100, 181, 205), (140, 110, 80), (220, 190, 60))
GRID_COLOR = (225, 225, 225)
Y_LABEL = "success rate (0-1)"
PANEL_H, LEFT, RIGHT = 230, 84, 20  # plot height of a panel (px per unit SR), margins


@dataclass(frozen=True)
class Group:
    """One group of bars: its label, each head's SR stats, and the references' stats on the same episodes.
    Stats are learning.json's {"success_rate", "ci95", "episodes", ...}."""

    label: str
    bars: tuple[tuple[str, Mapping[str, Any]], ...]
    refs: tuple[tuple[str, Mapping[str, Any]], ...]


@dataclass(frozen=True)
class Panel:
    title: str
    groups: tuple[Group, ...]


def _heads(table: Mapping[str, Any]) -> list[str]:
    return [h for h in table if h not in REFERENCES]


def _main_settings(cl: Mapping[str, Any], evals: Sequence[str] | None) -> list[str]:
    """The settings every head was judged on: the target's `evals`; the rest of `closed_loop` are axes."""
    main = [e for e in (evals or ()) if e in cl]
    if not main:  # an older report without "evals": the settings judged with more than the axis head
        main = [s for s, t in cl.items() if set(_heads(t)) - {AXIS_HEAD}] or list(cl)[:1]
    return main


def learning_panels(rep: Mapping[str, Any]) -> list[Panel]:
    """What the picture shows, as data: a panel per evaluation setting the heads were judged on (groups:
    "all" then each family/tier when there are several, else one group named by the report's tasks), then
    a panel of the choice head per perturbation axis ("none" = the first setting) when there are axes."""
    cl = rep.get("closed_loop") or {}
    if not cl:
        raise ValueError("learning report has no 'closed_loop' table: nothing to draw; run the benchmark")
    main = _main_settings(cl, rep.get("evals"))
    panels = []
    for s in main:
        table = cl[s]
        fams: list[str] = []
        for h in table.values():
            fams += [g for g in h.get("by_family_tier") or {} if g not in fams]
        labels = ["all", *fams] if fams else [str(rep.get("tasks") or "all")]
        groups = []
        for i, label in enumerate(labels):
            pick = (lambda r: r) if i == 0 else (lambda r, g=label: (r.get("by_family_tier") or {}).get(g))
            bars = tuple((h, pick(table[h])) for h in _heads(table) if pick(table[h]))
            refs = tuple((r, pick(table[r])) for r in REFERENCES if r in table and pick(table[r]))
            groups.append(Group(label, bars, refs))
        where = "start as demonstrated" if s == "" else s
        panels.append(Panel(f"SR by family/tier ({where})", tuple(groups)))
    axes = [s for s in cl if s not in main]
    if axes:
        groups = []
        for s, label in [(main[0], "none"), *((a, a.split("=")[0]) for a in axes)]:
            table = cl[s]
            if AXIS_HEAD not in table:
                continue
            refs = tuple((r, table[r]) for r in REFERENCES if r in table)
            groups.append(Group(label, ((AXIS_HEAD, table[AXIS_HEAD]),), refs))
        strengths = sorted({a.split("=", 1)[1] for a in axes if "=" in a})
        at = f", strength {', '.join(strengths)}" if strengths else ""
        panels.append(Panel(f"{AXIS_HEAD} SR by perturbation axis (each alone{at})", tuple(groups)))
    return panels


def _interval(st: Mapping[str, Any]) -> tuple[float, float]:
    if st.get("ci95") is not None:
        lo, hi = st["ci95"]
        return float(lo), float(hi)
    n = int(st["episodes"])
    return wilson(round(float(st["success_rate"]) * n), n)


def head_colors(panels: Sequence[Panel]) -> dict[str, tuple[int, int, int]]:
    """Each head of the picture -> its bar colour."""
    out: dict[str, tuple[int, int, int]] = {}
    spare = iter(OTHER_COLORS * 4)
    for p in panels:
        for g in p.groups:
            for h, _ in g.bars:
                if h not in out:
                    out[h] = HEAD_COLORS.get(h) or next(spare)
    return out


def _subtitle(rep: Mapping[str, Any]) -> str:
    parts = []
    if rep.get("tasks"):
        spread = rep.get("layout_spread")
        parts.append(str(rep["tasks"]) + (f" (layout spread {spread:g})" if spread is not None else ""))
    if rep.get("steps"):
        run = f"{rep['steps']} steps"
        if rep.get("train_wall_min") is not None:
            run += f" in {rep['train_wall_min']:.1f} min"
        if rep.get("cores"):
            run += f" on {rep['cores']} core(s)"
        parts.append(run)
    if rep.get("eval_seed") is not None:
        parts.append(f"eval seeds from {rep['eval_seed']}, {rep.get('eval_episodes_per_task', '?')} per task")
    return "  |  ".join(parts)


def _legend(d, items: list[tuple[str, Any]], font, x0: int, y: int, width: int) -> int:
    """Legend entries wrapped over lines inside `width`; -> the y below the last line. An entry's mark is
    a colour (a swatch), "whisker", or a reference name (its line style)."""
    x = x0
    for label, mark in items:
        w = 40 + int(d.textlength(label, font=font))
        if x > x0 and x + w > x0 + width:
            x, y = x0, y + 20
        if mark == "whisker":
            d.line([(x + 8, y), (x + 8, y + 14)], fill=INTERVAL_COLOR, width=2)
            d.text((x + 16, y - 1), label, fill="black", font=font)
            x += w - 12
            continue
        if isinstance(mark, str):
            col, dashed = REF_STYLE.get(mark, ((120, 40, 160), False))
            hline(d, x, x + 30, y + 7, col, dashed)
            d.text((x + 36, y - 1), label, fill="black", font=font)
            x += w + 10
            continue
        d.rectangle([x, y, x + 16, y + 14], fill=mark)
        d.text((x + 22, y - 1), label, fill="black", font=font)
        x += w - 6
    return y + 20


def plot_learning(rep: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """learning.json `rep` as one PNG at `path` (see the module docstring); written atomically."""
    target = rep.get("target")
    title = title or (f"learning benchmark ({target}): " if target else "") + "closed-loop success rate"
    return draw_panels(learning_panels(rep), path, title, _subtitle(rep))


def draw_panels(panels: Sequence[Panel], path: str | Path, title: str, subtitle: str = "") -> Path:
    """Panels of SR bars with their intervals and reference lines as one PNG at `path`, written atomically
    (the learning benchmark's picture, and any study that groups SR the same way)."""
    from PIL import Image, ImageDraw, ImageFont

    colors = head_colors(panels)
    font = ImageFont.load_default(size=15)
    small = ImageFont.load_default(size=13)
    big = ImageFont.load_default(size=19)
    bw, gap = 34, 4  # bar width and the space between bars of a group
    need = max(
        sum(max(150, len(g.bars) * (bw + gap) + 40) for g in p.groups) for p in panels
    )  # each group wide enough for its bars and its label
    W = max(860, LEFT + RIGHT + need)
    probe = ImageDraw.Draw(Image.new("RGB", (W, 10)))
    items: list[tuple[str, Any]] = [(h, c) for h, c in colors.items()]
    items.append(("95% interval of SR (Wilson)", "whisker"))
    refs = [r for r in REFERENCES if any(n == r for p in panels for g in p.groups for n, _ in g.refs)]
    items += [(f"{r} SR (same seeds, budget)", r) for r in refs]
    head = _legend(probe, items, font, LEFT, 80, W - LEFT - RIGHT) + 12
    foot = 26 + 16 * (1 + len(REFERENCES)) + 4  # per-panel label space: group label, n, the references' rates
    H = head + len(panels) * (PANEL_H + foot + 34) + 10
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    d.text((LEFT, 10), title, fill="black", font=big)
    d.text((LEFT, 38), subtitle, fill=(60, 60, 60), font=small)
    _legend(d, items, font, LEFT, 80, W - LEFT - RIGHT)
    top = head
    for panel in panels:
        d.text((LEFT, top), panel.title, fill="black", font=font)
        y1 = top + 26 + PANEL_H
        for v in (0.0, 0.25, 0.5, 0.75, 1.0):
            yy = y1 - PANEL_H * v
            d.line([(LEFT, yy), (W - RIGHT, yy)], fill=GRID_COLOR)
            d.text((LEFT - 36, yy - 8), f"{v:.2f}", fill=(90, 90, 90), font=small)
        y_label(img, Y_LABEL, small, x=4, y_mid=y1 - PANEL_H / 2)
        sl = (W - LEFT - RIGHT) / max(1, len(panel.groups))
        for i, g in enumerate(panel.groups):
            gx = LEFT + i * sl
            x0 = gx + (sl - len(g.bars) * (bw + gap) + gap) / 2
            values = []  # (x, y, text) of each bar's rate, written after the reference lines
            for j, (h, st) in enumerate(g.bars):
                xa, v = x0 + j * (bw + gap), float(st["success_rate"])
                lo, hi = _interval(st)
                if v > 0:
                    d.rectangle([xa, y1 - PANEL_H * v, xa + bw, y1], fill=colors[h])
                xc = xa + bw / 2  # the 95% interval: a whisker with caps, the value above it
                d.line([(xc, y1 - PANEL_H * hi), (xc, y1 - PANEL_H * lo)], fill=INTERVAL_COLOR, width=2)
                for yy in (y1 - PANEL_H * hi, y1 - PANEL_H * lo):
                    d.line([(xc - 6, yy), (xc + 6, yy)], fill=INTERVAL_COLOR, width=2)
                values.append((xa + 2, y1 - PANEL_H * hi - 17, f"{v:.2f}"))
            d.line([(gx, y1), (gx + sl, y1)], fill="black")  # the axis, over the bars' feet
            for name, rs in g.refs:
                col, dashed = REF_STYLE.get(name, ((120, 40, 160), False))
                hline(d, gx + 8, gx + sl - 8, y1 - PANEL_H * float(rs["success_rate"]), col, dashed, width=3)
            for x, y, t in values:  # on a white plate: a reference line may pass behind a value
                d.rectangle(d.textbbox((x, y), t, font=small), fill="white")
                d.text((x, y), t, fill="black", font=small)
            label = fit_text(d, g.label, font, sl - 6)
            d.text((gx + (sl - d.textlength(label, font=font)) / 2, y1 + 6), label, fill="black", font=font)
            ns = sorted({int(st["episodes"]) for _, st in g.bars})
            lines = ["n=" + "/".join(map(str, ns))]
            # the references' rates in words too: a line at 0 sits on the axis
            lines += [f"{n} {float(r['success_rate']):.2f}" for n, r in g.refs]
            for k, t in enumerate(lines):
                t = fit_text(d, t, small, sl - 6)
                tx = gx + (sl - d.textlength(t, font=small)) / 2
                d.text((tx, y1 + 26 + 16 * k), t, fill=(90, 90, 90), font=small)
        top = y1 + foot + 8
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG")
    return Path(path)
