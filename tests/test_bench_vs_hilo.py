"""benchmarks/bench_vs_hilo.py without HILO-MPC: parsing, statistics, ratios, the record
and the driver protocol, on fake peer replies and a fake driver (no timing asserted)."""

import json
import sys
import textwrap

import numpy as np
import pytest

from tests.benchmark_scripts import load_benchmark

bench = load_benchmark("bench_vs_hilo")


def fake_reply(n: int, step_s: list[float]) -> dict:
    """A ``size`` reply as hilo_driver.py sends it."""
    rows = [
        {
            "k": 240 + i,
            "t_d": 30.0 + 0.125 * i,
            "step_s": s,
            "ipopt_s": 0.9 * s,
            "cpu_s": 0.5 * s,
            "iters": 30 + i,
            "status": "Solve_Succeeded",
            "viol_lb": 0.0,
            "viol_ub": 0.0,
        }
        for i, s in enumerate(step_s)
    ]
    return {
        "event": "size",
        "n": n,
        "subset": "the peer's size-study draw",
        "gp_setup_s": [0.1, 0.1],
        "smpc_setup_s": 0.3,
        "steps_requested": len(step_s),
        "budget_s": None,
        "rows": rows,
        "load_before": [1.0, 1.0, 1.0],
        "load_after": [1.0, 1.0, 1.0],
    }


def fake_entry(step_ms: list[float], n: int = 25) -> dict:
    """A ``run_task`` entry with ``step_times`` (CPU time: the wall time)."""
    return {
        "step_cpu_ms": step_ms,
        "n_points": n,
        "fit_s": 0.5,
        "build_s": 2.0,
        "failures": 0,
        "violations": 3,
        "step_ms": step_ms,
    }


# -- parsing ---------------------------------------------------------------------------
def test_parse_sizes():
    assert bench.parse_sizes("25,100,200") == (25, 100, 200)
    assert bench.parse_sizes(" 25 , 100,") == (25, 100)
    for bad in ("", "25,x", "1,25", "25,25"):
        with pytest.raises(ValueError, match="--sizes"):
            bench.parse_sizes(bad)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--sizes", "1"], "--sizes"),
        (["--solvers", "fast"], "unknown solver"),
        (["--solvers", ","], "--solvers"),
        (["--hilo-steps", "0"], "--hilo-steps"),
        (["--bayes-reps", "0"], "--bayes-reps"),
        (["--hilo-budget", "-1"], "--hilo-budget"),
    ],
)
def test_parse_args_rejects(argv, message, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)
    assert message in capsys.readouterr().err


def test_parse_args_defaults_and_quick(tmp_path):
    a = bench.parse_args([])
    assert a.sizes == (25, 100, 200) and a.solvers == ("rti", "ipopt")
    assert a.out == bench.RESULTS / "vs_hilo.json"
    q = bench.parse_args(["--quick", "--out", str(tmp_path / "q.json")])
    assert q.sizes == (25,) and q.hilo_steps == 2 and q.out == tmp_path / "q.json"
    assert bench.parse_args(["--quick"]).out != bench.RESULTS / "vs_hilo.json"


def test_parse_reply():
    reply = bench.parse_reply(json.dumps(fake_reply(25, [0.5, 0.7])), "size")
    assert reply["n"] == 25
    with pytest.raises(bench.HiloError, match="failed:\nboom"):
        bench.parse_reply(json.dumps({"event": "error", "message": "boom"}), "size")
    with pytest.raises(bench.HiloError, match="not JSON"):
        bench.parse_reply("This program contains Ipopt", "size")
    with pytest.raises(bench.HiloError, match="expected 'size'"):
        bench.parse_reply(json.dumps({"event": "ready"}), "size")
    with pytest.raises(bench.HiloError, match="'event'"):
        bench.parse_reply("[1, 2]", "size")
    with pytest.raises(bench.HiloError, match="no step"):
        bench.parse_reply(json.dumps(fake_reply(25, [])), "size")


# -- statistics ------------------------------------------------------------------------
def test_step_stats_oracle():
    ms = np.arange(1.0, 11.0)  # 1..10
    s = bench.step_stats(ms)
    assert s["steps"] == 10 and s["median_ms"] == 5.5 and s["mean_ms"] == 5.5
    assert s["p90_ms"] == pytest.approx(9.1) and s["iqr_ms"] == pytest.approx(4.5)
    assert (s["min_ms"], s["max_ms"]) == (1.0, 10.0)
    for bad in ([], [1.0, np.nan], [[1.0]], [-1.0]):
        with pytest.raises(ValueError, match="step times"):
            bench.step_stats(bad)


def test_median_ratio():
    num, den = [300.0, 310.0, 290.0], [1.0, 1.2, 0.8, 1.1]
    r = bench.median_ratio(num, den, n_boot=500, seed=1)
    assert r["ratio"] == pytest.approx(300.0 / 1.05)
    lo, hi = r["ci95"]
    assert 290.0 / 1.2 <= lo <= r["ratio"] <= hi <= 310.0 / 0.8
    assert bench.median_ratio(num, den, n_boot=500, seed=1) == r  # seeded
    with pytest.raises(ValueError, match="denominator"):
        bench.median_ratio(num, [0.0, 0.0, 1.0])


def test_schedule_puts_hilo_between_the_bayesmpc_rounds():
    assert bench.schedule(("rti", "ipopt"), 2) == ["rti", "ipopt", None, "ipopt", "rti"]
    assert bench.schedule(("rti", "ipopt"), 1) == ["rti", "ipopt", None]
    assert bench.schedule(("rti",), 3) == ["rti", "rti", None, "rti"]


