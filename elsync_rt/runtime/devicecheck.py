"""``elsync device check``: the first thing to run on a new 3D Systems Touch.

One table, one row per check, each ``ok``, ``WARN`` or ``FAILED`` (with what to do), in
this order, stopping at the first failure that makes the rest impossible:

1. ``library loads``      the OpenHaptics HD library (``libHD.so``) loads and exports the HD API;
2. ``environment``        who runs the check and the driver's configuration: GTDD_HOME set, its
                          ``config/<name>.config`` there; WARN when run as root (sudo) without
                          GTDD_HOME, which sudo drops;
3. ``device node``        the Touch's /dev/ttyACM* (USB Touch) or /dev/hidraw* (a Touch since
                          2023) nodes, told apart from other HID devices by the USB vendor id
                          (2988, from sysfs): whether this user can read and write them, and if
                          not, which group owns them and whether the user is in it; WARN when
                          there is none (not plugged in; an Ethernet Touch has none);
4. ``device initializes`` :meth:`devices.TouchDevice.start` (``hdInitDevice`` ... first servo
                          frames): the model string and the nominal max / continuous force;
5. ``calibration``        the style and state ``start()`` found (and updated where the device
                          can do it by itself);
6. ``servo rate``         the native servo callback's own frame periods over ``--seconds``
                          (:meth:`TouchDevice.servo_periods`, its histogram: no HD call from this
                          thread while the scheduler runs) and the frame rate in windows of the
                          measurement: ``servo period p50 A ms, p99 X ms, max M ms; rate R Hz
                          (...)``.  ok at a steady rate between 700 Hz and 1.1 kHz: the USB Touch
                          runs at 700-900 Hz, not at the 1 kHz asked for, and an agent's loop
                          follows the device clock (``device.clock: device``, a Touch's default:
                          the law steps over each frame's measured period), so a slower servo is
                          fine.  WARN for irregular periods (p99 above 1.5 medians), a gap above
                          60 % of the stall timeout, a rate below 700 Hz or above 1.1 kHz, or a
                          config whose loop runs on the timer while the servo is not at 1 kHz;
                          FAILED if a gap exceeds the stall timeout (an agent would stop with
                          DEV_STALLED);
7. ``joint readout``, ``position readout``
                          ``--readout`` seconds of live readings at 5 Hz: waist / shoulder /
                          elbow (deg) from a joint-mode device, then the position (mm, x right,
                          y up, z toward the user) from a Cartesian-mode device.  TouchDevice
                          reads one of them per mode (``read``), so these are two short phases,
                          each with its own start/stop;
8. ``torque test``        (``--torque-test``) a pulse of +0.05 N m for at most 0.3 s on one joint
                          at a time, zero torque between pulses and at the end, and the sign of
                          the motion it produced.

``--report FILE`` writes every row (name, verdict, message, hints) and every measured value
(library, device name, model, forces, calibration, servo periods and rate, readout ranges,
torque signs, and the machine: OS, kernel, Python, elsync-rt, user, groups, GTDD_HOME, device
nodes and their modes) as JSON, whatever the result, for a bug report.  A FILE that cannot be
written is bad usage, found before the library is loaded.

Exit codes: 0 every check ok or WARN; 1 a check failed on a working library (a device
problem); 2 bad usage, or a library that cannot be loaded (a library that is not there gives
one line naming the path and nothing else).

``--name default`` passes ``HD_DEFAULT_DEVICE`` (NULL) to ``hdInitDevice``.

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
  (Touch_ROS_Server README; jsk-ros-pkg/jsk_robot issue #1907); the Touch's USB ids are
  2988:xxxx (bharatm11/Geomagic_Touch_ROS_Drivers, "Touch USB Connection Issue": 2988:0302);
  a udev rule for a hidraw node by vendor id, GROUP="plugdev", MODE="660", is hidapi's sample
  (hidapi udev/69-hid.rules);
- GTDD_HOME must point at the driver's configuration directory (``/usr/share/3DSystems`` with
  the 2019/2022 drivers, set in /etc/profile.d by install-3ds-touch-drivers-2022.sh; the 2023+
  drivers use ``~/.3dsystems``, jsk_robot issue #1907); it is set at login, so log in again
  after installing;
- sudo drops GTDD_HOME: sudo's default ``env_reset`` (sudoers(5)) runs the command with a
  minimal environment, so the driver does not find its configuration
  (jhu-cisst-external/3ds-touch-openhaptics, issue "Uknown directories": ``sudo Touch_Setup``
  printed "Config directory not set correctly", and the user's finding was that sudo's
  environment broke the variables: do not run with sudo);
- HD_INVALID_LICENSE: the OpenHaptics edition's license (Geomagic_Touch_ROS_Drivers issue #3,
  the maintainer's answer to "Failed to initialize haptic device": "seems like you have a
  license issue");
- the servo rate: the USB Touch's rate "varies with time 700-900" Hz (Carrot404/
  Touch_ROS_Drivers_Applications, touch_driver/src/touch_driver/GeomagicProxy.cpp, next to
  hdGetDoublev(HD_UPDATE_RATE)).
"""
from __future__ import annotations

