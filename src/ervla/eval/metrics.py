"""Success-rate statistics shared by every report (evaluation, LIBERO-Plus, the demo, the studies)."""

from __future__ import annotations

import math


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k / n (honest at 0 and at n)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def sr_difference(
    a: list[list[bool]],
    b: list[list[bool]],
    n_boot: int = 4000,
    seed: int = 0,
    clusters_a: list[list] | None = None,
    clusters_b: list[list] | None = None,
) -> tuple[float, float, float]:
    """SR(a) - SR(b) with a 95% two-stage bootstrap interval: training seeds are resampled, then episodes
    within each seed, so seed-to-seed variation (runs of one recipe differ by more than their episodes'
    interval) widens the interval instead of hiding in pooled episodes. `a`, `b`: one list of episode
    successes per training seed. clusters_a / clusters_b (same shape, any hashable label): episodes that
    share a label are resampled together (a cluster bootstrap), e.g. the episode seed of an evaluation whose
    tasks shared seeds (`EvalConfig.task_seeds="shared"`: one seed, one layout for every task), so
    correlated episodes are not counted as independent. -> (difference, low, high)."""
    import numpy as np

    for name, runs, clusters in (("a", a, clusters_a), ("b", b, clusters_b)):
        if not runs or any(len(r) == 0 for r in runs):
            raise ValueError(f"sr_difference: {name} needs >= 1 seed, each with >= 1 episode")
        if clusters is not None and [len(c) for c in clusters] != [len(r) for r in runs]:
            raise ValueError(
                f"sr_difference: clusters_{name} must give one label per episode of {name} (per seed "
                f"{[len(r) for r in runs]}, got {[len(c) for c in clusters]})"
            )
    rng = np.random.default_rng(seed)

    def groups(run: list[bool], labels: list | None) -> tuple[np.ndarray, np.ndarray]:
        """(successes, episodes) per cluster; without labels every episode is its own cluster."""
        if labels is None:
            return np.asarray(run, float), np.ones(len(run))
        sums: dict = {}
        for ok, lab in zip(run, labels, strict=True):
            s = sums.setdefault(lab, [0.0, 0.0])
            s[0], s[1] = s[0] + float(ok), s[1] + 1.0
        return np.array([v[0] for v in sums.values()]), np.array([v[1] for v in sums.values()])

    def boot(runs: list[list[bool]], clusters: list[list] | None) -> np.ndarray:
        per_seed = [groups(r, None if clusters is None else clusters[j]) for j, r in enumerate(runs)]
        picks = rng.integers(0, len(per_seed), (n_boot, len(per_seed)))
        out = np.zeros(n_boot)
        for j, (ok, n) in enumerate(per_seed):  # the clusters of seed j, resampled once per bootstrap draw
            idx = rng.integers(0, len(ok), (n_boot, len(ok)))
            means = ok[idx].sum(1) / n[idx].sum(1)
            out += (picks == j).sum(1) * means
        return out / len(per_seed)

    def mean(runs: list[list[bool]]) -> float:
        return float(np.mean([np.mean(r) for r in runs]))

    d = mean(a) - mean(b)
    diffs = boot(a, clusters_a) - boot(b, clusters_b)
    return d, float(np.quantile(diffs, 0.025)), float(np.quantile(diffs, 0.975))


PHASES = ("open", "pick", "put")  # the verbs of the goal tracker's subtask names, in execution order


def phase_of(subtask: str) -> str:
    """A subtask's phase: "open the drawer" -> "open", "pick up the apple" -> "pick", "put ..." -> "put"."""
    verb = subtask.split(" ", 1)[0]
    if verb not in PHASES:
        raise ValueError(f"subtask {subtask!r} starts with none of {PHASES} (ervla.envs.tabletop.goals)")
    return verb


def phase_rates(subtasks: list[dict[str, bool]]) -> dict[str, float]:
    """Per phase, the mean over episodes of the fraction of that phase's subtasks reached at any step
    (`EpisodeRecord.subtasks`): where failing episodes get to. Episodes without the phase (a clearing task
    opens no drawer) and records without subtasks (written before the field) are not counted."""
    sums: dict[str, list[float]] = {}
    for reached in subtasks:
        per: dict[str, list[bool]] = {}
        for name, done in reached.items():
            per.setdefault(phase_of(name), []).append(bool(done))
        for phase, flags in per.items():
            sums.setdefault(phase, []).append(sum(flags) / len(flags))
    return {p: sum(sums[p]) / len(sums[p]) for p in PHASES if p in sums}
