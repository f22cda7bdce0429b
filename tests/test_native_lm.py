"""The compiled Levenberg–Marquardt run (``raycal.core._lm``, cpp/include/raycal/lm_reprojection.hpp,
src/raycal/solver/lm_native.py) against the Python loop of ``levenberg_marquardt`` (the reference):
the same iterate bit for bit — parameters, poses, cost, iteration count, convergence — on real
corners (the OCamCalib subset of tests/data/real), Huber and plain least squares, with masked
points, an inactive view, the board-warp problem, and a NaN-producing start (points behind the
camera) where the compiled kernel must refuse steps exactly as the Python loop does."""
import numpy as np
import pytest

from raycal import observations
from raycal.calibrate import _view_data
from raycal.calibrate.problem import ReprojectionProblem
from raycal.calibrate.warp import WarpProblem, warp_layout
from raycal.models import registry
from raycal.solver import lm, lm_native

pytestmark = pytest.mark.skipif(lm_native._lm is None, reason="raycal.core._lm not built")


def _start(real_data, cam, model, rng):
    obs = observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")
    data = _view_data(obs)
    m = registry.get(model).example_model()
    # a start near a plausible camera: focal from the image size, poses in front of it
    w, h = obs.image_size
    m.params[:4] = [w / 3, w / 3, w / 2, h / 2]
    L = np.zeros((len(data), 6))
    L[:, :3] = rng.normal(0, 0.05, (len(data), 3))
    L[:, 5] = 0.5
    return obs, data, m.unrestricted() if model != "kannala-brandt" else m, L


def _both(prob, g0, L0, **kw):
    out = []
    keep = lm_native._lm
    for nat in (True, False):
        lm_native._lm = keep if nat else None
        try:
            g, L, st, it, conv = lm.levenberg_marquardt(prob, g0, L0, **kw)
        finally:
            lm_native._lm = keep
        out.append((g, L, st.cost, st.n, it, conv, st))
    return out


def _same(a, b):
    assert a[4] == b[4] and a[5] == b[5]          # iterations, converged
    assert a[2] == b[2] and a[3] == b[3]          # cost, used points: the same bits
    assert np.array_equal(a[0], b[0])
    assert np.array_equal(a[1], b[1], equal_nan=True)
    sa, sb = a[6], b[6]                           # the final state the solver goes on from
    for k in ("A", "bg", "Bb", "Db", "lb", "pb"):
        assert np.array_equal(getattr(sa, k), getattr(sb, k)), k
        assert np.shape(getattr(sa, k)) == np.shape(getattr(sb, k)), k
    for k in ("r", "Jg", "Jl", "wn", "rw", "sizes"):
        assert np.array_equal(getattr(sa.raw, k), getattr(sb.raw, k), equal_nan=True), k
        assert np.shape(getattr(sa.raw, k)) == np.shape(getattr(sb.raw, k)), k
    assert sa.raw.blocks == sb.raw.blocks
    for ra, rb, wa, wb in zip(sa.r, sb.r, sa.wn, sb.wn):
        assert (ra is None) == (rb is None)
        if ra is not None:
            assert np.array_equal(ra, rb, equal_nan=True) and np.array_equal(wa, wb, equal_nan=True)


@pytest.mark.parametrize("cam,model", [("Ladybug", "pinhole"), ("Ladybug", "rational"),
                                       ("Fisheye2", "kannala-brandt")])
@pytest.mark.parametrize("loss", ["huber", "linear"])
def test_compiled_run_is_the_python_loop(real_data, rng, cam, model, loss):
    obs, data, m, L0 = _start(real_data, cam, model, rng)
    prob = ReprojectionProblem(m, data)
    assert prob.native_spec(list(range(len(data)))) is not None    # the compiled path runs
    active = np.ones(len(data), bool)
    active[1] = False
    masks = [np.ones(len(d[0]), bool) for d in data]
    masks[0][:5] = False
    a, b = _both(prob, m.params, L0, active=active, masks=masks, loss=loss, sigma=0.5,
                 max_iter=60, bounds=m.bounds())
    _same(a, b)
    assert a[4] > 3                                  # a real descent, not a no-op


def test_compiled_run_with_board_warp(real_data, rng):
    obs, data, m, L0 = _start(real_data, "Ladybug", "pinhole", rng)
    offs, pv = warp_layout(obs, np.ones(len(data), bool))
    prob = WarpProblem(m, data, pv, 2 * len(offs))
    assert prob.native_spec(list(range(len(data)))) is not None
    g0 = np.concatenate([m.params, np.full(2 * len(offs), 1e-3)])
    masks = [np.ones(len(d[0]), bool) for d in data]
    a, b = _both(prob, g0, L0, active=np.ones(len(data), bool), masks=masks, loss="huber",
                 sigma=0.5, max_iter=60)
    _same(a, b)


def test_compiled_run_refuses_steps_like_python(real_data, rng):
    # one view starts behind the camera: its points have no residual (NaN), steps that would
    # change the used set are refused by both loops
    obs, data, m, L0 = _start(real_data, "Fisheye2", "kannala-brandt", rng)
    L0[2, 5] = -0.05                   # the board through the camera's plane
    prob = ReprojectionProblem(m, data)
    masks = [np.ones(len(d[0]), bool) for d in data]
    a, b = _both(prob, m.params, L0, active=np.ones(len(data), bool), masks=masks, loss="huber",
                 sigma=0.5, max_iter=40)
    _same(a, b)
    assert 0 < a[3] < sum(len(d[0]) for d in data)      # some points had no residual


