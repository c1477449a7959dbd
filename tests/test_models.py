"""Tests of elsync_rt.models: the plant properties of docs/thesis.md, "The plant".

Finite-difference checks use central differences with h = 1e-6 and a
tolerance of 1e-6 relative to the size of the reference quantity: tight
enough to catch a wrong sign or factor in any term, loose enough for the
~1e-10 round-off of the differences.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import elsync_rt.models as models
from elsync_rt.models import planar2, touch2, planar3, touch3

NAMES = list(models.KIND)
MODULES = {"planar2": planar2, "touch2": touch2, "planar3": planar3, "touch3": touch3}
H = 1e-6
REL = 1e-6
N_SAMPLES = 25


def close(a, b, rel=REL, atol=0.0):
    """max |a - b| <= rel * max |b| + atol (relative to the size of the reference)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = float(np.abs(b).max()) if b.size else 0.0
    err = float(np.abs(a - b).max()) if b.size else 0.0
    return err <= rel * scale + atol, (err, scale)


def assert_close(a, b, rel=REL, atol=0.0):
    ok, (err, scale) = close(a, b, rel, atol)
    assert ok, f"max error {err:.3e} > {rel:.1e} * {scale:.3e} + {atol:.1e}"


def rand_params(name, rng):
    """A physically meaningful parameter vector (M positive definite)."""
    if name == "planar2":
        th = np.array(planar2.TABLE_3_1[rng.integers(5)])
        return th * rng.uniform(0.8, 1.2, th.size)
    if name == "touch2":
        return np.array(touch2.DEFAULT_PARAMS) * rng.uniform(0.5, 1.5, 4)
    if name == "planar3":
        return np.array(planar3.TABLE_5_1[rng.integers(3)][0])
    th = touch3.params_from_physical(
        rng.uniform(0.1, 0.2), rng.uniform(0.1, 0.2), rng.uniform(0.02, 0.1),
        rng.uniform(0.02, 0.1), rng.uniform(1e-4, 2e-3), 9.81,
        rng.uniform(0.0, 5e-3, 3))
    return np.array(th)


def rand_geometry(name, rng):
    if name == "planar3":
        return np.array(planar3.TABLE_5_1[rng.integers(3)][1])
    if name == "touch3":
        return np.array([rng.uniform(0.1, 0.2), rng.uniform(0.1, 0.2),
                         rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2)])
    return np.zeros(0)


def states(name, seed, count=N_SAMPLES):
    rng = np.random.default_rng(seed)
    n = MODULES[name].N_DOF
    for _ in range(count):
        yield (rng.uniform(-math.pi, math.pi, n), rng.normal(0.0, 2.0, n),
               rng.normal(0.0, 5.0, n), rng.normal(0.0, 10.0, n),
               rand_params(name, rng), rand_geometry(name, rng))


def dmdt(dM, qd):
    return np.einsum("kij,k->ij", dM, qd)


# --------------------------------------------------------------------------
# registry and constants

@pytest.mark.parametrize("name", NAMES)
def test_registry_matches_module(name):
    mod = MODULES[name]
    info = models.MODELS[name]
    assert info.name == name and info.kind == models.KIND[name]
    assert info.n_dof == mod.N_DOF
    assert info.n_params == mod.N_PARAMS == len(mod.PARAM_NAMES) == len(mod.DEFAULT_PARAMS)
    assert info.param_names == mod.PARAM_NAMES
    assert info.n_task == mod.N_TASK
    assert info.geometry_names == mod.GEOMETRY_NAMES
    assert len(mod.DEFAULT_GEOMETRY) == len(mod.GEOMETRY_NAMES)
    assert info.default_params == tuple(mod.DEFAULT_PARAMS)
    assert all(isinstance(v, float) for v in mod.DEFAULT_PARAMS + mod.DEFAULT_GEOMETRY)
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.n_dof = 7  # frozen


