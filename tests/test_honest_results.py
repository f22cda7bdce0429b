"""Wrong results are never reported as success (issue 11): degenerate target geometry is refused
before solving, clearly broken fits are refused (unless forced, and then recorded), unprojectable
points are counted, undeterminable parameters are named with σ = inf, ``--folds 0`` and empty data
are refused, and ``--model auto`` prefers the simpler model unless the gain is significant."""
from __future__ import annotations

import io
import json
from contextlib import redirect_stdout

import numpy as np
import pytest

from raycal import observations
from raycal.analysis import cross_validate, evaluate
from raycal.calibrate import calibrate
from raycal.cli.main import main
from raycal.errors import DegenerateError, InputError
from raycal.observations import Observations, Target
from raycal.solver import ResidualProblem, solve


def _cli(args):
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = main(args)
    return code, buf.getvalue()


def _ocam(real_data, cam):
    return observations.load(real_data / "ocamcalib" / cam / "urban_subpixel.obs.json")


# ---------------------------------------------------------------- degenerate target geometry

def test_collinear_target_refused_before_solving_naming_the_image(real_data):
    """Real corners whose target is squashed onto one line: no pose (nor camera) is determined;
    before the fix this calibrated to a large RMS with exit 0."""
    obs = _ocam(real_data, "KaidanOmni")
    (name, t), = obs.targets.items()
    pts = np.zeros_like(t.points)
    pts[:, 0] = t.points[:, 0] + np.pi * t.points[:, 1]   # distinct points, all on the x axis
    obs = Observations(obs.image_size, {name: Target(name, t.kind, t.ids, pts, t.extra)}, obs.views)
    with pytest.raises(DegenerateError, match="one line") as e:
        calibrate(obs, "kannala-brandt")
    assert obs.views[0].image in str(e.value)


def test_coincident_target_points_refused(real_data):
    obs = _ocam(real_data, "KaidanOmni")
    (name, t), = obs.targets.items()
    pts = t.points.copy()
    pts[1] = pts[0]
    obs = Observations(obs.image_size, {name: Target(name, t.kind, t.ids, pts, t.extra)}, obs.views)
    with pytest.raises(DegenerateError, match="coincide"):
        calibrate(obs, "kannala-brandt")


# ---------------------------------------------------------------- broken fits

def _broken_start(obs):
    """Kannala–Brandt with the focal length fixed at 3× a working fit's: no pose can explain
    the corners (a genuinely broken fit, whatever the start procedure)."""
    good = calibrate(obs, "kannala-brandt")
    p = good.model.params.copy()
    names = good.model.names()
    for f in ("fx", "fy"):
        p[names.index(f)] *= 3.0
    return good, good.model.with_params(p)


def test_broken_fit_refused_and_forced_fit_recorded(real_data, tmp_path, capsys):
    obs = _ocam(real_data, "KaidanOmni")
    good, start = _broken_start(obs)
    # the working fit passes the checks (KaidanOmni published OCamCalib RMS: 0.3129 px)
    assert good.fit_failure is None and good.rms_px < 0.35
    with pytest.raises(DegenerateError, match="does not fit"):
        calibrate(obs, start, fixed=("fx", "fy"))
    res = calibrate(obs, start, fixed=("fx", "fy"), force=True)
    assert res.fit_failure and res.model.metadata["fit_failure"] == res.fit_failure
    assert res.to_json()["fit_failure"] == res.fit_failure


