"""HILO-MPC's stochastic MPC against bayesmpc's smpc-gp, exact GPs of 25, 100 and 200 points.

One run on this machine, the two tools back to back for each GP size n:

- **bayesmpc**: ``smpc-gp`` with one exact GP per output on the first n points of the
  computation-time study's seeded permutation of the training split (its nested random
  subsets, hyperparameters by maximum marginal likelihood: ``plan_tasks`` and
  ``run_task`` of ``bayesmpc.case_studies.wwtp.timing``), the whole closed loop from start-up
  (400 steps, 50 d), on the default closed-loop settings (real-time iteration, linearized
  learned mean, JIT) and again with ``mpc.solver.name = "ipopt"``. Each runs once
  before and once after HILO's steps of the same size (``--bayes-reps``), so a change of
  load shows up as a difference between the two.
- **HILO-MPC 2.1.1**: the peer benchmark ``../shared/peers/hilo/wwtp_hilo.py`` in its own
  venv (made on demand with the peer's ``setup.sh``), driven by ``hilo_driver.py``
  through the peer's own functions, as its ``sizes`` stage: GPs on random subsets of its
  training split with its main GPs' hyperparameters, SMPC with N = 32 and p = 0.99,
  closed loop from the steady state at 30 d, ``--hilo-steps`` steps per size (one step
  takes about 0.3-10 s, hence few).

A step's time is the wall time of the controller's whole step: ``MPC.make_step`` for
bayesmpc, HILO's ``optimize()`` + ``return_prediction()``. The ratio HILO / bayesmpc is
the ratio of the median step times, with bayesmpc's steps from 30 d on (the regime HILO
is timed in; ``whole_loop`` gives all steps), and a seeded bootstrap 95 % interval over
the steps of both. The same ratio of the process's CPU time per step (``cpu_*``) is
recorded too: on a shared machine, waiting for a core inflates a 1 ms step more, in
proportion, than a 1 s one; CPU time leaves the waiting out (not the slowdown from shared
cores and caches). The run prints a table and writes ``benchmarks/results/vs_hilo.json``
atomically after every size (an interrupted run leaves the sizes done; a new run starts
over, since the comparison must come from one run). Run without ``nice``:

    python benchmarks/bench_vs_hilo.py --run RUN --hilo-venv VENV   # 16 min at load 10-13
    python benchmarks/bench_vs_hilo.py --quick                      # smoke test
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.metadata as md
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import IO, Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
DRIVER = Path(__file__).resolve().parent / "hilo_driver.py"
DEFAULT_PEER = ROOT.parent / "shared" / "peers" / "hilo"
TARGETS = {25: 200.0, 200: 3000.0}
"""Issue 13's targets of the ratio HILO / bayesmpc (median step time) by GP size."""
QUICK = {"sizes": (25,), "hilo_steps": 2, "bayes_steps": 260, "bayes_reps": 1}
"""``--quick``: one size, two HILO steps, a loop just past 30 d (the timed regime)."""


class HiloError(RuntimeError):
    """The HILO-MPC side failed (its driver's message or exit is in the text)."""


