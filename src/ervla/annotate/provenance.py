"""Annotations tied to the episodes they were built from (`ervla.data.fingerprint.episode_fingerprint`).

Every finished episode records the content fingerprint of the episode it was annotated from: in its
manifest line and its episode file (`source_fingerprint`) and in frames.parquet (a column). Two readers
check it:

- `changed_episodes`: a resumed `ervla annotate` recomputes the fingerprint of every episode it would skip
  and re-annotates exactly those whose content changed (nothing is lost: unchanged episodes stay, the
  planner cache answers an unchanged plan again);
- `check_annotations_match`: `ervla corpus build` refuses to join annotations to frames they were not made
  from (a dataset edited or regenerated after annotation, an annotation folder copied onto another dataset),
  naming the episodes and the fix (re-run `ervla annotate`, which redoes exactly them).

Annotations written before fingerprints existed carry none: they are kept and joined with a warning (they
cannot be checked); `ervla annotate DATASET --overwrite` redoes them with fingerprints.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ervla.data.fingerprint import combined_fingerprint, episode_fingerprint, file_digest

logger = logging.getLogger(__name__)

FIXED_STATUSES = ("done", "filtered")  # manifest statuses a resumed run skips (and so must check)


def annotations_digest(out: str | Path) -> str:
    """One digest of an annotation folder's content as a corpus build reads it (frames.parquet when present,
    else the episode files), recorded in corpus.json."""
    from ervla.annotate.schema import INDEX_FILE

    idx = Path(out) / INDEX_FILE
    if idx.exists():
        return file_digest(idx)
    return combined_fingerprint(
        (p.name, file_digest(p)) for p in sorted((Path(out) / "episodes").glob("*.json"))
    )


def current_fingerprint(src: Any, position: int) -> str | None:
    """The fingerprint of the source's episode at `position` now; None when it no longer reads."""
    try:
        return episode_fingerprint(src.episode(position))
    except (ValueError, KeyError, OSError, IndexError) as e:
        logger.info("episode #%d no longer reads (%s); it is redone", position, str(e)[:200])
        return None


def changed_episodes(
    src: Any, done: dict[int, dict[str, Any]], positions: Sequence[int], indices: Sequence[int]
) -> tuple[list[int], list[int]]:
    """(episode_index of the selected finished episodes whose source changed since they were annotated,
    those whose entry records no fingerprint: annotated by an older ervla, kept unchecked)."""
    changed, unrecorded = [], []
    for p in positions:
        entry = done.get(indices[p])
        if entry is None or entry.get("status") not in FIXED_STATUSES:
            continue
        recorded = entry.get("source_fingerprint")
        if recorded is None:
            unrecorded.append(indices[p])
        elif current_fingerprint(src, p) != recorded:
            changed.append(indices[p])
    return changed, unrecorded


def check_annotations_match(
    src: Any, recorded: dict[str, str | None], annotations: str | Path, dataset: str | Path
) -> int:
    """Raise ValueError naming the episodes whose annotation was made from other content than the
    dataset's episode of the same id now holds; returns how many annotated episodes were checked.

    recorded: episode_id -> the fingerprint its annotation recorded (None: made before fingerprints)."""
    mismatched, unrecorded, checked, seen = [], [], 0, set()
    for p in range(len(src)):
        try:
            ep = src.episode(p)
        except (ValueError, KeyError, OSError, IndexError):
            continue  # the conversion skips (or refuses) it with its own reason
        seen.add(ep.episode_id)
        if ep.episode_id not in recorded:
            continue
        if recorded[ep.episode_id] is None:
            unrecorded.append(ep.episode_id)
        elif episode_fingerprint(ep) != recorded[ep.episode_id]:
            mismatched.append(ep.episode_id)
        checked += 1
    if mismatched:
        shown = ", ".join(mismatched[:10]) + (
            f" (and {len(mismatched) - 10} more)" if len(mismatched) > 10 else ""
        )
        raise ValueError(
            f"--annotations {annotations}: the annotations of {len(mismatched)} of {checked} episode(s) were "
            f"made from other frames/actions than {dataset} holds now (episode_id {shown}): the dataset "
            f"changed after annotation, or the annotations belong to another dataset. Run `ervla annotate "
            f"{dataset}` again (it redoes exactly the changed episodes), or pass --no-annotations"
        )
    if unrecorded:
        logger.warning(
            "%s: %d annotated episode(s) carry no source fingerprint (annotated by an older ervla), so "
            "whether the dataset changed since cannot be checked; `ervla annotate %s --overwrite` redoes "
            "them with fingerprints",
            annotations, len(unrecorded), dataset,
        )  # fmt: skip
    missing = [e for e in recorded if e not in seen]
    if missing:
        logger.warning(
            "%s: %d annotated episode(s) are not in %s (e.g. episode_id %s); they are not joined",
            annotations, len(missing), dataset, missing[0],
        )  # fmt: skip
    return checked