def test_cli_broken_fit_exit_2_no_file_and_force_writes(real_data, tmp_path, capsys):
    """`calibrate --model extended-omni` with plain least squares on raycal's own detection of
    the OpenCV left images ended at 88 px RMS and exit 0 before the fix; a fit that bad must not
    be written. If a better start makes it fit, the run must then succeed honestly."""
    from raycal.detect import detect_images
    from raycal.targets import chessboard
    obs = detect_images(sorted((real_data / "opencv_samples").glob("left0*.jpg")),
                        chessboard(9, 6, 0.025))
    p = tmp_path / "left.obs.json"
    observations.save(obs, p)
    out = tmp_path / "m.json"
    code, txt = _cli(["calibrate", str(p), "--model", "extended-omni", "--loss", "linear",
                      "--no-reject", "-o", str(out), "--json"])
    err = capsys.readouterr().err
    if code == 0:                                   # fits: then the numbers must say so
        d = json.loads(txt)
        assert d["rms_px"] < 1.0 and d["fit_failure"] is None
    else:
        assert code == 2 and txt == "" and not out.exists()
        assert len(err.strip().splitlines()) == 1 and "does not fit" in err
        code, txt = _cli(["calibrate", str(p), "--model", "extended-omni", "--loss", "linear",
                          "--no-reject", "-o", str(out), "--json", "--force"])
        assert code == 0 and out.exists()
        d = json.loads(txt)
        assert d["fit_failure"] and {"model", "rms_px", "views", "points", "outliers",
                                     "converged"} <= set(d)
        assert json.loads(out.read_text())["metadata"]["fit_failure"] == d["fit_failure"]
    # pinhole fits these corners (OpenCV's published RMS of the 13 left views: 0.3926 px)
    code, txt = _cli(["calibrate", str(p), "--model", "pinhole", "-o", str(out), "--json"])
    d = json.loads(txt)
    assert code == 0 and d["fit_failure"] is None and d["rms_px"] < 0.3926


def test_too_many_points_lost_refused(real_data):
    """A quarter of the real corners moved by 40 px (a gross detection failure): the robust fit
    rejects them and, before the fix, reported the rest as a success. More than 20 % of the
    data unexplained is a broken calibration (the issue's limit)."""
    obs = _ocam(real_data, "KaidanOmni")
    rng = np.random.default_rng(0)
    for v in obs.views:
        bad = rng.random(len(v.pixels)) < 0.25
        v.pixels = v.pixels + bad[:, None] * rng.choice([-40.0, 40.0], size=(len(bad), 2))
    with pytest.raises(DegenerateError, match="rejected"):
        calibrate(obs, "kannala-brandt")
    res = calibrate(obs, "kannala-brandt", force=True)
    assert res.n_outliers > 0.2 * obs.n_points and "rejected" in res.fit_failure


# ---------------------------------------------------------------- unprojectable points

def test_unprojectable_points_counted_in_calibrate_evaluate_and_ranking(real_data, tmp_path):
    """Fisheye2 (185° field): the pinhole model cannot project some corners. The issue measured
    0.1231 px over the projectable points with 93 points left out (OpenCV's all-points figure:
    1.88 px): the count must be reported beside the RMS, and model ranking must penalise it."""
    obs = _ocam(real_data, "Fisheye2")
    # a pinhole calibrated on the central corners (within 160 px of the centre), where it fits;
    # the full calibration now keeps the fit that covers every corner (issue 11, OpenCV minimum)
    from raycal.observations import Observations, View
    c = (np.array(obs.image_size) - 1) / 2
    central = [View(v.image, v.target, v.ids[m], v.pixels[m], None if v.cov_px is None else v.cov_px[m])
               for v in obs.views for m in [np.linalg.norm(v.pixels - c, axis=1) < 160] if m.sum() >= 8]
    res = calibrate(Observations(obs.image_size, obs.targets, central), "pinhole", loss="linear",
                    reject=False)
    d = res.to_json()
    assert d["unprojectable"] == res.n_unprojectable == res.model.metadata["unprojectable"]
    ev = evaluate(res.model, obs)            # the rim corners lie beyond the pinhole's domain
    assert ev["unprojectable"] > 0
    p, m = tmp_path / "obs.json", tmp_path / "m.json"
    observations.save(obs, p)
    import raycal
    raycal.save(res.model, m)
    code, txt = _cli(["evaluate", str(m), str(p), "--json"])
    e = json.loads(txt)
    assert code == 0 and e["unprojectable"] == ev["unprojectable"] and e["points"] == ev["points"]
    cv = cross_validate(obs, "pinhole", k=3, loss="linear", reject=False, force=True)
    diag2 = float(np.hypot(*obs.image_size)) ** 2
    bad = sum(f["unprojectable"] + f["unposed_points"] for f in cv["folds"])
    assert bad > 0
    # the score counts each unexplained point as a miss by the image diagonal
    n_all = cv["points"] + bad
    assert np.isclose(cv["score_px"] ** 2 * n_all, cv["rms_px"] ** 2 * cv["points"] + bad * diag2)
    assert cv["score_px"] > 10 * cv["rms_px"]


# ---------------------------------------------------------------- no data, no figure

