"""Configuration errors: one line on stderr naming the file, the key and what was expected; exit 2."""
import copy
import subprocess
import sys

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings, strategies as st

from conftest import CONFIGS, SCENARIOS
from elsync_rt import config
from elsync_rt.cli import main

CH3 = yaml.safe_load((CONFIGS / "ch3_sim.yaml").read_text())
CH5 = yaml.safe_load((CONFIGS / "ch5_sim.yaml").read_text())


def run_cli(argv, capsys):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def write(tmp_path, data, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def mutate(base, path, value):
    data = copy.deepcopy(base)
    node = data
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_configs_load(name):
    scen = config.load(CONFIGS / f"{name}.yaml")
    assert scen.agents and scen.links


CASES = [
    # (mutation path, value, expected key in the message, expected words)
    (("gains", "k1"), [6, 15, 3], "gains.k1", "list of 2 numbers"),
    (("gains", "k2"), [6, float("nan")], "gains.k2[1]", "finite"),
    (("gains", "gamma"), [10, -5], "gains.gamma[1]", ">= 0.0"),
    (("gains", "gamma_theta"), [80, 10, 10], "gains.gamma_theta", "list of 5 numbers"),
    (("gains", "bogus"), 1, "gains.bogus", "unknown key"),
    (("colour",), "red", "colour", "unknown key"),
    (("duration",), -1, "duration", "positive"),
    (("dt",), 0, "dt", "positive"),
    (("law",), "pid", "law", "one of adaptive"),
    (("model",), "puma560", "model", "one of planar2"),
    (("agents", 0, "q0"), [30], "agents[0] (id 1).q0", "list of 2 numbers"),
    (("agents", 0, "id"), 2, "agents[1].id", "duplicate agent id 2"),
    (("agents", 0, "params", "p1"), "heavy", "agents[0] (id 1).params[0]", "expected a number"),
    (("agents", 0, "address"), "localhost", "agents[0] (id 1).address", "host:port"),
    (("links", 0, "from"), 9, "links[0].from", "agent 9, which is not in agents"),
    (("links", 0, "to"), 3, "links[0]", "to itself"),
    (("links", 0, "delay"), {"mean": 0.1, "amp": 0.06, "freq": 20.0}, "links[0].delay", "d_ij = sup|dT/dt| < 1"),
    (("links", 0, "delay"), {"mean": 0.01, "amp": 0.06, "freq": 1.0}, "links[0].delay", "never be negative"),
    (("links", 0, "delay"), "soon", "links[0].delay", "expected a mapping"),
    (("disturbances", 0, "axis"), 3, "disturbances[0].axis", "expected 1..2"),
    (("disturbances", 0, "stop"), 20.0, "disturbances[0].stop", "stop > start"),
    (("agents",), [], "agents", "non-empty list"),
    (("gains", "k3"), KeyError, "gains.k3", "missing"),
    # a path the OS refuses outright (Python raises ValueError, not OSError)
    (("agents", 0, "params"), "touch\x00.yaml", "agents[0] (id 1).params", "null byte"),
]


@pytest.mark.parametrize("path,value,key,words", CASES, ids=[".".join(map(str, c[0])) for c in CASES])
def test_bad_config_exits_2_with_one_line(tmp_path, capsys, path, value, key, words):
    p = write(tmp_path, mutate(CH3, path, value))
    code, out, err = run_cli(["sim", str(p), "--no-log"], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(p) in lines[0] and key in lines[0] and words in lines[0], lines[0]
    assert "Traceback" not in err and out == ""


def test_yaml_syntax_error_names_the_line(tmp_path, capsys):
    p = write(tmp_path, "law: adaptive\nmodel: planar2\ngains: {k1: [1, 2]\nagents: []\n")
    code, _, err = run_cli(["sim", str(p)], capsys)
    assert code == 2 and "line 4" in err and "YAML syntax error" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("text,words", [("", "empty"), ("# only a comment\n", "empty"),
                                        ("- 1\n- 2\n", "expected a mapping, got a list"),
                                        ("42\n", "expected a mapping")])
def test_empty_or_non_mapping_top_level(tmp_path, capsys, text, words):
    p = write(tmp_path, text)
    code, _, err = run_cli(["check-gains", str(p)], capsys)
    assert code == 2 and words in err


def test_missing_file(capsys):
    code, _, err = run_cli(["sim", "/nonexistent/x.yaml"], capsys)
    assert code == 2 and "/nonexistent/x.yaml" in err and "cannot read" in err
    code, _, err = run_cli(["sim", "x\x00.yaml"], capsys)
    assert code == 2 and "null byte" in err and len(err.strip().splitlines()) == 1


def test_a_file_that_is_not_utf8_text_is_a_config_error(tmp_path, capsys):
    p = tmp_path / "binary.yaml"
    p.write_bytes(b"\xff\xfe law: adaptive\n")
    code, _, err = run_cli(["sim", str(p)], capsys)
    assert code == 2 and str(p) in err and "not UTF-8 text" in err and len(err.strip().splitlines()) == 1


def test_thesis_528_trajectory_is_out_of_reach(tmp_path, capsys):
    data = copy.deepcopy(CH5)
    data["desired"] = [{"offset": 0.6, "terms": [{"amp": 0.1, "freq": 1.0, "wave": "cos"}]},
                       {"offset": 0.9, "terms": [{"amp": -0.1, "freq": 1.0}]}]
    p = write(tmp_path, data)
    code, _, err = run_cli(["sim", str(p), "--no-log"], capsys)
    assert code == 2 and "out of reach of agent 1" in err and "reach 0.700 m" in err


def test_negative_duration_on_the_command_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", str(CONFIGS / "ch3_sim.yaml"), "--duration", "-3"])
    assert exc.value.code == 2
    assert "positive number of seconds" in capsys.readouterr().err


def test_unknown_option_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", str(CONFIGS / "ch3_sim.yaml"), "--turbo"])
    assert exc.value.code == 2


def test_scalar_gain_means_every_axis():
    scen = config.parse(mutate(CH3, ("gains", "k2"), 6), "x")
    np.testing.assert_array_equal(scen.agents[0].gains[1], [6.0, 6.0])


def test_agent_gain_override():
    data = mutate(CH3, ("agents", 1, "gains"), {"k1": [1, 2]})
    scen = config.parse(data, "x")
    np.testing.assert_array_equal(scen.agents[1].gains[0], [1.0, 2.0])
    np.testing.assert_array_equal(scen.agents[0].gains[0], [6.0, 15.0])


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True),
                     st.text(max_size=5))
_nodes = st.recursive(_scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                      st.dictionaries(st.text(max_size=6), kids, max_size=4)),
                      max_leaves=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path_index=st.integers(0, 10_000), value=_nodes)
@example(
    path_index=0,
    value={'\n': None},
)  # a key with a newline: the one-line error must show it quoted
def test_property_any_mutation_is_accepted_or_a_config_error(path_index, value):
    """Replacing any node of a valid config by arbitrary data never escapes as another exception."""
    paths = []

    def walk(node, prefix):
        paths.append(prefix)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, prefix + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, prefix + (i,))

    walk(CH3, ())
    path = paths[path_index % len(paths)]
    data = mutate(CH3, path, value) if path else value
    try:
        scen = config.parse(data, "prop.yaml")
    except config.ConfigError as exc:
        assert str(exc).startswith("prop.yaml") and "\n" not in str(exc)
    else:
        assert scen.agents


def test_cli_subprocess_exit_code(tmp_path):
    p = write(tmp_path, mutate(CH3, ("gains", "k1"), [1]))
    r = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "sim", str(p)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "gains.k1" in r.stderr
