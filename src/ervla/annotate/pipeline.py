"""The staged annotator: one episode at a time (`annotate_episode`), a whole dataset (`annotate_dataset`).

Per episode, in order: quality family 1 -> segmentation -> gripper projection -> episode plan (one
planner call) -> movement descriptions -> point trajectories -> sparse grounding -> frame assembly with
field pruning. Episode-level stages run once; frame-level stages are vectorized over frames.

A dataset run (see `annotate_dataset`) is resumable: workers return each episode's serialised document,
the driver writes it atomically to `episodes/episode_XXXXXX.json` and then appends one line to
`manifest.jsonl` (fsynced). A killed run restarted with the same config skips the manifest's episodes (those
whose source episode is unchanged: `ervla.annotate.provenance`) and rewrites any episode whose file landed
without its manifest line (same content: every stage is
deterministic), so nothing is lost or duplicated. A different config in the same folder is refused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ervla.annotate.config import AnnotateConfig, AxisWords
from ervla.annotate.ground import (
    contact_objects,
    detector_boxes,
    episode_vocabulary,
    ground_truth_boxes,
    grounding_frames,
)
from ervla.annotate.movement import describe_episode
from ervla.annotate.plan import PlanRequest, anchor_frames, parse_instruction
from ervla.annotate.plan_vlm import get_planner
from ervla.annotate.project import project_episode
from ervla.annotate.quality import check_episode, gripper_counts
from ervla.annotate.schema import build_frames, episode_document, episode_path, frame_schema
from ervla.annotate.segment import segment_episode
from ervla.annotate.trajectory import future_points
from ervla.data.episode import Episode, EpisodeError
from ervla.data.fingerprint import episode_fingerprint
from ervla.io_utils import atomic_write_json

logger = logging.getLogger(__name__)
RETRY_STATUSES = ("invalid", "failed")  # manifest statuses a rerun tries again


@dataclass
class EpisodeResult:
    """What a worker sends back for one episode (small, apart from the serialised document)."""

    position: int  # position of the episode in the source
    episode_index: int  # the dataset's episode_index (join key)
    status: str  # "done", "filtered" (quality), "invalid" (unreadable episode) or "failed" (a stage raised)
    document: bytes | None = None  # UTF-8 JSON of the episode file (None unless done)
    frames: int = 0  # annotated frames
    counts: dict[str, int] = field(default_factory=dict)  # quality counters
    planner_calls: int = 0  # model requests made (0 for rule plans and cache hits)
    planner_cached: bool = False  # the plan came from the cache
    planner_fallback: bool = False  # the VLM failed and the rule plan was used
    plan_source: str = ""  # "vlm", "rule" or "fallback" (empty when no plan was made)
    reasons: list[str] = field(default_factory=list)  # why it was filtered, invalid or failed
    gripper_labels: dict[str, int] = field(default_factory=dict)  # static view -> frames with a gripper label
    gripper_missing: dict[str, str] = field(default_factory=dict)  # static view -> why it has none
    seconds: float = 0.0  # wall time in the worker
    source_fingerprint: str | None = None  # content fingerprint of the episode annotated (done/filtered)


def episode_key(ep: Episode) -> str:
    """Content hash of what the planner sees (instruction, length, states), part of the cache key."""
    h = hashlib.sha256(ep.instruction.encode())
    h.update(str(ep.length).encode())
    for a in ep.arms.values():
        for x in (a.ee_pos, a.ee_rot, a.gripper):
            h.update(np.ascontiguousarray(x, dtype=np.float32).tobytes())
    return h.hexdigest()


def _keyframes(ep: Episode, starts: list[int], cfg: AnnotateConfig, static: list[str]):
    """(view, frame, image) for VLM planners: segment starts and the last frame, thinned uniformly."""
    views = list(cfg.plan.keyframe_views) or (static[:1] or list(ep.frames)[:1])
    missing = [v for v in views if v not in ep.frames]
    if missing:
        raise ValueError(
            f"plan.keyframe_views names {missing}, not cameras of the episode {sorted(ep.frames)}"
        )
    frames = sorted({*starts, ep.length - 1})
    if len(frames) > cfg.plan.max_keyframes:
        pick = np.linspace(0, len(frames) - 1, cfg.plan.max_keyframes).round().astype(int)
        frames = [frames[i] for i in pick]
    out = []
    for v in views:
        imgs = np.asarray(ep.frames[v][np.array(frames)])
        out += [(v, f, img) for f, img in zip(frames, imgs, strict=True)]
    return tuple(out)


def annotate_episode(
    ep: Episode,
    episode_index: int,
    cfg: AnnotateConfig,
    words: AxisWords | None = None,
    cache_dir: str | os.PathLike | None = None,
    position: int | None = None,
    detect: Any = None,
) -> EpisodeResult:
    """All stages for one episode -> EpisodeResult (document serialised, counters, planner usage)."""
    t0 = time.perf_counter()
    words = words or (AxisWords.of(cfg.movement.axis_words) if cfg.movement.axis_words else AxisWords())
    pos = episode_index if position is None else position
    source = episode_fingerprint(ep)  # what a resumed run and `ervla corpus build` check the episode against
    problems = check_episode(ep, cfg.quality)
    if problems:
        counts = Counter(k for k, _ in problems[:1])  # one episode, one reason counted
        return EpisodeResult(
            pos,
            episode_index,
            "filtered",
            counts=dict(counts),
            reasons=[m for _, m in problems],
            source_fingerprint=source,
        )
    T = ep.length
    counts: Counter = Counter()
    seg = segment_episode(ep, cfg.segment)
    proj = project_episode(ep, cfg.project.tcp_offset, cfg.project.max_jump)
    counts.update(gripper_counts(proj))
    static = list(proj)
    labels, missing = gripper_label_counts(ep, proj)

    # episode-level planning ----------------------------------------------------------------------------
    clauses = parse_instruction(ep.instruction)
    gt_names = sorted({n for per in (ep.boxes or {}).values() for n in per})
    candidates = [n for n in gt_names if n not in cfg.ground.exclude]
    mentioned = episode_vocabulary(ep, clauses, [], cfg.ground)
    contacts = contact_objects(ep, seg.events, candidates, static, mentioned) if ep.boxes else ()
    vocab = episode_vocabulary(ep, clauses, [c for c in contacts if c], cfg.ground)
    anchors = anchor_frames(seg.segments, cfg.plan.anchor_interval)
    closed_any = np.any(np.stack(list(seg.closed.values())), axis=0)
    view0 = static[0] if static else next(iter(ep.cameras), None)
    visible: dict[int, tuple[str, ...]] = {}
    if ep.boxes and view0 in ep.boxes:
        per = ep.boxes[view0]
        for a in anchors:
            visible[a] = tuple(n for n in vocab if n in per and np.isfinite(per[n][a]).all())
    req = PlanRequest(
        instruction=ep.instruction,
        length=T,
        fps=float(ep.fps),
        arms=tuple(ep.arms),
        segments=seg.segments,
        events=seg.events,
        anchors=anchors,
        vocabulary=vocab,
        contacts=contacts,
        closed_at={int(a): bool(closed_any[a]) for a in {*anchors, *(s.start for s in seg.segments)}},
        visible=visible,
        keyframes=()
        if cfg.plan.backend == "rule"
        else _keyframes(ep, [s.start for s in seg.segments], cfg, static),
        episode_key=episode_key(ep),
    )
    plan = get_planner(cfg.plan, cache_dir).plan(req)
    # the grounding vocabulary also holds the objects the plan names (paper B.4: derived from the plan)
    plan_clauses = [c for st in plan.subtasks for c in parse_instruction(st.name)]
    vocab = episode_vocabulary(
        ep, [*clauses, *plan_clauses], [*vocab, *(c for c in contacts if c)], cfg.ground
    )
    k, span_end, r = plan.per_frame(T)
    names = [plan.subtasks[i].name for i in k.tolist()]
    texts = [plan.reasoning[j][1] if j >= 0 else None for j in r.tolist()]

    # frame-level stages ---------------------------------------------------------------------------------
    movement = describe_episode(ep, seg, span_end, cfg.movement, words)
    tc = cfg.trajectory
    gripper, waypoints = {}, {}
    for v, per in proj.items():
        gripper[v] = {a: (p.norm, p.valid) for a, p in per.items()}
        waypoints[v] = {
            a: future_points(p.norm, p.valid, tc.num_points, tc.stride, tc.lookahead, tc.min_separation)
            for a, p in per.items()
        }
    gviews = list(cfg.ground.views) or list(ep.frames)
    unknown = [v for v in gviews if v not in ep.cameras]
    if unknown:
        raise ValueError(f"ground.views names {unknown}, not cameras of the episode {sorted(ep.cameras)}")
    keys = [s.start for s in seg.segments] + [s.start for s in plan.subtasks]
    gframes = grounding_frames(T, keys, cfg.ground)
    if cfg.ground.backend == "sim":
        boxes, c = ground_truth_boxes(ep, gframes, vocab, gviews, cfg.ground) if ep.boxes else ({}, Counter())
        if not ep.boxes:
            counts["no_ground_truth"] += 1
    elif cfg.ground.backend == "detector":
        boxes, c = detector_boxes(ep, gframes, vocab, gviews, cfg.ground, detect)
    else:
        boxes, c = {}, Counter()
    counts.update(c)
    frames = build_frames(
        T, plan.goal, plan.plan_list(), names, span_end, texts, movement, gripper, waypoints, boxes,
        list(ep.cameras), counts,
    )  # fmt: skip
    doc = episode_document(
        episode_index,
        ep.episode_id,
        frames,
        instruction=ep.instruction,
        arms=list(ep.arms),
        views=list(ep.cameras),
        static_views=static,
        vocabulary=list(vocab),
        segments=[[s.start, s.end, s.cause] for s in seg.segments],
        plan={"source": plan.source, "backend": plan.backend, "reason": plan.reason},
        source_fingerprint=source,
    )
    for rec in doc["frames"]:
        rec["plan_source"] = plan.source  # provenance of Planning.* on every frame: vlm / rule / fallback
    return EpisodeResult(
        pos,
        episode_index,
        "done",
        document=(json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n").encode(),
        frames=T,
        counts=dict(counts),
        planner_calls=plan.calls,
        planner_cached=plan.cached,
        planner_fallback=plan.fallback,
        plan_source=plan.source,
        gripper_labels=labels,
        gripper_missing=missing,
        seconds=time.perf_counter() - t0,
        source_fingerprint=source,
    )


def gripper_label_counts(
    ep: Episode, proj: dict[str, dict[str, Any]]
) -> tuple[dict[str, int], dict[str, str]]:
    """(static view -> frames where some arm has a gripper label, static view -> why it has none)."""
    labels: dict[str, int] = {}
    missing: dict[str, str] = {}
    for v, cam in ep.cameras.items():
        if cam.is_wrist:
            continue  # wrist views never get projection labels (paper B.3)
        if v not in proj:
            labels[v] = 0
            what = "intrinsics K" if cam.K is None else "extrinsics T_world_cam"
            if cam.K is None and cam.T_world_cam is None:
                what = "calibration (K and T_world_cam)"
            missing[v] = f"no {what}: add cameras.{v}.K / T_world_cam to the embodiment spec"
            continue
        per = proj[v]
        ok = np.any(np.stack([p.valid for p in per.values()]), axis=0)
        labels[v] = int(ok.sum())
        if not labels[v]:
            behind = np.mean(np.stack([p.behind for p in per.values()]))
            if behind > 0.5:
                missing[v] = (
                    f"the end effector is behind the camera on {behind:.0%} of the steps: is T_world_cam an "
                    "OpenGL pose? set extrinsics_convention: opengl in the spec"
                )
            else:
                missing[v] = (
                    "the end effector projects outside the image on every step: check K and T_world_cam"
                )
    return labels, missing


# ============================================================================================ worker =====
_SOURCES: dict[str, Any] = {}


def source_for(dataset: str, spec: Any, fresh: bool = False) -> Any:
    """The dataset opened once per process (workers read episodes lazily from it); `fresh` reopens it."""
    from ervla.data.source import open_source

    key = f"{dataset}|{spec!r}"
    if fresh or key not in _SOURCES:
        _SOURCES[key] = open_source(dataset, spec)
    return _SOURCES[key]


def episode_indices(src: Any) -> list[int]:
    """The dataset's own episode_index of every position (LeRobot: meta/episodes; otherwise 0..N-1)."""
    indices = getattr(src, "episode_indices", None)  # LeRobotSource exposes them; other sources are 0..N-1
    return list(indices) if indices is not None else list(range(len(src)))


