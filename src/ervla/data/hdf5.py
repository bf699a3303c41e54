"""robomimic / LIBERO HDF5 demo files -> Episodes (`Hdf5Source`).

Layout (robomimic docs "datasets/overview"; LIBERO `scripts/create_dataset.py`):

    data                      attrs: env_args (JSON: env_name, env_kwargs{control_freq, camera_names, ...});
                              LIBERO also problem_info (JSON: language_instruction), bddl_file_name,
                              macros_image_convention ("opengl": images stored bottom row first)
    data/demo_N               attrs: num_samples, model_file (MJCF XML of the scene), ep_meta (JSON, optional)
    data/demo_N/actions       (T, A)
    data/demo_N/obs/<key>     (T, k) low-dim state, or (T, H, W, 3) uint8 images
    data/demo_N/rewards|dones|states   optional (T,), (T,), (T, S)
    mask/<filter_key>         optional lists of demo names (robomimic train/valid splits)

Column references in the embodiment spec are paths under the demo group ("obs/ee_pos", "actions").
Frames are read lazily (`Hdf5Frames`) and the spec's flip is undone on access, so frames are upright.
Calibration comes from the spec, else from the demo's `model_file`: K from the camera's fovy and the image
size, T_world_cam from its pose composed with its parent bodies' (static cameras only; cameras on moving
bodies get K but no extrinsics). Calibration always describes the delivered (un-flipped) frames.
Nothing is ever unpickled: only numeric datasets, strings and JSON are read.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ervla.data.episode import Arm, Camera, Episode, EpisodeError, Problem, find_problems
from ervla.data.mjcf import MjcfCamera, parse_mjcf_cameras
from ervla.data.spec import CameraSpec, ColumnRef, EmbodimentSpec, builtin_specs, resolve_spec
from ervla.geometry import (
    ROTATION_WIDTH,
    rotation_to_matrix,
)
from ervla.paths import PathEscapeError, contained

log = logging.getLogger(__name__)

DEFAULT_CONTROL_FREQ = 20.0  # robosuite's default control_freq in Hz, used when env_args does not say
_DEMO = re.compile(r"^demo_(\d+)$")
_LIBERO_SCENE = re.compile(r"^[A-Z0-9_]*SCENE\d+_")  # "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"


class Hdf5FormatError(ValueError):
    """The file does not follow the robomimic/LIBERO layout; the message names file, demo, key and fix."""


def _error(path: Path, demo: str | None, key: str | None, problem: str, fix: str) -> Hdf5FormatError:
    where = str(path) + (f" demo {demo!r}" if demo else "") + (f" key {key!r}" if key else "")
    return Hdf5FormatError(f"{where}: {problem}; {fix}")


def _text(value: Any) -> str:
    """An HDF5 string attribute (str, bytes or numpy scalar) as str."""
    if isinstance(value, bytes | np.bytes_):
        return bytes(value).decode("utf-8")
    return str(value.item() if isinstance(value, np.ndarray) and value.size == 1 else value)


# ---- files and lazy frames ---------------------------------------------------------------------------
_OPEN: dict[tuple[str, int], tuple[h5py.File, tuple[int, int]]] = {}  # (path, pid) -> (handle, inode/mtime)


def _open(path: Path) -> h5py.File:
    """A cached read-only handle; reopened after close, in a forked child, or when the file was replaced."""
    key = (str(path), os.getpid())
    st = os.stat(path)
    stamp = (st.st_ino, st.st_mtime_ns)
    f, seen = _OPEN.get(key, (None, None))
    if f is None or not f.id.valid or seen != stamp:
        if f is not None and f.id.valid:
            f.close()
        f = h5py.File(path, "r")
        try:
            check_self_contained(f, Path(path))
        except PathEscapeError:
            f.close()
            raise
        _OPEN[key] = (f, stamp)
    return f


def check_self_contained(f: h5py.File, path: Path) -> None:
    """Refuse a demo file that makes h5py read other files outside its folder: external links, virtual
    datasets and external raw storage each name a file, which must stay inside the file's own folder
    (`ervla.paths.contained`); a dataset may not pull local files into a corpus."""
    named: list[tuple[str, str]] = []  # (file named, where): collected, since h5py mangles a raise in a visit

    def link(name: str, lk: Any) -> None:
        if isinstance(lk, h5py.ExternalLink):
            named.append((lk.filename, f"{path.name}: external link {name} -> file"))

    def obj(name: str, o: Any) -> None:
        if isinstance(o, h5py.Dataset) and o.is_virtual:
            for vs in o.virtual_sources():
                if vs.file_name != ".":  # "." is this file
                    named.append((vs.file_name, f"{path.name}: virtual dataset {name} -> source file"))
        if isinstance(o, h5py.Dataset):
            for ext in o.external or ():
                named.append((os.fsdecode(ext[0]), f"{path.name}: dataset {name} -> external storage file"))

    f.visititems_links(link)
    f.visititems(obj)
    root = path.parent
    for name, field in named:  # h5py writers often store absolute names: judge where they lead
        if os.path.isabs(name):
            field, name = f"{field} {name!r} (relative to {root})", os.path.relpath(name, root)
        contained(root, name, field)


def close_file(path: str | Path) -> None:
    """Close this process's cached handle on `path` (before writing to the file, say)."""
    f, _ = _OPEN.pop((str(Path(path)), os.getpid()), (None, None))
    if f is not None and f.id.valid:
        f.close()


