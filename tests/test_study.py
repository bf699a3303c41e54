"""`ervla study ablations --quick`: every paper row trains and evaluates through the real CLI, one table."""

from __future__ import annotations

import json

from ervla.cli import main
from ervla.study import PAPER_LIBERO_PLUS, ROWS, format_table, wilson


def test_quick_ablation_study_writes_one_table(tmp_path):
    out = tmp_path / "study"
    assert main(["study", "ablations", "--quick", "--out", str(out)]) == 0
    result = json.loads((out / "study.json").read_text())
    assert list(result["rows"]) == list(ROWS)  # all six rows, AR baseline included
    for row, modes in result["rows"].items():
        s = modes["no_cot"]
        assert s["episodes"] == 1 and 0.0 <= s["ci95"][0] <= s["success_rate"] <= s["ci95"][1] <= 1.0
        run = next((out / "runs").glob(f"*{row.split()[0].lower()}*/seed-0"))
        assert (run / "study_done.json").exists()  # each row really trained
    table = (out / "table.md").read_text()
    for row, paper in PAPER_LIBERO_PLUS.items():
        assert f"| {row} | no_cot |" in table and f"{paper:.1f}" in table
    assert "Resolved at 95%" in table


def test_table_resolves_only_non_overlapping_intervals():
    def s(k, n):
        return {"no_cot": {"success_rate": k / n, "ci95": wilson(k, n), "progress": 0.0, "by_tier": {}}}

    result = {"rows": {"ERVLA": s(19, 20), "No CoT": s(2, 20), "Choice w/o KT": s(17, 20)}, "note": ""}
    table = format_table(result)
    assert "ERVLA > No CoT" in table and "Choice w/o KT > No CoT" in table
    assert "ERVLA > Choice w/o KT" not in table  # 19/20 vs 17/20 overlap at n = 20
    assert "| ERVLA | no_cot | 0.95 |" in table and "| 1 / 1 |" in table
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35  # the rule of three-ish upper bound, not a zero-width interval