@dataclass(frozen=True)
class Task:
    """One unit of work shipped to a worker (small and picklable)."""

    dataset: str  # dataset path
    spec: Any  # embodiment spec (name, path or EmbodimentSpec) or None
    position: int  # position in the source
    episode_index: int  # dataset episode_index
    config: AnnotateConfig  # the annotator config
    words: AxisWords  # resolved axis words
    cache_dir: str | None  # planner cache folder


def run_task(task: Task) -> EpisodeResult:
    """Worker entry point: read one episode and annotate it. Never raises for one episode's sake: an
    unreadable episode comes back "invalid", one whose annotation raised (planner endpoint down or
    rejecting it, an undecodable video ...) comes back "failed" with the reason; the run goes on and a
    rerun retries both."""
    src = source_for(task.dataset, task.spec)
    try:
        ep = src.episode(task.position)
    except (EpisodeError, ValueError, KeyError, OSError) as e:
        return EpisodeResult(
            task.position, task.episode_index, "invalid", counts={"invalid_episode": 1}, reasons=[str(e)]
        )
    try:
        return annotate_episode(
            ep, task.episode_index, task.config, task.words, task.cache_dir, task.position
        )
    except Exception as e:  # one episode's failure must not take the run down
        logger.warning("episode %d failed: %s: %s", task.episode_index, type(e).__name__, e)
        logger.debug("episode %d traceback", task.episode_index, exc_info=True)
        return EpisodeResult(
            task.position,
            task.episode_index,
            "failed",
            counts={"failed_episode": 1},
            planner_calls=int(getattr(e, "requests", 0) or 0),
            reasons=[f"{type(e).__name__}: {e}"],
        )


