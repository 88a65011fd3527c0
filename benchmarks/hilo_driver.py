"""HILO-MPC side of ``bench_vs_hilo.py``: a small server run in the HILO-MPC venv.

Runs with the peer's own Python environment (``bash PEER/setup.sh VENV python3.11``),
never imports bayesmpc, and drives the peer benchmark ``PEER/wwtp_hilo.py`` through its
own functions: its data generation (seeded, cached as the peer's ``--data-cache`` npz),
its GPs (HILO ``GP``, fixed hyperparameters of the peer's main GPs) and its
chance-constrained HILO ``SMPC``, closed loop from the steady state at ``--steady-from``
days, exactly as the peer's ``sizes`` stage, plus the process CPU time of each
``optimize()`` call (``cpu_s``). The GP subsets of the peer's sizes
(25, 50, 100, 200, 350) are the peer's own draws; other sizes get their own stream.

Protocol: one JSON object per line. The server writes ``{"event": "ready", ...}`` once,
then answers each command read from stdin:

    {"cmd": "size", "n": 25, "steps": 12, "budget_s": 150}  -> {"event": "size", ...}
    {"cmd": "quit"}                                          -> exits

and ``{"event": "error", "message": ...}`` on a failed command. Everything else that
Python or HILO/IPOPT print goes to stderr, so stdout carries the protocol only.

    VENV/bin/python benchmarks/hilo_driver.py --peer PEER --cache DIR [--hyp peer|train]
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

PEER_SIZES = (25, 50, 100, 200, 350)  # the peer's size study, in its drawing order
OUTPUTS = ("dX", "dS")


def _load_peer(peer: Path):
    """The peer script ``wwtp_hilo.py`` as a module (its ``main`` is not run)."""
    script = peer / "wwtp_hilo.py"
    if not script.is_file():
        raise FileNotFoundError(f"--peer {peer}: no wwtp_hilo.py there")
    spec = importlib.util.spec_from_file_location("wwtp_hilo", script)
    module = importlib.util.module_from_spec(spec)
    sys.modules["wwtp_hilo"] = module  # its data stage pickles its functions to workers
    spec.loader.exec_module(module)
    return module


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class Server:
    """The peer's data, standardization and GP hyperparameters, built once."""

    def __init__(self, args: argparse.Namespace) -> None:
        import numpy as np

        self.np = np
        self.w = w = _load_peer(args.peer)
        self.args = args
        tic = time.perf_counter()
        args.cache.mkdir(parents=True, exist_ok=True)
        cache = args.cache / f"hilo_data_seed{args.seed}.npz"
        if cache.is_file():
            runs, source = w.load_data_cache(str(cache)), f"cache {cache}"
        else:
            runs = w.generate_data(6, 560, 80, args.seed, args.jobs)
            w.save_data_cache(str(cache), runs)
            source = "generated (the peer's data stage: 6 runs x 560 steps, N = 80)"
        ds = w.make_dataset(runs, args.seed, split_seed=args.seed + 1)
        self.zm = w.ZMap(ds)
        self.Ztr = ds["Xs"][ds["train"]]
        self.Ytr = ds["Ys"][ds["train"]]
        data_s = time.perf_counter() - tic
        tic = time.perf_counter()
        self.hyp = self._peer_hyperparameters(ds) if args.hyp == "peer" else self._train(ds)
        rng = np.random.default_rng([args.seed, 3001])
        n_train = self.Ztr.shape[0]
        self.peer_subsets = {
            n: np.sort(rng.choice(n_train, size=min(n, n_train), replace=False)) for n in PEER_SIZES
        }
        self.ready = {
            "event": "ready",
            "versions": w.versions(),
            "peer_script_sha256": _sha256(args.peer / "wwtp_hilo.py"),
            "data_source": source,
            "data_s": data_s,
            "n_train": int(n_train),
            "hyperparameters_source": args.hyp,
            "hyperparameters": {
                k: {"length_scales": v[0], "signal_variance": v[1]} for k, v in self.hyp.items()
            },
            "hyperparameters_s": time.perf_counter() - tic,
            "horizon": args.horizon,
            "steady_from_d": args.steady_from,
            "dt_d": float(w.DT),
            "cc_prob": 0.99,
            "cc_mode": "soft (HILO quadratic slack, weight 1e8)",
        }

    def _peer_hyperparameters(self, ds: dict) -> dict[str, tuple[list[float], float]]:
        """The main GPs' hyperparameters from the peer's results.json, on the same data."""
        res = json.loads((self.args.peer / "results.json").read_text())
        if res["settings"]["seed"] != self.args.seed:
            raise ValueError(
                f"--hyp peer: the peer's results.json has seed {res['settings']['seed']}, "
                f"not {self.args.seed}; use --hyp train"
            )
        np = self.np
        for key, ours in (("feature_mean", ds["mx"]), ("label_std", ds["sy"])):
            if not np.allclose(res["data"][key], ours, rtol=1e-9, atol=0):
                raise ValueError(
                    f"--hyp peer: the data differ from the peer's results.json ({key}); "
                    "use --hyp train"
                )
        out = res["gp"]["outputs"]
        return {
            k: (
                out[k]["hyperparameters"]["SE.length_scales"],
                out[k]["hyperparameters"]["SE.signal_variance"][0],
            )
            for k in OUTPUTS
        }

    def _train(self, ds: dict) -> dict[str, tuple[list[float], float]]:
        """Fit the peer's main GPs (threshold subset, HILO's LML fit; ~2 min, ~2 GB)."""
        keep = self.w.threshold_subset(self.Ztr, 0.2)
        hyp = {}
        for j, lab in enumerate(OUTPUTS):
            _, info = self.w.train_hilo_gp(
                self.Ztr[keep], self.Ytr[keep, j], lab, self.w.NOISE_VAR[lab], solver="ipopt"
            )
            h = info["hyperparameters"]
            hyp[lab] = (h["SE.length_scales"], h["SE.signal_variance"][0])
        return hyp

    def size(self, n: int, steps: int, budget_s: float | None) -> dict[str, Any]:
        """The peer's size-study loop for one GP size; every step's time and status."""
        np, w = self.np, self.w
        if n in self.peer_subsets:
            idx, subset = self.peer_subsets[n], "the peer's size-study draw"
        else:
            rng = np.random.default_rng([self.args.seed, 3002, n])
            idx = np.sort(rng.choice(self.Ztr.shape[0], size=n, replace=False))
            subset = "own seeded draw (not one of the peer's sizes)"
        load_before = os.getloadavg()
        gps, gp_setup = [], []
        for j, lab in enumerate(OUTPUTS):
            gp, info = w.train_hilo_gp(
                self.Ztr[idx], self.Ytr[idx, j], lab, w.NOISE_VAR[lab], fixed_hyp=self.hyp[lab]
            )
            gps.append(gp)
            gp_setup.append(info["setup_s"])
        tic = time.perf_counter()
        smpc = w.build_smpc(gps, self.zm, self.args.horizon, du_fix=True, soft_weight=1e8, p=0.99)
        smpc_setup = time.perf_counter() - tic
        cpu = _cpu_timed(smpc)
        k0 = round(self.args.steady_from / w.DT)
        rows = w.run_smpc_loop(
            smpc,
            self.zm,
            self.args.horizon,
            steps,
            self.args.seed,
            budget_s=budget_s,
            k0=k0,
            x0=w.X_SS,
            segment=f"size{n}",
        )
        keys = ("k", "t_d", "step_s", "ipopt_s", "iters", "status", "viol_lb", "viol_ub")
        return {
            "event": "size",
            "n": len(idx),
            "subset": subset,
            "gp_setup_s": gp_setup,
            "smpc_setup_s": smpc_setup,
            "steps_requested": steps,
            "budget_s": budget_s,
            "rows": [
                {**{k: r[k] for k in keys}, "cpu_s": c} for r, c in zip(rows, cpu, strict=True)
            ],
            "load_before": list(load_before),
            "load_after": list(os.getloadavg()),
        }


