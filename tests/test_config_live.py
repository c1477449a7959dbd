"""``live.tunable``: which keys a live client may change, validated once at load (one line, exit 2)."""
import copy

import pytest
import yaml

from conftest import CONFIGS
from elsync_rt import config
from elsync_rt.cli import main
from elsync_rt.control.gains import GAMMA_B

CH3 = yaml.safe_load((CONFIGS / "ch3_exp.yaml").read_text())  # k3 [0.2, 0.4], k4 [0.03, 0.03]
CH4 = yaml.safe_load((CONFIGS / "ch4_sim.yaml").read_text())


def with_tunable(base, tunable, **top):
    data = copy.deepcopy(base)
    data.update(top)
    data["live"] = {"tunable": tunable}
    return data


def parse(data):
    return config.parse(data, "t.yaml")


def test_nothing_is_tunable_unless_the_config_says_so():
    assert config.load(CONFIGS / "ch3_exp.yaml").tunable == ()
    assert parse(with_tunable(CH3, None)).tunable == ()
    assert parse(with_tunable(CH3, {})).tunable == ()


def test_a_gain_of_every_link_resolves_to_each_receivers_link_entries():
    scen = parse(with_tunable(CH3, {"gains.k4": [0.0, 1.0]}))
    (tk,) = scen.tunable
    assert (tk.key, tk.lo, tk.hi, tk.value) == ("gains.k4", 0.0, 1.0, 0.03)
    # every link, every axis; the agent that applies it is the link's receiver
    assert {(t.agent, t.array, t.index) for t in tk.targets} == {
        (scen.links[l].receiver, "k4", (l, a)) for l in range(len(scen.links)) for a in range(2)}
    assert scen.tunable_key("gains.k4") is tk and scen.tunable_key("gains.k3") is None


def test_per_axis_per_link_and_parameter_gains():
    scen = parse(with_tunable(CH3, {"gains.k3[1]": [0.1, 2.0], "links[0].k4": [0.0, 1.0],
                                    "gains.gamma_b[1]": [0.0, 1.0], "gains.gamma_theta[0]": [0.0, 1.0]}))
    got = {tk.key: tk for tk in scen.tunable}
    assert got["gains.k3[1]"].value == 0.4
    assert {t.index[1] for t in got["gains.k3[1]"].targets} == {1}
    # a link without its own k4 gets one (both axes), as a sweep's --set links[0].k4=... does
    assert [(t.agent, t.index) for t in got["links[0].k4"].targets] == [(scen.links[0].receiver, (0, 0)),
                                                                       (scen.links[0].receiver, (0, 1))]
    assert {(t.array, t.index) for t in got["gains.gamma_b[1]"].targets} == {("gains", (GAMMA_B, 1))}
    assert len(got["gains.gamma_b[1]"].targets) == len(scen.agents)
    assert {(t.array, t.index) for t in got["gains.gamma_theta[0]"].targets} == {("gamma_theta", (0,))}


def test_a_link_with_its_own_gain_is_not_moved_by_the_top_level_one():
    data = copy.deepcopy(CH3)
    data["gains"]["k3"] = 0.3
    data["links"][1]["k3"] = [0.5, 0.5]
    scen = parse(with_tunable(data, {"gains.k3": [0.1, 2.0]}))
    assert {t.index[0] for t in scen.tunable[0].targets} == {0, 2}


def test_the_config_can_be_re_read_from_a_log():
    """/config of a live log holds the live section; the re-run resolves the same targets from it."""
    data = with_tunable(CH3, {"gains.k4": [0.0, 1.0]})
    a = parse(data)
    b = config.parse_logged({**copy.deepcopy(data), "_source": {"kind": "live"}}, "log.mcap")
    assert a.tunable == b.tunable


BAD = [
    # (tunable mapping, top-level overrides, the key named, words of the reason)
    ({"gains.k3": [0.1, 2.0]}, {}, "live.tunable.gains.k3", "2 different values (0.2, 0.4)"),
    ({"gains.k1": [1, 50]}, {}, "live.tunable.gains.k1", "filter's discretization"),
    ({"gains.k2[0]": [1, 50]}, {}, "live.tunable.gains.k2[0]", "filter's discretization"),
    ({"alpha": [0, 1]}, {}, "live.tunable.alpha", "not tunable live: it changes alpha"),
    ({"agents[0].q0": [0, 1]}, {}, "live.tunable.agents[0].q0", "not tunable live"),
    ({"links[0].delay.mean": [0.1, 0.2]}, {}, "live.tunable.links[0].delay.mean", "not tunable live"),
    ({"gains.beta": [0, 1]}, {}, "live.tunable.gains.beta", "changes nothing law adaptive reads"),
    ({"gains.k9": [0, 1]}, {}, "live.tunable.gains.k9", "unknown key"),
    ({"gains.k4": [0.1, 1.0]}, {}, "live.tunable.gains.k4", "config's value 0.03 is outside the bounds [0.1, 1]"),
    ({"gains.k4": [-1.0, 1.0]}, {}, "live.tunable.gains.k4", "lower bound -1 is not a valid value"),
    ({"gains.k4": [1.0, 0.0]}, {}, "live.tunable.gains.k4", "expected lo < hi"),
    ({"gains.k4": 0.5}, {}, "live.tunable.gains.k4", "expected bounds [lo, hi]"),
    ({"gains.k4": [0, "x"]}, {}, "live.tunable.gains.k4[1]", "expected a number"),
    ({"gains..k4": [0, 1]}, {}, "live.tunable.gains..k4", "cannot read the key"),
    ({"links[9].k4": [0, 1]}, {}, "live.tunable.links[9].k4", "no [9]"),
    (["gains.k4"], {}, "live.tunable", "expected a mapping"),
]


@pytest.mark.parametrize("tunable,top,key,words", BAD)
def test_a_bad_tunable_is_one_clear_error(tunable, top, key, words):
    with pytest.raises(config.ConfigError) as info:
        parse(with_tunable(CH3, tunable, **top))
    assert info.value.key == key, str(info.value)
    assert words in info.value.message, str(info.value)


def test_unknown_live_keys_and_the_task_space_law():
    with pytest.raises(config.ConfigError) as info:
        parse({**copy.deepcopy(CH3), "live": {"tuneable": {}}})
    assert info.value.key == "live.tuneable" and "unknown key" in info.value.message
    scen = parse(with_tunable(CH4, {"gains.beta[0]": [0.0, 100.0]}))  # robust: beta is read every tick
    assert scen.tunable[0].targets


def test_a_bad_tunable_exits_2_with_one_line(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(with_tunable(CH3, {"gains.k1": [1, 50]})))
    code = main(["check-gains", str(p)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "live.tunable.gains.k1" in err and "filter" in err