def test_covariances_keep_the_python_loop(real_data, rng):
    obs, data, m, L0 = _start(real_data, "Ladybug", "pinhole", rng)
    data = [(X, q, np.broadcast_to(np.eye(2) * 0.04, (len(q), 2, 2))) for X, q, _ in data]
    assert ReprojectionProblem(m, data).native_spec([0, 1]) is None


@pytest.mark.parametrize("cam,model", [("Ladybug", "rational"), ("Fisheye2", "kannala-brandt")])
def test_compiled_ray_fit_is_the_python_loop(real_data, cam, model):
    # the model fit to the initial rays (init.fit_model_to_rays: one block, no poses)
    from raycal.calibrate.init import fit_model_to_rays, generic_init
    obs = observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")
    views = [(obs.object_points(v), np.asarray(v.pixels, float)) for v in obs.views]
    poly, _ = generic_init(views, obs.image_size)
    q = np.concatenate([p for _, p in views])
    out = []
    keep = lm_native._lm
    for nat in (True, False):
        lm_native._lm = keep if nat else None
        try:
            m, rms = fit_model_to_rays(registry.get(model), obs.image_size, q, poly.rays(q),
                                       centre=poly.c, focal=poly.focal_px)
        finally:
            lm_native._lm = keep
        out.append((m.params, rms))
    assert np.array_equal(out[0][0], out[1][0]) and out[0][1] == out[1][1]


@pytest.mark.parametrize("cam,model", [("Ladybug", "rational"), ("Fisheye2", "kannala-brandt")])
def test_compiled_pose_fit_is_the_python_loop(real_data, rng, cam, model):
    # one view's pose with the intrinsics fixed (resection: the pose is the global vector)
    from raycal.calibrate.problem import FixedModelPoseProblem
    obs, data, m, L0 = _start(real_data, cam, model, rng)
    X, q, _ = data[3]
    prob = FixedModelPoseProblem(m, X, q)
    assert prob.native_spec([0]) is not None
    g0 = np.array([0.1, -0.2, 3.2, 0.01, -0.02, 0.4])      # a rotation beyond π: wrapped
    a, b = _both(prob, g0, np.zeros((1, 0)), masks=[np.ones(len(X), bool)], loss="linear",
                 max_iter=50)
    _same(a, b)
    assert a[4] > 3


def test_compiled_evaluation_is_the_python_one(real_data, rng):
    # the solver's start evaluation (lm._Raw) from the compiled run of no iteration
    obs, data, m, L0 = _start(real_data, "Ladybug", "rational", rng)
    prob = ReprojectionProblem(m, data)
    blocks = [0, 2, 3, 5]
    a = lm_native.raw_at(prob, m.params, L0, blocks, lm._Raw)
    b = lm._Raw(prob, m.params, L0, blocks, True)
    assert a is not None and a.blocks == b.blocks and a.W is None and b.W is None
    for k in ("r", "Jg", "Jl", "wn", "rw", "sizes"):
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k
        assert np.shape(getattr(a, k)) == np.shape(getattr(b, k)), k


def test_compiled_run_takes_the_fallback_steps_in_compiled_code(real_data, monkeypatch):
    # the rational model's flat numerator/denominator valley: damped systems the compiled
    # Cholesky cannot factorise (from this start: 36 of 145 Huber iterations); the run takes
    # lm.py's NumPy fallback step there and goes on in compiled code (no Python evaluation),
    # reaching the Python loop's iterate bit for bit
    obs, data, m, L0 = _start(real_data, "Ladybug", "rational", np.random.default_rng(0))
    prob = ReprojectionProblem(m, data)
    calls = {"step": 0, "evaluate": 0}
    step, evaluate = lm._step_fallback, lm._evaluate

    def counted_step(*a, **k):
        calls["step"] += 1
        return step(*a, **k)

    def counted_evaluate(*a, **k):
        calls["evaluate"] += 1
        return evaluate(*a, **k)
    monkeypatch.setattr(lm, "_step_fallback", counted_step)
    monkeypatch.setattr(lm, "_evaluate", counted_evaluate)
    masks = [np.ones(len(d[0]), bool) for d in data]
    keep = lm_native._lm
    g, L, st, it, conv = lm.levenberg_marquardt(
        prob, m.params, L0, active=np.ones(len(data), bool), masks=masks, loss="huber",
        sigma=0.5, max_iter=300, bounds=m.bounds())
    assert calls["step"] > 0 and calls["evaluate"] == 0     # fallback steps, all compiled
    lm_native._lm = None
    try:
        ref = lm.levenberg_marquardt(prob, m.params, L0, active=np.ones(len(data), bool),
                                     masks=masks, loss="huber", sigma=0.5, max_iter=300,
                                     bounds=m.bounds())
    finally:
        lm_native._lm = keep
    _same((g, L, st.cost, st.n, it, conv, st), (ref[0], ref[1], ref[2].cost, ref[2].n, ref[3],
                                                ref[4], ref[2]))
