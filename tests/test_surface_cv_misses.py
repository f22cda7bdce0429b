"""The surface cross-validation of the start choice (issue 12): a held-out point the surface
cannot project is reported, not scored as a miss by the image diagonal. Before, four border
points out of 8 086 (thesis-fisheye190 seed 16) scored every surface ≈ 28 px at σ = 0.1 px and
the choice was made on that meaningless score."""
from __future__ import annotations

import copy

import numpy as np

from raycal.calibrate.init import plane_frame
from raycal.calibrate.surface.start import rank_surface_cvs, surface_predictive_rms
from raycal.geometry import so3
from raycal.models.surface import SurfaceModel
from raycal.sim import presets

SIGMA = 0.1


def _views(sim):
    tg = next(iter(sim.observations.targets.values()))
    o, Q, _ = plane_frame(tg.points)
    views, R, t = [], [], []
    for v, p in zip(sim.observations.views, sim.poses):
        X = sim.observations.object_points(v)
        Rv = so3.exp(p[:3])
        views.append(((X - o) @ Q[:, :2], np.asarray(v.pixels, float), None))
        R.append(Rv @ Q)
        t.append(Rv @ o + p[3:])
    return views, np.array(R), np.array(t)


def test_unprojectable_held_out_points_are_reported_not_scored():
    sim = presets.simulate("thesis-pinhole", views=6, noise=SIGMA, seed=3)
    views, R, t = _views(sim)
    q = np.concatenate([v[1] for v in views])
    # the grid's region stops short of the leftmost corners: they cannot be projected
    x_cut = float(np.sort(q[:, 0])[3]) + 1e-3
    region = (x_cut, 0.0, 1023.0, 767.0)

    def convert(m):
        return SurfaceModel.from_model(m, region=region, spacing=60.0, control=(6, 6),
                                       mask_step=0.0)
    outside = int((q[:, 0] < x_cut + 1.0).sum())
    assert outside >= 3
    w = np.full(convert(sim.camera).params.size, 1e8)
    cvs = [surface_predictive_rms(convert, views, R, t, w, [sim.camera] * 5, central=True,
                                  min_support=1, prior_sigma=1.0) for _ in range(2)]
    cv = cvs[0]
    assert "folds" in cv, cv.get("error")
    assert cv["misses"] >= 1 and cv["missed_views"]
    # the surface is held at the truth's (a strong prior toward the start, here the truth), so
    # a held-out view is predicted to the simulation's noise: σ = 0.1 px per coordinate, RMS
    # per point √2 σ (less the 6 pose dof fitted per view); a miss counted by the image
    # diagonal (1280 px) gave 1280·√(misses/226) ≥ 85 px here
    assert cv["score_px"] < 1.5 * np.sqrt(2) * SIGMA
    rk = rank_surface_cvs(cvs)
    assert rk["excluded"] >= cv["misses"] and rk["points"] > 0
    assert np.allclose(rk["scores_px"], cv["score_px"], rtol=0.05)
    # identical surfaces: the data cannot rank them, and the ranking says so
    assert not rk["ranked"] and "cannot rank" in rk["note"]
    # a point only one surface misses is evidence against it (a miss by the image diagonal)
    worse = copy.deepcopy(cv)
    sq = worse["folds"][0]["point_sq"][0]
    sq[np.flatnonzero(np.isfinite(sq))[0]] = np.nan
    rk2 = rank_surface_cvs([worse, cv])
    assert rk2["pick"] == 1 and rk2["scores_px"][0] > 10 * rk2["scores_px"][1]


def test_no_scorable_surface_says_it_cannot_rank():
    rk = rank_surface_cvs([{"error": "refit failed"}, {"error": "refit failed"}])
    assert not rk["ranked"] and "cannot rank" in rk["note"]
