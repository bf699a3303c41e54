"""`ervla inspect` and `ervla stats`: human-readable (rich) and machine-readable (JSON) dataset reports."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro
from rich.console import Console
from rich.table import Table

from ervla.data.episode import Episode, find_problems
from ervla.data.outliers import DEFAULT_THRESHOLD, dataset_outliers
from ervla.data.source import EpisodeSource, open_source

log = logging.getLogger(__name__)
DECODE_CHUNK = 64  # frames decoded per call by --check-frames all (bounded memory on long episodes)
# what inspect catches per episode: unreadable files and videos become problems, never tracebacks
READ_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, OSError, IndexError, RuntimeError)


@dataclass(frozen=True)
class InspectArgs:
    """Print a dataset's episodes, cameras, calibration, state/action layout, fps and validation problems."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder (v3.0 or v2.1) or HDF5 demo file
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    episodes: int = 10  # how many episodes to list (all are validated)
    require_calibration: bool = False  # report static cameras without K / T_world_cam as problems
    check_frames: Literal["none", "last", "all"] = "last"  # decode nothing, each video's last frame, or
    # every frame (finds bit flips anywhere; costs one full decode of the dataset)
    outlier_threshold: float = DEFAULT_THRESHOLD  # robust z (median/MAD) above which a value is an outlier
    accept_outliers: bool = False  # report outliers without failing (they are real, e.g. a fast move)
    json: bool = False  # print a JSON report instead of tables (for scripts); also on errors


