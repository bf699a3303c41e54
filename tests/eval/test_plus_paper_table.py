"""The LIBERO-Plus report's reference table: this run beside the paper's ERVLA / pi0.5 columns."""

from ervla.eval.libero.plus import PAPER_TABLE, paper_comparison


def test_paper_table_totals_and_columns_match_the_run():
    assert PAPER_TABLE["ERVLA (paper)"]["Total"] == 86.9 and PAPER_TABLE["pi0.5 (paper)"]["Total"] == 85.5
    by_family = {
        "camera": {"episodes": 2, "successes": 1},
        "robot": {"episodes": 2, "successes": 0},
        "layout": {"episodes": 0, "successes": 0},  # failed to build: no column
    }
    lines = paper_comparison("libero_object", by_family).splitlines()
    header, ours, ervla, pi = lines
    assert "suite libero_object" in header and "camera" in header and "robot" in header
    assert "layout" not in header
    assert ours.split()[:3] == ["this", "run", "25.0"]  # 1 of 4 over the suite, then per family
    assert "50.0" in ours and "n=2" in ours
    assert ervla.split()[-3:] == ["89.6", "77.2", "75.3"]  # Object, Camera, Robot of Table 2
    assert pi.split()[-3:] == ["89.9", "71.7", "75.5"]
