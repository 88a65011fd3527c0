"""A small, generic, resumable stage cache.

A *stage* is a named computation with a JSON-ready ``settings`` dict, a list of
*inputs* (files or directories whose content it reads, or plain strings such as the
key of an upstream stage) and a list of *outputs* (paths it writes). Its **key** is
the SHA-256 of the canonical JSON of ``{"stage", "settings", "inputs"}`` where every
input is replaced by its content hash. ``root/stages/<name>.json`` records the key,
the computation's wall time and the settings; it is written atomically **only after**
the stage function has returned, so every output is complete when it exists.

The record also holds the content hash of every input it read (``inputs``) and of
every output it wrote (``outputs``). A stage is skipped ("cached") only when its
record holds the same key **and** every output still has the recorded hash: a
truncated, edited, swapped or replaced output is never trusted. Such a damaged output
is moved aside to ``root/stages/replaced/<stage>-<time>/`` (nothing is lost) and the
stage is recomputed.

Before a stage is computed its old record is replaced by ``<name>.running.json``,
which claims the stage's outputs, so a run killed at any point leaves either a
complete record of finished outputs or a claim on partial ones: a rerun redoes
exactly the unfinished stages and everything downstream of a changed input. An
output that exists but that no record or claim of its stage owns was not written by
the stage (e.g. the user's own ``generate-data`` output): :meth:`StageRunner.run`
refuses to overwrite it (``ForeignDataError``) unless ``force`` is set.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bayesmpc.errors import ForeignDataError, MissingInputError
from bayesmpc.io import read_json, to_jsonable, write_json

STAGES_DIR = "stages"
RECORD_VERSION = 2
_CHUNK = 1 << 20

Input = str | os.PathLike
"""A ``Path`` (a file or a directory, hashed by content) or a ``str`` key used as is."""


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj``: sorted keys, no whitespace, NumPy/tuples converted."""
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _hash_file(path: Path, h: Any) -> None:
    with path.open("rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)


def path_digest(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes, or of a directory's files (names and bytes).

    A directory's hidden files (names starting with ``.``, e.g. the temporary files of
    atomic writes) are ignored. Raises ``FileNotFoundError`` naming a missing input.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        h.update(b"file\0")
        _hash_file(path, h)
    elif path.is_dir():
        h.update(b"dir\0")
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path)
            if not p.is_file() or any(part.startswith(".") for part in rel.parts):
                continue
            h.update(rel.as_posix().encode() + b"\0")
            h.update(p.stat().st_size.to_bytes(8, "little"))
            _hash_file(p, h)
    else:
        raise MissingInputError(f"stage input {path} does not exist")
    return h.hexdigest()


def input_digest(item: Input) -> str:
    """Content hash of a path input, or the string itself for a key input."""
    if isinstance(item, str):
        return item
    if isinstance(item, os.PathLike):
        return path_digest(item)
    raise TypeError(f"stage input must be a str key or a path, got {type(item).__name__}")


