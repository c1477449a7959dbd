"""The one place ``elsync tune`` takes the config-key syntax and the sweep's pieces from.

``--set KEY=...`` keys are the config's (``gains.k3``, ``gains.k3[1]``, ``links[*].k3`` ...:
``config.parse_key``), the delay variants are the sweep's ``--seeds`` random-phase delays and a variant's
metrics are the sweep's metric row.
"""
from __future__ import annotations

from .. import config
from ..config import ConfigError, parse  # noqa: F401
from ..sim.sweep import METRIC_COLUMNS, SweepError, apply, metric_row, random_delays  # noqa: F401

__all__ = ["ConfigError", "parse", "METRIC_COLUMNS", "SweepError", "apply", "metric_row", "parse_key",
           "random_delays"]


def parse_key(key: str) -> tuple:
    """``config.parse_key``, its error worded as the sweep's (``--set KEY: ...``)."""
    try:
        return config.parse_key(key)
    except config.ConfigKeyError as exc:
        raise SweepError(f"--set {key}: {exc}") from None
