"""The sweep's map: each cell's outcome (diverged / ran to the end above the error bound / converged), the
theorem's checkable conditions per cell as check-gains decides them, the cells where all of them hold (or that
there is none), and the scenario's units in the labels. From hand-made result rows: no simulation."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

pytest.importorskip("matplotlib")

from elsync_rt import config  # noqa: E402
from elsync_rt.analysis import gaincheck  # noqa: E402
from elsync_rt.analysis.sweepplot import (  # noqa: E402
    axis_label, cell_outcomes, conditions_text, grid_conditions, sweep_figure,
)
from elsync_rt.sim.sweep import (  # noqa: E402
    ABOVE_BOUND, CONVERGED, DIVERGED, METRIC_COLUMNS, _read_yaml, _sweep_file, parse_set, random_delays,
)

from conftest import CONFIGS  # noqa: E402

SWEEP_FILE = CONFIGS / "sweeps" / "ch3_k3_delay.yaml"
K3, D = "gains.k3", "links[*].delay.amp"


def _base():
    base, source, _, _, _ = _sweep_file(SWEEP_FILE, _read_yaml(SWEEP_FILE), [], 0, None)
    return base, source


def _row(keys: dict, rms: float, diverged: bool = False, seed="") -> dict:
    row = {k: repr(float(v)) for k, v in keys.items()}
    row.update({c: "1.0" for c in METRIC_COLUMNS})
    row.update(seed=seed, rms_e_last5s=repr(rms), mean_sync_err=repr(rms / 2), diverged=str(diverged).lower(),
               diverged_at="3.0" if diverged else "")
    return row


@pytest.fixture(scope="module")
def k3_by_d():
    """k3 in {2, 500} against d in {0.02, 0.1}, two random delay realizations a cell: each outcome once."""
    base, source = _base()
    axes = [parse_set(f"{K3}=2,500"), parse_set(f"{D}=0.02,0.1")]
    rows = [_row({K3: 2, D: 0.02}, 1.6, seed="0"), _row({K3: 2, D: 0.02}, 1.7, seed="1"),
            _row({K3: 2, D: 0.1}, 140.9, seed="0"), _row({K3: 2, D: 0.1}, 1.5, seed="1"),
            _row({K3: 500, D: 0.02}, 2e4, diverged=True, seed="0"), _row({K3: 500, D: 0.02}, 3.0, seed="1"),
            _row({K3: 500, D: 0.1}, 4.7, seed="0"), _row({K3: 500, D: 0.1}, 4.6, seed="1")]
    return base, source, axes, rows


def _scenario(base: dict, source: str, seed: int | None = None, **keys) -> config.Scenario:
    """The variant as a user would write it: the keys set on the base, the seed's random delays."""
    raw = copy.deepcopy(base)
    for key, value in keys.items():
        axis = parse_set(f"{key}={value}")
        config.set_key(raw, axis.key, axis.path, axis.values[0])
    if seed is not None:
        random_delays(raw, seed)
    return config.parse(raw, source)


def _marks(fig) -> dict[str, set]:
    """Marker -> the (x, y) points the map's first axes draws with it."""
    out: dict[str, set] = {}
    for line in fig.axes[0].get_lines():
        x, y = line.get_xdata(), line.get_ydata()
        if len(x) and line.get_linestyle() in ("None", "none", ""):
            out.setdefault(line.get_marker(), set()).update(zip(np.round(x, 9), np.round(y, 9)))
    return out


def test_the_worst_seed_decides_a_cells_outcome(k3_by_d):
    _, _, _, rows = k3_by_d
    assert cell_outcomes(rows, [K3, D], 10.0) == {(2.0, 0.02): CONVERGED, (2.0, 0.1): ABOVE_BOUND,
                                                  (500.0, 0.02): DIVERGED, (500.0, 0.1): CONVERGED}
    # the bound is the reader's: above 1 deg, the converged cells are above it too
    assert set(cell_outcomes(rows, [K3, D], 1.0).values()) == {ABOVE_BOUND, DIVERGED}


def test_the_map_draws_diverged_above_bound_and_converged_apart(k3_by_d):
    base, source, axes, rows = k3_by_d
    fig, name = sweep_figure(rows, axes, base, source, 20.0, error_bound=10.0)
    assert name == "map.png"
    marks = _marks(fig)
    assert marks["x"] == {(500.0, 0.02)}  # diverged
    assert marks["o"] == {(2.0, 0.1)}  # ran to the end, its rms error past the bound
    assert marks["."] == {(2.0, 0.02), (500.0, 0.1)}  # converged
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("diverged" in t for t in legend)
    assert any("> 10 deg" in t for t in legend) and any("<= 10 deg" in t for t in legend)
    assert "sufficient, not necessary" in fig.legends[0].get_title().get_text()


