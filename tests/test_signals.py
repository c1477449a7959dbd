"""Desired trajectories and delays: exact derivatives, rate bounds, YAML as data."""
import math

import numpy as np
import pytest

from elsync_rt import config
from elsync_rt.models.signals import TERM_WIDTH, eval_scalar, evaluate, lower_bound, rate_bound


def _thesis_337():
    d = config.parse(yaml_scenario(), "t").desired
    return d.offset, d.terms


def yaml_scenario(**over):
    base = {
        "law": "adaptive", "model": "planar2", "units": {"angle": "deg"},
        "desired": [{"offset": 0.0, "terms": [{"amp": 22.92, "freq": 1.5, "ramp": 0.3}]},
                    {"offset": -11.45, "terms": [{"amp": 22.92, "freq": 1.5, "ramp": 0.3}]}],
        "gains": {"k1": [6, 15], "k2": [6, 6], "k3": [60, 100], "k4": [3, 1], "gamma": [10, 5],
                  "gamma_theta": [80, 10, 10, 100, 100], "gamma_b": [3, 8]},
        "agents": [{"id": 1, "q0": [30, 30]}, {"id": 2, "q0": [10, 10]}],
        "links": [{"from": 1, "to": 2, "delay": {"mean": 0.1, "amp": 0.06, "freq": 1.0}}],
    }
    base.update(over)
    return base


def test_thesis_337_values_in_radians():
    off, terms = _thesis_337()
    t = 2.0
    v = evaluate(off, terms, np.array([t]))[0, 0]
    g = 1 - math.exp(-0.3 * t ** 3)
    expect = np.radians([22.92 * math.sin(1.5 * t) * g, -11.45 + 22.92 * math.sin(1.5 * t) * g])
    np.testing.assert_allclose(v, expect, rtol=1e-14)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_derivatives_match_finite_differences(order):
    off, terms = _thesis_337()
    h = 1e-5
    for t in np.linspace(0.0, 6.0, 25):
        ts = np.array([t - h, t + h])
        both = evaluate(off, terms, ts)
        fd = (both[1, order - 1] - both[0, order - 1]) / (2 * h)
        exact = evaluate(off, terms, np.array([t]))[0, order]
        np.testing.assert_allclose(exact, fd, atol=1e-6 * (1 + np.abs(exact).max()))


def test_cosine_and_sine_terms():
    terms = np.array([[0, 2.0, 3.0, math.pi / 2, 0.0]])
    out = evaluate(np.zeros(1), terms, np.array([0.7]))[0]
    assert out[0, 0] == pytest.approx(2 * math.cos(2.1))
    assert out[3, 0] == pytest.approx(2 * 27 * math.sin(2.1))


def test_delay_rate_and_lower_bound():
    terms = np.array([[0, 0.14, 0.3, 0.0, 0.0]])
    assert rate_bound(terms) == pytest.approx(0.042)
    assert lower_bound(0.15, terms) == pytest.approx(0.01)
    assert eval_scalar(math.pi / 0.6, 0.15, terms) == pytest.approx(0.29)
    assert rate_bound(np.zeros((0, TERM_WIDTH))) == 0.0


def test_yaml_strings_are_never_code(tmp_path):
    # a would-be expression is just a wrong type, reported as such
    bad = yaml_scenario(desired=["__import__('os').system('echo pwned')", 0.0])
    with pytest.raises(config.ConfigError, match=r"desired\[0\]: expected a mapping"):
        config.parse(bad, "x.yaml")