def cache_folder() -> Path:
    """Where the HILO venv, its data and bayesmpc's generated data set are kept."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "bayesmpc" / "vs_hilo"


# -- parsing and statistics -------------------------------------------------------------
def parse_sizes(text: str) -> tuple[int, ...]:
    """``"25,100,200"`` -> ``(25, 100, 200)``; distinct integers >= 2."""
    try:
        sizes = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--sizes must be comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 2 or len(set(sizes)) != len(sizes):
        raise ValueError(f"--sizes must be distinct integers >= 2, got {text!r}")
    return sizes


def step_stats(ms: Any) -> dict[str, float | int]:
    """Median, p90, spread (quartiles, IQR, min, max) and count of step times (ms)."""
    a = np.asarray(ms, dtype=float)
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError("step times must be a non-empty 1-D sequence of finite ms >= 0")
    q = np.percentile(a, [0, 10, 25, 50, 75, 90, 100])
    return {
        "steps": int(a.size),
        "median_ms": float(q[3]),
        "p90_ms": float(q[5]),
        "p10_ms": float(q[1]),
        "p25_ms": float(q[2]),
        "p75_ms": float(q[4]),
        "iqr_ms": float(q[4] - q[2]),
        "min_ms": float(q[0]),
        "max_ms": float(q[6]),
        "mean_ms": float(a.mean()),
    }


def median_ratio(num_ms: Any, den_ms: Any, n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """median(num) / median(den) and its bootstrap 95 % interval (steps resampled)."""
    num, den = np.asarray(num_ms, float), np.asarray(den_ms, float)
    step_stats(num), step_stats(den)  # validates both
    if np.median(den) <= 0:
        raise ValueError("the denominator's median step time must be > 0")
    rng = np.random.default_rng(seed)
    b_num = np.median(rng.choice(num, size=(n_boot, num.size)), axis=1)
    b_den = np.median(rng.choice(den, size=(n_boot, den.size)), axis=1)
    with np.errstate(divide="ignore"):
        lo, hi = np.percentile(b_num / b_den, [2.5, 97.5])
    return {
        "ratio": float(np.median(num) / np.median(den)),
        "ci95": [float(lo), float(hi)],
        "bootstrap_resamples": n_boot,
    }


def parse_reply(line: str, event: str) -> dict[str, Any]:
    """One protocol line of ``hilo_driver.py``, checked to be the ``event`` expected."""
    try:
        reply = json.loads(line)
    except json.JSONDecodeError:
        raise HiloError(f"the HILO driver sent a line that is not JSON: {line[:200]!r}") from None
    if not isinstance(reply, dict) or "event" not in reply:
        raise HiloError(f"the HILO driver sent {line[:200]!r}; expected an object with 'event'")
    if reply["event"] == "error":
        raise HiloError(f"the HILO driver failed:\n{reply.get('message', '')}")
    if reply["event"] != event:
        raise HiloError(f"the HILO driver sent event {reply['event']!r}, expected {event!r}")
    if event == "size":
        rows = reply.get("rows")
        if not rows:
            raise HiloError(f"the HILO driver timed no step for n = {reply.get('n')}")
        step_stats([r["step_s"] for r in rows])
    return reply


def hilo_summary(reply: dict[str, Any]) -> dict[str, Any]:
    """The record of HILO's steps of one size (``parse_reply(..., "size")``)."""
    rows = reply["rows"]
    ms = [1e3 * r["step_s"] for r in rows]
    return {
        "steps_timed": len(rows),
        "steps_requested": reply["steps_requested"],
        "budget_s": reply["budget_s"],
        "subset": reply["subset"],
        **step_stats(ms),
        "ipopt_median_ms": float(np.median([1e3 * r["ipopt_s"] for r in rows])),
        "iterations_median": float(np.median([r["iters"] for r in rows])),
        "statuses": dict(Counter(str(r["status"]) for r in rows)),
        "gp_setup_s": reply["gp_setup_s"],
        "smpc_setup_s": reply["smpc_setup_s"],
        "load_before": reply["load_before"],
        "load_after": reply["load_after"],
        "cpu": step_stats([1e3 * r["cpu_s"] for r in rows]),
        "t_d": [r["t_d"] for r in rows],
        "step_ms": ms,
        "step_cpu_ms": [1e3 * r["cpu_s"] for r in rows],
    }


