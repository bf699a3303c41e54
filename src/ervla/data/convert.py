"""Dataset -> training shards, atomically and honestly (`ervla.data.corpus.convert_dataset` calls this).

- Atomic: the shard folder is built under a temporary sibling `.<name>.convert-<pid>-<rand>.tmp` and
  swapped in whole (one `renameat2(RENAME_EXCHANGE)` on Linux, else two renames), so a crashed or refused
  conversion leaves the previous folder untouched and a reused folder never mixes old and new rows.
  Temporary folders of dead processes are removed by the next conversion into the same place.
- Honest: every episode is read and its frames fully decoded before any row is written; unreadable or
  undecodable episodes are skipped and counted (skip_invalid) or stop the conversion with their reason.
  Actions and states are screened for outliers (median/MAD, `ervla.data.outliers`): they stop the
  conversion unless accepted. `conversion.json` in the folder records the counts and the first reasons.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ervla.data.episode import Episode
from ervla.data.fingerprint import combined_fingerprint, episode_fingerprint
from ervla.data.outliers import DEFAULT_THRESHOLD, OutlierError, dataset_outliers
from ervla.data.shards import write_corpus
from ervla.io_utils import hold_directory_lock

logger = logging.getLogger(__name__)

REPORT_FILE = "conversion.json"
READ_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, OSError, IndexError, RuntimeError)
_TMP = re.compile(r"^\.(?P<name>.+)\.(?:convert|old)-(?P<pid>\d+)-[^.]*\.tmp$")


@dataclass
class ConversionReport:
    """What a conversion did; written to `<out>/conversion.json`."""

    out: str  # the shard folder
    episodes: int  # episodes in the source
    converted: int = 0  # episodes written
    skipped: dict[str, str] = field(default_factory=dict)  # episode position -> why it was left out
    outliers: list[dict[str, Any]] = field(default_factory=list)  # the first outliers found
    outliers_total: int = 0  # how many values were flagged
    outliers_accepted: bool = False  # they were written anyway (accept_outliers=True)

    @property
    def complete(self) -> bool:
        """Every episode of the source was converted."""
        return self.converted == self.episodes

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (with `complete`)."""
        return {**dataclasses.asdict(self), "complete": self.complete}


# ---- temporary folders ------------------------------------------------------------------------------
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(target: str | os.PathLike) -> list[Path]:
    """Delete `.<target name>.convert-<pid>-*.tmp` / `.old-*` siblings whose process is gone; return them."""
    target = Path(target)
    removed = []
    if not target.parent.is_dir():
        return removed
    for p in target.parent.iterdir():
        m = _TMP.match(p.name)
        if m and m.group("name") == target.name and p.is_dir() and not _alive(int(m.group("pid"))):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            logger.info("removed %s, left by an interrupted conversion (pid %s)", p, m.group("pid"))
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False when unsupported here."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, f"renameat2({a}, {b}) failed: {os.strerror(err)}")


@contextlib.contextmanager
def staged_directory(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary sibling of `target`; on success it replaces `target` in one swap."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    prefix = f".{target.name}.convert-{os.getpid()}-"
    tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=target.parent))
    lock = hold_directory_lock(tmp)  # marks it live for io_utils.remove_stale_directories too
    old = None
    try:
        yield tmp
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o777 & ~mask)  # mkdtemp folders are owner-only; shard folders are often shared
        if target.exists():
            if _exchange(tmp, target):
                old = tmp  # now holds the previous folder
            else:
                old = target.with_name(f".{target.name}.old-{os.getpid()}-x.tmp")
                os.replace(target, old)
                os.replace(tmp, target)
        else:
            os.replace(tmp, target)
    finally:
        if lock is not None:
            os.close(lock)
        for p in (tmp, old):
            if p is not None and p.exists() and p != target:
                shutil.rmtree(p, ignore_errors=True)


