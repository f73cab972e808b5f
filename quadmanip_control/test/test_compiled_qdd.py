"""The compiled eq:qdd_des (compiled_qdd.solve) against TaskToJoint's numpy/LAPACK path."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_control import compiled_qdd
from quadmanip_control.impedance import TaskToJoint
from quadmanip_model import compiled
from quadmanip_model.kinematics import ZETA_IDX, KinematicState, Kinematics
from quadmanip_model.params import Params

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason='numba not importable')


@pytest.mark.parametrize('inversion', ['full', 'decoupled'])
def test_compiled_solve_equals_the_numpy_path(inversion) -> None:
    """Same ddzeta_des (to round-off), singular flags and s_min on random states, with a threshold
    that makes some of them take the damped inverse."""
    kin = Kinematics(Params.load().robot)
    t2j = TaskToJoint(kin, damping_threshold=0.3, inversion=inversion)
    assert t2j._compiled
    ks = KinematicState()
    rng = np.random.default_rng(23)
    damped = 0
    for _ in range(200):
        q = rng.uniform(-1.2, 1.2, 8)
        dq = rng.uniform(-2, 2, 8)
        kin.evaluate(q, dq, ks)
        args = (ks.J_v, ks.dJ_v, ks.Q_e, ks.dQ_e, rng.uniform(-3, 3, 6), rng.uniform(-1, 1, 6),
                rng.uniform(-2, 2, 2), dq)
        x_ref, sing_ref, smin_ref = t2j._solve_numpy(*args)
        x_ref = x_ref.copy()
        x = t2j.solve(args[0], args[1], args[2], args[3], dq, *args[4:7], dq).copy()
        assert t2j.singular == sing_ref
        assert t2j.s_min == pytest.approx(smin_ref, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-11 * max(1.0, np.abs(x_ref).max()))
        damped += sing_ref
    assert 0 < damped < 200             # both branches were exercised


def test_compiled_solve_is_never_nan() -> None:
    """A non-finite Jacobian gives x = 0, singular, s_min = 0, as damped_solve does."""
    kin = Kinematics(Params.load().robot)
    t2j = TaskToJoint(kin)
    J_v = np.zeros((6, 8))
    J_v[2, 3] = math.nan
    z6 = np.zeros((6, 6))
    x = t2j.solve(J_v, np.zeros((6, 8)), z6, z6, np.zeros(8), np.ones(6), np.zeros(6), np.zeros(2))
    assert np.all(x == 0.0) and t2j.singular and t2j.s_min == 0.0 and t2j.singular_count == 1


# --- compiled_qdd.svd6: the one-sided Jacobi SVD inside solve -----------------------------------------

def _svd6(A: np.ndarray):
    """compiled_qdd.svd6 of A into fresh NaN-filled arrays: (U, s, V, sweeps); A must come back
    untouched and the iteration must have converged."""
    A = np.ascontiguousarray(A, dtype=float)
    A0 = A.copy()
    U, V = np.full((6, 6), np.nan), np.full((6, 6), np.nan)
    s = np.full(6, np.nan)
    W = np.full((compiled_qdd.SVD_WORK_ROWS, 6), np.nan)
    sweeps = compiled_qdd.svd6(A, U, s, V, W)
    assert np.array_equal(A, A0)
    assert sweeps < compiled_qdd.SVD_MAX_SWEEPS           # converged
    return U, s, V, sweeps


def _check_factorization(A: np.ndarray, U: np.ndarray, s: np.ndarray, V: np.ndarray) -> None:
    """s descending and >= 0, U and V orthogonal to 1e-14, U diag(s) V^T = A to 1e-14 max|A| (<= 1e-14
    ||A||_2)."""
    assert np.all(np.isfinite(U)) and np.all(np.isfinite(V)) and np.all(np.isfinite(s))
    assert np.all(s >= 0.0) and np.all(np.diff(s) <= 0.0)
    I6 = np.eye(6)
    assert np.abs(U.T @ U - I6).max() < 1e-14
    assert np.abs(V.T @ V - I6).max() < 1e-14
    assert np.abs(U @ np.diag(s) @ V.T - A).max() <= 1e-14 * np.abs(A).max()


def _random_orthogonal(rng) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((6, 6)))
    return Q * np.sign(np.diag(R))


def test_svd6_random_matrices_against_lapack() -> None:
    """Random 6x6 (entries N(0, 1), and scaled by 1e-200 .. 1e200 to try the power-of-two scaling):
    the singular values agree with LAPACK's dgesdd (np.linalg.svd) to 1e-14 s_max. Both are backward
    stable (the computed values are exact for a matrix within a few eps ||A|| of A, so by Weyl each
    is within a few eps s_max of the true ones): 1e-14 ~ 45 eps, ~6 x the largest difference seen
    (1.7e-15 s_max over 20000 matrices)."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for k in range(500):
        A = rng.standard_normal((6, 6)) * (10.0 ** rng.integers(-200, 201) if k % 5 == 0 else 1.0)
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        s_ref = np.linalg.svd(A, compute_uv=False)
        err = np.abs(s - s_ref).max() / s_ref[0]
        worst = max(worst, err)
        assert err < 1e-14, (k, s, s_ref)
    assert worst > 0.0      # the comparison sees round-off, i.e. the two really are computed apart


