"""Command-line entry points of the annotator: `ervla annotate DATASET ...` and `ervla annotate viz ...`.

`AnnotateArgs` / `AnnotateVizArgs` are the tyro-parsed arguments; `run_annotate` / `run_viz` do the work
and return a process exit code. Every annotator setting is reachable as `--config.<stage>.<field>`, or
from a saved run with `--config-file <out>/config.json` (what a run writes), or from a named preset.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tyro

from ervla.annotate.config import PRESETS, AnnotateConfig
from ervla.locks import output_lock

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AnnotateArgs:
    """Annotate a dataset with Embodied-CoT frame JSON (paper appendix B); resumable, local or Ray."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder (v3.0/v2.1) or HDF5 demo file
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    out: Path | None = None  # output folder; default <dataset>/annotations/ecot (HDF5: beside the file)
    overwrite: bool = False  # delete earlier annotations in `out` first (the planner cache is kept)
    executor: Literal["local", "ray"] = "local"  # local process pool, or Ray tasks
    address: str | None = None  # Ray cluster address ("auto", "ray://head:10001"); None = local Ray
    workers: int | None = None  # processes (local) or CPUs (local Ray); None = all cores; 1 = in-process
    episodes: tuple[int, ...] = ()  # positions to annotate; () = every episode
    preset: str = "default"  # starting config: one of ervla.annotate.config.PRESETS
    config_file: Path | None = None  # JSON/YAML config (e.g. a previous run's config.json); beats preset
    config: AnnotateConfig = field(default_factory=AnnotateConfig)  # per-field overrides (--config.x.y)
    progress: bool = True  # show a progress bar
    require_calibration: bool = False  # uncalibrated static cameras / views without gripper labels: error


@dataclass(frozen=True)
class AnnotateVizArgs:
    """Render annotated frames (boxes, gripper point, waypoints, text) as PNG contact sheets and MP4s."""

    dataset: tyro.conf.Positional[Path]  # the annotated dataset
    spec: str | None = None  # embodiment spec, as for `ervla annotate`
    annotations: Path | None = None  # annotation folder; default <dataset>/annotations/ecot
    out: Path | None = None  # where pictures go; default <annotations>/viz
    episodes: tuple[int, ...] = (0,)  # positions of the episodes to render
    views: tuple[str, ...] = ()  # cameras to show; () = all
    png: bool = True  # write episode_XXXXXX.png, a contact sheet of evenly spaced frames
    mp4: bool = True  # write episode_XXXXXX.mp4, every frame
    sheet_frames: int = 12  # frames on the contact sheet
    scale: int = 3  # upscaling before drawing (128 px frames are small)


# ========================================================================================== config =====
def _build(tp: Any, value: Any, where: str) -> Any:
    """Value from JSON for type `tp` (nested dataclasses, tuples, optionals)."""
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a mapping for {tp.__name__}, got {value!r}")
        hints = typing.get_type_hints(tp)
        names = {f.name for f in dataclasses.fields(tp)}
        extra = set(value) - names
        if extra:
            raise ValueError(f"{where} has unknown keys {sorted(extra)}; allowed: {sorted(names)}")
        return tp(**{k: _build(hints[k], v, f"{where}.{k}") for k, v in value.items()})
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else _build(args[0], value, where)
    if origin is tuple:
        return tuple(value)
    return value


def config_from_dict(d: dict[str, Any]) -> AnnotateConfig:
    """Inverse of AnnotateConfig.to_dict; accepts a run's config.json (the `annotate` key) too."""
    return _build(AnnotateConfig, d.get("annotate", d), "config")


def load_config(path: str | Path) -> AnnotateConfig:
    """AnnotateConfig from a JSON or YAML file."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"annotate config file {p} does not exist")
    if p.suffix in (".yaml", ".yml"):
        from ervla.untrusted import load_yaml

        d = load_yaml(p.read_text(), str(p))  # alias bombs refused, malformed YAML one line
    else:
        d = json.loads(p.read_text())
    return config_from_dict(d)


def resolve_config(args: AnnotateArgs) -> AnnotateConfig:
    """config_file, else the preset, with any --config.* fields that differ from the defaults on top."""
    if args.preset not in PRESETS:
        raise ValueError(f"preset {args.preset!r} is unknown; use one of {sorted(PRESETS)}")
    base = load_config(args.config_file) if args.config_file else PRESETS[args.preset]
    return _overlay(base, args.config, AnnotateConfig())


def _overlay(base: Any, over: Any, default: Any) -> Any:
    """Fields of `over` that differ from `default` replace those of `base`, recursively."""
    changes = {}
    for f in dataclasses.fields(base):
        b, o, d = getattr(base, f.name), getattr(over, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(b) and dataclasses.is_dataclass(o):
            changes[f.name] = _overlay(b, o, d)
        elif o != d:
            changes[f.name] = o
    return dataclasses.replace(base, **changes)


# ========================================================================================= commands =====
def run_annotate(args: AnnotateArgs) -> int:
    """`ervla annotate DATASET`: 0 when every selected episode is annotated (or filtered) and some frames
    were; 1 when episodes failed, the run is incomplete, no frame was annotated, or (with
    --require-calibration) a static view got no gripper labels."""
    from ervla.annotate.runner import annotate_dataset
    from ervla.annotate.schema import default_out

    out = args.out if args.out is not None else default_out(args.dataset)
    # one writer per output folder: taken before --overwrite removes it, held until the index is written
    with output_lock(out, "ervla annotate", flag="--out"):
        s = annotate_dataset(
            args.dataset,
            resolve_config(args),
            spec=args.spec,
            out=out,
            overwrite=args.overwrite,
            executor=args.executor,
            workers=args.workers,
            address=args.address,
            episodes=list(args.episodes) or None,
            progress=args.progress,
            require_calibration=args.require_calibration,
        )
    if args.require_calibration and s.views_without_gripper_labels:
        logger.error(
            "--require-calibration: views without gripper labels: %s", s.views_without_gripper_labels
        )
        return 1
    return 0 if s.ok else 1


def run_viz(args: AnnotateVizArgs) -> int:
    """`ervla annotate viz`: PNG contact sheet and MP4 per episode; returns 0."""
    from ervla.annotate.viz import write_episode_pictures

    written = write_episode_pictures(
        args.dataset,
        args.episodes,
        spec=args.spec,
        annotations=args.annotations,
        out=args.out,
        views=args.views,
        png=args.png,
        mp4=args.mp4,
        sheet_frames=args.sheet_frames,
        scale=args.scale,
    )
    for p in written:
        logger.info("wrote %s", p)
    return 0
