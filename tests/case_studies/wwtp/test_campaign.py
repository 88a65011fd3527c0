"""Monte Carlo campaigns on Dask: fault tolerance, resume, intervals and input checks."""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from bayesmpc.case_studies.wwtp.campaign import (
    CampaignIncompleteError,
    cached_controller,
    campaign_fingerprint,
    clopper_pearson_interval,
    finished_runs,
    format_summary,
    read_model_files,
    read_runs,
    run_campaign,
    run_key,
    summarize_controller,
    wilson_interval,
)
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.train import TrainingSettings, load_models, train_models
from bayesmpc.learning.multi_output import IndependentOutputs
from bayesmpc.montecarlo import MAX_ROUNDS, RunLog
from tests.case_studies.wwtp.fake_episode import calls, fake_episode

CONTROLLERS = ("nominal", "hybrid-gp")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run directory with a tiny trained GP bundle in run_dir/gp/."""
    out = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(0)
    X = rng.uniform(0.0, 1.0, (15, 2)) * [1000.0, 100.0]
    Y = rng.normal(size=(15, 2))
    train_models(
        None, "gp", out, TrainingSettings(gp=TrainingSettings().gp.replace(n_restarts=1)), X=X, Y=Y
    )
    return out


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _keys(records: list[dict]) -> list[str]:
    return sorted(r["key"] for r in records)


def _expected_keys(runs: int) -> list[str]:
    return sorted(run_key(c, i) for c in CONTROLLERS for i in range(runs))


# ---------------------------------------------------------------- cluster tests


def test_killed_worker_task_is_retried_and_every_run_recorded_once(run_dir, tmp_path):
    work = tmp_path / "work"
    run = Path(tmp_path / "campaign_run")
    run.mkdir()
    shutil.copytree(run_dir / "gp", run / "gp")
    episode = functools.partial(fake_episode, marker_dir=str(work), kill_run=1)

    summary = run_campaign(
        run,
        runs=3,
        controllers=",".join(CONTROLLERS),
        seed=5,
        workers=2,
        progress=False,
        episode_fn=episode,
    )

    assert (work / "killed").exists(), "the fake episode did not kill its worker"
    records = _lines(run / "campaign" / "runs.jsonl")
    assert _keys(records) == _expected_keys(3)  # every run, exactly once
    made = calls(work)
    assert sorted(set(made)) == sorted((c, i) for c in CONTROLLERS for i in range(3))
    retried = [c for c in set(made) if made.count(c) > 1]
    assert any(run == 1 for _, run in retried)  # the killed attempt ran again elsewhere
    # Rescheduled by the scheduler itself (round 0), or, when the killed worker's finished
    # results are lost with it and the client sees them cancelled (seen under load, CI),
    # resubmitted by the client in a later round: either way within MAX_ROUNDS.
    assert all(0 <= r["round"] < MAX_ROUNDS for r in records)
    # results are the deterministic ones, computed with the models shipped by value
    for rec in records:
        expected = fake_episode(rec["controller"], {}, CaseStudyConfig().to_dict(), 5, rec["run"])
        got = rec["result"]
        assert got["cost"] == expected["cost"] and got["violations"] == expected["violations"]
        assert got["models"] == ["gp"]
    assert summary["scheduler"] == "local" and summary["n_workers"] == 2
    assert summary["computed_runs"] == 6 and summary["resumed_runs"] == 0
    for name in CONTROLLERS:
        res = summary["results"][name]
        assert res["n_runs"] == 3 and res["n_steps"] == 120
        k = sum(r["result"]["violations"] for r in records if r["controller"] == name)
        assert res["step_violation_rate"]["k"] == k
    on_disk = json.loads((run / "campaign.json").read_text())
    assert on_disk["results"] == json.loads(json.dumps(summary["results"]))
    for ext in ("png", "svg"):
        assert (run / "campaign" / f"campaign.{ext}").stat().st_size > 0
    assert "hybrid-gp" in format_summary(summary)


def test_rerun_resumes_without_recomputing_on_existing_cluster(run_dir, tmp_path, cluster):
    work = tmp_path / "work"
    episode = functools.partial(fake_episode, marker_dir=str(work))
    config = CaseStudyConfig()
    fingerprint = campaign_fingerprint(config.to_dict(), read_model_files(run_dir).digest, episode)
    runs_file = run_dir / "campaign" / "runs.jsonl"
    runs_file.parent.mkdir(exist_ok=True)
    if runs_file.exists():
        runs_file.unlink()
    lines = []
    for run in (0, 1):
        for name in CONTROLLERS:
            result = fake_episode(name, {}, config.to_dict(), 11, run, sleep_s=0.0)
            rec = {
                "key": run_key(name, run),
                "controller": name,
                "run": run,
                "seed": 11,
                "fingerprint": fingerprint,
                "result": result,
            }
            lines.append(json.dumps(rec))
    other_seed = json.loads(lines[0]) | {"seed": 12, "key": run_key("nominal", 3)}
    stale = json.loads(lines[0]) | {"fingerprint": "older-config", "key": run_key("nominal", 3)}
    text = "\n".join([*lines, lines[0], json.dumps(other_seed), json.dumps(stale)]) + "\n"
    truncated = json.dumps(json.loads(lines[0]) | {"key": run_key("nominal", 2)})
    runs_file.write_text(text + truncated[: len(truncated) // 2])  # crash mid-append

    summary = run_campaign(
        run_dir,
        runs=4,
        controllers=list(CONTROLLERS),
        seed=11,
        workers=1,
        scheduler=cluster.scheduler_address,
        config=config,
        progress=False,
        episode_fn=episode,
    )
    assert calls(work) == sorted((c, i) for c in CONTROLLERS for i in (2, 3))
    assert summary["scheduler"] == cluster.scheduler_address
    assert summary["n_workers"] == 2
    assert summary["computed_runs"] == 4 and summary["resumed_runs"] == 4
    assert summary["stale_records"] == 1 and "not reused" in format_summary(summary)

    # a second rerun finds everything done and computes nothing
    again = run_campaign(
        run_dir,
        runs=4,
        controllers=list(CONTROLLERS),
        seed=11,
        scheduler=cluster.scheduler_address,
        config=config,
        progress=False,
        episode_fn=episode,
    )
    assert again["computed_runs"] == 0 and len(calls(work)) == 4

    records = _lines(runs_file)  # every line parses: the partial tail was cut off
    assert len(records) == 4 + 1 + 1 + 1 + 4
    done = finished_runs(records, 11, fingerprint)
    assert sorted(done) == _expected_keys(4)
    assert all(summary["results"][c]["n_runs"] == 4 for c in CONTROLLERS)


def test_failing_run_raises_incomplete_and_keeps_the_others(run_dir, tmp_path, cluster):
    run = tmp_path / "run"
    shutil.copytree(run_dir / "gp", run / "gp")
    episode = functools.partial(fake_episode, marker_dir=str(tmp_path / "work"), fail_run=1)
    with pytest.raises(CampaignIncompleteError, match=r"1 of 3 runs failed.*fake solver crash"):
        run_campaign(
            run,
            3,
            "nominal",
            seed=0,
            scheduler=cluster.scheduler_address,
            progress=False,
            episode_fn=episode,
        )
    assert _keys(_lines(run / "campaign" / "runs.jsonl")) == ["nominal/0", "nominal/2"]
    assert calls(tmp_path / "work").count(("nominal", 1)) == 1 + 2  # retries=2
    assert not (run / "campaign.json").exists()


def test_campaign_whose_solves_all_failed_is_an_error(run_dir, tmp_path, cluster):
    from bayesmpc.errors import ComputationError

    run = tmp_path / "run"
    shutil.copytree(run_dir / "gp", run / "gp")
    episode = functools.partial(fake_episode, sleep_s=0.0, all_solves_fail=True)
    with pytest.raises(ComputationError, match=r"every one of the 80 MPC solves of .*'nominal'"):
        run_campaign(
            run,
            2,
            "nominal",
            seed=0,
            scheduler=cluster.scheduler_address,
            progress=False,
            episode_fn=episode,
        )
    assert len(_lines(run / "campaign" / "runs.jsonl")) == 2  # the runs are kept
    assert not (run / "campaign.json").exists()


# ------------------------------------------------------------------- run log


def test_read_runs_ignores_partial_last_line_and_runlog_cuts_it(tmp_path):
    path = tmp_path / "runs.jsonl"
    path.write_text('{"key": "a/0"}\n{"key": "a/1"}\n{"key": "a/')
    assert [r["key"] for r in read_runs(path)] == ["a/0", "a/1"]
    with RunLog(path) as log:
        log.append({"key": "a/2", "value": float("nan")})
    assert [r["key"] for r in read_runs(path)] == ["a/0", "a/1", "a/2"]
    assert read_runs(path)[-1]["value"] is None
    assert read_runs(tmp_path / "missing.jsonl") == []


def test_read_runs_rejects_corruption_before_the_last_line(tmp_path):
    path = tmp_path / "runs.jsonl"
    path.write_text('{"key": "a/0"}\n{"key": \n{"key": "a/2"}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_runs(path)


def test_finished_runs_dedupes_and_filters_by_campaign():
    recs = [
        {"key": "a/0", "seed": 1, "fingerprint": "f", "n": 1},
        {"key": "a/0", "seed": 1, "fingerprint": "f", "n": 2},
        {"key": "a/1", "seed": 2, "fingerprint": "f", "n": 3},
        {"key": "a/2", "seed": 1, "fingerprint": "g", "n": 4},
    ]
    assert {k: r["n"] for k, r in finished_runs(recs, 1, "f").items()} == {"a/0": 1}


# -------------------------------------------------------------- worker pieces


def test_models_travel_as_bytes_and_reload(run_dir):
    payload = read_model_files(run_dir)
    assert set(payload.files) == {"gp"} and "model.json" in payload.files["gp"]
    models = load_models(payload.files)
    original = IndependentOutputs.load(run_dir / "gp")
    x = np.array([[500.0, 50.0]])
    np.testing.assert_allclose(models["gp"].predict(x)[0], original.predict(x)[0])
    with pytest.raises(ValueError, match="relative"):
        load_models({"gp": {"../evil.json": b"{}"}})
    with pytest.raises(ValueError, match="unknown model kind"):
        load_models({"../gp": {"model.json": b"{}"}})


def test_cached_controller_builds_once_per_models_and_config():
    built = []

    def build():
        built.append(1)
        return object()

    models_a, models_b, cfg = {}, {}, {"x": 1}
    first = cached_controller("smpc-gp", models_a, cfg, build)
    assert cached_controller("smpc-gp", models_a, dict(cfg), build) is first
    assert len(built) == 1
    cached_controller("smpc-gp", models_b, cfg, build)
    cached_controller("smpc-gp", models_a, {"x": 2}, build)
    cached_controller("nominal", models_a, cfg, build)
    assert len(built) == 4


def test_summarize_controller_counts():
    base = {
        "max_violation": 0.0,
        "cost": 1.0,
        "total_time_s": 2.0,
        "median_step_ms": 3.0,
        "p90_step_ms": 4.0,
        "failures": 0,
        "soft_slack_max": 0.0,
        "n_steps": 100,
    }
    results = [
        base | {"violations": 0},
        base | {"violations": 2, "max_violation": 1.5, "failures": 1, "p90_step_ms": 9.0},
    ]
    s = summarize_controller(results, target=0.01)
    assert s["step_violation_rate"]["k"] == 2 and s["step_violation_rate"]["n"] == 200
    assert s["target"] == 0.01 and s["target_met"] is True  # 1 % <= 1 %
    lo, hi = s["step_violation_rate"]["run_bootstrap"]
    assert lo == 0.0 and hi == 0.02  # resampling the two runs: 0, 1 or 2 % of steps
    assert s["run_violation_rate"]["estimate"] == 0.5
    assert s["max_violation_mg_L"] == {"mean": 0.75, "worst": 1.5}
    assert s["failures"] == 1 and s["runs_with_failures"] == 1
    assert s["step_time_ms"]["p90_worst"] == 9.0
    # the band counts only its own steps when the episode reports them
    s = summarize_controller([base | {"violations": 2, "n_band_steps": 40}], target=0.01)
    assert s["step_violation_rate"]["n"] == 40


# ------------------------------------------------------------------ intervals


@pytest.mark.parametrize(("k", "n"), [(0, 200), (2, 200), (100, 200), (200, 200), (1, 7)])
def test_intervals_match_scipy(k, n):
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(wilson_interval(k, n), (ci.low, ci.high), atol=1e-12)
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    np.testing.assert_allclose(clopper_pearson_interval(k, n), (ci.low, ci.high), atol=1e-12)


def test_interval_known_values():
    assert clopper_pearson_interval(0, 200) == (0.0, pytest.approx(1 - 0.025 ** (1 / 200)))
    lo, hi = wilson_interval(0, 200)
    assert lo == 0.0 and hi == pytest.approx(0.018846, abs=1e-6)
    lo, hi = wilson_interval(100, 200)
    assert lo == pytest.approx(1 - hi) and hi == pytest.approx(0.568639, abs=1e-6)


def test_interval_bad_counts():
    with pytest.raises(ValueError, match="n must be >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="k must be <= n"):
        clopper_pearson_interval(3, 2)


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"runs": 0}, ValueError, "runs must be >= 1"),
        ({"runs": 2.5}, TypeError, "runs must be an integer"),
        ({"workers": 0}, ValueError, "workers must be >= 1"),
        ({"seed": -1}, ValueError, "seed must be >= 0"),
        ({"controllers": "nominal,mystery"}, ValueError, "unknown controller 'mystery'"),
        ({"controllers": ""}, ValueError, "at least one controller"),
        ({"controllers": "smpc-bnn"}, FileNotFoundError, "no trained model"),
        ({"scheduler": ""}, ValueError, "scheduler must be an address"),
    ],
)
def test_bad_input_is_rejected_before_any_cluster_starts(run_dir, kwargs, error, match):
    args = {"runs": 2, "controllers": "nominal", "seed": 0, "workers": 1} | kwargs
    with pytest.raises(error, match=match):
        run_campaign(run_dir, progress=False, episode_fn=fake_episode, **args)


def test_run_dir_without_models_is_rejected(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no trained model\(s\) gp"):
        run_campaign(tmp_path, 2, "nominal,hybrid-gp", seed=0, progress=False)
    with pytest.raises(NotADirectoryError, match="run_dir"):
        run_campaign(tmp_path / "missing", 2, None, seed=0, progress=False)


# ------------------------------------------------------------------ calibration


def test_calibration_bisects_to_the_smallest_gamma_meeting_the_target(run_dir, tmp_path, cluster):
    from bayesmpc.case_studies.wwtp.calibration import (
        CALIBRATION_FILE,
        CalibrationSettings,
        apply_calibration,
        calibrate,
    )
    from bayesmpc.case_studies.wwtp.campaign.runner import cli_main
    from tests.case_studies.wwtp.fake_episode import gamma_episode

    shutil.copytree(run_dir, tmp_path / "run")
    cal = CalibrationSettings(
        seed=5, runs=3, grid=(0.0, 1.0, 2.0), refine=2, bound="estimate", reference=()
    )
    config = CaseStudyConfig().replace(calibration=cal)
    record = calibrate(
        tmp_path / "run",
        ("smpc-gp",),
        config,
        scheduler=cluster.scheduler_address,
        progress=False,
        episode_fn=gamma_episode,
    )
    c = record["controllers"]["smpc-gp"]
    # rate(γ) = 4 % (1 − γ/2): grid 0, 1, 2 → first at 2; bisect 1.5 (meets), 1.25 (not)
    assert c["achieved"] and c["gamma"] == 1.5
    assert [e["gamma"] for e in c["evaluations"]] == [0.0, 1.0, 1.25, 1.5, 2.0]
    assert (tmp_path / "run" / CALIBRATION_FILE).is_file()
    assert (tmp_path / "run" / "calibration" / "tradeoff.png").is_file()
    calibrated, info = apply_calibration(tmp_path / "run", CaseStudyConfig())
    default = calibrated.mpc.backoff_multiplier
    assert calibrated.closed_loop.multiplier("smpc-gp", default) == 1.5
    assert calibrated.closed_loop.multiplier("smpc-bnn", default) == 1.0  # not calibrated
    assert info["seed"] == 5
    # an evaluation campaign refuses the calibration seed
    args = type("Args", (), {})()
    args.run, args.runs, args.controllers, args.seed = tmp_path / "run", 1, "smpc-gp", 5
    args.workers, args.scheduler, args.config, args.quiet = 1, cluster.scheduler_address, None, True
    with pytest.raises(ValueError, match="calibration seed"):
        cli_main(args)


def test_calibration_rejects_controllers_without_back_offs(run_dir):
    from bayesmpc.case_studies.wwtp.calibration import calibrate

    with pytest.raises(ValueError, match="smpc"):
        calibrate(run_dir, ("hybrid-gp",))


def test_campaign_target_follows_the_probability(run_dir, tmp_path, cluster):
    shutil.copytree(run_dir, tmp_path / "run")
    config = CaseStudyConfig()
    config = config.replace(mpc=config.mpc.replace(probability=0.95))
    summary = run_campaign(
        tmp_path / "run",
        2,
        ["nominal"],
        seed=3,
        scheduler=cluster.scheduler_address,
        config=config,
        progress=False,
        episode_fn=fake_episode,
    )
    assert summary["target_violation_rate"] == pytest.approx(0.05)
    assert summary["results"]["nominal"]["target"] == pytest.approx(0.05)


@pytest.mark.slow
def test_real_closed_loop_episode_in_a_campaign(run_dir, tmp_path, cluster):
    """The default episode end to end on the cluster: a short band phase, two runs."""
    shutil.copytree(run_dir, tmp_path / "run")
    config = CaseStudyConfig()
    cl = config.closed_loop.replace(days=31.0)
    config = config.replace(closed_loop=cl, mpc=config.mpc.replace(horizon=8))
    summary = run_campaign(
        tmp_path / "run",
        2,
        ["smpc-gp", "clairvoyant", "smpc-true"],
        seed=4,
        scheduler=cluster.scheduler_address,
        config=config,
        progress=False,
    )
    for name in ("smpc-gp", "clairvoyant", "smpc-true"):
        r = summary["results"][name]
        assert r["n_runs"] == 2 and r["failures"] == 0
        assert r["step_violation_rate"]["n"] == 2 * 9  # t_{k+1} = 30, 30.125, .., 31 d
        d = r["diagnosis"]
        assert d["violations_lower"] + d["violations_upper"] == r["step_violation_rate"]["k"]
    z = summary["results"]["smpc-gp"]["diagnosis"]["z_calibration"]
    assert z["n"] == 18 and 0.0 <= z["coverage_90"] <= 1.0
    assert summary["results"]["clairvoyant"]["diagnosis"]["z_calibration"] == {"n": 0}
    # the perfect-model stochastic MPC propagates the noise: its one-step sigma is recorded
    assert summary["results"]["smpc-true"]["diagnosis"]["z_calibration"]["n"] == 18


def test_references_need_no_trained_model():
    from bayesmpc.case_studies.wwtp.campaign.runner import required_kind

    assert required_kind("smpc-gp") == "gp" and required_kind("hybrid-sparse-gp") == "sparse-gp"
    assert required_kind("nominal") is None
    assert required_kind("clairvoyant") is None and required_kind("smpc-true") is None


def test_run_bootstrap_interval():
    from bayesmpc.montecarlo.intervals import run_bootstrap_interval

    assert run_bootstrap_interval([2, 2, 2], [100, 100, 100]) == (0.02, 0.02)  # no spread
    lo, hi = run_bootstrap_interval([0] * 9 + [50], [100] * 10)  # one bad run of ten
    assert lo == 0.0 and 0.1 < hi < 0.2
    assert run_bootstrap_interval([0], [0]) is None
    with pytest.raises(ValueError, match="counts"):
        run_bootstrap_interval([3], [2])


def test_calibration_without_a_meeting_gamma_keeps_the_smallest_bound():
    from bayesmpc.case_studies.wwtp.calibration import closest_gamma

    evals = [
        {"gamma": 0.0, "bound_value": 0.08},
        {"gamma": 1.0, "bound_value": 0.027},
        {"gamma": 1.5, "bound_value": 0.025},
        {"gamma": 2.0, "bound_value": 0.026},  # the step rate need not fall with gamma
    ]
    assert closest_gamma(evals) == 1.5
    assert (
        closest_gamma([{"gamma": 0.5, "bound_value": None}, {"gamma": 1.0, "bound_value": None}])
        == 1.0
    )


def test_default_episode_keeps_its_fingerprint_across_the_package_move():
    """Campaigns run before the move (as bayesmpc.experiments) stay resumable."""
    from bayesmpc.case_studies.wwtp.campaign import closed_loop_episode

    # campaign_fingerprint({"a": 1}, "models-digest", closed_loop_episode) on commit 8f88cbc
    assert campaign_fingerprint({"a": 1}, "models-digest", closed_loop_episode) == (
        "dbdab84874f77bb0"
    )
    other = functools.partial(fake_episode, marker_dir="x")
    assert campaign_fingerprint({"a": 1}, "models-digest", other) != "dbdab84874f77bb0"
