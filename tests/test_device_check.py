"""``elsync device check`` against the C stand-in, run as a user runs it (a subprocess)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from types import SimpleNamespace

import pytest

from elsync_rt.runtime import devicecheck
from clirun import run_cli
from livehelpers import scenario_file

ROW = re.compile(r"^  (\S.{%d}) (ok|WARN|FAILED)\s" % (devicecheck.NAME_W - 1))
SERVO = re.compile(r"servo period p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms")
FAST = ("--seconds", "1", "--readout", "0.5")
#: the rows that look at the machine, not the device (their verdict depends on where the tests run)
MACHINE_ROWS = ("environment", "device node")
#: the servo verdict's reasons that measure the machine (its scheduling), not the device's rate
MACHINE_SERVO_REASONS = {"stall", "irregular", "gap"}
REPORT_ROW_KEYS = {"name", "verdict", "message", "hints"}
MACHINE_KEYS = {"os", "kernel", "python", "elsync_rt", "user", "groups", "GTDD_HOME", "device_nodes", "euid",
                "sudo_user"}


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


def device_rows(found: dict[str, str]) -> dict[str, str]:
    """The rows without the machine's (environment, device node)."""
    return {k: v for k, v in found.items() if k not in MACHINE_ROWS}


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
def plain_report(tmp_path_factory):
    return tmp_path_factory.mktemp("report") / "plain.json"


@pytest.fixture(scope="module")
def plain(standin, plain_report):
    return elsync("device", "check", "--library", str(standin), *FAST, "--report", str(plain_report))


def test_every_check_runs_in_order_and_passes(plain, standin):
    r = plain
    assert_no_traceback(r)
    found = rows(r.stdout)
    assert list(found) == ["library loads", "environment", "device node", "device initializes", "calibration",
                           "servo rate", "joint readout", "position readout"], r.stdout
    assert all(found[n] in ("ok", "WARN") for n in MACHINE_ROWS), r.stdout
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
    assert r.stdout.strip().splitlines()[-2].startswith("result: ")
    assert r.stdout.strip().splitlines()[-1].startswith("report: ")


def test_servo_period_line(plain, plain_report):
    # the check's row (a WARN on a loaded machine adds a remedy line that speaks of servo periods too)
    lines = [l for l in plain.stdout.splitlines() if l.strip().startswith("servo rate")]
    assert len(lines) == 1 and rows(lines[0]) and "servo period" in lines[0]
    p50, p99, mx = (float(v) for v in SERVO.search(lines[0]).groups())
    assert re.search(r"servo period .* p99 [\d.]+ ms", lines[0])
    assert 0.9 < p50 < 1.1 and p50 <= p99 <= mx + 0.005          # ms, the stand-in ticks at 1 kHz
    hz = int(re.search(r"; rate (\d+) Hz \((\d+)-(\d+) Hz over \d+ windows", lines[0]).group(1))
    assert 900 < hz < 1100
    # the verdict is the criterion's on the measured values (the report has them), WARN on top for HD codes
    servo = json.loads(plain_report.read_text())["servo"]
    assert abs(servo["p50_s"] * 1e3 - p50) < 5e-4 and abs(servo["max_s"] * 1e3 - mx) < 5e-4
    status = rows(lines[0])["servo rate"]
    verdict = devicecheck.servo_verdict({"p50": servo["p50_s"], "p99": servo["p99_s"], "max": servo["max_s"]}, 0.005,
                                        servo["window_rates_hz"])
    assert verdict == servo["verdict"]
    assert status == verdict or (status == "WARN" and "HD codes" in lines[0])