def test_folds_zero_and_empty_data_refused(real_data, tmp_path, capsys):
    obs = _ocam(real_data, "Fisheye2")
    with pytest.raises(InputError, match="at least 2 folds"):
        cross_validate(obs, "kannala-brandt", k=0)
    p = tmp_path / "obs.json"
    observations.save(obs, p)
    for k in ("0", "1"):
        code, txt = _cli(["calibrate", str(p), "--model", "auto", "--folds", k, "-o",
                          str(tmp_path / "m.json"), "--json"])
        assert code == 2 and txt == "" and not (tmp_path / "m.json").exists()
    assert "folds" in capsys.readouterr().err
    res = calibrate(obs, "kannala-brandt")
    with pytest.raises(InputError):
        evaluate(res.model, obs.subset([]))          # no views: no 0.0 px


# ---------------------------------------------------------------- undetermined parameters

class _Unused(ResidualProblem):
    """Linear blocks ``r = y − A g₀₁ − C l`` where ``g[2]`` does not enter the residuals and
    ``g[3] + g[4]`` enters only as a sum: g2, g3, g4 are not determined by any data."""

    dim = 2

    def __init__(self, rng, B=4, K=20):
        self.A = [rng.normal(size=(K, 2, 3)) for _ in range(B)]
        self.C = [rng.normal(size=(K, 2, 2)) for _ in range(B)]
        self.y = [rng.normal(size=(K, 2)) for _ in range(B)]
        self.n_global, self.n_local, self.n_blocks = 5, 2, B

    def evaluate(self, g, Lp, jac, blocks=None):
        out = []
        for b in (range(self.n_blocks) if blocks is None else blocks):
            Ag = np.concatenate([self.A[b][:, :, :2], np.zeros((len(self.y[b]), 2, 1)),
                                 self.A[b][:, :, 2:], self.A[b][:, :, 2:]], axis=2)
            r = self.y[b] - Ag @ g - self.C[b] @ Lp[b]
            out.append((r, -Ag, -self.C[b]) if jac else (r, None, None))
        return out


def test_solver_names_undetermined_parameters_with_infinite_sigma(rng):
    """Before the fix the pseudo-inverse fallback gave these parameters σ = 0 or a finite σ."""
    prob = _Unused(rng)
    sol = solve(prob, np.zeros(5), np.zeros((4, 2)), loss="linear", reject=False)
    assert sol.undetermined == [2, 3, 4]
    sd = np.diag(sol.cov_global)
    assert np.all(np.isinf(sd[2:])) and np.all(np.isfinite(sd[:2])) and np.all(sd[:2] > 0)


def test_calibrate_names_the_scaramuzza_affine_gauge(real_data, tmp_path):
    """OCamCalib's affine ``[[c, d], [e, 1]]`` and a rotation of every pose about the optical
    axis trade off exactly (A R(φ), rescaled, is again of that form): d and e are not determined
    by any data, and the result must say so instead of printing a finite σ."""
    obs = _ocam(real_data, "Fisheye2")
    res = calibrate(obs, "scaramuzza", loss="linear", reject=False)
    names = list(res.model.names())
    assert {"d", "e"} <= set(res.undetermined)
    assert res.to_json()["undetermined"] == res.undetermined == res.model.metadata["undetermined"]
    for n in res.undetermined:
        assert np.isinf(res.model.covariance[names.index(n), names.index(n)])
    assert np.isfinite(res.model.covariance[names.index("cx"), names.index("cx")])
    # the model file keeps the verdict: σ = inf after a round trip, null in `raycal info --json`
    import raycal
    raycal.save(res.model, tmp_path / "m.json")
    back = raycal.load(tmp_path / "m.json")
    assert np.array_equal(np.isinf(np.diag(back.covariance)), np.isinf(np.diag(res.model.covariance)))
    fin = np.isfinite(res.model.covariance)
    assert np.allclose(back.covariance[fin], res.model.covariance[fin])
    code, txt = _cli(["info", str(tmp_path / "m.json"), "--json"])
    sig = json.loads(txt)["sigma"]
    assert code == 0 and all(sig[n] is None for n in res.undetermined) and sig["cx"] > 0


# ---------------------------------------------------------------- model selection

