"""``elsync device check`` against the C stand-in, run as a user runs it (a subprocess)."""
from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from elsync_rt.runtime import devicecheck
from livehelpers import scenario_file

ROW = re.compile(r"^  (\S.{%d}) (ok|WARN|FAILED)\s" % (devicecheck.NAME_W - 1))
SERVO = re.compile(r"servo period p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms")
FAST = ("--seconds", "1", "--readout", "0.5")


def elsync(*args, env=None, timeout=90):
    e = {k: v for k, v in os.environ.items() if not k.startswith(("HD_STANDIN_", "GTDD_HOME"))}
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "elsync_rt.cli", *args], capture_output=True, text=True,
                          env=e, timeout=timeout)


def rows(text: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        m = ROW.match(line)
        if m:
            out[m.group(1).strip()] = m.group(2)
    return out


def remedies(text: str, row: str) -> list[str]:
    """The '->' lines under a row."""
    lines = text.splitlines()
    i = next(k for k, l in enumerate(lines) if ROW.match(l) and ROW.match(l).group(1).strip() == row)
    out = []
    for l in lines[i + 1:]:
        if l.strip().startswith("->"):
            out.append(l.strip()[3:])
        else:
            break
    return out


def assert_no_traceback(r):
    assert "Traceback" not in r.stdout + r.stderr


def assert_exit_matches_rows(r, found):
    """Exit 1 iff a row FAILED; on a loaded test machine only the servo rate may fail (it measures the
    machine), every other check must pass."""
    failed = {n for n, s in found.items() if s == "FAILED"}
    assert failed <= {"servo rate"}, r.stdout
    assert r.returncode == (1 if failed else 0), r.stdout + r.stderr


@pytest.fixture(scope="module")
def plain(standin):
    return elsync("device", "check", "--library", str(standin), *FAST)


def test_every_check_runs_in_order_and_passes(plain, standin):
    r = plain
    assert_no_traceback(r)
    found = rows(r.stdout)
    assert list(found) == ["library loads", "device initializes", "calibration", "servo rate", "joint readout",
                           "position readout"], r.stdout
    for name in ("library loads", "device initializes", "calibration", "joint readout", "position readout"):
        assert found[name] == "ok", r.stdout
    assert_exit_matches_rows(r, found)
    assert "model 'Touch'" in r.stdout and "nominal max force 3.30 N, continuous 0.88 N" in r.stdout
    assert "style INKWELL, state OK" in r.stdout
    assert "waist" in r.stdout and "shoulder" in r.stdout and "elbow" in r.stdout
    assert "x right, y up, z toward the user" in r.stdout
    # the readout: 0.5 s at 5 Hz = 3 samples per phase, each a line with the three named values
    assert len(re.findall(r"t +[\d.]+ s +waist +[-+][\d.]+ +shoulder +[-+][\d.]+ +elbow +[-+][\d.]+", r.stdout)) == 3
    assert len(re.findall(r"t +[\d.]+ s +x +[-+][\d.]+ +y +[-+][\d.]+ +z +[-+][\d.]+", r.stdout)) == 3
    assert r.stdout.strip().splitlines()[-1].startswith("result: ")


def test_servo_period_line(plain):
    lines = [l for l in plain.stdout.splitlines() if "servo period" in l]
    assert len(lines) == 1 and rows(lines[0]) and "servo rate" in lines[0]
    p50, p99, mx = (float(v) for v in SERVO.search(lines[0]).groups())
    assert re.search(r"servo period .* p99 [\d.]+ ms", lines[0])
    assert 0.9 < p50 < 1.1 and p50 <= p99 <= mx + 0.005          # ms, the stand-in ticks at 1 kHz
    status = rows(lines[0])["servo rate"]
    assert status == devicecheck.servo_verdict({"p99": p99 / 1e3, "max": mx / 1e3}, 0.005) or "HD codes" in lines[0]


def test_torque_test_from_a_config(tmp_path, standin):
    # the agent's device settings apply: a generous stall timeout, so a busy test machine does not
    # stop the pulses (the check itself is the same)
    cfg = scenario_file(tmp_path, "ch3_exp", device={"type": "touch", "library": str(standin),
                                                     "name": "Default Device", "torque_limit": [0.2, 0.2],
                                                     "stall_timeout": 0.1})
    r = elsync("device", "check", "--config", str(cfg), "--id", "2", "--seconds", "0.5", "--readout", "0.2",
               "--torque-test")
    assert_no_traceback(r)
    found = rows(r.stdout)
    assert list(found)[-1] == "torque test", r.stdout
    assert f"({cfg}, agent 2)" in r.stdout.splitlines()[0]
    assert_exit_matches_rows(r, found)
    safety = [l for l in r.stdout.splitlines() if "SAFETY" in l]
    assert len(safety) == 1 and "0.05 N m" in safety[0]
    assert r.stdout.index("SAFETY") < r.stdout.index("waist    +0.05")
    signs = dict(re.findall(r"^\s+(waist|shoulder|elbow)\s+\+0\.05 N m for [\d.]+ s: moved +[-+][\d.]+ deg +"
                            r"(\+ as expected|-|no motion)$", r.stdout, re.M))
    assert set(signs) == {"waist", "shoulder", "elbow"}, r.stdout
    # the stand-in's waist has no gravity and the elbow's gravity torque (0.033 N m at most) is below the
    # pulse: both move with the torque.  The shoulder rests on its stop with 0.099 N m of gravity, more
    # than the pulse: whatever it reports is right.
    assert signs["waist"] == "+ as expected" and signs["elbow"] == "+ as expected"
    assert found["torque test"] in ("ok", "WARN")


def test_a_missing_library_is_one_line_and_exit_2(tmp_path):
    path = tmp_path / "nowhere" / "libHD.so"
    r = elsync("device", "check", "--library", str(path))
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and str(path) in r.stderr
    assert_no_traceback(r)
    r = elsync("device", "check", "--library", "libHD-not-installed.so")
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1
    assert "libHD-not-installed.so" in r.stderr and "LD_LIBRARY_PATH" in r.stderr


def test_a_missing_touch_driver_library_is_named(tmp_path):
    """libHD.so is there but its Touch driver library is not: the dlopen error names it."""
    (tmp_path / "io.c").write_text("int get_phantom_pos(void) { return 0; }\n")
    (tmp_path / "hd.c").write_text("extern int get_phantom_pos(void);\nint hdInitDevice(void) { return get_phantom_pos(); }\n")
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(tmp_path / "libPhantomIOLib42.so"), str(tmp_path / "io.c")],
                   check=True)
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(tmp_path / "libHD.so"), str(tmp_path / "hd.c"),
                    f"-L{tmp_path}", "-lPhantomIOLib42"], check=True)
    (tmp_path / "libPhantomIOLib42.so").unlink()
    r = elsync("device", "check", "--library", str(tmp_path / "libHD.so"))
    assert_no_traceback(r)
    assert r.returncode == 2 and rows(r.stdout) == {"library loads": "FAILED"}
    assert "needs libPhantomIOLib42.so" in r.stdout
    assert "install the Touch device driver" in remedies(r.stdout, "library loads")[0]


