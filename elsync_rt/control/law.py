"""What a control law is: its records, its kernels' contract, and its spec.

Every law of the thesis (and any law added later) is two compiled kernels
with one signature, over four records (``typing.NamedTuple`` of arrays,
which numba compiles as typed records):

    init(t, y, h, p, s)              first tick: sets the state ``s`` from the first measurement
    step(t, y, h, peers, p, s, o)    one tick: writes the outputs ``o``, advances ``s``

``t`` is the tick's experiment time (s), ``y`` the law's measurement (joint
angles ``q`` in rad, or the task position ``x = f(q)`` in m, as the spec's
``measures`` says), ``h`` the interval since the previous tick (s; ``dt``
on the nominal grid). What a law *is* -- its space, states, gains, logged
fields, theorem and equations -- is its :class:`LawSpec`, registered once
(``control.registry``); config validation, the agent, the simulator,
re-run, plots, check-gains and the log schema all read it from there.

Shapes: ``n`` joints, ``m`` error axes (``n`` in joint space, task axes in
task space), ``P`` model parameters, ``n_in`` in-links of the agent, ``K``
terms of the desired trajectory (``models.signals``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np


class LawParams(NamedTuple):
    """One agent's constants for a run.

    Parameters
    ----------
    kind : int
        Model id (``models.KIND``), selects M, C, F, G, Y, f and J.
    geometry : (g,) float
        The model's geometry (link lengths in m, see ``models.MODELS``).
    des_offset : (m,) float
        Offset of the desired trajectory (rad or m).
    des_terms : (K, TERM_WIDTH) float
        Packed sinusoid/ramp terms of the desired trajectory (``models.signals``).
    gains : (N_GAIN_ROWS, m) float
        Per-axis gains, rows as in ``control.gains`` (k1, k2, k_f, gamma, beta, Gamma_b, Gamma_y).
    gamma_theta : (P,) float
        Parameter adaptation gains (diagonal of Gamma_1, chapter 3).
    alpha : float
        The filter's alpha (1/s) of the sync terms' equality conditions (chapter 5 uses it in a_ref).
    subtask : (2, n) float
        Sub-task (5.29): weights ``w_g`` and direction times gain ``v_g``; zeros switch it off.
    theta_hat0 : (P,) float
        Initial parameter estimate (chapter 3) or constant best guess (chapter 5).
    b_hat0 : (m,) float
        Initial disturbance estimate (N m or N).
    phi : (m, 2, 2) float
        The filter's zero-order-hold transition over ``dt``, per axis (``filters.filter_matrices``).
    gam : (m, 2) float
        The filter's zero-order-hold input over ``dt``, per axis.
    """

    kind: int
    geometry: np.ndarray
    des_offset: np.ndarray
    des_terms: np.ndarray
    gains: np.ndarray
    gamma_theta: np.ndarray
    alpha: float
    subtask: np.ndarray
    theta_hat0: np.ndarray
    b_hat0: np.ndarray
    phi: np.ndarray
    gam: np.ndarray


class LawState(NamedTuple):
    """One agent's evolving state, set by ``init`` and advanced by ``step``.

    Parameters
    ----------
    xf : (m, 2) float
        The filter's state per axis: ``[p, r_f]`` (``e_f = p + k1 e``).
    e0 : (m,) float
        The first tick's error ``e(0)`` (rad or m).
    ye0 : (P,) float
        ``Y_d(0)' e(0)`` of the chapter 3 update law.
    acc_th : (P,) float
        Trapezoid accumulator of the parameter update's integral.
    acc_s : (m,) float
        Trapezoid accumulator of ``int (e_f + e)`` (disturbance estimates).
    des : (4, m) float
        Scratch: the desired trajectory and its first three derivatives at this tick.
    reg : (2, n, P) float
        Scratch: regressors (chapter 3: ``Y_d`` and ``dY_d/dt``).
    vec : (N_SCRATCH_VECTORS, max(n, m, P)) float
        Scratch vectors.
    mat : (N_SCRATCH_MATRICES, max(n, m), max(n, m)) float
        Scratch matrices (chapter 5: ``J``, ``J+``, ``N`` and their derivatives).

    The scratch fields mean nothing between ticks: they are buffers allocated
    with the state, so that a tick allocates nothing (docs/architecture.md, rule 5).
    """

    xf: np.ndarray
    e0: np.ndarray
    ye0: np.ndarray
    acc_th: np.ndarray
    acc_s: np.ndarray
    des: np.ndarray
    reg: np.ndarray
    vec: np.ndarray
    mat: np.ndarray


class LawOutput(NamedTuple):
    """What one tick computes (written by ``step``; a law leaves what it has not untouched).

    Parameters
    ----------
    e, ef, rf : (m,) float
        Error ``e = y_d - y``, filter output ``e_f`` and filter state ``r_f`` (rad or m).
    x : (m,) float
        Task position ``f(q)`` (m), for laws that compute it from ``q``.
    theta_hat : (P,) float
        Parameter estimate (chapter 3) or the constant best guess (chapter 5).
    b_hat : (m,) float
        Disturbance estimate (N m or N).
    force : (m,) float
        Task-space force (N): the command of a force law, or chapter 5's bracket applied through ``J'``.
    tau : (n,) float
        Joint torque (N m), the command of a torque law.
    """

    e: np.ndarray
    ef: np.ndarray
    rf: np.ndarray
    x: np.ndarray
    theta_hat: np.ndarray
    b_hat: np.ndarray
    force: np.ndarray
    tau: np.ndarray


class PeerInputs(NamedTuple):
    """The in-neighbours' delayed samples of one tick, in the order of the agent's in-links.

    Parameters
    ----------
    e, ef : (n_in, m) float
        ``e_j(t - T_ij(t))`` and ``e_fj(t - T_ij(t))``.
    delta : (n_in,) float
        1.0 where the link is in the sync sums this tick, else 0.0 (``delta_ij``).
    k3, k4 : (n_in, m) float
        The links' sync gains.
    """

    e: np.ndarray
    ef: np.ndarray
    delta: np.ndarray
    k3: np.ndarray
    k4: np.ndarray


N_SCRATCH_VECTORS = 12
N_SCRATCH_MATRICES = 10


def new_state(m: int, n_params: int, n: int) -> LawState:
    """A zero state for ``m`` error axes, ``n_params`` model parameters and ``n`` joints, its scratch included."""
    return LawState(np.zeros((m, 2)), np.zeros(m), np.zeros(n_params), np.zeros(n_params), np.zeros(m),
                    np.zeros((4, m)), np.zeros((2, n, n_params)), np.zeros((N_SCRATCH_VECTORS, max(n, m, n_params))),
                    np.zeros((N_SCRATCH_MATRICES, max(n, m), max(n, m))))


def new_output(m: int, n: int, n_params: int) -> LawOutput:
    return LawOutput(np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(n_params), np.zeros(m),
                     np.zeros(m), np.zeros(n))


# --------------------------------------------------------------------------
# the spec

JOINT, TASK = "joint", "task"
TORQUE, FORCE = "torque", "force"
ESTIMATES = ("theta_hat", "b_hat")
#: the state fields a law's ``desired`` may write, in the order of ``LawSpec.shared_desired``'s levels
DESIRED_FIELDS = ("des", "reg")


@dataclass(frozen=True)
class Equation:
    """A thesis equation and the function that implements it (``module:function``)."""

    number: str  # "(3.12)"
    what: str
    function: str  # "elsync_rt.control.ch3_adaptive:step"


@dataclass(frozen=True)
class LawSpec:
    """Everything the rest of the runtime knows about a law.

    ``name`` is the config's ``law:`` value. ``space`` is where the error
    lives (``joint`` or ``task``); ``measures`` what ``init``/``step`` take
    as ``y`` (``q``, or ``x`` for a law fed the task position); ``command``
    what it outputs (``torque`` in ``o.tau`` or ``force`` in ``o.force``).
    ``gains`` are the per-axis config gains it needs (``k3``, ``k4`` per link
    included), ``param_gains`` those with the parameter dimension. ``has_rf``:
    its filter has ``k_f`` (``r_f`` is sent to peers and logged).
    ``estimates``: the estimate fields it logs. ``theta_hat_source``: how
    ``theta_hat`` starts -- ``"initial"`` (config ``theta_hat0``, then
    adapted), ``"best_guess"`` (``params_hat`` or ``params_hat_scale``,
    constant) or ``None``. ``law_id`` is its branch in the compiled dispatch
    (``control.dispatch``); a law without one (``-1``) still runs everywhere,
    on copies of the loops compiled for it (cached under a digest of its code,
    ``dispatch.plugin_digest``).

    ``desired(t, p, s)`` (optional, with ``step_given_desired``) is the part of
    ``step`` that depends on ``t`` and the desired trajectory only (it reads
    ``p.kind``, ``p.des_offset`` and ``p.des_terms``, and writes the state
    fields named in ``desired_writes``); ``step`` must equal ``desired`` then
    ``step_given_desired``, which reads those fields and writes them not. The
    simulator then evaluates the trajectory once per tick for every agent that
    shares it, instead of once per agent.
    """

    name: str
    chapter: str
    summary: str
    space: str
    measures: str
    command: str
    gains: tuple[str, ...]
    init: Callable
    step: Callable
    has_rf: bool = True
    param_gains: tuple[str, ...] = ()
    estimates: tuple[str, ...] = ()
    theta_hat_source: str | None = None
    subtask: bool = False
    needs_redundancy: bool = False
    theorem: str | None = None
    unchecked_conditions: tuple[str, ...] = ()
    link_conditions: bool = True  # the per-link delay conditions (d < 1, k3, k5) of the theorem apply
    equations: tuple[Equation, ...] = ()
    law_id: int = -1
    velocity_form: "LawSpec | None" = None  # the same law fed the true velocity (simulator cross-check)
    desired: Callable | None = None
    step_given_desired: Callable | None = None
    desired_writes: tuple[str, ...] = ()  # of DESIRED_FIELDS
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for key, value, allowed in (("space", self.space, (JOINT, TASK)), ("measures", self.measures, ("q", "x")),
                                    ("command", self.command, (TORQUE, FORCE))):
            if value not in allowed:
                raise ValueError(f"law {self.name}: {key} must be one of {allowed}, got {value!r}")
        bad = [e for e in self.estimates if e not in ESTIMATES]
        if bad:
            raise ValueError(f"law {self.name}: unknown estimates {bad} (allowed: {ESTIMATES})")
        if (self.desired is None) != (self.step_given_desired is None) or (self.desired is None) != (
                not self.desired_writes):
            raise ValueError(f"law {self.name}: desired, step_given_desired and desired_writes go together")
        bad = [f for f in self.desired_writes if f not in DESIRED_FIELDS]
        if bad:
            raise ValueError(f"law {self.name}: desired_writes {bad} not of {DESIRED_FIELDS}")
        if self.measures == "x" and self.space != TASK:
            raise ValueError(f"law {self.name}: only a task-space law can measure x")
        if self.command == FORCE and self.space != TASK:
            raise ValueError(f"law {self.name}: only a task-space law can command a force")

    @property
    def shared_desired(self) -> int:
        """What agents on one trajectory can share per tick: 0 nothing (no ``desired``), 1 ``s.des``,
        2 ``s.des`` and ``s.reg``."""
        return len(self.desired_writes)

    @property
    def task_space(self) -> bool:
        return self.space == TASK

    @property
    def commands_force(self) -> bool:
        return self.command == FORCE

    def command_dim(self, n_dof: int, m: int) -> int:
        return m if self.command == FORCE else n_dof

    @property
    def state_fields(self) -> tuple[str, ...]:
        """The fields of ``/agent/<id>/state`` beyond ``t, q, e, ef, tau``, in the simulator log's order."""
        return ((("rf",) if self.has_rf else ()) + (("x", "force") if self.task_space else ())
                + tuple(e for e in ESTIMATES if e in self.estimates))


def params_for(scen, index: int, spec: LawSpec) -> LawParams:
    """The ``LawParams`` of agent ``scen.agents[index]`` (a ``config.Scenario``): gains and the filter at ``dt``.

    The one place the filter is discretized for a run (the simulator and the
    live controller both call it). A law without ``r_f`` (``has_rf`` false)
    gets chapter 3's filter (no ``k_f``).
    """
    from .filters import filter_matrices
    from .gains import K1, K2, KF

    a = scen.agents[index]
    kf = a.gains[KF] if spec.has_rf else None
    phi, gam = filter_matrices(a.gains[K1], a.gains[K2], kf, scen.alpha, scen.dt)
    c = np.ascontiguousarray
    return LawParams(int(scen.model_info.kind), c(a.geometry, dtype=float).reshape(-1), c(scen.desired.offset),
                     c(scen.desired.terms), c(a.gains), c(a.gamma_theta), float(scen.alpha), c(scen.subtask),
                     c(a.theta_hat0), c(a.b_hat0), phi, gam)
