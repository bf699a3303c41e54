"""Write LeRobot v3.0 folders from Episodes (`write_lerobot_dataset`); the layout constants live here.


v3.0 layout (lerobot 0.4.4, `lerobot.datasets.utils` / `lerobot_dataset.py`):
    meta/info.json                                  codebase_version, fps, features, path templates, totals
    meta/stats.json                                 statistics per feature (min/max/mean/std/count/qNN)
    meta/tasks.parquet                              task strings (pandas index) -> task_index
    meta/episodes/chunk-XXX/file-YYY.parquet        one row per episode: lengths, file locations, stats/...
    data/chunk-XXX/file-YYY.parquet                 frames of many episodes back to back
    videos/<video_key>/chunk-XXX/file-YYY.mp4       one camera, many episodes; located by from/to_timestamp
v2.1 (read only): meta/episodes.jsonl, meta/tasks.jsonl, meta/episodes_stats.jsonl, one parquet and one mp4
per episode (data/chunk-000/episode_000000.parquet, videos/chunk-000/<video_key>/episode_000000.mp4).

ervla adds files LeRobot ignores: meta/ervla.json (an EmbodimentSpec that reads the folder back, static
calibration included, plus per-episode ids, instructions, metadata and, for episodes whose static camera
calibration differs from the first episode's, that episode's K / T_world_cam), ground-truth boxes in
meta/ervla_boxes/chunk-XXX/file-YYY.parquet (one per data file, long format, visible boxes only) and
segmentation masks in meta/ervla_masks/episode_XXXXXX.npz.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ervla.data.episode import (
    ActionSpec,
    Camera,
    Episode,
    validate,
)
from ervla.data.spec import EmbodimentSpec
from ervla.data.video import (
    VideoEncoding,
    VideoWriter,
    encode_segment,
    probe_video,
)
from ervla.io_utils import atomic_directory, atomic_write_json
from ervla.progress import progress_bar

logger = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
BOXES_PATH = "meta/ervla_boxes/" + CHUNK_FILE + ".parquet"
MASKS_PATH = "meta/ervla_masks/episode_{episode_index:06d}.npz"
ERVLA_META = "meta/ervla.json"
DEFAULT_FEATURES = {  # LeRobot's bookkeeping columns, appended after the user features
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, stored as q01 ... q99
_MB = 1024 * 1024
_BOX_SCHEMA = pa.schema(
    [
        ("episode_index", pa.int64()),
        ("frame_index", pa.int64()),
        ("camera", pa.string()),
        ("object", pa.string()),
    ]
    + [(k, pa.float32()) for k in ("x1", "y1", "x2", "y2")]
)
# The schema metadata pandas writes for DataFrame({"task_index": [...]}, index=tasks), i.e. LeRobot's
# tasks.parquet: lerobot reads it with pandas and takes the task strings from the restored index.
_TASKS_PANDAS_META = (
    '{"index_columns": ["__index_level_0__"], "column_indexes": [{"name": null, "field_name": null, '
    '"pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}], "columns": '
    '[{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", '
    '"metadata": null}, {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", '
    '"numpy_type": "object", "metadata": null}], "attributes": {}, "creator": {"library": "pyarrow", '
    f'"version": "{pa.__version__}"}}, "pandas_version": "2.2.3"}}'
)


# ===================================================================================== statistics ======
def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """x (N,) or (N, D) -> per-dimension min/max/mean/std/count/qNN, LeRobot's `get_feature_stats` layout."""
    a = np.asarray(x)
    keep = a.ndim == 1  # LeRobot keeps a length-1 axis for scalar features
    f = a.astype(np.float64)
    out = {
        "min": a.min(axis=0, keepdims=keep),
        "max": a.max(axis=0, keepdims=keep),
        "mean": f.mean(axis=0, keepdims=keep),
        "std": f.std(axis=0, keepdims=keep),
        "count": np.array([len(a)]),
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(f, q, axis=0, keepdims=keep)
    return out


def image_stats(frames: np.ndarray, max_frames: int = 100, max_side: int = 150) -> dict[str, np.ndarray]:
    """frames (T, H, W, 3) uint8 -> per-channel stats in [0, 1], each (3, 1, 1) (LeRobot's image stats).

    Like LeRobot, a subsample is enough for normalisation: at most `max_frames` evenly spaced frames,
    strided down to about `max_side` pixels.
    """
    T, H, W, _ = frames.shape
    t = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    step = max(1, max(H, W) // max_side)
    px = np.asarray(frames[t])[:, ::step, ::step].reshape(-1, 3).astype(np.float64) / 255.0
    s = feature_stats(px)
    return {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in s.items()} | {
        "count": np.array([len(t)])
    }


def aggregate_stats(stats: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Per-episode stats -> dataset stats: count-weighted mean, pooled variance, weighted quantiles."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in stats[0]:
        s = [e[key] for e in stats]
        n = np.stack([np.asarray(e["count"], np.float64) for e in s])
        mean = np.stack([e["mean"] for e in s])
        w = n.reshape(n.shape + (1,) * (mean.ndim - n.ndim))
        total = w.sum(0)
        mu = (mean * w).sum(0) / total
        var = ((np.stack([e["std"] for e in s]) ** 2 + (mean - mu) ** 2) * w).sum(0) / total
        agg = {
            "min": np.min(np.stack([e["min"] for e in s]), 0),
            "max": np.max(np.stack([e["max"] for e in s]), 0),
            "mean": mu,
            "std": np.sqrt(var),
            "count": n.sum(0).astype(np.int64),
        }
        for q in (k for k in s[0] if k.startswith("q")):
            agg[q] = (np.stack([e[q] for e in s]) * w).sum(0) / total
        out[key] = agg
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ========================================================================================= writer ======
class _Rolling:
    """Chunk/file indices that advance when a file would pass its size limit (LeRobot's rule)."""

    def __init__(self, chunks_size: int, limit_mb: float):
        self.chunks_size, self.limit = int(chunks_size), float(limit_mb) * _MB
        self.chunk = self.file = 0
        self.size = 0.0  # bytes in the current file
        self.count = 0  # episodes in the current file

    def place(self, est_bytes: float) -> bool:
        """Decide where the next episode goes; True when it starts a new file."""
        if self.count and self.size + est_bytes >= self.limit:
            self.file += 1
            if self.file == self.chunks_size:
                self.chunk, self.file = self.chunk + 1, 0
            self.size, self.count = 0.0, 0
            return True
        return False


@dataclass
class _Layout:
    """What every episode of one dataset must share (LeRobot features are dataset-wide)."""

    fps: float
    arms: dict[str, tuple[int | None, tuple[float, float, float]]]  # arm -> (joint width, tcp offset)
    cameras: dict[str, Camera]  # first episode's cameras (sizes, flags, static calibration)
    action_spec: ActionSpec  # the convention every episode's actions must share

    @classmethod
    def of(cls, ep: Episode) -> _Layout:
        arms = {
            n: (None if a.joint_pos is None else int(np.shape(a.joint_pos)[1]), a.tcp_offset)
            for n, a in ep.arms.items()
        }
        for name in [*ep.arms, *ep.cameras]:
            if "/" in name:
                raise ValueError(f"name {name!r} contains '/', which LeRobot feature keys forbid; rename it")
        return cls(float(ep.fps), arms, dict(ep.cameras), ep.action_spec)

    def check(self, ep: Episode) -> None:
        """Raise naming the episode and field where `ep` differs from the dataset layout."""
        eid = ep.episode_id

        def bad(what: str, fix: str) -> None:
            raise ValueError(
                f"episode {eid!r}: {what}; {fix} (all episodes of one LeRobot dataset share features)"
            )

        if float(ep.fps) != self.fps:
            bad(f"fps is {ep.fps}, the dataset's is {self.fps}", "resample it or write it to another dataset")
        if ep.action_spec != self.action_spec:
            bad(f"action_spec {ep.action_spec} differs from {self.action_spec}", "convert its actions first")
        got = {
            n: (None if a.joint_pos is None else int(np.shape(a.joint_pos)[1]), a.tcp_offset)
            for n, a in ep.arms.items()
        }
        if got != self.arms:
            bad(
                f"arms (joint widths, tcp offsets) are {got}, expected {self.arms}",
                "use the same robot setup",
            )
        if set(ep.cameras) != set(self.cameras):
            bad(f"cameras are {sorted(ep.cameras)}, expected {sorted(self.cameras)}", "add or drop cameras")
        for n, c in ep.cameras.items():
            ref = self.cameras[n]
            if (c.width, c.height, c.is_wrist, c.arm, c.per_step_extrinsics) != (
                ref.width,
                ref.height,
                ref.is_wrist,
                ref.arm,
                ref.per_step_extrinsics,
            ):
                bad(
                    f"camera {n!r} differs in size, wrist flag, arm or per-step extrinsics",
                    "keep cameras fixed",
                )
            if (c.K is None) != (ref.K is None):
                bad(
                    f"camera {n!r} is calibrated in one episode and not in another (K)",
                    "calibrate it in every episode or in none",
                )

    def static_calibration(self, ep: Episode) -> dict[str, dict[str, Any]]:
        """camera -> {K, T_world_cam} of `ep` for the cameras whose static calibration differs from the
        first episode's (LIBERO scenes, DROID rigs): written per episode to meta/ervla.json."""
        out = {}
        for n, c in ep.cameras.items():
            ref = self.cameras[n]
            pose_differs = not c.per_step_extrinsics and not _same(c.T_world_cam, ref.T_world_cam)
            if not _same(c.K, ref.K) or pose_differs:
                out[n] = {
                    "K": None if c.K is None else np.asarray(c.K, np.float64).tolist(),
                    "T_world_cam": None
                    if c.T_world_cam is None or c.per_step_extrinsics
                    else np.asarray(c.T_world_cam, np.float64).tolist(),
                }
        return out


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _vec_feature(width: int, dtype: str, names: list[str] | None) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [width], "names": names}


def _features(lay: _Layout, ep: Episode) -> dict[str, dict[str, Any]]:
    """The info.json feature dict (video `info` blocks are filled in after encoding)."""
    f: dict[str, dict[str, Any]] = {
        "observation.state": _vec_feature(len(ep.state_names()), "float32", ep.state_names()),
    }
    for a, (joints, _) in lay.arms.items():
        f[f"observation.ee_pos.{a}"] = _vec_feature(3, "float32", ["x", "y", "z"])
        f[f"observation.ee_rot.{a}"] = _vec_feature(
            9, "float32", [f"r{i}{j}" for i in range(3) for j in range(3)]
        )
        f[f"observation.gripper.{a}"] = _vec_feature(1, "float32", ["closure"])
        if joints is not None:
            f[f"observation.joints.{a}"] = _vec_feature(
                joints, "float32", [f"joint_{j}" for j in range(joints)]
            )
    for c, cam in lay.cameras.items():
        if cam.per_step_extrinsics:  # float64 so that calibration round-trips exactly
            f[f"observation.cam_pose.{c}"] = _vec_feature(
                16, "float64", [f"T{i}{j}" for i in range(4) for j in range(4)]
            )
    names = []
    for fl in lay.action_spec.fields:
        sub = list("xyz") if fl.part == "pos" and fl.width == 3 else [str(i) for i in range(fl.width)]
        names += [f"{fl.arm}.{fl.part}" if fl.width == 1 else f"{fl.arm}.{fl.part}.{s}" for s in sub]
    f["action"] = _vec_feature(lay.action_spec.dim, "float32", names)
    for c, cam in lay.cameras.items():
        f[f"observation.images.{c}"] = {
            "dtype": "video",
            "shape": [cam.height, cam.width, 3],
            "names": ["height", "width", "channels"],
        }
    return f | {k: dict(v) for k, v in DEFAULT_FEATURES.items()}


def _arrow_type(ft: dict[str, Any]) -> pa.DataType:
    base = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return base if ft["shape"] == [1] else pa.list_(pa.field("element", base), ft["shape"][0])


def _hf_feature(ft: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` feature JSON that LeRobot's writer stores in each data file's schema metadata."""
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def _column(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    if pa.types.is_fixed_size_list(typ):
        flat = np.ascontiguousarray(values, dtype=typ.value_type.to_pandas_dtype()).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)
    return pa.array(np.asarray(values).reshape(-1), type=typ)


def _spec_dict(lay: _Layout, robot_type: str, name: str) -> dict[str, Any]:
    arms = {}
    for a, (joints, tcp) in lay.arms.items():
        arms[a] = {
            "ee_pos": f"observation.ee_pos.{a}",
            "ee_rot": f"observation.ee_rot.{a}",
            "ee_rot_format": "matrix",
            "gripper": f"observation.gripper.{a}",
            "tcp_offset": [float(x) for x in tcp],
        }
        if joints is not None:
            arms[a]["joint_pos"] = f"observation.joints.{a}"
    cams = {}
    for c, cam in lay.cameras.items():
        d: dict[str, Any] = {"key": f"observation.images.{c}", "is_wrist": cam.is_wrist, "arm": cam.arm}
        if cam.K is not None:
            d["K"] = np.asarray(cam.K, np.float64).tolist()
        if cam.per_step_extrinsics:
            d["T_world_cam_column"] = f"observation.cam_pose.{c}"
        elif cam.T_world_cam is not None:
            d["T_world_cam"] = np.asarray(cam.T_world_cam, np.float64).tolist()
        cams[c] = d
    spec = {"name": name, "robot_type": robot_type, "arms": arms, "cameras": cams}
    spec["actions"] = {"column": "action", **lay.action_spec.to_dict()}
    return EmbodimentSpec.from_dict(spec, where="generated spec").to_dict()  # validates what we write


def write_lerobot_dataset(
    episodes: Iterable[Episode],
    root: str | Path,
    *,
    overwrite: bool = False,
    video_codec: str = "libsvtav1",
    crf: int | None = 30,
    gop: int | None = 2,
    pix_fmt: str = "yuv420p",
    encoder_threads: int | None = None,
    chunks_size: int = 1000,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
    robot_type: str | None = None,
    spec_name: str = "ervla_lerobot",
    progress: bool = True,
) -> Path:
    """Validate and write episodes as a LeRobot v3.0 folder at `root`; returns `root`.

    The folder is built under a temporary name and renamed into place, so a failure leaves nothing behind;
    an existing `root` is an error unless `overwrite`. Defaults follow lerobot 0.4.4 (AV1 via SVT-AV1,
    yuv420p, GOP 2, CRF 30; 1000 files per chunk, 100 MB data files, 200 MB video files).
    """
    for name, v in (("chunks_size", chunks_size), ("data_files_size_in_mb", data_files_size_in_mb)):
        if not v > 0:
            raise ValueError(f"{name} is {v!r}; give a positive number")
    if not video_files_size_in_mb > 0:
        raise ValueError(f"video_files_size_in_mb is {video_files_size_in_mb!r}; give a positive number")
    enc = VideoEncoding(codec=video_codec, pix_fmt=pix_fmt, crf=crf, gop=gop, threads=encoder_threads)
    root = Path(root)
    with atomic_directory(root, overwrite=overwrite) as tmp:
        _Writer(tmp, enc, chunks_size, data_files_size_in_mb, video_files_size_in_mb).run(
            episodes, robot_type, spec_name, progress
        )
    logger.info("wrote LeRobot v3.0 dataset %s", root)
    return root


class _Writer:
    def __init__(self, root: Path, enc: VideoEncoding, chunks: int, data_mb: float, video_mb: float):
        self.root, self.enc, self.chunks = root, enc, chunks
        self.data_mb, self.video_mb = data_mb, video_mb
        self.data = _Rolling(chunks, data_mb)
        self.meta = _Rolling(chunks, data_mb)
        self.videos: dict[str, tuple[_Rolling, VideoWriter | None]] = {}
        self.data_writer: pq.ParquetWriter | None = None
        self.box_writer: pq.ParquetWriter | None = None  # ground-truth boxes of the current data file
        self.meta_rows: list[dict[str, Any]] = []
        self.tasks: dict[str, int] = {}
        self.stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.ervla_eps: list[dict[str, Any]] = []
        self.frames_total = 0

    def run(
        self, episodes: Iterable[Episode], robot_type: str | None, spec_name: str, progress: bool
    ) -> None:
        lay = feats = schema = None
        total = len(episodes) if hasattr(episodes, "__len__") else None
        try:
            for i, ep in enumerate(
                progress_bar(episodes, total=total, desc="LeRobot v3", unit="ep", enabled=progress)
            ):
                validate(ep)
                if lay is None:
                    lay = _Layout.of(ep)
                    feats = _features(lay, ep)
                    robot_type = robot_type or str(ep.metadata.get("robot_type", "unknown"))
                    data_feats = {k: v for k, v in feats.items() if v["dtype"] != "video"}
                    hf = json.dumps(
                        {"info": {"features": {k: _hf_feature(v) for k, v in data_feats.items()}}}
                    )
                    schema = pa.schema(
                        [pa.field(k, _arrow_type(v)) for k, v in data_feats.items()],
                        metadata={"huggingface": hf},
                    )
                    self.videos = {c: (_Rolling(self.chunks, self.video_mb), None) for c in lay.cameras}
                lay.check(ep)
                self._episode(i, ep, lay, schema)
        finally:
            self._close_files()
        if lay is None:
            raise ValueError("no episodes to write; pass at least one Episode")
        self._finish(lay, feats, robot_type, spec_name)

    def _episode(self, i: int, ep: Episode, lay: _Layout, schema: pa.Schema) -> None:
        T = ep.length
        cols: dict[str, np.ndarray] = {"observation.state": ep.state_vector()}
        for a, arm in ep.arms.items():
            cols[f"observation.ee_pos.{a}"] = arm.ee_pos
            cols[f"observation.ee_rot.{a}"] = np.asarray(arm.ee_rot).reshape(T, 9)
            cols[f"observation.gripper.{a}"] = arm.gripper
            if arm.joint_pos is not None:
                cols[f"observation.joints.{a}"] = arm.joint_pos
        for c, cam in ep.cameras.items():
            if cam.per_step_extrinsics:
                cols[f"observation.cam_pose.{c}"] = np.asarray(cam.T_world_cam, np.float64).reshape(T, 16)
        cols["action"] = ep.actions
        task = self.tasks.setdefault(ep.instruction, len(self.tasks))
        cols |= {
            "timestamp": np.asarray(ep.timestamps, np.float32),
            "frame_index": np.arange(T),
            "episode_index": np.full(T, i),
            "index": np.arange(self.frames_total, self.frames_total + T),
            "task_index": np.full(T, task),
        }
        table = pa.table([_column(cols[f.name], f.type) for f in schema], schema=schema)
        if self.data.place(table.nbytes):
            self._close_data()
        if self.data_writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.data.chunk, file_index=self.data.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.data_writer = pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=True)
        self.data_writer.write_table(table)
        self.data.size += table.nbytes
        self.data.count += 1
        row: dict[str, Any] = {"episode_index": i, "tasks": [ep.instruction], "length": T}
        row |= {"data/chunk_index": self.data.chunk, "data/file_index": self.data.file}
        row |= {"dataset_from_index": self.frames_total, "dataset_to_index": self.frames_total + T}
        stats = {k: feature_stats(v) for k, v in cols.items()}
        for c in lay.cameras:
            key = f"observation.images.{c}"
            frames = np.asarray(ep.frames[c])
            seg = encode_segment(frames, self.root / "videos" / key, lay.fps, self.enc)
            roll, w = self.videos[c]
            if roll.place(seg.size_bytes) and w is not None:
                w.close()
                w = None
            if w is None:
                path = self.root / VIDEO_PATH.format(
                    video_key=key, chunk_index=roll.chunk, file_index=roll.file
                )
                w = VideoWriter(path, lay.fps, lay.cameras[c].width, lay.cameras[c].height, self.enc)
                self.videos[c] = (roll, w)
            t0, t1 = w.append_segment(seg)
            roll.size, roll.count = roll.size + seg.size_bytes, roll.count + 1
            row |= {f"videos/{key}/chunk_index": roll.chunk, f"videos/{key}/file_index": roll.file}
            row |= {f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t1}
            stats[key] = image_stats(frames)
        for k, s in stats.items():
            row |= {f"stats/{k}/{n}": np.asarray(v).tolist() for n, v in s.items()}
        self.stats.append(stats)
        est = len(json.dumps(row))
        if self.meta.place(est):
            self._flush_meta()
        self.meta.size += est
        self.meta.count += 1
        row |= {"meta/episodes/chunk_index": self.meta.chunk, "meta/episodes/file_index": self.meta.file}
        self.meta_rows.append(row)
        self.frames_total += T
        self._extras(i, ep, lay)

    def _extras(self, i: int, ep: Episode, lay: _Layout) -> None:
        regular = bool(np.array_equal(np.asarray(ep.timestamps, np.float64), np.arange(ep.length) / ep.fps))
        e: dict[str, Any] = {
            "episode_index": i,
            "episode_id": str(ep.episode_id),
            "instruction": ep.instruction,
            "metadata": ep.metadata,
            "timestamps": "regular" if regular else "column",  # regular: exactly frame_index / fps
            "boxes": {c: sorted(objs) for c, objs in (ep.boxes or {}).items()}
            if ep.boxes is not None
            else None,
            "masks": None,
            "mask_labels": None,
        }
        calibration = lay.static_calibration(ep)
        if calibration:  # per-episode static calibration; the reader prefers it over the spec's
            e["calibration"] = calibration
        parts = []
        for c, objs in (ep.boxes or {}).items():
            for obj, b in objs.items():
                b = np.asarray(b, np.float32)
                t = np.flatnonzero(np.isfinite(b).all(-1))  # long format: visible boxes only
                cols = {"episode_index": np.full(len(t), i), "frame_index": t, "camera": [c] * len(t)}
                cols |= {"object": [obj] * len(t)} | {
                    k: b[t, j] for j, k in enumerate(("x1", "y1", "x2", "y2"))
                }
                parts.append(pa.table(cols, schema=_BOX_SCHEMA))
        if parts:
            if self.box_writer is None:
                path = self.root / BOXES_PATH.format(chunk_index=self.data.chunk, file_index=self.data.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                self.box_writer = pq.ParquetWriter(path, _BOX_SCHEMA)
            self.box_writer.write_table(pa.concat_tables(parts))
        if ep.masks:
            rel = MASKS_PATH.format(episode_index=i)
            (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(self.root / rel, **{c: np.asarray(m) for c, m in ep.masks.items()})
            e["masks"], e["mask_labels"] = rel, {str(k): v for k, v in (ep.mask_labels or {}).items()}
        self.ervla_eps.append(e)

    def _close_data(self) -> None:
        if self.data_writer is not None:
            self.data_writer.close()
            self.data_writer = None
        if self.box_writer is not None:
            self.box_writer.close()
            self.box_writer = None

    def _flush_meta(self) -> None:
        if self.meta_rows:
            first = self.meta_rows[0]
            path = self.root / EPISODES_PATH.format(
                chunk_index=first["meta/episodes/chunk_index"], file_index=first["meta/episodes/file_index"]
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist(self.meta_rows), path, compression="snappy")
            self.meta_rows = []

    def _close_files(self) -> None:
        self._close_data()
        for c, (roll, w) in self.videos.items():
            if w is not None:
                w.close()
                self.videos[c] = (roll, None)
        self._flush_meta()

    def _finish(self, lay: _Layout, feats: dict[str, Any], robot_type: str, spec_name: str) -> None:
        for c in lay.cameras:
            key = f"observation.images.{c}"
            feats[key]["info"] = probe_video(
                self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            ).lerobot_info()
        names = list(self.tasks)
        tasks = pa.table(
            {
                "task_index": pa.array(range(len(names)), pa.int64()),
                "__index_level_0__": pa.array(names, pa.string()),
            }
        ).replace_schema_metadata({"pandas": _TASKS_PANDAS_META})
        pq.write_table(tasks, self.root / "meta" / "tasks.parquet")
        atomic_write_json(self.root / "meta" / "stats.json", _jsonable(aggregate_stats(self.stats)), indent=4)
        n = len(self.ervla_eps)
        fps: float | int = int(lay.fps) if lay.fps.is_integer() else lay.fps
        if not lay.fps.is_integer():
            logger.warning("fps %s is not an integer; lerobot's LeRobotDataset expects integer fps", lay.fps)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": n,
            "total_frames": self.frames_total,
            "total_tasks": len(names),
            "chunks_size": self.chunks,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if lay.cameras else None,
            "features": feats,
        }
        atomic_write_json(self.root / "meta" / "info.json", info, indent=4)
        extra = {
            "format": "ervla.lerobot",
            "version": 1,
            "spec": _spec_dict(lay, robot_type, spec_name),
            "boxes_path": BOXES_PATH,
            "episodes": self.ervla_eps,
        }
        atomic_write_json(self.root / ERVLA_META, extra)