def _unflip(frames: np.ndarray, flip: str) -> np.ndarray:
    """Undo a stored flip on (..., H, W, 3) frames (same meaning as `CameraSpec.flip`)."""
    if flip == "vertical":
        frames = frames[..., ::-1, :, :]
    elif flip == "horizontal":
        frames = frames[..., :, ::-1, :]
    elif flip == "both":
        frames = frames[..., ::-1, ::-1, :]
    return np.ascontiguousarray(frames)


class Hdf5Frames:
    """Lazy (T, H, W, 3) uint8 frames of one HDF5 image dataset (an `episode.Frames`).

    Reads only the requested steps, undoes the stored flip, and pickles by path (process pools reopen it).
    """

    def __init__(self, path: Path, dataset: str, length: int, flip: str):
        self.path = Path(path)  # the HDF5 file
        self.dataset = dataset  # dataset path inside it, e.g. "data/demo_0/obs/agentview_rgb"
        self.flip = flip  # the flip stored in the file, undone on read
        ds = _open(self.path)[dataset]
        self.shape = (length, *ds.shape[1:])  # the episode's first `length` steps of the dataset
        self.dtype = ds.dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"Hdf5Frames({self.path.name}:{self.dataset}, shape={self.shape}, flip={self.flip!r})"

    def content_digest(self) -> str:
        """What `ervla.data.fingerprint` records of these frames: the stored pixels of the episode's steps."""
        h = hashlib.sha256(f"hdf5:{self.shape}:{self.dtype}:{self.flip}".encode())
        ds = _open(self.path)[self.dataset]
        for lo in range(0, self.shape[0], 64):  # a bounded slab at a time
            h.update(np.ascontiguousarray(ds[lo : min(lo + 64, self.shape[0])]).tobytes())
        return f"hdf5:{h.hexdigest()}"

    def _read(self, idx: np.ndarray) -> np.ndarray:
        """steps (k,) -> frames (k, H, W, 3), un-flipped."""
        if idx.size == 0:
            return np.empty((0, *self.shape[1:]), self.dtype)
        ds = _open(self.path)[self.dataset]
        lo, hi = int(idx.min()), int(idx.max()) + 1
        if hi - lo <= 4 * idx.size:  # a dense request: one contiguous read, then pick
            out = ds[lo:hi][idx - lo]
        else:  # h5py point selection needs increasing, unique indices
            uniq, inv = np.unique(idx, return_inverse=True)
            out = ds[uniq.tolist()][inv]
        return _unflip(out, self.flip)

    def __getitem__(self, index: Any) -> np.ndarray:
        first, rest = (index[0], index[1:]) if isinstance(index, tuple) and index else (index, ())
        n = len(self)
        if first is Ellipsis:
            return self._read(np.arange(n))[index]
        if isinstance(first, int | np.integer):
            i = int(first)
            if not -n <= i < n:
                raise IndexError(f"step {i} is out of range for {n} frames of {self.dataset}")
            out = self._read(np.array([i % n]))[0]
            return out[rest] if rest else out
        out = self._read(np.atleast_1d(np.arange(n)[first]))
        return out[(slice(None), *rest)] if rest else out

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self[:]
        return out if dtype is None else out.astype(dtype)


