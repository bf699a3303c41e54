"""`ervla view DATASET`: one self-contained HTML page per call that shows episodes over time, what
LeRobot users get from their dataset visualizer: every camera's frames under a time slider (play/pause,
arrow keys), the actions (and the EE state) as line charts with a cursor at the current frame and one
labelled colour per dimension, and the Embodied-CoT fields of the frame (from `ervla annotate`).

No server and no network: frames are embedded as JPEG data URIs, the charts are inline SVG, the script
is a few lines of plain JavaScript. The page is written atomically and honours the umask. Text from the
dataset (its path, camera names, tasks, CoT) is data, never markup: escaped where it is HTML, and the
embedded JSON has no `<` (`ervla.untrusted.json_for_html`), so a `</script>` or `<!--<script>` in it
cannot end or swallow a script.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from ervla.geometry import ROTATION_WIDTH, continuous_rotation
from ervla.untrusted import json_for_html
from ervla.viz.pictures import colours_for

logger = logging.getLogger(__name__)

# one colour per action/state dimension, the same in every chart (Tableau 10)
DIM_COLOURS = (
    "#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f",
    "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac",
)  # fmt: skip


@dataclass(frozen=True)
class ViewArgs:
    """Write a self-contained HTML page of episodes: camera frames under a time slider, actions and state
    over time, and the Embodied-CoT fields of each frame. Open it in any browser; nothing else is needed."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder (v3.0/v2.1), HDF5 demo file, or a Hub dataset id
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    annotations: Path | None = None  # annotation folder; default <dataset>/annotations/ecot when present
    out: Path | None = None  # the HTML file; default <dataset>/view.html (HDF5: beside the file)
    episodes: tuple[int, ...] = (0,)  # positions of the episodes to show
    views: tuple[str, ...] = ()  # cameras to show; () = all
    max_frames: int = 200  # frames embedded per episode (evenly subsampled beyond that: page size)
    image_width: int = 256  # displayed width of each camera image in pixels (frames are upscaled)
    jpeg_quality: int = 85  # quality of the embedded frames
    overlay: bool = True  # draw each annotated frame's boxes, gripper point and waypoints on it