def test_kinds_and_tables():
    assert models.KIND == {"planar2": 0, "touch2": 1, "planar3": 2, "touch3": 3}
    assert planar2.PARAM_NAMES == ("p1", "p2", "p3", "fd1", "fd2")
    assert planar2.TABLE_3_1[3] == (2.734, 0.412, 0.322, 4.73, 1.62)
    assert planar2.DEFAULT_PARAMS == planar2.TABLE_3_1[0]
    assert planar3.PARAM_NAMES == ("p1", "p2", "p3", "beta1", "beta2", "beta3",
                                   "fd1", "fd2", "fd3")
    assert planar3.TABLE_5_1[2] == ((0.5666, 0.1594, 0.1442, 1.4993, 0.485, 0.0626,
                                     4.8, 1.6, 1.2), (0.25, 0.35, 0.25))
    assert planar3.DEFAULT_PARAMS == planar3.TABLE_5_1[0][0]
    assert planar3.DEFAULT_GEOMETRY == planar3.TABLE_5_1[0][1]
    # reaches of Table 5.1's arms (docs/thesis.md)
    assert [round(sum(geo), 2) for _, geo in planar3.TABLE_5_1] == [0.70, 0.90, 0.85]


def test_touch_defaults():
    a1, a2, a3, a4, g1, g2, f1, f2, f3 = touch3.DEFAULT_PARAMS
    assert a1 == pytest.approx(1.0e-3)
    assert a2 == pytest.approx((0.05 / 3 + 0.05) * 0.135 ** 2)
    assert a3 == pytest.approx(0.05 * 0.135 ** 2)
    assert a4 == pytest.approx(0.05 * 0.135 ** 2 / 3)
    assert g1 == pytest.approx(0.075 * 9.81 * 0.135)
    assert g2 == pytest.approx(0.05 * 9.81 * 0.135 / 2)
    assert (f1, f2, f3) == (2e-3, 2e-3, 2e-3)
    # the orders of magnitude the assumed masses and lengths give
    assert all(1e-4 < a < 1e-2 for a in (a1, a2, a3, a4))
    assert 0.03 < g1 < 0.3
    assert touch2.DEFAULT_PARAMS == (a2, a1, a2, g1)


def test_touch2_is_touch3_without_link2():
    rng = np.random.default_rng(7)
    th3 = np.array(touch3.DEFAULT_PARAMS)
    th3[[2, 3, 5, 6, 7, 8]] = 0.0  # a3 = a4 = g2 = 0, no friction
    th2 = np.array(touch2.DEFAULT_PARAMS)
    for _ in range(10):
        q, qd, qdd = rng.uniform(-3, 3, 3), rng.normal(size=3), rng.normal(size=3)
        tau3 = models.inverse_dynamics(3, q, qd, qdd, th3)
        tau2 = models.inverse_dynamics(1, q[:2], qd[:2], qdd[:2], th2)
        assert_close(tau3[:2], tau2, 1e-12)
        assert_close(touch3.mass(q, th3)[:2, :2], touch2.mass(q[:2], th2), 1e-12)


# --------------------------------------------------------------------------
# dynamics properties, all models

@pytest.mark.parametrize("name", NAMES)
def test_mass_symmetric_positive_definite(name):
    kind = models.KIND[name]
    for q, _, _, _, th, _ in states(name, 1):
        M = models.mass(kind, q, th)
        assert M.shape == (MODULES[name].N_DOF,) * 2 and M.dtype == np.float64
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0.0


@pytest.mark.parametrize("name", NAMES)
def test_mass_partials_against_finite_differences(name):
    kind = models.KIND[name]
    n = MODULES[name].N_DOF
    for q, _, _, _, th, _ in states(name, 2):
        dM = models.mass_partials(kind, q, th)
        assert dM.shape == (n, n, n)
        fd = np.empty_like(dM)
        for k in range(n):
            e = np.zeros(n)
            e[k] = H
            fd[k] = (models.mass(kind, q + e, th) - models.mass(kind, q - e, th)) / (2 * H)
        assert_close(dM, fd)


@pytest.mark.parametrize("name", NAMES)
def test_skew_symmetry(name):
    kind = models.KIND[name]
    rng = np.random.default_rng(3)
    for q, qd, _, _, th, _ in states(name, 3):
        N = dmdt(models.mass_partials(kind, q, th), qd) - 2.0 * models.coriolis(kind, q, qd, th)
        scale = np.abs(N).max() + 1e-300
        assert np.abs(N + N.T).max() <= 1e-12 * scale
        v = rng.normal(size=q.size)
        assert abs(v @ N @ v) <= 1e-12 * scale * (v @ v)


