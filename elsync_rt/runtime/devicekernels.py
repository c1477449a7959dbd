"""The device's side of the compiled loop: one set of kernels per device record type.

The loop (``runtime.loop``) calls ``device_read``, ``device_write``, ``device_wait``, ``device_frame``,
``device_halt``, ``device_place``, ``device_push`` and ``device_events`` on one argument, the device's
*record* (a NamedTuple of its buffers). At compile time each call becomes the kernel registered for that
record's class, so the loop is compiled (and cached) once per device type:

- the simulated device (``SimRecord``, ``runtime.simkernel``) and the Touch (``TouchRecord``,
  ``runtime.touchkernel``), built here from ``SimDevice.loop_kernels`` and ``TouchDevice.loop_state``;
- a device type whose ``DeviceType.loop_kernels`` (``devices.registry.LoopKernels``) names its own
  compiled kernels, over the record its device's ``loop_record()`` returns;
- any other device, written in plain Python: ``PythonRecord``, whose kernels call the device's own
  ``read``/``write``/... through numba's object mode, one call each (about 2-4 us on the machines here,
  ``docs/extending.md`` has the figure).

The contract of each kernel (``now_ns``: CLOCK_MONOTONIC ns; codes: 0, or a device code the device's
``loop_fault`` names afterwards, in Python):

- ``read(rec, now_ns, out) -> code``: the measurement (rad, or m) into ``out``;
- ``write(rec, cmd, tick, now_ns) -> code``: the command (N m, or N), stamped with the grid ``tick``;
- ``halt(rec, code)``: output zero from now on (a fault, a stop);
- ``wait(rec) -> 0 | 1``: the device clock: 0 once a frame newer than the last read is there, 1 after the
  device's stall timeout (Python's ``wait_frame(resumed=True)`` then goes on, between ticks);
- ``frame(rec) -> (count, t_ns)``: the last read's frame;
- ``place(rec, now_ns, q)``: a simulated plant at rest at ``q`` (the first tick); else nothing;
- ``push(rec, now_ns, tau) -> bool``: a simulated plant takes ``tau`` as the world's torque (True); else
  False, and the loop adds the push to the command;
- ``events(rec) -> bool``: whether the device has events for Python to log.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, objmode
from numba.extending import overload

from .simkernel import (SimRecord, sim_record_halt, sim_record_place, sim_record_push, sim_record_read,
                        sim_record_write)
from .touchkernel import TouchRecord, touch_events, touch_frame, touch_halt, touch_read, touch_wait, touch_write


class PythonRecord(NamedTuple):
    """A device in plain Python: its slot in ``_python_devices``, and whether it takes the grid tick with
    its command (``ServoDriven.write(cmd, tick)``)."""

    slot: int
    takes_tick: bool


#: the plain-Python devices of this process, by ``PythonRecord.slot``
_python_devices: list = []


def python_record(device) -> PythonRecord:
    """``device``'s record for the object-mode kernels (the device stays in ``_python_devices``)."""
    import devices

    for slot, d in enumerate(_python_devices):
        if d is device:
            break
    else:
        slot = len(_python_devices)
        _python_devices.append(device)
    return PythonRecord(slot, isinstance(device, devices.ServoDriven))


def _py(slot):
    return _python_devices[slot]


def _py_read(slot, out):
    return int(_py(slot).read(out))


def _py_write(slot, cmd, takes_tick, tick):
    d = _py(slot)
    return int(d.write(cmd, int(tick)) if takes_tick else d.write(cmd))


def _py_halt(slot):
    d = _py(slot)
    try:
        d.write(np.zeros(d.n))
    except Exception:  # noqa: BLE001 - a halt must not raise into the loop; Python names the fault after it
        pass


def _py_wait(slot):
    return 1 if int(_py(slot).wait_frame()) else 0


def _py_frame(slot):
    d = _py(slot)
    return int(d.frame), int(d.frame_t_ns)


def _py_place(slot, q):
    import devices

    d = _py(slot)
    if isinstance(d, devices.SimulatedPlant):
        d.set_state(q.copy())


def _py_push(slot, tau):
    import devices

    d = _py(slot)
    if isinstance(d, devices.SimulatedPlant):  # a zero push clears it (the window ended)
        d.set_disturbance(tau.copy() if tau.any() else None)
        return True
    return False


def _py_events(slot):
    d = _py(slot)
    return bool(getattr(d, "events_pending", lambda: False)())


@njit(cache=True)
def python_read(dev, now_ns, out):
    with objmode(code="int64"):
        code = _py_read(dev.slot, out)
    return code


@njit(cache=True)
def python_write(dev, cmd, tick, now_ns):
    with objmode(code="int64"):
        code = _py_write(dev.slot, cmd, dev.takes_tick, tick)
    return code


@njit(cache=True)
def python_halt(dev, code):
    with objmode():
        _py_halt(dev.slot)


@njit(cache=True)
def python_wait(dev):
    with objmode(code="int64"):
        code = _py_wait(dev.slot)
    return code


@njit(cache=True)
def python_frame(dev):
    with objmode(frame="int64", t_ns="int64"):
        frame, t_ns = _py_frame(dev.slot)
    return frame, t_ns


@njit(cache=True)
def python_place(dev, now_ns, q):
    with objmode():
        _py_place(dev.slot, q)


@njit(cache=True)
def python_push(dev, now_ns, tau):
    with objmode(took="boolean"):
        took = _py_push(dev.slot, tau)
    return took


