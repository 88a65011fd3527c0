"""Trained models by kind: one :class:`IndependentOutputs` bundle per ``<kind>/`` folder.

A directory of trained models holds one folder per model kind (``gp/``, ``sparse-gp/``,
``bnn/``), each written by :meth:`IndependentOutputs.save`. :func:`load_models` reads
them from such a directory or from the same files held in memory (e.g. sent to a Dask
worker by value), checking what every file says it is.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath

from bayesmpc.errors import ArtifactError, MissingInputError
from bayesmpc.learning.multi_output import IndependentOutputs
from bayesmpc.learning.registry import known_kinds
from bayesmpc.validation import check_choice

ModelFiles = Mapping[str, Mapping[str, bytes]]
"""Model files by value, ``files[kind][path relative to the kind's folder] = bytes``.

What :func:`load_models` also accepts instead of a directory, e.g. to send trained
models to Dask workers without a shared file system.

Example
-------
>>> import tempfile
>>> from pathlib import Path
>>> import numpy as np
>>> from bayesmpc import ExactGP, IndependentOutputs, ModelFiles, load_models
>>> X = np.linspace(0.0, 1.0, 20)[:, None]
>>> bundle = IndependentOutputs([ExactGP(n_restarts=0).fit(X, 2.0 * X[:, 0])], ["a"])
>>> with tempfile.TemporaryDirectory() as d:
...     bundle.save(d)
...     files: ModelFiles = {"gp": {p.name: p.read_bytes() for p in Path(d).iterdir()}}
>>> load_models(files)["gp"].output_names
('a',)
"""


def present_kinds(directory: str | os.PathLike) -> tuple[str, ...]:
    """Known model kinds with a ``directory/<kind>/model.json``, in the registry's order."""
    return tuple(k for k in known_kinds() if (Path(directory) / k / "model.json").is_file())


def load_models(
    source: str | os.PathLike | ModelFiles,
    kinds: Sequence[str] | None = None,
    features: Sequence[str] | None = None,
    outputs: Sequence[str] | None = None,
) -> dict[str, IndependentOutputs]:
    """``{kind: IndependentOutputs}`` from a directory of ``<kind>/`` folders or from files.

    ``source``: a directory, or :data:`~bayesmpc.ModelFiles` (written into a private
    temporary directory first; every path must stay inside its kind's folder). ``kinds``: the
    kinds to load, in this order (default: every known kind present, possibly none); a
    requested kind that is absent is a :class:`~bayesmpc.errors.MissingInputError`.
    ``features`` and ``outputs``: the feature and output names the caller uses; a bundle
    with others is an :class:`~bayesmpc.errors.ArtifactError`. ``NotADirectoryError``
    if the directory does not exist. The models predict in the units they were fitted in.

    Example
    -------
    >>> import tempfile
    >>> import numpy as np
    >>> from bayesmpc import ExactGP, IndependentOutputs, load_models
    >>> X = np.linspace(0.0, 1.0, 20)[:, None]
    >>> bundle = IndependentOutputs([ExactGP(n_restarts=0).fit(X, 2.0 * X[:, 0])], ["a"])
    >>> with tempfile.TemporaryDirectory() as d:
    ...     bundle.save(f"{d}/gp")
    ...     models = load_models(d, outputs=["a"])
    >>> list(models), models["gp"].output_names
    (['gp'], ('a',))
    """
    if isinstance(source, Mapping):
        with tempfile.TemporaryDirectory(prefix="bayesmpc-models-") as tmp:
            _write_files(source, Path(tmp))
            return load_models(tmp, list(source) if kinds is None else kinds, features, outputs)
    directory = Path(source)
    if not directory.is_dir():
        raise NotADirectoryError(f"model directory {directory} does not exist")
    present = present_kinds(directory)
    models: dict[str, IndependentOutputs] = {}
    for kind in present if kinds is None else kinds:
        check_choice("model kind", kind, known_kinds())
        if kind not in present:
            raise MissingInputError(f"no trained {kind} model: {directory / kind / 'model.json'}")
        bundle = IndependentOutputs.load(directory / kind, kind=kind, features=features)
        if outputs is not None and bundle.output_names != tuple(outputs):
            raise ArtifactError(
                f"{directory / kind} predicts outputs {list(bundle.output_names)}, "
                f"expected {list(outputs)}"
            )
        models[kind] = bundle
    return models


def _write_files(files: ModelFiles, root: Path) -> None:
    """Write :data:`ModelFiles` under ``root`` (``root/<kind>/<path>``)."""
    for kind, entries in files.items():
        check_choice("model kind", kind, known_kinds())
        for rel, data in entries.items():
            path = PurePosixPath(rel)
            if path.is_absolute() or ".." in path.parts or not path.parts:
                raise ArtifactError(
                    f"model file path {rel!r} must be relative and stay inside its folder"
                )
            target = root / kind / path
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
