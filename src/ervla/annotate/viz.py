"""Overlays on frames: boxes, the projected gripper point and future point trajectories.

Pictures are how people check annotations; every drawing function takes an (H, W, 3) uint8 frame and
returns a new one, never drawing in place.
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from ervla.viz.pictures import (
    GRIPPER_COLOUR,
    WAYPOINT_COLOUR,
    colours_for,
    contact_sheet,
    corner_label,
    font,
    legend,
    place_labels,
    title_strip,
)

Colours = Mapping[str, tuple[int, int, int]]


def draw_overlay(
    frame: np.ndarray,
    boxes: Mapping[str, Sequence[float]] | None = None,
    points: np.ndarray | None = None,
    gripper: Sequence[float] | None = None,
    scale: int = 1,
    labels: bool = True,
    colours: Colours | None = None,
) -> np.ndarray:
    """frame (H, W, 3) uint8 -> overlay (H*scale, W*scale, 3) uint8.

    boxes: object -> xyxy in pixels of `frame`; points: (M, 2) pixel trajectory (NaN rows skipped);
    gripper: (u, v) pixel of the gripper point; colours: object -> colour (default `colours_for` the
    boxes; pass one map for every picture of an episode). Upscaling first keeps thin lines legible on
    128 px frames. Labels sit on dark plates that overlap no other label and stay inside the image.
    """
    img = Image.fromarray(np.asarray(frame, dtype=np.uint8))
    if scale != 1:
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
    d = ImageDraw.Draw(img)
    f = font(max(11, 4 * scale))  # legible at the upscaled size
    shown = {n: np.asarray(b, dtype=np.float64) * scale for n, b in (boxes or {}).items()}
    shown = {n: b for n, b in shown.items() if np.isfinite(b).all()}
    colours = colours or colours_for(shown)
    for name, b in shown.items():
        d.rectangle([float(v) for v in b], outline=colours[name], width=max(1, scale // 2))
    if labels and shown:  # after every box, so that no box line crosses a label
        sizes = [(d.textlength(n, font=f) + 4, f.size + 2) for n in shown]
        plates = place_labels([tuple(map(float, b)) for b in shown.values()], sizes, img.width, img.height)
        for name, (x0, y0, x1, y1) in zip(shown, plates, strict=True):
            d.rectangle([x0, y0, x1, y1], fill=(0, 0, 0))
            d.text((x0 + 2, y0), name, fill=colours[name], font=f)
    if points is not None:
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(-1)] * scale
        if len(pts) > 1:
            d.line([tuple(p) for p in pts], fill=(255, 255, 255), width=max(1, scale // 2))
        for p in pts:
            r = max(1.5, scale * 0.75)
            d.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=WAYPOINT_COLOUR)
    if gripper is not None and np.isfinite(np.asarray(gripper, dtype=np.float64)).all():
        u, v = (float(x) * scale for x in gripper)
        r = 3 * max(1, scale // 2)
        d.line([u - r, v, u + r, v], fill=GRIPPER_COLOUR, width=2)
        d.line([u, v - r, u, v + r], fill=GRIPPER_COLOUR, width=2)
    return np.asarray(img)


def denormalize(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """[0, 1000] coordinates (..., 2k) -> pixels of a width x height image (inverse of the rounding)."""
    xy = np.asarray(xy, dtype=np.float64)
    scale = np.tile([width / 1000.0, height / 1000.0], xy.shape[-1] // 2)
    return xy * scale


def _wrap(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width=width) or [""]


def _arm_value(value, arm: str | None):
    """Single-arm values are stored directly; bimanual ones keyed by arm."""
    if isinstance(value, dict):
        return value.get(arm) if arm else next(iter(value.values()), None)
    return value


def text_panel(lines: Sequence[str], width: int, line_height: int = 12) -> np.ndarray:
    """Black (len(lines) * line_height, width, 3) panel with white text, for captions under frames."""
    img = Image.new("RGB", (width, max(1, len(lines)) * line_height + 4), (0, 0, 0))
    d = ImageDraw.Draw(img)
    f = font(line_height - 3)
    for i, line in enumerate(lines):
        d.text((3, 2 + i * line_height), line, fill=(255, 255, 255), font=f)
    return np.asarray(img)


def render_view(
    frame: np.ndarray,
    ecot: Mapping,
    view: str,
    boxes: Mapping | None = None,
    scale: int = 3,
    arm: str | None = None,
    colours: Colours | None = None,
) -> np.ndarray:
    """One view of one annotated frame: boxes (the frame's own, or `boxes` carried from the last grounded
    frame), the gripper point and the waypoints, all mapped back from [0, 1000] to pixels."""
    H, W = frame.shape[:2]
    acting = ecot.get("Acting", {})
    own = ecot.get("Grounding", {}).get("visible_objects", {}).get(view)
    px_boxes = {n: denormalize(b, W, H) for n, b in (own if own is not None else boxes or {}).items()}
    grip = _arm_value(acting.get("gripper_pose", {}).get(view), arm)
    way = _arm_value(acting.get("waypoint_px", {}).get(view), arm)
    pts = None
    if way is not None:
        w = np.asarray(way, dtype=np.float64)
        w[(w < 0).any(-1)] = np.nan  # padding
        pts = denormalize(w, W, H)
    g = None if grip is None else denormalize(np.asarray(grip), W, H)
    return draw_overlay(frame, px_boxes, points=pts, gripper=g, scale=scale, colours=colours)


def render_frame(
    images: Mapping[str, np.ndarray],
    ecot: Mapping,
    frame_index: int,
    held_boxes: Mapping[str, Mapping] | None = None,
    scale: int = 3,
    chars: int | None = None,
    colours: Colours | None = None,
) -> np.ndarray:
    """All views side by side with a caption: subtask, movement, reasoning (wrapped), where the boxes come
    from. `colours`: object -> colour for the whole episode (default: this frame's objects')."""
    objects = sorted({n for v in images for n in (_boxes_of(ecot, v, held_boxes) or {})})
    colours = colours or colours_for(objects)
    tiles = [
        corner_label(render_view(img, ecot, v, (held_boxes or {}).get(v), scale, colours=colours), v)
        for v, img in images.items()
    ]
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    row = np.concatenate(tiles, axis=1)
    plan = ecot.get("Planning", {})
    acting = ecot.get("Acting", {})
    n = len(plan.get("plan", []))
    ids = {p["subtask"]: p["id"] for p in plan.get("plan", [])}
    move = acting.get("movement_description", "")
    if isinstance(move, dict):
        move = "; ".join(f"{a}: {m}" for a, m in move.items())
    line_height = max(14, min(28, row.shape[1] // 40))  # legible when the sheet is fitted to a screen
    chars = chars or max(20, int(row.shape[1] / (0.55 * line_height)))
    if "Grounding" in ecot:
        where = "; boxes detected in this frame"
    elif objects:
        where = "; boxes from an earlier frame"
    else:
        where = ""
    lines = _wrap(
        f"t={frame_index}  subtask {ids.get(plan.get('subtask_name'), '?')} of {n}: "
        f"{plan.get('subtask_name', '')} (until t={acting.get('subtask_end', '?')}){where}",
        chars,
    )
    lines += _wrap(f"move: {move}", chars)
    lines += _wrap(f"why: {plan.get('subtask_reasoning', '-')}", chars)[:4]
    panel = text_panel(lines, row.shape[1], line_height)
    strip = legend(row.shape[1], objects, size=line_height - 3, colours=colours)
    return np.concatenate([row, panel, strip], axis=0)


def _boxes_of(ecot: Mapping, view: str, held: Mapping[str, Mapping] | None) -> Mapping | None:
    own = ecot.get("Grounding", {}).get("visible_objects", {}).get(view)
    return own if own is not None else (held or {}).get(view)


# ========================================================================================= episodes =====


def render_episode(ep: Any, doc: dict[str, Any], views: list[str], scale: int) -> np.ndarray:
    """(T, H, W, 3) uint8 annotated frames of one episode, one size (even, for yuv420p video)."""
    images = {v: np.asarray(ep.frames[v][:]) for v in views}
    grounded = (r["ecot"].get("Grounding", {}).get("visible_objects", {}) for r in doc["frames"])
    colours = colours_for(n for per_view in grounded for b in per_view.values() for n in b)  # whole episode
    held: dict[str, Any] = {}
    out = []
    for rec in doc["frames"]:
        t, ecot = rec["frame_index"], rec["ecot"]
        for v, b in ecot.get("Grounding", {}).get("visible_objects", {}).items():
            held[v] = b  # sparse boxes: show the latest ones until the next grounded frame
        out.append(render_frame({v: images[v][t] for v in views}, ecot, t, held, scale, colours=colours))
    H = max(f.shape[0] for f in out)
    W = max(f.shape[1] for f in out)
    H, W = H + H % 2, W + W % 2
    return np.stack([np.pad(f, ((0, H - f.shape[0]), (0, W - f.shape[1]), (0, 0))) for f in out])


def write_episode_pictures(
    dataset: Path,
    episodes: Sequence[int] = (0,),
    spec: str | None = None,
    annotations: Path | None = None,
    out: Path | None = None,
    views: Sequence[str] = (),
    png: bool = True,
    mp4: bool = True,
    sheet_frames: int = 12,
    scale: int = 3,
) -> list[Path]:
    """Annotated frames of the episodes at `episodes` (positions) as a PNG contact sheet and an MP4 each, in
    `out` (default <annotations>/viz; annotations default <dataset>/annotations/ecot) -> the files written.
    The arguments are `ervla annotate viz`'s (`ervla.annotate.cli.AnnotateVizArgs` says what each does)."""
    from ervla.annotate.pipeline import episode_indices
    from ervla.annotate.schema import default_out, load_episode
    from ervla.data.source import open_source
    from ervla.data.video import VideoEncoding, encode_video
    from ervla.io_utils import atomic_path

    src = open_source(dataset, spec)
    ann = annotations or default_out(dataset)
    out = out or ann / "viz"
    indices = episode_indices(src)
    written = []
    for pos in episodes:
        if not 0 <= pos < len(src):
            raise ValueError(f"episode {pos} is out of range; {dataset} has {len(src)} episodes")
        ep = src.episode(pos)
        doc = load_episode(ann, indices[pos])
        shown = list(views) or list(ep.frames)
        bad = [v for v in shown if v not in ep.frames]
        if bad:
            raise ValueError(f"views {bad} are not cameras of the episode; choose from {sorted(ep.frames)}")
        video = render_episode(ep, doc, shown, scale)
        stem = out / f"episode_{indices[pos]:06d}"
        if png:
            ts = np.linspace(0, len(video) - 1, min(sheet_frames, len(video))).round().astype(int)
            columns = max(1, min(4, len(ts), 2400 // video.shape[2]))  # keep sheets ~2400 px wide
            sheet = contact_sheet([video[t] for t in ts], columns=columns)
            title = (
                f"episode {indices[pos]}: {ep.instruction} -- Embodied-CoT annotation, {len(ts)} of "
                f"{len(video)} frames (views {', '.join(shown)}; t = step, {ep.fps:g} steps per second)"
            )
            sheet = np.concatenate([title_strip(sheet.shape[1], title), sheet], axis=0)
            with atomic_path(stem.with_suffix(".png"), suffix=".png") as tmp:
                Image.fromarray(sheet).save(tmp, format="PNG")
            written.append(stem.with_suffix(".png"))
        if mp4:
            enc = VideoEncoding(codec="libsvtav1", crf=35, gop=30)
            encode_video(video, stem.with_suffix(".mp4"), float(ep.fps), enc)
            written.append(stem.with_suffix(".mp4"))
    return written