import glob
import grp
import json
import math
import os
import platform
import pwd
import re
import stat
import subprocess
import sys
import time
from dataclasses import dataclass, field

__all__ = ["Target", "CheckUsageError", "target_from_config", "run", "load_failure", "init_hints",
           "gtdd_home_hint", "device_node_hint", "device_nodes", "node_check", "environment_check",
           "classify_motion", "servo_verdict", "servo_assess", "device_name_arg", "check_report_path",
           "machine_info"]

#: servo-rate criteria: the scheduler is asked for 1 kHz; a USB Touch runs at 700-900 Hz, which an
#: agent's device-clocked loop follows.  ok between SLOW_OK_HZ and FAST_OK_HZ with steady periods.
NOMINAL_HZ = 1000.0
SLOW_OK_HZ = 700.0
FAST_OK_HZ = 1100.0
#: p99 above this many medians: irregular periods (WARN)
IRREGULAR_P99 = 1.5
#: a gap above this share of the stall timeout is close to stopping an agent (WARN)
GAP_WARN_FRACTION = 0.6
#: the frame rate is also measured over windows of the measurement (s, at least / at most)
RATE_WINDOW_S = (0.2, 1.0)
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
#: the nodes a Touch appears as: the USB Touch /dev/ttyACM*, a Touch since 2023 /dev/hidraw*
NODE_PATTERNS = ("/dev/ttyACM*", "/dev/hidraw*")
SYSFS_CLASS = "/sys/class"
#: the USB vendor id of the Touch (3D Systems / Geomagic / SensAble), lower-case hex
TOUCH_USB_VENDOR = "2988"
#: the format of the --report file
REPORT_FORMAT = 1

NAME_W, STATUS_W = 20, 7
ROWS = ("library loads", "environment", "device node", "device initializes", "calibration", "servo rate",
        "joint readout", "position readout", "torque test")


class CheckUsageError(Exception):
    """Bad usage (exit 2)."""


@dataclass
class Target:
    """What to check: the HD library, the device name (None: HD_DEFAULT_DEVICE), TouchDevice keywords and
    the loop's clock (from a config)."""
    library: str = "libHD.so"
    name: str | None = "Default Device"
    device_kw: dict = field(default_factory=dict)
    source: str = ""
    clock: str = "device"


def device_name_arg(text: str) -> str | None:
    """A ``--name`` value (or a config's ``name``) as TouchDevice takes it: the word ``default`` is
    HD_DEFAULT_DEVICE (None), as for an agent."""
    from devices.touch import device_name_from_setting

    return device_name_from_setting(text)


def name_text(name: str | None) -> str:
    """How the table names a device name."""
    return "HD_DEFAULT_DEVICE" if name is None else repr(name)


def target_from_config(path: str, agent_id: int, name: str | None = None) -> Target:
    """The library / name (and Touch timing settings, and the loop's clock) of agent ``agent_id``'s
    ``device:`` section; ``name``: a ``--name`` value that replaces the config's (``default``:
    HD_DEFAULT_DEVICE)."""
    from devices.touch import TOUCH

    from ..config import load

    scen = load(path)
    try:
        agent = scen.agents[scen.agent_index(agent_id)]
    except KeyError:
        raise CheckUsageError(f"--id {agent_id}: no such agent in {path} "
                              f"(ids: {', '.join(str(a.id) for a in scen.agents)})") from None
    dev = agent.device
    if dev.type != TOUCH.name:
        raise CheckUsageError(f"{path}: agent {agent_id}'s device is type {dev.type!r}, not touch; "
                              f"device check tests a Touch (device: {{type: touch, library: ..., name: ...}})")
    # the watchdog and error settings (library and name are fields of their own; the check calibrates itself)
    kw = {k: v for k, v in TOUCH.keywords(dev.settings).items() if k not in ("library_path", "device_name", "calibrate")}
    # the config's name goes to hdInitDevice as the agent passes it
    dname = device_name_arg(name if name is not None else str(dev.settings.get("name", "Default Device")))
    return Target(str(dev.settings.get("library", "libHD.so")), dname, kw, f"{path}, agent {agent_id}", dev.clock)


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