def test_not_an_hd_library():
    r = elsync("device", "check", "--library", "libm.so.6")
    assert r.returncode == 2 and rows(r.stdout) == {"library loads": "FAILED"}
    assert "not an HD library" in r.stdout and "hdInitDevice" in r.stdout
    assert_no_traceback(r)


def test_wrong_device_name_hints(tmp_path, standin):
    home = tmp_path / "3dsystems"
    (home / "config").mkdir(parents=True)
    (home / "config" / "Default Device.config").write_text("")
    # the library by its bare name, found by the loader on LD_LIBRARY_PATH
    r = elsync("device", "check", "--library", standin.name, "--name", "Bad Device", *FAST,
               env={"GTDD_HOME": str(home), "LD_LIBRARY_PATH": str(standin.parent)})
    assert_no_traceback(r)
    assert r.returncode == 1
    assert rows(r.stdout) == {"library loads": "ok", "device initializes": "FAILED"}
    assert f"{standin.name} (from {standin})" in r.stdout
    assert "HD_DEVICE_FAULT" in r.stdout
    hints = remedies(r.stdout, "device initializes")
    assert hints[0].startswith("device name 'Bad Device'") and "Touch_Setup" in hints[0]
    assert "configured here: Default Device" in hints[0]
    assert any(h.startswith("device node:") and ("dialout" in h or "readable and writable" in h) for h in hints)
    assert any(f"GTDD_HOME={home} exists, but has no config/Bad Device.config (configured: Default Device)" in h
               for h in hints)
    assert "not run: calibration, servo rate" in r.stdout