@pytest.mark.parametrize("name", NAMES)
def test_christoffel_matches_coriolis(name):
    kind = models.KIND[name]
    for q, qd, _, _, th, _ in states(name, 4):
        Cc = models.christoffel_coriolis(models.mass_partials(kind, q, th), qd)
        C = models.coriolis(kind, q, qd, th)
        assert_close(C @ qd, Cc @ qd, 1e-12)
        # for all four models the C used is exactly the Christoffel C
        assert_close(C, Cc, 1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_regressor_is_linear_parametrisation(name):
    kind = models.KIND[name]
    mod = MODULES[name]
    rng = np.random.default_rng(5)
    for q, qd, qdd, _, _, _ in states(name, 5):
        th = rng.normal(size=mod.N_PARAMS)  # any th, not only physical ones
        Y = models.regressor(kind, q, qd, qdd)
        assert Y.shape == (mod.N_DOF, mod.N_PARAMS)
        M = models.mass(kind, q, th)
        C = models.coriolis(kind, q, qd, th)
        rhs = M @ qdd + C @ qd + models.friction(kind, th) * qd + models.gravity(kind, q, th)
        assert_close(Y @ th, rhs, 1e-12)
        assert_close(models.inverse_dynamics(kind, q, qd, qdd, th), rhs, 1e-12)


@settings(max_examples=30, deadline=None)
@given(name=st.sampled_from(NAMES),
       seed=st.integers(0, 2 ** 32 - 1),
       scale=st.floats(1e-3, 1e3))
def test_regressor_columns_hypothesis(name, seed, scale):
    """Column k of Y is the dynamics evaluated with th = e_k (for any state scale)."""
    kind = models.KIND[name]
    mod = MODULES[name]
    rng = np.random.default_rng(seed)
    q = rng.uniform(-10, 10, mod.N_DOF)
    qd = scale * rng.normal(size=mod.N_DOF)
    qdd = scale * rng.normal(size=mod.N_DOF)
    Y = models.regressor(kind, q, qd, qdd)
    for k in range(mod.N_PARAMS):
        e = np.zeros(mod.N_PARAMS)
        e[k] = 1.0
        col = models.inverse_dynamics(kind, q, qd, qdd, e)
        assert_close(Y[:, k], col, 1e-12, atol=1e-13 * max(1.0, scale * scale))


def _trajectory(n, rng):
    """q(t) = a + b sin(w t + p) per joint with exact derivatives to 3rd order."""
    a = rng.uniform(-2, 2, n)
    b = rng.uniform(0.2, 1.5, n)
    w = rng.uniform(0.5, 3.0, n)
    p = rng.uniform(0, 2 * math.pi, n)

    def at(t):
        x = w * t + p
        return (a + b * np.sin(x), b * w * np.cos(x), -b * w ** 2 * np.sin(x),
                -b * w ** 3 * np.cos(x))
    return at


@pytest.mark.parametrize("name", NAMES)
def test_regressor_dot_against_finite_differences(name):
    kind = models.KIND[name]
    n = MODULES[name].N_DOF
    rng = np.random.default_rng(6)
    for _ in range(N_SAMPLES):
        traj = _trajectory(n, rng)
        t = rng.uniform(0, 10)
        q, qd, qdd, qddd = traj(t)
        Yd = models.regressor_dot(kind, q, qd, qdd, qddd)
        Yp = models.regressor(kind, *traj(t + H)[:3])
        Ym = models.regressor(kind, *traj(t - H)[:3])
        assert_close(Yd, (Yp - Ym) / (2 * H))


@pytest.mark.parametrize("name", NAMES)
def test_forward_dynamics_inverts_dynamics(name):
    kind = models.KIND[name]
    for q, qd, qdd, _, th, _ in states(name, 8):
        tau = models.inverse_dynamics(kind, q, qd, qdd, th)
        qdd2 = models.forward_dynamics(kind, q, qd, tau, th)
        assert_close(qdd2, qdd, 1e-9)
        # and against a dense solve of M qdd = tau - C qd - F_d qd - G
        M = models.mass(kind, q, th)
        rhs = (tau - models.coriolis(kind, q, qd, th) @ qd
               - models.friction(kind, th) * qd - models.gravity(kind, q, th))
        assert_close(qdd2, np.linalg.solve(M, rhs), 1e-9)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10.0, 10.0), min_size=6, max_size=6), st.integers(0, len(planar2.TABLE_3_1) - 1))