def _node_identity(path: str, sysfs: str) -> dict:
    """The USB ids of a /dev/hidraw* or /dev/ttyACM* node from sysfs: ``{"vendor", "product", "hid_name"}``
    (lower-case hex, None where sysfs does not tell)."""
    base = os.path.basename(path)
    subsystem = "hidraw" if base.startswith("hidraw") else "tty"
    out = {"vendor": None, "product": None, "hid_name": None}
    try:
        with open(os.path.join(sysfs, subsystem, base, "device", "uevent")) as f:
            text = f.read()
    except OSError:
        return out
    for line in text.splitlines():
        key, _, value = line.partition("=")
        if key == "HID_ID":                       # bus:vendor:product, e.g. 0003:00002988:00000302
            parts = value.split(":")
            if len(parts) == 3:
                out["vendor"], out["product"] = (f"{int(x, 16):04x}" for x in parts[1:])
        elif key == "PRODUCT" and out["vendor"] is None:   # USB interface: vendor/product/bcd, e.g. 2988/302/100
            parts = value.split("/")
            if len(parts) >= 2:
                out["vendor"], out["product"] = (f"{int(x, 16):04x}" for x in parts[:2])
        elif key == "HID_NAME":
            out["hid_name"] = value
    return out


def device_nodes(patterns=NODE_PATTERNS, *, access=os.access, sysfs: str = SYSFS_CLASS) -> list[dict]:
    """Every node matching ``patterns``: path, mode, owner, group, whether this user can read and write it
    (``access(path, os.R_OK | os.W_OK)``), its USB ids (sysfs) and whether it is a Touch's (vendor 2988;
    None when sysfs does not tell)."""
    out = []
    for pattern in patterns:
        for path in sorted(glob.glob(pattern)):
            try:
                st = os.stat(path)
            except OSError as exc:
                out.append({"path": path, "error": exc.strerror, "rw": False, "touch": None})
                continue
            try:
                group = grp.getgrgid(st.st_gid).gr_name
            except KeyError:
                group = str(st.st_gid)
            try:
                owner = pwd.getpwuid(st.st_uid).pw_name
            except KeyError:
                owner = str(st.st_uid)
            ident = _node_identity(path, sysfs)
            out.append({"path": path, "mode": f"{stat.S_IMODE(st.st_mode):04o}", "owner": owner, "group": group,
                        "gid": st.st_gid, "rw": bool(access(path, os.R_OK | os.W_OK)), **ident,
                        "touch": None if ident["vendor"] is None else ident["vendor"] == TOUCH_USB_VENDOR})
    return out


def _udev_rule(path: str) -> str:
    if os.path.basename(path).startswith("hidraw"):
        return (f'KERNEL=="hidraw*", ATTRS{{idVendor}}=="{TOUCH_USB_VENDOR}", GROUP="plugdev", MODE="0660"')
    return f'KERNEL=="ttyACM*", ATTRS{{idVendor}}=="{TOUCH_USB_VENDOR}", GROUP="dialout", MODE="0660"'


def node_remedy(node: dict, *, groups=None, user: str | None = None, getgrgid=grp.getgrgid) -> str:
    """What to do about a node this user cannot read and write: ``groups`` the session's group ids
    (default: this process's), ``user`` the account name (default: the real user's)."""
    groups = set(os.getgroups()) | {os.getegid()} if groups is None else set(groups)
    if user is None:
        try:
            user = pwd.getpwuid(os.getuid()).pw_name
        except KeyError:
            user = ""
    path, gid, group = node["path"], node.get("gid"), node.get("group", "?")
    rule = (f"add a udev rule, e.g. /etc/udev/rules.d/70-touch.rules: {_udev_rule(path)}, then sudo udevadm "
            f"control --reload-rules && sudo udevadm trigger (or replug)")
    if gid == 0:
        return f"{path} belongs to group root: {rule}, and join that group"
    if gid in groups:
        return (f"you are in group {group}, but its mode {node.get('mode')} gives the group no read/write: "
                f"{rule}")
    try:
        member = user in getgrgid(gid).gr_mem
    except (KeyError, TypeError):
        member = False
    if member:
        return f"your account is in group {group} but this session is not: log out and in again (or: newgrp {group})"
    return f"join its group {group}: sudo usermod -aG {group} $USER, then log out and in again; or {rule}"


