"""The plant's integrator: Heun (RK2) steps of ``models.forward_dynamics`` with the torque held.

One integrator for the offline simulator (``elsync_rt.sim.engine``) and the live simulated device
(``elsync_rt.runtime.devicefactory`` and ``simkernel``): a simulated plant integrates the same,
operation for operation, in both. Like the rest of ``models`` it calls only ``models``.
"""
import numpy as np
from numba import njit

from . import forward_dynamics_into
from ..jit import kernel


@njit(cache=True)
def plant_step(kind, q, qd, tau, th, dt, substeps):
    """Heun (RK2) from t to t + dt with ``tau`` held, in place."""
    plant_heun(kind, q, qd, tau, th, dt / substeps, substeps)


@njit(cache=True)
def plant_heun(kind, q, qd, tau, th, h, substeps):
    """``substeps`` Heun (RK2) steps of length ``h`` with ``tau`` held, in place on ``q``, ``qd``.

    The integrator of the simulator (``sim.engine``) and of the live simulated device
    (``runtime.devicefactory``, ``runtime.simkernel``), so both integrate alike.
    """
    n = q.shape[0]
    plant_heun_into(kind, q, qd, tau, th, h, substeps, np.empty((4, n)), np.empty((2, n, n)), np.empty((3, n)))


@kernel
def plant_heun_into(kind, q, qd, tau, th, h, substeps, vecs, mats, fd_vecs):
    """``plant_heun`` with its scratch given: ``vecs`` (4, n), and ``mats`` (2, n, n) and ``fd_vecs`` (3, n) for
    ``forward_dynamics_into``. No allocation."""
    a0, q1, v1, a1 = vecs[0], vecs[1], vecs[2], vecs[3]
    for _ in range(substeps):
        forward_dynamics_into(kind, q, qd, tau, th, mats, fd_vecs, a0)
        for j in range(q.shape[0]):
            q1[j] = q[j] + h * qd[j]
            v1[j] = qd[j] + h * a0[j]
        forward_dynamics_into(kind, q1, v1, tau, th, mats, fd_vecs, a1)
        for j in range(q.shape[0]):
            q[j] += 0.5 * h * (qd[j] + v1[j])
            qd[j] += 0.5 * h * (a0[j] + a1[j])