def test_svd6_well_conditioned_singular_values_are_relatively_accurate() -> None:
    """cond(A) <= 100: every singular value to 1e-13 relative of LAPACK's (a few eps cond)."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        s_true = np.sort(rng.uniform(0.01, 1.0, 6))[::-1]
        A = _random_orthogonal(rng) @ np.diag(s_true) @ _random_orthogonal(rng).T
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        np.testing.assert_allclose(s, np.linalg.svd(A, compute_uv=False), rtol=1e-13, atol=0)


@pytest.mark.parametrize('rank', [5, 4, 3])
def test_svd6_rank_deficient(rank) -> None:
    """A = B C with B (6, rank) and C (rank, 6): the nonzero singular values as LAPACK's to 1e-14
    s_max, the 6 - rank others below 1e-14 s_max (round-off of the product), U and V still orthogonal
    (the columns that Jacobi leaves at round-off level are orthogonal by the stopping criterion)."""
    rng = np.random.default_rng(3 + rank)
    for _ in range(100):
        A = rng.standard_normal((6, rank)) @ rng.standard_normal((rank, 6))
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        s_ref = np.linalg.svd(A, compute_uv=False)
        assert np.abs(s - s_ref).max() < 1e-14 * s_ref[0]
        assert np.all(s[rank:] < 1e-14 * s[0]) and s[rank - 1] > 1e-6 * s[0]


def test_svd6_exactly_zero_columns_and_zero_matrix() -> None:
    """Exact zero singular values (zero columns, the zero matrix): s = 0 exactly there and U completed
    to an orthonormal basis (the Gram-Schmidt branch)."""
    U, s, V, sweeps = _svd6(np.zeros((6, 6)))
    assert np.all(s == 0.0) and sweeps == 0
    _check_factorization(np.zeros((6, 6)), U, s, V)
    rng = np.random.default_rng(4)
    for zero_cols in ([5], [0, 3], [1, 2, 4], [0, 1, 2, 3, 4]):
        A = rng.standard_normal((6, 6))
        A[:, zero_cols] = 0.0
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        nz = len(zero_cols)
        assert np.all(s[6 - nz:] == 0.0) and np.all(s[:6 - nz] > 0.0)
        np.testing.assert_allclose(s, np.linalg.svd(A, compute_uv=False), rtol=0, atol=1e-14 * s[0])
        # a zero row instead (rank-deficient, no zero column): a round-off-level value, not 0
        B = rng.standard_normal((6, 6))
        B[zero_cols, :] = 0.0
        U, s, V, _ = _svd6(B)
        _check_factorization(B, U, s, V)
        assert np.all(s[6 - nz:] < 1e-14 * s[0])


def test_svd6_rejects_wrong_shapes() -> None:
    """No writes past a too small work array (numba does not check bounds)."""
    A, U, V, s = np.eye(6), np.empty((6, 6)), np.empty((6, 6)), np.empty(6)
    for W in (np.empty((compiled_qdd.SVD_WORK_ROWS - 1, 6)), np.empty((compiled_qdd.SVD_WORK_ROWS, 5))):
        with pytest.raises(ValueError):
            compiled_qdd.svd6(A, U, s, V, W)
    with pytest.raises(ValueError):
        compiled_qdd.svd6(A, U, np.empty(5), V, np.empty((compiled_qdd.SVD_WORK_ROWS, 6)))


def test_svd6_diagonal_with_repeated_singular_values() -> None:
    """A diagonal matrix is already column-orthogonal: no rotation, s = |diag| sorted, exactly; U and
    V signed permutations. Repeated values in a full matrix: s to 1e-14, any orthogonal U, V."""
    d = np.array([2.0, -1.0, 2.0, 1.0, -3.0, 3.0])
    U, s, V, sweeps = _svd6(np.diag(d))
    assert sweeps == 0
    assert np.array_equal(s, [3.0, 3.0, 2.0, 2.0, 1.0, 1.0])
    _check_factorization(np.diag(d), U, s, V)
    assert np.array_equal(np.abs(U), np.abs(V)) and set(np.abs(U).ravel()) == {0.0, 1.0}
    d0 = np.array([1.0, 0.0, 2.0, 0.0, 0.0, 3.0])       # and zeros: the completion branch
    U, s, V, _ = _svd6(np.diag(d0))
    assert np.array_equal(s, [3.0, 2.0, 1.0, 0.0, 0.0, 0.0])
    _check_factorization(np.diag(d0), U, s, V)
    rng = np.random.default_rng(5)
    for rep in ([1.0] * 6, [2.0, 2.0, 2.0, 1.0, 1.0, 1.0], [3.0, 1.0, 1.0, 1.0, 1.0, 0.5]):
        A = _random_orthogonal(rng) @ np.diag(rep) @ _random_orthogonal(rng).T
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        np.testing.assert_allclose(s, rep, rtol=0, atol=1e-14)


def test_svd6_huge_condition_number() -> None:
    """Condition numbers 1e8 .. 1e15: against LAPACK's dgesdd to 1e-14 s_max (both absolute-accurate).
    Graded A = B D (B well conditioned, D spanning 12 decades): one-sided Jacobi also gets the
    tiny singular values to *relative* accuracy (Demmel-Veselic), checked against LAPACK's
    high-accuracy Jacobi driver dgejsv to 1e-12 relative; dgesdd does not (its s_min is off by far
    more, relatively), which shows that the relative check is not vacuous."""
    from scipy.linalg import lapack
    rng = np.random.default_rng(6)
    for cond in (1e8, 1e10, 1e12, 1e15):
        for _ in range(30):
            s_true = np.geomspace(1.0, 1.0 / cond, 6)
            A = _random_orthogonal(rng) @ np.diag(s_true) @ _random_orthogonal(rng).T
            U, s, V, _ = _svd6(A)
            _check_factorization(A, U, s, V)
            assert np.abs(s - np.linalg.svd(A, compute_uv=False)).max() < 1e-14 * s[0]
    gesdd_rel = 0.0
    for _ in range(50):
        B = rng.uniform(0.5, 1.5, (6, 6)) + 4.0 * np.eye(6)      # cond(B) ~ a few
        A = B @ np.diag(rng.permutation(np.geomspace(1.0, 1e-12, 6)))
        U, s, V, _ = _svd6(A)
        _check_factorization(A, U, s, V)
        sva, _, _, work, _, info = lapack.dgejsv(A, joba=0)
        assert info == 0
        s_ref = sva * (work[0] / work[1])
        np.testing.assert_allclose(s, s_ref, rtol=1e-12, atol=0)
        gesdd_rel = max(gesdd_rel, abs(np.linalg.svd(A, compute_uv=False)[5] - s_ref[5]) / s_ref[5])
    assert gesdd_rel > 1e-9


# --- compiled_qdd.solve on (nearly) singular J_zeta and at the damping threshold -----------------------

def _t2j_case(J: np.ndarray, rng):
    """TaskToJoint.solve's arguments for a chosen J_zeta (sigma columns and the rest random)."""
    J_v = rng.uniform(-1, 1, (6, 8))
    J_v[:, ZETA_IDX] = J
    return (J_v, rng.uniform(-1, 1, (6, 8)), rng.uniform(-1, 1, (6, 6)), rng.uniform(-1, 1, (6, 6)),
            rng.uniform(-3, 3, 6), rng.uniform(-1, 1, 6), rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 8))


