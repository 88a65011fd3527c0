"""Bad inputs and faults against a copy of a run directory.

Every case asserts the exit code of ``bayesmpc``, that the one-line message on stderr
names the culprit (flag, file, column, key, ...), that no traceback is printed, and
that every file that existed in the run directory before the command is
byte-identical afterwards. ``docs/reliability.md`` lists the cases in a table.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.errors import (
    EXIT_ARTIFACT,
    EXIT_COMPUTATION,
    EXIT_CONFLICT,
    EXIT_FILESYSTEM,
    EXIT_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_SCHEDULER,
)
from bayesmpc.rundir import LOCK_NAME, run_lock

SMALL = (
    "[training.bnn]\nn_epochs = 2\n[training.sparse_gp]\nn_inducing = 10\n"
    "[training.gp]\nn_restarts = 1\n"
    "[mpc.solver]\njit = false\n"
)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """A tiny run directory: 2 x 6 d of data and all three model kinds (about 10 s)."""
    run = tmp_path_factory.mktemp("faults") / "run"
    cfg = run.parent / "small.toml"
    cfg.write_text(SMALL)
    assert main(["generate-data", "--out", str(run), "--runs", "2", "--days", "6", "--quiet"]) == 0
    assert (
        main(["train", "--data", str(run), "--model", "gp,sparse-gp,bnn", "--config", str(cfg)])
        == 0
    )
    return run


def snapshot(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (the lock file excepted)."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != LOCK_NAME
    }


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``main(argv)`` in-process; argparse's usage errors (SystemExit) give their code."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


# -- helpers that damage a run directory ---------------------------------------------------
def csv_edit(fn: Callable[[list[str]], list[str]]) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        path = run / "dataset.csv"
        lines = path.read_text().splitlines()
        path.write_text("\n".join(fn(lines)) + "\n")

    return apply


def set_cell(row: int, column: str, value: str) -> Callable[[Path], None]:
    def fn(lines: list[str]) -> list[str]:
        header = lines[0].split(",")
        cells = lines[row].split(",")
        cells[header.index(column)] = value
        lines[row] = ",".join(cells)
        return lines

    return csv_edit(fn)


def drop_column(column: str) -> Callable[[Path], None]:
    def fn(lines: list[str]) -> list[str]:
        i = lines[0].split(",").index(column)
        return [",".join(c for j, c in enumerate(line.split(",")) if j != i) for line in lines]

    return csv_edit(fn)


def swap(a: str, b: str) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        tmp = run / "__swap"
        os.rename(run / a, tmp)
        os.rename(run / b, run / a)
        os.rename(tmp, run / b)

    return apply


def swap_outputs(kind: str, suffixes: tuple[str, ...]) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        for suffix in suffixes:
            swap(f"{kind}/output_X{suffix}", f"{kind}/output_S{suffix}")(run)

    return apply


def truncate(rel: str, keep: float = 0.5) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        path = run / rel
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * keep)])

    return apply


def write(rel: str, text: str) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_text(text)

    return apply


def edit_json(rel: str, fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(run: Path) -> None:
        path = run / rel
        data = json.loads(path.read_text())
        fn(data)
        path.write_text(json.dumps(data, indent=2))

    return apply


def rewrite_array(
    kind: str, output: str, value: float, fix_hashes: bool, every: bool = False
) -> Callable[[Path], None]:
    """Set the first entry of the first float array of an output to ``value``.

    With ``fix_hashes`` the header's NPZ hash and the manifest's header hash are
    updated too, so only the finiteness check can catch the damage.
    """

    def apply(run: Path) -> None:
        stem = run / kind / f"output_{output}"
        with np.load(stem.with_suffix(".npz")) as npz:
            arrays = {k: npz[k].copy() for k in npz.files}
        floats = [k for k, v in arrays.items() if v.dtype.kind == "f" and v.size]
        for name in floats if every else floats[:1]:
            arrays[name].flat[0] = value
            if every:
                arrays[name][...] = value
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        stem.with_suffix(".npz").write_bytes(buf.getvalue())
        if fix_hashes:
            header = json.loads(stem.with_suffix(".json").read_text())
            header["npz_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
            stem.with_suffix(".json").write_text(json.dumps(header, indent=2))
            manifest = json.loads((run / kind / "model.json").read_text())
            for entry in manifest["outputs"]:
                if entry["name"] == output:
                    entry["sha256"] = hashlib.sha256(
                        stem.with_suffix(".json").read_bytes()
                    ).hexdigest()
            (run / kind / "model.json").write_text(json.dumps(manifest, indent=2))

    return apply


def edit_header(kind: str, output: str, fn: Callable[[dict], None]) -> Callable[[Path], None]:
    """Edit an output's header and update the manifest's hash of it (a consistent forgery)."""

    def apply(run: Path) -> None:
        edit_json(f"{kind}/output_{output}.json", fn)(run)
        digest = hashlib.sha256((run / kind / f"output_{output}.json").read_bytes()).hexdigest()
        edit_json(
            f"{kind}/model.json",
            lambda m: [e.update(sha256=digest) for e in m["outputs"] if e["name"] == output],
        )(run)

    return apply


def other_features(run: Path) -> None:
    """A consistent GP folder whose model takes the features in another order."""
    for output in "XS":
        edit_header("gp", output, lambda d: d["describes"].update(features=["S", "X"]))(run)
    edit_json("gp/model.json", lambda d: d.update(features=["S", "X"]))(run)


def only_results(run: Path) -> None:
    for p in list(run.iterdir()):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    (run / "results.json").write_text("{}")
    (run / "small.toml").write_text(SMALL)


def config(text: str) -> Callable[[Path], None]:
    return write("bad.toml", text)


def nothing(run: Path) -> None:
    pass


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Fault:
    id: str
    setup: Callable[[Path], None]
    argv: tuple[str, ...]  # "RUN" is replaced by the run directory
    code: int
    needle: str  # must appear in the message


EVAL = ("evaluate", "--run", "RUN")
TRAIN_GP = ("train", "--data", "RUN", "--model", "gp", "--config", "RUN/small.toml")
CFG = ("--config", "RUN/bad.toml")

FAULTS = [
    # -- command-line flags ---------------------------------------------------------------
    Fault(
        "generate-data --seed -1",
        nothing,
        ("generate-data", "--out", "RUN", "--seed", "-1"),
        2,
        "--seed",
    ),
    Fault(
        "closed-loop --seed -1",
        nothing,
        ("closed-loop", "--run", "RUN", "--seed", "-1"),
        2,
        "--seed",
    ),
    Fault(
        "reproduce --seed -1", nothing, ("reproduce", "--out", "RUN", "--seed", "-1"), 2, "--seed"
    ),
    Fault(
        "campaign --seed -1",
        nothing,
        ("campaign", "--run", "RUN", "--runs", "2", "--seed", "-1"),
        2,
        "--seed",
    ),
    Fault("campaign --runs 0", nothing, ("campaign", "--run", "RUN", "--runs", "0"), 2, "--runs"),
    Fault(
        "campaign --workers 0",
        nothing,
        ("campaign", "--run", "RUN", "--runs", "1", "--workers", "0"),
        2,
        "--workers",
    ),
    Fault("reproduce --jobs 0", nothing, ("reproduce", "--out", "RUN", "--jobs", "0"), 2, "--jobs"),
    Fault(
        "closed-loop --days 0", nothing, ("closed-loop", "--run", "RUN", "--days", "0"), 2, "--days"
    ),
    Fault(
        "closed-loop --days nan",
        nothing,
        ("closed-loop", "--run", "RUN", "--days", "nan"),
        2,
        "--days",
    ),
    Fault(
        "generate-data --runs abc",
        nothing,
        ("generate-data", "--out", "RUN", "--runs", "abc"),
        2,
        "--runs",
    ),
    Fault(
        "train --model gp,foo", nothing, ("train", "--data", "RUN", "--model", "gp,foo"), 2, "'foo'"
    ),
    Fault(
        "train --model gp,gp", nothing, ("train", "--data", "RUN", "--model", "gp,gp"), 2, "--model"
    ),
    Fault(
        "closed-loop --controllers bogus",
        nothing,
        ("closed-loop", "--run", "RUN", "--controllers", "nominal,bogus"),
        2,
        "'bogus'",
    ),
    Fault(
        "campaign --scheduler without scheme",
        nothing,
        ("campaign", "--run", "RUN", "--runs", "1", "--scheduler", "localhost"),
        2,
        "--scheduler",
    ),
    Fault(
        "--config missing file",
        nothing,
        ("evaluate", "--run", "RUN", "--config", "RUN/none.toml"),
        2,
        "--config",
    ),
    Fault("--run missing directory", nothing, ("evaluate", "--run", "RUN/none"), 2, "--run"),
    # -- configuration files --------------------------------------------------------------
    Fault(
        "config jit = 'no'",
        config('[mpc.solver]\njit = "no"\n'),
        ("config", "show", *CFG),
        2,
        "mpc.solver.jit",
    ),
    Fault(
        "config key in its old place",
        config("[closed_loop]\njit = false\n"),
        ("config", "show", *CFG),
        2,
        "jit is now [mpc.solver] jit",
    ),
    Fault(
        "config string for a list",
        config('[closed_loop]\ncontrollers = "nominal"\n'),
        ("config", "show", *CFG),
        2,
        "closed_loop.controllers",
    ),
    Fault(
        "config number for a bool",
        config("[timing]\nbnn = 1\n"),
        ("config", "show", *CFG),
        2,
        "timing.bnn",
    ),
    Fault(
        "config bool for an int",
        config("[data]\nruns = true\n"),
        ("generate-data", "--out", "RUN", *CFG),
        2,
        "data.runs",
    ),
    Fault(
        "config float for an int",
        config("[data]\nruns = 2.5\n"),
        ("generate-data", "--out", "RUN", *CFG),
        2,
        "data.runs",
    ),
    Fault(
        "config string in a number list",
        config('[wwtp]\nx_ref = [1000, "a"]\n'),
        ("config", "show", *CFG),
        2,
        "wwtp.x_ref[1]",
    ),
    Fault(
        "config unknown key",
        config("[training]\nbnn_epoch = 3\n"),
        ("train", "--data", "RUN", "--model", "gp", *CFG),
        2,
        "bnn_epoch",
    ),
    Fault(
        "config value out of range",
        config("[closed_loop]\ndays = -3\n"),
        ("closed-loop", "--run", "RUN", *CFG),
        2,
        "days",
    ),
    Fault(
        "config malformed TOML",
        config("[closed_loop\n"),
        ("evaluate", "--run", "RUN", *CFG),
        2,
        "bad.toml",
    ),
    Fault(
        "config section not a table",
        config("closed_loop = 3\n"),
        ("config", "show", *CFG),
        2,
        "closed_loop",
    ),
    # -- dataset.csv ------------------------------------------------------------------------
    Fault("dataset.csv empty", write("dataset.csv", ""), TRAIN_GP, 2, "dataset.csv is empty"),
    Fault("dataset.csv header only", csv_edit(lambda lines: lines[:1]), TRAIN_GP, 2, "no rows"),
    Fault("dataset.csv string in X", set_cell(3, "X", "abc"), TRAIN_GP, 2, "column 'X', row 3"),
    Fault("dataset.csv empty cell", set_cell(5, "d_S", ""), TRAIN_GP, 2, "column 'd_S', row 5"),
    Fault("dataset.csv inf value", set_cell(2, "F", "inf"), TRAIN_GP, 2, "column 'F', row 2"),
    Fault(
        "dataset.csv negative concentration",
        set_cell(4, "S", "-1.5"),
        TRAIN_GP,
        2,
        "column 'S', row 4",
    ),
    Fault(
        "dataset.csv unknown split label",
        set_cell(6, "split", "validation"),
        TRAIN_GP,
        2,
        "column 'split', row 6",
    ),
    Fault(
        "dataset.csv non-integer run", set_cell(2, "run", "0.5"), TRAIN_GP, 2, "column 'run', row 2"
    ),
    Fault("dataset.csv missing column", drop_column("d_S"), TRAIN_GP, 2, "d_S"),
    Fault(
        "dataset.csv truncated",
        csv_edit(lambda lines: lines[:40]),
        TRAIN_GP,
        2,
        "truncated or edited",
    ),
    Fault("dataset.csv half a line", truncate("dataset.csv", 0.5), TRAIN_GP, 2, "dataset.csv"),
    Fault(
        "dataset.csv no test rows",
        csv_edit(lambda ls: [ls[0], *(x.replace(",test", ",train") for x in ls[1:])]),
        EVAL,
        2,
        "'test'",
    ),
    Fault(
        "dataset.json missing",
        lambda run: (run / "dataset.json").unlink(),
        TRAIN_GP,
        2,
        "dataset.json",
    ),
    # -- model files --------------------------------------------------------------------------
    Fault("gp/ and bnn/ swapped", swap("gp", "bnn"), EVAL, 3, "gp/model.json"),
    Fault("gp/ and sparse-gp/ swapped", swap("gp", "sparse-gp"), EVAL, 3, "must hold a 'gp' model"),
    Fault("X and S files swapped", swap_outputs("gp", (".json", ".npz")), EVAL, 3, "output_X.json"),
    Fault("X and S arrays swapped", swap_outputs("bnn", (".npz",)), EVAL, 3, "output_X.npz"),
    Fault("truncated NPZ", truncate("sparse-gp/output_S.npz"), EVAL, 3, "output_S.npz"),
    Fault("NaN parameter", rewrite_array("gp", "X", np.nan, True), EVAL, 3, "non-finite"),
    Fault("inf parameter", rewrite_array("bnn", "S", np.inf, True), EVAL, 3, "output_S.npz"),
    Fault("edited NPZ", rewrite_array("gp", "S", 0.5, False), EVAL, 3, "output_S.npz"),
    Fault(
        "malformed model.json",
        write("bnn/model.json", '{"manifest_version": 2, "outp'),
        EVAL,
        3,
        "bnn/model.json",
    ),
    Fault(
        "model.json without outputs",
        edit_json("gp/model.json", lambda d: d.pop("outputs")),
        EVAL,
        3,
        "outputs",
    ),
    Fault(
        "future format_version",
        edit_header("gp", "X", lambda d: d.update(format_version=999)),
        EVAL,
        3,
        "format_version",
    ),
    Fault(
        "header says another output",
        edit_header("sparse-gp", "X", lambda d: d["describes"].update(output="S")),
        EVAL,
        3,
        "describes output 'S'",
    ),
    Fault(
        "header says other features",
        edit_header("bnn", "S", lambda d: d["describes"].update(features=["S", "X"])),
        EVAL,
        3,
        "describes features",
    ),
    Fault(
        "manifest and headers of other features",
        other_features,
        EVAL,
        3,
        "is used with features ['X', 'S']",
    ),
    Fault(
        "edited output header",
        edit_json("gp/output_S.json", lambda d: d["meta"].update(n_features=3)),
        EVAL,
        3,
        "does not match its manifest",
    ),
    Fault(
        "output header missing",
        lambda run: (run / "bnn/output_S.json").unlink(),
        EVAL,
        3,
        "output_S.json",
    ),
    Fault(
        "unknown kind in manifest",
        edit_json("gp/model.json", lambda d: d["outputs"][0].update(kind="svm")),
        EVAL,
        3,
        "svm",
    ),
    # -- run-directory conflicts --------------------------------------------------------------
    Fault(
        "reproduce over generate-data output",
        nothing,
        ("reproduce", "--quick", "--quiet", "--out", "RUN"),
        4,
        "--force",
    ),
    Fault(
        "reproduce over a foreign results.json",
        only_results,
        ("reproduce", "--quick", "--quiet", "--out", "RUN"),
        4,
        "results.json",
    ),
    # -- scheduler ----------------------------------------------------------------------------
    Fault(
        "dead scheduler",
        nothing,
        (
            "campaign",
            "--run",
            "RUN",
            "--runs",
            "1",
            "--controllers",
            "nominal",
            "--quiet",
            "--scheduler",
            "tcp://127.0.0.1:PORT",
        ),
        7,
        "127.0.0.1",
    ),
]


@pytest.mark.parametrize("fault", FAULTS, ids=[f.id for f in FAULTS])
def test_fault(fault: Fault, pristine: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    shutil.copytree(pristine, run)
    (run / "small.toml").write_text(SMALL)
    fault.setup(run)
    before = snapshot(run)
    argv = [a.replace("RUN", str(run)).replace("PORT", str(free_port())) for a in fault.argv]
    code, err = run_cli(argv, capsys)
    assert code == fault.code, err
    assert fault.needle in err, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    after = snapshot(run)
    assert {k: after.get(k) for k in before} == before


# -- faults that need more than an argument list ------------------------------------------------
@pytest.fixture
def run(pristine: Path, tmp_path: Path) -> Path:
    target = tmp_path / "run"
    shutil.copytree(pristine, target)
    return target


def _small(run: Path) -> Path:
    path = run.parent / "small.toml"
    path.write_text(SMALL)
    return path


def _assert_untouched(run: Path, before: dict[str, str]) -> None:
    after = snapshot(run)
    assert {k: after.get(k) for k in before} == before


def test_fault_locked_run_directory(run: Path, capsys) -> None:
    before = snapshot(run)
    with run_lock(run, "another command"):
        code, err = run_cli(["train", "--data", str(run), "--model", "gp"], capsys)
    assert code == EXIT_CONFLICT and "another bayesmpc command (another command" in err
    _assert_untouched(run, before)


def test_fault_read_only_output_directory(run: Path, capsys, monkeypatch) -> None:
    before = snapshot(run)
    if os.geteuid() == 0:  # root writes anywhere: simulate what a read-only mount reports
        import bayesmpc.rundir

        real = bayesmpc.rundir.os.access
        monkeypatch.setattr(
            bayesmpc.rundir.os, "access", lambda p, m: False if Path(p) == run else real(p, m)
        )
    else:
        run.chmod(0o555)
    try:
        code, err = run_cli(["evaluate", "--run", str(run)], capsys)
    finally:
        run.chmod(0o755)
    assert code == EXIT_FILESYSTEM and f"{run} is not writable" in err
    assert not (run / "metrics.json").exists()
    _assert_untouched(run, before)


def test_fault_read_only_subdirectory(run: Path, capsys, monkeypatch) -> None:
    import bayesmpc.rundir

    (run / "figures").mkdir()
    before = snapshot(run)
    real = bayesmpc.rundir.os.access
    monkeypatch.setattr(
        bayesmpc.rundir.os,
        "access",
        lambda p, m: False if Path(p) == run / "figures" else real(p, m),
    )
    code, err = run_cli(["evaluate", "--run", str(run)], capsys)
    assert code == EXIT_FILESYSTEM and "figures is not writable" in err
    _assert_untouched(run, before)


def test_fault_out_below_a_file(run: Path, capsys) -> None:
    before = snapshot(run)
    code, err = run_cli(["generate-data", "--out", str(run / "dataset.csv" / "sub")], capsys)
    assert code == EXIT_INPUT and "dataset.csv" in err
    _assert_untouched(run, before)


def test_fault_permission_error_mid_command(run: Path, capsys, monkeypatch) -> None:
    import bayesmpc.case_studies.wwtp.evaluate as ev

    def denied(*_a, **_k):
        raise PermissionError(13, "Permission denied", str(run / "metrics.json"))

    monkeypatch.setattr(ev, "evaluate_run", denied)
    before = snapshot(run)
    code, err = run_cli(["evaluate", "--run", str(run)], capsys)
    assert code == EXIT_FILESYSTEM and "Permission denied" in err and "metrics.json" in err
    _assert_untouched(run, before)


def test_fault_disk_full(run: Path, capsys, monkeypatch) -> None:
    import errno

    import bayesmpc.io

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device", str(run / "gp" / "output_X.npz"))

    monkeypatch.setattr(bayesmpc.io, "_atomic_write", full)
    before = snapshot(run)
    code, err = run_cli(["train", "--data", str(run), "--model", "gp"], capsys)
    assert code == EXIT_FILESYSTEM and "No space left" in err and "output_X.npz" in err
    _assert_untouched(run, before)


def test_fault_ctrl_c(run: Path, capsys, monkeypatch) -> None:
    import bayesmpc.case_studies.wwtp.evaluate as ev

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "evaluate_run", interrupted)
    before = snapshot(run)
    code, err = run_cli(["evaluate", "--run", str(run)], capsys)
    assert code == EXIT_INTERRUPTED and "interrupted" in err and "Traceback" not in err
    _assert_untouched(run, before)


def test_fault_internal_error_and_debug(run: Path, capsys, monkeypatch) -> None:
    import bayesmpc.case_studies.wwtp.evaluate as ev

    def bug(*_a, **_k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(ev, "evaluate_run", bug)
    code, err = run_cli(["evaluate", "--run", str(run)], capsys)
    assert code == EXIT_INTERNAL and "internal error ZeroDivisionError" in err
    assert "--debug" in err and "Traceback" not in err
    before = snapshot(run)
    code, err = run_cli(["evaluate", "--run", str(run), "--debug"], capsys)
    assert code == EXIT_INTERNAL and "Traceback" in err
    code, err = run_cli(["--debug", "evaluate", "--run", str(run)], capsys)
    assert code == EXIT_INTERNAL and "Traceback" in err
    _assert_untouched(run, before)


def test_fault_every_solve_failed(run: Path, capsys) -> None:
    """Huge (finite) BNN parameters: every solve fails; an error, not "0 violations"."""
    for output in ("X", "S"):
        rewrite_array("bnn", output, 1e20, True, every=True)(run)
    before = snapshot(run)
    argv = ["closed-loop", "--run", str(run), "--controllers", "hybrid-bnn", "--days", "0.5"]
    argv += ["--config", str(_small(run))]
    code, err = run_cli([*argv, "--quiet"], capsys)
    assert code == EXIT_COMPUTATION and "hybrid-bnn" in err and "every one of" in err
    assert not (run / "closed_loop.json").exists()
    _assert_untouched(run, before)


def test_fault_cases_are_at_least_40() -> None:
    extra = [name for name in globals() if name.startswith("test_fault_") and "40" not in name]
    assert len(FAULTS) + len(extra) >= 40


# -- commands never destroy what they did not make -----------------------------------------------
def test_train_with_a_bad_model_name_keeps_the_old_model(run: Path, capsys) -> None:
    before = snapshot(run / "gp")
    code, _ = run_cli(["train", "--data", str(run), "--model", "gp,foo"], capsys)
    assert code == EXIT_INPUT and snapshot(run / "gp") == before


def test_outputs_get_the_umask_mode(run: Path) -> None:
    from bayesmpc.io import write_json

    old = os.umask(0o022)
    try:
        write_json(run / "shared.json", {"a": 1})
    finally:
        os.umask(old)
    assert (run / "shared.json").stat().st_mode & 0o777 == 0o644
    mask = os.umask(0o022)
    os.umask(mask)
    for path in (run / "gp", run / "gp" / "output_X.npz", run / "dataset.csv"):
        want = (0o777 if path.is_dir() else 0o666) & ~mask
        assert path.stat().st_mode & 0o777 == want, path


def test_partial_closed_loop_merges_and_other_settings_go_beside(run: Path, capsys) -> None:
    base = ["closed-loop", "--run", str(run), "--quiet", "--config", str(_small(run))]
    base += ["--days", "0.5"]
    assert run_cli([*base, "--controllers", "nominal,hybrid-gp"], capsys)[0] == 0
    full = json.loads((run / "closed_loop.json").read_text())
    assert list(full) == ["nominal", "hybrid-gp"]
    # Fewer controllers, same settings: merged, the other controller kept as it was.
    assert run_cli([*base, "--controllers", "nominal"], capsys)[0] == 0
    merged = json.loads((run / "closed_loop.json").read_text())
    assert list(merged) == ["nominal", "hybrid-gp"] and merged["hybrid-gp"] == full["hybrid-gp"]
    # Fewer controllers, other settings (and a loop that ends before the band starts):
    # written beside, closed_loop.json untouched.
    before = (run / "closed_loop.json").read_bytes()
    code, err = run_cli(
        [*base[:-2], "--days", "0.25", "--controllers", "nominal"],
        capsys,
    )
    assert code == 0, err
    assert (run / "closed_loop.json").read_bytes() == before
    beside = sorted(run.glob("closed_loop-*.json"))
    assert len(beside) == 1 and list(json.loads(beside[0].read_text())) == ["nominal"]
    assert (run / "figures" / f"{beside[0].stem}.png").is_file()


def test_scheduler_probe_is_fast(monkeypatch) -> None:
    import time

    from bayesmpc.errors import SchedulerUnreachableError
    from bayesmpc.montecarlo.engine import _probe_scheduler

    tic = time.perf_counter()
    with pytest.raises(SchedulerUnreachableError, match=r"127\.0\.0\.1"):
        _probe_scheduler(f"tcp://127.0.0.1:{free_port()}")
    assert time.perf_counter() - tic < 5
    with contextlib.suppress(SchedulerUnreachableError):
        _probe_scheduler("inproc://whatever")  # other schemes are left to Dask
    assert EXIT_SCHEDULER == 7 and EXIT_ARTIFACT == 3


def test_reliability_doc_lists_every_fault() -> None:
    doc = (Path(__file__).parents[1] / "docs" / "reliability.md").read_text()
    for fault in FAULTS:
        assert f"| {fault.id} |" in doc, fault.id
    from bayesmpc.errors import EXIT_CODES

    for code in EXIT_CODES:
        assert f"\n| {code} |" in doc, code


def test_temporary_files_live_in_one_folder_and_are_pruned(tmp_path: Path, monkeypatch) -> None:
    import subprocess
    import sys
    import tempfile

    from bayesmpc.case_studies.wwtp.cli import _scoped_tempdir

    monkeypatch.setenv("BAYESMPC_TMP", str(tmp_path))
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        check=True,
        capture_output=True,
        text=True,
    )
    stale = tmp_path / f"run-{int(dead.stdout)}-abc" / "bayesmpc_jit_x"
    stale.mkdir(parents=True)
    with _scoped_tempdir():
        inside = Path(tempfile.mkdtemp(prefix="bayesmpc_jit_"))
        assert inside.parent.parent == tmp_path and os.environ["TMPDIR"] == str(inside.parent)
    assert not stale.parent.exists()  # the ended command's folder is gone
    assert inside.exists()  # this process's folder stays until it has ended


def test_format_1_model_files_still_load(run: Path) -> None:
    """Files written before the self-describing format load (kind and arrays checked)."""
    from bayesmpc.learning.multi_output import IndependentOutputs

    new = IndependentOutputs.load(run / "gp")
    for output in "XS":
        header = json.loads((run / "gp" / f"output_{output}.json").read_text())
        header["format_version"] = 1
        del header["describes"], header["npz_sha256"]
        (run / "gp" / f"output_{output}.json").write_text(json.dumps(header))
    manifest = json.loads((run / "gp" / "model.json").read_text())
    manifest = {
        "manifest_version": 1,
        "outputs": [{k: e[k] for k in ("name", "kind", "file")} for e in manifest["outputs"]],
    }
    (run / "gp" / "model.json").write_text(json.dumps(manifest))
    old = IndependentOutputs.load(run / "gp")
    X = np.array([[1000.0, 100.0], [900.0, 120.0]])
    np.testing.assert_array_equal(old.predict(X)[0], new.predict(X)[0])
    # ... and a format 1 BNN in the gp/ folder is still refused by its kind.
    shutil.rmtree(run / "bnn")
    shutil.copytree(run / "gp", run / "bnn")
    from bayesmpc.errors import ArtifactError

    with pytest.raises(ArtifactError, match="must hold a 'bnn' model"):
        IndependentOutputs.load(run / "bnn")


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_fault_signal_during_generate_data(run: Path, signame: str, tmp_path: Path) -> None:
    """Ctrl-C or ``kill`` in the middle of the work: exit 130, one line, nothing changed."""
    import signal
    import subprocess
    import sys
    import time

    before = snapshot(run)
    env = {**os.environ, "BAYESMPC_TMP": str(tmp_path / "tmp")}

    def default_signals() -> None:
        # a test run started in the background (``cmd &`` in a script) ignores SIGINT, and
        # the child would inherit that; a user's terminal delivers it
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bayesmpc.case_studies.wwtp.cli",
            "generate-data",
            "--out",
            str(run),
            "--quiet",
        ],
        stderr=subprocess.PIPE,
        env=env,
        preexec_fn=default_signals,
    )
    try:
        lock = run / LOCK_NAME
        deadline = time.monotonic() + 600  # a loaded machine starts slowly
        while b"generate-data" not in (lock.read_bytes() if lock.exists() else b""):
            assert proc.poll() is None and time.monotonic() < deadline, "did not start"
            time.sleep(0.1)
        time.sleep(1.0)  # inside the simulation (IPOPT catches a plain KeyboardInterrupt)
        proc.send_signal(getattr(signal, signame))
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = err.decode()
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert "interrupted" in err and "Traceback" not in err
    _assert_untouched(run, before)
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]
