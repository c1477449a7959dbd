"""The one place ``elsync tune`` takes the config-key syntax and the sweep's pieces from.

``--set KEY=...`` keys are the sweep's (``gains.k3``, ``gains.k3[1]``, ``links[*].k3`` ...), the delay
variants are the sweep's ``--seeds`` random-phase delays and a variant's metrics are the sweep's metric
row. They live in ``elsync_rt.sim.sweep`` for now; if they move, only these imports change.
"""
from __future__ import annotations

from ..config import ConfigError, parse  # noqa: F401
from ..sim.sweep import METRIC_COLUMNS, SweepError, apply, metric_row, parse_key, random_delays  # noqa: F401

__all__ = ["ConfigError", "parse", "METRIC_COLUMNS", "SweepError", "apply", "metric_row", "parse_key",
           "random_delays"]
