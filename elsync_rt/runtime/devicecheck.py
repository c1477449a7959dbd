"""``elsync device check``: the first thing to run on a new 3D Systems Touch.

One table, one row per check, each ``ok``, ``WARN`` or ``FAILED`` (with what to do), in
this order, stopping at the first failure that makes the rest impossible:

1. ``library loads``      the OpenHaptics HD library (``libHD.so``) loads and exports the HD API;
2. ``device initializes`` :meth:`devices.TouchDevice.start` (``hdInitDevice`` ... first servo
                          frames): the model string and the nominal max / continuous force;
3. ``calibration``        the style and state ``start()`` found (and updated where the device
                          can do it by itself);
4. ``servo rate``         the native servo callback's frame periods over ``--seconds``:
                          ``servo period p50 A ms, p99 X ms, max M ms``; ok if p99 <= 1.05 ms and
                          max <= 2 ms, WARN otherwise, FAILED if a gap exceeds the driver's
                          stall timeout (an agent would stop with DEV_STALLED);
5. ``joint readout``, ``position readout``
                          ``--readout`` seconds of live readings at 5 Hz: waist / shoulder /
                          elbow (deg) from a joint-mode device, then the position (mm, x right,
                          y up, z toward the user) from a Cartesian-mode device.  TouchDevice
                          reads one of them per mode (``read``), so these are two short phases,
                          each with its own start/stop;
6. ``torque test``        (``--torque-test``) a pulse of +0.05 N m for at most 0.3 s on one joint
                          at a time, zero torque between pulses and at the end, and the sign of
                          the motion it produced.

Exit codes: 0 every check ok or WARN; 1 a check failed on a working library (a device
problem); 2 bad usage, or a library that cannot be loaded (a library that is not there gives
one line naming the path and nothing else).

The hints for failures are what users of the Touch on Linux report (public sources):

- libHD.so not found: OpenHaptics not installed or not on the loader's path
  (jhu-cisst-external/3ds-touch-openhaptics, install-3ds-openhaptics-3.4.sh);
- libPhantomIOLib42.so not found (the dlopen error names it): libHD.so needs the Touch
  device driver's library (fsuarez6/phantom_omni issue #6 "libPhantomIOLib42.so not found";
  the driver package installs it to /usr/lib: jhu-cisst-external/3ds-touch-openhaptics,
  install-3ds-touch-drivers-2022.sh);
- hdInitDevice fails ("Failed to initialize haptic device": danepowell/phantom_omni issue #6,
  bharatm11/Geomagic_Touch_ROS_Drivers issue #3): the device name must be one configured with
  Touch_Setup / Geomagic_Touch_Setup, "Default Device" by default (jhu-cisst-external/
  3ds-touch-openhaptics README: custom names from Touch_Setup did not work with the 2022
  drivers, HD_DEFAULT_DEVICE did); Touch_Setup writes the device's configuration as
  ``$GTDD_HOME/config/<name>.config``, e.g. ``Default Device.config`` (wangzivector/
  Touch_ROS_Server README);
- the USB Touch is a /dev/ttyACM* node: the user needs read/write on it, by group (dialout,
  plugdev, lp) rather than chmod (3ds-touch-openhaptics README; Touch_ROS_Server README: the
  dialout group), or a udev rule; a Touch bought since 2023 is a /dev/hidraw* node instead
  (Touch_ROS_Server README; jsk-ros-pkg/jsk_robot issue #1907);
- GTDD_HOME must point at the driver's configuration directory (``/usr/share/3DSystems`` with
  the 2019/2022 drivers, set in /etc/profile.d by install-3ds-touch-drivers-2022.sh; the 2023+
  drivers use ``~/.3dsystems``, jsk_robot issue #1907); it is set at login, so log in again
  after installing;
- HD_INVALID_LICENSE: the OpenHaptics edition's license (Geomagic_Touch_ROS_Drivers issue #3,
  the maintainer's answer to "Failed to initialize haptic device": "seems like you have a
  license issue").
"""
from __future__ import annotations