def test_the_report_of_a_passing_run(plain, plain_report):
    rep = json.loads(plain_report.read_text())
    assert rep["exit_code"] == plain.returncode
    assert [r["name"] for r in rep["rows"]] == list(rows(plain.stdout))
    assert all(set(r) == REPORT_ROW_KEYS and r["verdict"] in ("ok", "WARN", "FAILED") for r in rep["rows"])
    assert rep["target"]["device_name"] == "Default Device" and rep["target"]["library_loaded_from"]
    dev = rep["device"]
    assert dev["model"] == "Touch" and dev["max_force_N"] == pytest.approx(3.3) and \
        dev["continuous_force_N"] == pytest.approx(0.88)
    assert dev["calibration"]["style"] == "INKWELL" and dev["calibration"]["state"] == "OK"
    servo = rep["servo"]
    for k in ("p50_s", "p99_s", "max_s", "rate_hz", "rate_median_hz", "rate_range_hz", "frames", "verdict"):
        assert k in servo, k
    assert set(rep["readout"]) == {"joint", "cartesian"}
    joint = rep["readout"]["joint"]
    assert joint["axes"] == ["waist", "shoulder", "elbow"] and len(joint["samples"]) == 3
    assert len(rep["readout"]["cartesian"]["range"]) == 3
    assert MACHINE_KEYS <= set(rep["machine"]) and rep["machine"]["elsync_rt"]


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
    r = run_cli("device", "check", "--library", path)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and str(path) in r.stderr
    assert_no_traceback(r)
    r = run_cli("device", "check", "--library", "libHD-not-installed.so")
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
    r = run_cli("device", "check", "--library", tmp_path / "libHD.so")
    assert_no_traceback(r)
    assert r.returncode == 2 and rows(r.stdout) == {"library loads": "FAILED"}
    assert "needs libPhantomIOLib42.so" in r.stdout
    assert "install the Touch device driver" in remedies(r.stdout, "library loads")[0]


def test_not_an_hd_library():
    r = run_cli("device", "check", "--library", "libm.so.6")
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
    assert device_rows(rows(r.stdout)) == {"library loads": "ok", "device initializes": "FAILED"}
    assert f"{standin.name} (from {standin})" in r.stdout
    assert "HD_DEVICE_FAULT" in r.stdout
    hints = remedies(r.stdout, "device initializes")
    assert hints[0].startswith("device name 'Bad Device'") and "Touch_Setup" in hints[0]
    assert "configured here: Default Device" in hints[0] and "try --name default" in hints[0]
    assert any(h.startswith("device node:") and ("dialout" in h or "readable and writable" in h) for h in hints)
    assert any(f"GTDD_HOME={home} exists, but has no config/Bad Device.config (configured: Default Device)" in h
               for h in hints)
    assert "not run: calibration, servo rate" in r.stdout


def test_calibration_needs_the_inkwell(standin):
    r = elsync("device", "check", "--library", str(standin), *FAST, env={"HD_STANDIN_CALIBRATION": "needs_manual_input"})
    assert_no_traceback(r)
    assert r.returncode == 1
    found = device_rows(rows(r.stdout))
    assert found == {"library loads": "ok", "device initializes": "ok", "calibration": "FAILED"}, r.stdout
    assert "state NEEDS_MANUAL_INPUT" in r.stdout
    assert remedies(r.stdout, "calibration") == ["put the stylus in the inkwell and run the check again"]


def test_init_error_comm_config_points_at_gtdd_home(tmp_path, standin):
    r = elsync("device", "check", "--library", str(standin), *FAST,
               env={"HD_STANDIN_INIT_ERROR": "HD_COMM_CONFIG_ERROR", "GTDD_HOME": str(tmp_path / "absent")})
    assert_no_traceback(r)
    assert r.returncode == 1
    assert device_rows(rows(r.stdout)) == {"library loads": "ok", "device initializes": "FAILED"}
    assert "HD_COMM_CONFIG_ERROR" in r.stdout
    hints = remedies(r.stdout, "device initializes")
    assert hints[0] == (f"driver configuration: GTDD_HOME={tmp_path / 'absent'} does not exist "
                        "(point it at the driver's directory)")