def test_planar2_closed_form_forward_dynamics_is_the_general_path_bit_for_bit(x, robot):
    """The simulator's plant uses planar2's closed form; it must give exactly the general path's numbers
    (M, C, F_d, G, 2x2 solve), so that no simulated or live figure moves with it."""
    q, qd, tau = np.array(x[:2]), np.array(x[2:4]), np.array(x[4:])
    th = np.array(planar2.TABLE_3_1[robot])
    kind = models.KIND["planar2"]
    closed, general = np.empty(2), np.empty(2)
    models.forward_dynamics_into(kind, q, qd, tau, th, np.empty((2, 2, 2)), np.empty((3, 2)), closed)
    models.forward_dynamics_general_into(kind, q, qd, tau, th, np.empty((2, 2, 2)), np.empty((3, 2)), general)
    assert closed.tobytes() == general.tobytes()


def test_generic_solver_for_larger_systems():
    rng = np.random.default_rng(9)
    for n in (1, 4, 6):
        A = rng.normal(size=(n, n))
        M = A @ A.T + n * np.eye(n)
        b = rng.normal(size=n)
        assert_close(models._solve_spd_small(M, b), np.linalg.solve(M, b), 1e-12)


# --------------------------------------------------------------------------
# kinematics

@pytest.mark.parametrize("name", NAMES)
def test_kinematics_shapes(name):
    kind = models.KIND[name]
    mod = MODULES[name]
    n, m = mod.N_DOF, mod.N_TASK
    q = np.full(n, 0.3)
    geo = np.array(mod.DEFAULT_GEOMETRY, dtype=float)
    assert models.fk(kind, q, geo).shape == (m,)
    assert models.jacobian(kind, q, geo).shape == (m, n)
    assert models.jacobian_dir(kind, q, q, geo).shape == (m, n)


@pytest.mark.parametrize("name", ["planar3", "touch3"])
def test_jacobian_against_finite_differences(name):
    kind = models.KIND[name]
    for q, _, _, _, _, geo in states(name, 10):
        J = models.jacobian(kind, q, geo)
        assert_close(MODULES[name].fk(q, geo), models.fk(kind, q, geo), 0.0)
        fd = np.empty_like(J)
        for k in range(q.size):
            e = np.zeros(q.size)
            e[k] = H
            fd[:, k] = (models.fk(kind, q + e, geo) - models.fk(kind, q - e, geo)) / (2 * H)
        assert_close(J, fd)


@pytest.mark.parametrize("name", ["planar3", "touch3"])
def test_jacobian_dir_against_finite_differences(name):
    kind = models.KIND[name]
    for q, v, _, _, _, geo in states(name, 11):
        dJ = models.jacobian_dir(kind, q, v, geo)
        fd = (models.jacobian(kind, q + H * v, geo) - models.jacobian(kind, q - H * v, geo)) / (2 * H)
        assert_close(dJ, fd)


def test_planar3_fk_values():
    geo = np.array([0.2, 0.25, 0.25])
    assert_close(planar3.fk(np.zeros(3), geo), np.array([0.7, 0.0]), 1e-15)
    assert_close(planar3.fk(np.array([math.pi / 2, -math.pi / 2, 0.0]), geo),
                 np.array([0.5, 0.2]), 1e-15)


# --------------------------------------------------------------------------
# planar3: the printed C of section 5.6 against the Christoffel C

def printed_planar3_C(q, qd, th):
    """C exactly as printed in thesis section 5.6 (typed in independently)."""
    p1, p2, p3 = th[0], th[1], th[2]
    s2, s3, s23 = math.sin(q[1]), math.sin(q[2]), math.sin(q[1] + q[2])
    d1, d2, d3 = qd
    return np.array([
        [-(p1 * s2 + p2 * s23) * d2 - (p2 * s23 + p3 * s3) * d3,
         -(p1 * s2 + p2 * s23) * (d1 + d2) - (p2 * s23 + p3 * s3) * d3,
         -(p2 * s23 + p3 * s3) * (d1 + d2 + d3)],
        [(p1 * s2 + p2 * s23) * d1 - p3 * s3 * d3,
         -p3 * s3 * d3,
         -p3 * s3 * (d1 + d2 + d3)],
        [(p2 * s23 + p3 * s3) * d1 + p3 * s3 * d2,
         p3 * s3 * (d1 + d2),
         0.0],
    ])


