"""elsync-rt: output-feedback synchronization of networked Euler-Lagrange systems under delay.

Packages by role (calls go one way, top to bottom):

    cli, config      the command line and the one validated configuration
    runtime/         a live agent: the real-time loop, its controller, launch, devices
    sim/             the offline simulator of a whole network and its log
    analysis/        metrics, replay, re-run, plots, the thesis reproduction
    control/         the control laws of the thesis, one file per chapter, and their registry
    net/, log/       wire format, transport, delay emulation, auth; MCAP logging
    models/          plants (M, C, F, G, regressors, kinematics) and small math helpers
"""
from . import jit as _jit

_jit.install_when_numba_loads()  # numba's cache must know the whole tree before any cached njit decorator runs