def _touch_candidates(nodes: list[dict]) -> list[dict]:
    """The nodes that are (or may be: sysfs does not tell) the Touch's."""
    return [n for n in nodes if n.get("touch") is not False]


def node_check(nodes: list[dict], **kw) -> tuple[str, str, list[str]]:
    """The ``device node`` row from :func:`device_nodes`: (verdict, message, hints); ``kw`` go to
    :func:`node_remedy`."""
    cand = _touch_candidates(nodes)
    others = len(nodes) - len(cand)
    if not cand:
        other = (f"; {others} other node{'s' if others > 1 else ''} ({', '.join(n['path'] for n in nodes)}), "
                 f"none a 3D Systems device (USB vendor {TOUCH_USB_VENDOR})" if others else "")
        return ("WARN", f"no Touch device node found ({', '.join(NODE_PATTERNS)}){other}",
                ["plug in the USB Touch and run the check again: it appears as /dev/ttyACM*, or /dev/hidraw* for a "
                 "Touch since 2023 (an Ethernet Touch has no node, and then this row does not matter)"])

    def desc(n):
        ids = f", USB {n['vendor']}:{n['product']}" if n.get("vendor") else ""
        return f"{n['path']} ({n.get('mode', '?')} {n.get('owner', '?')}:{n.get('group', '?')}{ids})"

    bad = [n for n in cand if not n["rw"]]
    if not bad:
        return "ok", f"{', '.join(desc(n) for n in cand)} readable and writable by you", []
    return ("WARN", f"{', '.join(desc(n) for n in bad)} not readable and writable by you"
            + (f"; {', '.join(n['path'] for n in cand if n['rw'])} fine" if len(bad) < len(cand) else ""),
            [node_remedy(n, **kw) for n in bad[:2]])


def device_node_hint(patterns=NODE_PATTERNS, *, access=os.access, sysfs: str = SYSFS_CLASS) -> str:
    """One line on the Touch's device node(s) and whether this user can read and write them."""
    nodes = _touch_candidates(device_nodes(patterns, access=access, sysfs=sysfs))
    if not nodes:
        return ("device node: no /dev/ttyACM* or /dev/hidraw* of a Touch (a USB Touch appears as one when plugged "
                "in; you need read/write on it: the dialout or plugdev group, or a udev rule; an Ethernet Touch "
                "has none)")
    bad = [n for n in nodes if not n["rw"]]
    if not bad:
        return f"device node: {', '.join(n['path'] for n in nodes)} readable and writable by you"
    return f"device node: {bad[0]['path']} is not readable/writable by you: " + node_remedy(bad[0])


def _is_root(env, euid) -> bool:
    return bool(env.get("SUDO_USER")) or euid == 0


def environment_check(name: str | None, env=None, euid: int | None = None) -> tuple[str, str, list[str]]:
    """The ``environment`` row: (verdict, message, hints).  WARN when run as root (sudo) without
    GTDD_HOME (sudo's env_reset drops it), or when GTDD_HOME or the device's configuration is missing."""
    env = os.environ if env is None else env
    euid = os.geteuid() if euid is None else euid
    gtdd = gtdd_home_hint(name, env).removeprefix("driver configuration: ")
    who = (f"run with sudo by {env['SUDO_USER']}" if env.get("SUDO_USER") else "run as root") \
        if _is_root(env, euid) else ""
    if who and "GTDD_HOME" not in env:
        return ("WARN", f"{who}, and GTDD_HOME is not set: sudo resets the environment (env_reset, sudoers(5)), "
                        f"so the Touch driver cannot find its configuration",
                ["keep it: sudo -E elsync device check ..., or sudo env GTDD_HOME=$GTDD_HOME elsync device check ...",
                 "better: give your user read/write on the device node (see the device node row) and run without sudo",
                 gtdd])
    ok = gtdd.endswith(" is there")
    verdict = "ok" if ok else "WARN"
    msg = gtdd + (f" ({who}: better give your user read/write on the device node and run without sudo)"
                  if who else "")
    hints = [] if ok else ["run Touch_Setup (Geomagic_Touch_Setup) and apply; GTDD_HOME is set at login by the "
                           "driver's installer: log in again after installing"]
    return verdict, msg, hints


