"""Per-view board flex (issue 11): the board's out-of-plane shape in each view as unknowns of the
calibration (``calibrate(..., flex=...)``, raycal.calibrate.flex, raycal.targets.flex).

References: simulations whose truth is known — boards bent by a random quadratic shape of their
own in every view (a hand-held board: sags of a few tenths of a millimetre), projected by a
distorted pinhole camera, pixel noise 0.1 px with its covariance given. The model that generated
the data must pass the model-error test at α = 5 % at the binomial rate with the flex estimated,
and fail without it; a model that cannot represent the lens must still fail with it; a rigid
board must leave the flex off (the F test at 1e-3)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import numeric_jacobian
from raycal.analysis.model_error import model_error
from raycal.calibrate import calibrate
from raycal.calibrate.flex import flex_layout
from raycal.calibrate.warp import TargetPointProblem, WarpProblem
from raycal.errors import InputError
from raycal.geometry import so3
from raycal.models import registry
from raycal.observations import Observations, View, chessboard_target
from raycal.targets import flex as tflex

#: the simulated camera: 640×480, k1 −0.3 (≈ 25 px at the image corners), k2 0.1
TRUE = [800.0, 805.0, 330.0, 236.0, -0.30, 0.10, 1e-3, -5e-4, 0.0]
SIGMA_PX = 0.1
#: the flex coefficients' σ (m): a 0.24 × 0.15 m board bent by 0.3 mm at its edges
FLEX_SIGMA = 0.3e-3


def _simulate(seed, views=10, flex_sigma=FLEX_SIGMA, params=TRUE):
    rng = np.random.default_rng(seed)
    cam = registry.get("pinhole")(np.array(params, float), (640, 480))
    t = chessboard_target(9, 6, 0.03)
    centre = t.points.mean(axis=0)
    out = []
    while len(out) < views:
        r = rng.uniform(-0.5, 0.5, 3) * [1.0, 1.0, 0.6]
        R = so3.exp(r)
        tv = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.35, 0.55)])
        tv = tv - R @ centre
        P = t.points + tflex.basis(t.points, 2) @ rng.normal(0.0, flex_sigma, 3)
        q = cam.project(P @ R.T + tv)
        if not (np.all(np.isfinite(q)) and np.all((q > 5) & (q < [635, 475]))):
            continue
        q = q + rng.normal(0.0, SIGMA_PX, q.shape)
        cov = np.broadcast_to(SIGMA_PX ** 2 * np.eye(2), (len(q), 2, 2)).copy()
        out.append(View(f"v{len(out)}.png", t.name, t.ids, q, cov))
    return Observations((640, 480), {t.name: t}, out), cam


def _fit(obs, flex, model="pinhole", **kw):
    return calibrate(obs, model, force=True, warp="none", target_sigma=0.0, flex=flex, **kw)


def test_flex_basis_is_out_of_plane_and_beyond_the_pose():
    t = chessboard_target(9, 7, 0.05)
    B = tflex.basis(t.points, 3)
    assert B.shape == (63, 3, 7) and np.allclose(B[:, :2], 0.0)      # along the normal only
    # no constant or linear part (the pose's): orthogonal-complement residual of [1, x, y] is the
    # whole basis column, i.e. no column is in the span of the pose's first-order terms
    x, y = (t.points[:, 0] - 0.2) / 0.2, (t.points[:, 1] - 0.15) / 0.15
    A = np.stack([np.ones_like(x), x, y], 1)
    for j in range(7):
        c = B[:, 2, j]
        res = c - A @ np.linalg.lstsq(A, c, rcond=None)[0]
        assert np.linalg.norm(res) > 0.3 * np.linalg.norm(c)
    assert tflex.basis(np.random.default_rng(0).normal(size=(20, 3)), 2) is None
    with pytest.raises(ValueError):
        tflex.basis(t.points, 4)


def test_flex_jacobians_match_finite_differences():
    obs, cam = _simulate(3, views=3)
    data = [(obs.object_points(v), np.asarray(v.pixels), None) for v in obs.views]
    offsets, per_view = flex_layout(obs, np.ones(3, bool), 3)
    n = 7 * len(offsets)
    prob = WarpProblem(cam, data, per_view, n)
    rng = np.random.default_rng(1)
    poses = np.array([[0.1, -0.2, 0.05, -0.1, -0.08, 0.45], [-0.3, 0.1, 0.2, -0.05, -0.1, 0.5],
                      [0.2, 0.25, -0.1, -0.12, -0.05, 0.4]])
    g = np.concatenate([cam.params, rng.normal(0, 1e-3, n)])
    r, Jg, Jl, _ = prob.evaluate_stacked(g, poses, True)
    Ng = numeric_jacobian(lambda x: prob.evaluate_stacked(x, poses, False)[0].ravel(), g)
    assert np.allclose(Jg.reshape(-1, len(g))[:, 9:], Ng[:, 9:], rtol=1e-5, atol=1e-4)
    # the target-point adjustment carries the same columns (its own evaluation, NumPy)
    masks = [np.ones(len(v.ids), bool) for v in obs.views]
    covs = {t: (np.broadcast_to(1e-8 * np.eye(3), (54, 3, 3)).copy(), None) for t in obs.targets}
    tp = TargetPointProblem(cam, data, obs, [0, 1, 2], masks, per_view, n, covs, sigma_px=0.1)
    gt = np.zeros(tp.n_global)
    gt[:9 + n] = g
    for v in range(3):
        gt[tp.pose_col[v]:tp.pose_col[v] + 6] = poses[v]
    L = rng.normal(0, 1e-4, (tp.n_blocks, 3))
    _, Jt, _, _ = tp.evaluate_stacked(gt, L, True)
    Nt = numeric_jacobian(lambda x: tp.evaluate_stacked(x, L, False)[0].ravel(), gt)
    sl = slice(9, 9 + n)
    assert np.allclose(Jt.reshape(-1, len(gt))[:, sl], Nt[:, sl], rtol=1e-5, atol=1e-4)


def test_true_model_fits_with_the_flex_and_not_without():
    """The model that generated the data, 20 seeds: with the flex estimated it passes the
    model-error test at α = 5 % in at least 17 (a correct test rejects Bin(20, 0.05): ≤ 3 in
    98.4 % of runs), its σ̂0 is that of the simulated noise (mean within 0.9–1.1: σ̂0² has
    sd √(2/f) ≈ 0.04 for f ≈ 900); without it the same data read "systematic" in at least 5
    of the first 6 seeds (the flex moves corners by ≈ 0.1–0.3 px, 1–3 σ)."""
    rej_on, rej_off, s0 = 0, 0, []
    for seed in range(20):
        obs, _ = _simulate(seed)
        on = _fit(obs, "quadratic")
        me = model_error(on)
        rej_on += me["verdict"] == "systematic"
        s0.append(on.sigma0)
        assert on.model.metadata["flex"]["estimated"]
        if seed < 6:
            rej_off += model_error(_fit(obs, "none"))["verdict"] == "systematic"
    assert rej_on <= 3
    assert 0.9 <= float(np.mean(s0)) <= 1.1
    assert rej_off >= 5


def test_auto_switches_the_flex_on_only_where_the_board_flexes():
    """``flex="auto"``: on for the flexed boards (the F test's p far below 1e-3: the flex
    moves corners by 1–3 σ), off for rigid ones in ≥ 9 of 10 seeds (a false switch at 1e-3 is
    ≈ 1 in 1000; ≥ 9 of 10 leaves room only for a test that is badly off)."""
    obs, _ = _simulate(0)
    res = _fit(obs, "auto")
    fl = res.model.metadata["flex"]
    assert fl["estimated"] and fl["degree"] in (2, 3) and fl["tests"][0]["p_value"] < 1e-6
    assert len(fl["views"]) == 10 and all(v["rms_mm"] > 0 for v in fl["views"].values())
    assert model_error(res)["verdict"] == "fits"
    off = 0
    for seed in range(10):
        obs, _ = _simulate(100 + seed, flex_sigma=0.0)
        fl = _fit(obs, "auto").model.metadata["flex"]
        off += not fl["estimated"]
    assert off >= 9


@pytest.mark.parametrize("fixed,p_max", [(("k2", "k3"), 0.05),
                                         (("k1", "k2", "k3", "p1", "p2"), 1e-20)])
def test_a_wrong_model_is_still_flagged_with_the_flex(fixed, p_max):
    """The flexed boards of the camera with k2 = 0.1, k3 = 0.05: pinhole without k2, k3 (a lens
    error of ≈ 0.05 px RMS per point, p ≈ 1e-9 without the flex) and pinhole without any
    distortion (k1 = −0.3: ≈ 1 px RMS). The flex (auto) takes part of the lens error — it is a
    smooth field over each board too (measured: p 1e-9 → 2e-3 … 6e-3 on two seeds, and
    1e-258 → 1e-131) — but the model-error test still reads "systematic" at α = 5 %."""
    params = list(TRUE)
    params[8] = 0.05
    obs, _ = _simulate(5, views=12, params=params)
    res = calibrate(obs, "pinhole", force=True, warp="none", target_sigma=0.0, flex="auto",
                    fixed=fixed)
    assert res.model.metadata["flex"]["estimated"]
    me = model_error(res)
    assert me["verdict"] == "systematic" and me["p_value"] < p_max


def test_flex_refuses_bad_modes_and_the_free_function():
    obs, _ = _simulate(1, views=4)
    with pytest.raises(InputError, match="flex"):
        _fit(obs, "sinusoidal")
    with pytest.raises(InputError, match="flex"):
        calibrate(obs, "pinhole+ff", flex="auto")


def test_cli_flex_json_and_refusal(tmp_path):
    """``raycal calibrate --flex auto --json`` reports the flex (on the flexed simulation: the
    degree kept and every view's coefficients); ``--flex`` with ``+ff`` is one line, exit 2,
    nothing written."""
    import json
    import subprocess
    import sys
    from conftest import cli_env
    from raycal.observations import save
    obs, _ = _simulate(0)
    save(obs, tmp_path / "obs.json")

    def run(*args):
        return subprocess.run([sys.executable, "-m", "raycal", "calibrate", tmp_path / "obs.json",
                               "--model", *args], capture_output=True, text=True, env=cli_env(),
                              cwd=tmp_path, timeout=300)
    r = run("pinhole", "--flex", "auto", "--warp", "none", "--target-sigma", "0",
            "-o", tmp_path / "m.json", "--json")
    assert r.returncode == 0, r.stderr
    fl = json.loads(r.stdout)["flex"]
    assert fl["estimated"] and fl["degree"] in (2, 3) and len(fl["views"]) == 10
    r = run("pinhole+ff", "--flex", "auto", "-o", tmp_path / "ff.json")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "flex" in r.stderr
    assert not (tmp_path / "ff.json").exists()