def test_calibration_needs_the_inkwell(standin):
    r = elsync("device", "check", "--library", str(standin), *FAST, env={"HD_STANDIN_CALIBRATION": "needs_manual_input"})
    assert_no_traceback(r)
    assert r.returncode == 1
    found = rows(r.stdout)
    assert found == {"library loads": "ok", "device initializes": "ok", "calibration": "FAILED"}, r.stdout
    assert "state NEEDS_MANUAL_INPUT" in r.stdout
    assert remedies(r.stdout, "calibration") == ["put the stylus in the inkwell and run the check again"]


def test_init_error_comm_config_points_at_gtdd_home(tmp_path, standin):
    r = elsync("device", "check", "--library", str(standin), *FAST,
               env={"HD_STANDIN_INIT_ERROR": "HD_COMM_CONFIG_ERROR", "GTDD_HOME": str(tmp_path / "absent")})
    assert_no_traceback(r)
    assert r.returncode == 1
    assert rows(r.stdout) == {"library loads": "ok", "device initializes": "FAILED"}
    assert "HD_COMM_CONFIG_ERROR" in r.stdout
    hints = remedies(r.stdout, "device initializes")
    assert hints[0] == (f"driver configuration: GTDD_HOME={tmp_path / 'absent'} does not exist "
                        "(point it at the driver's directory)")


def test_servo_rate_jitter_is_reported(standin):
    r = elsync("device", "check", "--library", str(standin), "--seconds", "1", "--readout", "0.2",
               env={"HD_STANDIN_RATE": "700-900"})
    assert_no_traceback(r)
    line = next(l for l in r.stdout.splitlines() if "servo period" in l)
    p50 = float(SERVO.search(line).group(1))
    assert p50 > 1.05 and rows(line)["servo rate"] in ("WARN", "FAILED")
    assert "wants a steady 1 kHz" in remedies(r.stdout, "servo rate")[0]


def test_a_fault_while_servoing_stops_the_check(standin):
    r = elsync("device", "check", "--library", str(standin), "--seconds", "1", "--readout", "0.2",
               env={"HD_STANDIN_INJECT": "HD_COMM_ERROR@600"})
    assert_no_traceback(r)
    assert r.returncode == 1
    assert list(rows(r.stdout).items())[-1] == ("servo rate", "FAILED"), r.stdout
    assert "HD_COMM_ERROR while servoing" in r.stdout
    assert "not run: joint readout, position readout" in r.stdout


