"""The model file ``elsync identify --out FILE`` writes and a config's ``params: FILE`` reads (YAML).

    model: touch3                       # the model the parameters belong to
    params: {a1: ..., ..., fd3: ...}    # under the model's own parameter names (the config's keys)
    std_errors: {a1: ..., ...}          # one standard error per parameter, same units
    fit: {...}                          # condition number, torque errors (training, held out), M(q) check
    logs: [{path, agent, samples, duration}, ...]   # the logs it came from
    elsync_rt: 0.1.0                    # the project version that wrote it
"""
from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np
import yaml

from . import models
from .paths import read_text

__all__ = ["ModelFileError", "project_version", "write", "read", "params_vector"]


class ModelFileError(ValueError):
    """A model file that cannot be used (one line)."""


def project_version() -> str:
    try:
        from importlib.metadata import version

        return version("elsync-rt")
    except Exception:  # noqa: BLE001 - not installed: the source tree
        return "unknown"


def _floats(v):
    return [float(x) for x in np.asarray(v, float).ravel()]


def fit_dict(fit, holdout: float) -> dict:
    d = {
        "method": ("weighted least squares (rows weighted by each joint's residual std), friction >= 0 "
                   "(scipy.optimize.lsq_linear), M(q) positive definite on a grid over the joint ranges"
                   + (" (constrained fit: the unconstrained estimate's M was not)" if fit.constrained else "")),
        "derivatives": f"Butterworth order 4 at {fit.cutoff_hz:g} Hz, forward-backward (scipy.signal.filtfilt), "
                       "central differences; the torque through the same filter",
        "condition_number": float(fit.cond),
        "samples": int(fit.samples),
        "rms_torque_error": _floats(fit.rms),
        "relative_torque_error": _floats(fit.rel_error),
        "relative_torque_error_all": float(fit.rel_error_all),
        "mass_positive_definite": bool(fit.mass_pd),
        "mass_min_eigenvalue": float(fit.min_eig),
        "constrained": bool(fit.constrained),
    }
    if fit.holdout_rel_error is not None:
        d["holdout"] = {"fraction": float(holdout), "samples": int(fit.holdout_samples),
                        "rms_torque_error": _floats(fit.holdout_rms),
                        "relative_torque_error": _floats(fit.holdout_rel_error),
                        "relative_torque_error_all": float(fit.holdout_rel_error_all)}
    d.update(fit.notes)
    return d


def write(path, fit, logs: list[dict], holdout: float = 0.0) -> dict:
    """Write ``fit`` (an :class:`estimate.Fit`) to ``path``; returns the document."""
    doc = {
        "model": fit.model,
        "params": {k: float(v) for k, v in zip(fit.names, fit.theta)},
        "std_errors": {k: float(v) for k, v in zip(fit.names, fit.stderr)},
        "fit": fit_dict(fit, holdout),
        "logs": logs,
        "elsync_rt": project_version(),
        "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    head = (f"# {fit.model} parameters identified by elsync identify from {len(logs)} log(s).\n"
            f"# Use in a config: agents[i].params: {Path(path).name} (simulated plant) or params_hat: "
            f"{Path(path).name} (the law's estimate).\n")
    Path(path).write_text(head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=110))
    return doc


def read(path) -> dict:
    """The document of a model file, checked: ``model`` a known model, ``params`` every one of its names."""
    try:
        doc = yaml.safe_load(read_text(path))
    except OSError as exc:
        raise ModelFileError(f"cannot read model file {path} ({exc.strerror})") from None
    except yaml.YAMLError:
        raise ModelFileError(f"model file {path}: not YAML") from None
    if not isinstance(doc, dict) or "model" not in doc or "params" not in doc:
        raise ModelFileError(f"model file {path}: expected the keys model and params (a file elsync identify "
                             "wrote)")
    if doc["model"] not in models.MODELS:
        raise ModelFileError(f"model file {path}: unknown model {doc['model']!r}")
    info = models.MODELS[doc["model"]]
    p = doc["params"]
    if not isinstance(p, dict) or set(p) != set(info.param_names):
        raise ModelFileError(f"model file {path}: params must name exactly {', '.join(info.param_names)}")
    return doc


def params_vector(path, model: str) -> list[float]:
    """``path``'s parameters of ``model`` in the model's order; ModelFileError if the file is of another
    model."""
    doc = read(path)
    if doc["model"] != model:
        raise ModelFileError(f"model file {path} holds parameters of model {doc['model']}, not {model}")
    names = models.MODELS[model].param_names
    try:
        return [float(doc["params"][k]) for k in names]
    except (TypeError, ValueError):
        raise ModelFileError(f"model file {path}: every parameter must be a number") from None
