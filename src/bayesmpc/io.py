"""Safe, versioned, self-describing artifact files and atomic writes.

An *artifact* is a directory-free pair of files ``<stem>.json`` (metadata: kind,
format version, package version, what the artifact describes, plain JSON values) and
``<stem>.npz`` (named NumPy arrays, loaded with ``allow_pickle=False``). Nothing in an
artifact is ever executed or unpickled.

Format version 2 (written since bayesmpc 0.x reliability work) adds to the header:

- ``npz_sha256``: the SHA-256 of the NPZ file's bytes, checked on load, so a swapped,
  edited or truncated array file is detected and named;
- ``describes``: what the artifact is, e.g. ``{"output": "X", "features": ["X", "S"],
  "label": "d_X"}`` for a model of one output; a loader states what it expects and a
  mismatch (files swapped between folders or outputs) is an error naming the file.

Version 1 files (no hash, no description) still load; their arrays are still checked
for shape, dtype and finiteness.
"""

from __future__ import annotations

import hashlib
import io as _io
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bayesmpc.errors import ArtifactError, MissingInputError

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)

__all__ = [
    "FORMAT_VERSION",
    "ArtifactError",
    "atomic_write_bytes",
    "atomic_write_text",
    "load_artifact",
    "read_json",
    "save_artifact",
    "to_jsonable",
    "write_json",
]


def _umask() -> int:
    # os.umask can only be read by setting it; set it back at once.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates the file 0600; give it the mode an ordinary open() would.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half.

    The file gets the mode of an ordinary new file (``0666 & ~umask``).
    """
    _atomic_write(Path(path), data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write UTF-8 text to ``path``."""
    _atomic_write(Path(path), text.encode("utf-8"))


def to_jsonable(obj: Any) -> Any:
    """Convert NumPy scalars/arrays and tuples recursively into plain JSON values."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        # JSON has no infinity: unbounded limits are written as the strings "inf"/"-inf".
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON (NaN/inf are rejected).

    Example
    -------
    >>> import tempfile, pathlib
    >>> from bayesmpc import read_json, write_json
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "result.json"
    >>> write_json(path, {"violations": 3, "rate": 0.01})
    >>> read_json(path)["violations"]
    3
    """
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file with a clear error if it is missing or malformed.

    Example
    -------
    >>> import tempfile, pathlib
    >>> from bayesmpc import read_json
    >>> read_json(pathlib.Path(tempfile.mkdtemp()) / "missing.json")
    Traceback (most recent call last):
    ...
    bayesmpc.errors.MissingInputError: expected a JSON file at ...
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"expected a JSON file at {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path} is not valid JSON: {exc}") from exc


