"""Figures (elsync_rt.analysis.plot) and the thesis reproduction (elsync_rt.analysis.reproduce)."""
from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIGS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JOINT_FIGURES = {"positions.png", "errors.png", "sync_errors.png", "theta_hat.png", "b_hat.png", "control.png"}


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG after checking it decodes to a non-blank image."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert len(data) > 15_000, f"{path} is suspiciously small ({len(data)} bytes)"
    w, h = struct.unpack(">II", data[16:24])
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    assert img.shape[:2] == (h, w)
    assert float(np.std(img[..., :3])) > 0.01, f"{path} is blank"
    return w, h


def check_pngs(paths, expected: set[str]) -> dict[str, tuple[int, int]]:
    paths = [Path(p) for p in paths]
    assert {p.name for p in paths} == expected
    return {p.name: png_size(p) for p in paths}


@pytest.fixture(scope="module")
def sim_logs(tmp_path_factory):
    """ch3_sim for 3 s, sync on and off, written by ``elsync sim``."""
    pytest.importorskip("matplotlib")
    from elsync_rt.cli import main

    d = tmp_path_factory.mktemp("simlogs")
    on, off = d / "ch3-on.mcap", d / "ch3-off.mcap"
    cfg = str(CONFIGS / "ch3_sim.yaml")
    assert main(["sim", cfg, "--duration", "3", "--out", str(on)]) == 0
    assert main(["sim", cfg, "--duration", "3", "--no-sync", "--out", str(off)]) == 0
    return on, off


@pytest.fixture(scope="module")
def single_figures(sim_logs, tmp_path_factory):
    """The figure set of the sync-on simulation log alone: {name: (width, height)}."""
    from elsync_rt.analysis.plot import plot_logs

    return check_pngs(plot_logs([str(sim_logs[0])], tmp_path_factory.mktemp("one")), JOINT_FIGURES)


def test_simulation_log_figures(single_figures):
    assert all(w > 400 and h > 300 for w, h in single_figures.values())


def test_sync_on_off_side_by_side(sim_logs, single_figures, tmp_path):
    from elsync_rt.analysis.plot import SYNC_OFF_TITLE, SYNC_ON_TITLE, from_logs, plot_logs

    on, off = sim_logs
    runs = from_logs([off, on])
    assert [r.sync for r in runs] == [False, True] and all(len(r.agents) == 5 for r in runs)
    assert runs[0].title() == SYNC_OFF_TITLE and runs[1].title() == SYNC_ON_TITLE
    single = single_figures
    pair = check_pngs(plot_logs([off, on], tmp_path / "pair"), JOINT_FIGURES)
    for name in JOINT_FIGURES:  # two columns: about twice as wide, same height
        assert pair[name][0] > 1.7 * single[name][0]
        assert pair[name][1] == single[name][1]
    labelled = plot_logs([on, off], tmp_path / "labelled", labels=["coupled", "alone"])
    check_pngs(labelled, JOINT_FIGURES)
    with pytest.raises(ValueError, match="labels"):
        plot_logs([on, off], tmp_path / "bad", labels=["only one"])


def test_desired_trajectory_matches_the_logged_errors(sim_logs):
    """q_d recomputed from /config equals q + e as the simulator logged them."""
    from elsync_rt.analysis.plot import _desired, from_logs

    (run,) = from_logs([sim_logs[0]])
    a = run.agents[0]
    qd = _desired(run, a.t[::97])
    np.testing.assert_allclose(qd, (a.q + a.e)[::97], atol=1e-9)
    assert run.scenario.duration == pytest.approx(3.0) and run.sync


def _write_agent_logs(result, out_dir: Path, drop: dict[int, slice]) -> list[Path]:
    """Split a simulated run into per-agent logs with the live schema (a few ticks dropped per agent)."""
    from elsync_rt.log import McapLogWriter, encode
    from elsync_rt.log.schema import CONFIG_TOPIC, register_topic, state_topic

    scen = result.scenario
    cfg = dict(scen.raw, sync=scen.sync, duration=scen.duration)
    paths = []
    for i, a in enumerate(scen.agents):
        p = out_dir / f"{scen.name}-agent{a.id}.mcap"
        keep = np.ones(len(result.t), dtype=bool)
        if a.id in drop:
            keep[drop[a.id]] = False
        w = McapLogWriter(str(p))
        try:
            w.write(register_topic(w, CONFIG_TOPIC), 0, encode({**cfg, "_source": {"kind": "live", "agent": a.id}}))
            ch = register_topic(w, state_topic(a.id))
            for k in np.flatnonzero(keep):
                msg = {"t": float(result.t[k]), "q": result.q[i, k], "e": result.e[i, k], "ef": result.ef[i, k],
                       "tau": result.tau[i, k], "theta_hat": result.theta_hat[i, k], "b_hat": result.b_hat[i, k]}
                w.write(ch, int(round(result.t[k] * 1e9)), encode(msg))
        finally:
            w.close()
        paths.append(p)
    return paths


