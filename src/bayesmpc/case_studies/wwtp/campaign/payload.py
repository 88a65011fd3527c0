"""Model files by value and the per-worker caches of models, configurations, controllers.

The trained models travel to the workers *by value* in the safe model format: the
bytes of every file of ``run_dir/<kind>/`` (JSON + NPZ, never a pickle), scattered
once per campaign. A worker loads them with
:func:`~bayesmpc.case_studies.wwtp.train.load_models` (through a private temporary
directory) and caches the result by the content digest; each worker (and thread) builds each controller once and reuses it for all
its runs. The configuration travels as a plain dict. Only plain JSON-ready dicts
come back; no solver or CasADi object is ever pickled.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bayesmpc import known_kinds
from bayesmpc.case_studies.wwtp.config import CaseStudyConfig
from bayesmpc.case_studies.wwtp.train import load_models
from bayesmpc.io import to_jsonable

# ----------------------------------------------------------------------------- models


@dataclass(frozen=True)
class ModelPayload:
    """Model files by value: ``files[kind][relative_path] = bytes`` and their digest."""

    files: dict[str, dict[str, bytes]]
    digest: str

    @property
    def kind_digests(self) -> dict[str, str]:
        """SHA-256 of each kind's files (hex)."""
        return {k: _digest({k: v}) for k, v in self.files.items()}


def _digest(files: Mapping[str, Mapping[str, bytes]]) -> str:
    h = hashlib.sha256()
    for kind in sorted(files):
        for rel in sorted(files[kind]):
            for part in (kind.encode(), rel.encode(), files[kind][rel]):
                h.update(len(part).to_bytes(8, "little"))
                h.update(part)
    return h.hexdigest()


def read_model_files(run_dir: str | os.PathLike) -> ModelPayload:
    """Bytes of every file of each ``run_dir/<kind>/`` that holds a ``model.json``."""
    run_dir = Path(run_dir)
    files: dict[str, dict[str, bytes]] = {}
    for kind in known_kinds():
        folder = run_dir / kind
        if not (folder / "model.json").is_file():
            continue
        files[kind] = {
            p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.startswith(".")
        }
    return ModelPayload(files, _digest(files))


# --------------------------------------------------------------- worker-side caches

_CACHE_LOCK = threading.Lock()
_MODEL_CACHE: OrderedDict[str, dict[str, Any]] = OrderedDict()
_CONTROLLER_CACHE: OrderedDict[tuple, tuple[Any, Any]] = OrderedDict()
_CONFIG_CACHE: OrderedDict[str, CaseStudyConfig] = OrderedDict()
_CACHE_SIZE = 16


def _remember(cache: OrderedDict, key: Any, make: Callable[[], Any]) -> Any:
    """LRU lookup of ``key`` in ``cache``, building the value with ``make`` on a miss."""
    with _CACHE_LOCK:
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
    value = make()
    with _CACHE_LOCK:
        cache[key] = value
        while len(cache) > _CACHE_SIZE:
            cache.popitem(last=False)
    return value


def worker_models(payload: ModelPayload) -> dict[str, Any]:
    """The models of ``payload``, loaded once per worker process (keyed by digest)."""
    return _remember(_MODEL_CACHE, payload.digest, lambda: load_models(payload.files))


def _config_key(config_dict: Mapping[str, Any]) -> str:
    return json.dumps(to_jsonable(config_dict), sort_keys=True)


def worker_config(config_dict: Mapping[str, Any]) -> CaseStudyConfig:
    """``CaseStudyConfig`` from its plain dict, cached per worker process."""
    key = _config_key(config_dict)
    return _remember(_CONFIG_CACHE, key, lambda: CaseStudyConfig.from_dict(dict(config_dict)))


def cached_controller(
    name: str, models: dict[str, Any], config_dict: Mapping[str, Any], build: Callable[[], Any]
) -> Any:
    """Controller ``name`` built once per (models, config, thread) and reused afterwards.

    ``models`` is the dict returned by :func:`worker_models` (one object per digest), so
    its identity stands for the model bytes; the cache keeps a reference so the identity
    cannot be reused. The thread id keeps stateful controllers apart on workers with
    several threads.
    """
    key = (name, id(models), _config_key(config_dict), threading.get_ident())
    _, controller = _remember(_CONTROLLER_CACHE, key, lambda: (models, build()))
    return controller
