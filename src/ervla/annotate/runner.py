"""`annotate_dataset`: annotate every episode of a dataset, resumably, locally or on Ray, with a report.

Output folder (default `<dataset>/annotations/ecot`, see `ervla.annotate.schema`): run.json (config
fingerprint), config.json (the resolved config, axis words and dataset), manifest.jsonl (one line per
finished episode, with the content fingerprint of the episode it was made from: a resumed run re-annotates
the episodes whose content changed, `ervla.annotate.provenance`), episodes/*.json, frames.parquet (written
once every selected episode is done),
report.json (counts over the whole folder) and frame.schema.json. The planner cache lives beside it in
`<dataset>/annotations/.cache/planner`, so it survives --overwrite.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ervla.annotate.config import AnnotateConfig, AxisWords
from ervla.annotate.executors import make_executor, ray_gpus_per_task
from ervla.annotate.pipeline import (
    RETRY_STATUSES,
    Task,
    append_manifest,
    episode_indices,
    manifest_entry,
    prepare_out,
    run_task,
    source_for,
)
from ervla.annotate.provenance import changed_episodes
from ervla.annotate.quality import by_family, describe, total
from ervla.annotate.schema import default_out, episode_path, write_index
from ervla.io_utils import atomic_write_bytes, atomic_write_json
from ervla.progress import progress_bar

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSummary:
    """End-of-run figures (also written to report.json, over the whole output folder)."""

    out: Path  # output folder
    episodes: int  # episodes selected
    annotated: int  # episodes annotated by this run
    resumed: int  # episodes found finished by an earlier run and skipped (their source unchanged)
    filtered: int  # selected episodes removed by quality family 1 (all runs)
    frames: int  # annotated frames of the selected episodes (all runs)
    planner_calls: int  # planner requests made by this run
    planner_cache_hits: int  # plans answered from the cache by this run
    planner_fallbacks: int  # episodes whose VLM failed (rule plan used), this run
    quality: dict[str, dict[str, int]] = field(default_factory=dict)  # filter family -> counter -> n
    seconds: float = 0.0  # wall time of this run
    complete: bool = True  # every selected episode is done or filtered (frames.parquet written)
    failed: dict[int, str] = field(default_factory=dict)  # episode_index -> why it is invalid/failed
    views_without_gripper_labels: dict[str, str] = field(default_factory=dict)  # static view -> why

    @property
    def ok(self) -> bool:
        """The run did what was asked: everything finished, nothing failed, and some frames annotated."""
        return self.complete and not self.failed and self.frames > 0

    @property
    def calls_per_episode(self) -> float:
        """Planner requests per episode annotated by this run."""
        return self.planner_calls / self.annotated if self.annotated else 0.0


def resolve_axis_words(cfg: AnnotateConfig, src: Any) -> AxisWords:
    """Config words, else the spec's extra.base_frame_axes, else the default (+x forward, +y left, +z up)."""
    if cfg.movement.axis_words:
        return AxisWords.of(cfg.movement.axis_words)
    spec = getattr(src, "spec", None)
    axes = (getattr(spec, "extra", None) or {}).get("base_frame_axes")
    if axes:
        return AxisWords.from_mapping(
            dict(axes), where=f"spec {getattr(spec, 'name', '?')} extra.base_frame_axes"
        )
    return AxisWords()