import glob
import grp
import math
import os
import pwd
import re
import sys
import time
from dataclasses import dataclass, field

__all__ = ["Target", "CheckUsageError", "target_from_config", "run", "load_failure", "init_hints",
           "gtdd_home_hint", "device_node_hint", "classify_motion", "servo_verdict"]

#: servo-rate criteria (s): the vendor's servo loop runs at 1 kHz
P99_OK_S = 1.05e-3
MAX_OK_S = 2.0e-3
READOUT_HZ = 5.0
#: torque test: pulse size (N m), longest pulse (s), the motion that ends a pulse early, and
#: the smallest motion that counts as motion (rad)
PULSE_NM = 0.05
PULSE_S = 0.3
PULSE_STOP_RAD = math.radians(5.0)
NO_MOTION_RAD = math.radians(0.5)
JOINTS = ("waist", "shoulder", "elbow")
#: where the Touch drivers keep their configuration when GTDD_HOME is not set (see the module docstring)
GTDD_CANDIDATES = ("~/.3dsystems", "/usr/share/3DSystems")

NAME_W, STATUS_W = 20, 7
ROWS = ("library loads", "device initializes", "calibration", "servo rate", "joint readout", "position readout",
        "torque test")


class CheckUsageError(Exception):
    """Bad usage (exit 2)."""


@dataclass
class Target:
    """What to check: the HD library, the device name, TouchDevice keywords (from a config)."""
    library: str = "libHD.so"
    name: str = "Default Device"
    device_kw: dict = field(default_factory=dict)
    source: str = ""


def target_from_config(path: str, agent_id: int, name: str | None = None) -> Target:
    """The library / name (and Touch timing settings) of agent ``agent_id``'s ``device:`` section."""
    from devices.touch import TOUCH

    from ..config import load

    scen = load(path)
    try:
        agent = scen.agents[scen.agent_index(agent_id)]
    except KeyError:
        raise CheckUsageError(f"--id {agent_id}: no such agent in {path} "
                              f"(ids: {', '.join(str(a.id) for a in scen.agents)})") from None
    dev = agent.device
    if dev["type"] != TOUCH.name:
        raise CheckUsageError(f"{path}: agent {agent_id}'s device is type {dev['type']!r}, not touch; "
                              f"device check tests a Touch (device: {{type: touch, library: ..., name: ...}})")
    # the watchdog and error settings (library and name are fields of their own; the check calibrates itself)
    kw = {k: v for k, v in TOUCH.keywords(dev).items() if k not in ("library_path", "device_name", "calibrate")}
    return Target(str(dev.get("library", "libHD.so")), name or str(dev.get("name", "Default Device")), kw,
                  f"{path}, agent {agent_id}")


# ------------------------------------------------------------------ hints
_OPEN_FAIL = re.compile(r"(\S+?): cannot open shared object file")


def load_failure(library: str, text: str) -> tuple[str, str, list[str]]:
    """Classify a dlopen failure of ``library`` from its error text.

    Returns ``(kind, detail, remedies)``, kind ``"missing"`` (the library itself is not there),
    ``"dependency"`` (a library it needs is not there) or ``"other"``."""
    m = _OPEN_FAIL.search(text)
    if m:
        what = m.group(1)
        if what == library or ("/" not in library and os.path.basename(what) == library):
            if "No such file" in text:
                return "missing", text, []
            return "other", text, [f"check that you can read {library} (ls -l {library})"]
        if "PhantomIOLib" in what:
            return "dependency", f"{library} needs {what}, which is not installed", [
                f"install the Touch device driver (it provides {what}, e.g. in /usr/lib) and log in again; "
                "then the vendor's Touch_Setup / Touch_Diagnostic should see the device"]
        return "dependency", f"{library} needs {what}, which cannot be found", [
            f"install the package that provides {what} or add its directory to LD_LIBRARY_PATH "
            f"(ldd {library} lists what is missing)"]
    return "other", text, [f"check that {library} is the 64-bit OpenHaptics libHD.so (file {library}; ldd {library})"]


