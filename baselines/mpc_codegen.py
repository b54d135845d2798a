"""Compiled CasADi Functions for the MPC's real-time iteration: C code generation, a per-user cache of the compiled
libraries keyed by a hash of the generated source, and the CasADi VM as the fallback where no C compiler exists.

The generated source is a function of the problem alone (grid, robot, weights, constraint settings), so its hash is
the cache key: a second policy on the same problem, an unpickled policy or a pool worker loads the library instead
of compiling it again. Libraries are written under a temporary name and renamed into place, so concurrent
processes never load a half-written file, with a record of their size and SHA-256 beside them
(``<library>.sha256``). A library is checked against its record before ``casadi.external`` opens it: one that is
damaged (truncated by an interrupted copy or a full disk, overwritten, a directory in its place) or fails to load
is removed and rebuilt, with one warning, instead of crashing the interpreter (a truncated library mapped by
``dlopen`` is a SIGBUS). A lock file beside each library lets one process at a time build or repair it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Iterator, Sequence

import casadi as ca

try:
    import fcntl
except ImportError:  # not POSIX: builds are not serialized between processes
    fcntl = None  # type: ignore[assignment]

#: Compiler flags of the generated code; part of the cache key.
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno")
#: Suffix of the record beside each library (its SHA-256 and size), checked before the library is opened.
RECORD_SUFFIX = ".sha256"

_warned_no_compiler = False


def cache_dir() -> Path:
    """Where compiled libraries live: ``$WMRTRACK_CACHE_DIR``, else ``$XDG_CACHE_HOME/wmrtrack``, else
    ``~/.cache/wmrtrack``."""
    explicit = os.environ.get("WMRTRACK_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "wmrtrack"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set (an empty ``CC`` disables compilation), else ``cc`` or ``gcc`` on the
    ``PATH``; ``None`` when there is none."""
    if "CC" in os.environ:
        cc = os.environ["CC"].strip()
        return shutil.which(cc) if cc else None
    return shutil.which("cc") or shutil.which("gcc")


def _warn_vm(reason: str) -> None:
    # Once per process: a training run builds many policies, and one warning says all there is to say.
    global _warned_no_compiler
    if not _warned_no_compiler:
        _warned_no_compiler = True
        warnings.warn(
            f"{reason}: the MPC's real-time iteration runs its linearization in the CasADi virtual machine "
            "instead of compiled C (same plans, a few times slower). Install a C compiler (gcc) or set CC "
            "to use compiled code",
            RuntimeWarning,
            stacklevel=3,
        )


def compile_functions(
    functions: Sequence[ca.Function],
    prefix: str,
    mode: str = "auto",
) -> tuple[list[ca.Function], bool]:
    """The Functions compiled to C (loaded from the cache when present), or the Functions themselves.

    :param functions: CasADi Functions (SX, no free variables) with distinct names.
    :param prefix: a readable prefix of the library's file name.
    :param mode: ``"auto"`` (compile if a C compiler exists, else the VM with a one-time warning), ``"c"``
        (compile, raise if impossible) or ``"vm"`` (never compile).
    :return: the Functions to call, in order, and whether they are compiled code.
    :raises RuntimeError: ``mode="c"`` and no compiler, or the compiler failed, or its library does not load.
    """
    if mode == "vm":
        return list(functions), False
    cc = find_compiler()
    if cc is None:
        if mode == "c":
            raise RuntimeError("MPCConfig.codegen='c' needs a C compiler (cc or gcc on the PATH, or CC); none found")
        _warn_vm("no C compiler found")
        return list(functions), False
    gen = ca.CodeGenerator(f"{prefix}_gen.c", {"with_header": False})
    for f in functions:
        gen.add(f)
    try:
        return load_external([f.name() for f in functions], gen.dump(), prefix, cc), True
    except (OSError, subprocess.SubprocessError, RuntimeError) as error:
        if mode == "c":
            raise RuntimeError(f"compiling the MPC's generated code failed: {error}") from error
        _warn_vm(f"compiling the MPC's generated code failed ({error})")
        return list(functions), False


def library_path(source: str, prefix: str, cc: str, flags: Sequence[str] = (), libs: Sequence[str] = ()) -> Path:
    """Where the library of ``source`` lives in the cache: ``<prefix>_<hash>.so`` in :func:`cache_dir`; the hash
    covers CasADi's version, the compiler, every flag and the source."""
    key = hashlib.sha256("\n".join((ca.__version__, cc, *CFLAGS, *flags, *libs, source)).encode()).hexdigest()[:20]
    return cache_dir() / f"{prefix}_{key}.so"


def record_path(library: Path) -> Path:
    """The checksum record beside ``library``: ``<library>.sha256``, a JSON ``{"sha256": ..., "size": ...}``."""
    return library.with_name(library.name + RECORD_SUFFIX)