def test_each_cells_conditions_are_check_gains_verdicts_and_the_all_hold_region_is_reported_empty(k3_by_d):
    base, source, axes, rows = k3_by_d
    grid = grid_conditions(rows, axes, base, source, 20.0)
    assert grid.kinds == ("d", "k3", "k5") and grid.theorem == "Theorem 3.1"
    for (k3, d), holds in grid.holds.items():  # a cell's condition holds on every link for every seed
        conds = [c for seed in (0, 1) for c in gaincheck.checkable(_scenario(base, source, seed, **{K3: k3, D: d}))]
        for kind in grid.kinds:
            assert holds[kind] == all(c.status == "holds" for c in conds if c.kind == kind)
    # the k3 bound (614 or more at d <= 0.02, 95 or less at 0.05 <= d <= 0.1) holds for k3 = 500 at d = 0.1 only
    assert {c: h["k3"] for c, h in grid.holds.items()} == {(2.0, 0.02): False, (2.0, 0.1): False,
                                                          (500.0, 0.02): False, (500.0, 0.1): True}
    assert grid.everywhere("k5") == "fails" and grid.everywhere("d") == "holds"
    assert not any(grid.all_hold(c) for c in grid.holds)
    text = conditions_text(grid)
    k5 = [c for k3 in (2, 500) for d in (0.02, 0.1) for seed in (0, 1)
          for c in gaincheck.checkable(_scenario(base, source, seed, **{K3: k3, D: d})) if c.kind == "k5"]
    k5_line = next(t for t in text if t.strip().startswith(gaincheck.LINK_CONDITIONS["k5"]))
    assert "FAILS in every cell" in k5_line
    assert f"{min(c.lhs_value for c in k5):.4g}" in k5_line and f"{max(c.rhs_value for c in k5):.4g}" in k5_line
    assert "holds in 1 of 4 cells" in next(t for t in text if t.strip().startswith("lambda_min(k3)"))
    assert "NO cell" in text[-1] and "sufficient, not necessary" in text[0]
    fig, _ = sweep_figure(rows, axes, base, source, 20.0)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "all checkable conditions hold (no cell)" in labels
    assert "NO cell" in "".join(t.get_text() for t in fig.texts)


def test_the_all_hold_region_is_hatched_where_it_is_not_empty():
    """alpha = 1e6 makes the alpha equality leave a large k5: with k3 = 500 at d = 0.1 every condition holds."""
    base, source = _base()
    for link in base["links"]:
        link["delay"]["amp"] = 0.1
    axes = [parse_set(f"{K3}=2,500"), parse_set("alpha=0.01,1e6")]
    rows = [_row({K3: k3, "alpha": a}, 2.0) for k3 in (2, 500) for a in (0.01, 1e6)]
    grid = grid_conditions(rows, axes, base, source, 20.0)
    assert [c for c in grid.holds if grid.all_hold(c)] == [(500.0, 1e6)]
    assert gaincheck.report(_scenario(base, source, **{K3: 500, "alpha": 1e6}))[1] == 0  # check-gains: no fails
    assert conditions_text(grid)[-1] == "all of them hold in 1 of 4 cells (hatched)"
    fig, _ = sweep_figure(rows, axes, base, source, 20.0)
    hatched = [p for p in fig.axes[0].patches if p.get_hatch()]
    assert len(hatched) == 1
    (x0, y0), w, h = hatched[0].get_xy(), hatched[0].get_width(), hatched[0].get_height()
    assert x0 < 500 < x0 + w and y0 < 1e6 < y0 + h
    assert "all checkable conditions hold" in [t.get_text() for t in fig.legends[0].get_texts()]


def test_labels_carry_the_scenarios_units_and_the_title_what_was_run(k3_by_d):
    base, source, axes, rows = k3_by_d
    fig, _ = sweep_figure(rows, axes, base, source, 20.0)
    title = fig._suptitle.get_text()
    for part in ("ch3-sim", "configs/ch3_sim.yaml", "law adaptive", "Theorem 3.1", "20 s", "mean sync error",
                 "rms |e| over the last 5 s"):
        assert part in title, part
    assert "deg" in fig.axes[1].get_ylabel() and "mm" not in fig.axes[1].get_ylabel()  # the colour bar
    assert fig.axes[0].get_ylabel() == f"{D} (s)" and fig.axes[0].get_xlabel() == K3
    assert axis_label("agents[0].q0", base) == "agents[0].q0 (deg)"  # ch3_sim's units.angle
    assert axis_label("links[0].delay.freq", base) == "links[0].delay.freq (rad/s)"
    # a task-space scenario: mm
    task_path = CONFIGS / "ch4_exp.yaml"
    task = yaml.safe_load(task_path.read_text())
    t_axes = [parse_set("gains.k3=1,2"), parse_set("alpha=0.1,0.2")]
    t_rows = [_row({"gains.k3": k, "alpha": a}, 1.0) for k in (1, 2) for a in (0.1, 0.2)]
    fig, _ = sweep_figure(t_rows, t_axes, task, str(task_path), None)
    assert "mm" in fig.axes[1].get_ylabel() and "deg" not in fig.axes[1].get_ylabel()
    assert "mm" in fig._suptitle.get_text() and "law robust_task" in fig._suptitle.get_text()


def test_one_axis_lines_mark_the_outcomes_too(k3_by_d):
    base, source, _, rows = k3_by_d
    one = [parse_set(f"{K3}=2,500")]
    rows = [{k: v for k, v in r.items() if k != D} for r in rows if r[D] == "0.1"]
    fig, name = sweep_figure(rows, one, base, source, 20.0, error_bound=10.0)
    assert name == "lines.png"
    marks = _marks(fig)
    assert {x for x, _ in marks["o"]} == {2.0} and {x for x, _ in marks["."]} == {500.0}
    assert fig.axes[0].get_ylabel() == "deg"


def test_a_condition_holds_in_a_cell_only_on_every_link():
    """ch3_sim's own links have different delay bounds: at k3 = 90 the k3 bound holds on some, not all."""
    path = CONFIGS / "ch3_sim.yaml"
    base = yaml.safe_load(path.read_text())
    axes = [parse_set(f"{K3}=90,5000"), parse_set("alpha=0.01,0.02")]
    rows = [_row({K3: k3, "alpha": a}, 2.0) for k3 in (90, 5000) for a in (0.01, 0.02)]
    grid = grid_conditions(rows, axes, base, str(path), None)
    per_link = {c.status for c in gaincheck.checkable(_scenario(base, str(path), **{K3: 90})) if c.kind == "k3"}
    assert per_link == {"holds", "fails"}
    assert not grid.holds[(90.0, 0.01)]["k3"] and grid.holds[(5000.0, 0.01)]["k3"]
