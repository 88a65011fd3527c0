"""``reproduce`` never reuses a damaged output: every kind of cached output is truncated,
swapped or edited, and the rerun recomputes the stage (keeping the damaged file under
``stages/replaced/``) or refuses, naming the file.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from bayesmpc.case_studies.wwtp.cli import main
from bayesmpc.errors import EXIT_CONFLICT

QUICK = ["reproduce", "--quick", "--quiet", "--out"]


def _reproduce(out: Path) -> dict:
    assert main([*QUICK, str(out)]) == 0
    return json.loads((out / "results.json").read_text())


def _computed(results: dict) -> set[str]:
    return {name for name, s in results["stages"].items() if not s["cached"]}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _replaced(out: Path, stage: str) -> list[Path]:
    return sorted((out / "stages" / "replaced").glob(f"{stage}-*"))


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_reproduce_recomputes_or_refuses_every_damaged_output(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    first = _reproduce(out)
    assert _computed(first) == set(first["stages"])
    dataset = _digest(out / "dataset.csv")
    controllers = list(first["closed_loop"])

    # 1. Outputs of five stages damaged; every stage key is unchanged, so only the
    #    output hashes can tell. Truncate, edit, delete an entry, truncate, edit.
    (out / "dataset.csv").write_bytes((out / "dataset.csv").read_bytes()[:1000])
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["gp"]["X"]["rmse"] = 0.0
    (out / "metrics.json").write_text(json.dumps(metrics))
    cl = json.loads((out / "closed_loop.json").read_text())
    cl.pop(controllers[-1])  # what a partial `closed-loop` used to leave behind
    (out / "closed_loop.json").write_text(json.dumps(cl))
    (out / "timing.json").write_bytes((out / "timing.json").read_bytes()[:50])
    (out / "report.html").write_text("<html>edited</html>")
    second = _reproduce(out)
    assert {"data", "evaluate", "closed-loop", "timing", "report"} <= _computed(second)
    assert not {"train-gp", "train-sparse-gp", "train-bnn"} & _computed(second)
    assert _digest(out / "dataset.csv") == dataset  # the data stage is deterministic
    assert list(second["closed_loop"]) == controllers
    assert second["metrics"]["gp"]["X"]["rmse"] == first["metrics"]["gp"]["X"]["rmse"]
    kept = _replaced(out, "data")
    assert kept and (kept[0] / "dataset.csv").stat().st_size == 1000  # nothing lost
    for stage in ("evaluate", "closed-loop", "timing", "report"):
        assert _replaced(out, stage), stage

    # 2. gp/ and bnn/ swapped, and a truncated array file of the sparse GP.
    (out / "gp").rename(out / "tmp")
    (out / "bnn").rename(out / "gp")
    (out / "tmp").rename(out / "bnn")
    npz = out / "sparse-gp" / "output_S.npz"
    npz.write_bytes(npz.read_bytes()[:200])
    third = _reproduce(out)
    assert {"train-gp", "train-bnn", "train-sparse-gp"} <= _computed(third)
    assert json.loads((out / "gp" / "model.json").read_text())["kind"] == "gp"
    assert json.loads((out / "bnn" / "model.json").read_text())["kind"] == "bnn"
    assert third["metrics"]["meta"]["models"] == first["metrics"]["meta"]["models"]

    # 3. A damaged stage record (malformed JSON) and an edited output hash in a record.
    (out / "stages" / "evaluate.json").write_text("{ not json")
    record = json.loads((out / "stages" / "report.json").read_text())
    record["outputs"]["report.md"] = "0" * 64
    (out / "stages" / "report.json").write_text(json.dumps(record))
    fourth = _reproduce(out)
    assert {"evaluate", "report"} <= _computed(fourth)
    assert "data" not in _computed(fourth)

    # 4. A data set that no reproduce run wrote (its record gone): refused, untouched.
    (out / "stages" / "data.json").unlink()
    before = {p: _digest(p) for p in out.rglob("*") if p.is_file() and p.name != ".bayesmpc.lock"}
    capsys.readouterr()
    assert main([*QUICK, str(out)]) == EXIT_CONFLICT
    err = capsys.readouterr().err
    assert "dataset.csv" in err and "--force" in err
    assert {p: _digest(p) for p in before} == before
    # ... and --force recomputes it (the same bytes), reusing everything downstream.
    assert main([*QUICK, str(out), "--force"]) == 0
    fifth = json.loads((out / "results.json").read_text())
    recomputed = _computed(fifth)
    assert "data" in recomputed
    assert not {"train-gp", "train-sparse-gp", "train-bnn", "closed-loop", "timing"} & recomputed
    assert _digest(out / "dataset.csv") == dataset


def test_stage_runner_moves_a_changed_output_aside(tmp_path: Path) -> None:
    from bayesmpc.errors import ForeignDataError
    from bayesmpc.stages import StageRunner

    runner = StageRunner(tmp_path)

    def fn() -> None:
        (tmp_path / "o.txt").write_text("made by the stage")

    assert not runner.run("s", {}, fn, outputs=["o.txt"]).cached
    assert runner.run("s", {}, fn, outputs=["o.txt"]).cached
    (tmp_path / "o.txt").write_text("edited by hand")
    result = runner.run("s", {}, fn, outputs=["o.txt"])
    assert (
        not result.cached
        and "o.txt changed since the stage wrote it" in result.recomputed_because[0]
    )
    (kept,) = (tmp_path / "stages" / "replaced").glob("s-*/o.txt")
    assert kept.read_text() == "edited by hand"
    # A file the stage never wrote is refused, and kept as it is.
    (tmp_path / "p.txt").write_text("mine")
    with pytest.raises(ForeignDataError, match=r"p\.txt"):
        runner.run("t", {}, lambda: None, outputs=["p.txt"])
    assert (tmp_path / "p.txt").read_text() == "mine"
    shutil.rmtree(tmp_path / "stages")
