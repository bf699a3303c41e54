"""benchmarks/rate_difference.py: counts become outcomes per seed, the printed difference is
`sr_difference`'s, and malformed counts are refused with the field named."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from ervla.eval.metrics import sr_difference

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "rate_difference.py"
_spec = importlib.util.spec_from_file_location("rate_difference_bench", _PATH)
rd = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rd)


def test_counts_become_one_outcome_list_per_seed():
    runs = rd.parse_counts("2/5, 0/3", "--a")
    assert runs == [[True, True, False, False, False], [False, False, False]]


@pytest.mark.parametrize("bad", ["12", "7/5", "1/0", "a/5", "3/5,", "-1/5"])
def test_malformed_counts_name_the_field(bad):
    with pytest.raises(ValueError, match=r"--b .*k/n"):
        rd.parse_counts(bad, "--b")


def test_the_printed_difference_is_sr_difference(capsys):
    assert rd.main(["--a", "12/60", "--b", "18/60,13/60", "--boot", "500"]) == 0
    out = capsys.readouterr().out
    a, b = rd.parse_counts("12/60", "--a"), rd.parse_counts("18/60,13/60", "--b")
    d, lo, hi = sr_difference(a, b, n_boot=500)
    assert f"a - b = {d:+.2f} [{lo:+.2f}, {hi:+.2f}]" in out and "= 0.20" in out and "= 0.26" in out
    with pytest.raises(SystemExit) as e:
        rd.main(["--a", "12/60", "--b", "61/60"])
    assert e.value.code != 0