def annotate_dataset(
    dataset: str | Path,
    cfg: AnnotateConfig | None = None,
    *,
    spec: Any = None,
    out: str | Path | None = None,
    overwrite: bool = False,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    episodes: Sequence[int] | None = None,
    cache_dir: str | Path | None = None,
    write_frames_index: bool = True,
    progress: bool = True,
    require_calibration: bool = False,
) -> RunSummary:
    """Annotate `dataset` (LeRobot folder or HDF5 file) into `out`; resumes an interrupted run.

    episodes: positions to annotate (default all); workers: processes (local) or CPUs (local Ray).
    require_calibration: every static camera must be calibrated and get gripper labels, else ValueError.
    One episode's failure (unreadable, planner endpoint down, undecodable video) never stops the run: it
    is recorded as "invalid"/"failed" with its reason, `RunSummary.ok` is False, and a rerun retries it.
    """
    t0 = time.perf_counter()
    cfg = cfg or AnnotateConfig()
    gpus = ray_gpus_per_task(cfg) if executor == "ray" else 0.0  # a bad device fails before any work
    dataset = str(Path(dataset))
    src = source_for(dataset, spec, fresh=True)  # the driver re-reads the dataset's metadata every run
    n = len(src)
    check_calibration(src, require_calibration)
    positions = list(range(n)) if episodes is None else [int(i) for i in episodes]
    bad = [i for i in positions if not 0 <= i < n]
    if bad:
        raise ValueError(f"episodes {bad[:5]} are out of range; {dataset} has {n} episodes (0..{n - 1})")
    indices = episode_indices(src)
    out = Path(out) if out is not None else default_out(dataset)
    cache = str(cache_dir) if cache_dir is not None else str(out.parent / ".cache" / "planner")
    words = resolve_axis_words(cfg, src)
    meta = {
        "dataset": dataset,
        "num_episodes": n,
        "axis_words": dict(zip(("+x", "-x", "+y", "-y", "+z", "-z"), words.as_tuple(), strict=True)),
    }
    done = prepare_out(out, cfg, meta, overwrite)
    changed, unrecorded = changed_episodes(src, done, positions, indices)
    if changed:
        logger.warning(
            "%s: %d episode(s) changed since they were annotated (content fingerprint differs: episode_index "
            "%s); re-annotating exactly those",
            out, len(changed), ", ".join(map(str, changed[:10])) + (" ..." if len(changed) > 10 else ""),
        )  # fmt: skip
        for i in changed:
            del done[i]
    if unrecorded:
        logger.warning(
            "%s: %d finished episode(s) were annotated by an older ervla and record no source fingerprint, "
            "so a change of the dataset since cannot be seen; they are kept (--overwrite redoes them)",
            out, len(unrecorded),
        )  # fmt: skip
    todo = [p for p in positions if indices[p] not in done]
    resumed = len(positions) - len(todo)
    if resumed:
        logger.info("resuming %s: %d of %d episodes already annotated", out, resumed, len(positions))
    tasks = (Task(dataset, spec, p, indices[p], cfg, words, cache) for p in todo)
    ex = make_executor(executor, workers, address, gpus) if todo else None
    calls = hits = fallbacks = annotated = failed_now = 0
    manifest = out / "manifest.jsonl"
    try:
        with progress_bar(total=len(todo), desc="annotate", unit="ep", enabled=progress) as bar:
            for res in ex.map_unordered(run_task, tasks) if ex else ():
                if res.document is not None:
                    atomic_write_bytes(episode_path(out, res.episode_index), res.document)
                entry = manifest_entry(res)
                append_manifest(manifest, entry)  # after the file: a crash in between just redoes it
                done[res.episode_index] = entry
                if res.status in RETRY_STATUSES:
                    failed_now += 1
                else:
                    annotated += 1
                calls += res.planner_calls
                hits += int(res.planner_cached)
                fallbacks += int(res.planner_fallback)
                bar.update(1)
                bar.set_postfix(calls=calls, filtered=sum(e["status"] == "filtered" for e in done.values()))
    finally:
        if ex is not None:
            ex.close()
    selected = {indices[p] for p in positions}
    failed = {
        e["episode_index"]: "; ".join(e["reasons"])[:500]
        for e in done.values()
        if e["status"] in RETRY_STATUSES and e["episode_index"] in selected
    }
    for i in failed:
        del done[i]  # failed entries stay in the manifest (history) but are not finished episodes
    sel = [done[indices[p]] for p in positions if indices[p] in done]
    complete = len(sel) == len(positions)
    no_labels = views_without_labels(sel)
    counts = total(e["counts"] for e in sel)
    finished = [e["episode_index"] for e in done.values() if e["status"] == "done"]
    if complete and write_frames_index:
        write_index(out, finished)
    summary = RunSummary(
        out=out,
        episodes=len(positions),
        annotated=annotated,
        resumed=resumed,
        filtered=sum(e["status"] == "filtered" for e in sel),
        frames=sum(e["frames"] for e in sel),
        planner_calls=calls,
        planner_cache_hits=hits,
        planner_fallbacks=fallbacks,
        quality=by_family(counts),
        seconds=time.perf_counter() - t0,
        complete=complete,
        failed=failed,
        views_without_gripper_labels=no_labels,
    )
    report = {
        "episodes": summary.episodes,
        "episodes_annotated": len(finished),
        "episodes_filtered": summary.filtered,
        "episodes_failed": {str(k): v for k, v in failed.items()},
        "complete": complete,
        "ok": summary.ok,
        "frames": summary.frames,
        "views_without_gripper_labels": no_labels,
        "plan_sources": dict(Counter(e.get("plan_source") or "none" for e in sel if e["status"] == "done")),
        "filtered_reasons": {str(e["episode_index"]): e["reasons"] for e in sel if e["status"] == "filtered"},
        "quality": summary.quality,
        "planner_calls_total": sum(e["planner_calls"] for e in sel),
        "planner_calls_per_episode": round(sum(e["planner_calls"] for e in sel) / max(1, len(finished)), 4),
        "planner_cache_hits_total": sum(bool(e["planner_cached"]) for e in sel),
        "planner_fallbacks_total": sum(bool(e["planner_fallback"]) for e in sel),
        "last_run": {
            "annotated": annotated,
            "failed": failed_now,
            "resumed": resumed,
            "planner_calls": calls,
            "seconds": round(summary.seconds, 3),
        },
    }
    atomic_write_json(out / "report.json", report)
    log_summary(summary)
    return summary


