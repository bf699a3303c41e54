"""Metrics and reports of an evaluation: success rate (SR) and progress score (PS).

SR = fraction of episodes the simulator judged successful; PS = mean final progress (fraction of the
task's subtasks done at the end of the episode, 1.0 on success). Both are aggregated overall, by tier, by
family, by perturbation setting and by task. `write_report` writes `report.json` (config, summary, every
episode record; atomically) and `sr_ps_by_tier.png` (a bar plot, drawn with PIL).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ervla.io_utils import atomic_path, atomic_write_json

REPORT_FILE = "report.json"
PLOT_FILE = "sr_ps_by_tier.png"
REPORT_FORMAT = "ervla.eval/1"
_TIER_ORDER = ("basic", "distractors", "semantic", "long_horizon")


def _as_dict(r) -> dict:
    return r if isinstance(r, Mapping) else r.to_dict()


def _stats(rows: list[dict]) -> dict:
    from ervla.eval.metrics import phase_rates

    n = len(rows)
    ok = sum(bool(r["success"]) for r in rows)
    out = {
        "episodes": n,
        "successes": ok,
        "success_rate": ok / n if n else 0.0,
        "progress_score": sum(float(r["progress"]) for r in rows) / n if n else 0.0,
    }
    phases = phase_rates([r["subtasks"] for r in rows if r.get("subtasks")])
    if phases:  # {"open", "pick", "put"}: fraction of each phase's subtasks reached at any step
        out["phases_reached"] = phases
    return out


def _group(rows: list[dict], key: str, order: Iterable[str] = ()) -> dict[str, dict]:
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(str(r[key]), []).append(r)
    order = list(order)
    keys = [k for k in order if k in groups] + sorted(k for k in groups if k not in order)
    return {k: _stats(groups[k]) for k in keys}


def aggregate(records: Iterable[Any]) -> dict:
    """{"overall", "by_tier", "by_family", "by_perturbation", "by_task"}: each {episodes, successes,
    success_rate, progress_score}. Records are `EpisodeRecord`s or their dicts."""
    rows = [_as_dict(r) for r in records]
    return {
        "overall": _stats(rows),
        "by_tier": _group(rows, "tier", _TIER_ORDER),
        "by_family": _group(rows, "family", ("drawer", "clearing")),
        "by_perturbation": _group(rows, "perturbations", ("none",)),
        "by_task": _group(rows, "task_id"),
    }


def build_report(result, references: Mapping[str, Any] | None = None) -> dict:
    """The JSON-ready report of an `EvalResult`; `references` {name: EvalResult} (the scripted expert, a
    random policy) ran on the same tasks, seeds and budget and are reported beside it."""
    rep = {
        "format": REPORT_FORMAT,
        "config": result.config.to_dict(),
        "summary": aggregate(result.records),
        "records": [_as_dict(r) for r in result.records],
        "wall_s": float(result.wall_s),
        "stops": _stops(result.records),
    }
    if getattr(result, "unsupported", None):  # LIBERO tasks the policy cannot attempt: {task id: reason}
        rep["unsupported"] = dict(result.unsupported)
    rep["references"] = {
        name: {"summary": aggregate(ref.records), "records": [_as_dict(r) for r in ref.records]}
        for name, ref in (references or {}).items()
    }
    return rep


def _stops(records: Iterable[Any]) -> dict[str, int]:
    """How many episodes ended by success, by the step budget, and by early termination (stalled)."""
    out = {"success": 0, "budget": 0, "stalled": 0}
    for r in records:
        stop = _as_dict(r).get("stop", "budget")
        out[stop] = out.get(stop, 0) + 1
    return out


def write_report(
    result,
    out_dir: str | Path,
    plot: bool = True,
    references: Mapping[str, Any] | None = None,
    title: str = "",
    policy: Mapping[str, Any] | None = None,
    protocol: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """Write report.json (and the SR/PS plot) under `out_dir`; -> {"report": path, "plot": path}.
    `policy`: the settings the policy acted with (head, mode, noise scale, snapping, clipping), recorded
    under "policy" so a figure can be told apart from one made with other eval-time settings. `protocol`:
    the protocol record (`ervla.eval.protocol.tabletop_protocol`: the settings, "standard" or the list of
    deviations), recorded under "protocol" and printed in the plot's header."""
    out_dir = Path(out_dir)
    rep = build_report(result, references)
    if policy is not None:
        rep["policy"] = dict(policy)
    if protocol is not None:
        rep["protocol"] = dict(protocol)
    paths = {"report": out_dir / REPORT_FILE}
    atomic_write_json(paths["report"], rep)
    if plot:
        paths["plot"] = out_dir / PLOT_FILE
        plot_report(rep, paths["plot"], title=title)
    return paths