def _jpeg(frame: np.ndarray, width: int, quality: int) -> str:
    from PIL import Image

    img = Image.fromarray(np.asarray(frame, dtype=np.uint8))
    if img.width != width:
        img = img.resize((width, max(1, round(img.height * width / img.width))), Image.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def action_names(ep: Any) -> list[str]:
    """'main.pos.x', 'main.rot.0', 'main.gripper', ... for each action dimension."""
    names: list[str] = []
    for f in ep.action_spec.fields:
        axes = "xyz" if f.part == "pos" and f.width == 3 else None
        names += [f"{f.arm}.{f.part}" if f.width == 1 else f"{f.arm}.{f.part}.{axes[i] if axes else i}"
                  for i in range(f.width)]  # fmt: skip
    return names[: ep.actions.shape[1]] + [f"a{i}" for i in range(len(names), ep.actions.shape[1])]


def plotted_state(ep: Any) -> np.ndarray:
    """The state as charted: axis-angle rotations made continuous (a top-down gripper sits at angle pi,
    where the stored vector flips and every component jumped across the chart)."""
    state = np.array(ep.state_vector(), dtype=np.float64)
    width, start = ROTATION_WIDTH["axis_angle"], 0
    for _ in ep.arms:  # per arm: pos(3), rot, gripper(1)
        rot = slice(start + 3, start + 3 + width)
        state[:, rot] = continuous_rotation(state[:, rot], "axis_angle")
        start += 3 + width + 1
    return state


def plotted_actions(ep: Any) -> np.ndarray:
    """The actions as charted: absolute rotation targets made continuous (euler angles wrap at +-pi)."""
    actions = np.array(ep.actions, dtype=np.float64)
    spec = ep.action_spec
    if spec.kind == "delta_ee" or not spec.rotation:  # deltas are small: nothing wraps
        return actions
    start = 0
    for f in spec.fields:
        if f.part == "rot" and f.width == ROTATION_WIDTH.get(spec.rotation):
            block = slice(start, start + f.width)
            actions[:, block] = continuous_rotation(actions[:, block], spec.rotation)
        start += f.width
    return actions


def svg_chart(values: np.ndarray, names: list[str], title: str, width: int = 640, height: int = 200) -> str:
    """(T, D) series -> an inline SVG line chart with axes, a legend and a cursor line (id'd by class)."""
    values = np.asarray(values, dtype=np.float64)
    T = len(values)
    pad_l, pad_r, pad_t, pad_b = 48, 150, 22, 24
    w, h = width - pad_l - pad_r, height - pad_t - pad_b
    finite = values[np.isfinite(values)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1

    def x(t: float) -> float:
        return pad_l + (t / max(1, T - 1)) * w

    def y(v: float) -> float:
        return pad_t + (1 - (v - lo) / (hi - lo)) * h

    parts = [
        f'<svg class="chart" data-frames="{T}" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" xmlns="http://www.w3.org/2000/svg" font-size="12">',
        f'<text x="{pad_l}" y="14" font-weight="bold">{html.escape(title)}</text>',
        f'<rect x="{pad_l}" y="{pad_t}" width="{w}" height="{h}" fill="none" stroke="#999"/>',
        f'<text x="{pad_l - 4}" y="{pad_t + 10}" text-anchor="end">{hi:.3g}</text>',
        f'<text x="{pad_l - 4}" y="{pad_t + h}" text-anchor="end">{lo:.3g}</text>',
        f'<text x="{pad_l}" y="{height - 6}">t=0</text>',
        f'<text x="{pad_l + w}" y="{height - 6}" text-anchor="end">t={T - 1}</text>',
    ]
    for d in range(values.shape[1]):
        colour = DIM_COLOURS[d % len(DIM_COLOURS)]
        pts = " ".join(f"{x(t):.1f},{y(v):.1f}" for t, v in enumerate(values[:, d]) if np.isfinite(v))
        parts.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="1.5"/>')
        ly = pad_t + 4 + d * 14
        if ly < height - 4:
            parts.append(f'<rect x="{pad_l + w + 10}" y="{ly}" width="10" height="10" fill="{colour}"/>')
            parts.append(f'<text x="{pad_l + w + 24}" y="{ly + 9}">{html.escape(names[d])}</text>')
    parts.append(
        f'<line class="cursor" x1="{pad_l}" x2="{pad_l}" y1="{pad_t}" y2="{pad_t + h}" stroke="#000" '
        f'stroke-dasharray="3,2" data-x0="{pad_l}" data-w="{w}"/>'
    )
    parts.append("</svg>")
    return "".join(parts)


def cot_rows(ecot: dict[str, Any] | None) -> list[tuple[str, str]]:
    """The frame JSON flattened to (field, text) rows: goal, plan, subtask, reasoning, movement, grounding."""
    if not ecot:
        return [("CoT", "(no annotation for this frame)")]
    rows: list[tuple[str, str]] = []

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}.{k}" if prefix else k, x)
        elif isinstance(v, list) and v and all(isinstance(i, dict) and "subtask" in i for i in v):
            rows.append((prefix, "; ".join(f"{i.get('id', '?')}. {i['subtask']}" for i in v)))
        else:
            rows.append((prefix, v if isinstance(v, str) else json.dumps(v)))

    walk("", ecot)
    return rows


_SCRIPT = """
for (const ep of document.querySelectorAll('.episode')) {
  const data = JSON.parse(ep.querySelector('script.data').textContent);
  const slider = ep.querySelector('input.t'), label = ep.querySelector('.tlabel');
  const imgs = ep.querySelectorAll('img.view'), cot = ep.querySelector('tbody.cot');
  const esc = s => String(s).replace(/[&<>]/g, c => ({'&': '&amp;', '<': '&lt;', '>': '&gt;'})[c]);
  // the slider runs over every step; beyond max_frames only some frames are embedded: show the latest
  // embedded one at or before the step, and say so (it said "frame 1/200" of a 206-step episode)
  const near = [];
  for (let s = 0, i = 0; s < data.length; s++) {
    while (i + 1 < data.t.length && data.t[i + 1] <= s) i++;
    near.push(i);
  }
  function show(t) {
    slider.value = t;
    const i = near[t];
    const shown = `  showing t=${data.t[i]} (${data.t.length} of ${data.length} frames embedded)`;
    label.textContent = `step ${t + 1}/${data.length}  t=${t}  (${(t / data.fps).toFixed(2)} s)` +
      (data.t[i] === t ? '' : shown);
    imgs.forEach((img, v) => { img.src = data.frames[v][i]; });
    for (const c of ep.querySelectorAll('line.cursor')) {
      const x = +c.dataset.x0 + (t / Math.max(1, data.length - 1)) * +c.dataset.w;
      c.setAttribute('x1', x); c.setAttribute('x2', x);
    }
    cot.innerHTML = data.cot[i].map(r => `<tr><th>${esc(r[0])}</th><td>${esc(r[1])}</td></tr>`).join('');
  }
  slider.addEventListener('input', () => show(+slider.value));
  let timer = null;
  ep.querySelector('button.play').addEventListener('click', e => {
    if (timer) { clearInterval(timer); timer = null; e.target.textContent = 'play'; return; }
    e.target.textContent = 'pause';
    timer = setInterval(() => show((+slider.value + 1) % data.length), 1000 / Math.min(data.fps, 15));
  });
  ep.addEventListener('keydown', e => {
    if (e.key === 'ArrowRight') show(Math.min(data.length - 1, +slider.value + 1));
    if (e.key === 'ArrowLeft') show(Math.max(0, +slider.value - 1));
  });
  show(0);
}
"""

LEGEND = (  # the colours of `ervla.annotate.viz.draw_overlay`
    "Drawn on annotated frames: object boxes (one colour per object, labelled), "
    '<b style="color:#e00">red cross</b> = projected gripper point, '
    '<b style="color:#0bb">cyan dots</b> on a white line = its future waypoints.'
)

_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 16px; color: #222; }
.episode { border-top: 2px solid #ccc; padding-top: 8px; margin-top: 16px; }
.views { display: flex; gap: 8px; flex-wrap: wrap; }
figure { margin: 0; } figcaption { text-align: center; font-weight: bold; }
.controls { margin: 8px 0; display: flex; gap: 12px; align-items: center; }
input.t { width: 480px; }
table { border-collapse: collapse; max-width: 1100px; } th, td { text-align: left; vertical-align: top;
  padding: 2px 8px; border-bottom: 1px solid #eee; } th { white-space: nowrap; color: #555; }
"""


def _drawn(ep: Any, view: str, t: int, by_frame: dict[int, Any], args: ViewArgs, colours=None) -> np.ndarray:
    """The frame with its annotation drawn on it (boxes, gripper point, waypoints), when it has one."""
    frame = ep.frames[view][t]
    ecot = by_frame.get(t)
    if not args.overlay or not ecot:
        return frame
    from ervla.annotate.viz import render_view

    scale = max(1, args.image_width // frame.shape[1])
    return render_view(frame, ecot, view, scale=scale, colours=colours)


def episode_section(ep: Any, doc: dict | None, views: list[str], args: ViewArgs) -> str:
    """One episode: views + slider + charts + CoT table, with its data as embedded JSON."""
    T = ep.length
    ts = np.unique(np.linspace(0, T - 1, min(T, args.max_frames)).round().astype(int))
    by_frame = {r["frame_index"]: r["ecot"] for r in (doc or {}).get("frames", [])}
    grounded = (e.get("Grounding", {}).get("visible_objects", {}) for e in by_frame.values())
    colours = colours_for(n for per_view in grounded for b in per_view.values() for n in b)  # whole episode
    frames = [
        [
            _jpeg(_drawn(ep, v, int(t), by_frame, args, colours), args.image_width, args.jpeg_quality)
            for t in ts
        ]
        for v in views
    ]
    data = {
        "t": ts.tolist(),
        "length": T,
        "fps": float(ep.fps),
        "frames": frames,
        "cot": [cot_rows(by_frame.get(int(t))) for t in ts],
    }
    charts = [svg_chart(plotted_actions(ep), action_names(ep), "actions")]
    charts.append(
        svg_chart(plotted_state(ep), ep.state_names(), "state (end effector, rotation as axis-angle)")
    )
    figures = "".join(
        f'<figure><img class="view" width="{args.image_width}" alt="{html.escape(v)}">'
        f"<figcaption>{html.escape(v)}</figcaption></figure>"
        for v in views
    )
    annotated = f"{len(by_frame)} of {T} frames annotated" if doc else "not annotated"
    blob = json_for_html(data)  # no '<' at all: '</script>' and '<!--<script>' in CoT text stay data
    return (
        f'<section class="episode" tabindex="0"><h2>episode {html.escape(ep.episode_id)}: '
        f"{html.escape(ep.instruction)}</h2><p>{T} steps at {ep.fps:g} Hz, {annotated}; "
        f"views: {html.escape(', '.join(views))}. Drag the slider or use the arrow keys. {LEGEND}</p>"
        f'<div class="views">{figures}</div><div class="controls"><button class="play">play</button>'
        f'<input class="t" type="range" min="0" max="{T - 1}" value="0"><span class="tlabel"></span>'
        f"</div><div>{''.join(charts)}</div><h3>Embodied-CoT of this frame</h3><table>"
        f'<tbody class="cot"></tbody></table><script class="data" type="application/json">{blob}</script>'
        "</section>"
    )


def run_view(args: ViewArgs) -> int:
    """Write the page; returns the exit code."""
    from ervla.annotate.pipeline import episode_indices
    from ervla.annotate.schema import default_out, load_episode
    from ervla.data.source import open_source
    from ervla.io_utils import atomic_write_text

    src = open_source(args.dataset, args.spec)
    ann = args.annotations or default_out(args.dataset)
    if args.annotations is not None and not ann.is_dir():
        raise FileNotFoundError(
            f"--annotations {ann} does not exist; run `ervla annotate {args.dataset}` first"
        )
    indices = episode_indices(src)
    sections = []
    for pos in args.episodes:
        if not 0 <= pos < len(src):
            raise ValueError(f"--episodes {pos}: out of range; {args.dataset} has {len(src)} episodes (0..)")
        ep = src.episode(pos)
        views = list(args.views) or list(ep.frames)
        bad = [v for v in views if v not in ep.frames]
        if bad:
            raise ValueError(f"--views {bad}: not cameras of the episode; choose from {sorted(ep.frames)}")
        doc = None
        if ann.is_dir():
            try:
                doc = load_episode(ann, indices[pos])
            except FileNotFoundError:
                doc = None
        sections.append(episode_section(ep, doc, views, args))
    title = f"ervla view: {args.dataset}"
    page = (
        f'<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>{''.join(sections)}"
        f"<script>{_SCRIPT}</script></body></html>"
    )
    out = args.out or (
        args.dataset / "view.html" if args.dataset.is_dir() else args.dataset.with_suffix(".html")
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, page)
    logger.info("wrote %s (%.1f MB); open it in a browser", out, out.stat().st_size / 1e6)
    return 0