def check_calibration(src: Any, require: bool) -> None:
    """Warn loudly (or, with `require`, raise) when a static camera of the dataset is uncalibrated."""
    for i in range(min(len(src), 3)):  # the first readable episode says which cameras the spec gives
        try:
            ep = src.episode(i)
            break
        except (ValueError, KeyError, OSError):
            continue
    else:
        return
    bad = [v for v, c in ep.cameras.items() if not c.is_wrist and not c.calibrated]
    if not bad:
        return
    spec = getattr(getattr(src, "spec", None), "name", None)
    msg = (
        f"static camera(s) {bad} of {getattr(src, 'path', '?')} have no calibration (spec {spec!r}): "
        "their frames get no gripper_pose / waypoint_px labels. Add cameras.<view>.K and T_world_cam "
        "(or per-episode calibration) to the embodiment spec"
    )
    if require:
        raise ValueError(msg + ", or drop --require-calibration")
    logger.warning("%s; --require-calibration makes this an error", msg)


def views_without_labels(entries: Sequence[dict[str, Any]]) -> dict[str, str]:
    """Static views that got no gripper label in any finished episode -> the most common reason."""
    total: Counter = Counter()
    why: dict[str, Counter] = {}
    for e in entries:
        if e["status"] != "done":
            continue
        total.update({v: int(n) for v, n in (e.get("gripper_labels") or {}).items()})
        for v, r in (e.get("gripper_missing") or {}).items():
            why.setdefault(v, Counter())[r] += 1
    return {v: why.get(v, Counter({"unknown": 1})).most_common(1)[0][0] for v, n in total.items() if n == 0}


def log_summary(s: RunSummary) -> None:
    """The end-of-run summary, one log record per line of figures."""
    logger.info(
        "annotated %d episode(s) (%d resumed, %d filtered of %d selected), %d frames -> %s",
        s.annotated, s.resumed, s.filtered, s.episodes, s.frames, s.out,
    )  # fmt: skip
    logger.info(
        "planner: %d call(s) (%.2f per annotated episode), %d cache hit(s), %d fallback(s); %.1f s",
        s.planner_calls, s.calls_per_episode, s.planner_cache_hits, s.planner_fallbacks, s.seconds,
    )  # fmt: skip
    for fam, c in s.quality.items():
        if any(c.values()):
            logger.info("quality checks (%s): %s", fam, describe(c))
    for v, why in s.views_without_gripper_labels.items():
        logger.warning("view %r got NO gripper labels in this run: %s", v, why)
    if s.failed:
        first = "; ".join(f"episode {k}: {v[:200]}" for k, v in list(s.failed.items())[:3])
        logger.error(
            "%d episode(s) failed (%s); fix the cause and run the same command again: only they are redone",
            len(s.failed), first,
        )  # fmt: skip
    if not s.complete:
        logger.warning("the run is incomplete; run the same command again to resume")
    elif s.frames == 0:
        logger.error("no frame was annotated (every selected episode was filtered); see report.json")
