"""Build our C sources with gcc, cached by hash: the stand-in HD library (``hd_standin.c``)
and the Touch's native servo callback (``hd_servo.c``).

>>> from devices.hdbuild import build_standin
>>> lib = build_standin("/tmp/hd")          # -> /tmp/hd/libhd_standin-<hash>.so
>>> TouchDevice(library_path=str(lib)).start()

The output name carries a hash of the sources, the compiler command and the
flags, so an edited source rebuilds and an unchanged one is reused.  The
library is compiled to a temporary name and renamed into place, so parallel
builds (pytest-xdist, several agents) never see a half-written file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["build_standin", "build_servo", "standin_sources", "servo_source", "BuildError", "CFLAGS",
           "default_cache_dir"]

CFLAGS = ("-shared", "-fPIC", "-O2", "-pthread")
LIBS = ("-lm",)
_HERE = Path(__file__).resolve().parent


class BuildError(RuntimeError):
    """The stand-in library could not be built (no compiler, compile error)."""


def standin_sources() -> tuple[Path, Path]:
    """Paths of ``hd_standin.c`` and ``hd_standin.h`` shipped in the package."""
    return _HERE / "hd_standin.c", _HERE / "hd_standin.h"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/elsync-rt/hd_standin`` (``~/.cache/...`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "elsync-rt" / "hd_standin"


def servo_source() -> Path:
    """Path of ``hd_servo.c``, the native servo callback of :class:`devices.touch.TouchDevice`."""
    return _HERE / "hd_servo.c"


def build_standin(out_dir: str | os.PathLike | None = None, *, cc: str | None = None) -> Path:
    """Compile the stand-in HD library into ``out_dir`` and return its path.

    ``cc`` defaults to ``$CC`` or ``gcc``.  Reuses an existing build with the
    same source hash.  Raises :class:`BuildError` with the compiler's output
    on failure.
    """
    src_c, src_h = standin_sources()
    return _build("libhd_standin", (src_c, src_h), src_c, out_dir, cc, "the HD stand-in")


def build_servo(out_dir: str | os.PathLike | None = None, *, cc: str | None = None) -> Path:
    """Compile the native servo callback (``hd_servo.c``) and return the library's path.

    The Touch driver needs it (the servo callback must not be Python); it is
    built on first use with the system compiler and cached like the stand-in.
    """
    src = servo_source()
    return _build("libelsync_servo", (src,), src, out_dir, cc, "the native servo callback")


def _build(stem: str, hashed: tuple[Path, ...], src_c: Path, out_dir, cc: str | None, what: str) -> Path:
    out = Path(out_dir) if out_dir is not None else default_cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    cc = cc or os.environ.get("CC") or "gcc"
    h = hashlib.sha256()
    for p in hashed:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(" ".join((cc, *CFLAGS, *LIBS)).encode())
    target = out / f"{stem}-{h.hexdigest()[:16]}.so"
    if target.is_file():
        return target
    if shutil.which(cc) is None:
        raise BuildError(f"cannot build {what}: compiler {cc!r} not found on PATH (install gcc)")
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}-", suffix=".so", dir=out)
    os.close(fd)
    cmd = [cc, *CFLAGS, "-I", str(src_c.parent), str(src_c), "-o", tmp, *LIBS]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise BuildError(f"cannot build {what}: {' '.join(cmd)} exited "
                             f"{res.returncode}:\n{res.stderr.strip()}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target