def _cpu_timed(smpc) -> list[float]:
    """Make ``smpc.optimize`` append the process CPU time of each call (s) to the list."""
    cpu: list[float] = []
    optimize = smpc.optimize

    def timed(*args, **kwargs):
        tic = time.process_time()
        out = optimize(*args, **kwargs)
        cpu.append(time.process_time() - tic)
        return out

    smpc.optimize = timed
    return cpu


def serve(args: argparse.Namespace) -> int:
    """Answer commands on stdin until ``quit`` or end of input (see the module doc)."""
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything printed (Python or C) goes to stderr, not into the protocol
    sys.stdout = sys.stderr

    def send(obj: dict) -> None:
        protocol.write(json.dumps(obj) + "\n")
        protocol.flush()

    try:
        server = Server(args)
    except Exception:
        send({"event": "error", "message": traceback.format_exc()})
        return 1
    send(server.ready)
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            cmd = json.loads(line)
            if cmd.get("cmd") == "quit":
                break
            if cmd.get("cmd") != "size":
                raise ValueError(f"unknown command {cmd!r}; expected 'size' or 'quit'")
            send(server.size(int(cmd["n"]), int(cmd["steps"]), cmd.get("budget_s")))
        except Exception:
            send({"event": "error", "message": traceback.format_exc()})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer", type=Path, required=True, help="folder of wwtp_hilo.py")
    parser.add_argument("--cache", type=Path, required=True, help="folder for the data npz")
    parser.add_argument("--seed", type=int, default=2024, help="the peer's --seed")
    parser.add_argument(
        "--hyp",
        choices=("peer", "train"),
        default="peer",
        help="GP hyperparameters: peer (the main GPs of PEER/results.json, checked to be "
        "on the same data) or train (fit the peer's main GPs again: ~2 min, ~2 GB)",
    )
    parser.add_argument("--horizon", type=int, default=32, help="SMPC horizon N, steps")
    parser.add_argument("--steady-from", type=float, default=30.0, help="loop start, d")
    parser.add_argument("--jobs", type=int, default=2, help="processes for data generation")
    return serve(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