def compile_library(source: str, prefix: str, cc: str, flags: Sequence[str] = (), libs: Sequence[str] = ()) -> Path:
    """The shared library of C ``source``, checked against its record: from the cache, else compiled into it now.

    A library that is not a regular file, has no readable record or does not match it (size and SHA-256) is
    removed and rebuilt with one warning. Only a checked library is returned, so nothing damaged reaches
    ``casadi.external`` (which a truncated library crashes with SIGBUS). Processes that find the same library
    missing or damaged build it one at a time (a lock file beside it); the others then find it built.

    :param prefix: a readable prefix of the library's file name.
    :param cc: the compiler (see :func:`find_compiler`).
    :param flags: compiler flags besides :data:`CFLAGS` (include directories).
    :param libs: linker arguments after the source (libraries, their directories, rpaths).
    :return: the library's path (see :func:`library_path`).
    :raises OSError, subprocess.SubprocessError: the compiler could not run or failed.
    """
    library = library_path(source, prefix, cc, flags, libs)
    if _check_library(library) is None:
        return library
    with _build_lock(library):
        # Checked again under the lock: another process may have built it meanwhile.
        problem = _check_library(library)
        if problem is not None:
            if problem != _MISSING:
                _warn_rebuild(library, problem)
                _remove(library)
                _remove(record_path(library))
            _compile(source, library, cc, flags, libs)
    return library


def load_external(
    names: Sequence[str], source: str, prefix: str, cc: str, flags: Sequence[str] = (), libs: Sequence[str] = ()
) -> list[ca.Function]:
    """``casadi.external`` of each of ``names`` in the library of ``source`` (:func:`compile_library`); a checked
    library that still fails to load is removed and rebuilt once, with one warning.

    :raises RuntimeError: the rebuilt library does not load either.
    :raises OSError, subprocess.SubprocessError: the compiler could not run or failed.
    """
    library = compile_library(source, prefix, cc, flags, libs)
    try:
        return [ca.external(name, str(library)) for name in names]
    except RuntimeError as error:
        with _build_lock(library):
            _warn_rebuild(library, f"does not load ({str(error).strip().splitlines()[-1][:200]})")
            _remove(library)
            _remove(record_path(library))
            _compile(source, library, cc, flags, libs)
        return [ca.external(name, str(library)) for name in names]


_MISSING = "is missing"


def _file_digest(path: Path) -> tuple[str, int]:
    digest, size = hashlib.sha256(), 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
            size += len(block)
    return digest.hexdigest(), size


def _check_library(library: Path) -> str | None:
    """None if ``library`` is a regular file matching its record, else what is wrong with it (:data:`_MISSING`
    when neither it nor its record exists)."""
    record = record_path(library)
    if not os.path.lexists(library):
        return _MISSING if not os.path.lexists(record) else "is missing beside its record"
    if not library.is_file():
        return "is not a regular file"
    try:
        expected = json.loads(record.read_text())
        want_digest, want_size = str(expected["sha256"]), int(expected["size"])
    except FileNotFoundError:
        return "has no checksum record"
    except (OSError, ValueError, TypeError, KeyError) as error:
        return f"has an unreadable checksum record ({type(error).__name__})"
    try:
        digest, size = _file_digest(library)
    except OSError as error:
        return f"cannot be read ({error})"
    if size != want_size:
        return f"has {size} bytes where its record says {want_size}"
    if digest != want_digest:
        return "does not match its recorded SHA-256"
    return None


def _warn_rebuild(library: Path, problem: str) -> None:
    warnings.warn(
        f"the compiled-code cache's {library.name} (in {library.parent}) {problem}: removed it and rebuilt it",
        RuntimeWarning,
        stacklevel=4,
    )


def _remove(path: Path) -> None:
    """Remove ``path`` whatever it is (a file, a link, a directory); gone already is fine."""
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


@contextlib.contextmanager
def _build_lock(library: Path) -> Iterator[None]:
    """An exclusive lock on ``<library>.lock`` (``fcntl.flock``; none where fcntl does not exist), so processes
    repair and build a library one at a time."""
    library.parent.mkdir(parents=True, exist_ok=True)
    lock = library.with_name(library.name + ".lock")
    if fcntl is None:
        yield
        return
    if os.path.isdir(lock) and not os.path.islink(lock):
        _remove(lock)
    with open(lock, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _compile(source: str, library: Path, cc: str, flags: Sequence[str], libs: Sequence[str]) -> None:
    """Compile ``source`` into ``library`` and write its record, each under a temporary name renamed into place,
    so a reader never sees a half-written file. Call it holding :func:`_build_lock`."""
    library.parent.mkdir(parents=True, exist_ok=True)
    record = record_path(library)
    with tempfile.TemporaryDirectory(dir=library.parent, prefix=".build-") as tmp:
        c_file = Path(tmp) / "gen.c"
        c_file.write_text(source)
        out = Path(tmp) / library.name
        subprocess.run(
            [cc, *CFLAGS, *flags, str(c_file), "-o", str(out), *libs, "-lm"],
            check=True,
            capture_output=True,
            timeout=600,
        )
        digest, size = _file_digest(out)
        record_tmp = Path(tmp) / record.name
        record_tmp.write_text(json.dumps({"sha256": digest, "size": size}) + "\n")
        # A directory (or anything else) in the way is removed first: os.replace cannot overwrite a directory.
        for target in (library, record):
            if os.path.isdir(target) and not os.path.islink(target):
                _remove(target)
        # The record goes last: until it is in place the library fails its check, and a reader that finds it so
        # waits for this lock and checks again.
        os.replace(out, library)
        os.replace(record_tmp, record)