# ---- conversion -------------------------------------------------------------------------------------
def checked_episodes(
    src: Any, report: ConversionReport, skip_invalid: bool, arrays: list, fingerprints: list | None = None
) -> Iterator[Episode]:
    """Each readable episode with its frames decoded in full; failures are skipped (counted) or raised.

    `arrays` collects (episode id, actions, states) for the outlier screen; states use the continuous
    rot6d rotation (axis-angle jumps by 2 pi near half turns, which would look like outliers).
    `fingerprints` collects (episode id, `episode_fingerprint`) of the episodes converted (the source the
    corpus records).
    """
    for i in range(len(src)):
        try:
            ep = src.episode(i)
            fp = episode_fingerprint(ep) if fingerprints is not None else None  # before the frames decode
            frames = {v: np.ascontiguousarray(np.asarray(f[:], dtype=np.uint8)) for v, f in ep.frames.items()}
            for v, f in frames.items():
                if f.shape[0] != ep.length:
                    raise ValueError(f"frames.{v} decoded {f.shape[0]} frames for {ep.length} rows")
        except READ_ERRORS as e:
            msg = f"episode #{i}: {e}"
            if not skip_invalid:
                raise ValueError(f"{msg} (pass skip_invalid=True to skip and count such episodes)") from e
            report.skipped[str(i)] = str(e)[:500]
            logger.warning("skipping %s", msg[:300])
            continue
        for f in ep.frames.values():  # release decoders (open containers hold FFmpeg threads)
            if hasattr(f, "close"):
                f.close()
        ep = dataclasses.replace(ep, frames=frames)
        arrays.append((ep.episode_id, np.asarray(ep.actions), ep.state_vector("rot6d")))
        if fingerprints is not None:
            fingerprints.append((ep.episode_id, fp))
        report.converted += 1
        yield ep


def convert(
    path: str | Path,
    out: str,
    name: str,
    spec: Any = None,
    *,
    skip_invalid: bool = True,
    accept_outliers: bool = False,
    outlier_threshold: float = DEFAULT_THRESHOLD,
    **kwargs: Any,
) -> ConversionReport:
    """Convert `path` into shards at `out` (see the module docstring); returns the report."""
    from ervla.data.source import open_source

    src = open_source(path, spec)
    report = ConversionReport(out=str(out), episodes=len(src))
    arrays: list[tuple[str, np.ndarray, np.ndarray]] = []
    fingerprints: list[tuple[str, str]] = []  # (episode id, content fingerprint) of the converted episodes
    given = dict(kwargs.pop("source", None) or {})
    kwargs["source"] = lambda: {**given, "dataset_fingerprint": combined_fingerprint(fingerprints)}
    local = "://" not in str(out) or str(out).startswith("file://")
    target = Path(str(out).removeprefix("file://"))
    with staged_directory(target) if local else contextlib.nullcontext(None) as tmp:
        where = str(tmp) if tmp is not None else str(out)
        if tmp is None:  # remote store: no rename; drop the old metadata first so no reader mixes versions
            import fsspec

            fs, root = fsspec.core.url_to_fs(str(out))
            if fs.exists(root):
                fs.rm(root, recursive=True)
        try:
            episodes = checked_episodes(src, report, skip_invalid, arrays, fingerprints)
            write_corpus(episodes, where, name, final=str(out), **kwargs)  # the log names `out`
        except ValueError as e:
            if report.converted == 0:
                first = "; ".join(f"#{k}: {v[:200]}" for k, v in list(report.skipped.items())[:3])
                raise ValueError(
                    f"none of the {report.episodes} episode(s) of {path} could be converted"
                    + (f"; first reasons: {first}" if first else "")
                    + ". Run `ervla inspect --check-frames all` on the dataset to see every problem"
                ) from e
            raise
        found, total = dataset_outliers(arrays, threshold=outlier_threshold)
        report.outliers = [o.to_dict() for o in found[:20]]
        report.outliers_total, report.outliers_accepted = total, bool(accept_outliers and total)
        if total and not accept_outliers:
            raise OutlierError(found, total, f"converting {path}")
        text = json.dumps(report.to_dict(), indent=2)
        if tmp is not None:
            (tmp / REPORT_FILE).write_text(text + "\n")
        else:
            with fs.open(f"{root}/{REPORT_FILE}", "w") as f:
                f.write(text + "\n")
    if report.skipped:
        logger.warning(
            "converted %d of %d episodes of %s (%d skipped; reasons in %s/%s)",
            report.converted, report.episodes, path, len(report.skipped), out, REPORT_FILE,
        )  # fmt: skip
    return report
