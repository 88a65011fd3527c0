"""benchmarks/bench_rti_options.py's parsing and paired statistics, on made-up loops (no
closed loop is run, no timing asserted)."""

import argparse

import numpy as np
import pytest

from tests.benchmark_scripts import load_benchmark

bench = load_benchmark("bench_rti_options")


def test_a_variant_is_a_label_and_a_json_object_of_options():
    assert bench._variant('step_tol=0.3={"step_tol": 0.3}') == ("step_tol=0.3", {"step_tol": 0.3})
    label, options = bench._variant('loose={"step_tol": Infinity, "damped_calls": 0}')
    assert label == "loose" and options == {"step_tol": np.inf, "damped_calls": 0}
    for bad in ("no-json", '={"step_tol": 1}', "x={not json}", "x=[1]"):
        with pytest.raises(argparse.ArgumentTypeError):
            bench._variant(bad)


def _loops(violations, costs, iterations):
    return [
        {
            "run": r,
            "violations": v,
            "cost": c,
            "failures": 0,
            "iterations": it,
            "one_iteration_steps": 300,
            "steps": 400,
        }
        for r, (v, c, it) in enumerate(zip(violations, costs, iterations, strict=True))
    ]


def test_the_summary_pairs_each_loop_with_the_first_variant_and_ipopt():
    base = _loops([2, 0, 4], [10.0, 20.0, 30.0], [500.0, 520.0, 540.0])
    ipopt = _loops([2, 0, 3], [10.0, 19.0, 30.0], [2000.0] * 3)
    other = _loops([1, 0, 6], [11.0, 20.0, 27.0], [480.0, 490.0, 500.0])
    row = bench._summary(other, base, ipopt)
    assert row["violations"] == 7 and row["loops"] == 3
    assert row["violation_rate_percent"] == pytest.approx(100 * 7 / 1200)
    diff = np.array([-1, 0, 2])
    assert row["violations_minus_first_per_loop"] == pytest.approx(diff.mean())
    assert row["violations_minus_first_se"] == pytest.approx(diff.std(ddof=1) / np.sqrt(3))
    assert row["loops_differing_from_first"] == 2
    assert row["iterations_per_step"] == pytest.approx(1470 / 1200)
    assert row["one_iteration_share"] == pytest.approx(0.75)
    assert row["cost_vs_first_max"] == pytest.approx(1.1)
    assert row["cost_vs_ipopt_mean"] == pytest.approx(np.mean([1.1, 20 / 19, 0.9]))
    same = bench._summary(base, base, ipopt)
    assert same["violations_minus_first_per_loop"] == 0 and same["cost_vs_first_mean"] == 1
