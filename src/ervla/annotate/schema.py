"""The frame JSON (paper appendix B, LIBERO-10 example), its JSON Schema, and where annotations are stored.

One frame:

    {"Understanding": {"goal": str},
     "Grounding": {"visible_objects": {view: {object: [x1, y1, x2, y2]}}},     sparse frames only
     "Planning": {"plan": [{"id": int, "subtask": str}], "subtask_name": str, "subtask_reasoning": str},
     "Acting": {"movement_description": str, "gripper_pose": {view: [u, v]},
                "waypoint_px": {view: [[u, v] x M]}, "subtask_end": int}}

Coordinates are in [0, 1000] of their view; waypoints are padded with [-1, -1]. Bimanual episodes key the
action fields by arm: movement_description {arm: str}, gripper_pose {view: {arm: [u, v]}}, waypoint_px
{view: {arm: [...]}}. subtask_end is the last frame index (inclusive) of the current subtask span.

Storage, next to the dataset (LeRobot folder: `<dataset>/annotations/ecot/`; HDF5 file:
`<file stem>_annotations/ecot/` beside it):

    episodes/episode_XXXXXX.json   {"format", "episode_index", "episode_id", "num_frames", "frames":
                                    [{"frame_index": t, "ecot": <frame>}, ...]}  (one per episode)
    frames.parquet                 episode_index int64, episode_id string, frame_index int64, ecot string
                                   (the frame JSON), source_fingerprint string (of the episode it was made
                                   from; null before fingerprints existed, see `ervla.annotate.provenance`);
                                   the trainer joins on (episode_index, frame_index), or (episode_id,
                                   frame_index) via load_annotations(out, by="id")
    manifest.jsonl, run.json, config.json, report.json, frame.schema.json
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator, Sequence
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ervla.io_utils import atomic_path

FORMAT = "ervla.ecot/1"
EPISODE_FILE = "episodes/episode_{index:06d}.json"
INDEX_FILE = "frames.parquet"


# ========================================================================================= building =====
def _per_view(lists: dict[str, dict[str, tuple[list, list]]], t: int, only_arm: str | None) -> dict[str, Any]:
    """view -> arm -> (values, keep) at step t -> {view: value} (single arm) or {view: {arm: value}}.

    keep is a validity flag (gripper) or a point count (waypoints): falsy entries are dropped, and views
    with nothing left are omitted rather than written empty.
    """
    out: dict[str, Any] = {}
    for view, per in lists.items():
        kept = {arm: vals[t] for arm, (vals, keep) in per.items() if keep[t]}
        if kept:
            out[view] = kept[only_arm] if only_arm is not None else kept
    return out


def build_frames(
    T: int,
    goal: str,
    plan: list[dict[str, Any]],
    subtask_names: Sequence[str],
    span_end: np.ndarray,
    reasoning: Sequence[str | None],
    movement: dict[str, np.ndarray],
    gripper: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]],
    waypoints: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]],
    grounding: dict[int, dict[str, dict[str, list[int]]]],
    views: Sequence[str],
    counts: Counter,
) -> list[dict[str, Any]]:
    """Assemble every frame and prune empty or inconsistent fields (quality family 4), counting them.

    gripper: view -> arm -> (norm (T, 2), valid (T,)); waypoints: view -> arm -> (traj (T, M, 2), count (T,)).
    """
    arms = list(movement)
    single = len(arms) == 1
    g_lists = {v: {a: (n.tolist(), ok.tolist()) for a, (n, ok) in per.items()} for v, per in gripper.items()}
    w_lists = {
        v: {a: (tr.tolist(), c.tolist()) for a, (tr, c) in per.items()} for v, per in waypoints.items()
    }
    mv = {a: m.tolist() for a, m in movement.items()}
    ends = np.asarray(span_end, dtype=np.int64).tolist()
    known = set(views)
    frames = []
    for t in range(T):
        planning: dict[str, Any] = {"plan": plan, "subtask_name": subtask_names[t]}
        if reasoning[t]:
            planning["subtask_reasoning"] = reasoning[t]
        else:
            counts["reasoning_missing"] += 1
        move = {a: mv[a][t] for a in arms if mv[a][t]}
        acting: dict[str, Any] = {"movement_description": move[arms[0]] if single else move}
        if not move:
            counts["movement_missing"] += 1
            del acting["movement_description"]
        for key, lists, empty in (
            ("gripper_pose", g_lists, "gripper_pose_empty"),
            ("waypoint_px", w_lists, "waypoint_empty"),
        ):
            per_view = _per_view(lists, t, arms[0] if single else None)
            if per_view:
                acting[key] = per_view
            elif lists:
                counts[empty] += 1
        if ends[t] < t:
            counts["subtask_end_inconsistent"] += 1
        acting["subtask_end"] = max(int(ends[t]), t)
        frame: dict[str, Any] = {"Understanding": {"goal": goal}}
        boxes = grounding.get(t)
        if boxes:
            vis = {v: b for v, b in boxes.items() if v in known and b}
            counts["grounding_unknown_view"] += len(boxes) - len(vis)
            if vis:
                frame["Grounding"] = {"visible_objects": vis}
        frame["Planning"] = planning
        frame["Acting"] = acting
        frames.append(frame)
    return frames


def episode_document(
    index: int, episode_id: str, frames: list[dict[str, Any]], **extra: Any
) -> dict[str, Any]:
    """The per-episode file: frames keyed by frame_index, plus provenance that does not vary by run."""
    return {
        "format": FORMAT,
        "episode_index": int(index),
        "episode_id": str(episode_id),
        "num_frames": len(frames),
        **extra,
        "frames": [{"frame_index": t, "ecot": f} for t, f in enumerate(frames)],
    }


# ======================================================================================== validation =====
@cache
def frame_schema() -> dict[str, Any]:
    """The JSON Schema of one frame (src/ervla/annotate/frame.schema.json)."""
    return json.loads(resources.files("ervla.annotate").joinpath("frame.schema.json").read_text())


@cache
def _validator() -> Any:
    try:
        import jsonschema
    except ImportError as e:  # pragma: no cover - jsonschema is a dev dependency
        raise ImportError("validating annotations needs jsonschema; pip install 'jsonschema>=4.18'") from e
    cls = jsonschema.validators.validator_for(frame_schema())
    cls.check_schema(frame_schema())
    return cls(frame_schema())


def validation_errors(frame: dict[str, Any]) -> list[str]:
    """Every schema violation of one frame, as 'path: message' strings (empty when valid)."""
    return [
        f"{'/'.join(str(p) for p in e.absolute_path) or '<root>'}: {e.message}"
        for e in _validator().iter_errors(frame)
    ]


def validate_document(doc: dict[str, Any]) -> None:
    """Raise ValueError naming the episode, frame and field of the first invalid frame of an episode file."""
    if doc.get("format") != FORMAT:
        raise ValueError(
            f"annotation file has format {doc.get('format')!r}, expected {FORMAT!r}; re-annotate"
        )
    for rec in doc["frames"]:
        errs = validation_errors(rec["ecot"])
        if errs:
            raise ValueError(
                f"episode {doc['episode_index']} frame {rec['frame_index']}: {errs[0]} "
                f"({len(errs)} problem(s)); see src/ervla/annotate/frame.schema.json"
            )


# ========================================================================================== storage =====
def default_out(dataset: str | Path) -> Path:
    """Where annotations of `dataset` live: inside a LeRobot folder, beside an HDF5 file."""
    p = Path(dataset)
    return p / "annotations" / "ecot" if p.is_dir() else p.parent / f"{p.stem}_annotations" / "ecot"


def episode_path(out: str | Path, index: int) -> Path:
    """Per-episode annotation file."""
    return Path(out) / EPISODE_FILE.format(index=index)


def load_episode(out: str | Path, index: int) -> dict[str, Any]:
    """One episode's annotation document."""
    p = episode_path(out, index)
    if not p.exists():
        raise FileNotFoundError(
            f"{p} does not exist; annotate episode {index} first (ervla annotate DATASET)"
        )
    return json.loads(p.read_text())