def bayes_summary(runs: list[dict[str, Any]], first_step: int) -> dict[str, Any]:
    """The record of one solver's closed loops of one size (``run_task`` entries).

    ``steady`` pools the steps ``k >= first_step`` of every run (all steps if no run
    gets there), ``whole_loop`` every step, ``steady_cpu`` the CPU times of the steady
    steps; ``reps`` gives each run's medians.
    """
    if not runs:
        raise ValueError("runs must hold at least one closed loop")
    steps = [np.asarray(r["step_ms"], float) for r in runs]
    cpu = [np.asarray(r["step_cpu_ms"], float) for r in runs]
    window = first_step if all(s.size > first_step for s in steps) else 0
    return {
        "n_points": runs[0]["n_points"],
        "fit_s": [r["fit_s"] for r in runs],
        "build_s": [r["build_s"] for r in runs],
        "closed_loop_steps": int(steps[0].size),
        "steady_from_step": window,
        "steady": step_stats(np.concatenate([s[window:] for s in steps])),
        "whole_loop": step_stats(np.concatenate(steps)),
        "steady_cpu": step_stats(np.concatenate([c[window:] for c in cpu])),
        "reps": [
            {
                "steady_median_ms": float(np.median(s[window:])),
                "whole_loop_median_ms": float(np.median(s)),
                "failures": r["failures"],
                "violations": r["violations"],
            }
            for s, r in zip(steps, runs, strict=True)
        ],
        "step_ms": [np.round(s, 4).tolist() for s in steps],
        "step_cpu_ms": [np.round(c, 4).tolist() for c in cpu],
    }


