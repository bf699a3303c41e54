"""Who holds the policy server's connection slots, and a log of refused handshakes that a flood cannot fill.

`AddressSlots` counts open connections per client address, so one machine (eight forgotten notebook kernels)
cannot hold every slot. `HandshakeLog` writes a refused or failed handshake (no or a wrong token, a
malformed request, a full server, a client gone before the metadata) as one line without a traceback, at
most once per address per window; the rest are counted and summed up when the window ends, so an
unauthenticated flood costs a few lines per window however fast or from however many addresses it comes.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

MAX_TRACKED = 10_000  # addresses remembered per window; beyond, failures are only counted in total


def address_of(connection: Any) -> str:
    """The client's host (no port) as the server sees it: '127.0.0.1', '::1', or '?' when unknown."""
    remote = getattr(connection, "remote_address", None)
    if isinstance(remote, tuple | list) and remote:
        return str(remote[0])
    return "?" if remote is None else str(remote)


class AddressSlots:
    """Open connections per address (event-loop thread only)."""

    def __init__(self) -> None:
        self._open: Counter[str] = Counter()

    def held(self, address: str) -> int:
        return self._open[address]

    def take(self, address: str) -> None:
        self._open[address] += 1

    def give_back(self, address: str) -> None:
        self._open[address] -= 1
        if self._open[address] <= 0:
            del self._open[address]  # the table holds only addresses with open connections


class HandshakeLog:
    """Refused handshakes, one line per address per `every_s` (at most `max_lines` such lines in a window
    across all addresses); `flush()` ends a window with a count of what was not written."""

    def __init__(
        self,
        logger: logging.Logger,
        every_s: float = 10.0,
        max_lines: int = 20,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._log = logger
        self.every_s = every_s
        self.max_lines = max_lines
        self._clock = clock
        self._seen: set[str] = set()  # addresses with a line in this window
        self._quiet: Counter[str] = Counter()  # address -> refusals not written in this window
        self._why: dict[str, str] = {}  # address -> the last refusal's reason
        self._untracked = 0  # refusals beyond MAX_TRACKED addresses
        self._lines = 0  # lines written in this window
        self._window_start = clock()

    def note(self, address: str, reason: str) -> None:
        """One refused handshake from `address` (`reason`: a short text of ours, never client content)."""
        self.tick()
        if address not in self._seen and self._lines < self.max_lines:
            self._seen.add(address)
            self._lines += 1
            self._log.warning(
                "refused a handshake from %s: %s (more from it within %g s are counted, not logged)",
                address,
                reason,
                self.every_s,
            )
        elif address in self._quiet or len(self._quiet) < MAX_TRACKED:
            self._quiet[address] += 1
            self._why[address] = reason
        else:
            self._untracked += 1

    def tick(self) -> None:
        """End the window if it is over (the server calls this periodically, so counts are not held back
        until the next refusal)."""
        if self._clock() - self._window_start >= self.every_s:
            self.flush()

    def flush(self) -> None:
        """End the window: one line per address whose refusals were counted (the busiest first, at most
        `max_lines`), one for the rest."""
        span = self._clock() - self._window_start
        busiest = self._quiet.most_common()
        for address, n in busiest[: self.max_lines]:
            self._log.warning(
                "refused %d more handshake(s) from %s in the last %.0f s (last: %s)",
                n,
                address,
                span,
                self._why[address],
            )
        rest = sum(n for _, n in busiest[self.max_lines :]) + self._untracked
        if rest:
            others = max(0, len(busiest) - self.max_lines)
            self._log.warning(
                "refused %d more handshake(s) from %s other address(es) in the last %.0f s",
                rest,
                others if not self._untracked else f"{others}+",
                span,
            )
        self._seen.clear()
        self._quiet.clear()
        self._why.clear()
        self._untracked = 0
        self._lines = 0
        self._window_start = self._clock()
