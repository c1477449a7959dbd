"""Where the shipped scenario files are: ./configs if present, else the source checkout's configs/."""
from __future__ import annotations

from pathlib import Path

REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def default_config(name: str) -> Path:
    local = Path("configs") / name
    return local if local.exists() else REPO_CONFIGS / name
