"""The non-central surface adjusted from an axial start on the conic catadioptric camera
(issue 12): the cone's tip, where no spline follows the ray field, must not spoil the rest.

Reference: the simulation's truth (``thesis-conic-catadioptric``, σ = 0.1 px). Before the tip
rule (:mod:`raycal.calibrate.surface.tip`) the mask was one control spacing and the corners
near the tip stayed in the adjustment: their start surface misses its own axial start by
several σ, and the adjustment bent the whole field (BENCHMARKS: 0.009° → 1.66° at 30 views).
The scene is a 400 px window about the tip so that the grid stays small.
"""
import numpy as np
import pytest

from raycal.calibrate.init import plane_frame
from raycal.calibrate.surface import adjust_from_axial, parse_config
from raycal.calibrate.surface.axial import THETA_DEGREE, Z_DEGREE, AxialRays
from raycal.calibrate.surface.grid import choose_grid
from raycal.geometry import so3
from raycal.models.surface import SurfaceModel
from raycal.sim import presets

#: the thesis's conic catadioptric figure (000 §5.3, Table 5.2.x: surface d_d = 28): 0.61°
THESIS_DEG = 0.61


def _window(views=20, seed=2, box=(262.0, 134.0, 762.0, 634.0)):
    """The corners within ``box`` (x0, y0, x1, y1; about the tip at (512, 384)) of a simulated
    conic data set, in board-plane frames with the true plane-frame poses."""
    sim = presets.simulate("thesis-conic-catadioptric", views=views, noise=0.1, seed=seed)
    obs = sim.observations
    vs, R0, t0 = [], [], []
    for i, v in enumerate(obs.views):
        q = np.asarray(v.pixels, float)
        k = (q[:, 0] >= box[0]) & (q[:, 1] >= box[1]) & (q[:, 0] <= box[2]) & (q[:, 1] <= box[3])
        if k.sum() < 20:
            continue
        o, Q, *_ = plane_frame(obs.targets[v.target].points)
        X = obs.object_points(v)
        R = so3.exp(sim.poses[i, :3])
        vs.append((((X - o) @ Q[:, :2])[k], q[k], None if v.cov_px is None else v.cov_px[k]))
        R0.append(R @ Q)
        t0.append(R @ o + sim.poses[i, 3:])
    return sim, vs, np.array(R0), np.array(t0)