@dataclass(frozen=True)
class StatsArgs:
    """Compute normalization statistics (mean/std/min/max/quantiles) in one streaming pass and save them."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder, HDF5 demo file, or a Hub dataset id
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    # where to write the JSON; default: <dataset>/meta/ervla_norm_stats.json or <file>.stats.json
    out: Path | None = None
    skip_invalid: bool = False  # skip (and count) invalid episodes instead of stopping at the first one


@dataclass
class EpisodeReport:
    """What `inspect` learned about one episode."""

    index: int  # position in the dataset
    episode_id: str  # the episode's id ("?" when it could not be read)
    length: int  # steps T (0 when unreadable)
    instruction: str  # task text
    problems: list[str] = field(default_factory=list)  # validation findings, each naming field and fix


def decode_problems(ep: Episode, mode: str | bool = "all") -> list[str]:
    """Decode each camera's frames ("last": only the last one; "all": every frame, in chunks).

    Returns one finding per camera that fails (the first failing frame range and the decoder's error).
    """
    if mode in ("none", False):
        return []
    out = []
    for cam, frames in ep.frames.items():
        T = len(frames)
        if mode in ("last", True):
            ranges = [(T - 1, T)]
        else:
            ranges = [(a, min(T, a + DECODE_CHUNK)) for a in range(0, T, DECODE_CHUNK)]
        for a, b in ranges:
            try:
                got = np.asarray(frames[a:b])
                want = (b - a, *tuple(frames.shape[1:]))
                if got.shape != want:
                    out.append(
                        f"frames.{cam}: frames {a}..{b - 1} decode to shape {got.shape}, expected {want}; "
                        "re-encode the video or drop the episode"
                    )
                    break
            except READ_ERRORS as e:
                out.append(
                    f"frames.{cam}: decoding frames {a}..{b - 1} failed: {e}; re-encode the video "
                    "or drop the episode"
                )
                break
    return out


def check_episode(
    src: EpisodeSource, index: int, *, require_calibration: bool, check_frames: str | bool
) -> tuple[Episode | None, EpisodeReport]:
    """Read episode `index`; collect schema problems; decode its frames per `check_frames`."""
    try:
        ep = src.episode(index)
    except READ_ERRORS as e:
        return None, EpisodeReport(index, "?", 0, "", [f"unreadable: {e}"])
    rep = EpisodeReport(index, ep.episode_id, ep.length, ep.instruction)
    rep.problems += [str(p) for p in find_problems(ep, require_calibration=require_calibration)]
    if not rep.problems:
        rep.problems += decode_problems(ep, check_frames)
    return ep, rep


def _camera_rows(ep: Episode) -> list[list[str]]:
    rows = []
    for cam in ep.cameras.values():
        if cam.K is not None:
            K = np.asarray(cam.K)
            intr = f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}"
        else:
            intr = "-"
        if cam.T_world_cam is None:
            extr = "-"
        elif cam.per_step_extrinsics:
            extr = f"per step ({len(cam.T_world_cam)})"
        else:
            x, y, z = np.asarray(cam.T_world_cam)[:3, 3]
            extr = f"static, at ({x:.3f}, {y:.3f}, {z:.3f}) m"
        kind = f"wrist ({cam.arm})" if cam.is_wrist else "static"
        rows.append([cam.name, f"{cam.width}x{cam.height}", kind, intr, extr])
    return rows


def _calibration_key(ep: Episode) -> tuple:
    # per-step extrinsics are listed as "per step (T)": the count is the episode's length, not a calibration
    return tuple((*r[:4], r[4].split(" (")[0] if r[4].startswith("per step") else r[4])
                 for r in _camera_rows(ep))  # fmt: skip


def _spans(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> "0-2, 5, 7-8"."""
    out, start = [], indices[0]
    for a, b in zip(indices, [*indices[1:], None], strict=True):
        if b != a + 1:
            out.append(str(a) if a == start else f"{start}-{a}")
            start = b
    return ", ".join(out)


def layout(ep: Episode) -> dict[str, Any]:
    """State and action layout of an episode (names of every dimension, the action convention)."""
    spec = ep.action_spec
    return {
        "state": ep.state_names(),
        "action": {
            **spec.to_dict(),
            "dim": spec.dim,
            "names": [f"{f.arm}.{f.part}[{i}]" for f in spec.fields for i in range(f.width)],
        },
        "arms": {
            n: {"tcp_offset": list(a.tcp_offset), "joints": a.joint_pos is not None}
            for n, a in ep.arms.items()
        },
    }


def inspect_dataset(args: InspectArgs, console: Console | None = None) -> int:
    """Print the report; exit code 0 when every episode is valid (and no unaccepted outliers), 1 when not,
    2 when the dataset cannot be opened at all (with --json, the error is printed as JSON too)."""
    console = console or Console()
    try:
        src = open_source(args.dataset, args.spec)
        desc = src.describe()
    except (*READ_ERRORS, FileNotFoundError) as e:
        if not args.json:
            raise
        console.print_json(json.dumps({"dataset": str(args.dataset), "error": str(e), "exit_code": 2}))
        return 2
    reports: list[EpisodeReport] = []
    first: Episode | None = None
    arrays: list[tuple[str, np.ndarray, np.ndarray]] = []
    # distinct camera calibrations -> (the rows of the first episode that has it, the episodes that do)
    calibrations: dict[tuple, tuple[list[list[str]], list[int]]] = {}
    for i in range(len(src)):
        ep, rep = check_episode(
            src, i, require_calibration=args.require_calibration, check_frames=args.check_frames
        )
        first = first or ep
        reports.append(rep)
        if ep is not None:
            calibrations.setdefault(_calibration_key(ep), (_camera_rows(ep), []))[1].append(i)
        if ep is not None and not rep.problems:
            arrays.append((ep.episode_id, np.asarray(ep.actions), ep.state_vector("rot6d")))
    outliers, n_outliers = dataset_outliers(  # rot6d: continuous (axis-angle jumps near half turns)
        arrays, first.state_names("rot6d") if first else None, threshold=args.outlier_threshold
    )
    if outliers and not args.accept_outliers:
        by_id = {r.episode_id: r for r in reports}
        for o in outliers:
            by_id[o.episode].problems.append(f"outlier: {o}")
    bad = [r for r in reports if r.problems]
    code = 1 if bad or not reports else 0
    if args.json:
        out = {
            "dataset": str(args.dataset),
            "describe": desc,
            "layout": layout(first) if first else None,
            "cameras": _camera_rows(first) if first else [],
            "calibrations": [{"episodes": eps, "cameras": rows} for rows, eps in calibrations.values()],
            "episodes": [r.__dict__ for r in reports],
            "invalid_episodes": len(bad),
            "outliers": [o.to_dict() for o in outliers],
            "outliers_total": n_outliers,
            "outliers_accepted": bool(args.accept_outliers),
            "check_frames": args.check_frames,
            "exit_code": code,
        }
        console.print_json(json.dumps(out, default=str))
        return code

    head = Table(title=f"dataset {args.dataset}", show_header=False)
    for k in ("format", "version", "robot_type", "fps", "num_episodes", "num_frames"):
        if k in desc:
            head.add_row(k, str(desc[k]))
    head.add_row("episodes read", f"{len(reports)} ({len(bad)} with problems)")
    console.print(head)
    for n, (rows, eps_of) in enumerate(calibrations.values()):
        title = "cameras (OpenCV convention, T_world_cam camera-to-world)"
        if len(calibrations) > 1:  # sessions recorded with cameras moved or re-calibrated in between
            title = f"cameras of episodes {_spans(eps_of)} (calibration {n + 1} of {len(calibrations)}; "
            title += "OpenCV convention, T_world_cam camera-to-world)"
        cams = Table(title=title)
        for col in ("name", "size", "kind", "intrinsics", "extrinsics"):
            cams.add_column(col)
        for row in rows:
            cams.add_row(*row)
        console.print(cams)
    if first is not None:
        lay = layout(first)
        st = Table(title="state / action layout")
        st.add_column("vector")
        st.add_column("dims")
        st.add_column("meaning")
        st.add_row("state", str(len(lay["state"])), ", ".join(lay["state"]))
        a = lay["action"]
        conv = f"{a['kind']} in {a['frame']} frame, rotation {a['rotation']}, "
        conv += f"{a['position_scale']} m/unit, {a['rotation_scale']} rad/unit"
        st.add_row("action", str(a["dim"]), conv + "; " + ", ".join(a["names"]))
        console.print(st)
    eps = Table(title=f"episodes (first {min(args.episodes, len(reports))} of {len(reports)})")
    for col in ("#", "id", "steps", "instruction", "problems"):
        eps.add_column(col)
    for r in reports[: args.episodes]:
        eps.add_row(str(r.index), r.episode_id, str(r.length), r.instruction[:60], str(len(r.problems)))
    console.print(eps)
    for r in bad:
        for p in r.problems:
            console.print(f"[red]problem[/red] episode #{r.index}: {p}", highlight=False, soft_wrap=True)
    if outliers and args.accept_outliers:
        console.print(f"[yellow]{n_outliers} outlier value(s) accepted[/yellow] (--accept-outliers)")
        for o in outliers[:10]:
            console.print(f"  {o}", highlight=False, soft_wrap=True)
    if not reports:
        console.print("[red]the dataset has no episodes[/red]")
    elif not bad:
        frames = {"none": "frames not decoded", "last": "last frames decoded", "all": "every frame decoded"}
        console.print(f"[green]all {len(reports)} episodes valid[/green] ({frames[str(args.check_frames)]})")
    else:
        console.print(f"[red]{len(bad)} of {len(reports)} episodes have problems[/red]")
    return code


def default_stats_path(dataset: Path) -> Path:
    """Where `ervla stats` writes by default: inside a LeRobot folder's meta/, or next to an HDF5 file."""
    dataset = Path(dataset)
    if dataset.is_dir():
        return dataset / "meta" / "ervla_norm_stats.json"
    return dataset.with_name(dataset.name + ".stats.json")


def stats_dataset(args: StatsArgs, console: Console | None = None) -> int:
    """Compute and save normalization statistics; print a per-dimension table."""
    from ervla.data.stats import compute_stats

    console = console or Console()
    src = open_source(args.dataset, args.spec)
    episodes = _valid_episodes(src, skip_invalid=args.skip_invalid)
    stats = compute_stats(episodes, progress=True)
    out = args.out or default_stats_path(args.dataset)
    stats.save(out)
    for key, fs in stats.features.items():
        t = Table(title=f"{key} ({fs.count} rows)")
        for col in ("dim", "mean", "std", "min", "q01", "q99", "max"):
            t.add_column(col, justify="right")
        names = fs.names or [str(i) for i in range(len(fs.mean))]
        for i, n in enumerate(names):
            t.add_row(
                n,
                *(
                    f"{float(np.asarray(getattr(fs, s))[i]):.4g}"
                    for s in ("mean", "std", "min", "q01", "q99", "max")
                ),
            )
        console.print(t)
    console.print(f"stats written to {out}")
    return 0


def _valid_episodes(src: EpisodeSource, *, skip_invalid: bool):
    """Yield valid episodes; invalid ones raise, or are skipped with a logged count when asked."""
    skipped = 0
    for i in range(len(src)):
        try:
            ep = src.episode(i)
            problems = find_problems(ep)
            if problems:
                raise ValueError("; ".join(str(p) for p in problems))
        except (ValueError, KeyError, OSError) as e:
            if not skip_invalid:
                raise ValueError(f"episode #{i}: {e} (pass --skip-invalid to skip such episodes)") from e
            skipped += 1
            log.warning("skipping episode #%d: %s", i, e)
            continue
        yield ep
    if skipped:
        log.warning("skipped %d of %d episodes as invalid", skipped, len(src))
