"""The append-only run log of a Monte Carlo run: one JSON line per finished task.

The client appends every finished task at once (one JSON line, flushed and fsync'ed), so
a crash loses at most the line being written. A partial last line left by a crash is
ignored on read and cut off before the next append. A rerun of the same run (same seed
and *fingerprint*: the identity of the episode function and its parameters) skips the
finished tasks; records are deduplicated by key on read, the first one winning, and a
finished key is never submitted again. Records of another fingerprint stay in the file
and are not reused (strict but safe).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from bayesmpc.io import to_jsonable


def _clean(obj: Any) -> Any:
    """JSON-ready values with NaN replaced by ``None`` (JSON has no NaN)."""
    obj = to_jsonable(obj)
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and math.isnan(obj):
        return None
    return obj


def read_runs(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Records of a run log in file order; a partial last line (a crash) is ignored.

    A missing file has no records. A malformed line elsewhere is corruption and raises
    ``ValueError`` naming the file and the line.

    Example
    -------
    >>> import tempfile, pathlib
    >>> from bayesmpc import read_runs
    >>> log = pathlib.Path(tempfile.mkdtemp()) / "runs.jsonl"
    >>> _ = log.write_text('{"key": "0", "result": {}}' + chr(10) + '{"key": "1", "res')
    >>> [r["key"] for r in read_runs(log)]  # the cut-off last line does not count
    ['0']
    """
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    # The last piece has no newline yet: an append cut short by a crash; it does not count.
    complete = data.split(b"\n")[:-1]
    records = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: line {number} is not valid JSON ({exc})") from exc
    return records


class RunLog:
    """Append-only JSON-lines log; each append is flushed and fsync'ed."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._cut_partial_tail()
        self._fh = self.path.open("ab")

    def _cut_partial_tail(self) -> None:
        if not self.path.is_file():
            return
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            with self.path.open("r+b") as fh:
                fh.truncate(end)
                fh.flush()
                os.fsync(fh.fileno())

    def append(self, record: Mapping[str, Any]) -> None:
        """Write one record as one line, durably."""
        line = json.dumps(_clean(record), allow_nan=False, separators=(",", ":"))
        self._fh.write(line.encode("utf-8") + b"\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def finished_runs(
    records: Sequence[Mapping[str, Any]], seed: int, fingerprint: str
) -> dict[str, Mapping[str, Any]]:
    """Records of one run (``seed`` and ``fingerprint``) by key, the first of duplicates winning.

    ``records`` as :func:`read_runs` returns them. These are the records a rerun of
    :func:`run_monte_carlo` with that seed and fingerprint reuses; records of another
    seed or fingerprint stay in the log, unused.

    Example
    -------
    >>> from bayesmpc import finished_runs
    >>> records = [
    ...     {"key": "0", "seed": 1, "fingerprint": "f", "result": {"cost": 1.0}},
    ...     {"key": "0", "seed": 1, "fingerprint": "f", "result": {"cost": 9.0}},  # duplicate
    ...     {"key": "1", "seed": 1, "fingerprint": "g", "result": {"cost": 2.0}},  # other inputs
    ... ]
    >>> {k: r["result"] for k, r in finished_runs(records, 1, "f").items()}
    {'0': {'cost': 1.0}}
    """
    out: dict[str, Mapping[str, Any]] = {}
    for rec in records:
        if rec.get("seed") == seed and rec.get("fingerprint") == fingerprint:
            out.setdefault(str(rec.get("key")), rec)
    return out


def callable_name(fn: Callable[..., Any]) -> str:
    """``module.qualname`` of a function (of the function inside a ``functools.partial``).

    The name :func:`run_monte_carlo` records for its episode; its default fingerprint
    is ``fingerprint(episode=callable_name(episode), params=params)``.

    Example
    -------
    >>> import functools
    >>> import json
    >>> from bayesmpc import callable_name
    >>> callable_name(json.dumps), callable_name(functools.partial(json.dumps, indent=2))
    ('json.dumps', 'json.dumps')
    """
    fn = getattr(fn, "func", fn)
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def fingerprint(**parts: Any) -> str:
    """A short SHA-256 of JSON-ready ``parts`` (16 hex digits): the identity of a run's inputs.

    Equal parts give an equal fingerprint in any process, whatever the order of the
    keywords or of a dict's keys. It is what ``run_monte_carlo(fingerprint=...)`` and
    :func:`finished_runs` take. Raises ``TypeError`` naming the part that is not
    JSON-ready.

    Example
    -------
    >>> from bayesmpc import fingerprint
    >>> a = fingerprint(episode="pkg.mod.episode", params={"horizon": 20, "p": 0.95})
    >>> len(a), a == fingerprint(params={"p": 0.95, "horizon": 20}, episode="pkg.mod.episode")
    (16, True)
    >>> a == fingerprint(episode="pkg.mod.episode", params={"horizon": 21, "p": 0.95})
    False
    """
    for name, value in parts.items():
        try:
            json.dumps(to_jsonable(value), sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be JSON-ready to be fingerprinted ({exc})") from exc
    text = json.dumps(to_jsonable(parts), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
