"""Read LeRobot v3.0 and v2.1 folders into Episodes (`LeRobotSource`); writing is in `lerobot_write`.

Layout: see `ervla.data.lerobot_write`. `write_lerobot_dataset` is re-exported here, so
`from ervla.data.lerobot import LeRobotSource, write_lerobot_dataset` is the one import users need.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ervla.data.episode import (
    Arm,
    Camera,
    Episode,
    EpisodeError,
    Problem,
    find_problems,
)
from ervla.data.lerobot_write import BOXES_PATH, ERVLA_META, write_lerobot_dataset
from ervla.data.spec import ColumnRef, EmbodimentSpec, builtin_specs, resolve_spec
from ervla.data.video import (
    ImageFrames,
    VideoFrames,
    probe_video,
)
from ervla.geometry import ROTATION_WIDTH, rotation_to_matrix
from ervla.paths import PathEscapeError, contained, expand_template

logger = logging.getLogger(__name__)

__all__ = ["LeRobotEpisodeError", "LeRobotSource", "write_lerobot_dataset"]


# ========================================================================================= reader ======
class LeRobotEpisodeError(EpisodeError):
    """An episode of a LeRobot folder failed to read or validate; the message names dataset and files."""

    def __init__(self, problems: list[Problem], where: str):
        super().__init__(problems)
        self.where = where
        self.args = (f"{where}: {self.args[0]}",)


@dataclass
class _Record:
    """Where one episode lives on disk."""

    index: int  # episode_index
    length: int  # rows according to the episode metadata
    tasks: list[str]  # task strings of the episode metadata
    data: Path  # parquet file holding its rows (with other episodes' rows in v3.0)
    videos: dict[str, tuple[Path, float, float | None]] = field(
        default_factory=dict
    )  # key -> (file, from, to)
    boxes: Path | None = None  # ervla ground-truth boxes side table


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} is missing; point at the root of a complete LeRobot dataset"
        ) from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); restore it from the original dataset") from e


def _parquet(path: Path, columns: list[str] | None = None, schema_only: bool = False) -> Any:
    """Read a metadata/data parquet file; an unreadable one is an error that names it."""
    try:
        return pq.read_schema(path) if schema_only else pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing; restore it from the original dataset") from None
    except (pa.ArrowException, OSError) as e:
        raise ValueError(
            f"{path} is not a readable parquet file ({e}); it may be truncated: restore it from the "
            "original dataset"
        ) from e


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        raise FileNotFoundError(
            f"{path} is missing; a LeRobot v2.1 dataset needs it (see lerobot's v2.1 format)"
        )
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} line {n} is not valid JSON ({e}); restore it") from e
    return out


def _numpy(col: pa.ChunkedArray | pa.Array, name: str, where: str) -> np.ndarray:
    """An Arrow column of scalars or equal-length (nested) lists -> (N,) or (N, D, ...) numpy."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n, shape = len(arr), []
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
    ):
        if arr.null_count:
            raise ValueError(f"{where}: column {name!r} has null rows; fix or drop them")
        if pa.types.is_fixed_size_list(arr.type):
            width = arr.type.list_size
        else:
            lens = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
            if lens.size and (lens != lens[0]).any():
                raise ValueError(
                    f"{where}: column {name!r} has rows of {lens.min()} to {lens.max()} values; "
                    "store one fixed-width vector per row"
                )
            width = int(lens[0]) if lens.size else 0
        shape.append(width)
        arr = arr.flatten()
    out = arr.to_numpy(zero_copy_only=False)
    if out.dtype == object:
        raise ValueError(f"{where}: column {name!r} has type {arr.type}, not numbers; map a numeric column")
    return out.reshape(n, *shape)


def _hw(ft: dict[str, Any]) -> tuple[int, int]:
    """(H, W) of an image/video feature: video info, else the shape's names, else HWC/CHW by channel count."""
    info = ft.get("info") or {}
    if "video.height" in info and "video.width" in info:
        return int(info["video.height"]), int(info["video.width"])
    shape, names = list(ft["shape"]), list(ft.get("names") or [])
    if "height" in names and "width" in names:
        return int(shape[names.index("height")]), int(shape[names.index("width")])
    return (int(shape[0]), int(shape[1])) if shape[-1] in (1, 3, 4) else (int(shape[1]), int(shape[2]))


