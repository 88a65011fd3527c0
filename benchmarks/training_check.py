"""Same trained models before and after the per-model settings (issue 12, item 3).

Fits the case study's three model kinds with the default training settings on the data
set of ``--data`` (the default one: ``bayesmpc generate-data --out DIR``, seed 0; its
``dataset.csv`` SHA-256 is recorded) and records under ``--phase``
(``before`` or ``after``) in benchmarks/results/training_check.json, per kind and
output, a SHA-256 of the fitted model: every array of its model file and every fitted
number of its header (not the training time, a measurement of the machine, nor the
recorded constructor settings, whose format changed). Once both phases are recorded it
adds ``identical``: whether every digest agrees. Run:

    PYTHONPATH=/work/main/src nice -n 10 python benchmarks/training_check.py --data DIR --phase before
    PYTHONPATH=src nice -n 10 python benchmarks/training_check.py --data DIR --phase after
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from refactor_check import code_commit  # the same record of the code that ran
from tqdm.auto import tqdm

from bayesmpc.case_studies.wwtp.train import TrainingSettings, fit_models
from bayesmpc.io import read_json, sha256_file, to_jsonable, write_json

RESULT = Path(__file__).resolve().parent / "results" / "training_check.json"
KINDS = ("gp", "sparse-gp", "bnn")
NOT_COMPARED = ("fit_seconds", "settings", "state_version")
"""Header entries that are not fitted numbers: the training time and the settings record."""


def model_digest(model: Any) -> str:
    """SHA-256 of a fitted regressor's arrays (float64 bytes) and fitted header numbers."""
    meta, arrays = model._state()
    h = hashlib.sha256()
    for name in sorted(arrays):
        h.update(name.encode() + b"\0")
        h.update(np.ascontiguousarray(arrays[name], dtype=np.float64).tobytes())
    fitted = {k: v for k, v in meta.items() if k not in NOT_COMPARED}
    h.update(json.dumps(to_jsonable(fitted), sort_keys=True).encode())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="data set directory")
    p.add_argument("--phase", choices=("before", "after"), required=True)
    args = p.parse_args(argv)
    record = read_json(RESULT) if RESULT.is_file() else {}
    digests: dict[str, dict[str, str]] = {}
    seconds: dict[str, float] = {}
    for kind in tqdm(KINDS, desc="training", unit="kind"):
        tic = time.perf_counter()
        bundle, _ = fit_models(args.data, kind, TrainingSettings())
        seconds[kind] = time.perf_counter() - tic
        digests[kind] = {
            name: model_digest(m)
            for name, m in zip(bundle.output_names, bundle.models, strict=True)
        }
        print(f"{args.phase} {kind}: {digests[kind]} ({seconds[kind]:.1f} s)", flush=True)
    record[args.phase] = {
        "code": code_commit(),
        "dataset_sha256": sha256_file(args.data / "dataset.csv"),
        "digests": digests,
        "train_seconds": seconds,
    }
    if "before" in record and "after" in record:
        record["identical"] = record["before"]["digests"] == record["after"]["digests"]
        print(f"identical: {record['identical']}")
    write_json(RESULT, record)
    print(f"wrote {RESULT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