def test_a_touch_at_700_to_900_hz_passes(standin, tmp_path):
    """The USB Touch's servo runs at 700-900 Hz (not the 1 kHz asked for): the agent's loop follows the
    device clock, so a steady rate there passes, and the line names it."""
    report = tmp_path / "r.json"
    r = elsync("device", "check", "--library", str(standin), "--seconds", "1", "--readout", "0.2",
               "--report", str(report), env={"HD_STANDIN_RATE": "700-900"})
    assert_no_traceback(r)
    line = next(l for l in r.stdout.splitlines() if "servo period" in l)
    p50 = float(SERVO.search(line).group(1))
    assert 1.1 < p50 < 1.43                                      # ms: periods drawn in [1/900, 1/700] s
    hz, lo, hi = (int(v) for v in re.search(r"; rate (\d+) Hz \((\d+)-(\d+) Hz over \d+ windows", line).groups())
    assert 700 <= lo <= hz <= hi <= 900, line
    assert "follows the device clock" in line and "a slower servo is fine" in line
    servo = json.loads(report.read_text())["servo"]
    # the rate itself is no reason to warn: only the machine's gaps may be (a loaded test machine can hold
    # the stand-in's servo thread past the 5 ms stall timeout; the verdict is the criterion's on them)
    assert set(servo["reasons"]) <= MACHINE_SERVO_REASONS, servo
    p = {"p50": servo["p50_s"], "p99": servo["p99_s"], "max": servo["max_s"]}
    assert devicecheck.servo_assess(p, 0.005, servo["window_rates_hz"]) == (servo["verdict"], servo["reasons"])
    assert 700 <= servo["rate_range_hz"][0] <= servo["rate_range_hz"][1] <= 900
    # the row is the verdict; WARN on top of ok only for HD codes the stand-in's arm raised while settling
    row = rows(line)["servo rate"]
    assert row == servo["verdict"] or (row == "WARN" and servo["verdict"] == "ok" and "HD codes while idle" in line)
    assert_exit_matches_rows(r, rows(r.stdout))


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
    r = run_cli("device", "check", "--help")
    assert r.returncode == 0 and "usage: elsync device check" in r.stdout
    for opt in ("--library", "--config", "--id", "--name", "--seconds", "--readout", "--torque-test", "--report"):
        assert opt in r.stdout
    text = " ".join(r.stdout.split())
    assert "HD_DEFAULT_DEVICE" in text and "the 2022 drivers with custom names" in text
    assert "some Linux setups need the configured name" in text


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

def test_servo_criterion():
    a = devicecheck.servo_assess

    def p(p50, p99, mx):                  # ms
        return {"p50": p50 / 1e3, "p99": p99 / 1e3, "max": mx / 1e3}

    assert a(p(1.0, 1.04, 1.9), 0.005) == ("ok", [])
    assert a(p(1.0, 1.3, 2.5), 0.005) == ("ok", [])                       # the VM's timer: still steady
    assert a(p(1.265, 1.425, 1.6), 0.005, [782, 793]) == ("ok", [])       # a USB Touch at 700-900 Hz
    assert a(p(1.4, 1.43, 2.0), 0.005, [705, 715]) == ("ok", [])
    assert a(p(1.0, 1.6, 2.0), 0.005) == ("WARN", ["irregular"])          # p99 above 1.5 medians
    assert a(p(1.0, 1.1, 3.5), 0.005) == ("WARN", ["gap"])                # near the 5 ms stall timeout
    assert a(p(1.0, 1.1, 3.5), 0.1) == ("ok", [])                         # ... a config's longer one
    assert a(p(1.0, 1.0, 6.0), 0.005) == ("FAILED", ["stall"])
    assert a(p(1.7, 1.8, 2.0), 0.005) == ("WARN", ["slow"])               # 590 Hz
    assert a(p(1.3, 1.4, 2.0), 0.005, [790, 640]) == ("WARN", ["slow"])   # a window dips below 700 Hz
    assert a(p(0.8, 0.85, 1.0), 0.005) == ("WARN", ["fast"])              # 1250 Hz
    assert a(p(1.265, 1.425, 1.6), 0.005, clock="timer") == ("WARN", ["timer"])
    assert a(p(1.0, 1.04, 1.9), 0.005, clock="timer") == ("ok", [])
    assert devicecheck.servo_verdict(p(1.0, 1.0, 6.0), 0.005) == "FAILED"
    assert devicecheck.window_rates([(0, 0), (100, 100_000_000), (200, 200_000_000), (290, 300_000_000)], 0.2) \
        == pytest.approx([1000.0])
    assert devicecheck.window_rates([(0, 0), (80, 100_000_000), (160, 200_000_000), (240, 300_000_000),
                                     (330, 400_000_000)], 0.2) == pytest.approx([800.0, 850.0])


