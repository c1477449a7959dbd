"""Where the shipped scenario files are (./configs if present, else the source checkout's configs/), and the
reading of a file a config or the command line names."""
from __future__ import annotations

import errno
from pathlib import Path

REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def default_config(name: str) -> Path:
    local = Path("configs") / name
    return local if local.exists() else REPO_CONFIGS / name


def read_bytes(path) -> bytes:
    """The bytes of the file ``path``. Whatever stops the read is an ``OSError`` with its reason in
    ``strerror``, so a caller reports one error: the OS's own, or a path the OS cannot take (a null byte in
    it, which Python refuses with ValueError before it asks)."""
    if "\x00" in str(path):
        raise OSError(errno.EINVAL, "a null byte in the path")
    return Path(path).read_bytes()


def read_text(path) -> str:
    """The UTF-8 text of the file ``path``; as ``read_bytes``, and bytes that are not UTF-8 text are an
    ``OSError`` too."""
    data = read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise OSError(errno.EILSEQ, f"not UTF-8 text at byte {exc.start}") from None
