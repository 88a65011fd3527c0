"""Optional compilation of hot CasADi functions with the system C compiler, cached on disk.

A compiled function is a shared library named by a content hash of the function
(CasADi's serialization), the compiler flags and the CasADi version. It is built once
per machine into the cache folder and loaded by every later process that builds the
same function: repeated controllers, campaign workers and ``reproduce`` stages do not
recompile.

The cache folder is ``$BAYESMPC_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/bayesmpc/jit``,
else ``~/.cache/bayesmpc/jit``. Deleting it is always safe.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

CACHE_ENV = "BAYESMPC_CACHE_DIR"


def cache_directory() -> Path:
    """Where compiled functions are kept (see the module doc)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "bayesmpc" / "jit"


def _compiler() -> str | None:
    return shutil.which("cc") or shutil.which("gcc")


def compiler_available() -> bool:
    """Whether a C compiler (``cc`` or ``gcc``) is on the PATH."""
    return _compiler() is not None


def content_key(fn: ca.Function, flags: tuple[str, ...]) -> str:
    """Hash of what determines the compiled library: the function, flags, CasADi version."""
    h = hashlib.sha256()
    for part in (ca.__version__, " ".join(flags), fn.name(), fn.serialize()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def compiled_library(fn: ca.Function, flags: tuple[str, ...] = ("-O1",)) -> Path:
    """The shared library of ``fn`` in the cache, compiled first if it is not there yet.

    Concurrent builders of the same function are safe: each compiles in a private
    temporary folder and moves the library into place atomically.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc or gcc) on the PATH")
    directory = cache_directory()
    target = directory / f"{fn.name()}_{content_key(fn, flags)}.so"
    if target.is_file():
        return target
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build_") as tmp:
        source = Path(tmp) / f"{fn.name()}.c"
        gen = ca.CodeGenerator(source.name, {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        library = Path(tmp) / target.name
        subprocess.run(
            [cc, *flags, "-fPIC", "-shared", str(source), "-o", str(library), "-lm"],
            check=True,
            capture_output=True,
        )
        os.replace(library, target)
    return target


def maybe_jit(fn: ca.Function, enabled: bool, flags: tuple[str, ...] = ("-O1",)) -> ca.Function:
    """``fn`` compiled to machine code if ``enabled`` and a compiler exists, else ``fn``.

    Compilation of a function with ~50,000 SX nodes takes about 10 s, once per machine
    (the library is cached on disk, see the module doc); evaluation is then about 4x
    faster than CasADi's virtual machine.
    """
    if not enabled or not compiler_available():
        return fn
    return ca.external(fn.name(), str(compiled_library(fn, flags)))


class BufferedFunction:
    """A CasADi function called on NumPy arrays without DM conversions.

    ``fn(*arrays) -> tuple of arrays`` through CasADi's zero-copy buffers: at the sizes of
    an MPC step, building DMs from NumPy arrays costs more than evaluating the function
    itself (~50 µs per argument of a few hundred entries). Arguments are dense arrays of
    the inputs' shapes (their structural nonzeros are read), or one column repeated
    (as CasADi broadcasts it); outputs are dense arrays
    of the outputs' shapes, as ``np.array(DM)`` would give them. Not thread-safe (one
    buffer per instance); the returned arrays are fresh.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.function = fn
        self._buf, self._eval = fn.buffer()
        self._in = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._out = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._shape_in = [fn.size_in(i) for i in range(fn.n_in())]
        self._shape_out = [fn.size_out(i) for i in range(fn.n_out())]
        # positions of the nonzeros in the column-major dense arrays (None: dense)
        self._nz_in = [self._positions(fn.sparsity_in(i)) for i in range(fn.n_in())]
        self._nz_out = [self._positions(fn.sparsity_out(i)) for i in range(fn.n_out())]
        for i, arr in enumerate(self._in):
            self._buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self._out):
            self._buf.set_res(i, memoryview(arr))

    @staticmethod
    def _positions(sp: ca.Sparsity) -> np.ndarray | None:
        if sp.is_dense():
            return None
        rows, cols = sp.get_triplet()
        return np.asarray(rows, dtype=int) + sp.size1() * np.asarray(cols, dtype=int)

    def __call__(self, *args: np.ndarray) -> tuple[np.ndarray, ...]:
        if len(args) != len(self._in):
            raise TypeError(f"{self.function.name()} takes {len(self._in)} arguments")
        for buf, arg, shape, nz in zip(self._in, args, self._shape_in, self._nz_in, strict=True):
            a = np.asarray(arg, dtype=float).ravel(order="F")
            if a.size == shape[0] and shape[1] > 1:  # one column for all, as CasADi does
                a = np.tile(a, shape[1])
            if a.size != shape[0] * shape[1]:
                raise ValueError(f"argument of size {a.size}, expected shape {shape}")
            buf[:] = a if nz is None else a[nz]
        self._eval()
        outs = []
        for buf, shape, nz in zip(self._out, self._shape_out, self._nz_out, strict=True):
            if nz is None:
                dense = buf.copy()
            else:
                dense = np.zeros(shape[0] * shape[1])
                dense[nz] = buf
            outs.append(dense.reshape(shape, order="F"))
        return tuple(outs)