# ---- HD_DEFAULT_DEVICE ------------------------------------------------------------------------------------
def test_name_default_passes_hd_default_device(standin, tmp_path, monkeypatch, capsys):
    import devices.touch as touch
    from elsync_rt import cli

    assert devicecheck.device_name_arg("default") is None and devicecheck.device_name_arg("Default") is None
    assert devicecheck.device_name_arg("Default Device") == "Default Device"
    names = []

    class Spy(touch.TouchDevice):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            names.append(self.device_name)

    monkeypatch.setattr(touch, "TouchDevice", Spy)
    report = tmp_path / "r.json"
    code = cli.main(["device", "check", "--library", str(standin), "--name", "default", "--seconds", "0.3",
                     "--readout", "0.2", "--report", str(report)])
    out = capsys.readouterr().out
    assert out.splitlines()[0].endswith("device HD_DEFAULT_DEVICE"), out
    assert rows(out)["device initializes"] == "ok" and code in (0, 1)
    assert names and all(n is None for n in names)          # TouchDevice(device_name=None): hdInitDevice(NULL)
    rep = json.loads(report.read_text())
    assert rep["target"]["device_name"] is None and rep["target"]["device_name_text"] == "HD_DEFAULT_DEVICE"
    # from a config: --name default replaces the config's name; without it the config's name is used as written
    cfg = scenario_file(tmp_path, "ch3_exp", device={"type": "touch", "library": str(standin), "name": "Lab Touch",
                                                     "torque_limit": [0.2, 0.2], "clock": "timer"})
    assert devicecheck.target_from_config(str(cfg), 2, name="default").name is None
    t = devicecheck.target_from_config(str(cfg), 2)
    assert t.name == "Lab Touch" and t.clock == "timer"
    assert devicecheck.name_hint(None, env={}).startswith("device name HD_DEFAULT_DEVICE (--name default)")


# ---- the environment: sudo and GTDD_HOME ------------------------------------------------------------------
def test_sudo_without_gtdd_home_warns(tmp_path):
    check = devicecheck.environment_check
    for env, euid in (({"SUDO_USER": "alice"}, 0), ({}, 0)):
        verdict, msg, hints = check("Default Device", env=env, euid=euid)
        assert verdict == "WARN" and "GTDD_HOME is not set" in msg and "env_reset" in msg, msg
        assert "sudo -E" in hints[0] and "sudo env GTDD_HOME=$GTDD_HOME" in hints[0]
        assert "device node" in hints[1] and "without sudo" in hints[1]
    assert "run with sudo by alice" in check("Default Device", env={"SUDO_USER": "alice"}, euid=0)[1]
    home = tmp_path / "3dsystems"
    (home / "config").mkdir(parents=True)
    (home / "config" / "Default Device.config").write_text("")
    verdict, msg, hints = check("Default Device", env={"GTDD_HOME": str(home), "SUDO_USER": "alice"}, euid=0)
    assert verdict == "ok" and "Default Device.config is there" in msg and "without sudo" in msg   # sudo -E
    assert check("Default Device", env={"GTDD_HOME": str(home)}, euid=1000) == (
        "ok", f"GTDD_HOME={home} exists, config/Default Device.config is there", [])
    verdict, msg, hints = check("Lab", env={"GTDD_HOME": str(home)}, euid=1000)
    assert verdict == "WARN" and "has no config/Lab.config" in msg and "Touch_Setup" in hints[0]
    verdict, msg, _ = check(None, env={"GTDD_HOME": str(home)}, euid=1000)          # HD_DEFAULT_DEVICE
    assert verdict == "ok" and "config/ is there" in msg
    assert check("Default Device", env={}, euid=1000)[0] == "WARN"              # not set, no sudo