def test_planar3_printed_C_equals_christoffel_C():
    """Finding: no entry of the printed C disagrees with the printed M.

    The printed C equals the Christoffel C of the printed M entry by entry,
    so its Coriolis vector and its skew symmetry are those of the consistent C.
    """
    for robot in range(3):
        for q, qd, _, _, _, _ in states("planar3", 20 + robot, 10):
            th = np.array(planar3.TABLE_5_1[robot][0])
            Cp = printed_planar3_C(q, qd, th)
            Cc = models.christoffel_coriolis(planar3.mass_partials(q, th), qd)
            assert_close(Cp, Cc, 1e-13)
            assert_close(Cp @ qd, Cc @ qd, 1e-13)
            assert_close(planar3.coriolis(q, qd, th), Cp, 1e-13)
            N = dmdt(planar3.mass_partials(q, th), qd) - 2.0 * Cp
            assert np.abs(N + N.T).max() <= 1e-12 * np.abs(N).max()


def test_planar3_check_is_sensitive_to_a_single_sign():
    """Control: one flipped sign in a printed entry (C21's -p3 s3 q3') is caught."""
    rng = np.random.default_rng(30)
    th = np.array(planar3.DEFAULT_PARAMS)
    q, qd = rng.uniform(-3, 3, 3), rng.normal(size=3)
    Cbad = printed_planar3_C(q, qd, th)
    Cbad[1, 0] += 2.0 * th[2] * math.sin(q[2]) * qd[2]
    N = dmdt(planar3.mass_partials(q, th), qd) - 2.0 * Cbad
    assert np.abs(N + N.T).max() > 1e-3 * np.abs(N).max()
    assert not close(Cbad @ qd, planar3.coriolis(q, qd, th) @ qd, 1e-6)[0]


def test_planar3_mass_positive_definite_for_table_5_1():
    """M(q) is SPD for Table 5.1 over the whole (q2, q3) torus; min at q2 = q3 = 0.

    The reference minimum is derived from the parameters, not from ``planar3.mass``: at q2 = q3 = 0
    (c2 = c3 = c23 = 1) the printed 5.6 entries are
        m11 = b1 + 2 p1 + 2 p2 + 2 p3,  m12 = b2 + p1 + p2 + 2 p3,  m13 = b3 + p2 + p3,
        m22 = b2 + 2 p3,               m23 = b3 + p3,              m33 = b3,
    and the eigenvalues are the roots of lam^3 - I1 lam^2 + I2 lam - I3 with I1 = trace,
    I2 = the sum of the principal 2x2 minors, I3 = det. The smallest root is about 2.49e-3, 1.61e-3,
    2.96e-3 kg m^2 for Robots 1..3.
    """
    grid = np.linspace(-math.pi, math.pi, 73)

    def smallest_root_at_zero(th):
        p1, p2, p3, b1, b2, b3 = th[:6]
        m11, m12, m13 = b1 + 2 * p1 + 2 * p2 + 2 * p3, b2 + p1 + p2 + 2 * p3, b3 + p2 + p3
        m22, m23, m33 = b2 + 2 * p3, b3 + p3, b3
        i1 = m11 + m22 + m33
        i2 = (m11 * m22 - m12 ** 2) + (m11 * m33 - m13 ** 2) + (m22 * m33 - m23 ** 2)
        i3 = (m11 * (m22 * m33 - m23 ** 2) - m12 * (m12 * m33 - m23 * m13) + m13 * (m12 * m23 - m22 * m13))
        roots = np.roots([1.0, -i1, i2, -i3])
        assert np.all(np.abs(roots.imag) < 1e-12)  # symmetric: real roots
        return float(roots.real.min())

    for th, _ in planar3.TABLE_5_1:
        lam_ref = smallest_root_at_zero(th)
        th = np.array(th)
        lam = min(np.linalg.eigvalsh(planar3.mass(np.array([0.0, a, b]), th))[0]
                  for a in grid for b in grid)
        lam0 = np.linalg.eigvalsh(planar3.mass(np.zeros(3), th))[0]
        assert lam > 0.0
        assert lam == pytest.approx(lam0)
        assert lam0 == pytest.approx(lam_ref, rel=1e-9)


# --------------------------------------------------------------------------
# touch2: the cos^2 fix of (3.40) (docs/thesis.md)