# ============================================================================================ driver =====
def _read_manifest(path: Path) -> dict[int, dict[str, Any]]:
    """episode_index -> last manifest entry; a torn last line (killed mid-append) is ignored."""
    out: dict[int, dict[str, Any]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
        except json.JSONDecodeError:
            logger.warning("ignoring a torn line at the end of %s (the last run was interrupted)", path)
            continue
        out[int(e["episode_index"])] = e
    return out


def append_manifest(path: Path, entry: dict[str, Any]) -> None:
    """One JSON line appended and synced: the manifest a resumed run reads never holds half an entry."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())


def prepare_out(
    out: Path, cfg: AnnotateConfig, meta: dict[str, Any], overwrite: bool
) -> dict[int, dict[str, Any]]:
    """Create or reopen an output folder; returns the finished entries of an earlier run of this config."""
    run_file = out / "run.json"
    if overwrite and out.exists():
        shutil.rmtree(out)
    if run_file.exists():
        prev = json.loads(run_file.read_text())
        if prev.get("fingerprint") != cfg.fingerprint():
            raise FileExistsError(
                f"{out} holds annotations made with another config (fingerprint {prev.get('fingerprint')} vs "
                f"{cfg.fingerprint()}; see its config.json); pass --overwrite to redo them or choose --out"
            )
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_file, {"format": "ervla.ecot.run/1", "fingerprint": cfg.fingerprint()})
    atomic_write_json(out / "config.json", {"annotate": cfg.to_dict(), **meta})
    atomic_write_json(out / "frame.schema.json", frame_schema())
    (out / "episodes").mkdir(exist_ok=True)
    done = _read_manifest(out / "manifest.jsonl")
    for i, e in list(done.items()):  # an entry whose file vanished is redone, so are failed episodes
        p = episode_path(out, i)
        lost = e["status"] == "done" and (not p.exists() or p.stat().st_size != e.get("bytes"))
        if lost or e["status"] in RETRY_STATUSES:
            del done[i]
    return done


def manifest_entry(res: EpisodeResult) -> dict[str, Any]:
    """The manifest line of one finished episode."""
    return {
        "episode_index": res.episode_index,
        "position": res.position,
        "status": res.status,
        "frames": res.frames,
        "bytes": len(res.document) if res.document is not None else 0,
        "sha256": hashlib.sha256(res.document).hexdigest() if res.document is not None else None,
        "counts": res.counts,
        "planner_calls": res.planner_calls,
        "planner_cached": res.planner_cached,
        "planner_fallback": res.planner_fallback,
        "plan_source": res.plan_source,
        "gripper_labels": res.gripper_labels,
        "gripper_missing": res.gripper_missing,
        "reasons": [r[:1000] for r in res.reasons[:5]],
        "seconds": round(res.seconds, 4),
        "source_fingerprint": res.source_fingerprint,
    }