def stage_key(name: str, settings: Mapping[str, Any], inputs: Iterable[Input]) -> str:
    """The cache key of stage ``name``: SHA-256 of its settings and input hashes."""
    payload = {
        "stage": name,
        "settings": settings,
        "inputs": [input_digest(i) for i in inputs],
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()


@dataclass
class StageResult:
    """Outcome of one stage: its key, computation wall time (s) and whether it was reused."""

    name: str
    key: str
    seconds: float
    cached: bool
    settings: dict[str, Any] = field(default_factory=dict)
    value: Any = None
    """What the stage function returned (``None`` when cached)."""
    inputs: dict[str, str] = field(default_factory=dict)
    """Content hash of every input (path relative to the root, or ``key:<i>``)."""
    outputs: dict[str, str] = field(default_factory=dict)
    """Content hash of every output (path relative to the root)."""
    recomputed_because: list[str] = field(default_factory=list)
    """Why a cached result was not reused (damaged outputs), empty otherwise."""


class StageRunner:
    """Runs stages under ``root`` with their records in ``root/stages/``.

    ``log`` receives one human-readable line per stage (default: nothing). ``force``
    lets stages overwrite outputs that no record of theirs owns.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        log: Callable[[str], None] | None = None,
        force: bool = False,
    ) -> None:
        self.root = Path(root)
        self.dir = self.root / STAGES_DIR
        self.log = log or (lambda _msg: None)
        self.force = force
        self.results: dict[str, StageResult] = {}

    def record_path(self, name: str) -> Path:
        """Where the record of stage ``name`` lives."""
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"stage name must be a plain file name, got {name!r}")
        return self.dir / f"{name}.json"

    def claim_path(self, name: str) -> Path:
        """Where the claim of a stage being computed lives."""
        return self.dir / f"{self.record_path(name).stem}.running.json"

    def record(self, name: str) -> dict[str, Any] | None:
        """The stored record of stage ``name``, or ``None`` if absent or unreadable."""
        path = self.record_path(name)
        try:
            data = read_json(path)
        except (FileNotFoundError, ValueError):
            return None
        return data if isinstance(data, dict) and "key" in data else None

    def owns(self, name: str) -> bool:
        """Whether a record or a claim of stage ``name`` exists (even a damaged one)."""
        return self.record_path(name).exists() or self.claim_path(name).exists()

    def _resolve(self, outputs: Sequence[str | os.PathLike]) -> list[Path]:
        return [p if Path(p).is_absolute() else self.root / p for p in map(Path, outputs)]

    def _rel(self, path: Path) -> str:
        return os.path.relpath(path, self.root)

    def foreign_outputs(self, name: str, outputs: Sequence[str | os.PathLike]) -> list[Path]:
        """Existing ``outputs`` of stage ``name`` that no record or claim of it owns."""
        if self.owns(name):
            return []
        return [p for p in self._resolve(outputs) if p.exists()]

    def _damaged(self, old: Mapping[str, Any], out_paths: Sequence[Path]) -> list[str]:
        """Why the recorded outputs cannot be reused (empty: they all match)."""
        recorded = old.get("outputs")
        if old.get("record_version") != RECORD_VERSION or not isinstance(recorded, dict):
            return ["the record predates output hashes"]
        why = []
        for p in out_paths:
            rel = self._rel(p)
            if not p.exists():
                why.append(f"{rel} is missing")
            elif rel not in recorded:
                why.append(f"{rel} is not in the record")
            elif path_digest(p) != recorded[rel]:
                why.append(f"{rel} changed since the stage wrote it")
        return why

    def _move_aside(self, name: str, old: Mapping[str, Any], out_paths: Sequence[Path]) -> None:
        """Move outputs whose content differs from the record to ``stages/replaced/``."""
        recorded = old.get("outputs") if isinstance(old.get("outputs"), dict) else {}
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%f")
        for p in out_paths:
            rel = self._rel(p)
            if not p.exists() or rel not in recorded or path_digest(p) == recorded[rel]:
                continue
            target = self.dir / "replaced" / f"{name}-{stamp}" / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(p, target)
            self.log(f"{name}: {rel} differs from what the stage wrote; kept it as {target}")

    def run(
        self,
        name: str,
        settings: Mapping[str, Any],
        fn: Callable[[], Any],
        inputs: Sequence[Input] = (),
        outputs: Sequence[str | os.PathLike] = (),
    ) -> StageResult:
        """Run stage ``name`` unless its record matches; returns its :class:`StageResult`.

        ``inputs``: paths hashed by content and/or string keys (e.g. another stage's
        ``StageResult.key``). ``outputs``: paths, relative to ``root`` or absolute, that
        must all exist after ``fn()`` returns (else ``RuntimeError``) and, for a reuse,
        still hold the content hashes recorded when they were written.
        """
        settings = to_jsonable(dict(settings))
        digests = {
            (self._rel(Path(i)) if isinstance(i, os.PathLike) else f"key:{n}"): input_digest(i)
            for n, i in enumerate(inputs)
        }
        key = stage_key(name, settings, inputs)
        out_paths = self._resolve(outputs)
        old = self.record(name)
        why: list[str] = []
        if old is not None and old["key"] == key:
            why = self._damaged(old, out_paths)
            if not why:
                result = StageResult(
                    name,
                    key,
                    float(old.get("seconds", 0.0)),
                    True,
                    settings,
                    inputs=digests,
                    outputs=dict(old["outputs"]),
                )
                self._write(result)
                self.log(f"{name}: cached (computed in {result.seconds:.1f} s)")
                self.results[name] = result
                return result
            self.log(f"{name}: not reused: {'; '.join(why)}")
        foreign = self.foreign_outputs(name, outputs)
        if foreign and not self.force:
            raise ForeignDataError(
                f"stage {name!r} would overwrite {', '.join(map(str, foreign))}, which no "
                "bayesmpc reproduce run wrote; move them away or pass --force"
            )
        if old is not None:
            self._move_aside(name, old, out_paths)
        self.dir.mkdir(parents=True, exist_ok=True)
        write_json(
            self.claim_path(name),
            {"record_version": RECORD_VERSION, "stage": name, "status": "running", "key": key},
        )
        self.record_path(name).unlink(missing_ok=True)
        self.log(f"{name}: running")
        tic = time.perf_counter()
        value = fn()
        seconds = time.perf_counter() - tic
        missing = [str(p) for p in out_paths if not p.exists()]
        if missing:
            raise RuntimeError(f"stage {name!r} finished without writing {', '.join(missing)}")
        out_digests = {self._rel(p): path_digest(p) for p in out_paths}
        result = StageResult(name, key, seconds, False, settings, value, digests, out_digests, why)
        self._write(result)
        self.claim_path(name).unlink(missing_ok=True)
        self.log(f"{name}: done in {seconds:.1f} s")
        self.results[name] = result
        return result

    def _write(self, result: StageResult) -> None:
        write_json(
            self.record_path(result.name),
            {
                "record_version": RECORD_VERSION,
                "stage": result.name,
                "status": "done",
                "key": result.key,
                "seconds": result.seconds,
                "cached": result.cached,
                "settings": result.settings,
                "inputs": result.inputs,
                "outputs": result.outputs,
                "written_at": datetime.now(UTC).isoformat(timespec="seconds"),
            },
        )
