"""benchmarks/bench_eval.py's ``--repeats``: the median and range of the rounds' ratios."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    path = ROOT / "benchmarks" / "bench_eval.py"
    spec = importlib.util.spec_from_file_location("bench_eval", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summary_prints_median_and_range_of_the_rounds(capsys):
    mod = _load()
    rounds = [{"SUMO": (10.0, 9.0), "learned": (12.0, 11.0)},
              {"SUMO": (8.0, 8.0), "learned": (12.0, 12.0)},
              {"SUMO": (10.0, 10.0), "learned": (9.0, 9.0)}]
    mod._summary(rounds, "SUMO", "long term, 1 seed(s)")
    out = capsys.readouterr().out
    # ratios 1.2, 1.5, 0.9 -> median 1.2, range 0.9-1.5
    assert "long term, 1 seed(s), learned / SUMO over 3 rounds: median 1.20x" in out
    assert "(range 0.90-1.50x)" in out
    mod._summary(rounds[:1], "SUMO", "one round")  # one round: nothing to summarise
    assert capsys.readouterr().out == ""
    assert mod._round(0, 3) == " [round 1/3]" and mod._round(0, 1) == ""


def test_repeats_must_be_positive(capsys):
    mod = _load()
    with pytest.raises(SystemExit):
        mod.main(["--cache", "x", "--ckpt", "y", "--repeats", "0"])
    assert "--repeats must be >= 1" in capsys.readouterr().err
