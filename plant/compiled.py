"""Native compilation of CasADi functions, cached on disk.

CasADi's virtual machine evaluates the simulator's tick at about 5 ns per instruction; the
same function generated as C and compiled runs some 15 times faster. :func:`compile_function`
generates the C code of a function, compiles it once with the system C compiler into a cache
directory keyed by the hash of the code, and loads it with ``casadi.external``. Without a
compiler (or with ``OMNIWHEEL_JIT=0``) it returns the function unchanged: results are the
same, only slower.

Cache directory: ``$OMNIWHEEL_CACHE``, else ``$XDG_CACHE_HOME/omniwheel``, else
``~/.cache/omniwheel``.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import casadi as ca

__all__ = ["SYMBOLIC_LOCK", "cache_dir", "compile_code", "compile_function", "compiler"]

#: CasADi's symbolic layer is not thread-safe: expressions share constant nodes whose
#: reference counts are not atomic, so two threads building expressions or functions at once
#: can corrupt them (a planner service of two workers died of SIGSEGV once, building two
#: problem shapes at once). Whatever builds CasADi graphs where another thread may too
#: holds this lock; evaluating built functions does not need it.
SYMBOLIC_LOCK = threading.RLock()

log = logging.getLogger(__name__)

_FLAGS = ("-shared", "-fPIC")


def cache_dir() -> Path:
    """The disk cache of compiled libraries: ``$OMNIWHEEL_CACHE``, else the user's cache
    directory."""
    env = os.environ.get("OMNIWHEEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "omniwheel"


def compiler() -> str | None:
    """Path of the C compiler to use, or None (``$CC``, else cc, gcc, clang)."""
    if os.environ.get("OMNIWHEEL_JIT", "1") == "0":
        return None
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and (path := shutil.which(name)):
            return path
    return None


def compile_code(name: str, code: str, optimisation: str = "-O2",
                 only_cached: bool = False) -> Path | None:
    """Compile C ``code`` to a shared library in the cache (once) and return its path; None
    when no compiler is available or the build fails. ``only_cached``: the library if it is
    in the cache already, else None (no compile: for a caller that would rather not wait)."""
    cc = compiler()
    if cc is None:
        return None
    flags = (optimisation, *_FLAGS)
    key = hashlib.sha256((code + cc + " ".join(flags) + ca.CasadiMeta.version()).encode()).hexdigest()
    directory = cache_dir()
    library = directory / f"{name}-{key[:24]}.so"
    if only_cached and not library.exists():
        return None
    if not library.exists():
        try:
            directory.mkdir(parents=True, exist_ok=True)
            with _one_builder(library):
                if not library.exists():  # another process built it while this one waited
                    _build(cc, flags, code, library)
        except (OSError, subprocess.SubprocessError) as exc:
            log.warning("native compilation of %s failed (%s); using CasADi's VM", name, exc)
            return None
    return library


def compile_function(f: ca.Function) -> ca.Function:
    """``f`` compiled to native code (cached), or ``f`` itself when that is not possible."""
    gen = ca.CodeGenerator(f"{f.name()}.c")
    gen.add(f)
    library = compile_code(f.name(), gen.dump())
    if library is None:
        return f
    try:
        return ca.external(f.name(), str(library))
    except RuntimeError as exc:  # a corrupt or foreign cache entry
        log.warning("cannot load %s (%s); using CasADi's VM", library, exc)
        return f


@contextlib.contextmanager
def _one_builder(library: Path):
    """Held while ``library`` is built: processes that start together on an empty cache (a
    deployment's services, test workers) compile each function once, the others wait for it
    and load the result. An advisory lock on a file beside it, released by the system if
    its holder dies; where there is no ``fcntl``, no lock (each builds; the rename keeps
    the file whole)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(library.with_suffix(".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _build(cc: str, flags: tuple, code: str, library: Path) -> None:
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        source = Path(tmp) / "f.c"
        source.write_text(code)
        target = Path(tmp) / library.name
        subprocess.run([cc, *flags, "-o", str(target), str(source), "-lm"], check=True,
                       capture_output=True, timeout=300)
        os.replace(target, library)  # atomic: concurrent builders never see a partial file


def bind_buffers(f, inputs, results):
    """Bind NumPy arrays (float64, contiguous) to ``f``'s inputs and results through
    CasADi's buffer interface: the returned callable evaluates ``f`` in place, no copies.
    Returns ``(buffer, evaluate)``; keep ``buffer`` and the arrays alive while evaluating."""
    buffer, evaluate = f.buffer()
    for i, a in enumerate(inputs):
        buffer.set_arg(i, memoryview(a))
    for i, a in enumerate(results):
        buffer.set_res(i, memoryview(a))
    return buffer, evaluate