def test_auto_prefers_the_simpler_model_unless_the_gain_is_significant(monkeypatch):
    """The issue's case (OpenCV's 13 left views): rational beat pinhole by 0.0003 px held out;
    a gain far inside the fold-to-fold spread must not buy three more coefficients. The fold
    errors below are that run's (pinhole's mean exceeds rational's by 1.2e-4 px², one standard
error of rational's fold MSEs is 2.6e-3 px²); a gain of 20 % in every fold must still win."""
    import importlib
    ev_mod = importlib.import_module("raycal.analysis.evaluate")
    select = importlib.import_module("raycal.analysis.select")
    folds = {"pinhole": ([0.027126, 0.023419, 0.035525, 0.031148], 9),
             "rational": ([0.027285, 0.023213, 0.035307, 0.030950], 12)}

    def fake_cv(obs, name, k, seed):
        f, n = folds[name]
        return {"rms_px": float(np.sqrt(np.mean(f))), "unprojectable": 0,
                "score_px": float(np.sqrt(np.mean(f))), "n_params": n,
                "folds": [{"mse_px2": x} for x in f]}

    monkeypatch.setattr(ev_mod, "cross_validate", fake_cv)
    monkeypatch.setattr("raycal.calibrate.calibrate",
                        lambda *a, **k: (_ for _ in ()).throw(InputError("not needed")))
    sel = select.select_model(None, ["pinhole", "rational"], k=4)
    assert sel["model"] == "pinhole" and sel["as_good"] == ["pinhole", "rational"]
    folds["rational"] = ([0.8 * x for x in folds["pinhole"][0]], 12)
    sel = select.select_model(None, ["pinhole", "rational"], k=4)
    assert sel["model"] == "rational" and sel["as_good"] == ["rational"]


@pytest.fixture(scope="module")
def kaidan_shifted(real_data):
    """A real Kannala–Brandt fit of KaidanOmni and the same model with cx moved by 10 px."""
    a = calibrate(_ocam(real_data, "KaidanOmni"), "kannala-brandt").model
    p = a.params.copy()
    p[list(a.names()).index("cx")] += 10.0
    return a, a.with_params(p, covariance=a.covariance)


def test_disagreement_beyond_uncertainty_is_found(kaidan_shifted):
    """A real fit and the same fit with its principal point moved by 10 px: every pixel is
    projected 10 px apart (an exact shift for this central model), in units of the two models'
    combined projection σ at the worst pixel."""
    from raycal.analysis.select import disagreement
    from raycal.analysis.uncertainty import projection_covariance
    a, b = kaidan_shifted
    dist, q, sig, nsig = disagreement(a, b)
    assert abs(dist - 10.0) < 1e-6
    C = projection_covariance(a, q[None])[0] + projection_covariance(b, q[None] + [10.0, 0.0])[0]
    assert np.isclose(nsig, 10.0 * np.sqrt(np.linalg.inv(C)[0, 0]), rtol=1e-6)
    assert np.isclose(sig, np.sqrt(np.linalg.eigvalsh(C)[-1]), rtol=1e-6)
    assert disagreement(a, a)[0] < 1e-9


def test_auto_warns_when_equally_good_models_disagree(monkeypatch, kaidan_shifted):
    """Two candidates with the same held-out error whose projections differ by 10 px, ≫ their
    σ (the fixture's models): auto keeps the simpler one and says where they disagree."""
    import importlib
    from types import SimpleNamespace
    ev_mod = importlib.import_module("raycal.analysis.evaluate")
    select = importlib.import_module("raycal.analysis.select")
    a, b = kaidan_shifted
    f = [0.05, 0.06, 0.04, 0.05]
    monkeypatch.setattr(ev_mod, "cross_validate", lambda obs, name, k, seed: {
        "rms_px": 0.22, "unprojectable": 0, "score_px": 0.22, "n_params": 8 if name == "A" else 9,
        "folds": [{"mse_px2": x} for x in f]})
    monkeypatch.setattr("raycal.models.registry.get", lambda name: None)
    monkeypatch.setattr("raycal.calibrate.calibrate",
                        lambda obs, name: SimpleNamespace(model=a if name == "A" else b))
    sel = select.select_model(None, ["A", "B"], k=4)
    assert sel["model"] == "A" and len(sel["warnings"]) == 1
    assert "A and B" in sel["warnings"][0] and "10 px" in sel["warnings"][0]