def iter_documents(out: str | Path) -> Iterator[dict[str, Any]]:
    """Every episode document under `out`, in episode_index order."""
    for p in sorted((Path(out) / "episodes").glob("episode_*.json")):
        yield json.loads(p.read_text())


def load_annotations(out: str | Path, by: str = "index") -> dict[tuple[Any, int], dict[str, Any]]:
    """(episode_index, frame_index) -> frame JSON (by="id": (episode_id, frame_index), the key
    `ervla.data.corpus` looks annotations up by); from frames.parquet if present, else the episode files."""
    if by not in ("index", "id"):
        raise ValueError(f"by is {by!r}; use 'index' (episode_index) or 'id' (episode_id)")
    col = "episode_index" if by == "index" else "episode_id"
    idx = Path(out) / INDEX_FILE
    if idx.exists():
        import pyarrow.parquet as pq

        t = pq.read_table(idx)
        e, f, s = (t[c].to_pylist() for c in (col, "frame_index", "ecot"))
        return {(a, b): json.loads(c) for a, b, c in zip(e, f, s, strict=True)}
    return {(d[col], r["frame_index"]): r["ecot"] for d in iter_documents(out) for r in d["frames"]}


def annotation_fingerprints(out: str | Path, by: str = "id") -> dict[Any, str | None]:
    """episode_id (by="index": episode_index) -> the source fingerprint its annotation recorded (None: made
    before fingerprints existed), read from where `load_annotations` reads the annotations themselves."""
    col = "episode_index" if by == "index" else "episode_id"
    idx = Path(out) / INDEX_FILE
    if idx.exists():
        import pyarrow.parquet as pq

        names = pq.read_schema(idx).names
        t = pq.read_table(idx, columns=[c for c in (col, "source_fingerprint") if c in names])
        keys = t[col].to_pylist()
        fps = t["source_fingerprint"].to_pylist() if "source_fingerprint" in names else [None] * len(keys)
        return dict(zip(keys, fps, strict=True))
    return {d[col]: d.get("source_fingerprint") for d in iter_documents(out)}


def write_index(out: str | Path, episode_indices: Sequence[int]) -> Path:
    """frames.parquet from the episode files (atomic), one row per (episode_index, frame_index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    eps, ids, fr, js, fps = [], [], [], [], []
    for i in sorted(episode_indices):
        doc = load_episode(out, i)
        for rec in doc["frames"]:
            eps.append(doc["episode_index"])
            ids.append(doc["episode_id"])
            fr.append(rec["frame_index"])
            js.append(json.dumps(rec["ecot"], separators=(",", ":")))
            fps.append(doc.get("source_fingerprint"))
    table = pa.table(
        {
            "episode_index": pa.array(eps, pa.int64()),
            "episode_id": pa.array(ids, pa.string()),
            "frame_index": pa.array(fr, pa.int64()),
            "ecot": pa.array(js, pa.string()),
            "source_fingerprint": pa.array(fps, pa.string()).dictionary_encode(),
        }
    )
    target = Path(out) / INDEX_FILE
    with atomic_path(target, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    return target
