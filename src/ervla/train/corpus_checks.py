"""What a run's corpora must agree with before it trains, checked at train start (issue 26 item 7).

State rotation (`data.state_rotation`): a recipe whose delta actions subtract state dims reads those dims in
one rotation format; vlabench-post subtracts the state's Euler angles (dims 3..5) from Euler targets.
`ervla corpus build` writes the state as rot6d unless `--state-rotation` says otherwise, and nothing in the
numbers shows the mix-up: the deltas would be targets minus rot6d components, trained without an error. A
corpus whose corpus.json records another format (or none: written before it was recorded) is refused, one
line naming both conventions and the rebuild command.

Plan provenance: `ervla annotate` records who wrote each episode's plan (the Planning fields): the VLM, or
the rule planner ("rule": the rule backend; "fallback": after a VLM failed). `ervla corpus build` counts
them into corpus.json (source.plan_sources); at train start every corpus with rule-written plans is one
warning with its counts, and each checkpoint's trainer.json records the counts per corpus, so a run whose
plans are not the paper's VLM plans says so. They still train (the paper's filters prune fields that are
empty or inconsistent, not rule-made ones; no rule planner appears in it): that is the researcher's call.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)
NOT_VLM = ("rule", "fallback")  # plan provenance written by the rule planner, not a VLM


def check_state_rotation(
    want: str | None, corpora: Iterable[tuple[str, str, Mapping[str, Any] | None]]
) -> None:
    """corpora: (name, path, corpus.json dict, or None for a corpus without states such as VQA). Raises
    ValueError naming the first action corpus whose state rotation is not `want` (None: no requirement)."""
    if want is None:
        return
    for name, path, meta in corpora:
        if meta is None:
            continue
        have = meta.get("state_rotation")
        if have != want:
            held = f"state_rotation={have!r}" if have is not None else "no state_rotation (an older corpus)"
            raise ValueError(
                f"data.state_rotation={want!r} (this recipe's deltas read the state in that format) but "
                f"corpus {name!r} ({path}) records {held}; rebuild it with `ervla corpus build DATASET "
                f"--out {path} --state-rotation {want}`"
            )


def local_corpus_meta(path: str | Path, meta_file: str) -> dict[str, Any] | None:
    """corpus.json of a local shard folder, or None (a VQA corpus, a URL: checked once it is opened)."""
    p = Path(path) / meta_file
    if "://" in str(path) or not p.is_file():
        return None
    return json.loads(p.read_text())


def plan_sources(meta: Mapping[str, Any] | None) -> dict[str, int] | None:
    """Episodes per plan provenance a corpus.json records ({"vlm": n, "rule": n, ...}), None if none."""
    source = (meta or {}).get("source")
    # a VQA corpus records its sources as a list of corpora, not one dataset: no plans of its own
    found = source.get("plan_sources") if isinstance(source, Mapping) else None
    return dict(found) if isinstance(found, Mapping) else None


def flag_rule_plans(corpora: Iterable[tuple[str, Mapping[str, Any] | None]]) -> None:
    """One warning per corpus (name, corpus.json) whose plans a rule planner wrote, with the counts."""
    for name, meta in corpora:
        counts = plan_sources(meta)
        if not counts:
            continue
        rule = {k: counts.get(k, 0) for k in NOT_VLM if counts.get(k)}
        if rule:
            total = sum(counts.values())
            logger.warning(
                "corpus %r: the plans (Planning fields) of %d of %d episodes were written by the rule "
                "planner, not a VLM (%s); they train as CoT like VLM plans (see ervla.train.corpus_checks)",
                name, sum(rule.values()), total, ", ".join(f"{k}: {v}" for k, v in rule.items()),
            )  # fmt: skip