def sha256_file(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _stem(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.suffix in (".json", ".npz"):
        path = path.with_suffix("")
    return path


def save_artifact(
    path: str | os.PathLike,
    kind: str,
    meta: Mapping[str, Any],
    arrays: Mapping[str, np.ndarray],
    describes: Mapping[str, Any] | None = None,
) -> Path:
    """Save an artifact as ``<path>.json`` + ``<path>.npz``; returns the JSON path.

    The JSON records the ``kind``, ``format_version``, the package version, the shape
    and dtype of every array, the SHA-256 of the NPZ and ``describes`` (what the
    artifact is), so a tampered, swapped or truncated file is detected on load.
    """
    from bayesmpc import __version__

    stem = _stem(path)
    arrays = {k: np.ascontiguousarray(np.asarray(v)) for k, v in arrays.items()}
    for name, arr in arrays.items():
        if arr.dtype == object:
            raise ArtifactError(f"array {name!r} has dtype object, which cannot be stored safely")
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    header = {
        "kind": kind,
        "format_version": FORMAT_VERSION,
        "bayesmpc_version": __version__,
        "describes": to_jsonable(dict(describes or {})),
        "npz_sha256": hashlib.sha256(data).hexdigest(),
        "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()},
        "meta": to_jsonable(dict(meta)),
    }
    atomic_write_bytes(stem.with_suffix(".npz"), data)
    write_json(stem.with_suffix(".json"), header)
    return stem.with_suffix(".json")


def read_artifact_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of an artifact, checked to be a bayesmpc artifact of a readable version."""
    stem = _stem(path)
    json_path = stem.with_suffix(".json")
    if not json_path.is_file():
        raise ArtifactError(f"missing artifact header {json_path}")
    header = read_json(json_path)
    if not isinstance(header, dict) or "kind" not in header or "meta" not in header:
        raise ArtifactError(f"{json_path} is not a bayesmpc artifact (no 'kind' and 'meta')")
    version = header.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ArtifactError(
            f"{json_path} has format_version {version!r}; this bayesmpc reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))} (retrain or regenerate the file)"
        )
    if not isinstance(header["meta"], dict) or not isinstance(header.get("arrays", {}), dict):
        raise ArtifactError(f"{json_path}: 'meta' and 'arrays' must be JSON objects")
    return header


def load_artifact(
    path: str | os.PathLike,
    kind: str,
    expect: Mapping[str, Any] | None = None,
    finite: bool = True,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Load an artifact saved by :func:`save_artifact`, checking everything it records.

    Checks: kind, format version, the NPZ's SHA-256 (version 2), the array names,
    shapes and dtypes, that every floating array is finite (``finite``), and that
    each ``expect`` item equals the header's ``describes`` entry (version 2). Every
    error is an :class:`ArtifactError` naming the file (and the array).
    """
    stem = _stem(path)
    json_path, npz_path = stem.with_suffix(".json"), stem.with_suffix(".npz")
    header = read_artifact_header(stem)
    if header["kind"] != kind:
        raise ArtifactError(f"{json_path} holds a {header['kind']!r}, expected a {kind!r}")
    version = header["format_version"]
    if version >= 2 and expect:
        described = header.get("describes")
        if not isinstance(described, dict):
            raise ArtifactError(f"{json_path} does not say what it describes")
        for key, want in expect.items():
            got = described.get(key)
            if to_jsonable(got) != to_jsonable(want):
                raise ArtifactError(
                    f"{json_path} describes {key} {got!r}, but it is loaded as {key} {want!r} "
                    "(files swapped or copied from elsewhere?)"
                )
    if not npz_path.is_file():
        raise ArtifactError(f"missing array file {npz_path}")
    if version >= 2:
        digest = sha256_file(npz_path)
        if digest != header.get("npz_sha256"):
            raise ArtifactError(
                f"{npz_path} does not match its header {json_path} (SHA-256 {digest[:12]}…, "
                f"recorded {str(header.get('npz_sha256'))[:12]}…): the array file was "
                "replaced, edited or truncated"
            )
    try:
        with np.load(npz_path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise ArtifactError(f"{npz_path} is not a readable NPZ file: {exc}") from exc
    expected = header.get("arrays", {})
    if set(expected) != set(arrays):
        raise ArtifactError(
            f"{npz_path} holds arrays {sorted(arrays)}, the header lists {sorted(expected)}"
        )
    for name, spec in expected.items():
        arr = arrays[name]
        try:
            shape, dtype = list(spec["shape"]), str(spec["dtype"])
        except (KeyError, TypeError) as exc:
            raise ArtifactError(f"{json_path}: bad entry for array {name!r}: {spec!r}") from exc
        if list(arr.shape) != shape or str(arr.dtype) != dtype:
            raise ArtifactError(
                f"array {name!r} in {npz_path} has shape {arr.shape} and dtype {arr.dtype}, "
                f"the header says {tuple(shape)} and {dtype}"
            )
        if finite and np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise ArtifactError(
                f"array {name!r} in {npz_path} holds {bad} non-finite value(s) (NaN or inf)"
            )
    return header["meta"], arrays