def missing_line(library: str) -> str:
    """The one line for a library that is not there."""
    if "/" in library:
        return (f"elsync device check: HD library {library}: no such file (install OpenHaptics, or pass "
                f"--library with the path of its libHD.so)")
    return (f"elsync device check: HD library {library} not found by the loader (install OpenHaptics, add the "
            f"directory of {library} to LD_LIBRARY_PATH, or pass --library with its full path)")


def configured_names(home: str | None) -> list[str]:
    """Device names with a configuration file in ``$GTDD_HOME/config``."""
    if not home:
        return []
    return sorted(os.path.basename(p)[:-len(".config")] for p in glob.glob(os.path.join(home, "config", "*.config")))


def gtdd_home_hint(name: str | None, env=None) -> str:
    """One line on GTDD_HOME: set or not, the directory and ``config/<name>.config`` there or not."""
    env = os.environ if env is None else env
    home = env.get("GTDD_HOME")
    want = f"config/{name}.config" if name else "config/"
    if not home:
        found = [d for d in GTDD_CANDIDATES if os.path.isdir(os.path.expanduser(d))]
        where = (f"{found[0]} exists: export GTDD_HOME={os.path.expanduser(found[0])}" if found else
                 "e.g. ~/.3dsystems or /usr/share/3DSystems, as the driver's installer sets it at login")
        return (f"driver configuration: GTDD_HOME is not set; the Touch driver reads $GTDD_HOME/{want} "
                f"({where})")
    if not os.path.isdir(home):
        return f"driver configuration: GTDD_HOME={home} does not exist (point it at the driver's directory)"
    if not os.path.isdir(os.path.join(home, "config")):
        return f"driver configuration: GTDD_HOME={home} exists but has no config/ (run Touch_Setup to create it)"
    names = configured_names(home)
    if name and name not in names:
        return (f"driver configuration: GTDD_HOME={home} exists, but has no {want} (configured: "
                f"{', '.join(names) if names else 'none'}): run Touch_Setup and apply")
    return f"driver configuration: GTDD_HOME={home} exists, {want} is there"


def device_node_hint(pattern: str = "/dev/ttyACM*") -> str:
    """One line on the USB Touch's device node(s) and whether this user can read and write them."""
    nodes = sorted(glob.glob(pattern))
    if not nodes:
        return ("device node: no /dev/ttyACM* (a USB Touch appears as one when plugged in; you need read/write "
                "on it: the dialout group or a udev rule; a Touch since 2023 is /dev/hidraw*, an Ethernet one none)")
    bad = [n for n in nodes if not os.access(n, os.R_OK | os.W_OK)]
    if not bad:
        return f"device node: {', '.join(nodes)} readable and writable by you"
    node = bad[0]
    try:
        group = grp.getgrgid(os.stat(node).st_gid).gr_name
    except (KeyError, OSError):
        group = "dialout"
    try:
        user = pwd.getpwuid(os.getuid()).pw_name
        member = user in grp.getgrnam(group).gr_mem
    except (KeyError, OSError):
        member = False
    if member:
        return (f"device node: {node} belongs to group {group}; you are in it but this session is not: "
                f"log out and in again")
    return (f"device node: {node} is not readable/writable by you: join its group (sudo usermod -aG {group} "
            f"$USER, then log in again) or add a udev rule for the Touch")


def name_hint(name: str | None, env=None) -> str:
    env = os.environ if env is None else env
    names = configured_names(env.get("GTDD_HOME"))
    return (f"device name {name!r}: it must be a name configured with the vendor's Touch_Setup / "
            f"Geomagic_Touch_Setup, \"Default Device\" unless you chose another (--name)"
            + (f"; configured here: {', '.join(names)}" if names else ""))


DIAGNOSTIC_HINT = ("connection: the vendor's Touch_Diagnostic / Geomagic_Touch_Diagnostic should find the device; "
                   "if not, replug the cable and run Touch_Setup")