@njit(cache=True)
def python_events(dev):
    with objmode(pending="boolean"):
        pending = _py_events(dev.slot)
    return pending


@njit(cache=True)
def no_wait(dev):
    return 0


@njit(cache=True)
def no_frame(dev):
    return 0, 0


@njit(cache=True)
def no_place(dev, now_ns, q):
    pass


@njit(cache=True)
def no_push(dev, now_ns, tau):
    return False


@njit(cache=True)
def no_events(dev):
    return False


class Kernels(NamedTuple):
    read: object
    write: object
    halt: object
    wait: object = no_wait
    frame: object = no_frame
    place: object = no_place
    push: object = no_push
    events: object = no_events


#: the kernels by record class: the shipped devices', then those ``register`` adds
_kernels: dict = {
    SimRecord: Kernels(sim_record_read, sim_record_write, sim_record_halt, place=sim_record_place,
                       push=sim_record_push),
    TouchRecord: Kernels(touch_read, touch_write, touch_halt, wait=touch_wait, frame=touch_frame,
                         events=touch_events),
    PythonRecord: Kernels(python_read, python_write, python_halt, python_wait, python_frame, python_place,
                          python_push, python_events),
}


def register(record_class: type, loop_kernels) -> None:
    """The compiled kernels of a device type's records (a ``devices.registry.LoopKernels``)."""
    k = loop_kernels
    _kernels[record_class] = Kernels(k.read, k.write, k.halt, k.wait or no_wait, k.frame or no_frame,
                                     k.place or no_place, k.push or no_push, k.events or no_events)


def _of(rec_type, name):
    cls = getattr(rec_type, "instance_class", None)
    kernels = _kernels.get(cls)
    return None if kernels is None else getattr(kernels, name)


# the loop's calls, each the registered kernel of the record's class (numba picks it at compile time)
def device_read(dev, now_ns, out):
    raise NotImplementedError("compiled code only")


def device_write(dev, cmd, tick, now_ns):
    raise NotImplementedError("compiled code only")


def device_halt(dev, code):
    raise NotImplementedError("compiled code only")


def device_wait(dev):
    raise NotImplementedError("compiled code only")


def device_frame(dev):
    raise NotImplementedError("compiled code only")


def device_place(dev, now_ns, q):
    raise NotImplementedError("compiled code only")


def device_push(dev, now_ns, tau):
    raise NotImplementedError("compiled code only")


def device_events(dev):
    raise NotImplementedError("compiled code only")


@overload(device_read)
def _device_read(dev, now_ns, out):
    fn = _of(dev, "read")
    if fn is not None:
        return lambda dev, now_ns, out: fn(dev, now_ns, out)


@overload(device_write)
def _device_write(dev, cmd, tick, now_ns):
    fn = _of(dev, "write")
    if fn is not None:
        return lambda dev, cmd, tick, now_ns: fn(dev, cmd, tick, now_ns)


@overload(device_halt)
def _device_halt(dev, code):
    fn = _of(dev, "halt")
    if fn is not None:
        return lambda dev, code: fn(dev, code)


@overload(device_wait)
def _device_wait(dev):
    fn = _of(dev, "wait")
    if fn is not None:
        return lambda dev: fn(dev)


@overload(device_frame)
def _device_frame(dev):
    fn = _of(dev, "frame")
    if fn is not None:
        return lambda dev: fn(dev)


@overload(device_place)
def _device_place(dev, now_ns, q):
    fn = _of(dev, "place")
    if fn is not None:
        return lambda dev, now_ns, q: fn(dev, now_ns, q)


@overload(device_push)
def _device_push(dev, now_ns, tau):
    fn = _of(dev, "push")
    if fn is not None:
        return lambda dev, now_ns, tau: fn(dev, now_ns, tau)


@overload(device_events)
def _device_events(dev):
    fn = _of(dev, "events")
    if fn is not None:
        return lambda dev: fn(dev)


def for_record(fn, record):
    """``fn`` (a cached compiled function taking a device record) for ``record``: itself, or, for a record
    class defined outside ``elsync_rt`` and ``devices`` (a test's, a script's), a copy of its own, cached
    under the digest of the code its kernels run (``dispatch.code_digest``). numba's cache index names the
    classes of its signatures by module, and one that another process cannot import makes it read the
    whole index as stale: in ``fn``'s own index such a class would cost every other process its cache; in
    the copy's, only processes that have the class ask for it."""
    from ..control.dispatch import code_digest, recompiled

    cls = type(record)
    if cls.__module__.split(".")[0] in ("elsync_rt", "devices"):
        return fn
    name = f"{cls.__module__}_{cls.__qualname__}".replace(".", "_")
    return recompiled(fn, name, {}, cache_key=code_digest(name, tuple(_kernels.get(cls, ()))))


@njit(cache=True)
def exercise(dev, now_ns, out, cmd, q):
    """Each kernel the loop calls on a running device but ``wait`` and ``halt``, once, before the run: a
    read, a zero command, the plant placed at ``q`` and the world's torque cleared, the events asked for.
    The first call of a plain-Python device's object-mode kernels costs tens of ms (numba prepares the
    object-mode call then), which must not fall on the first ticks."""
    device_read(dev, now_ns, out)
    cmd[:] = 0.0
    device_write(dev, cmd, 0, now_ns)
    device_place(dev, now_ns, q)
    push = q.copy()
    push[:] = 0.0
    device_push(dev, now_ns, push)
    device_events(dev)
