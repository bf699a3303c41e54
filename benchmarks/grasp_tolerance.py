"""How precise must a policy be? The scripted expert's success under errors of a known size.

    python benchmarks/grasp_tolerance.py --bias-mm 0,2,4,6,8,12 --jitter-mm 0,1,2,3,4 --episodes 12

A learned policy's success on `clearing/basic` turns on millimetres: the flow head at noise 1 adds an 18%
larger per-step error (RMS) than the ODE from zero noise and loses most of its episodes
(`benchmarks/flow_sampler.py`), and two training seeds with the same open-loop error differ by 0.2-0.4 in
success (docs/results/learning.md). This measures the task's side of that: the scripted expert (privileged
state, closed loop every step, retries off so a miss is not undone by a scripted second attempt) with one
of two errors injected, on the closed-loop protocol of `benchmarks/learning.py`'s random target
(clearing/basic, layout spread 1, the same step budget and stop rule):

  - bias: the expert perceives every movable object `d` mm away from where it is, in one horizontal
    direction drawn per episode (a systematic perception error, as a policy that misreads the image);
  - jitter: every 4 steps (the executed part of a learned chunk) a fresh offset of std `s` mm per axis is
    added to each of the next 4 position actions (a chunk sampled with spread, then corrected by the next
    chunk: what a flow sample's spread does).

Success rate with its 95% Wilson interval per setting. A steep drop between two sizes is the cliff on which
small differences in a policy's precision become large differences in success.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("grasp_tolerance")

CHUNK = 4  # actions executed per chunk in benchmarks/learning.py's closed loop


class _BiasedWorld:
    """The world as the expert sees it: every object (`object_pos` covers only the movable objects, not the
    basket or drawers) shifted by `offset` (m); all else, the robot's own pose included, unchanged."""

    def __init__(self, world, offset: np.ndarray):
        self._w, self._offset = world, offset

    def object_pos(self, name: str) -> np.ndarray:
        return self._w.object_pos(name) + self._offset

    def __getattr__(self, name: str):
        return getattr(self._w, name)


def expert_factory(bias_m: float, jitter_m: float):
    """A policy factory for `evaluate`: the scripted expert with the given error (seeded per episode)."""
    from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert
    from ervla.envs.tabletop.perturb import stream
    from ervla.eval.references import ExpertPolicy

    class ErrExpert(ExpertPolicy):
        def _build(self) -> None:
            e = self.env
            rng = stream(e.setup.seed, "grasp-tolerance")
            angle = rng.uniform(0, 2 * np.pi)
            offset = bias_m * np.array([np.cos(angle), np.sin(angle), 0.0])
            world = _BiasedWorld(e.world, offset) if bias_m > 0 else e.world
            self._expert = ScriptedExpert(world, e.setup.task, e.setup.seed, ExpertConfig(max_retries=0))
            self._setup, self._rng, self._k, self._jit = e.setup, rng, 0, np.zeros(3)

        def infer(self, obs):
            out = super().infer(obs)
            if jitter_m > 0:
                if self._k % CHUNK == 0:
                    self._jit = self._rng.normal(0.0, jitter_m, 3)
                self._k += 1
                out["actions"][0, :3] += self._jit
            return out

    return ErrExpert


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bias-mm", default="0,2,4,6,8,12", help="perception biases judged (mm), joined by ','")
    p.add_argument("--jitter-mm", default="1,2,3,4", help="per-chunk action jitters judged (mm std per axis)")
    p.add_argument("--episodes", type=int, default=12, help="episodes per task (clearing/basic has 5 tasks)")
    p.add_argument("--seed", type=int, default=3_000_000, help="first episode seed")
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = p.parse_args()
    from _common import number_list  # this script's folder is on sys.path when it runs

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        biases, jitters = number_list(args.bias_mm), number_list(args.jitter_mm)
    except ValueError:
        p.error("--bias-mm / --jitter-mm: numbers joined by ',' (0,2,4)")
    if min(biases + jitters, default=0) < 0 or args.episodes < 1:
        p.error("--bias-mm / --jitter-mm >= 0 and --episodes >= 1")

    from ervla.eval.config import EvalConfig
    from ervla.eval.metrics import wilson
    from ervla.eval.runner import evaluate

    cfg = EvalConfig(tasks="clearing/basic", episodes=args.episodes, seed=args.seed, layout_spread=1.0,
                     render=False, cameras=None, progress=False)  # fmt: skip
    rows = {}
    settings = [("bias", b, 0.0) for b in biases] + [("jitter", j, 0.0) for j in jitters]
    for kind, size, _ in settings:
        factory = expert_factory(
            size / 1000 if kind == "bias" else 0.0, size / 1000 if kind == "jitter" else 0.0
        )
        recs = evaluate(factory, cfg).records
        n, k = len(recs), sum(r.success for r in recs)
        progress = float(np.mean([r.max_progress for r in recs]))
        rows[f"{kind} {size:g} mm"] = {
            "kind": kind, "mm": size, "successes": k, "episodes": n, "success_rate": k / n,
            "ci95": wilson(k, n), "progress": progress,
        }  # fmt: skip
        log.info("%s %g mm: %d/%d", kind, size, k, n)
    print(f"\ngrasp tolerance of the scripted expert (retries off) on clearing/basic, layout spread 1, "
          f"{args.episodes} episodes per task from seed {args.seed}:")  # fmt: skip
    for name, r in rows.items():
        lo, hi = r["ci95"]
        print(f"  {name:16s} SR {r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] "
              f"({r['successes']}/{r['episodes']}), "
              f"max progress {r['progress']:.2f}")  # fmt: skip
    if args.out:
        from ervla.io_utils import atomic_write_json

        atomic_write_json(
            args.out, {"seed": args.seed, "episodes_per_task": args.episodes, "rows": rows}, indent=2
        )
        print(f"  figures: {args.out}")


if __name__ == "__main__":
    main()