def test_touch2_ocr_mass_with_cos_breaks_skew_symmetry():
    """The OCR's m11 = p1 cos(q2) + p2 is inconsistent with the printed C."""
    th = np.array(touch2.DEFAULT_PARAMS)
    q, qd = np.array([0.2, 0.7]), np.array([1.0, -0.5])
    dM_ocr = np.zeros((2, 2, 2))
    dM_ocr[1, 0, 0] = -th[0] * math.sin(q[1])
    N = dmdt(dM_ocr, qd) - 2.0 * touch2.coriolis(q, qd, th)
    assert np.abs(N + N.T).max() > 1e-2 * np.abs(N).max()


# --------------------------------------------------------------------------
# touch3: derivation and reachability

def _rod_points(q, s_nodes, l1, l2):
    """3-D positions (r, z cylindrical -> device axes, as touch3.fk) of points on both rods."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    r1, z1 = s_nodes * l1 * math.cos(q[1]), s_nodes * l1 * math.sin(q[1])
    r2 = l1 * math.cos(q[1]) + s_nodes * l2 * math.sin(q[2])
    z2 = l1 * math.sin(q[1]) - s_nodes * l2 * math.cos(q[2])
    p1 = np.stack([-s1 * r1, z1, c1 * r1], 1)
    p2 = np.stack([-s1 * r2, z2, c1 * r2], 1)
    return p1, p2


def test_touch3_mass_and_gravity_from_rigid_rods():
    """Re-derive M and G numerically from two uniform rods and the turret."""
    l1, l2, m1, m2, I0, g = 0.14, 0.12, 0.04, 0.07, 8e-4, 9.81
    th = np.array(touch3.params_from_physical(l1, l2, m1, m2, I0, g, (0, 0, 0)))
    x, w = np.polynomial.legendre.leggauss(6)
    s = 0.5 * (x + 1.0)   # nodes on [0, 1]; exact for the quadratic integrands
    w = 0.5 * w
    rng = np.random.default_rng(40)
    for _ in range(10):
        q, qd = rng.uniform(-2, 2, 3), rng.normal(size=3)
        pp, pm = _rod_points(q + H * qd, s, l1, l2), _rod_points(q - H * qd, s, l1, l2)
        v1 = (pp[0] - pm[0]) / (2 * H)
        v2 = (pp[1] - pm[1]) / (2 * H)
        T = (0.5 * m1 * w @ (v1 ** 2).sum(1) + 0.5 * m2 * w @ (v2 ** 2).sum(1)
             + 0.5 * I0 * qd[0] ** 2)
        assert T == pytest.approx(0.5 * qd @ touch3.mass(q, th) @ qd, rel=1e-8)

        def V(qq):
            a, b = _rod_points(qq, s, l1, l2)
            return g * (m1 * w @ a[:, 1] + m2 * w @ b[:, 1])
        Gfd = np.array([(V(q + H * e) - V(q - H * e)) / (2 * H) for e in np.eye(3)])
        assert_close(touch3.gravity(q, th), Gfd)


def test_touch3_center_posture_maps_to_origin():
    geo = np.array(touch3.DEFAULT_GEOMETRY)
    qc = np.array(touch3.CENTER_POSTURE)
    assert_close(touch3.fk(qc, geo), np.zeros(3), 0.0, atol=1e-15)
    # the ranges bound (q1, q2, q3 - q2); the elbow's relative angle there is -0.481
    c = touch3.limit_coords(qc)
    assert_close(c, np.array([qc[0], qc[1], qc[2] - qc[1]]), 0.0)
    for k, (lo, hi) in enumerate(touch3.JOINT_RANGES):
        assert lo + 0.3 < c[k] < hi - 0.3
    assert touch3.in_range(qc, 0.3) and not touch3.in_range(qc, 0.33)


def _ik(x, q0, geo, tol=1e-12):
    q = q0.copy()
    for _ in range(50):
        r = x - touch3.fk(q, geo)
        if np.abs(r).max() < tol:
            return q
        q = q + np.linalg.solve(touch3.jacobian(q, geo), r)
    raise AssertionError(f"IK did not converge for {x}")


def test_touch3_reaches_thesis_task_path_4_39():
    """x_d (4.39) [40 cos(0.1 pi t), -20 - 30 sin(0.2 pi t), -20] mm (device frame) is reachable
    inside the joint ranges (elbow on q3 - q2), with the margins touch3's docstring quotes."""
    geo = np.array(touch3.DEFAULT_GEOMETRY)
    t = np.linspace(0.0, 20.0, 201)  # one full period of both components
    xd = np.stack([40 * np.cos(0.1 * np.pi * t), -20 - 30 * np.sin(0.2 * np.pi * t),
                   np.full_like(t, -20.0)], 1) * 1e-3
    q = np.array(touch3.CENTER_POSTURE)
    qs = []
    for x in xd:
        q = _ik(x, q, geo)
        assert_close(touch3.fk(q, geo), x, 0.0, atol=1e-11)
        qs.append(q)
    qs = np.array(qs)
    margins = np.array([touch3.range_margin(qq) for qq in qs]).min(axis=0)
    assert margins[0] > 0.6 and margins[1] > 0.55, margins      # waist, shoulder
    assert 0.15 < margins[2] < 0.2, margins                     # elbow q3 - q2: the tightest
    rel = qs[:, 2] - qs[:, 1]
    assert -0.66 < rel.min() and rel.max() < -0.53
    assert all(touch3.in_range(qq, 0.15) for qq in qs)
    # the path is in front of the shoulder, on the user's side (z0 = -0.14 m)
    assert np.all(np.cos(qs[:, 0]) * (geo[0] * np.cos(qs[:, 1]) + geo[1] * np.sin(qs[:, 2])) > 0.1)
    # well away from the singularities (J well conditioned along the path)
    assert max(np.linalg.cond(touch3.jacobian(qq, geo)) for qq in qs) < 2.1