class LeRobotSource:
    """A LeRobot v3.0 or v2.1 folder as an `EpisodeSource`; frames come back as lazy `VideoFrames`.

    spec: how the columns map onto the Episode schema (an EmbodimentSpec, a built-in name or a YAML/JSON
    path); None uses meta/ervla.json, which datasets written by ervla carry.
    tolerance_s: allowed distance between a video frame's timestamp and its slot (LeRobot's default).
    video_threads: decoder threads per video (1 keeps each reader on one core).
    """

    def __init__(
        self,
        root: str | Path,
        spec: EmbodimentSpec | str | Path | None = None,
        *,
        tolerance_s: float = 1e-4,
        video_threads: int = 1,
    ):
        self.path = Path(root)
        self.info = _load_json(self.path / "meta" / "info.json")
        self.version = str(self.info.get("codebase_version", "?"))
        if not (self.version.startswith("v3.") or self.version in ("v2.0", "v2.1")):
            raise ValueError(
                f"{self.path}: codebase_version {self.version!r} is not supported; ervla reads v3.x and v2.1 "
                "(convert older datasets with lerobot's conversion scripts)"
            )
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise ValueError(
                    f"{self.path}/meta/info.json is missing {key!r}; restore it from the original"
                )
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self._checked: dict[str, Path] = {}  # relative path -> its checked location (`_inside`)
        meta = self.path / ERVLA_META
        self.ervla = _load_json(meta) if meta.exists() else None
        self.spec = self._resolve(spec)
        self.fps = float(self.spec.fps or self.info["fps"])
        self.tolerance_s, self.video_threads = float(tolerance_s), int(video_threads)
        self._columns = self._check_spec()
        self._ervla_eps = {int(e["episode_index"]): e for e in (self.ervla or {}).get("episodes", [])}
        self._tasks, self._records = self._load_v3() if self.version.startswith("v3.") else self._load_v2()
        self._table: tuple[Path | None, pa.Table | None] = (None, None)  # last data file read
        self._box_table: tuple[Path | None, pa.Table | None] = (None, None)
        self._file_frames: dict[Path, int] = {}
        self.skipped = 0  # episodes the last `iter_episodes(skip_invalid=True)` skipped
        self._unknown_tasks: set[str] = set()  # tasks without a scene, warned about once

    # ---- set-up --------------------------------------------------------------------------------------
    def _inside(self, template: Any, field: str, **values: Any) -> Path:
        """A path template of the dataset's metadata, filled in and checked to stay inside the dataset
        (once per distinct file: v3 episodes share their files, and the check resolves symlinks)."""
        rel = expand_template(template, field, ("video_key",), **values)
        if rel not in self._checked:
            self._checked[rel] = contained(self.path, rel, field)
        return self._checked[rel]

    def _resolve(self, spec: EmbodimentSpec | str | Path | None) -> EmbodimentSpec:
        if spec is not None:
            return resolve_spec(spec)
        if self.ervla is not None:
            return EmbodimentSpec.from_dict(self.ervla["spec"], where=str(self.path / ERVLA_META))
        data = sorted(k for k, f in self.features.items() if f.get("dtype") not in ("video", "image"))
        cams = sorted(k for k, f in self.features.items() if f.get("dtype") in ("video", "image"))
        raise ValueError(
            f"{self.path} was not written by ervla (no {ERVLA_META}), so it needs an embodiment spec saying "
            f"which columns hold EE pose, gripper, cameras and actions: pass spec= one of the built-ins "
            f"{builtin_specs()} or a YAML file (format: ervla.data.spec). Its columns: {data}; "
            f"cameras: {cams}"
        )

    def _check_spec(self) -> list[str]:
        """Check every column the spec reads against info.json; return the data columns to load."""
        name, feats = self.spec.name, self.features
        cols = {"timestamp", "frame_index", "episode_index", "task_index"} & set(feats)
        for req in ("timestamp", "frame_index", "episode_index"):
            if req not in feats:
                raise ValueError(
                    f"{self.path}/meta/info.json has no {req!r} feature; LeRobot datasets need it"
                )

        def need(ref: ColumnRef, where: str, width: int | None) -> None:
            ft = feats.get(ref.column)
            if ft is None or ft.get("dtype") in ("video", "image", "string"):
                have = sorted(
                    k for k, f in feats.items() if f.get("dtype") not in ("video", "image", "string")
                )
                what = "is not a feature" if ft is None else f"is a {ft['dtype']} feature"
                raise ValueError(
                    f"{self.path}: spec {name!r} {where} reads column {ref.column!r}, which {what} "
                    f"of this dataset (numeric features: {have}); fix the spec's column reference"
                )
            full = int(np.prod(ft["shape"]))
            got = len(range(full)[slice(ref.start, ref.stop)])
            if width is not None and got != width:
                raise ValueError(
                    f"{self.path}: spec {name!r} {where} = {str(ref)!r} selects {got} of the {full} "
                    f"values of {ref.column!r} but needs {width}; fix the slice"
                )
            cols.add(ref.column)

        for a, arm in self.spec.arms.items():
            need(arm.ee_pos, f"arms.{a}.ee_pos", 3)
            need(arm.ee_rot, f"arms.{a}.ee_rot", ROTATION_WIDTH[arm.ee_rot_format])
            need(arm.gripper, f"arms.{a}.gripper", None)
            if arm.joint_pos is not None:
                need(arm.joint_pos, f"arms.{a}.joint_pos", None)
        for c, cam in self.spec.cameras.items():
            ft = feats.get(cam.key)
            if ft is None or ft.get("dtype") not in ("video", "image"):
                have = sorted(k for k, f in feats.items() if f.get("dtype") in ("video", "image"))
                raise ValueError(
                    f"{self.path}: spec {name!r} cameras.{c}.key is {cam.key!r}, which is not a "
                    f"video/image feature (cameras here: {have}); fix the key or drop the camera"
                )
            if ft["dtype"] == "image":
                cols.add(cam.key)
            if cam.T_world_cam_column is not None:
                need(cam.T_world_cam_column, f"cameras.{c}.T_world_cam_column", cam.pose_width)
        acts = self.spec.actions.columns
        for i, ref in enumerate(acts):
            need(ref, "actions.column" if len(acts) == 1 else f"actions.column[{i}]", None)
        widths = [len(range(int(np.prod(feats[r.column]["shape"])))[slice(r.start, r.stop)]) for r in acts]
        if sum(widths) != self.spec.actions.spec.dim:
            raise ValueError(
                f"{self.path}: spec {name!r} actions.column {self.spec.actions} selects {sum(widths)} values "
                f"({' + '.join(map(str, widths))}) but its fields describe {self.spec.actions.spec.dim}; "
                "fix the column slices or the fields"
            )
        return sorted(cols)

    def _load_v3(self) -> tuple[dict[int, str], list[_Record]]:
        t = _parquet(self.path / "meta" / "tasks.parquet")
        col = "task"
        if col not in t.column_names:  # LeRobot stores the strings as the pandas index
            pmeta = json.loads((t.schema.metadata or {}).get(b"pandas", b"{}"))
            idx = [c for c in pmeta.get("index_columns", []) if isinstance(c, str)]
            col = idx[0] if idx else "__index_level_0__"
        tasks = dict(zip(t["task_index"].to_pylist(), t[col].to_pylist(), strict=True))
        files = sorted((self.path / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise FileNotFoundError(
                f"{self.path}/meta/episodes has no parquet files; the v3.0 dataset is incomplete"
            )
        vkeys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        need += [f"videos/{k}/{s}" for k in vkeys for s in ("chunk_index", "file_index", "from_timestamp")]
        recs = []
        for f in files:
            names = _parquet(f, schema_only=True).names
            missing = [c for c in need if c not in names]
            if missing:
                raise ValueError(
                    f"{f} lacks column(s) {missing}; regenerate the episode metadata with lerobot"
                )
            for r in _parquet(f, columns=[c for c in names if not c.startswith("stats/")]).to_pylist():
                loc = {"chunk_index": r["data/chunk_index"], "file_index": r["data/file_index"]}
                rec = _Record(
                    int(r["episode_index"]),
                    int(r["length"]),
                    list(r.get("tasks") or []),
                    self._inside(self.info["data_path"], "meta/info.json data_path", **loc),
                )
                for k in vkeys:
                    p = self._inside(
                        self.info["video_path"],
                        "meta/info.json video_path",
                        video_key=k,
                        chunk_index=r[f"videos/{k}/chunk_index"],
                        file_index=r[f"videos/{k}/file_index"],
                    )
                    t0, t1 = float(r[f"videos/{k}/from_timestamp"]), r.get(f"videos/{k}/to_timestamp")
                    rec.videos[k] = (p, t0, t1)
                if self.ervla is not None:
                    boxes = self.ervla.get("boxes_path", BOXES_PATH)
                    rec.boxes = self._inside(boxes, f"{ERVLA_META} boxes_path", **loc)
                recs.append(rec)
        return tasks, sorted(recs, key=lambda r: r.index)

    def _load_v2(self) -> tuple[dict[int, str], list[_Record]]:
        tasks = {int(t["task_index"]): str(t["task"]) for t in _jsonl(self.path / "meta" / "tasks.jsonl")}
        chunks = int(self.info.get("chunks_size", 1000))
        vkeys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        recs = []
        for e in sorted(_jsonl(self.path / "meta" / "episodes.jsonl"), key=lambda e: e["episode_index"]):
            i = int(e["episode_index"])
            loc = {"episode_chunk": i // chunks, "episode_index": i}
            rec = _Record(
                i,
                int(e["length"]),
                list(e.get("tasks") or []),
                self._inside(self.info["data_path"], "meta/info.json data_path", **loc),
            )
            for k in vkeys:
                p = self._inside(self.info["video_path"], "meta/info.json video_path", video_key=k, **loc)
                rec.videos[k] = (p, 0.0, None)
            recs.append(rec)
        return tasks, recs

    # ---- rows ----------------------------------------------------------------------------------------
    def _rows(self, rec: _Record) -> pa.Table:
        if self._table[0] != rec.data:
            if not rec.data.exists():
                raise FileNotFoundError(f"data file {rec.data} is missing; restore it or drop the episode")
            names = _parquet(rec.data, schema_only=True).names
            missing = [c for c in self._columns if c not in names]
            if missing:
                raise ValueError(
                    f"data file {rec.data} lacks column(s) {missing} that meta/info.json declares "
                    "and the spec reads; re-export the file or fix the spec"
                )
            self._table = (rec.data, _parquet(rec.data, columns=self._columns))
        t = self._table[1]
        t = t.filter(pc.equal(t["episode_index"], rec.index))
        return t.take(pc.sort_indices(t["frame_index"]))

    def _boxes(self, rec: _Record, T: int, keys: dict[str, list[str]]) -> dict[str, dict[str, np.ndarray]]:
        out = {c: {o: np.full((T, 4), np.nan, np.float32) for o in objs} for c, objs in keys.items()}
        if rec.boxes is None or not rec.boxes.exists():
            return out
        if self._box_table[0] != rec.boxes:
            self._box_table = (rec.boxes, pq.read_table(rec.boxes))
        t = self._box_table[1]
        t = t.filter(pc.equal(t["episode_index"], rec.index))
        xy = np.stack([t[k].to_numpy() for k in ("x1", "y1", "x2", "y2")], -1).astype(np.float32)
        for f, c, o, b in zip(
            t["frame_index"].to_pylist(), t["camera"].to_pylist(), t["object"].to_pylist(), xy, strict=True
        ):
            out.setdefault(c, {}).setdefault(o, np.full((T, 4), np.nan, np.float32))[f] = b
        return out

    def _frames_in(self, path: Path) -> int:
        if path not in self._file_frames:
            if not path.exists():
                raise FileNotFoundError(
                    f"video {path} is missing; restore it or drop the camera from the spec"
                )
            self._file_frames[path] = probe_video(path).num_frames
        return self._file_frames[path]

    # ---- episodes ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._records)

    @property
    def episode_indices(self) -> list[int]:
        """The dataset's own `episode_index` of each position (meta/episodes order; may have gaps)."""
        return [int(r.index) for r in self._records]

    def _build(self, i: int) -> tuple[Episode | None, list[Problem], str]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"episode {i} is out of range; {self.path} has {len(self)} episodes")
        rec = self._records[i]
        ex = self._ervla_eps.get(rec.index, {})
        eid = str(ex.get("episode_id", rec.index))
        rel = rec.data.relative_to(self.path) if rec.data.is_relative_to(self.path) else rec.data
        where = f"LeRobot {self.version} dataset {self.path}, episode_index {rec.index} ({rel})"
        probs: list[Problem] = []

        def bad(fld: str, value: str, fix: str) -> None:
            probs.append(Problem(eid, fld, value, fix))

        try:
            t = self._rows(rec)
        except (OSError, ValueError, pa.ArrowException) as e:
            bad("rows", str(e), "re-export the episode, or skip it (iter_episodes(skip_invalid=True))")
            return None, probs, where
        T = t.num_rows
        if rec.length != T:
            bad(
                "length",
                f"is {rec.length} in the episode metadata but {rel} holds {T} rows",
                "re-export the episode or correct meta/episodes",
            )
        if T == 0:
            bad("rows", f"{rel} holds no rows for this episode", "drop the episode from meta/episodes")
            return None, probs, where
        frame_index = _numpy(t["frame_index"], "frame_index", str(rel))
        if not np.array_equal(frame_index, np.arange(T)):
            bad(
                "frame_index",
                f"is not 0..{T - 1} (row {int(np.argmax(frame_index != np.arange(T)))} differs)",
                "re-export the episode with contiguous frame indices",
            )
        cache: dict[str, np.ndarray] = {}

        def col(ref: ColumnRef, fld: str) -> np.ndarray:
            if ref.column not in cache:
                cache[ref.column] = _numpy(t[ref.column], ref.column, str(rel)).astype(np.float64)
            v = ref.take(cache[ref.column])
            if not np.isfinite(v).all():
                r, c = (int(x) for x in np.argwhere(~np.isfinite(v))[0])
                bad(
                    fld,
                    f"column {str(ref)!r} has NaN/Inf at row {r} (frame_index {r}), value {c} (file {rel})",
                    "fix or drop the corrupted rows, or skip the episode",
                )
            return v

        def conv(fld: str, fn: Any) -> Any:
            try:
                return fn()
            except (ValueError, KeyError, pa.ArrowException) as e:
                bad(fld, f"could not be read: {e}", "check the spec's column reference and format")
                return None

        arms, ok = {}, True
        for name, a in self.spec.arms.items():
            p = f"arms.{name}"
            pos = conv(f"{p}.ee_pos", lambda a=a, p=p: col(a.ee_pos, f"{p}.ee_pos") * a.position_scale)
            rot = conv(
                f"{p}.ee_rot",
                lambda a=a, p=p: rotation_to_matrix(col(a.ee_rot, f"{p}.ee_rot"), a.ee_rot_format),
            )
            grip = conv(f"{p}.gripper", lambda a=a, p=p: a.gripper_closure(col(a.gripper, f"{p}.gripper")))
            span = conv(
                f"{p}.gripper", lambda a=a, p=p: a.gripper_out_of_range(col(a.gripper, f"{p}.gripper"))
            )
            if span is not None:
                bad(
                    f"{p}.gripper",
                    f"raw values of {str(a.gripper)!r} span [{span[0]:.4g}, {span[1]:.4g}], far outside the "
                    f"spec's open {a.gripper_open:g} .. closed {a.gripper_closed:g}",
                    "set gripper_open / gripper_closed (and gripper_reduce) to the dataset's raw values "
                    "(e.g. millimetres)",
                )
            joints = None
            if a.joint_pos is not None:
                joints = conv(
                    f"{p}.joint_pos", lambda a=a, p=p: col(a.joint_pos, f"{p}.joint_pos").astype(np.float32)
                )
            if pos is None or rot is None or grip is None:
                ok = False
                continue
            f32 = np.float32
            arms[name] = Arm(name, pos.astype(f32), rot.astype(f32), grip.astype(f32), joints, a.tcp_offset)
        actions = conv(
            "actions",
            lambda: np.concatenate([col(r, "actions") for r in self.spec.actions.columns], -1).astype(
                np.float32
            ),
        )
        task = self._tasks.get(int(t["task_index"][0].as_py())) if "task_index" in t.column_names else None
        instruction = ex.get("instruction") or task or (rec.tasks[0] if rec.tasks else "")
        scene = self.spec.scene_of(instruction) if self.spec.scenes else None
        if self.spec.scenes and scene is None and instruction not in self._unknown_tasks:
            self._unknown_tasks.add(instruction)
            logger.warning(
                "%s: task %r is not listed in scene_by_task of spec %r, so its cameras get no per-scene "
                "calibration (no projection labels); add the task to scene_by_task",
                self.path, instruction, self.spec.name,
            )  # fmt: skip
        per_episode = ex.get("calibration") or {}  # written by ervla when static calibration differs
        ts = _numpy(t["timestamp"], "timestamp", str(rel)).astype(np.float64)
        regular = np.arange(T) / self.fps
        if ex.get("timestamps") == "regular" and np.abs(ts - regular).max() <= self.tolerance_s:
            ts = regular  # written as float32 by LeRobot's convention; ervla knows they were exact
        cams, frames = {}, {}
        for cname, c in self.spec.cameras.items():
            ft = self.features[c.key]
            H, W = _hw(ft)
            try:
                if ft["dtype"] == "video":
                    path, t0, t1 = rec.videos[c.key]
                    vfps = float((ft.get("info") or {}).get("video.fps") or self.info["fps"])
                    fr: Any = VideoFrames(
                        path,
                        fps=vfps,
                        length=T,
                        start_s=t0,
                        end_s=t1,
                        width=W,
                        height=H,
                        file_frames=self._frames_in(path),
                        flip=c.flip,
                        threads=self.video_threads,
                        tolerance_s=self.tolerance_s,
                        camera=cname,
                        episode=eid,
                    )
                    if fr.available < T:
                        span = f"{t0:.6g}-{t1:.6g} s" if t1 is not None else f"from {t0:.6g} s"
                        bad(
                            f"frames.{cname}",
                            f"video {path} holds {fr.available} frames for this episode "
                            f"({span}) but the data has {T} rows",
                            "re-encode the video or trim the episode",
                        )
                else:
                    items = t[c.key].combine_chunks()
                    paths = items.field("path").to_pylist() if "path" in items.type.names else [None] * T
                    data = items.field("bytes").to_pylist()
                    # rows without bytes read their file: a path the row supplies, so it must stay inside
                    files = {
                        k: contained(self.path, paths[k], f"{rel} column {c.key!r} row {k} path")
                        for k in range(T)
                        if data[k] is None and paths[k] is not None
                    }
                    fr = ImageFrames(
                        data,
                        width=W,
                        height=H,
                        flip=c.flip,
                        loader=lambda k, files=files: files[k].read_bytes(),
                        camera=cname,
                        episode=eid,
                    )
            except (OSError, ValueError, KeyError) as e:
                bad(f"frames.{cname}", str(e), "restore the video or drop the camera from the spec")
                continue
            pose, K = c.static_pose(), c.K_array()
            sc = self.spec.scenes.get(scene, {}).get(cname) if scene is not None else None
            if sc is not None:
                K = sc.K_for(W, H) if sc.K is not None else K
                pose = np.asarray(sc.T_world_cam, np.float64) if sc.T_world_cam is not None else pose
            if cname in per_episode:
                cal = per_episode[cname]
                K = np.asarray(cal["K"], np.float64) if cal.get("K") is not None else None
                pose = np.asarray(cal["T_world_cam"], np.float64) if cal.get("T_world_cam") else None
            if c.T_world_cam_column is not None:
                pose = conv(
                    f"cameras.{cname}.T_world_cam",
                    lambda c=c, cname=cname: c.convert_poses(
                        col(c.T_world_cam_column, f"cameras.{cname}.T_world_cam")
                    ),
                )
            if pose is not None and np.ndim(pose) == 3 and c.extrinsics_per == "episode":
                spread = float(np.abs(pose - pose[0]).max())
                if spread > 1e-6:
                    bad(
                        f"cameras.{cname}.T_world_cam",
                        f"column {c.T_world_cam_column} varies by {spread:.3g} within the episode "
                        f"(file {rel})",
                        "a per-episode static calibration (extrinsics_per: episode) must repeat one pose on "
                        "every row; use extrinsics_per: step for a moving camera",
                    )
                pose = pose[0]  # one static camera-to-world pose for this episode
            cams[cname] = Camera(cname, W, H, K, pose, c.is_wrist, c.arm)
            frames[cname] = fr
        if not ok or actions is None:
            return None, probs, where
        masks = labels = None
        if ex.get("masks"):
            try:
                masks_file = contained(self.path, ex["masks"], f"{ERVLA_META} episode {rec.index} masks")
            except PathEscapeError as e:
                bad("masks", str(e), "restore meta/ervla.json from the original dataset")
                return None, probs, where
            with np.load(masks_file, allow_pickle=False) as z:
                masks = {k: z[k] for k in z.files}
            labels = {int(k): v for k, v in (ex.get("mask_labels") or {}).items()}
        ep = Episode(
            episode_id=eid,
            instruction=instruction,
            fps=self.fps,
            timestamps=ts,
            arms=arms,
            actions=actions,
            action_spec=self.spec.actions.spec,
            cameras=cams,
            frames=frames,
            boxes=self._boxes(rec, T, ex["boxes"]) if ex.get("boxes") is not None else None,
            masks=masks,
            mask_labels=labels,
            metadata=ex.get("metadata")
            if "metadata" in ex
            else {
                "source": "lerobot",
                "dataset": str(self.path),
                "episode_index": rec.index,
                "robot_type": self.info.get("robot_type"),
            }
            | ({"scene": scene} if self.spec.scenes else {}),
        )
        seen = {p.field for p in probs}
        probs += [p for p in find_problems(ep) if p.field not in seen]
        return ep, probs, where

    def episode(self, index: int) -> Episode:
        """Episode `index` (position in episode_index order); raises LeRobotEpisodeError when invalid."""
        ep, probs, where = self._build(index)
        if probs or ep is None:
            raise LeRobotEpisodeError(probs, where)
        return ep

    def __iter__(self) -> Iterator[Episode]:
        return self.iter_episodes()

    def iter_episodes(self, skip_invalid: bool = False) -> Iterator[Episode]:
        """All episodes in order; with skip_invalid, bad ones are logged, counted in `skipped`, left out."""
        self.skipped = 0
        for i in range(len(self)):
            ep, probs, where = self._build(i)
            if probs or ep is None:
                if not skip_invalid:
                    raise LeRobotEpisodeError(probs, where)
                self.skipped += 1
                logger.warning("skipping %s: %s", where, "; ".join(str(p) for p in probs[:3]))
                continue
            yield ep
        if self.skipped:
            logger.warning("skipped %d of %d episodes of %s", self.skipped, len(self), self.path)

    def problems(self) -> dict[int, list[Problem]]:
        """episode_index -> every problem found (empty list when the episode is valid); decodes no pixels."""
        return {self._records[i].index: self._build(i)[1] for i in range(len(self))}

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary: format, fps, sizes, features, cameras with calibration, state/action layout."""
        s = self.spec
        cams = {}
        for n, c in s.cameras.items():
            H, W = _hw(self.features[c.key])
            cams[n] = {
                "key": c.key,
                "width": W,
                "height": H,
                "K": None if c.K is None else [list(r) for r in c.K],
                "T_world_cam": None if c.static_pose() is None else c.static_pose().tolist(),
                "T_world_cam_column": None if c.T_world_cam_column is None else str(c.T_world_cam_column),
                "is_wrist": c.is_wrist,
                "arm": c.arm,
                "flip": c.flip,
                "calibrated": c.K is not None
                and (c.T_world_cam is not None or c.T_world_cam_column is not None),
                # scenes that calibrate this camera per episode (found from the task text)
                "per_scene": sorted(k for k, cams in s.scenes.items() if n in cams),
            }
        return {
            "format": "lerobot",
            "version": self.version,
            "path": str(self.path),
            "fps": self.fps,
            "robot_type": self.info.get("robot_type"),
            "num_episodes": len(self),
            "num_frames": int(sum(r.length for r in self._records)),
            "num_tasks": len(self._tasks),
            "written_by_ervla": self.ervla is not None,
            "spec": s.name,
            "features": {
                k: {"dtype": f["dtype"], "shape": list(f["shape"])} for k, f in self.features.items()
            },
            "cameras": cams,
            "state": s.to_dict()["arms"],
            "action": {
                "column": str(s.actions),
                "dim": s.actions.spec.dim,
                **s.actions.spec.to_dict(),
            },
        }