def load_report(path: str | Path) -> dict:
    """A report written by `write_report` (a report.json path or its folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / REPORT_FILE
    rep = json.loads(path.read_text())
    if rep.get("format") != REPORT_FORMAT:
        raise ValueError(f"{path}: format {rep.get('format')!r}, expected {REPORT_FORMAT!r}")
    return rep


def format_summary(
    summary: Mapping[str, Any], references: Mapping[str, Mapping[str, Any]] | None = None
) -> str:
    """A plain-text table of SR/PS per group (for logs and the CLI); `references` {name: summary} adds an
    SR column per reference policy (the same groups, the same seeds and budget)."""
    refs = dict(references or {})
    head = f"{'group':<48} {'n':>4} {'SR':>6} {'PS':>6}" + "".join(f" {'SR ' + n:>10}" for n in refs)
    lines = [head]

    def row(name: str, part: str | None, key: str, s: Mapping[str, Any]) -> str:
        line = f"{name:<48} {s['episodes']:>4} {s['success_rate']:>6.3f} {s['progress_score']:>6.3f}"
        for ref in refs.values():
            rs = ref["overall"] if part is None else ref.get(part, {}).get(key)
            line += f" {rs['success_rate']:>10.3f}" if rs else f" {'-':>10}"
        return line

    lines.append(row("overall", None, "", summary["overall"]))
    for part in ("by_tier", "by_family", "by_perturbation", "by_task"):
        for k, s in summary[part].items():
            lines.append(row(f"{part[3:]}:{k}", part, k, s))
    return "\n".join(lines)


def plot_by_tier(by_tier: Mapping[str, Mapping[str, Any]], path: str | Path) -> Path:
    """SR/PS bars per tier alone (no references): `plot_report` of a summary with only `by_tier`."""
    return plot_report({"summary": {"by_tier": by_tier, "by_perturbation": {}}}, path)


SR_COLOR, PS_COLOR = (59, 111, 182), (227, 146, 58)
INTERVAL_COLOR = (20, 20, 20)  # SR's 95% interval whiskers
Y_LABEL = "success rate / progress (0-1)"


def y_label(img, text: str, font, x: int, y_mid: float) -> None:
    """`text` written bottom-to-top left of a panel, centred on `y_mid`."""
    from PIL import Image, ImageDraw

    w = int(ImageDraw.Draw(img).textlength(text, font=font)) + 4
    strip = Image.new("RGB", (w, font.size + 6), "white")
    ImageDraw.Draw(strip).text((2, 1), text, fill=(60, 60, 60), font=font)
    strip = strip.rotate(90, expand=True)
    img.paste(strip, (x, int(y_mid - strip.height / 2)))


REF_STYLE = {"expert": ((20, 20, 20), False), "random": ((150, 150, 150), True)}  # colour, dashed


def _budget_text(cfg: Mapping[str, Any], records: list[dict]) -> str:
    ms = cfg.get("max_steps")
    if isinstance(ms, Mapping):
        return "step budget " + ", ".join(f"{k}={v}" for k, v in ms.items()) + " (other tiers: the env's)"
    if ms:
        return f"step budget {ms}"
    budgets = sorted({int(r.get("budget", 0)) for r in records if r.get("budget")})
    if budgets:
        span = f"{budgets[0]}" if len(budgets) == 1 else f"{budgets[0]}-{budgets[-1]}"
        return f"step budget {span} (the env's)"
    return "step budget: the env's"


def plot_report(rep: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """The report as one PNG: SR and PS bars by tier and by perturbation setting, SR with its 95% Wilson
    interval, each reference policy's SR as a line across its group, the step budget, episode counts and
    stop reasons; written atomically."""
    from PIL import Image, ImageDraw, ImageFont

    from ervla.eval.metrics import wilson

    path = Path(path)
    summ = rep["summary"]
    refs = {n: r["summary"] for n, r in (rep.get("references") or {}).items()}
    cfg = rep.get("config") or {}
    records = [dict(r) for r in rep.get("records") or []]
    panels = [("by tier", "by_tier"), ("by perturbation", "by_perturbation")]
    panels = [(t, k) for t, k in panels if summ.get(k)]
    font = ImageFont.load_default(size=15)
    small = ImageFont.load_default(size=13)
    big = ImageFont.load_default(size=19)
    n_groups = max((len(summ[k]) for _, k in panels), default=1)
    slot, left, right = 150, 84, 20
    W = max(860, left + right + slot * n_groups)
    ph, head, foot = 230, 132, 56  # panel plot height, header height, per-panel label space
    H = head + len(panels) * (ph + foot + 34) + 10
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    overall = summ.get("overall", {})
    title = title or "Closed-loop evaluation: success rate (SR) and progress score (PS)"
    d.text((left, 10), title, fill="black", font=big)
    sub = [_budget_text(cfg, records)]
    if overall:
        sub.insert(0, f"{overall['episodes']} episodes, SR {overall['success_rate']:.2f}, "
                      f"PS {overall['progress_score']:.2f}")  # fmt: skip
    if cfg.get("stall_steps"):
        sub.append(f"early stop after {cfg['stall_steps']} steps without progress or motion")
    stops = rep.get("stops")
    if stops:
        sub.append("ended: " + ", ".join(f"{k} {v}" for k, v in stops.items()))
    proto = rep.get("protocol")
    if proto:  # the standard protocol, or how many ways it departs (report.json lists them)
        n_dev = len(proto.get("deviations") or [])
        sub.append("protocol: standard" if proto.get("standard") else f"protocol: {n_dev} deviation(s)")
    d.text((left, 36), "  |  ".join(sub[:2]), fill=(60, 60, 60), font=small)
    d.text((left, 54), "  |  ".join(sub[2:]), fill=(60, 60, 60), font=small)
    # legend
    x, y = left, 80
    for label, col in (("SR = success rate", SR_COLOR), ("PS = progress score", PS_COLOR)):
        d.rectangle([x, y, x + 16, y + 14], fill=col)
        d.text((x + 22, y - 1), label, fill="black", font=font)
        x += 34 + int(d.textlength(label, font=font))
    d.line([(x + 8, y), (x + 8, y + 14)], fill=INTERVAL_COLOR, width=2)
    d.text((x + 16, y - 1), "95% interval of SR (Wilson)", fill="black", font=font)
    x += 34 + int(d.textlength("95% interval of SR (Wilson)", font=font))
    x, y = left, y + 20  # the references on a line of their own: the legend stays inside the picture
    for name in refs:
        col, dashed = REF_STYLE.get(name, ((120, 40, 160), False))
        hline(d, x, x + 30, y + 7, col, dashed)
        d.text((x + 36, y - 1), f"{name} SR (same seeds, budget)", fill="black", font=font)
        x += 60 + int(d.textlength(f"{name} SR (same seeds, budget)", font=font))
    top = head
    for ptitle, key in panels:
        groups = summ[key]
        d.text((left, top), ptitle, fill="black", font=font)
        y1 = top + 26 + ph
        for v in (0.0, 0.25, 0.5, 0.75, 1.0):
            yy = y1 - ph * v
            d.line([(left, yy), (W - right, yy)], fill=(225, 225, 225))
            d.text((left - 36, yy - 8), f"{v:.2f}", fill=(90, 90, 90), font=small)
        y_label(img, Y_LABEL, small, x=4, y_mid=y1 - ph / 2)
        d.line([(left, y1), (W - right, y1)], fill="black")
        sl = (W - left - right) / max(1, len(groups))
        for i, (g, st) in enumerate(groups.items()):
            gx = left + i * sl
            bw = min(48.0, sl * 0.3)
            x0 = gx + sl / 2 - bw - 2
            lo, hi = wilson(
                int(st.get("successes", round(st["success_rate"] * st["episodes"]))), st["episodes"]
            )
            for j, (v, col) in enumerate(((st["success_rate"], SR_COLOR), (st["progress_score"], PS_COLOR))):
                xa = x0 + j * (bw + 4)
                d.rectangle([xa, y1 - ph * v, xa + bw, y1], fill=col)
                top = v
                if j == 0:  # SR's 95% interval: a whisker with caps, the value above it
                    xc, top = xa + bw / 2, hi
                    d.line([(xc, y1 - ph * hi), (xc, y1 - ph * lo)], fill=INTERVAL_COLOR, width=2)
                    for yy in (y1 - ph * hi, y1 - ph * lo):
                        d.line([(xc - 6, yy), (xc + 6, yy)], fill=INTERVAL_COLOR, width=2)
                d.text((xa + 2, y1 - ph * top - 17), f"{v:.2f}", fill="black", font=small)
            for name, rs in refs.items():
                r = rs.get(key, {}).get(g)
                if r is None:
                    continue
                col, dashed = REF_STYLE.get(name, ((120, 40, 160), False))
                yy = y1 - ph * r["success_rate"]
                hline(d, gx + 8, gx + sl - 8, yy, col, dashed, width=3)
            label = fit_text(d, str(g), font, sl - 6)
            tw = d.textlength(label, font=font)
            d.text((gx + (sl - tw) / 2, y1 + 6), label, fill="black", font=font)
            n = f"n={st['episodes']}"
            d.text((gx + (sl - d.textlength(n, font=small)) / 2, y1 + 26), n, fill=(90, 90, 90), font=small)
        top = y1 + foot + 8
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG")
    return path


def hline(d, x0: float, x1: float, y: float, col, dashed: bool, width: int = 2) -> None:
    """A horizontal line from `x0` to `x1` at `y`; dashed (7 px on, 5 off): the random reference's style."""
    if not dashed:
        d.line([(x0, y), (x1, y)], fill=col, width=width)
        return
    x = x0
    while x < x1:
        d.line([(x, y), (min(x + 7, x1), y)], fill=col, width=width)
        x += 12


def fit_text(d, text: str, font, width: float) -> str:
    """`text`, shortened with an ellipsis to fit `width` pixels."""
    if d.textlength(text, font=font) <= width:
        return text
    while len(text) > 1 and d.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."