def test_per_agent_logs_are_merged_and_aligned_by_tick(tmp_path):
    pytest.importorskip("matplotlib")
    from elsync_rt import config
    from elsync_rt.analysis.plot import _sync_pairs, from_logs, plot_logs
    from elsync_rt.sim.engine import simulate

    result = simulate(config.load(CONFIGS / "ch3_exp.yaml").with_overrides(duration=1.0))
    paths = _write_agent_logs(result, tmp_path, {2: slice(100, 250), 3: slice(600, 610)})
    (run,) = from_logs(paths[::-1])
    assert [a.id for a in run.agents] == [1, 2, 3] and run.sync
    assert len(run.agent(2).tick) == len(result.t) - 150
    assert sorted(run.links) == [(1, 3), (2, 1), (3, 2)]
    for i, j, t, d in _sync_pairs(run):
        ticks = np.rint(t / run.scenario.dt).astype(int)
        gone = set(range(100, 250)) if 2 in (i, j) else set()
        gone |= set(range(600, 610)) if 3 in (i, j) else set()
        assert len(ticks) == len(result.t) - len(gone) and not gone & set(ticks.tolist())
        ii, jj = run.scenario.agent_index(i), run.scenario.agent_index(j)
        np.testing.assert_allclose(d, result.q[ii, ticks] - result.q[jj, ticks])
    check_pngs(plot_logs(paths, tmp_path / "figs"), JOINT_FIGURES)


def test_live_run_logs(tmp_path):
    """Three agent processes on loopback (``elsync launch``), sync on: one figure set from their three logs."""
    pytest.importorskip("matplotlib")
    from livehelpers import scenario_file

    from elsync_rt.analysis.plot import from_logs, plot_logs

    cfg = scenario_file(tmp_path)
    out = tmp_path / "live"
    proc = subprocess.run([sys.executable, "-m", "elsync_rt.cli", "launch", str(cfg), "--duration", "3",
                           "--no-realtime", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    logs = sorted(out.glob("*.mcap"))
    assert len(logs) == 3
    (run,) = from_logs(logs)
    assert [a.id for a in run.agents] == [1, 2, 3]
    assert all(a.t[-1] == pytest.approx(3.0, abs=0.01) for a in run.agents)
    check_pngs(plot_logs(logs, tmp_path / "figs"), JOINT_FIGURES)


def test_task_space_figures_from_arrays(tmp_path):
    pytest.importorskip("matplotlib")
    from elsync_rt import config
    from elsync_rt.analysis.plot import from_result, plot_runs
    from elsync_rt.sim.engine import simulate

    scen = config.load(CONFIGS / "ch4_exp.yaml").with_overrides(duration=2.0)
    runs = [from_result(simulate(scen.with_overrides(sync=s))) for s in (False, True)]
    figs = plot_runs(runs, tmp_path)
    check_pngs(figs, {"positions.png", "path.png", "joints.png", "errors.png", "sync_errors.png", "b_hat.png",
                      "control.png", "force.png"})


def test_unreadable_logs_are_value_errors(tmp_path):
    pytest.importorskip("matplotlib")
    from elsync_rt.analysis.plot import plot_logs

    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    for bad in (tmp_path / "missing.mcap", not_mcap):
        with pytest.raises(ValueError, match="cannot read the log"):
            plot_logs([bad], tmp_path / "figs")
    with pytest.raises(ValueError, match="no log"):
        plot_logs([], tmp_path / "figs")


def test_plot_unavailable_without_matplotlib(monkeypatch, tmp_path):
    from elsync_rt.analysis import plot, reproduce

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(plot.PlotUnavailable) as exc:
        plot.plot_logs([str(tmp_path / "any.mcap")], tmp_path / "figs")
    msg = str(exc.value)
    assert "pip install 'elsync-rt[plot]'" in msg and "pip install -e '.[plot]'" in msg
    with pytest.raises(plot.PlotUnavailable):
        reproduce.reproduce(tmp_path / "rep", duration=1.0)
    assert not (tmp_path / "rep" / "RESULTS.md").exists()


def test_reproduce_writes_table_and_figures(tmp_path):
    pytest.importorskip("matplotlib")
    from elsync_rt.analysis.reproduce import SCENARIOS, reproduce

    md = reproduce(tmp_path / "rep", duration=1.5)
    assert md == tmp_path / "rep" / "RESULTS.md"
    text = md.read_text(encoding="utf-8")
    rows = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert len(rows) == 10
    for (stem, section, _, _), pair in zip(SCENARIOS, zip(rows[::2], rows[1::2])):
        assert pair[0].startswith(f"| `{stem}` | {section} | on")
        assert pair[1].startswith(f"| `{stem}` | {section} | off")
        for row in pair:
            cells = [c.strip() for c in row.strip("|").split(" | ")]
            assert cells[3] == ("mm" if stem in ("ch4_exp", "ch5_sim") else "deg")
            assert all(np.isfinite(float(c)) for c in cells[4:9]), row
    links = re.findall(r"\]\(([^)]+)\)", text)
    assert len(links) > 40
    for link in links:
        target = md.parent / link
        assert target.exists(), link
        assert target.suffix == ".png"
    for stem, *_ in SCENARIOS:
        assert (md.parent / stem / "positions.png").exists()
        png_size(md.parent / stem / "positions.png")
    assert "ch3_sim/theta_hat.png" in text and "ch4_exp/force.png" in text and "ch5_sim/path.png" in text
