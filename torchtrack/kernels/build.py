"""Building and loading the kernels' shared library.

The sources (``common.h`` and one ``.cpp`` per kernel family beside this file) are compiled
together by the system's C++ compiler (``$CXX``, default ``c++``) with ``FLAGS`` into
``$XDG_CACHE_HOME/torchtrack`` (default ``~/.cache/torchtrack``), once per key: the platform and
architecture, the compiler (its resolved path and the first line of its ``--version``), the
flags and the sources' contents. A library built for another machine, compiler or source is
never loaded. ``torch.utils.cpp_extension`` is the alternative; it needs ninja and compiles the
torch headers, which these kernels do not use.

After loading, every symbol of ``signatures.KERNELS`` gets its ctypes ``argtypes`` from that
table, and the ``<symbol>_signature()`` string the library reports for it (made by the compiler
from the C declaration, ``common.h``) must equal the table's: a mismatch raises
``SignatureMismatch`` instead of passing arguments the C side would misread.

No compiler, a failed build or a library that does not load is logged as a WARNING with the
reason, and the PyTorch reference runs; ``TORCHTRACK_FUSED=0`` is a choice, logged at INFO.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from torchtrack.kernels.signatures import symbols

log = logging.getLogger("torchtrack.kernels")

HERE = Path(__file__).parent
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-fno-math-errno", "-ffp-contract=off")


class SignatureMismatch(RuntimeError):
    """The library's C declarations disagree with ``signatures.KERNELS``."""


def sources() -> list[Path]:
    """The .cpp files compiled into the library, in a fixed order."""
    return sorted(HERE.glob("*.cpp"))


def headers() -> list[Path]:
    return sorted(HERE.glob("*.h"))


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchtrack"


def compiler() -> tuple[str, str]:
    """The C++ compiler's resolved path and the first line of its ``--version``; OSError (with the
    reason) where there is none that runs."""
    name = os.environ.get("CXX", "c++")
    path = shutil.which(name)
    if path is None:
        raise OSError(f"no C++ compiler {name!r} on the PATH (set CXX to one)")
    path = os.path.realpath(path)
    try:
        out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=60, check=True)
    except (subprocess.SubprocessError, OSError) as e:
        raise OSError(f"the C++ compiler {path} does not run ({e})") from None
    return path, (out.stdout.strip().splitlines() or [""])[0]


def cache_key(compiler_path: str, version: str) -> str:
    """What the built library depends on, hashed: platform, architecture, compiler, flags, sources."""
    h = hashlib.sha256()
    for part in (sys.platform, platform.machine(), compiler_path, version, *FLAGS):
        h.update(part.encode() + b"\0")
    for f in headers() + sources():
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _build(compiler_path: str, path: Path) -> None:
    """Compile the sources into ``path``: built beside it and renamed, so processes building at
    once never load half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        subprocess.run([compiler_path, *FLAGS, *map(str, sources()), "-o", tmp], check=True, capture_output=True,
                       text=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_signatures(lib: ctypes.CDLL) -> None:
    """Set every kernel's ctypes ``argtypes`` / ``restype`` from ``signatures.KERNELS`` and compare
    the library's own ``<symbol>_signature()`` with it: SignatureMismatch on any difference."""
    wrong = []
    for kernel, suffix in symbols():
        symbol = kernel.symbol(suffix)
        expected = kernel.c_signature(suffix)
        try:
            report = getattr(lib, symbol + "_signature")
            fn = getattr(lib, symbol)
        except AttributeError:
            wrong.append(f"{symbol}: not exported (expected {expected})")
            continue
        report.argtypes, report.restype = [], ctypes.c_char_p
        actual = report().decode()
        if actual != expected:
            wrong.append(f"{symbol}: the library has {actual}, signatures.py {expected}")
        fn.argtypes, fn.restype = kernel.argtypes(), None
    if wrong:
        raise SignatureMismatch("the fused kernels' C declarations disagree with torchtrack/kernels/signatures.py:\n"
                                + "\n".join(wrong))


def load() -> ctypes.CDLL | None:
    """The library, built first where it is not cached; None (logged) where it cannot be had."""
    if os.environ.get("TORCHTRACK_FUSED", "1") == "0":
        log.info("fused kernels off (TORCHTRACK_FUSED=0): the PyTorch reference runs")
        return None
    try:
        cxx, version = compiler()
        path = cache_dir() / f"fused-{cache_key(cxx, version)}.so"
        if not path.exists():
            _build(cxx, path)
        lib = ctypes.CDLL(str(path))
    except subprocess.CalledProcessError as e:
        detail = " ".join(e.stderr.strip().splitlines()[-3:]) or f"exit status {e.returncode}"
        log.warning("fused kernels not built (the compiler failed: %s): the PyTorch reference runs", detail)
        return None
    except OSError as e:
        log.warning("fused kernels not built (%s): the PyTorch reference runs", e)
        return None
    check_signatures(lib)
    return lib