def _compare_with_numpy(t2j, args):
    """The compiled solve against _solve_numpy with the tolerances of the random-state test."""
    x_ref, sing_ref, smin_ref = t2j._solve_numpy(*args)
    x_ref = x_ref.copy()
    x = t2j.solve(args[0], args[1], args[2], args[3], args[7], *args[4:7], args[7]).copy()
    assert t2j.singular == sing_ref
    assert t2j.s_min == pytest.approx(smin_ref, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-11 * max(1.0, np.abs(x_ref).max()))
    return x, smin_ref


def _singular_J(kind: str, rng) -> np.ndarray:
    """J_zeta-sized matrices (||J|| ~ 1, as the real one) that are nearly or exactly singular."""
    if kind.startswith('smin='):
        s = np.array([1.4, 1.1, 1.0, 0.9, 0.5, float(kind[5:])])
        return _random_orthogonal(rng) @ np.diag(s) @ _random_orthogonal(rng).T
    if kind.startswith('rank'):                    # a product: rank-deficient up to round-off
        r = int(kind[4:])
        return rng.uniform(-1, 1, (6, r)) @ rng.uniform(-1, 1, (r, 6)) / r
    J = rng.uniform(-1, 1, (6, 6))
    if kind == 'zero column':                      # exactly singular: s_min = 0
        J[:, 3] = 0.0
    elif kind == 'zero rows':                      # exactly rank 4
        J[[2, 5], :] = 0.0
    elif kind == 'equal columns':
        J[:, 4] = J[:, 1]
    return J


