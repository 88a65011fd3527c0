"""The generic Monte Carlo engine: results, run log, resume, and every documented error."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

import bayesmpc
from bayesmpc.errors import SchedulerUnreachableError
from bayesmpc.montecarlo import MonteCarloIncompleteError, read_runs, run_monte_carlo, task_key
from tests.montecarlo.episodes import calls, echo_case, noisy_mean


@pytest.fixture(scope="module")
def cluster():
    """An existing cluster, reached by its scheduler address like a remote one."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as local:
        yield local


def _expected(seed: int, task: int, n: int = 5) -> float:
    return float(np.mean(np.random.default_rng([seed, task]).standard_normal(n)))


def _run(tasks, out, cluster, **kwargs):
    return run_monte_carlo(
        noisy_mean, tasks, out, scheduler=cluster.scheduler_address, progress=False, **kwargs
    )


def test_runs_every_task_once_and_resumes(tmp_path, cluster):
    out, marks = tmp_path / "mc" / "runs.jsonl", tmp_path / "calls"
    params = {"n": 5, "marker_dir": str(marks)}
    run = bayesmpc.run_monte_carlo(
        noisy_mean,
        range(6),
        out,
        seed=3,
        params=params,
        scheduler=cluster.scheduler_address,
        progress=False,
    )
    assert run.computed == 6 and run.resumed == 0 and run.n_workers == 2
    assert run.scheduler == cluster.scheduler_address
    assert list(run.records) == [str(i) for i in range(6)]  # task order
    for i, result in enumerate(run.results()):
        assert result["mean"] == pytest.approx(_expected(3, i), abs=1e-15)
        assert result["nan"] is None and len(result["x0"]) == 2  # NaN and arrays made JSON
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and {json.loads(line)["run"] for line in lines} == set(range(6))
    assert calls(marks) == list(range(6))

    # two lines lost and a crash mid-append: only the two missing tasks run again
    missing = {json.loads(line)["run"] for line in lines[4:]}
    out.write_text("\n".join(lines[:4]) + "\n" + lines[4][: len(lines[4]) // 2])
    again = _run(range(6), out, cluster, seed=3, params=params)
    assert again.computed == 2 and again.resumed == 4
    assert calls(marks) == sorted([*range(6), *missing])
    assert len(read_runs(out)) == 6  # the partial line was cut off before appending
    assert again.results() == run.results()

    # nothing left to do: no cluster is started
    done = run_monte_carlo(noisy_mean, range(6), out, seed=3, params=params, progress=False)
    assert done.computed == 0 and done.n_workers == 0 and done.scheduler == "local"
    assert calls(marks) == sorted([*range(6), *missing])

    # other parameters are another run: nothing reused, the old records counted as stale
    other = _run(range(2), out, cluster, seed=3, params={"n": 7})
    assert other.computed == 2 and other.stale == 6
    assert other.results()[1]["mean"] == pytest.approx(_expected(3, 1, n=7), abs=1e-15)


def test_mapping_tasks_on_the_default_local_cluster(tmp_path):
    tasks = [{"case": "a", "run": 0}, {"case": "b", "run": 0}]
    run = run_monte_carlo(echo_case, tasks, tmp_path / "runs.jsonl", seed=4, workers=1)
    assert list(run.records) == ["a/0", "b/0"] and run.scheduler == "local"
    assert run.records["b/0"]["result"] == {"case": "b", "seed": 4}
    rec = read_runs(tmp_path / "runs.jsonl")[0]
    assert rec["case"] in ("a", "b") and rec["run"] == 0 and rec["round"] == 0


def test_failing_task_raises_incomplete_and_keeps_the_others(tmp_path, cluster):
    out, marks = tmp_path / "runs.jsonl", tmp_path / "calls"
    params = {"n": 2, "fail": 1, "not_a_dict": 2, "marker_dir": str(marks)}
    with pytest.raises(MonteCarloIncompleteError, match=r"2 of 4 runs failed") as info:
        _run(range(4), out, cluster, params=params)
    assert "episode 1 broke" in str(info.value) or "expected a dict" in str(info.value)
    assert sorted(r["run"] for r in read_runs(out)) == [0, 3]
    assert calls(marks).count(1) == 1 + 2  # retries=2, then not resubmitted
    # a rerun retries only the failed tasks; the finished ones are resumed
    with pytest.raises(MonteCarloIncompleteError, match=r"2 of 4 runs failed"):
        _run(range(4), out, cluster, params=params)
    assert calls(marks).count(0) == 1 and calls(marks).count(3) == 1
    assert calls(marks).count(1) == 2 * 3


def test_not_a_dict_is_named(tmp_path, cluster):
    with pytest.raises(MonteCarloIncompleteError, match="returned list, expected a dict"):
        _run([2], tmp_path / "runs.jsonl", cluster, params={"n": 1, "not_a_dict": 2})


def test_task_key():
    assert task_key(7) == "7"
    assert task_key({"controller": "smpc-gp", "run": 3}) == "smpc-gp/3"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"episode": 3}, TypeError, "episode must be a function"),
        ({"episode": lambda t, s, p: {}}, TypeError, "module-level function"),
        ({"tasks": []}, ValueError, "at least one task"),
        ({"tasks": "abc"}, TypeError, "sequence of tasks"),
        ({"tasks": [1, 1]}, ValueError, "unique keys; '1' appears twice"),
        ({"tasks": [{"run": 1}, 1]}, ValueError, "unique keys"),
        ({"tasks": [1.5]}, TypeError, "run indices"),
        ({"tasks": [-1]}, ValueError, "task must be >= 0"),
        ({"tasks": [{}]}, ValueError, "at least one field"),
        ({"tasks": [{"seed": 1}]}, ValueError, "task field 'seed'"),
        ({"tasks": [{"run": 0.5}]}, TypeError, "string or an integer"),
        ({"workers": 0}, ValueError, "workers must be >= 1"),
        ({"seed": -1}, ValueError, "seed must be >= 0"),
        ({"seed": 1.0}, TypeError, "seed must be an integer"),
        ({"scheduler": " "}, ValueError, "scheduler must be an address"),
        ({"params": {"n": object()}}, TypeError, "params must be JSON-ready"),
    ],
)
def test_bad_input_is_rejected_before_any_cluster_starts(tmp_path, kwargs, error, match):
    args = {"episode": noisy_mean, "tasks": range(2), "params": {"n": 1}} | kwargs
    with pytest.raises(error, match=match):
        run_monte_carlo(
            args.pop("episode"), args.pop("tasks"), tmp_path / "runs.jsonl", progress=False, **args
        )
    assert not (tmp_path / "runs.jsonl").exists()


def test_nested_function_is_rejected(tmp_path):
    def episode(task, seed, params):
        return {}

    with pytest.raises(TypeError, match="module-level function"):
        run_monte_carlo(episode, [0], tmp_path / "runs.jsonl")


def test_corrupt_run_log_is_named(tmp_path):
    out = tmp_path / "runs.jsonl"
    out.write_text('{"key": "0"}\n{"key": \n{"key": "2"}\n')
    with pytest.raises(ValueError, match="line 2"):
        run_monte_carlo(noisy_mean, [0], out, params={"n": 1}, progress=False)


def test_unreachable_scheduler(tmp_path):
    with pytest.raises(SchedulerUnreachableError, match=r"127\.0\.0\.1"):
        run_monte_carlo(
            noisy_mean,
            [0],
            tmp_path / "runs.jsonl",
            params={"n": 1},
            scheduler=f"tcp://127.0.0.1:{_free_port()}",
            progress=False,
        )