def init_hints(code: int, name: str | None, env=None) -> list[str]:
    """What to check when starting the device fails with HD error ``code``, most likely first."""
    from devices.base import (HD_COMM_CONFIG_ERROR, HD_COMM_ERROR, HD_DEVICE_ALREADY_INITIATED,
                              HD_DEVICE_FAULT, HD_INVALID_LICENSE, HD_TIMER_ERROR)

    if code == HD_DEVICE_ALREADY_INITIATED:
        return ["another program has the device open (Touch_Diagnostic, another elsync agent): close it and "
                "run the check again"]
    if code == HD_INVALID_LICENSE:
        return ["OpenHaptics refused its license: install the OpenHaptics edition you are licensed for "
                "(e.g. the Developer Edition for Linux) and run the check again"]
    name_h, node_h, gtdd_h = name_hint(name, env), device_node_hint(), gtdd_home_hint(name, env)
    if code == HD_COMM_CONFIG_ERROR:
        return [gtdd_h, name_h, node_h, DIAGNOSTIC_HINT]
    if code in (HD_COMM_ERROR, HD_TIMER_ERROR):
        return [node_h, gtdd_h, DIAGNOSTIC_HINT, name_h]
    if code == HD_DEVICE_FAULT:
        return [name_h, node_h, gtdd_h, DIAGNOSTIC_HINT]
    return [name_h, gtdd_h, node_h, DIAGNOSTIC_HINT]


SERVO_REMEDY = ("the vendor's servo loop wants a steady 1 kHz: set the CPU governor to performance "
                "(cpupower frequency-set -g performance), stop other load, run agents with real-time priority")


def servo_verdict(p: dict, stall_timeout_s: float) -> str:
    """``ok`` if p99 <= 1.05 ms and max <= 2 ms; ``FAILED`` if the longest gap exceeds the stall timeout
    (an agent would stop); else ``WARN``."""
    if p["max"] > stall_timeout_s:
        return "FAILED"
    if p["p99"] <= P99_OK_S and p["max"] <= MAX_OK_S:
        return "ok"
    return "WARN"


def classify_motion(delta_rad: float) -> str:
    """The sign of the motion a positive pulse produced."""
    if abs(delta_rad) < NO_MOTION_RAD:
        return "no motion"
    return "+ as expected" if delta_rad > 0 else "-"


