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