def name_hint(name: str | None, env=None) -> str:
    env = os.environ if env is None else env
    names = configured_names(env.get("GTDD_HOME"))
    here = f"; configured here: {', '.join(names)}" if names else ""
    if name is None:
        return ("device name HD_DEFAULT_DEVICE (--name default): the driver's default device; some Linux setups "
                "need the name configured with the vendor's Touch_Setup / Geomagic_Touch_Setup instead "
                "(--name \"Default Device\")" + here)
    return (f"device name {name!r}: it must be a name configured with the vendor's Touch_Setup / "
            f"Geomagic_Touch_Setup, \"Default Device\" unless you chose another (--name)" + here
            + "; with the 2022 drivers a custom name did not work for some, HD_DEFAULT_DEVICE did: try --name default")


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


SERVO_REMEDY = ("steady servo periods need a quiet machine: set the CPU governor to performance "
                "(cpupower frequency-set -g performance), stop other load, run agents with real-time priority")


def servo_assess(p: dict, stall_timeout_s: float, window_hz=(), clock: str = "device") -> tuple[str, list[str]]:
    """The servo-rate verdict and its reasons from ``p`` (:meth:`TouchDevice.servo_periods`: p50, p99, max
    in s) and the frame rates of the measurement's windows (Hz).

    ``FAILED`` (reason ``stall``) if the longest gap exceeds the stall timeout (an agent would stop);
    else ``WARN`` for each of ``irregular`` (p99 > 1.5 medians), ``gap`` (max > 60 % of the stall
    timeout), ``slow`` (below 700 Hz, by the median period or a window), ``fast`` (above 1.1 kHz),
    ``timer`` (the loop runs on its own timer, ``clock != "device"``, and the servo is not at 1 kHz);
    else ``ok``: a steady 700 Hz .. 1.1 kHz, which a device-clocked loop follows."""
    if p["max"] > stall_timeout_s:
        return "FAILED", ["stall"]
    reasons = []
    rate = 1.0 / p["p50"]
    if p["p99"] > IRREGULAR_P99 * p["p50"]:
        reasons.append("irregular")
    if p["max"] > GAP_WARN_FRACTION * stall_timeout_s:
        reasons.append("gap")
    low = min([rate, *window_hz])
    high = max([rate, *window_hz])
    if rate < SLOW_OK_HZ or low < 0.95 * SLOW_OK_HZ:
        reasons.append("slow")
    elif high > FAST_OK_HZ:
        reasons.append("fast")
    if clock != "device" and not (0.95 * NOMINAL_HZ <= rate <= 1.05 * NOMINAL_HZ):
        reasons.append("timer")
    return ("WARN" if reasons else "ok"), reasons


def servo_verdict(p: dict, stall_timeout_s: float, window_hz=(), clock: str = "device") -> str:
    """:func:`servo_assess`'s verdict alone."""
    return servo_assess(p, stall_timeout_s, window_hz, clock)[0]


def window_rates(samples, window_s: float) -> list[float]:
    """Frame rates (Hz) over consecutive windows of at least ``window_s`` from ``(frame, t_ns)`` samples."""
    out = []
    if not samples:
        return out
    f0, t0 = samples[0]
    for f, t in samples[1:]:
        if t - t0 >= window_s * 1e9 and f > f0:
            out.append((f - f0) / ((t - t0) / 1e9))
            f0, t0 = f, t
    return out


def classify_motion(delta_rad: float) -> str:
    """The sign of the motion a positive pulse produced."""
    if abs(delta_rad) < NO_MOTION_RAD:
        return "no motion"
    return "+ as expected" if delta_rad > 0 else "-"


# ------------------------------------------------------------------ output
class _Table:
    def __init__(self, out, planned=ROWS, report: dict | None = None):
        self.out = out
        self.planned = planned
        self.rows: list[tuple[str, str]] = []
        self.report = {} if report is None else report
        self.report.setdefault("rows", [])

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
        self.report["rows"].append({"name": name, "verdict": status, "message": detail, "hints": list(remedies)})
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
        self.report["result"] = "FAILED" if failed else "WARN" if warned else "ok"
        self.report["not_run"] = not_run if failed else []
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


# ------------------------------------------------------------------ the report
def check_report_path(path: str) -> None:
    """Raise CheckUsageError unless ``path`` can be written (it is created, empty, if it was not there)."""
    if os.path.isdir(path):
        raise CheckUsageError(f"--report {path}: is a directory (give a file name, e.g. {path.rstrip('/')}/r.json)")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CheckUsageError(f"--report {path}: directory {parent} does not exist")
    try:
        with open(path, "a"):
            pass
    except OSError as exc:
        raise CheckUsageError(f"--report {path}: cannot write it ({exc.strerror})") from None