def _align(views, R, t, Rt, tt):
    """Proper rigid motion of the estimated camera frame onto the true one (all corners)."""
    def pts(R_, t_):
        return np.concatenate([np.c_[v[0], np.zeros(len(v[0]))] @ R_[k].T + t_[k]
                               for k, v in enumerate(views)])
    A, B = pts(R, t), pts(Rt, tt)
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    Rg = (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T
    return Rg


def _angles(truth, model, Rg, q):
    d1 = model.backproject(q)[:, :3] @ Rg.T
    d2 = truth.backproject(q)[:, :3]
    d1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    a = np.degrees(np.arctan2(np.linalg.norm(np.cross(d1, d2), axis=1), np.sum(d1 * d2, 1)))
    return a[np.isfinite(a)]


def _axial_truth(truth, Rt, tt, q, c=(512.0, 384.0)):
    """The true camera written as an axial field (it is one: an aligned cone mirror) fitted to
    its rays at the pixels ``q``, and the poses moved by the fit's axial gauge ``z(0) = 0``."""
    c = np.asarray(c, float)
    L = truth.backproject(q)
    d = L[:, :3] / np.linalg.norm(L[:, :3], axis=1, keepdims=True)
    F = np.cross(d, L[:, 3:] / np.linalg.norm(L[:, :3], axis=1, keepdims=True))
    rn = float(np.max(np.hypot(*(q - c).T)))
    r = np.hypot(*(q - c).T) / rn
    th = np.arccos(np.clip(d[:, 2], -1, 1))
    s = -(F[:, 0] * d[:, 0] + F[:, 1] * d[:, 1]) / (d[:, 0] ** 2 + d[:, 1] ** 2)
    z = F[:, 2] + s * d[:, 2]                       # where the ray meets the axis
    a = np.polynomial.polynomial.polyfit(r, th, THETA_DEGREE)
    b = np.polynomial.polynomial.polyfit(r, z, Z_DEGREE)
    same = np.sum(d[:, 0] * (q[:, 0] - c[0]) + d[:, 1] * (q[:, 1] - c[1]))
    rays = AxialRays(c, a, b[1:], rn, 0.0 if same >= 0 else np.pi, truth.image_size)
    return rays, Rt, tt - b[0] * np.array([0.0, 0.0, 1.0])


def test_noncentral_surface_from_axial_start_keeps_its_accuracy():
    sim, views, Rt, tt = _window()
    size = sim.observations.image_size
    q = np.concatenate([v[1] for v in views])
    # the axial start: the truth itself as an axial field and the true poses (what a
    # converged fit_axial gives, to its noise); its RMS is the noise's, √2 · 0.1 px
    rays, Ra, ta = _axial_truth(sim.camera, Rt, tt, q)
    info = {"rms_px": np.sqrt(2) * 0.1}
    vi = np.repeat(np.arange(len(views)), [len(v[1]) for v in views])
    region, (nv, nu), _ = choose_grid(q, size, spacing=36.0, view=vi)
    x0, y0, x1, y1 = region
    dd = min((x1 - x0) / (2 * (nu - 1)), (y1 - y0) / (2 * (nv - 1)))
    surf0 = SurfaceModel.from_model(rays, region=region, spacing=dd, control=(nv, nu),
                                    mask_step=2.0)
    name, prob, out, sa, info = adjust_from_axial(rays, Ra, ta, info, views, surf0, size,
                                                  0, parse_config({}))
    tip = info["tip"]
    assert tip["jump_deg"] > 100 and tip["representation"]["met"]
    model = SurfaceModel(out.ctrl.reshape(-1), size, config=dict(sa.config), mask=sa.mask)
    outside = q[np.hypot(*(q - rays.c).T) >= tip["mask_radius_px"]]
    assert len(outside) > 0.7 * len(q)
    a_start = _angles(sim.camera, rays, _align(views, Ra, ta, Rt, tt), outside)
    a_surf = _angles(sim.camera, model, _align(views, out.R, out.t, Rt, tt), outside)
    print(f"axial start {a_start.mean():.4f} deg, surface {a_surf.mean():.4f} deg, "
          f"mask {tip['mask_radius_px']:.0f} px, {len(outside)}/{len(q)} corners, RMS "
          f"{info['unregularised_rms_px']:.4f} px unregularised, prior {info['prior_toward_start']}")
    # the truth as reference: the non-central surface keeps the axial start's accuracy (within
    # the extra freedom of 6 coordinates per control point on 14 boards) and stays far below
    # the thesis's 0.61°, which the one-spacing mask with the tip's corners kept did not
    assert a_surf.mean() < 0.1 * THESIS_DEG, (a_surf.mean(), a_start.mean())


def _pick(*residuals, by_design=True):
    """The candidates' choice; their NaN corners are left out by design (a tip mask) or, with
    ``by_design=False``, corners they cannot model."""
    from types import SimpleNamespace as NS

    from raycal.calibrate.surface import _pick_noncentral
    out = lambda r: NS(residuals=[r], sigma_known=True, sigma0=1.0,   # noqa: E731
                       left_out=[np.isnan(r[:, 0])] if by_design else None)
    prob = NS(Wpx=None)
    return _pick_noncentral([(f"c{i}", prob, out(r), None) for i, r in enumerate(residuals)], 1e-4)


def _field(n, sigmas):
    """Residuals of ``n`` corners whose whitened squares are ``sigmas²`` (NaN: left out)."""
    r = np.zeros((n, 2))
    r[:, 0] = sigmas
    return r


def test_a_masked_corner_costs_what_a_fitting_model_pays():
    """A candidate that leaves corners out by design (the tip mask: NaN residuals) is charged
    there the expected truncated cost of a model that fits, 2(1 − e^(−cap/2)) (χ²₂ truncated at
    the rejection cap, 18.4 for p = 1e-4). Constructed references: (1) the masked candidate fits
    every common corner at 0.5 σ, the other at 1 σ — counting each masked corner at the cap
    made the worse one win; (2) conic seed 10 (BENCHMARKS, issue 12): the masked candidate a
    little worse on the common corners (per corner 2.2 against 1.9), the other misfitting the
    masked ones at 4 σ — leaving them out of both costs kept the misfit (0.25 px RMS at σ =
    0.1 px); (3) the other fits the masked corners at the noise: it models more at no loss and
    keeps its lead on the common corners; (4) below."""
    n, masked = 400, 100
    mask = np.arange(n) < masked
    good = _field(n, np.where(mask, np.nan, 0.5))
    pick = _pick(_field(n, np.ones(n)), good)
    assert pick["chosen"] == 1
    assert pick["corners_compared"] == n and pick["corners_left_out"] == [0, masked]
    assert pick["left_out_cost"] == pytest.approx(2.0 * (1 - np.exp(-0.5 * 18.4207)), rel=1e-4)
    axial = _field(n, np.where(mask, np.nan, np.sqrt(2.2)))
    assert _pick(_field(n, np.where(mask, 4.0, np.sqrt(1.9))), axial)["chosen"] == 1
    assert _pick(_field(n, np.where(mask, np.sqrt(2.0), np.sqrt(1.9))), axial)["chosen"] == 0

    # (4) corners a candidate cannot model, not by design (unprojectable, a dropped view), cost
    # the cap like rejected ones: fitting the rest at 0.5 σ does not buy them off (charged what a
    # fitting model pays, as every NaN corner was before, this candidate won)
    pick = _pick(_field(n, np.ones(n)), good, by_design=False)
    assert pick["chosen"] == 0
    assert pick["corners_left_out"] == [0, 0] and pick["corners_unmodelled"] == [0, masked]
    assert pick["truncated_cost"][1] == pytest.approx((n - masked) * 0.25 + masked * pick["cap"])