SINGULAR_KINDS = ['smin=1e-4', 'smin=1e-6', 'smin=1e-8', 'smin=1e-10', 'rank5', 'rank4', 'zero column',
                  'zero rows', 'equal columns']


@pytest.mark.parametrize('kind', SINGULAR_KINDS)
def test_compiled_solve_on_singular_jacobians(kind) -> None:
    """Nearly singular (s_min / s_max ~ 1e-4 .. 1e-10) and exactly singular J_zeta (rank 5 and 4,
    zero columns and rows, equal columns), threshold 0.3 as above: the damped inverse, x and s_min
    as the numpy/LAPACK path to the tolerances of the random-state test."""
    kin = Kinematics(Params.load().robot)
    t2j = TaskToJoint(kin, damping_threshold=0.3)
    rng = np.random.default_rng(SINGULAR_KINDS.index(kind))
    for _ in range(20):
        _, smin = _compare_with_numpy(t2j, _t2j_case(_singular_J(kind, rng), rng))
        assert t2j.singular and smin < 0.3


def _exact_damped_solve(J: np.ndarray, b: np.ndarray, lam2: float) -> np.ndarray:
    """(J^T J + lam2 I)^-1 J^T b in exact rational arithmetic (J, b, lam2 as stored), rounded once:
    the damped solution V diag(s / (s^2 + lam2)) U^T b without any SVD round-off."""
    from fractions import Fraction
    Jf = [[Fraction(float(v)) for v in row] for row in J]
    M = [[sum(Jf[k][i] * Jf[k][j] for k in range(6)) + (Fraction(lam2) if i == j else 0) for j in range(6)]
         for i in range(6)]
    y = [sum(Jf[k][i] * Fraction(float(b[k])) for k in range(6)) for i in range(6)]
    for c in range(6):                              # Gauss-Jordan (M is positive definite)
        for r in range(6):
            if r != c and M[r][c] != 0:
                f = M[r][c] / M[c][c]
                M[r] = [a - f * m for a, m in zip(M[r], M[c])]
                y[r] -= f * y[c]
    return np.array([float(y[i] / M[i][i]) for i in range(6)])