# ------------------------------------------------------------------ output
class _Table:
    def __init__(self, out, planned=ROWS):
        self.out = out
        self.planned = planned
        self.rows: list[tuple[str, str]] = []

    def header(self, text: str) -> None:
        self.line(text)
        self.line("")
        self.line(f"  {'check':<{NAME_W}} {'result':<{STATUS_W}} detail")

    def line(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def note(self, text: str) -> None:
        """A live line under the table (readout samples, pulses)."""
        self.line(" " * (NAME_W + STATUS_W + 4) + text)

    def row(self, name: str, status: str, detail: str, remedies=()) -> None:
        self.rows.append((name, status))
        self.line(f"  {name:<{NAME_W}} {status:<{STATUS_W}} {detail}")
        for r in remedies:
            self.line(f"  {'':<{NAME_W}} {'':<{STATUS_W}} -> {r}")

    def summary(self) -> None:
        failed = [n for n, s in self.rows if s == "FAILED"]
        warned = [n for n, s in self.rows if s == "WARN"]
        done = {n for n, _ in self.rows}
        not_run = [n for n in self.planned if n not in done]
        self.line("")
        if failed:
            text = f"result: FAILED ({', '.join(failed)})"
        elif warned:
            text = f"result: ok with {len(warned)} warning{'s' if len(warned) > 1 else ''} ({', '.join(warned)})"
        else:
            text = "result: all checks ok"
        if not_run and failed:
            text += f"; not run: {', '.join(not_run)}"
        self.line(text)

    @property
    def failed(self) -> bool:
        return any(s == "FAILED" for _, s in self.rows)


def _loaded_from(library: str) -> str | None:
    """Where the dynamic loader found a bare soname (from /proc/self/maps)."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                parts = line.split(None, 5)
                base = os.path.basename(parts[5].strip()) if len(parts) == 6 else ""
                if base == library or base.startswith(library + "."):
                    return parts[5].strip()
    except OSError:
        pass
    return None


def _fmt_ms(s: float) -> str:
    return f"{s * 1e3:.3f}"


# ------------------------------------------------------------------ the check
def run(target: Target, *, seconds: float = 5.0, readout: float = 3.0, torque_test: bool = False,
        out=None, err=None) -> int:
    """Run the checks and print the table on ``out``; returns the exit code (0, 1 or 2)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    library = target.library
    if "/" in library and not os.path.exists(library):
        print(missing_line(library), file=err, flush=True)
        return 2

    from devices.base import DEV_LIBRARY_INVALID, DEV_LIBRARY_NOT_FOUND, DeviceError
    from devices.touch import load_hd_library

    planned = ROWS if torque_test else ROWS[:-1]

    try:
        load_hd_library(library)
    except DeviceError as exc:
        text = str(exc.__cause__) if exc.__cause__ is not None else exc.message
        if exc.code == DEV_LIBRARY_NOT_FOUND:
            kind, detail, remedies = load_failure(library, text)
            if kind == "missing":
                print(missing_line(library), file=err, flush=True)
                return 2
        elif exc.code == DEV_LIBRARY_INVALID:
            detail = f"{library} is not an HD library ({text})"
            remedies = ["pass --library with the path of OpenHaptics' libHD.so"]
        else:
            detail, remedies = str(exc), []
        t = _Table(out, planned)
        t.header(_title(target))
        t.row("library loads", "FAILED", detail, remedies)
        t.summary()
        return 2

    t = _Table(out, planned)
    t.header(_title(target))
    where = _loaded_from(library) if "/" not in library else None
    t.row("library loads", "ok", library + (f" (from {where})" if where else ""))
    devs = []
    try:
        _device_checks(t, target, seconds, readout, torque_test, devs)
    except KeyboardInterrupt:
        for d in devs:
            d.stop()
        t.line("interrupted: the device's output is zero and it is stopped")
        raise
    finally:
        for d in devs:
            d.stop()
    t.summary()
    return 1 if t.failed else 0


def _title(target: Target) -> str:
    src = f" ({target.source})" if target.source else ""
    return f"elsync device check: library {target.library}, device {target.name!r}{src}"


def _device_checks(t: _Table, target: Target, seconds: float, readout: float, torque_test: bool,
                   devs: list) -> None:
    from devices.base import (DEV_NOT_CALIBRATED, DEV_SERVO_UNAVAILABLE, DEV_TIMEOUT, DeviceError,
                              error_name)
    from devices.touch import TouchDevice

    def make(mode: str, **kw):
        d = TouchDevice(target.library, target.name, mode, **{**target.device_kw, **kw})
        devs.append(d)
        return d

    # 2. the device initializes, 3. its calibration
    dev = make("joint")
    try:
        dev.start()
    except DeviceError as exc:
        calib = exc.code == DEV_NOT_CALIBRATED or exc.message.startswith("hdCheckCalibration")
        if not calib:
            if exc.code == DEV_SERVO_UNAVAILABLE:
                remedies = ["install a C compiler (gcc): the Touch driver builds its native servo callback "
                            "(devices/hd_servo.c) on first use"]
            elif exc.code == DEV_TIMEOUT:
                remedies = ["the HD scheduler did not run: close other programs using the device, replug it",
                            DIAGNOSTIC_HINT]
            elif exc.code < 0x1000:
                remedies = init_hints(exc.code, target.name)
            else:
                remedies = []
            t.row("device initializes", "FAILED", str(exc), remedies)
            return
        t.row("device initializes", "ok", _device_line(dev))
        _calibration_row(t, dev.calibration, exc)
        return
    t.row("device initializes", "ok", _device_line(dev))
    _calibration_row(t, dev.calibration, None)

    # 4. servo rate
    if not _servo_row(t, dev, seconds, error_name):
        return

    # 5. live readout: joint angles, then the position from a Cartesian-mode device
    if not _readout(t, dev, readout, "joint", error_name):
        return
    dev.stop()
    cdev = make("cartesian")
    try:
        cdev.start()
    except DeviceError as exc:
        t.row("position readout", "FAILED", f"starting in Cartesian mode: {exc}")
        return
    if not _readout(t, cdev, readout, "cartesian", error_name):
        return
    cdev.stop()

    # 6. torque test
    if torque_test:
        t.line("")
        t.line(f"  SAFETY: the torque test pulses each joint with at most {PULSE_NM:g} N m for up to "
               f"{PULSE_S:g} s; keep hands, cables and objects clear of the arm and let the stylus hang free "
               f"(Ctrl-C zeroes the output)")
        tdev = make("joint", limits=PULSE_NM)
        try:
            tdev.start()
        except DeviceError as exc:
            t.row("torque test", "FAILED", f"starting the device again: {exc}")
            return
        _torque_test(t, tdev, error_name)
        tdev.stop()


def _device_line(dev) -> str:
    model = f"model {dev.model!r}" if dev.model else "model not reported"
    lim = "/".join(f"{v:.3f}" for v in dev.limits)
    return (f"{model}; nominal max force {dev.max_force_N:.2f} N, continuous {dev.continuous_force_N:.2f} N; "
            f"joint torque limits {lim} N m")


def _calibration_row(t: _Table, info: dict, exc) -> None:
    styles = info.get("styles")
    state = info.get("state")
    parts = []
    if info.get("style"):
        parts.append(f"style {info['style']}" + (f" (supports {', '.join(styles)})"
                                                  if styles and styles != [info["style"]] else ""))
    elif styles:
        parts.append(f"supports {', '.join(styles)}")
    if exc is None:
        if state == "OK":
            parts.append("state OK" + (f" (was {info.get('before')}, updated with hdUpdateCalibration)"
                                        if info.get("updated") else ""))
            t.row("calibration", "ok", ", ".join(parts))
        else:
            parts.append(f"state {state or 'unknown'}")
            t.row("calibration", "WARN", ", ".join(parts),
                  ["the library cannot report the calibration; with OpenHaptics' libHD.so this check is real"])
        return
    parts.append(f"state {state or 'unknown'}")
    if state == "NEEDS_MANUAL_INPUT" and (styles is None or "INKWELL" in styles):
        remedy = "put the stylus in the inkwell and run the check again"
    elif state == "NEEDS_MANUAL_INPUT" or "reset position" in exc.message:
        remedy = "place the device at its reset position (all links orthogonal) and run the check again"
    else:
        remedy = f"{exc}; the vendor's Touch_Diagnostic can calibrate the device"
    t.row("calibration", "FAILED", ", ".join(parts), [remedy])


def _servo_row(t: _Table, dev, seconds: float, error_name) -> bool:
    import numpy as np

    q = np.zeros(3)
    dev.servo_periods(reset=True)
    dev.poll_events()
    c0 = dev.counters()
    t0 = time.monotonic()
    status = 0
    while time.monotonic() - t0 < seconds:
        time.sleep(min(0.05, max(0.0, seconds - (time.monotonic() - t0))))
        status = dev.read(q)
        if status:
            break
    elapsed = time.monotonic() - t0
    p = dev.servo_periods()
    dev.poll_events()            # drained: what happened is in the counters' codes
    c1 = dev.counters()
    if status:
        t.row("servo rate", "FAILED", f"the device reported {error_name(status)} while servoing "
              f"({dev.last_error[2] if dev.last_error else ''})", fault_remedies(status))
        return False
    if p is None:
        t.row("servo rate", "FAILED", f"no servo frames in {elapsed:.1f} s", [SERVO_REMEDY])
        return False
    codes = {k: v - c0.get("codes", {}).get(k, 0) for k, v in c1.get("codes", {}).items()}
    codes = {k: v for k, v in codes.items() if v > 0}
    verdict = servo_verdict(p, dev.stall_timeout_ns / 1e9)
    detail = (f"servo period p50 {_fmt_ms(p['p50'])} ms, p99 {_fmt_ms(p['p99'])} ms, max {_fmt_ms(p['max'])} ms "
              f"({p['frames']} frames in {elapsed:.1f} s, {p['frames'] / max(elapsed, 1e-9):.0f} Hz)")
    remedies = []
    if verdict != "ok":
        remedies.append(("a gap longer than the stall timeout "
                         f"({dev.stall_timeout_ns / 1e6:.0f} ms) stops an agent with DEV_STALLED; "
                         if verdict == "FAILED" else "") + SERVO_REMEDY + _load_note())
    if codes:
        detail += "; HD codes while idle: " + ", ".join(f"{k} x{v}" for k, v in sorted(codes.items()))
        if verdict == "ok":
            verdict = "WARN"
        remedies += [CODE_NOTES.get(k, f"{k}: see the vendor's Touch_Diagnostic") for k in sorted(codes)]
    t.row("servo rate", verdict, detail, remedies)
    return True


#: what an HD code seen while the device is idle means (OpenHaptics ErrorHandling.c / hduError.h classes)
CODE_NOTES = {
    "HD_EXCEEDED_MAX_VELOCITY": "HD_EXCEEDED_MAX_VELOCITY: the arm moved faster than the device allows (it fell "
                                "or was pushed); harmless if the arm dropped onto its rest when the check started",
    "HD_EXCEEDED_MAX_FORCE": "HD_EXCEEDED_MAX_FORCE: a force above the device's limit was commanded",
    "HD_WARM_MOTORS": "HD_WARM_MOTORS: the motors are hot; forces stay off until they cool down",
    "HD_DEVICE_FAULT": "HD_DEVICE_FAULT: the device cut its forces (its watchdog saw a servo gap, or a fault); "
                       "see the servo rate and Touch_Diagnostic",
}


def fault_remedies(code: int) -> list[str]:
    """What to do about a fault the running device latched."""
    from devices.base import DEV_STALLED, HD_COMM_ERROR, error_name

    if code == DEV_STALLED:
        return ["the servo loop paused for longer than the stall timeout: " + SERVO_REMEDY + _load_note()]
    if code == HD_COMM_ERROR:
        return [device_node_hint(), DIAGNOSTIC_HINT]
    note = CODE_NOTES.get(error_name(code))
    return [note, DIAGNOSTIC_HINT] if note else [DIAGNOSTIC_HINT]


def _load_note() -> str:
    try:
        load = os.getloadavg()[0]
    except OSError:
        return ""
    return f" (load average now {load:.1f} on {os.cpu_count()} CPUs)"


def _readout(t: _Table, dev, seconds: float, mode: str, error_name) -> bool:
    import numpy as np

    n = max(1, math.ceil(seconds * READOUT_HZ - 1e-9))   # t = 0, 0.2, ... < seconds
    row = "joint readout" if mode == "joint" else "position readout"
    if mode == "joint":
        t.note(f"joint angles, deg (waist, shoulder, elbow), {seconds:g} s at {READOUT_HZ:g} Hz: move the arm, "
               f"the numbers should follow")
    else:
        t.note(f"position, mm (x right, y up, z toward the user), {seconds:g} s at {READOUT_HZ:g} Hz")
    v = np.zeros(3)
    samples = []
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k / READOUT_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        status = dev.read(v)
        if status:
            t.row(row, "FAILED", f"the device reported {error_name(status)} "
                  f"({dev.last_error[2] if dev.last_error else ''})", fault_remedies(status))
            return False
        if not np.all(np.isfinite(v)):
            t.row(row, "FAILED", f"non-finite reading {v.tolist()}", [DIAGNOSTIC_HINT])
            return False
        ts = time.monotonic() - t0
        if mode == "joint":
            d = np.degrees(v)
            samples.append(d.copy())
            t.note(f"t {ts:4.1f} s   waist {d[0]:+7.1f}   shoulder {d[1]:+7.1f}   elbow {d[2]:+7.1f}")
        else:
            mm = v * 1e3
            samples.append(mm.copy())
            t.note(f"t {ts:4.1f} s   x {mm[0]:+7.1f}   y {mm[1]:+7.1f}   z {mm[2]:+7.1f}")
    s = np.array(samples)
    span = s.max(axis=0) - s.min(axis=0)
    if mode == "joint":
        detail = (f"{n} sample{'s' if n > 1 else ''}; range waist {span[0]:.1f}, shoulder {span[1]:.1f}, elbow {span[2]:.1f} deg; "
                  f"last waist {s[-1, 0]:+.1f}, shoulder {s[-1, 1]:+.1f}, elbow {s[-1, 2]:+.1f} deg")
    else:
        detail = (f"{n} sample{'s' if n > 1 else ''}; range x {span[0]:.1f}, y {span[1]:.1f}, z {span[2]:.1f} mm; last x (right) "
                  f"{s[-1, 0]:+.1f}, y (up) {s[-1, 1]:+.1f}, z (toward you) {s[-1, 2]:+.1f} mm")
    t.row(row, "ok", detail)
    return True


def _torque_test(t: _Table, dev, error_name) -> None:
    import numpy as np

    q = np.zeros(3)
    zero = np.zeros(3)

    def hold_zero(min_s: float, max_s: float) -> int:
        """Zero torque for at least min_s, until the arm is still (or max_s); returns a status."""
        t0 = time.monotonic()
        last, last_t = None, t0
        while True:
            st = dev.wait_frame() or dev.read(q) or dev.write(zero)
            if st:
                return st
            now = time.monotonic()
            if now - last_t >= 0.1:
                still = last is not None and np.max(np.abs(q - last)) < math.radians(0.05)
                last, last_t = q.copy(), now
                if (still and now - t0 >= min_s) or now - t0 >= max_s:
                    return 0
            elif last is None:
                last = q.copy()

    results = []
    status = hold_zero(0.3, 1.5)
    for j, joint in enumerate(JOINTS):
        if status:
            break
        q0 = q.copy()
        cmd = np.zeros(3)
        cmd[j] = PULSE_NM
        t0 = time.monotonic()
        while time.monotonic() - t0 < PULSE_S:
            status = dev.wait_frame() or dev.read(q) or dev.write(cmd)
            if status or abs(q[j] - q0[j]) > PULSE_STOP_RAD:
                break
        dur = time.monotonic() - t0
        delta = q[j] - q0[j]
        zst = dev.write(zero)
        status = status or zst
        if status:
            break
        sign = classify_motion(delta)
        results.append((joint, sign))
        t.note(f"{joint:<8} +{PULSE_NM:g} N m for {dur:.2f} s: moved {math.degrees(delta):+6.1f} deg   {sign}")
        status = hold_zero(0.3, 1.5)
    dev.write(zero)
    if status:
        t.row("torque test", "FAILED", f"the device reported {error_name(status)} "
              f"({dev.last_error[2] if dev.last_error else ''}); output zeroed", fault_remedies(status))
        return
    detail = ", ".join(f"{j} {s}" for j, s in results)
    if any(s == "-" for _, s in results):
        t.row("torque test", "FAILED", detail, ["a joint moved against its torque: the motor or encoder sign is "
                                               "reversed; do not run a controller on this device until resolved"])
    elif any(s == "no motion" for _, s in results):
        t.row("torque test", "WARN", detail, [f"no motion over {math.degrees(NO_MOTION_RAD):g} deg: the joint may "
                                              "rest on a stop, be held, or gravity outweighs the pulse; free the "
                                              "arm and run again"])
    else:
        t.row("torque test", "ok", detail)
