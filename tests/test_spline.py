"""B-spline machinery (000 §2.3, §4.2.2): basis against scipy, fitting, the C++ core, and the
uncertainty propagation against Monte Carlo (Table 4.2.2 setups)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from raycal.spline import (BSplineSurface, design_matrix, fit_curve, fit_surface, invert_curve,
                           invert_surface, surface_inversion_cov, curve_inversion_cov,
                           uniform_clamped_knots)


def cov_error(C_prop, C_mc):
    """Relative Frobenius difference, averaged over the matrices (the thesis's covError:
    'mean error of the entries of all covariance matrices')."""
    C_prop = np.asarray(C_prop).reshape((-1,) + C_prop.shape[-2:])
    C_mc = np.asarray(C_mc).reshape(C_prop.shape)
    return float(np.mean(np.linalg.norm(C_prop - C_mc, axis=(-1, -2))
                         / np.linalg.norm(C_mc, axis=(-1, -2))))


@pytest.mark.parametrize("n_ctrl", [4, 5, 9])
def test_basis_matches_scipy(n_ctrl):
    k = uniform_clamped_knots(n_ctrl)
    u = np.linspace(0, 1, 37)
    for der in range(4):
        A = design_matrix(u, k, 3, der)
        ref = np.stack([BSpline(k, np.eye(n_ctrl)[i], 3).derivative(der)(u) if der
                        else BSpline(k, np.eye(n_ctrl)[i], 3)(u) for i in range(n_ctrl)], 1)
        np.testing.assert_allclose(A, ref, atol=1e-11 * max(1, np.abs(ref).max()))
    np.testing.assert_allclose(design_matrix(u, k).sum(1), 1.0, atol=1e-15)


def test_knots_are_uniform_clamped():
    np.testing.assert_allclose(uniform_clamped_knots(6), [0, 0, 0, 0, 1 / 3, 2 / 3, 1, 1, 1, 1])


def test_surface_eval_and_derivatives_match_design_matrices(rng):
    c = rng.normal(size=(6, 8, 3))
    s = BSplineSurface(c)
    u, v = rng.uniform(size=20), rng.uniform(size=20)
    for du, dv in [(0, 0), (1, 0), (0, 1), (1, 1), (2, 0)]:
        Nu = design_matrix(u, s.knots_u, 3, du)
        Nv = design_matrix(v, s.knots_v, 3, dv)
        ref = np.einsum("nj,ni,jid->nd", Nv, Nu, c)
        np.testing.assert_allclose(s(u, v, du, dv), ref, atol=1e-10)


def test_cpp_surface_eval_matches_python(rng):
    from raycal.core import _spline
    for dim in (2, 6):
        c = rng.normal(size=(7, 5, dim))
        s = BSplineSurface(c)
        uv = np.vstack([rng.uniform(size=(200, 2)), [[0, 0], [1, 1], [1, 0], [0.5, 1]]])
        out = _spline.surface_eval(c, s.knots_u, s.knots_v, 3, uv, 1)
        np.testing.assert_allclose(out[:, 0], s(uv[:, 0], uv[:, 1]), atol=1e-13)
        np.testing.assert_allclose(out[:, 1], s(uv[:, 0], uv[:, 1], 1, 0), atol=1e-11)
        np.testing.assert_allclose(out[:, 2], s(uv[:, 0], uv[:, 1], 0, 1), atol=1e-11)


def test_fit_reproduces_cubic_polynomials_exactly():
    """Least squares with a cubic spline space reproduces any cubic exactly (C8)."""
    uq = np.linspace(0, 1, 11)
    U, V = np.meshgrid(uq, np.linspace(0, 1, 9))
    Q = np.stack([1 + U ** 3 - 2 * U * V, V ** 3 + U ** 2 * V], -1)
    s = fit_surface(Q, (5, 6))
    u, v = np.random.default_rng(3).uniform(size=(2, 50))
    np.testing.assert_allclose(s(u, v), np.stack([1 + u ** 3 - 2 * u * v, v ** 3 + u ** 2 * v], -1),
                               atol=1e-12)
    c = fit_curve(np.stack([uq ** 3, uq], -1), 4)
    np.testing.assert_allclose(c(u), np.stack([u ** 3, u], -1), atol=1e-12)


def test_too_few_data_points_is_input_error():
    from raycal.errors import InputError
    with pytest.raises(InputError):
        fit_curve(np.zeros((3, 2)), 5)


def test_uncertain_curve_against_monte_carlo():
    """Table 4.2.2, curve: 7 data points → 4 control points, 101 curve points, 10,000 runs."""
    rng = np.random.default_rng(7)
    uq = np.linspace(0, 1, 7)
    Q = np.stack([np.cos(3 * uq), np.sin(2 * uq), uq ** 2], -1)
    A = rng.normal(size=(7, 3, 3)) * 0.01
    cov = A @ np.swapaxes(A, 1, 2) + 1e-5 * np.eye(3)       # per-point full covariances
    c = fit_curve(Q, 4, cov=cov)
    runs = 10000
    noise = np.einsum("qkl,rql->rqk", np.linalg.cholesky(cov), rng.normal(size=(runs, 7, 3)))
    P_mc = np.einsum("aq,rqd->rad", c.A_I, Q[None] + noise)     # refit every run
    S_pp = c.control_cov()
    S_mc = np.cov(P_mc.reshape(runs, -1), rowvar=False, bias=True)
    blocks = lambda S: np.stack([S[3 * a:3 * a + 3, 3 * a:3 * a + 3] for a in range(4)])
    assert cov_error(blocks(S_pp), blocks(S_mc)) < 0.03
    u = np.linspace(0, 1, 101)
    N = design_matrix(u, c.knots)
    C_mc = np.einsum("na,rad->rnd", N, P_mc)
    Sc_mc = np.einsum("rnk,rnl->nkl", C_mc - C_mc.mean(0), C_mc - C_mc.mean(0)) / runs
    Sc = c.point_cov(u)
    assert cov_error(Sc, Sc_mc) < 0.03
    np.testing.assert_allclose(c.point_cov_active(u[::10]), Sc[::10], rtol=1e-9, atol=1e-15)


def test_uncertain_surface_against_monte_carlo():
    """Table 4.2.2, surface: 7×7 2-D data → 5×5 control points, 10,000 runs."""
    rng = np.random.default_rng(8)
    g = np.linspace(0, 1, 7)
    U, V = np.meshgrid(g, g)
    Q = np.stack([100 * U + 5 * np.sin(3 * V), 80 * V + 3 * U * V], -1)
    cov = np.broadcast_to(np.diag([0.04, 0.09]), (7, 7, 2, 2)).copy()
    cov[..., 0, 1] = cov[..., 1, 0] = 0.02
    s = fit_surface(Q, (5, 5), cov=cov)
    runs = 10000
    noise = np.einsum("kl,rqpl->rqpk", np.linalg.cholesky(cov[0, 0]), rng.normal(size=(runs, 7, 7, 2)))
    P_mc = np.einsum("ja,rabd,ib->rjid", s.A_Iv, Q[None] + noise, s.A_Iu)
    S_pp = s.control_cov()
    S_mc = np.cov(P_mc.reshape(runs, -1), rowvar=False, bias=True)
    blk = lambda S: np.stack([S[2 * a:2 * a + 2, 2 * a:2 * a + 2] for a in range(25)])
    assert cov_error(blk(S_pp), blk(S_mc)) < 0.03
    uu, vv = np.meshgrid(np.linspace(0, 1, 21), np.linspace(0, 1, 21))
    Nu = design_matrix(uu.ravel(), s.knots_u)
    Nv = design_matrix(vv.ravel(), s.knots_v)
    C_mc = np.einsum("nj,ni,rjid->rnd", Nv, Nu, P_mc)
    d = C_mc - C_mc.mean(0)
    Sc_mc = np.einsum("rnk,rnl->nkl", d, d) / runs
    Sc = s.point_cov(uu.ravel(), vv.ravel())
    assert cov_error(Sc, Sc_mc) < 0.03
    np.testing.assert_allclose(s.point_cov_active(uu.ravel()[::40], vv.ravel()[::40]), Sc[::40],
                               rtol=1e-9)


def test_curve_inversion_recovers_parameters_and_orthogonality(rng):
    uq = np.linspace(0, 1, 15)
    c = fit_curve(np.stack([np.cos(2 * uq), np.sin(2 * uq)], -1), 6)
    u0 = rng.uniform(0.05, 0.95, 40)
    u, dist = invert_curve(c, c(u0))
    np.testing.assert_allclose(u, u0, atol=1e-10)
    assert dist.max() < 1e-10
    P = c(u0) + 0.01 * rng.normal(size=(40, 2))
    u, _ = invert_curve(c, P)
    assert np.abs(np.sum((c(u) - P) * c(u, 1), -1)).max() < 1e-10


def test_surface_inversion_and_covariance_against_monte_carlo():
    """Inversion of a 2-D corner spline (G1) and its covariance (C11, corrected (A.1.10)) vs MC
    with noisy corners."""
    rng = np.random.default_rng(9)
    g = np.linspace(0, 1, 8)
    U, V = np.meshgrid(g, g)
    Q = np.stack([300 + 400 * U + 30 * U * V, 200 + 350 * V - 20 * U ** 2], -1)
    sig = 0.5
    s = fit_surface(Q, (5, 5), cov=sig ** 2)
    uv0 = np.array([[0.3, 0.4], [0.71, 0.22], [0.5, 0.9]])
    P = s(uv0[:, 0], uv0[:, 1])
    uv, dist = invert_surface(s, P)
    np.testing.assert_allclose(uv, uv0, atol=1e-10)
    C = surface_inversion_cov(s, uv, P, ctrl_cov=s.control_cov())
    runs = 10000
    Qn = Q[None] + sig * rng.normal(size=(runs,) + Q.shape)
    ctrl = np.einsum("ja,rabd,ib->rjid", s.A_Iv, Qn, s.A_Iu)       # every run's refit
    sols = _batched_invert(s, ctrl, P, uv)
    d = sols - sols.mean(0)
    C_mc = np.einsum("rnk,rnl->nkl", d, d) / runs
    assert cov_error(C, C_mc) < 0.03
    # query-point covariance only: a pure 2x2 Jacobian propagation
    Cp = surface_inversion_cov(s, uv, P, point_cov=np.eye(2))
    J = np.stack([s(uv[:, 0], uv[:, 1], 1, 0), s(uv[:, 0], uv[:, 1], 0, 1)], -1)
    Ji = np.linalg.inv(J)
    np.testing.assert_allclose(Cp, Ji @ np.swapaxes(Ji, 1, 2), rtol=1e-9)


def test_curve_inversion_cov_against_monte_carlo():
    rng = np.random.default_rng(10)
    uq = np.linspace(0, 1, 9)
    Qd = np.stack([uq * 5, np.sin(3 * uq)], -1)
    c = fit_curve(Qd, 5, cov=1e-4)
    u0 = np.array([0.25, 0.6])
    P = c(u0) + np.array([[0.0, 0.05], [0.0, -0.03]])
    u, _ = invert_curve(c, P)
    var = curve_inversion_cov(c, u, P, ctrl_cov=c.control_cov())
    runs = 10000
    Qn = Qd[None] + 0.01 * rng.normal(size=(runs,) + Qd.shape)
    ctrl = np.einsum("aq,rqd->rad", c.A_I, Qn)
    us = np.repeat(u[None], runs, 0)
    for _ in range(12):                          # batched Newton (2.3.9) for every run
        from raycal.spline import ders_basis
        span, B = ders_basis(us, c.knots, 3, 2)
        idx = span[..., None] - 3 + np.arange(4)
        Pc = np.take_along_axis(ctrl[:, None, :, :], idx[..., None], axis=2)   # (r, n, 4, D)
        C0, C1, C2 = (np.einsum("rnk,rnkd->rnd", B[..., k, :], Pc) for k in range(3))
        r_ = C0 - P[None]
        us = us - np.sum(r_ * C1, -1) / (np.sum(C1 * C1, -1) + np.sum(r_ * C2, -1))
    np.testing.assert_allclose(var, us.var(0), rtol=0.04)


def _batched_invert(s, ctrl, P, uv0, iters=12):
    """Newton inversion (2.3.15) of many noisy surfaces at once (Monte Carlo reference)."""
    runs = len(ctrl)
    uv = np.repeat(uv0[None], runs, 0)
    nu = s.shape[1]
    flat = ctrl.reshape(runs, -1, ctrl.shape[-1])
    for _ in range(iters):
        out = {}
        for du, dv in [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]:
            idx, w = s.weights(uv[..., 0], uv[..., 1], du, dv)               # (r, n, 16)
            Pc = np.take_along_axis(flat[:, None, :, :], idx[..., None], axis=2)
            out[(du, dv)] = np.einsum("rnk,rnkd->rnd", w, Pc)
        r = out[(0, 0)] - P[None]
        Su, Sv = out[(1, 0)], out[(0, 1)]
        f = np.sum(r * Su, -1)
        g = np.sum(r * Sv, -1)
        a = np.sum(Su * Su, -1) + np.sum(r * out[(2, 0)], -1)
        b = np.sum(Su * Sv, -1) + np.sum(r * out[(1, 1)], -1)
        d = np.sum(Sv * Sv, -1) + np.sum(r * out[(0, 2)], -1)
        det = a * d - b * b
        uv = uv - np.stack([(d * f - b * g) / det, (a * g - b * f) / det], -1)
    return uv