def _version() -> dict:
    """elsync-rt's version (installed metadata, else the source tree's pyproject) and git commit if any."""
    out = {"version": None, "commit": None}
    try:
        from importlib.metadata import version

        out["version"] = version("elsync-rt")
    except Exception:  # noqa: BLE001 - not installed: a source checkout
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        try:
            with open(os.path.join(root, "pyproject.toml")) as f:
                m = re.search(r'^version\s*=\s*"([^"]+)"', f.read(), re.M)
            out["version"] = m.group(1) if m else None
        except OSError:
            pass
    try:
        r = subprocess.run(["git", "-C", os.path.dirname(os.path.abspath(__file__)), "describe", "--always",
                            "--dirty"], capture_output=True, text=True, timeout=2)
        out["commit"] = r.stdout.strip() or None if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _os_release() -> str | None:
    try:
        with open("/etc/os-release") as f:
            for line in f:
                if line.startswith("PRETTY_NAME="):
                    return line.split("=", 1)[1].strip().strip('"')
    except OSError:
        pass
    return None


def machine_info(env=None, nodes=None) -> dict:
    """The machine, the user and the driver's environment, for the report."""
    env = os.environ if env is None else env

    def user_name(uid):
        try:
            return pwd.getpwuid(uid).pw_name
        except KeyError:
            return str(uid)

    def group_name(gid):
        try:
            return grp.getgrgid(gid).gr_name
        except KeyError:
            return str(gid)

    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    v = _version()
    return {"os": _os_release() or platform.platform(), "platform": platform.platform(), "kernel": platform.release(),
            "arch": platform.machine(), "python": platform.python_version(), "python_executable": sys.executable,
            "elsync_rt": v["version"], "elsync_rt_commit": v["commit"],
            "user": user_name(os.getuid()), "uid": os.getuid(), "euid": os.geteuid(),
            "sudo_user": env.get("SUDO_USER"),
            "groups": sorted({group_name(g) for g in set(os.getgroups()) | {os.getegid()}}),
            "GTDD_HOME": env.get("GTDD_HOME"), "LD_LIBRARY_PATH": env.get("LD_LIBRARY_PATH"),
            "cpus": os.cpu_count(), "load_average": load,
            "device_nodes": device_nodes() if nodes is None else nodes}


def _write_report(path: str, report: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2, default=str)
        f.write("\n")
    os.replace(tmp, path)


