"""Closed-loop evaluation in the embedded tabletop benchmark: rollouts, SR/PS by tier/family/perturbation,
videos, and a JSON + PNG report.

    from ervla.eval import EvalConfig, ExpertPolicy, evaluate, write_report
    cfg = EvalConfig(tasks="drawer/basic", episodes=2)
    result = evaluate(ExpertPolicy, cfg)
    write_report(result, "runs/eval", references=evaluate_references(cfg))  # expert + random, same seeds
"""

from __future__ import annotations

from ervla.eval.config import EpisodeRecord, EvalConfig, EvalResult
from ervla.eval.references import ExpertPolicy, RandomPolicy, evaluate_references
from ervla.eval.report import aggregate, format_summary, load_report, plot_by_tier, plot_report, write_report
from ervla.eval.runner import estimate_cost, evaluate, run_episode

__all__ = [
    "EpisodeRecord",
    "EvalConfig",
    "EvalResult",
    "ExpertPolicy",
    "RandomPolicy",
    "aggregate",
    "estimate_cost",
    "evaluate",
    "evaluate_references",
    "format_summary",
    "load_report",
    "plot_by_tier",
    "plot_report",
    "run_episode",
    "write_report",
]