# -- the record ------------------------------------------------------------------------
def test_size_record_ratios_targets_and_table():
    hilo = bench.hilo_summary(bench.parse_reply(json.dumps(fake_reply(25, [0.3] * 4)), "size"))
    assert hilo["steps_timed"] == 4 and hilo["median_ms"] == pytest.approx(300.0)
    assert hilo["statuses"] == {"Solve_Succeeded": 4}
    assert hilo["cpu"]["median_ms"] == pytest.approx(150.0)
    # 6 steps per loop, the steady window from step 4: steps 4 and 5 of each run count
    rti = bench.bayes_summary(
        [fake_entry([9, 9, 9, 9, 1, 1]), fake_entry([9, 9, 9, 9, 1, 3])], first_step=4
    )
    assert rti["steady"]["steps"] == 4 and rti["steady"]["median_ms"] == 1.0
    assert rti["whole_loop"]["steps"] == 12
    assert [r["steady_median_ms"] for r in rti["reps"]] == [1.0, 2.0]
    ipopt = bench.bayes_summary([fake_entry([2.0] * 6)], first_step=4)
    rec = bench.size_record(25, hilo, {"rti": rti, "ipopt": ipopt})
    r = rec["ratio_hilo_over_bayesmpc"]
    assert r["rti"]["median_steady"]["ratio"] == pytest.approx(300.0)
    assert r["rti"]["median_whole_loop"]["ratio"] == pytest.approx(300.0 / 9.0)
    assert r["ipopt"]["median_steady"]["ratio"] == pytest.approx(150.0)
    assert r["rti"]["cpu_median_steady"]["ratio"] == pytest.approx(150.0)  # HILO CPU: half
    assert r["rti"]["target"] == 200.0 and r["rti"]["meets_target"] is True
    assert r["ipopt"]["meets_target"] is False
    assert (
        bench.size_record(100, hilo, {"rti": rti})["ratio_hilo_over_bayesmpc"]["rti"][
            "meets_target"
        ]
        is None
    )
    json.dumps(rec)  # the record is plain JSON
    table = bench.format_table([rec])
    assert "300x" in table and "150x" in table
    assert ">= 200: met" in table and ">= 200: not met" in table


def test_bayes_summary_without_steady_steps_uses_the_whole_loop():
    s = bench.bayes_summary([fake_entry([1.0, 2.0, 3.0])], first_step=240)
    assert s["steady_from_step"] == 0 and s["steady"]["steps"] == 3
    with pytest.raises(ValueError, match="runs"):
        bench.bayes_summary([], first_step=0)


# -- the driver protocol ---------------------------------------------------------------
FAKE_DRIVER = """
import json, sys
print("noise on stderr", file=sys.stderr)
print(json.dumps({"event": "ready", "steady_from_d": 30.0}), flush=True)
for line in sys.stdin:
    cmd = json.loads(line)
    if cmd["cmd"] == "quit":
        break
    if cmd["n"] < 0:
        print(json.dumps({"event": "error", "message": "negative n"}), flush=True)
        continue
    if cmd["n"] == 0:
        sys.exit(3)
    print(json.dumps(REPLY | {"n": cmd["n"]}), flush=True)
"""


def test_hilo_driver_client_on_a_fake_driver(tmp_path):
    script = tmp_path / "fake_driver.py"
    reply = fake_reply(25, [0.3, 0.4])
    script.write_text(f"REPLY = {reply!r}\n" + textwrap.dedent(FAKE_DRIVER))
    log = tmp_path / "driver.log"
    with bench.HiloDriver([sys.executable, str(script)], log) as driver:
        assert driver.ready["steady_from_d"] == 30.0
        assert driver.size(100, 2, None)["n"] == 100
        with pytest.raises(bench.HiloError, match="negative n"):
            driver.size(-1, 2, None)
        with pytest.raises(bench.HiloError, match=r"exited \(code 3\)"):
            driver.size(0, 2, None)
    assert "noise on stderr" in log.read_text()


def test_ensure_hilo_venv_needs_the_peer_setup(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"setup\.sh"):
        bench.ensure_hilo_venv(tmp_path / "venv", tmp_path, "python3.11")
    exe = tmp_path / "venv" / "bin" / "python"
    exe.parent.mkdir(parents=True)
    exe.write_text("")
    assert bench.ensure_hilo_venv(tmp_path / "venv", tmp_path, "python3.11") == exe


def test_bayes_data_rejects_a_folder_without_data(tmp_path):
    with pytest.raises(FileNotFoundError, match="--run"):
        bench.bayes_data(tmp_path, 0)


# -- the timing study's hook the benchmark uses --------------------------------------------
def test_run_bayes_step_times_match_its_summary():
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig

    cfg = CaseStudyConfig()
    cfg = cfg.replace(
        mpc=cfg.mpc.replace(solver=cfg.mpc.solver.replace(jit=False)),
        timing=cfg.timing.replace(steps=3),
    )
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(800, 1200, 12), rng.uniform(50, 150, 12)])
    Y = np.column_stack([rng.normal(4.0, 3.0, 12), rng.normal(-20.0, 13.0, 12)])
    task = {"group": "gp", "order": 0, "requested": 12, "X": X, "Y": Y, "seed": 0}
    entry = bench.run_bayes(task, cfg, "rti")
    assert len(entry["step_ms"]) == len(entry["step_cpu_ms"]) == 3 and entry["n_points"] == 12
    assert np.median(entry["step_ms"]) == pytest.approx(entry["median_step_ms"])