# ---- device nodes -----------------------------------------------------------------------------------------
def _node(dev, sysfs, name, mode, uevent=None):
    path = dev / name
    path.write_text("")
    path.chmod(mode)
    if uevent is not None:
        d = sysfs / ("hidraw" if name.startswith("hidraw") else "tty") / name / "device"
        d.mkdir(parents=True)
        (d / "uevent").write_text(uevent)
    return str(path)


def test_device_node_permissions(tmp_path):
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    dev.mkdir()
    touch_hid = _node(dev, sysfs, "hidraw1", 0o600, "DRIVER=hid-generic\nHID_ID=0003:00002988:00000302\n"
                                                    "HID_NAME=3D Systems Touch\n")
    _node(dev, sysfs, "hidraw0", 0o600, "HID_ID=0003:0000046D:0000C52B\nHID_NAME=Logitech USB Receiver\n")
    acm = _node(dev, sysfs, "ttyACM0", 0o660, "PRODUCT=2988/302/100\n")
    pats = (str(dev / "ttyACM*"), str(dev / "hidraw*"))
    can = {acm}
    nodes = devicecheck.device_nodes(pats, access=lambda p, m: p in can, sysfs=str(sysfs))
    by = {os.path.basename(n["path"]): n for n in nodes}
    assert set(by) == {"ttyACM0", "hidraw0", "hidraw1"}
    assert by["hidraw1"]["touch"] is True and (by["hidraw1"]["vendor"], by["hidraw1"]["product"]) == ("2988", "0302")
    assert by["hidraw0"]["touch"] is False and by["ttyACM0"]["touch"] is True
    assert by["hidraw1"]["mode"] == "0600" and by["ttyACM0"]["mode"] == "0660" and not by["hidraw1"]["rw"]
    gid = os.stat(touch_hid).st_gid
    group = by["hidraw1"]["group"]
    # the keyboard's hidraw0 is not the Touch: not named; the Touch's hidraw1 is, with its group
    verdict, msg, hints = devicecheck.node_check(nodes, groups={gid}, user="alice")
    assert verdict == "WARN" and touch_hid in msg and "hidraw0" not in msg and f"{acm} fine" in msg, msg
    assert "0600" in msg and f":{group}" in msg and "USB 2988:0302" in msg
    if gid == 0:
        assert "belongs to group root" in hints[0] and 'ATTRS{idVendor}=="2988"' in hints[0]
    else:
        assert "gives the group no read/write" in hints[0] and 'MODE="0660"' in hints[0]
    # a group the session is not in: the user's account is (log in again), or is not (join it)
    node = {"path": touch_hid, "gid": 4242, "group": "plugdev", "mode": "0660"}
    member = lambda gid: SimpleNamespace(gr_name="plugdev", gr_mem=["alice"])          # noqa: E731
    assert "log out and in again" in devicecheck.node_remedy(node, groups={1000}, user="alice", getgrgid=member)
    h = devicecheck.node_remedy(node, groups={1000}, user="bob", getgrgid=member)
    assert "sudo usermod -aG plugdev $USER" in h and "udev rule" in h
    h = devicecheck.node_remedy({**node, "gid": 0, "group": "root"}, groups={1000}, user="bob")
    assert "udev rule" in h and "hidraw" in h and "usermod" not in h
    # all readable and writable: ok, naming the nodes
    verdict, msg, hints = devicecheck.node_check(devicecheck.device_nodes(pats, access=lambda p, m: True,
                                                                          sysfs=str(sysfs)))
    assert verdict == "ok" and acm in msg and touch_hid in msg and "readable and writable by you" in msg
    assert hints == []
    # without sysfs (ids unknown) every node counts
    nodes = devicecheck.device_nodes(pats, access=lambda p, m: False, sysfs=str(tmp_path / "nosys"))
    assert all(n["touch"] is None for n in nodes)
    assert devicecheck.node_check(nodes, groups={gid}, user="alice")[1].count("/hidraw") == 2