# ---- the source ----------------------------------------------------------------------------------------
def libero_instruction_from_filename(path: str | Path) -> str | None:
    """LIBERO file name -> task: "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5" -> "turn on the stove"."""
    name = Path(path).name
    if not name.endswith("_demo.hdf5"):
        return None
    return _LIBERO_SCENE.sub("", name[: -len("_demo.hdf5")]).replace("_", " ").strip() or None


def _json(value: Any) -> dict[str, Any] | None:
    try:
        out = json.loads(_text(value))
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
        return None
    return out if isinstance(out, dict) else None


class Hdf5Source:
    """A robomimic / LIBERO demo file as an `EpisodeSource`; demos in natural order (demo_2 before demo_10).

    spec: an EmbodimentSpec, a built-in name or a path; None picks the first built-in spec with
        `extra.reader: hdf5` whose state and action columns the first demo has.
    instruction: task text for every demo, overriding what the file says.
    filter_key: read only the demos listed in `mask/<filter_key>` (robomimic splits, e.g. "train").
    skip_invalid: iteration logs and skips demos that fail to read or validate (and logs the count) instead
        of raising; `episode(i)` always raises.
    require_calibration: validation demands K and T_world_cam on every static camera.
    Spec `extra` options: instruction, instruction_by_env (env_name -> text), mjcf_cameras (camera -> MJCF
    camera name), obs_after_action (obs[t] was recorded after actions[t]: pair obs[t] with actions[t + 1]).
    """

    def __init__(
        self,
        path: str | Path,
        spec: EmbodimentSpec | str | Path | None = None,
        *,
        instruction: str | None = None,
        filter_key: str | None = None,
        skip_invalid: bool = False,
        require_calibration: bool = False,
    ):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"HDF5 demo file {self.path} does not exist")
        self.skip_invalid = skip_invalid
        self.require_calibration = require_calibration
        self.skipped: list[tuple[str, str]] = []  # (demo, reason) for demos the last iteration skipped
        self._instruction = instruction
        self._mjcf: tuple[int, dict[str, MjcfCamera]] | None = None  # (hash of model_file, its cameras)
        f = _open(self.path)
        if not isinstance(f.get("data"), h5py.Group):
            raise self._err(None, "data", "is missing", "expected robomimic/LIBERO data/demo_N groups")
        data = f["data"]
        self.attrs = {k: data.attrs[k] for k in data.attrs}  # file-level attributes of the data group
        for key in ("env_args", "problem_info"):
            if key in self.attrs and _json(self.attrs[key]) is None:
                log.warning("%s: data attribute %r is not a JSON object; ignoring it", self.path, key)
        self.env_args = _json(self.attrs.get("env_args", "{}")) or {}  # robomimic/LIBERO environment metadata
        self.problem_info = _json(self.attrs.get("problem_info", "{}")) or {}  # LIBERO task metadata
        self._unmatched: set[str] = set()  # cameras already warned about for lacking an MJCF camera
        demos = sorted((k for k in data if _DEMO.match(k)), key=lambda k: int(k[5:]))
        if filter_key is not None:
            if not isinstance(f.get(f"mask/{filter_key}"), h5py.Dataset):
                have = sorted(f["mask"]) if "mask" in f else []
                raise self._err(None, f"mask/{filter_key}", "is missing", f"use a filter key from {have}")
            wanted = {_text(x) for x in np.asarray(f[f"mask/{filter_key}"][()]).ravel()}
            demos = [d for d in demos if d in wanted]
        if not demos:
            raise self._err(None, "data", "holds no demo_N groups", "point at a robomimic/LIBERO demo file")
        self.demos: list[str] = demos  # demo group names in reading order
        self.spec: EmbodimentSpec = (
            resolve_spec(spec) if spec is not None else self._detect_spec(data[demos[0]])
        )
        freq = (self.env_args.get("env_kwargs") or {}).get("control_freq")
        if self.spec.fps is not None:
            self.fps, self.fps_source = float(self.spec.fps), "spec"
        elif freq:
            self.fps, self.fps_source = float(freq), "env_args.env_kwargs.control_freq"
        else:
            self.fps, self.fps_source = DEFAULT_CONTROL_FREQ, "robosuite default"
            log.info("%s: env_args has no control_freq; assuming robosuite's %.0f Hz", self.path, self.fps)
        self._shift = bool(self.spec.extra.get("obs_after_action", False))
        self.cameras: dict[str, CameraSpec] = {}  # spec cameras whose images this file has
        for name, cs in self.spec.cameras.items():
            if isinstance(data[demos[0]].get(cs.key), h5py.Dataset):
                self.cameras[name] = cs
            else:
                log.warning("%s: %s has no %r; camera %r dropped", self.path, demos[0], cs.key, name)
        convention = _text(self.attrs.get("macros_image_convention", ""))
        expected = {"opengl": "vertical", "opencv": "none"}.get(convention)
        for name, cs in self.cameras.items():
            if expected and cs.flip != expected:
                log.warning(
                    "%s: images use robosuite's %r convention (undone by flip %r) but camera %r has flip %r; "
                    "calibration from model_file will not match its frames",
                    self.path, convention, expected, name, cs.flip,
                )  # fmt: skip

    def _err(self, demo: str | None, key: str | None, problem: str, fix: str) -> Hdf5FormatError:
        return _error(self.path, demo, key, problem, fix)

    def _detect_spec(self, g: h5py.Group) -> EmbodimentSpec:
        tried = []
        for name in builtin_specs():
            s = resolve_spec(name)
            if s is None or s.extra.get("reader") != "hdf5":
                continue
            tried.append(name)
            cols = [s.actions.column] + [r for a in s.arms.values() for r in (a.ee_pos, a.ee_rot, a.gripper)]
            if all(isinstance(g.get(c.column), h5py.Dataset) for c in cols):
                log.info("%s: using built-in spec %r", self.path, name)
                return s
        have = sorted(g["obs"]) if isinstance(g.get("obs"), h5py.Group) else sorted(g)
        raise self._err(
            g.name[6:], None, f"matches none of the built-in specs {tried} (keys {have})", "pass spec="
        )

    @property
    def env_name(self) -> str | None:
        """The environment name from env_args (or the data attribute env_name)."""
        name = self.env_args.get("env_name") or self.attrs.get("env_name")
        return None if name is None else _text(name)

    @property
    def format(self) -> str:
        """'libero' when the file carries LIBERO's problem attributes, else 'robomimic'."""
        return "libero" if ("problem_info" in self.attrs or "bddl_file_name" in self.attrs) else "robomimic"

    def instruction_for(self, demo: str) -> str | None:
        """argument > spec extra.instruction > demo ep_meta.lang > problem_info > extra.instruction_by_env >
        LIBERO file name; None when nothing names the task."""
        extra = self.spec.extra
        meta = _json(_open(self.path)[f"data/{demo}"].attrs.get("ep_meta", "{}")) or {}
        candidates = (
            self._instruction,
            extra.get("instruction"),
            meta.get("lang"),
            self.problem_info.get("language_instruction"),
            (extra.get("instruction_by_env") or {}).get(self.env_name),
            libero_instruction_from_filename(self.path),
        )
        return next((str(c).strip() for c in candidates if c and str(c).strip()), None)

    def mjcf_cameras(self, demo: str) -> dict[str, MjcfCamera]:
        """Cameras of the demo's `model_file` scene ({} when the demo has none)."""
        xml = _open(self.path)[f"data/{demo}"].attrs.get("model_file")
        if xml is None:
            return {}
        xml = _text(xml)
        if self._mjcf is None or self._mjcf[0] != hash(xml):  # demos of one file usually share the scene
            try:
                self._mjcf = (hash(xml), parse_mjcf_cameras(xml))
            except ValueError as e:
                raise self._err(
                    demo, "model_file", str(e), "fix the MJCF or give K/T_world_cam in the spec"
                ) from e
        return self._mjcf[1]

    def _mjcf_camera(self, name: str, cs: CameraSpec, mjcf: dict[str, MjcfCamera]) -> MjcfCamera | None:
        """The MJCF camera behind a spec camera: extra.mjcf_cameras, else from the obs key or camera name."""
        explicit = (self.spec.extra.get("mjcf_cameras") or {}).get(name)
        base = re.sub(r"_(image|rgb)$", "", cs.key.rsplit("/", 1)[-1])  # obs/agentview_rgb -> agentview
        names = [explicit] if explicit else [base, f"robot0_{base}", name, f"robot0_{name}"]
        found = next((mjcf[n] for n in names if n in mjcf), None)
        if found is None and mjcf and name not in self._unmatched:
            self._unmatched.add(name)
            log.warning(
                "%s: model_file has none of the cameras %s for camera %r (it has %s); set extra.mjcf_cameras",
                self.path, names, name, sorted(mjcf),
            )  # fmt: skip
        return found

    # ---- reading ---------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.demos)

    def _column(self, g: h5py.Group, demo: str, ref: ColumnRef, what: str) -> np.ndarray:
        """ref -> (T, k) float64, checked for presence, numeric dtype and finite values."""
        ds = g.get(ref.column)
        if not isinstance(ds, h5py.Dataset):
            parent = g.get(ref.column.rsplit("/", 1)[0]) if "/" in ref.column else g
            have = sorted(parent) if isinstance(parent, h5py.Group) else sorted(g)
            raise self._err(demo, ref.column, f"is missing (spec {what})", f"map one of {have} in the spec")
        if ds.dtype.kind not in "fiub" or ds.ndim not in (1, 2):
            raise self._err(
                demo, ref.column, f"has shape {ds.shape} dtype {ds.dtype}", f"{what} needs (T, k) numbers"
            )
        values = ref.take(ds[()]).astype(np.float64)
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            fix = "repair the demo or iterate with skip_invalid=True to drop it"
            raise self._err(demo, ref.column, f"has NaN/Inf at step {int(bad[0, 0])}", fix)
        return values

    def episode(self, index: int) -> Episode:
        """Demo `index` (natural order) as a validated Episode; frames stay on disk until indexed."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"demo index {index} is out of range; {self.path} has {len(self)} demos")
        demo = self.demos[index]
        g = _open(self.path)[f"data/{demo}"]
        spec = self.spec
        actions = self._column(g, demo, spec.actions.column, "actions.column")
        lengths = {spec.actions.column.column: len(actions)}
        raw: dict[str, dict[str, np.ndarray]] = {}
        for arm_name, a in spec.arms.items():
            refs = {"ee_pos": a.ee_pos, "ee_rot": a.ee_rot, "gripper": a.gripper, "joint_pos": a.joint_pos}
            raw[arm_name] = {
                k: self._column(g, demo, ref, f"arms.{arm_name}.{k}")
                for k, ref in refs.items()
                if ref is not None
            }
            for k, v in raw[arm_name].items():
                lengths[refs[k].column] = len(v)
            for k, width in (("ee_pos", 3), ("ee_rot", ROTATION_WIDTH[a.ee_rot_format])):
                if raw[arm_name][k].shape[1] != width:
                    got = raw[arm_name][k].shape[1]
                    fix = f"fix arms.{arm_name}.{k} in the spec (ee_rot_format {a.ee_rot_format!r})"
                    raise self._err(demo, str(refs[k]), f"has {got} values per step, expected {width}", fix)
        for cs in self.cameras.values():
            ds = g.get(cs.key)
            if not isinstance(ds, h5py.Dataset):
                raise self._err(demo, cs.key, "is missing", "every demo needs the first demo's image keys")
            if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
                raise self._err(
                    demo, cs.key, f"has shape {ds.shape} dtype {ds.dtype}", "store (T, H, W, 3) uint8"
                )
            lengths[cs.key] = ds.shape[0]
        if "num_samples" in g.attrs:
            lengths["num_samples (attr)"] = int(g.attrs["num_samples"])
        if len(set(lengths.values())) > 1:
            fix = "every obs key and the actions need one row per step; re-export or trim the demo"
            raise self._err(demo, None, f"has mismatched lengths {lengths}", fix)
        T = len(actions)
        obs_sl, act_sl = (slice(0, T - 1), slice(1, T)) if self._shift else (slice(0, T), slice(0, T))
        n = obs_sl.stop
        if n < 1:
            raise self._err(demo, None, f"has {T} steps", "a demo needs at least one aligned step")
        arms = {}
        for arm_name, v in raw.items():
            a = spec.arms[arm_name]
            try:
                rot = rotation_to_matrix(v["ee_rot"][obs_sl], a.ee_rot_format)
            except ValueError as e:
                raise self._err(
                    demo, str(a.ee_rot), f"is not {a.ee_rot_format} ({e})", "check ee_rot_format"
                ) from e
            arms[arm_name] = Arm(
                name=arm_name,
                ee_pos=(v["ee_pos"][obs_sl] * a.position_scale).astype(np.float32),
                ee_rot=rot.astype(np.float32),
                gripper=a.gripper_closure(v["gripper"][obs_sl]).astype(np.float32),
                joint_pos=v["joint_pos"][obs_sl].astype(np.float32) if "joint_pos" in v else None,
                tcp_offset=a.tcp_offset,
            )
        meta: dict[str, Any] = {"source": "ervla.data.hdf5", "format": self.format, "file": str(self.path)}
        meta |= {"demo": demo, "spec": spec.name, "robot_type": spec.robot_type, "env_name": self.env_name}
        if isinstance(g.get("rewards"), h5py.Dataset) and g["rewards"].shape[:1] == (T,):
            meta["reward_sum"] = float(np.asarray(g["rewards"][()], dtype=np.float64)[act_sl].sum())
        instruction = self.instruction_for(demo)
        if instruction is None:
            fix = "pass instruction= or set extra.instruction in the spec"
            raise self._err(demo, None, "names no task (no problem_info, ep_meta or LIBERO file name)", fix)
        cameras, frames = self._views(g, demo, n)
        ep = Episode(
            episode_id=demo,
            instruction=instruction,
            fps=self.fps,
            timestamps=np.arange(n, dtype=np.float64) / self.fps,
            arms=arms,
            actions=actions[act_sl].astype(np.float32),
            action_spec=spec.actions.spec,
            cameras=cameras,
            frames=frames,
            metadata=meta,
        )
        problems = find_problems(ep, require_calibration=self.require_calibration)
        if problems:
            raise EpisodeError([self._locate(p, demo) for p in problems])
        return ep

    def _views(self, g: h5py.Group, demo: str, n: int) -> tuple[dict[str, Camera], dict[str, Hdf5Frames]]:
        """Calibrated cameras and lazy frames for the first n steps of a demo."""
        cameras, frames = {}, {}
        need = any(
            c.K is None or (c.T_world_cam is None and c.T_world_cam_column is None)
            for c in self.cameras.values()
        )
        mjcf = self.mjcf_cameras(demo) if need else {}
        for name, cs in self.cameras.items():
            ds = g[cs.key]
            H, W = int(ds.shape[1]), int(ds.shape[2])
            mc = self._mjcf_camera(name, cs, mjcf)
            K = cs.K_array()
            if K is None and mc is not None:
                try:
                    K = mc.K(W, H)
                except ValueError as e:
                    raise self._err(demo, "model_file", str(e), f"add cameras.{name}.K to the spec") from e
            is_wrist = cs.is_wrist or (mc is not None and mc.moving)
            E = cs.static_pose()
            if cs.T_world_cam_column is not None:
                flat = self._column(g, demo, cs.T_world_cam_column, f"cameras.{name}.T_world_cam_column")
                if flat.shape != (ds.shape[0], 16):
                    got = f"has shape {flat.shape}, expected ({ds.shape[0]}, 16)"
                    raise self._err(
                        demo, str(cs.T_world_cam_column), got, "store row-major 4x4 poses per step"
                    )
                E = cs.convert_poses(flat[:n])
            elif E is None and mc is not None and not is_wrist:
                E = mc.T_world_cam()
            arm = cs.arm or (next(iter(self.spec.arms)) if len(self.spec.arms) == 1 else None)
            cameras[name] = Camera(name, W, H, K, E, is_wrist=is_wrist, arm=arm if is_wrist else None)
            frames[name] = Hdf5Frames(self.path, ds.name, n, cs.flip)
        return cameras, frames

    def _locate(self, p: Problem, demo: str) -> Problem:
        """Point a schema problem at the file, demo and HDF5 key it came from."""
        parts = p.field.split(".")
        key = None
        if parts[0] == "actions":
            key = self.spec.actions.column.column
        elif parts[0] == "arms" and len(parts) > 2 and parts[1] in self.spec.arms:
            ref = getattr(self.spec.arms[parts[1]], parts[2], None)
            key = ref.column if isinstance(ref, ColumnRef) else None
        elif parts[0] in ("frames", "cameras") and len(parts) > 1 and parts[1] in self.cameras:
            key = self.cameras[parts[1]].key
        value = p.value + (f" (from {key!r})" if key else "")
        return Problem(f"{self.path.name}/{demo}", p.field, value, p.fix)

    def extras(self, index: int) -> dict[str, np.ndarray]:
        """rewards (T,), dones (T,) and MuJoCo states (T, S) of demo `index`, aligned with its Episode."""
        demo = self.demos[index]
        g = _open(self.path)[f"data/{demo}"]
        T = int(g[self.spec.actions.column.column].shape[0])
        out = {}
        for key in ("rewards", "dones", "states"):
            if isinstance(g.get(key), h5py.Dataset):
                if g[key].shape[0] != T:
                    raise self._err(
                        demo, key, f"has {g[key].shape[0]} rows for {T} actions", "re-export the demo"
                    )
                out[key] = np.asarray(g[key][()])[1:] if self._shift else np.asarray(g[key][()])
        return out

    def __iter__(self) -> Iterator[Episode]:
        self.skipped = []
        for i, demo in enumerate(self.demos):
            try:
                ep = self.episode(i)
            except (Hdf5FormatError, EpisodeError, OSError) as e:  # OSError: a corrupted dataset
                if not self.skip_invalid:
                    raise
                log.warning("skipping %s %s: %s", self.path, demo, e)
                self.skipped.append((demo, str(e)))
                continue
            yield ep
        if self.skipped:
            log.warning("%s: skipped %d of %d demos as invalid", self.path, len(self.skipped), len(self))

    def describe(self) -> dict[str, Any]:
        """Format, demo/frame counts, fps, cameras with calibration, obs keys/shapes, state/action layout."""
        f = _open(self.path)
        g = f[f"data/{self.demos[0]}"]
        col = self.spec.actions.column.column
        steps = sum(
            int(f[f"data/{d}"][col].shape[0]) - self._shift for d in self.demos if col in f[f"data/{d}"]
        )
        mjcf = self.mjcf_cameras(self.demos[0]) if self.cameras else {}
        try:
            views = self.episode(0).cameras
        except (Hdf5FormatError, EpisodeError) as e:
            log.warning("%s: describe could not read %s: %s", self.path, self.demos[0], e)
            views = {}
        cams = {}
        for name, cs in self.cameras.items():
            mc, cam = self._mjcf_camera(name, cs, mjcf), views.get(name)
            static = cam is not None and cam.T_world_cam is not None and not cam.per_step_extrinsics
            cams[name] = {
                "key": cs.key,
                "height": int(g[cs.key].shape[1]),
                "width": int(g[cs.key].shape[2]),
                "flip": cs.flip,
                "is_wrist": bool(cam.is_wrist) if cam else cs.is_wrist,
                "mjcf_camera": mc.name if mc else None,
                "calibration": "spec"
                if cs.K is not None or cs.T_world_cam is not None
                else "model_file"
                if mc
                else None,
                "K": None if cam is None or cam.K is None else np.asarray(cam.K).tolist(),
                "T_world_cam": np.asarray(cam.T_world_cam).tolist() if static else None,
            }
        kw = self.env_args.get("env_kwargs") or {}
        obs = g["obs"] if isinstance(g.get("obs"), h5py.Group) else {}
        return {
            "format": self.format,
            "path": str(self.path),
            "spec": self.spec.name,
            "env_name": self.env_name,
            "instruction": self.instruction_for(self.demos[0]),
            "num_demos": len(self.demos),
            "num_frames": int(steps),
            "fps": self.fps,
            "fps_source": self.fps_source,
            "obs_after_action": self._shift,
            "image_convention": _text(self.attrs.get("macros_image_convention", "")) or None,
            "env_cameras": {k: kw[k] for k in ("camera_names", "camera_heights", "camera_widths") if k in kw},
            "cameras": cams,
            "obs_keys": {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in obs.items()},
            "extras": [k for k in ("rewards", "dones", "states") if k in g],
            "filter_keys": sorted(f["mask"]) if "mask" in f else [],
            "state_layout": self.spec.to_dict()["arms"],
            "action_layout": {"column": str(self.spec.actions.column), **self.spec.actions.spec.to_dict()},
        }

    def close(self) -> None:
        """Close this process's handle on the file (lazy frames reopen it when indexed)."""
        close_file(self.path)

    def __enter__(self) -> Hdf5Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
