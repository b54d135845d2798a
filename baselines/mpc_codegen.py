"""Compiled CasADi Functions for the MPC's real-time iteration: C code generation, a per-user cache of the compiled
libraries keyed by a hash of the generated source, and the CasADi VM as the fallback where no C compiler exists.

The generated source is a function of the problem alone (grid, robot, weights, constraint settings), so its hash is
the cache key: a second policy on the same problem, an unpickled policy or a pool worker loads the library instead
of compiling it again. Libraries are written under a temporary name and renamed into place, so concurrent
processes never load a half-written file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Sequence

import casadi as ca

#: Compiler flags of the generated code; part of the cache key.
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno")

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
        warnings.warn(f"{reason}: the MPC's real-time iteration runs its linearization in the CasADi virtual machine "
                      "instead of compiled C (same plans, a few times slower). Install a C compiler (gcc) or set CC "
                      "to use compiled code", RuntimeWarning, stacklevel=3)


def compile_functions(functions: Sequence[ca.Function], prefix: str, mode: str = "auto") -> tuple[list[ca.Function], bool]:
    """The Functions compiled to C (loaded from the cache when present), or the Functions themselves.

    :param functions: CasADi Functions (SX, no free variables) with distinct names.
    :param prefix: a readable prefix of the library's file name.
    :param mode: ``"auto"`` (compile if a C compiler exists, else the VM with a one-time warning), ``"c"``
        (compile, raise if impossible) or ``"vm"`` (never compile).
    :return: the Functions to call, in order, and whether they are compiled code.
    :raises RuntimeError: ``mode="c"`` and no compiler, or the compiler failed.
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
        library = compile_library(gen.dump(), prefix, cc)
    except (OSError, subprocess.CalledProcessError) as error:
        if mode == "c":
            raise RuntimeError(f"compiling the MPC's generated code failed: {error}") from error
        _warn_vm(f"compiling the MPC's generated code failed ({error})")
        return list(functions), False
    return [ca.external(f.name(), str(library)) for f in functions], True


def compile_library(source: str, prefix: str, cc: str, flags: Sequence[str] = (), libs: Sequence[str] = ()) -> Path:
    """The shared library of C ``source``: from the cache, else compiled into it now.

    :param prefix: a readable prefix of the library's file name.
    :param cc: the compiler (see :func:`find_compiler`).
    :param flags: compiler flags besides :data:`CFLAGS` (include directories).
    :param libs: linker arguments after the source (libraries, their directories, rpaths).
    :return: the library's path, ``<prefix>_<hash>.so`` in :func:`cache_dir`; the hash covers CasADi's version,
        the compiler, every flag and the source.
    :raises OSError, subprocess.CalledProcessError: the compiler could not run or failed.
    """
    key = hashlib.sha256("\n".join((ca.__version__, cc, *CFLAGS, *flags, *libs, source)).encode()).hexdigest()[:20]
    library = cache_dir() / f"{prefix}_{key}.so"
    if not library.exists():
        _compile(source, library, cc, flags, libs)
    return library


def _compile(source: str, library: Path, cc: str, flags: Sequence[str], libs: Sequence[str]) -> None:
    """Compile ``source`` into ``library``, atomically (temporary name, then rename)."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        c_file = Path(tmp) / "gen.c"
        c_file.write_text(source)
        out = Path(tmp) / library.name
        subprocess.run([cc, *CFLAGS, *flags, str(c_file), "-o", str(out), *libs, "-lm"], check=True,
                       capture_output=True, timeout=600)
        os.replace(out, library)
