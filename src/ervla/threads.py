"""How many intra-op threads a torch inference process (evaluation, the policy server) should use.

Measured (issue 29, benchmarks/eval.py): beside a 2-thread torch job on a 2-core machine, an evaluation
with torch's default threads (one per core) ran 2 episodes in 82 s, with one thread in 17 s; idle, both
take ~10.5 s. The policy's threads spin-wait for cores the other job holds. The rule, `auto_threads`:

    threads = max(1, min(cores this process may run on, cores of the machine - other busy cores))

where the cores this process may run on are `os.sched_getaffinity` (taskset, cgroups' cpusets) and the
other busy cores are the 1-minute load average rounded (`os.getloadavg`: runnable processes, ours barely
counted yet since it has just started). Idle machine: every core; a 2-thread job beside it on 2 cores: 1.
`--threads N` overrides it; "auto" is the default. `benchmarks/eval.py --threads-check` (2 episodes of a
tiny checkpoint, `taskset -c 0` on the shared 2-core development machine, whose other core ran a long job)
beside a 2-thread torch job: 3.42 ep/min on torch's default 2 threads, 6.43 on the rule's 1 (1.88x; a
second run 1.27 -> 2.07, 1.63x); alone 5.97 -> 11.80. On that pinned core the rule's 1 comes from the
affinity as well as the load; the figures are of one oversubscribed core, not of the issue's free 2.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)

AUTO = "auto"


def cores_available() -> int:
    """Cores this process may run on (its CPU affinity; the machine's count where affinity is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # macOS, Windows: no affinity call
        return os.cpu_count() or 1


def busy_cores() -> int:
    """Cores other processes kept busy over the last minute (the load average, rounded; 0 if unknown)."""
    try:
        return int(os.getloadavg()[0] + 0.5)
    except (AttributeError, OSError):
        return 0


def auto_threads() -> tuple[int, str]:
    """(threads, why): the rule of this module's docstring, and the figures it used, in words."""
    mine, machine, busy = cores_available(), os.cpu_count() or 1, busy_cores()
    n = max(1, min(mine, machine - busy))
    why = f"{mine} core(s) available to this process, {busy} of the machine's {machine} busy (1-min load)"
    return n, why


def parse_threads(setting: str | int) -> int | None:
    """A --threads value -> an explicit count, or None for "auto" (ValueError naming the flag otherwise)."""
    text = str(setting).strip().lower()
    if text == AUTO:
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--threads {setting!r}: use 'auto' or a thread count >= 1")
    return n


def set_inference_threads(setting: str | int = AUTO, who: str = "inference") -> int:
    """Set torch's intra-op threads for `who` by `setting` ("auto" or a count) and log it in one line;
    returns the count. Called once at the start of `ervla eval` / `ervla serve`."""
    import torch

    n = parse_threads(setting)
    if n is None:
        n, why = auto_threads()
        log.info("%s uses %d torch thread(s) (%s; --threads N overrides)", who, n, why)
    else:
        log.info("%s uses %d torch thread(s) (--threads %d)", who, n, n)
    torch.set_num_threads(n)
    return n