def size_record(n: int, hilo: dict[str, Any], bayes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One size: HILO's and each solver's summaries and the ratios HILO / bayesmpc."""
    ratios = {}
    for solver, b in bayes.items():
        w = b["steady_from_step"]
        steady = np.concatenate([np.asarray(s)[w:] for s in b["step_ms"]])
        steady_cpu = np.concatenate([np.asarray(c)[w:] for c in b["step_cpu_ms"]])
        ratios[solver] = {
            "median_steady": median_ratio(hilo["step_ms"], steady),
            "cpu_median_steady": median_ratio(hilo["step_cpu_ms"], steady_cpu),
            "median_whole_loop": median_ratio(hilo["step_ms"], np.concatenate(b["step_ms"])),
            "p90_steady": hilo["p90_ms"] / b["steady"]["p90_ms"],
        }
        target = TARGETS.get(n)
        ratios[solver]["target"] = target
        ratios[solver]["meets_target"] = (
            None if target is None else ratios[solver]["median_steady"]["ratio"] >= target
        )
    return {"n": n, "hilo": hilo, "bayesmpc": bayes, "ratio_hilo_over_bayesmpc": ratios}


def format_table(sizes: list[dict[str, Any]]) -> str:
    """The printed table: median [p90] ms per step, steps timed, ratios with intervals."""
    head = (
        f"{'n':>4} | {'HILO-MPC median [p90] ms':>25} {'steps':>5} | {'bayesmpc':>8} "
        f"{'median [p90] ms':>17} {'steps':>5} | {'HILO/bayesmpc (95% CI)':>24} | "
        f"{'CPU-time ratio':>14} | target"
    )
    lines = [head, "-" * len(head)]
    for rec in sizes:
        h = rec["hilo"]
        for i, (solver, b) in enumerate(rec["bayesmpc"].items()):
            r = rec["ratio_hilo_over_bayesmpc"][solver]
            m, c, s = r["median_steady"], r["cpu_median_steady"], b["steady"]
            left = f"{rec['n']:>4} | {h['median_ms']:>13.1f} [{h['p90_ms']:>9.1f}] {h['steps']:>5}"
            target = ""
            if r["target"] is not None:
                target = f">= {r['target']:g}: {'met' if r['meets_target'] else 'not met'}"
            lines.append(
                f"{left if i == 0 else ' ' * len(left)} | {solver:>8} {s['median_ms']:>7.3f} "
                f"[{s['p90_ms']:>7.3f}] {s['steps']:>5} | {m['ratio']:>7.0f}x "
                f"({m['ci95'][0]:>6.0f}-{m['ci95'][1]:<6.0f}) | {c['ratio']:>13.0f}x | {target}"
            )
    return "\n".join(lines)


def schedule(solvers: tuple[str, ...], reps: int) -> list[str | None]:
    """The order of one size's closed loops: bayesmpc solver names, ``None`` for HILO's.

    HILO's steps sit in the middle: the first ``ceil(reps / 2)`` rounds of bayesmpc
    loops run before them, the rest after, in reverse solver order.
    """
    before = (reps + 1) // 2
    order: list[str | None] = []
    for rep in range(reps):
        if rep == before:
            order.append(None)
        order += solvers if rep < before else solvers[::-1]
    if reps == before:
        order.append(None)
    return order


# -- the two tools ----------------------------------------------------------------------
def ensure_hilo_venv(venv: Path, peer: Path, python: str) -> Path:
    """``venv/bin/python``, creating the venv with ``bash peer/setup.sh`` if it is missing."""
    exe = venv / "bin" / "python"
    if exe.is_file():
        return exe
    setup = peer / "setup.sh"
    if not setup.is_file():
        raise FileNotFoundError(f"--peer {peer}: no setup.sh there")
    print(f"creating the HILO-MPC venv: bash {setup} {venv} {python} (~1 min)", flush=True)
    subprocess.run(["bash", str(setup), str(venv), python], check=True)
    return exe


class HiloDriver:
    """``hilo_driver.py`` running in the HILO venv; one request per GP size."""

    def __init__(self, cmd: list[str], log: Path) -> None:
        self.cmd, self.log_path = cmd, log
        log.parent.mkdir(parents=True, exist_ok=True)
        self._log: IO[str] = log.open("w")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True
        )
        self.ready = self._read("ready")

    def _read(self, event: str) -> dict[str, Any]:
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self._log.flush()
            tail = "\n".join(self.log_path.read_text().splitlines()[-15:])
            raise HiloError(f"the HILO driver exited (code {code}); {self.log_path}:\n{tail}")
        return parse_reply(line, event)

    def size(self, n: int, steps: int, budget_s: float | None) -> dict[str, Any]:
        """HILO's closed loop with GPs of ``n`` points: the driver's ``size`` reply."""
        self.proc.stdin.write(
            json.dumps({"cmd": "size", "n": n, "steps": steps, "budget_s": budget_s}) + "\n"
        )
        self.proc.stdin.flush()
        return self._read("size")

    def close(self) -> None:
        """Ask the driver to quit (kill it after 60 s) and close its pipes and log."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=60)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(OSError):  # a broken pipe to a dead driver
                pipe.close()
        self._log.close()

    def __enter__(self) -> HiloDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bayes_data(run: Path | None, seed: int) -> Path:
    """The data set folder: ``run``, or the default data of ``seed`` generated once."""
    if run is not None:
        if not (run / "dataset.csv").is_file():
            raise FileNotFoundError(f"--run {run} has no dataset.csv (`bayesmpc generate-data`)")
        return run
    folder = cache_folder() / f"bayesmpc-data-seed{seed}"
    if not (folder / "dataset.csv").is_file():
        from bayesmpc.case_studies.wwtp.data import DataSettings, generate_dataset, write_dataset
        from bayesmpc.case_studies.wwtp.plant import WWTPSettings

        table, summary = generate_dataset(WWTPSettings(), DataSettings(), seed=seed)
        write_dataset(folder, table, summary)
    return folder


def bayes_tasks(data: Path, sizes: tuple[int, ...], seed: int, steps: int):
    """The timing study's exact-GP tasks for ``sizes`` (its nested subsets) and config."""
    from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
    from bayesmpc.case_studies.wwtp.timing import plan_tasks

    config = CaseStudyConfig()
    config = config.replace(
        timing=config.timing.replace(gp_sizes=sizes, sparse_sizes=(), bnn=False, steps=steps)
    )
    tasks, n_train = plan_tasks(data, config, seed)
    return {t["requested"]: t for t in tasks}, n_train, config


def run_bayes(task: dict[str, Any], config, solver: str) -> dict[str, Any]:
    """One timed closed loop of the study's task with ``mpc.solver.name = solver``."""
    from bayesmpc.case_studies.wwtp.timing import KIND_OF, model_for_task, timed_closed_loop

    cfg = config.replace(mpc=config.mpc.replace(solver=config.mpc.solver.replace(name=solver)))
    bundle, entry = model_for_task(task, cfg)
    kind = KIND_OF[task["group"]]
    entry.update(
        timed_closed_loop(kind, bundle, cfg, task["seed"], cfg.timing.steps, step_times=True)
    )
    return entry


# -- provenance -------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _git(*args: str) -> str:
    out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    return out.stdout.strip()


def bayes_versions() -> dict[str, Any]:
    """bayesmpc's commit and the versions of its Python and main packages."""
    v: dict[str, Any] = {"python": platform.python_version()}
    for pkg in ("bayesmpc", "casadi", "numpy", "scipy"):
        try:
            v[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            v[pkg] = None
    v["git_commit"] = _git("rev-parse", "HEAD")
    v["git_dirty_files"] = len(_git("status", "--porcelain").splitlines())
    return v


def machine() -> dict[str, Any]:
    out: dict[str, Any] = {"platform": platform.platform(), "cpu_count": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                out["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        out[var] = os.environ.get(var)
    return out


# -- the benchmark ----------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Output: benchmarks/results/vs_hilo.json (see the module doc).",
    )
    p.add_argument(
        "--run",
        type=Path,
        default=None,
        help="bayesmpc run or data folder with dataset.csv (default: generate the default data of --seed once, in the cache)",
    )
    p.add_argument("--sizes", default="25,100,200", help="GP sizes n, comma-separated")
    p.add_argument("--seed", type=int, default=0, help="bayesmpc seed: data, subsets, closed loop")
    p.add_argument("--bayes-steps", type=int, default=400, help="bayesmpc closed-loop steps")
    p.add_argument(
        "--bayes-reps",
        type=int,
        default=2,
        help="bayesmpc closed loops per solver and size, split before and after HILO's",
    )
    p.add_argument(
        "--solvers",
        default="rti,ipopt",
        help="bayesmpc solvers (mpc.solver.name), the first is the default row",
    )
    p.add_argument("--peer", type=Path, default=DEFAULT_PEER, help="the HILO-MPC peer folder")
    p.add_argument(
        "--hilo-venv",
        type=Path,
        default=None,
        help="HILO-MPC venv (made with PEER/setup.sh if missing; default: in the cache)",
    )
    p.add_argument(
        "--hilo-python", default="python3.11", help="Python for a new HILO venv (3.10-3.12)"
    )
    p.add_argument(
        "--hilo-steps", type=int, default=20, help="HILO closed-loop steps timed per size"
    )
    p.add_argument(
        "--hilo-budget",
        type=float,
        default=180.0,
        help="seconds of HILO closed loop per size at most (0: no limit; at least one step runs)",
    )
    p.add_argument(
        "--hilo-hyp",
        choices=("peer", "train"),
        default="peer",
        help="HILO GP hyperparameters: peer (PEER/results.json, checked on the same data) or train (~2 min more)",
    )
    p.add_argument("--hilo-seed", type=int, default=2024, help="the peer's seed")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="result file (default: benchmarks/results/vs_hilo.json; --quick: a temporary file)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: n = 25, 2 HILO steps, one 260-step loop per solver",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    a.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        a.sizes = parse_sizes(a.sizes)
        a.solvers = tuple(s for s in a.solvers.split(",") if s)
        from bayesmpc.control.solvers import check_solver

        if not a.solvers:
            raise ValueError("--solvers must name at least one solver")
        for s in a.solvers:
            check_solver(s)
        for name in ("bayes_steps", "bayes_reps", "hilo_steps"):
            if getattr(a, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
        if a.hilo_budget < 0:
            raise ValueError(f"--hilo-budget must be >= 0 s, got {a.hilo_budget}")
    except ValueError as err:
        p.error(str(err))
    if a.quick:
        for k, v in QUICK.items():
            setattr(a, k, v)
    if a.out is None:
        a.out = (
            (Path(tempfile.gettempdir()) / "vs_hilo_quick.json")
            if a.quick
            else RESULTS / "vs_hilo.json"
        )
    return a


def header(
    a: argparse.Namespace, venv: Path, cmd: list[str], data: Path, n_train: int, config
) -> dict[str, Any]:
    """The record's settings, commands, versions and load before any size is timed."""
    return {
        "benchmark": "HILO-MPC 2.1.1 SMPC (peer) against bayesmpc smpc-gp, exact GPs, one run",
        "complete": False,
        "quick": a.quick,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "commands": {
            "benchmark": shlex.join(["python", "benchmarks/bench_vs_hilo.py", *a.argv]),
            "hilo_venv": shlex.join(["bash", str(a.peer / "setup.sh"), str(venv), a.hilo_python]),
            "hilo_driver": shlex.join(cmd),
        },
        "machine": machine(),
        "load_average_at_start": list(os.getloadavg()),
        "step_time": "wall time of the controller's whole step: bayesmpc MPC.make_step; HILO optimize() + return_prediction()",
        "ratio": "median HILO step / median bayesmpc step from 30 d on (median_steady; the regime HILO runs in), whole closed loop for reference (median_whole_loop); 95 % bootstrap interval over the steps",
        "targets": {str(k): v for k, v in TARGETS.items()},
        "bayesmpc": {
            "versions": bayes_versions(),
            "data": str(data),
            "dataset_sha256": _sha256(data / "dataset.csv"),
            "n_train": n_train,
            "seed": a.seed,
            "gp": "exact GP per output on the first n points of the timing study's permutation of the train split; hyperparameters by max. marginal likelihood, noise variances of the case study",
            "gp_restarts": config.timing.gp_restarts,
            "controller": "smpc-gp",
            "closed_loop": config.closed_loop.to_dict(),
            "mpc": config.mpc.to_dict(),
            "solvers": list(a.solvers),
            "solver_rows": "mpc with its solver name replaced by each of solvers",
            "closed_loop_steps": a.bayes_steps,
            "reps_per_solver_and_size": a.bayes_reps,
        },
        "sizes": [],
    }


def main(argv: list[str] | None = None) -> int:
    from tqdm.auto import tqdm

    from bayesmpc.io import write_json

    a = parse_args(argv)
    tic = time.perf_counter()
    venv = a.hilo_venv or cache_folder() / "hilo-venv"
    python = ensure_hilo_venv(venv, a.peer, a.hilo_python)
    data = bayes_data(a.run, a.seed)
    tasks, n_train, config = bayes_tasks(data, a.sizes, a.seed, a.bayes_steps)
    cmd = [
        str(python),
        str(DRIVER),
        "--peer",
        str(a.peer),
        "--cache",
        str(cache_folder()),
        "--seed",
        str(a.hilo_seed),
        "--hyp",
        a.hilo_hyp,
    ]
    record = header(a, venv, cmd, data, n_train, config)
    with HiloDriver(cmd, cache_folder() / "hilo_driver.log") as hilo:
        ready = {k: v for k, v in hilo.ready.items() if k != "event"}
        record["hilo"] = {
            **ready,
            "steps_per_size": a.hilo_steps,
            "budget_s_per_size": a.hilo_budget,
        }
        first_step = round(ready["steady_from_d"] / config.wwtp.dt)
        order = schedule(a.solvers, a.bayes_reps)
        bar = tqdm(
            total=len(a.sizes) * len(order), unit="loop", disable=a.no_progress, desc="vs HILO"
        )
        for n in a.sizes:
            runs: dict[str, list[dict[str, Any]]] = {s: [] for s in a.solvers}
            for solver in order:
                if solver is None:
                    bar.set_postfix_str(f"n={n} HILO-MPC ({a.hilo_steps} steps)")
                    reply = hilo.size(n, a.hilo_steps, a.hilo_budget or None)
                else:
                    bar.set_postfix_str(f"n={n} bayesmpc {solver}")
                    runs[solver].append(run_bayes(tasks[n], config, solver))
                bar.update()
            bayes = {s: bayes_summary(runs[s], first_step) for s in a.solvers}
            record["sizes"].append(size_record(n, hilo_summary(reply), bayes))
            record["sizes"][-1]["load_average_after"] = list(os.getloadavg())
            write_json(a.out, record)
        bar.close()
    record["complete"] = True
    record["load_average_at_end"] = list(os.getloadavg())
    record["wall_s"] = time.perf_counter() - tic
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    write_json(a.out, record)
    print(format_table(record["sizes"]))
    print(
        f"load average (1, 5, 15 min) at start {record['load_average_at_start']}, at end {record['load_average_at_end']}"
    )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