@pytest.mark.parametrize('kind', SINGULAR_KINDS)
def test_compiled_solve_on_singular_jacobians_at_the_default_threshold(kind) -> None:
    """The same matrices with the default threshold 1e-3: flags and s_min as the numpy/LAPACK path;
    x against the exact damped solution. x is then conditioned by 1 / lambda^2 = 1e6 in the small
    singular value: a backward error of eps ||J|| moves it by up to ~eps ||J|| |U^T rhs| / lambda^2
    ~ 1e-10, and LAPACK's dgesdd itself is that far from the exact solution (measured up to 1.5e-10
    max(1, |x|); dgesdd on J^T, an equally valid rounding, differs from dgesdd on J by as much), so
    the 1e-11 comparison with LAPACK above cannot hold here for any other SVD. The bound: 1e-11
    max(1, |x|) plus 2 eps ||J|| ||rhs|| / lambda^2 (the one-sided Jacobi error measured: up to
    4.4e-11, with the exactly singular kinds at 1e-15 where LAPACK is at ~1e-10)."""
    kin = Kinematics(Params.load().robot)
    eps_thr = 1e-3
    t2j = TaskToJoint(kin, damping_threshold=eps_thr)
    rng = np.random.default_rng(100 + SINGULAR_KINDS.index(kind))
    for _ in range(20):
        args = _t2j_case(_singular_J(kind, rng), rng)
        x_np, sing_np, smin_np = t2j._solve_numpy(*args)
        x_np = x_np.copy()
        x = t2j.solve(args[0], args[1], args[2], args[3], args[7], *args[4:7], args[7]).copy()
        assert t2j.singular and sing_np
        assert t2j.s_min == pytest.approx(smin_np, rel=1e-12, abs=1e-15)
        J, rhs = t2j.J_used.copy(), t2j._rhs.copy()
        lam2 = max((1.0 - (t2j.s_min / eps_thr) ** 2) * eps_thr ** 2, 1e-18)
        x_ex = _exact_damped_solve(J, rhs, lam2)
        s_max = np.linalg.svd(J, compute_uv=False)[0]
        bound = (1e-11 * max(1.0, np.abs(x_ex).max())
                 + 2.0 * np.finfo(float).eps * s_max * np.linalg.norm(rhs) / lam2)
        assert np.abs(x - x_ex).max() <= bound, (np.abs(x - x_ex).max(), np.abs(x_np - x_ex).max(), bound)
        assert np.abs(x_np - x_ex).max() <= bound        # the bound is what LAPACK needs too


def test_compiled_solve_at_the_damping_threshold() -> None:
    """epsilon a hair above / below s_min (1e-9 relative): the flag as the numpy path's, x to the same
    tolerance. epsilon = the kernel's own s_min exactly: the undamped inverse (s_min >= epsilon);
    the next double up: damped, with lambda^2 ~ 1e-16 epsilon^2, and x the same to round-off (the
    damped inverse is continuous at the threshold)."""
    kin = Kinematics(Params.load().robot)
    ks = KinematicState()
    rng = np.random.default_rng(31)
    U, V = np.empty((6, 6)), np.empty((6, 6))
    s, W = np.empty(6), np.empty((compiled_qdd.SVD_WORK_ROWS, 6))
    for _ in range(30):
        q = rng.uniform(-1.2, 1.2, 8)
        dq = rng.uniform(-2, 2, 8)
        kin.evaluate(q, dq, ks)
        args = (ks.J_v, ks.dJ_v, ks.Q_e, ks.dQ_e, rng.uniform(-3, 3, 6), rng.uniform(-1, 1, 6),
                rng.uniform(-2, 2, 2), dq)
        J = np.ascontiguousarray(ks.J_v[:, ZETA_IDX])
        s_ref = np.linalg.svd(J, compute_uv=False)[5]
        for factor, singular in ((1.0 + 1e-9, True), (1.0 - 1e-9, False)):
            t2j = TaskToJoint(kin, damping_threshold=s_ref * factor)
            _compare_with_numpy(t2j, args)
            assert t2j.singular == singular
        compiled_qdd.svd6(J, U, s, V, W)
        xs = []
        for eps_thr, singular in ((s[5], False), (np.nextafter(s[5], np.inf), True)):
            t2j = TaskToJoint(kin, damping_threshold=eps_thr)
            xs.append(t2j.solve(args[0], args[1], args[2], args[3], dq, *args[4:7], dq).copy())
            assert t2j.singular == singular and t2j.s_min == s[5]
        np.testing.assert_allclose(xs[1], xs[0], rtol=0, atol=1e-13 * max(1.0, np.abs(xs[0]).max()))