def test_config_usage_errors(tmp_path, standin, capsys):
    from elsync_rt import cli

    cfg = scenario_file(tmp_path, "ch3_exp", device={"torque_limit": [0.2, 0.2]})   # simulated devices
    for args, text in ((["--id", "1"], "not touch"), ([], "--config needs --id"), (["--id", "9"], "no such agent")):
        assert cli.main(["device", "check", "--config", str(cfg), *args]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and text in err, err
    with pytest.raises(SystemExit) as exc:       # argparse: --library and --config exclude each other
        cli.main(["device", "check", "--config", str(cfg), "--library", str(standin)])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err


def test_help():
    r = elsync("device", "check", "--help")
    assert r.returncode == 0 and "usage: elsync device check" in r.stdout
    for opt in ("--library", "--config", "--id", "--name", "--seconds", "--readout", "--torque-test"):
        assert opt in r.stdout


def test_agent_with_an_uncalibrated_touch_exits_2(tmp_path, standin):
    cfg = scenario_file(tmp_path, "ch3_exp", device={"type": "touch", "library": str(standin),
                                                     "name": "Default Device", "torque_limit": [0.2, 0.2]})
    r = elsync("agent", "--config", str(cfg), "--id", "1", "--out", str(tmp_path / "a1.mcap"), "--duration", "1",
               "--no-realtime", env={"HD_STANDIN_CALIBRATION": "needs_manual_input"})
    assert r.returncode == 2, r.stderr
    lines = [l for l in r.stderr.strip().splitlines() if l.startswith("elsync agent 1:")]
    assert len(lines) == 1 and "inkwell" in lines[0]
    assert_no_traceback(r)


def test_an_unexpected_error_is_one_line(monkeypatch, capsys):
    from elsync_rt import cli

    def boom(*a, **k):
        raise RuntimeError("something\nbroke")

    monkeypatch.setattr(devicecheck, "run", boom)
    assert cli.main(["device", "check", "--library", "libHD.so"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "elsync device check: unexpected error: RuntimeError: something broke"


# ---- the hints, in process ---------------------------------------------------------------------------
def test_gtdd_home_hint(tmp_path):
    assert "GTDD_HOME is not set" in devicecheck.gtdd_home_hint("Default Device", env={})
    assert "does not exist" in devicecheck.gtdd_home_hint("X", env={"GTDD_HOME": str(tmp_path / "no")})
    assert "has no config/" in devicecheck.gtdd_home_hint("X", env={"GTDD_HOME": str(tmp_path)})
    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "Default Device.config").write_text("")
    assert devicecheck.gtdd_home_hint("Default Device", env={"GTDD_HOME": str(tmp_path)}).endswith(
        "config/Default Device.config is there")
    assert "configured: Default Device" in devicecheck.gtdd_home_hint("Lab", env={"GTDD_HOME": str(tmp_path)})


def test_load_failure_kinds():
    f = devicecheck.load_failure
    assert f("/opt/x/libHD.so", "/opt/x/libHD.so: cannot open shared object file: No such file or directory")[0] \
        == "missing"
    assert f("libHD.so", "libHD.so: cannot open shared object file: No such file or directory")[0] == "missing"
    kind, detail, rem = f("/usr/lib/libHD.so", "libPhantomIOLib42.so: cannot open shared object file: No such file "
                          "or directory")
    assert kind == "dependency" and "libPhantomIOLib42.so" in detail and "Touch device driver" in rem[0]
    kind, _, rem = f("/usr/lib/libHD.so", "libncurses.so.5: cannot open shared object file: No such file")
    assert kind == "dependency" and "ldd /usr/lib/libHD.so" in rem[0]
    assert f("/usr/lib/libHD.so", "/usr/lib/libHD.so: cannot open shared object file: Permission denied")[0] \
        == "other"


def test_motion_signs_and_servo_verdict():
    import math

    assert devicecheck.classify_motion(math.radians(3)) == "+ as expected"
    assert devicecheck.classify_motion(math.radians(-3)) == "-"
    assert devicecheck.classify_motion(math.radians(0.1)) == "no motion"
    v = devicecheck.servo_verdict
    assert v({"p99": 1.04e-3, "max": 1.9e-3}, 0.005) == "ok"
    assert v({"p99": 1.2e-3, "max": 1.9e-3}, 0.005) == "WARN"
    assert v({"p99": 1.0e-3, "max": 2.5e-3}, 0.005) == "WARN"
    assert v({"p99": 1.0e-3, "max": 6e-3}, 0.005) == "FAILED"
