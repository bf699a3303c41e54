"""The difference of two success rates known only by their counts, with a bootstrap interval.

    python benchmarks/rate_difference.py --a 12/60 --b 18/60,13/60    # one run against two training seeds

For comparisons whose episode records are gone, or that ran on different episodes, so that
`learning.py --versus` (episode by episode) cannot pair them. Each side is one "k/n" per training seed,
joined by ','. The interval is `ervla.eval.metrics.sr_difference`'s two-stage bootstrap, resampling seeds and
then episodes, treating every episode as independent. So it is an unpaired comparison: wider than a paired
one on the same episodes, and silent about any difference between the two episode sets.
"""

from __future__ import annotations

import argparse
import sys


def parse_counts(text: str, field: str) -> list[list[bool]]:
    """`k/n,k/n` -> one list of n outcomes (k successes) per training seed; ValueError naming `field`."""
    runs = []
    for part in (p.strip() for p in text.split(",")):
        k, sep, n = part.partition("/")
        if not sep or not k.strip().isdigit() or not n.strip().isdigit() or not 0 <= int(k) <= int(n) > 0:
            raise ValueError(f"{field} {text!r}: give each seed's successes as k/n with 0 <= k <= n, n > 0, "
                             "joined by ',' (e.g. 12/60,13/60)")  # fmt: skip
        runs.append([True] * int(k) + [False] * (int(n) - int(k)))
    return runs


def main(argv: list[str] | None = None) -> int:
    from ervla.eval.metrics import sr_difference

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--a", required=True, help="side a: successes/episodes per training seed, e.g. 12/60")
    p.add_argument("--b", required=True, help="side b, the same form, e.g. 18/60,13/60")
    p.add_argument("--boot", type=int, default=4000, help="bootstrap resamples")
    args = p.parse_args(argv)
    try:
        a, b = parse_counts(args.a, "--a"), parse_counts(args.b, "--b")
    except ValueError as e:
        p.error(str(e))
    d, lo, hi = sr_difference(a, b, n_boot=args.boot)
    rate = lambda runs: sum(map(sum, runs)) / sum(map(len, runs))  # noqa: E731
    print(f"a {args.a} = {rate(a):.2f}, b {args.b} = {rate(b):.2f}: a - b = {d:+.2f} [{lo:+.2f}, {hi:+.2f}] "
          f"(unpaired, seeds then episodes, {args.boot} resamples)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
