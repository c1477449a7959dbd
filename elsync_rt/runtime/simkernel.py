"""The simulated device's read and write as one compiled call each (the fast path of ``devices.sim``).

:class:`devices.sim.SimDevice` integrates any plant given as Python functions; when the plant is
one of ``elsync_rt.models``, :func:`elsync_rt.runtime.devicefactory.plant_model` also hands it
these kernels (a :class:`devices.sim.SimKernels`: read, write, advance), which do in one call
what its stepper path does in a dozen Python and numpy calls: the time model (substep count, the gap
longer than ``max_gap`` dropped and counted), the held torque (command + disturbance in joint
mode), the simulator's Heun (``models.integrate.plant_heun_into``, as the stepper did), the finite check, then the
encoder quantization and the copy into ``out`` (``read``) or the clamp of the new command
(``write``, ``clamp_into``). The arithmetic is that of the generic path, operation for operation, so the numbers
are the same bit for bit (``tests/test_sim_device_fast.py`` compares the two paths).

The kernels' arguments and return codes are the contract in ``devices/sim.py`` (``SimKernels``,
``KERNEL_*``): the device's buffer and counters (two arrays: every array argument costs the call
~0.1-0.2 us to unbox), then the plant's arguments ``(kind, n_th, n_geo, p)``: one buffer
``p = [th | geo | vecs | mats]`` (parameters, geometry, and the scratch of ``plant_heun_into``: ``vecs`` (7, n), the Heun's (4, n)
over ``forward_dynamics_into``'s (3, n), and ``mats`` (2, n, n)), which the stepper's closure uses
through views. In Cartesian mode the device computes ``tau = J(q)' F`` before the call
(numpy's BLAS, as before: a loop here would round differently); the kernel adds the disturbance.

The device-side arithmetic (``quantize``, the clamp) is repeated here rather than called from
``devices/base.py``: numba's cache would not notice edits there (``elsync_rt.jit`` tracks this
package only), and the tests check that both agree.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .. import models
from ..jit import kernel
from ..models.integrate import plant_heun_into

# codes of devices.sim.KERNEL_* (repeated: numba needs them as globals here)
_OK, _NONFINITE_STATE, _ENCODER_OVERFLOW, _INVALID_COMMAND = 0, 1, 2, 3
# slots of devices.sim's f (the tail of the buffer) and c (_F_*, _C_*)
_T, _DROPPED, _H_MAX, _GAP_MAX, _QUANTUM = 0, 1, 2, 3, 4
_SUBSTEPS, _CLAMPED, _CARTESIAN, _NQ, _N = 0, 1, 2, 3, 4


@kernel(inline=True)
def _plant(n, n_th, n_geo, p):
    """Views of the plant's buffer (devicefactory's layout): ``th``, ``geo``, ``vecs`` (7, n), ``mats`` (2, n, n)."""
    o = n_th + n_geo
    return p[:n_th], p[n_th:o], p[o:o + 7 * n].reshape((7, n)), p[o + 7 * n:o + 7 * n + 2 * n * n].reshape((2, n, n))


@kernel(inline=True)
def _advance(t_now, buf, c, kind, th, vecs, mats):
    """``SimDevice._advance`` with the stepper: 0 or ``_NONFINITE_STATE``."""
    nq, n = c[_NQ], c[_N]
    f = buf[5 * nq + 2 * n:]
    dt = t_now - f[_T]
    if not dt > 0.0:          # same instant, clock went backwards, or NaN
        return _OK
    f[_T] = t_now
    gap_max = f[_GAP_MAX]
    if dt > gap_max:
        f[_DROPPED] += dt - gap_max
        dt = gap_max
    nsub = int(math.ceil(dt / f[_H_MAX] - 1e-9))
    if nsub < 1:
        nsub = 1
    h = dt / nsub
    q, qd, tau, dist = buf[:nq], buf[nq:2 * nq], buf[2 * nq:3 * nq], buf[3 * nq:4 * nq]
    if c[_CARTESIAN]:         # tau = J(q)' F, computed by the device
        for i in range(nq):
            tau[i] = tau[i] + dist[i]
    else:
        cmd = buf[5 * nq:5 * nq + n]
        for i in range(nq):
            tau[i] = cmd[i] + dist[i]
    plant_heun_into(kind, q, qd, tau, th, h, nsub, vecs[:4], mats, vecs[4:])
    c[_SUBSTEPS] += nsub
    for i in range(2 * nq):
        if not np.isfinite(buf[i]):
            return _NONFINITE_STATE
    return _OK


@kernel
def sim_read(t_now, out, buf, c, kind, n_th, n_geo, p):
    """Advance to ``t_now``, then ``out`` <- the quantized angles (joint mode) or ``fk`` of them."""
    th, geo, vecs, mats = _plant(c[_NQ], n_th, n_geo, p)
    status = _advance(t_now, buf, c, kind, th, vecs, mats)
    if status:
        return status
    nq, n = c[_NQ], c[_N]
    src = buf[:nq]
    quantum = buf[5 * nq + 2 * n + _QUANTUM]
    if quantum > 0.0:         # devices.base.quantize
        qq = buf[4 * nq:5 * nq]
        ok = True
        for i in range(nq):
            v = np.rint(src[i] / quantum) * quantum
            qq[i] = v
            if not np.isfinite(v):
                ok = False
        if not ok:
            return _ENCODER_OVERFLOW
        src = qq
    if c[_CARTESIAN]:
        models.fk_into(kind, src, geo, out)
    else:
        for i in range(nq):
            out[i] = src[i]
    return _OK


@kernel
def sim_write(t_now, cmd_in, buf, c, kind, n_th, n_geo, p):
    """Advance to ``t_now`` under the held command, then hold ``cmd_in`` clamped to ``limits``."""
    th, geo, vecs, mats = _plant(c[_NQ], n_th, n_geo, p)
    status = _advance(t_now, buf, c, kind, th, vecs, mats)
    if status:
        return status
    nq, n = c[_NQ], c[_N]
    cmd, limits = buf[5 * nq:5 * nq + n], buf[5 * nq + n:5 * nq + 2 * n]
    clamped = clamp_into(cmd_in, limits, cmd)
    if clamped < 0:
        return _INVALID_COMMAND
    c[_CLAMPED] += clamped
    return _OK


@kernel(inline=True)
def clamp_into(cmd_in, limits, out):
    """``devices.base._clamp``: ``out <- clip(cmd_in, -limits, limits)``; -1 (``out`` untouched) if ``cmd_in`` has
    a non-finite entry, 1 if an axis was clamped, else 0 (the Touch's compiled write uses it too)."""
    for i in range(cmd_in.shape[0]):
        if not np.isfinite(cmd_in[i]):
            return -1
    clamped = 0
    for i in range(cmd_in.shape[0]):
        v = cmd_in[i]
        if v > limits[i]:
            v = limits[i]
            clamped = 1
        elif v < -limits[i]:
            v = -limits[i]
            clamped = 1
        out[i] = v
    return clamped


@kernel
def sim_advance(t_now, buf, c, kind, n_th, n_geo, p):
    """Only advance to ``t_now`` (``set_state``, ``set_disturbance``)."""
    th, geo, vecs, mats = _plant(c[_NQ], n_th, n_geo, p)
    return _advance(t_now, buf, c, kind, th, vecs, mats)


class SimRecord(NamedTuple):
    """A simulated device for the compiled loop: its buffer and counters (``devices.sim``'s ``buf`` and ``c``)
    and the plant's arguments (``SimKernels.plant``)."""

    buf: np.ndarray
    counts: np.ndarray
    kind: int
    n_th: int
    n_geo: int
    plant: np.ndarray


@kernel
def sim_record_read(dev, now_ns, out):
    """``sim_read`` at ``now_ns`` (CLOCK_MONOTONIC, the device's default clock): 0 or a ``KERNEL_*`` code."""
    return sim_read(now_ns / 1e9, out, dev.buf, dev.counts, dev.kind, dev.n_th, dev.n_geo, dev.plant)


@kernel
def sim_record_write(dev, cmd, tick, now_ns):
    """``sim_write`` at ``now_ns``: 0 or a ``KERNEL_*`` code."""
    return sim_write(now_ns / 1e9, cmd, dev.buf, dev.counts, dev.kind, dev.n_th, dev.n_geo, dev.plant)


@kernel
def sim_record_halt(dev, code):
    """Zero the held command (``SimDevice._latch``; Python latches the fault)."""
    nq, n = dev.counts[_NQ], dev.counts[_N]
    for i in range(n):
        dev.buf[5 * nq + i] = 0.0


@kernel
def sim_record_place(dev, now_ns, q):
    """``SimDevice.set_state(q)``: the plant at rest at ``q`` now (the time since the last call not integrated)."""
    nq, n = dev.counts[_NQ], dev.counts[_N]
    t_now = now_ns / 1e9
    if t_now > dev.buf[5 * nq + 2 * n + _T]:    # never backwards, as _advance
        dev.buf[5 * nq + 2 * n + _T] = t_now
    for i in range(nq):
        dev.buf[i] = q[i]
        dev.buf[nq + i] = 0.0


@kernel
def sim_record_push(dev, now_ns, tau_ext):
    """``SimDevice.set_disturbance(tau_ext)``: advance to now under the old torque, then hold ``tau_ext``
    (joint torques) as the world's; True (the device took it: nothing is added to the command)."""
    sim_advance(now_ns / 1e9, dev.buf, dev.counts, dev.kind, dev.n_th, dev.n_geo, dev.plant)
    nq = dev.counts[_NQ]
    for i in range(nq):
        dev.buf[3 * nq + i] = tau_ext[i]
    return True