# ------------------------------------------------------------------ the check
def run(target: Target, *, seconds: float = 5.0, readout: float = 3.0, torque_test: bool = False,
        report: str | None = None, out=None, err=None) -> int:
    """Run the checks and print the table on ``out``; returns the exit code (0, 1 or 2).  ``report``: a
    file to write every row and measured value to as JSON (whatever the result; CheckUsageError if it
    cannot be written, before anything else)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if report is not None:
        check_report_path(report)
    rep = {"format": REPORT_FORMAT, "tool": "elsync device check",
           "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
           "target": {"library": target.library, "library_loaded_from": None, "device_name": target.name,
                      "device_name_text": name_text(target.name), "source": target.source or None,
                      "clock": target.clock, "device_settings": dict(target.device_kw)},
           "options": {"seconds": seconds, "readout": readout, "torque_test": torque_test},
           "rows": [], "result": None, "exit_code": None, "not_run": [],
           "device": None, "servo": None, "readout": {}, "torque_test": None, "machine": None}
    code = None
    try:
        rep["machine"] = machine_info()
        code = _run(target, seconds, readout, torque_test, out, err, rep)
        return code
    except KeyboardInterrupt:
        rep["interrupted"] = True
        raise
    except Exception as exc:  # noqa: BLE001 - recorded, then the caller's one line
        rep["error"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        rep["exit_code"] = code
        rep["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        if report is not None:
            _write_report(report, rep)
            if code is not None and rep["rows"]:
                print(f"report: {report}", file=out, flush=True)


def _run(target: Target, seconds: float, readout: float, torque_test: bool, out, err, rep: dict) -> int:
    library = target.library
    if "/" in library and not os.path.exists(library):
        print(missing_line(library), file=err, flush=True)
        rep["result"] = "FAILED"
        rep["library_error"] = missing_line(library)
        return 2

    from devices.base import DEV_LIBRARY_INVALID, DEV_LIBRARY_NOT_FOUND, DeviceError
    from devices.touch import load_hd_library

    planned = ROWS if torque_test else ROWS[:-1]

    try:
        load_hd_library(library)
    except DeviceError as exc:
        text = str(exc.__cause__) if exc.__cause__ is not None else exc.message
        rep["library_error"] = text
        if exc.code == DEV_LIBRARY_NOT_FOUND:
            kind, detail, remedies = load_failure(library, text)
            if kind == "missing":
                print(missing_line(library), file=err, flush=True)
                rep["result"] = "FAILED"
                return 2
        elif exc.code == DEV_LIBRARY_INVALID:
            detail = f"{library} is not an HD library ({text})"
            remedies = ["pass --library with the path of OpenHaptics' libHD.so"]
        else:
            detail, remedies = str(exc), []
        t = _Table(out, planned, rep)
        t.header(_title(target))
        t.row("library loads", "FAILED", detail, remedies)
        t.summary()
        return 2

    t = _Table(out, planned, rep)
    t.header(_title(target))
    where = _loaded_from(library) if "/" not in library else None
    rep["target"]["library_loaded_from"] = where or (os.path.realpath(library) if "/" in library else None)
    t.row("library loads", "ok", library + (f" (from {where})" if where else ""))
    t.row("environment", *environment_check(target.name))
    t.row("device node", *node_check(rep["machine"]["device_nodes"]))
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
    return f"elsync device check: library {target.library}, device {name_text(target.name)}{src}"


def _device_checks(t: _Table, target: Target, seconds: float, readout: float, torque_test: bool,
                   devs: list) -> None:
    from devices.base import (DEV_NOT_CALIBRATED, DEV_SERVO_UNAVAILABLE, DEV_TIMEOUT, DeviceError,
                              error_name)
    from devices.touch import TouchDevice

    rep = t.report

    def make(mode: str, **kw):
        d = TouchDevice(target.library, target.name, mode, **{**target.device_kw, **kw})
        devs.append(d)
        return d

    # the device initializes, its calibration
    dev = make("joint")
    try:
        dev.start()
    except DeviceError as exc:
        calib = exc.code == DEV_NOT_CALIBRATED or exc.message.startswith("hdCheckCalibration")
        if not calib:
            rep["device"] = {"error": str(exc), "error_code": exc.code, "error_name": error_name(exc.code)}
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
        rep["device"] = _device_info(dev)
        t.row("device initializes", "ok", _device_line(dev))
        _calibration_row(t, dev.calibration, exc)
        return
    rep["device"] = _device_info(dev)
    t.row("device initializes", "ok", _device_line(dev))
    _calibration_row(t, dev.calibration, None)

    # servo rate
    if not _servo_row(t, dev, seconds, error_name, target.clock):
        return

    # live readout: joint angles, then the position from a Cartesian-mode device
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

    # torque test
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


def _device_info(dev) -> dict:
    """What start() found (read before the scheduler ran, or in the servo thread), for the report."""
    return {"model": dev.model, "max_force_N": dev.max_force_N, "continuous_force_N": dev.continuous_force_N,
            "joint_torque_limits_Nm": [float(v) for v in dev.limits], "calibration": dict(dev.calibration or {}),
            "stall_timeout_s": dev.stall_timeout_ns / 1e9, "command_timeout_s": dev.command_timeout_s,
            "scheduler_rate_hz": dev.scheduler_rate_hz}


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


def _servo_row(t: _Table, dev, seconds: float, error_name, clock: str = "device") -> bool:
    """The servo rate from the native callback's own histogram and frame counter: this thread makes no
    HD call while the scheduler runs (the HD API's device queries are for the servo thread then)."""
    import numpy as np

    q = np.zeros(3)
    dev.servo_periods(reset=True)
    dev.poll_events()
    c0 = dev.counters()
    t0 = time.monotonic()
    status = 0
    samples = []                 # (frame, the frame's time stamp, ns): the frame rate over windows
    while time.monotonic() - t0 < seconds:
        time.sleep(min(0.05, max(0.0, seconds - (time.monotonic() - t0))))
        status = dev.read(q)
        if status:
            break
        samples.append((dev.frame, dev.frame_t_ns))
    elapsed = time.monotonic() - t0
    p = dev.servo_periods()
    dev.poll_events()            # drained: what happened is in the counters' codes
    c1 = dev.counters()
    stall_s = dev.stall_timeout_ns / 1e9
    window = min(max(RATE_WINDOW_S[0], seconds / 10), RATE_WINDOW_S[1])
    rates = window_rates(samples, window)
    codes = {k: v - c0.get("codes", {}).get(k, 0) for k, v in c1.get("codes", {}).items()}
    codes = {k: v for k, v in codes.items() if v > 0}
    rep = {"seconds": elapsed, "stall_timeout_s": stall_s, "clock": clock, "window_s": window,
           "window_rates_hz": rates, "hd_codes": codes}
    t.report["servo"] = rep
    if status:
        rep["error"] = error_name(status)
        t.row("servo rate", "FAILED", f"the device reported {error_name(status)} while servoing "
              f"({dev.last_error[2] if dev.last_error else ''})", fault_remedies(status))
        return False
    if p is None:
        t.row("servo rate", "FAILED", f"no servo frames in {elapsed:.1f} s", [SERVO_REMEDY])
        return False
    rate = 1.0 / p["p50"]
    med = float(np.median(rates)) if rates else p["frames"] / max(elapsed, 1e-9)
    verdict, reasons = servo_assess(p, stall_s, rates, clock)
    rep.update({"frames": p["frames"], "p50_s": p["p50"], "p99_s": p["p99"], "max_s": p["max"],
                "rate_hz": rate, "rate_median_hz": med,
                "rate_range_hz": [min(rates), max(rates)] if rates else None,
                "frames_per_s": p["frames"] / max(elapsed, 1e-9), "verdict": verdict, "reasons": reasons,
                **{k: p[k] for k in ("duty_p50", "duty_p99", "duty_max") if k in p}})
    spread = (f"{min(rates):.0f}-{max(rates):.0f} Hz over {len(rates)} windows of {window:g} s" if rates
              else f"{p['frames']} frames in {elapsed:.1f} s")
    detail = (f"servo period p50 {_fmt_ms(p['p50'])} ms, p99 {_fmt_ms(p['p99'])} ms, max {_fmt_ms(p['max'])} ms; "
              f"rate {med:.0f} Hz ({spread})")
    if 0.95 * NOMINAL_HZ <= rate <= 1.05 * NOMINAL_HZ:
        detail += "; the nominal 1 kHz"
    elif SLOW_OK_HZ <= rate < 0.95 * NOMINAL_HZ:
        detail += ("; below the 1 kHz asked for, as a USB Touch runs (700-900 Hz)"
                   + (": the agent's loop follows the device clock (device.clock: device), so a slower servo "
                      "is fine" if clock == "device" else ""))
    remedies = []
    load = _load_note()
    for r in reasons:
        if r == "stall":
            remedies.append(f"a gap of {_fmt_ms(p['max'])} ms is longer than the stall timeout "
                            f"({stall_s * 1e3:.0f} ms), which stops an agent with DEV_STALLED: " + SERVO_REMEDY + load)
        elif r == "irregular":
            remedies.append(f"irregular periods: p99 {_fmt_ms(p['p99'])} ms is {p['p99'] / p['p50']:.1f} times the "
                            f"median: " + SERVO_REMEDY + load)
        elif r == "gap":
            remedies.append(f"a gap of {_fmt_ms(p['max'])} ms, close to the stall timeout ({stall_s * 1e3:.0f} ms) "
                            f"that stops an agent with DEV_STALLED: " + SERVO_REMEDY + load)
        elif r == "slow":
            remedies.append(f"slower than the {SLOW_OK_HZ:.0f}-900 Hz a USB Touch runs at: " + SERVO_REMEDY + load)
        elif r == "fast":
            remedies.append(f"faster than the {NOMINAL_HZ:.0f} Hz the scheduler was asked for "
                            f"(hdSetSchedulerRate): check the library is OpenHaptics' libHD.so")
        elif r == "timer":
            remedies.append("this config's device.clock is timer: its loop runs on its own 1 kHz timer, not on "
                            "these frames; set device.clock: device (a Touch's default) so the loop follows them")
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
    axes, unit = (JOINTS, "deg") if mode == "joint" else (("x", "y", "z"), "mm")
    t.report["readout"][mode] = {"unit": unit, "axes": list(axes), "samples": s.tolist(),
                                 "min": s.min(axis=0).tolist(), "max": s.max(axis=0).tolist(),
                                 "range": span.tolist(), "last": s[-1].tolist()}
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
    pulses = []
    t.report["torque_test"] = {"pulses": pulses}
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
        pulses.append({"joint": joint, "torque_Nm": PULSE_NM, "seconds": dur, "moved_deg": math.degrees(delta),
                       "sign": sign})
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