# --------------------------------------------------------------------------
# compilation

_CACHE_PROBE = """
import sys
import numpy as np
import elsync_copy.models as models
assert models.__file__.startswith(sys.argv[1]), models.__file__   # the copy, not the installed package
q, qd, qdd = np.array([0.3, -0.7]), np.array([0.5, 1.1]), np.array([-0.2, 0.4])
print(repr(models.regressor(0, q, qd, qdd).tolist()))
"""


def _cache_files(cache_dir):
    return {p.relative_to(cache_dir): p.stat().st_mtime_ns for p in cache_dir.rglob("*") if p.is_file()}


def test_dispatcher_cache_is_reused_and_notices_edits_to_inlined_models(tmp_path):
    """What ``cache=True`` plus ``elsync_rt.jit`` promise, by behaviour, on a copy of the models package:
    a first process compiles the dispatcher ``models.regressor`` and writes it to the on-disk cache; a second
    process reuses it (writes nothing: no recompile) and gets the same result; after an edit to
    ``planar2.regressor`` (inlined into the dispatcher, in another file) a third process gets the edited
    result, not the stale cached one."""
    import os
    import shutil
    import subprocess
    import sys

    pkg = tmp_path / "pkg" / "elsync_copy"  # another name: the editable install would shadow elsync_rt
    shutil.copytree(Path(models.__file__).parent, pkg / "models", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(Path(models.__file__).parents[1] / "jit.py", pkg / "jit.py")
    (pkg / "__init__.py").write_text((Path(models.__file__).parents[1] / "__init__.py").read_text())
    cache = tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "pkg"), "NUMBA_CACHE_DIR": str(cache)}

    def run():
        r = subprocess.run([sys.executable, "-c", _CACHE_PROBE, str(pkg)], capture_output=True, text=True,
                           env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        return np.array(eval(r.stdout))

    q, qd, qdd = np.array([0.3, -0.7]), np.array([0.5, 1.1]), np.array([-0.2, 0.4])
    want = planar2.regressor(q, qd, qdd)
    first = run()
    np.testing.assert_array_equal(first, want)
    written = _cache_files(cache)
    assert any("regressor" in str(p) and p.suffix == ".nbi" for p in written), sorted(map(str, written))
    second = run()
    np.testing.assert_array_equal(second, first)
    assert _cache_files(cache) == written  # loaded from the cache: nothing recompiled or rewritten
    src = pkg / "models" / "planar2.py"
    text = src.read_text()
    assert text.count("    Y[0, 0] = a1\n") == 1
    src.write_text(text.replace("    Y[0, 0] = a1\n", "    Y[0, 0] = 2.0 * a1\n"))
    edited = run()
    assert edited[0, 0] == 2.0 * want[0, 0] != want[0, 0]
    np.testing.assert_array_equal(np.delete(edited.ravel(), 0), np.delete(want.ravel(), 0))


def test_unknown_kind_raises():
    with pytest.raises(ValueError):
        models.mass(7, np.zeros(2), np.zeros(5))