def test_no_device_node_warns(tmp_path):
    dev, sysfs = tmp_path / "dev", tmp_path / "sys"
    dev.mkdir()
    pats = (str(dev / "ttyACM*"), str(dev / "hidraw*"))
    verdict, msg, hints = devicecheck.node_check(devicecheck.device_nodes(pats, sysfs=str(sysfs)))
    assert verdict == "WARN" and msg.startswith("no Touch device node found") and "plug in the USB Touch" in hints[0]
    assert "dialout" in devicecheck.device_node_hint(pats, sysfs=str(sysfs))
    _node(dev, sysfs, "hidraw0", 0o600, "HID_ID=0003:0000046D:0000C52B\n")          # a mouse's only
    verdict, msg, _ = devicecheck.node_check(devicecheck.device_nodes(pats, sysfs=str(sysfs)))
    assert verdict == "WARN" and "none a 3D Systems device (USB vendor 2988)" in msg


# ---- the report -------------------------------------------------------------------------------------------
def test_the_report_is_written_when_a_check_fails(standin, tmp_path):
    report = tmp_path / "r.json"
    r = elsync("device", "check", "--library", str(standin), "--name", "Bad Device", *FAST, "--report", str(report))
    assert r.returncode == 1 and f"report: {report}" in r.stdout
    rep = json.loads(report.read_text())
    assert rep["exit_code"] == 1 and rep["result"] == "FAILED"
    assert rep["not_run"][:2] == ["calibration", "servo rate"]
    failed = [x for x in rep["rows"] if x["verdict"] == "FAILED"]
    assert [x["name"] for x in failed] == ["device initializes"] and "HD_DEVICE_FAULT" in failed[0]["message"]
    assert failed[0]["hints"] == remedies(r.stdout, "device initializes")
    assert rep["device"]["error_name"] == "HD_DEVICE_FAULT" and rep["servo"] is None
    assert rep["target"]["device_name"] == "Bad Device"
    assert MACHINE_KEYS <= set(rep["machine"])
    assert isinstance(rep["machine"]["device_nodes"], list) and isinstance(rep["machine"]["groups"], list)
    # a library that does not load: exit 2, and still a report
    r = elsync("device", "check", "--library", "libm.so.6", "--report", str(report))
    rep = json.loads(report.read_text())
    assert r.returncode == 2 and rep["exit_code"] == 2 and rep["rows"][0]["verdict"] == "FAILED"
    assert "not an HD library" in rep["rows"][0]["message"]


def test_a_bad_report_path_is_exit_2_before_the_device(standin, tmp_path):
    for path, text in ((tmp_path / "no" / "r.json", "does not exist"), (tmp_path, "is a directory")):
        r = run_cli("device", "check", "--library", standin, *FAST, "--report", path)
        assert r.returncode == 2 and r.stdout == "", r.stdout          # no table: nothing was loaded or started
        assert len(r.stderr.strip().splitlines()) == 1 and "--report" in r.stderr and text in r.stderr, r.stderr
        assert_no_traceback(r)
