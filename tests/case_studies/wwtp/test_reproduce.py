"""``bayesmpc reproduce``: the stage cache, the report, and the whole quick pipeline."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.reproduce import (
    STAGES,
    directory_lock,
    quick_config,
)
from bayesmpc.io import write_json
from bayesmpc.stages import StageRunner, path_digest, stage_key

RESULT_KEYS = {
    "version",
    "config",
    "seed",
    "stages",
    "data",
    "gp",
    "metrics",
    "closed_loop",
    "timing",
}
FIGURES = ("calibration", "std_heatmaps", "step_response", "closed_loop", "timing")


# -- the generic stage runner -------------------------------------------------------------
def _writer(path: Path, text: str, calls: list[str]):
    def fn() -> None:
        calls.append(text)
        path.write_text(text)

    return fn


def test_stage_runs_once_then_is_cached(tmp_path: Path) -> None:
    calls: list[str] = []
    runner = StageRunner(tmp_path)
    first = runner.run("a", {"x": 1}, _writer(tmp_path / "a.txt", "1", calls), outputs=["a.txt"])
    second = runner.run("a", {"x": 1}, _writer(tmp_path / "a.txt", "1", calls), outputs=["a.txt"])
    assert calls == ["1"]
    assert not first.cached and second.cached and first.key == second.key
    assert second.seconds == pytest.approx(first.seconds)
    record = json.loads((tmp_path / "stages" / "a.json").read_text())
    assert record["key"] == first.key and record["cached"] is True
    assert record["settings"] == {"x": 1}


def test_stage_reruns_on_new_settings_input_or_missing_output(tmp_path: Path) -> None:
    calls: list[str] = []
    src = tmp_path / "input.txt"
    src.write_text("v1")
    runner = StageRunner(tmp_path)

    def run(settings: dict) -> bool:
        fn = _writer(tmp_path / "out.txt", "o", calls)
        return runner.run("b", settings, fn, inputs=[src], outputs=["out.txt"]).cached

    assert not run({"x": 1})
    assert run({"x": 1})
    assert not run({"x": 2})  # settings changed
    src.write_text("v2")
    assert not run({"x": 2})  # input content changed
    (tmp_path / "out.txt").unlink()
    assert not run({"x": 2})  # output missing
    assert run({"x": 2}) and len(calls) == 4


def test_failed_stage_leaves_no_record(tmp_path: Path) -> None:
    runner = StageRunner(tmp_path)
    runner.run("c", {}, _writer(tmp_path / "c.txt", "ok", []), outputs=["c.txt"])

    def boom() -> None:
        raise KeyboardInterrupt  # as if killed mid-stage

    with pytest.raises(KeyboardInterrupt):
        runner.run("c", {"changed": True}, boom, outputs=["c.txt"])
    # The stale record is gone, so reverting the settings recomputes (outputs may be partial).
    assert not (tmp_path / "stages" / "c.json").exists()
    assert not runner.run("c", {}, _writer(tmp_path / "c.txt", "ok", []), outputs=["c.txt"]).cached


def test_stage_must_write_its_outputs(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"without writing .*missing\.txt"):
        StageRunner(tmp_path).run("d", {}, lambda: None, outputs=["missing.txt"])
    assert not (tmp_path / "stages" / "d.json").exists()


def test_keys_hash_content_and_ignore_hidden_files(tmp_path: Path) -> None:
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "w.npz").write_bytes(b"abc")
    before = path_digest(folder)
    (folder / ".w.npz.123.tmp").write_bytes(b"partial")
    assert path_digest(folder) == before
    (folder / "w.npz").write_bytes(b"abd")
    assert path_digest(folder) != before
    assert stage_key("s", {"a": 1, "b": 2}, ["k"]) == stage_key("s", {"b": 2, "a": 1}, ["k"])
    assert stage_key("s", {"a": 1}, ["k"]) != stage_key("s", {"a": 1}, ["other"])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        path_digest(tmp_path / "nope")


def test_directory_lock_refuses_a_second_run(tmp_path: Path) -> None:
    from bayesmpc.case_studies.wwtp.reproduce import ReproduceLockedError

    with (
        directory_lock(tmp_path),
        pytest.raises(ReproduceLockedError, match="another"),
        directory_lock(tmp_path),
    ):
        pass
    with directory_lock(tmp_path):  # released again
        pass


# -- configuration ------------------------------------------------------------------------
def test_each_model_depends_on_its_own_training_section() -> None:
    training = CaseStudyConfig().training
    assert set(training.for_kind("bnn")) == {"bnn", "seed", "support_lengthscale"}
    assert set(training.for_kind("gp")) == {"gp", "seed", "support_lengthscale"}
    assert set(training.for_kind("sparse-gp")) == {"sparse_gp", "seed", "support_lengthscale"}
    assert training.for_kind("bnn")["bnn"]["jit"] is False  # the JIT is in the BNN's key
    changed = training.replace(bnn=training.bnn.replace(n_epochs=3))
    assert changed.for_kind("gp") == training.for_kind("gp")
    assert changed.for_kind("bnn") != training.for_kind("bnn")


def test_quick_config_crosses_the_band_start() -> None:
    cfg = quick_config(CaseStudyConfig())
    start = cfg.wwtp.funnel.start_time
    assert cfg.closed_loop.days > start
    assert cfg.timing.steps < CaseStudyConfig().timing.steps
    assert cfg.data.runs < CaseStudyConfig().data.runs
    assert max(cfg.timing.gp_sizes) < max(CaseStudyConfig().timing.gp_sizes)


# -- report from synthetic results --------------------------------------------------------
def _fake_results() -> dict:
    cl_entry = {
        "violations": 3,
        "max_violation": 1.5,
        "cost": 1e6,
        "total_time_s": 2.0,
        "median_step_ms": 5.0,
        "p90_step_ms": 8.0,
        "failures": 0,
        "n_band_steps": 40,
    }
    metric = {
        "rmse": 0.3,
        "nll": 0.5,
        "miscalibration_area": 0.05,
        "coverage_90": 0.9,
        "n_test": 64,
    }
    return {
        "version": "0",
        "config": CaseStudyConfig().to_dict(),
        "seed": 0,
        "stages": {s: {"seconds": 1.0, "cached": False} for s in STAGES[:-1]},
        "data": {"n_points": 100, "n_train": 80, "n_test": 20},
        "gp": {
            o: {
                "n_subset": 30,
                "lengthscales": [1.0, 2.0],
                "signal_variance": 3.0,
                "noise_variance": 0.1,
            }
            for o in ("X", "S")
        },
        "metrics": {k: {"X": metric, "S": metric} for k in ("gp", "bnn")},
        "closed_loop": {"nominal": {**cl_entry, "violations": 7}, "smpc-gp": cl_entry},
        "timing": {},  # the report reads timing.json
    }


def _fake_timing() -> dict:
    def run(median: float) -> dict:
        return {
            "build_s": 1.0,
            "median_step_ms": median,
            "interval_ms": [0.9 * median, 1.1 * median],
            "q25_ms": 0.95 * median,
            "q75_ms": 1.05 * median,
            "fallbacks": 0,
            "failures": 0,
        }

    def entry(n: int, exact: float, linearized: float) -> dict:
        return {
            "n_points": n,
            "fit_s": 0.1,
            "formulations": {"exact": run(exact), "linearized": run(linearized)},
        }

    crossed = {"status": "crossed", "size": 50.0, "interval": [40.0, 60.0], "confidence": 0.95}
    return {
        "settings": {"confidence": 0.95},
        "formulations": ["exact", "linearized"],
        "clock": "cpu",
        "jit": False,
        "window": {"timed_steps": 20, "start_d": 30.0},
        "sparse_n_inducing": 50,
        "gp": [entry(10, 2.0, 2.0), entry(100, 20.0, 10.0)],
        "sparse_gp": [],
        "bnn": entry(80, 10.0, 20.0),
        "crossover": {
            "exact": {**crossed, "fraction": {"crossed": 1.0}},
            "linearized": {
                "status": "not-within-sizes",
                "size": None,
                "interval": [None, None],
                "fraction": {"crossed": 0.0},
            },
        },
    }


def test_report_embeds_figures_and_reads_the_numbers(tmp_path: Path) -> None:
    from bayesmpc.case_studies.wwtp.report import write_report
    from bayesmpc.report.figures import save_figure, styled_figure

    fig, ax = styled_figure()
    ax.plot([0, 1], [0, 1])
    save_figure(fig, tmp_path / "figures" / "timing")
    write_json(tmp_path / "timing.json", _fake_timing())
    html_path, md_path = write_report(tmp_path, _fake_results())
    html = html_path.read_text()
    assert html.count("data:image/png;base64,") == 1 and "<table>" in html
    assert "Most violations: nominal (7 steps" in html
    assert "costs more than the BNN from n ≈ 50 training points on" in html
    assert "95 % bootstrap interval 40–60" in html or "95% bootstrap interval 40–60" in html
    assert "stays cheaper than the BNN up to 100 points: no crossover" in html
    assert (
        "from 10 to 100 training points the exact GP&#x27;s median step goes from 2.0 to 20.0"
        in html
    )
    md = md_path.read_text()
    assert "](figures/timing.png)" in md and "| controller |" in md


# -- the whole pipeline -------------------------------------------------------------------
def _assert_results(out: Path) -> dict:
    results = json.loads((out / "results.json").read_text())
    assert set(results) == RESULT_KEYS
    assert list(results["stages"]) == list(STAGES)
    assert all(set(s) == {"seconds", "cached"} for s in results["stages"].values())
    assert set(results["data"]) == {"n_points", "n_train", "n_test"}
    assert results["data"]["n_train"] + results["data"]["n_test"] == results["data"]["n_points"]
    for o in ("X", "S"):
        g = results["gp"][o]
        assert set(g) == {"n_subset", "lengthscales", "signal_variance", "noise_variance"}
        assert len(g["lengthscales"]) == 2 and 2 <= g["n_subset"] <= results["data"]["n_train"]
    assert results["metrics"] == json.loads((out / "metrics.json").read_text())
    assert results["closed_loop"] == json.loads((out / "closed_loop.json").read_text())
    timing = results["timing"]
    assert set(timing) == {"formulations", "clock", "gp", "sparse_gp", "bnn", "crossover"}
    assert [e["n_points"] for e in timing["gp"]] == [10, 50, 150]
    assert set(timing["crossover"]) == {"exact", "linearized"}
    for e in [*timing["gp"], timing["bnn"]]:
        assert set(e) == {"n_points", "median_step_ms", "interval_ms"}
        assert set(e["median_step_ms"]) == {"exact", "linearized"}
    html = (out / "report.html").read_text()
    pngs = sorted((out / "figures").glob("*.png"))
    assert {p.stem for p in pngs} >= set(FIGURES)
    assert html.count("data:image/png;base64,") == len(pngs)
    assert (out / "report.md").is_file()
    return results


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_quick_reproduce_resumes_after_a_kill(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # 1. Start a quick run in a subprocess and kill it (SIGKILL) once train-gp is recorded.
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bayesmpc.case_studies.wwtp.cli",
            "reproduce",
            "--quick",
            "--quiet",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    marker = out / "stages" / "train-gp.json"
    deadline = time.monotonic() + 900
    while not marker.exists():
        if proc.poll() is not None:
            pytest.fail(f"reproduce exited early: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("train-gp was not recorded within 900 s")
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    finished = {p.stem for p in (out / "stages").glob("*.json")}
    assert {"data", "train-gp"} <= finished and "report" not in finished
    assert not (out / "results.json").exists()

    # 2. Rerun in-process: the finished stages are reused, the rest computed.
    assert main(["reproduce", "--quick", "--quiet", "--out", str(out)]) == 0
    stages = _assert_results(out)["stages"]
    for name in STAGES:
        assert stages[name]["cached"] == (name in finished), name

    # 3. A third run reuses everything.
    tic = time.perf_counter()
    assert main(["reproduce", "--quick", "--quiet", "--out", str(out)]) == 0
    assert all(s["cached"] for s in _assert_results(out)["stages"].values())
    assert time.perf_counter() - tic < 60


def test_reproduce_cli_rejects_a_file_as_out(tmp_path: Path, capsys) -> None:
    target = tmp_path / "file"
    target.write_text("x")
    with pytest.raises(SystemExit):
        main(["reproduce", "--out", str(target)])
    assert "not a directory" in capsys.readouterr().err


def test_reproduce_rejects_a_non_bool_overlap(tmp_path: Path) -> None:
    from bayesmpc.case_studies.wwtp.reproduce import reproduce

    with pytest.raises(TypeError, match="overlap must be a bool or None"):
        reproduce(tmp_path / "run", overlap="yes", progress=False)
    assert not (tmp_path / "run").exists()


def test_results_schema_documents_every_key() -> None:
    doc = (Path(__file__).parents[3] / "docs" / "results-schema.md").read_text()
    for key in [
        *RESULT_KEYS,
        "n_subset",
        "lengthscales",
        "signal_variance",
        "noise_variance",
        "n_points",
        "n_train",
        "n_test",
        "median_step_ms",
        "interval_ms",
        "sparse_gp",
        "crossover",
        "formulations",
        "clock",
    ]:
        assert f"`{key}`" in doc or f'"{key}"' in doc, key
