"""Robust outlier detection on a dataset's actions and states: one corrupted value must not train silently.

A value is an outlier when its robust z-score |x - median| / scale exceeds `threshold`, with median and
scale per column over every row of the dataset. The scale is the larger of 1.4826 * MAD (the median
absolute deviation; equals the standard deviation on Gaussian data) and the central 99% range divided by
2 * 2.576 (the same on Gaussian data): MAD alone is 0 on the columns real robots produce all the time
(deltas that are exactly 0 while the arm waits, binary gripper commands), which would flag every move.
The quantiles are taken on the inner side (numpy "lower"/"higher"), so on small datasets the single most
extreme value never widens its own yardstick. Columns where both are 0 fall back to 1.2533 * the mean
absolute deviation; columns with no spread at all are skipped. A 1e6 among ~0.05-sized deltas scores
~1e8; legitimate heavy tails score tens at most, hence the default threshold of 50.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_THRESHOLD = 50.0  # robust z above which a value is reported (see the module docstring)


@dataclass(frozen=True)
class Outlier:
    """One suspicious value; `str()` names the episode, row, column, value and the fix."""

    feature: str  # "action" or "state"
    episode: str  # episode id
    row: int  # step (frame_index) within the episode
    column: int  # column of the feature vector
    name: str  # column name, e.g. "main.pos.x" or "action[3]"
    value: float  # the value found
    median: float  # the column's median over the dataset
    z: float  # robust z-score

    def __str__(self) -> str:
        return (
            f"{self.feature} {self.name} (column {self.column}) of episode {self.episode!r} at row "
            f"{self.row} is {self.value:.6g}, {self.z:.3g} robust standard deviations from the median "
            f"{self.median:.6g}; fix or drop the row, or accept it (accept_outliers / --accept-outliers)"
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form (inspect --json, conversion reports)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class OutlierError(ValueError):
    """A dataset holds values far outside its own distribution; `.outliers` lists the first of them."""

    def __init__(self, outliers: list[Outlier], total: int, where: str):
        self.outliers, self.total = outliers, total
        head = "\n  ".join(str(o) for o in outliers[:10])
        super().__init__(
            f"{where}: {total} outlier value(s) in actions/states (robust z > threshold):\n  {head}\n"
            "training on them would blow up the normalization statistics; fix the rows, drop the episodes, "
            "or pass accept_outliers=True (CLI: --accept-outliers) if they are real"
        )


def robust_scale(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """values (N, D) -> (median (D,), scale (D,)); scale 0 marks columns without spread (never flagged)."""
    v = np.asarray(values, dtype=np.float64)
    med = np.median(v, axis=0)
    dev = np.abs(v - med)
    mad = 1.4826 * np.median(dev, axis=0)
    lo = np.quantile(v, 0.005, axis=0, method="higher")
    hi = np.quantile(v, 0.995, axis=0, method="lower")
    scale = np.maximum(mad, np.maximum(hi - lo, 0.0) / (2 * 2.576))
    mean_dev = 1.2533 * dev.mean(axis=0)
    return med, np.where(scale > 0, scale, mean_dev)


def find_outliers(
    episodes: Iterable[tuple[str, np.ndarray]],
    feature: str,
    names: Sequence[str] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    limit: int = 100,
) -> tuple[list[Outlier], int]:
    """(episode id, (T, D) values) pairs -> (the first `limit` outliers, total count) over the whole set."""
    eps = [(str(e), np.asarray(v, dtype=np.float64)) for e, v in episodes]
    eps = [(e, v if v.ndim == 2 else v.reshape(len(v), -1)) for e, v in eps if len(v)]
    if not eps:
        return [], 0
    allv = np.concatenate([v for _, v in eps])
    finite = np.isfinite(allv).all(axis=1)  # NaN/Inf rows are reported by validation, not here
    if not finite.any():
        return [], 0
    med, scale = robust_scale(allv[finite])
    out: list[Outlier] = []
    total = 0
    for e, v in eps:
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(scale > 0, np.abs(v - med) / np.where(scale > 0, scale, 1.0), 0.0)
        hits = np.argwhere(np.isfinite(z) & (z > threshold))
        total += len(hits)
        for r, c in hits[: max(0, limit - len(out))]:
            name = names[c] if names is not None and c < len(names) else f"{feature}[{c}]"
            value, z_rc = float(v[r, c]), float(z[r, c])
            out.append(Outlier(feature, e, int(r), int(c), name, value, float(med[c]), z_rc))
    return out, total


def dataset_outliers(
    arrays: Sequence[tuple[str, np.ndarray, np.ndarray]],
    state_names: Sequence[str] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    limit: int = 100,
) -> tuple[list[Outlier], int]:
    """(episode id, actions (T, A), states (T, S)) triples -> outliers of both features and their total."""
    a, na = find_outliers(((e, act) for e, act, _ in arrays), "action", None, threshold, limit)
    s, ns = find_outliers(((e, st) for e, _, st in arrays), "state", state_names, threshold, limit)
    return (a + s)[:limit], na + ns
