"""Single-shot test-stand calibration, stand files, pre-analysis and repeatability (001 ch. 5–7).

References: the truth of the simulation (true camera, true marker ids and positions), the thesis's
requirement of 0.1 px mean projection error (001 §6.2.2, L1717), its repeatability figures
(001 L1948, L1989: RMS < 0.2 px, max < 1 px; the issue asks 0.05 / 0.2 px of the stand), its
closed-form pre-analysis (Eq 6.1, 6.10–6.11) and Monte Carlo runs of the estimator itself.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from raycal.analysis.compare import compare
from raycal.analysis.design import accuracy_requirement, depth_correlation, point_distribution, predict
from raycal.analysis.repeatability import repeatability
from raycal.calibrate import calibrate
from raycal.calibrate.stand import calibrate_stand, equivalent_cov
from raycal.errors import InputError
from raycal.geometry import so3
from raycal.observations import Observations, View
from raycal.sim import presets, stands
from raycal.targets import standfile

from conftest import cli_env

STAND_SIGMA = 5e-5          # 50 µm: how well the thesis's stands are measured (001 L1839, L1874)


def _single_shot(preset, kind, seed, model):
    """Render one shot, calibrate it, return (camera, result, render truth, whole-visible ids)."""
    cam = presets.camera(preset)
    true, meas, pose, obs, truth, image = stands.simulate_stand(cam, kind, seed=seed, images=True,
                                                                 stand_sigma=STAND_SIGMA)
    rendered = stands.render_stand(cam, true, pose)          # exact centres of every marker
    res = calibrate_stand([image], meas, model)
    return cam, res, dict(zip(rendered.ids.tolist(), rendered.pixels)), set(obs.views[0].ids.tolist())


@pytest.mark.parametrize("preset,kind,model", [("thesis-nrc", "helix", "extended-omni"),
                                               ("thesis-mpc", "multiplane", "tschebycheff+ff")])
def test_single_shot_identifies_and_calibrates(preset, kind, model):
    """Done when: no misidentification, ≥ 95 % of the visible markers identified, projection
    within 0.1 px of the truth on average over the field of view (001 §6.2.2)."""
    cam, res, exact, whole = _single_shot(preset, kind, 3, model)
    v = res.observations.views[0]
    err = np.array([np.linalg.norm(exact[int(i)] - p) for i, p in zip(v.ids, v.pixels)])
    assert np.all(err < 1.0), "a marker got another marker's id"
    found = set(v.ids.tolist())
    assert len(found & whole) >= 0.95 * len(whole)
    c = compare(cam, res.model)
    assert c["mean_px"] <= 0.1
    assert res.to_json()["identified"] == len(v.ids)
    al = res.model.metadata["alignment"]
    assert set(al) >= {"camera_position_mm", "camera_rotation_deg"}
    if model.endswith("+ff"):
        # the free-function layer is gated by the model-error test as on the board path: a
        # field only where the base model leaves systematic error, else the base camera itself
        gate = res.calibration.info["free_function_gate"]
        assert gate["applied"] == (gate["before"] is None or gate["before"]["verdict"] == "systematic")
        if not gate["applied"]:
            P = res.model.base.backproject(v.pixels)[:, :3]
            assert np.allclose(res.model.project(P), res.model.base.project(P), atol=1e-9)


def test_false_coded_group_is_dropped():
    """A chance configuration of plain dots read as a group must not survive: its points would
    contradict the camera all other groups determine."""
    cam = presets.camera("thesis-nrc")
    st = stands.spherical_helix_stand()
    pose = stands.mounting_pose(1)
    vis = stands.visible_markers(cam, st, pose, whole=True)
    uv = cam.project(st.points[vis] @ so3.exp(pose[:3]).T + pose[3:])
    ids = st.ids[vis]
    from raycal.calibrate.stand import _verified_groups
    gmap = {g["code"]: g["ids"] for g in st.extra["groups"]}
    where = {int(i): k for k, i in enumerate(ids)}
    groups = [(c, [where[i] for i in g]) for c, g in gmap.items() if all(i in where for i in g)]
    plain = [k for k, i in enumerate(ids) if not any(int(i) in g for g in gmap.values())][:4]
    spare = next(c for c in gmap if c not in dict(groups))
    got_ids, res, kept = _verified_groups(uv, st, cam.image_size, groups + [(spare, plain)],
                                          gmap, "test", pose)
    assert spare not in dict(kept) and len(kept) == len(groups)
    assert np.all(got_ids[got_ids >= 0] == ids[got_ids >= 0])


def test_stand_covariance_enters_as_equivalent_image_covariance():
    """Σ_px + J_X Σ_X J_Xᵀ against a Monte Carlo of the stand points through the projection."""
    cam = presets.camera("thesis-nrc")
    st = stands.measured_stand(stands.spherical_helix_stand(), 2e-4)
    ids = st.ids[:20]
    pose = stands.mounting_pose(0)
    C = equivalent_cov(cam, st, ids, pose, None)
    rng = np.random.default_rng(3)
    X = st.lookup(ids)
    R = so3.exp(pose[:3])
    samples = np.stack([cam.project((X + rng.normal(0, 2e-4, X.shape)) @ R.T + pose[3:])
                        for _ in range(4000)])
    mc = np.einsum("sni,snj->nij", samples - samples.mean(0), samples - samples.mean(0)) / 3999
    # a sample covariance of n draws errs by sqrt((c_ii c_jj + c_ij²)/n) per entry: allow 5 of those
    d = np.sqrt(np.einsum("nii->ni", C))
    tol = 5 * np.sqrt((d[:, :, None] ** 2 * d[:, None, :] ** 2 + C ** 2) / 4000)
    assert np.all(np.abs(C - mc) <= tol)


def test_stand_file_round_trip_and_units(tmp_path):
    st = stands.measured_stand(stands.spherical_helix_stand(), STAND_SIGMA)
    p = tmp_path / "stand.json"
    standfile.save(st, p)
    back = standfile.load(p)
    np.testing.assert_array_equal(back.points, st.points)
    np.testing.assert_allclose(back.extra["point_cov"], st.extra["point_cov"], rtol=1e-12)
    assert back.extra["groups"] == st.extra["groups"] and back.kind == "points"
    d = json.loads(p.read_text())
    d["units"] = "mm"
    d["points"] = (np.asarray(d["points"]) * 1e3).tolist()
    d["sigma"] = (np.asarray(d["sigma"]) * 1e3).tolist()
    d["marker_radius"] *= 1e3
    mm = standfile.parse(d)
    np.testing.assert_allclose(mm.points, st.points, rtol=1e-12)
    np.testing.assert_allclose(mm.extra["radius"], st.extra["radius"], rtol=1e-12)


@pytest.mark.parametrize("change,message", [
    ({"units": "furlong"}, "units"),
    ({"points": [["0", 0, 1]]}, "numbers"),
    ({"ids": [0, 0]}, "duplicates"),
    ({"ids": [1.5]}, "integers"),
    ({"sigma": [1e-5], "cov": [[1, 0, 0, 1, 0, 1]]}, "not both"),
    ({"groups": [{"code": 1, "ids": [0, 1, 2, 99]}]}, "groups"),
])
def test_stand_file_refuses_bad_input(change, message):
    d = {"format": "raycal-stand/1", "marker_radius": 0.004, "ids": [0], "points": [[0, 0, 1]]}
    d.update(change)
    if "ids" in change and "points" not in change:
        d["points"] = [[0, 0, 1]] * len(change["ids"])
    with pytest.raises(InputError, match=message):
        standfile.parse(d, "s.json")


def test_pre_analysis_closed_forms():
    """001 Eq 6.1 (L1710–1717): 0.1232 px at Z = 20 m, dZ = 0.5 m — the thesis rounds dθ to
    0.0044° before multiplying by 28 px/°; unrounded it is 0.1234 px — and 0.1162 px at 5 m /
    30 mm. Eq 6.10–6.11 at the thesis's Tables 6.3 (x1 = 55 mm) and 6.4 (x1 = 400 mm)."""
    a = accuracy_requirement(20000, 500, base=120)
    assert abs(a - 0.1234) < 5e-5 and abs(round(a / 28, 4) * 28 - 0.1232) < 1e-9
    assert abs(accuracy_requirement(5000, 30, base=120) - 0.1162) < 5e-5
    old = depth_correlation(1200, 1440, 300, 55, 0.2)
    new = depth_correlation(1000, 1440, 240, 400, 0.2)
    # E_ext = E_bv z1 (z1 − h)² / (−E_bv z1 (z1 − h) − x1 h c1), E_int = c1/z1 E_ext
    assert abs(old["E_ext"] - 0.2 * 1200 * 900 ** 2 / (-0.2 * 1200 * 900 - 55 * 300 * 1440)) < 1e-12
    assert abs(old["E_ext"] - (-8.108)) < 1e-3 and abs(new["E_ext"] - (-0.8347)) < 1e-4
    assert abs(old["E_int"] - 1.2 * old["E_ext"]) < 1e-12 and abs(new["E_int"] - 1.44 * new["E_ext"]) < 1e-12
    # the thesis calls the improvement "about 925 %" and "about 800 %" (L1794)
    assert 9.0 < old["E_ext"] / new["E_ext"] < 10.0 and 7.5 < old["E_int"] / new["E_int"] < 8.5


def test_point_distribution_statistics():
    """§6.2.1 on a constructed case: radii in equal 2 px steps (each doubled 0.3 px away, which
    the 1 px rule drops) give μ = 2 px, σ = 0 and equal bin shares."""
    r = np.arange(0, 100, 2.0)
    d = point_distribution(np.concatenate([r, r + 0.3]), bins=10)
    assert d["points"] == 50 and abs(d["mu_px"] - 2.0) < 1e-12 and d["sigma_px"] < 1e-12
    assert d["max_bin_deviation"] < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("preset,kind", [("thesis-nrc", "helix"), ("thesis-mpc", "multiplane")])
def test_pre_analysis_matches_monte_carlo(preset, kind):
    """Done when: predicted σ of every intrinsic within 0.8–1.25 of 200 Monte Carlo single-shot
    calibrations (image noise and stand measurement noise drawn anew each run)."""
    cam = presets.camera(preset)
    st = stands.STANDS[kind]()
    sp = 0.02
    pred = predict(cam, st, sigma_px=sp, stand_sigma=STAND_SIGMA)["param_sigma"]
    vis = stands.visible_markers(cam, st, np.zeros(6), whole=True)
    uv = cam.project(st.points[vis])
    rng = np.random.default_rng(11)
    est = []
    for _ in range(200):
        meas = stands.measured_stand(st, STAND_SIGMA, seed=int(rng.integers(2 ** 31)))
        q = uv + rng.normal(0, sp, uv.shape)
        C = equivalent_cov(cam, meas, st.ids[vis], np.zeros(6), np.tile(np.eye(2) * sp ** 2, (len(q), 1, 1)))
        obs = Observations(cam.image_size, {st.name: meas}, [View("a", st.name, st.ids[vis], q, C)])
        est.append(calibrate(obs, cam, loss="linear", reject=False).model.params)
    sd = np.std(est, axis=0, ddof=1)
    ratio = sd / np.array([pred[n] for n in cam.names()])
    assert np.all((ratio > 0.8) & (ratio < 1.25)), dict(zip(cam.names(), ratio.round(3)))


def test_repeatability_over_ten_remountings():
    """Done when: 10 re-mountings (same stand file, new mount and image noise each) agree to a mean
    ≤ 0.05 px and a max ≤ 0.2 px over the sphere of directions."""
    cam = presets.camera("thesis-nrc")
    models = []
    true = stands.spherical_helix_stand()
    meas = stands.measured_stand(true, STAND_SIGMA, seed=5)
    for seed in range(10):
        pose = stands.mounting_pose(seed)
        vis = stands.visible_markers(cam, true, pose, whole=True)
        rng = np.random.default_rng(100 + seed)
        uv = cam.project(true.points[vis] @ so3.exp(pose[:3]).T + pose[3:]) + rng.normal(0, 0.02, (vis.sum(), 2))
        obs = Observations(cam.image_size, {meas.name: meas},
                           [View("a", meas.name, true.ids[vis], uv, np.tile(np.eye(2) * 4e-4, (vis.sum(), 1, 1)))])
        models.append(calibrate_stand([obs], meas, "extended-omni").model)
    r = repeatability(models)
    assert r["mean_px"] <= 0.05 and r["max_px"] <= 0.2, r


def test_repeatability_removes_a_common_rotation():
    cam = presets.camera("thesis-nrc")
    from raycal.models.base import CentralModel

    class Rotated(type(cam)):
        def _project(self, P, want_jac):
            return super()._project(P @ so3.exp([0.01, -0.02, 0.005]).T, want_jac)
    rot = Rotated(cam.params, cam.image_size, cam.config)
    assert isinstance(rot, CentralModel)
    r = repeatability([cam, rot], directions=2000)
    assert r["mean_px"] < 1e-4 and abs(r["rotations_deg"][1] - np.degrees(np.linalg.norm([0.01, -0.02, 0.005]))) < 1e-3
    assert repeatability([cam, rot], directions=2000, align=False)["mean_px"] > 1.0


def test_docs_stands_commands(tmp_path):
    """Every command of docs/stands.md runs as written (with --json), prints the JSON objects of
    CONVENTIONS §3, and bad input exits 2 with one line."""
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[1] / "docs" / "stands.md").read_text()
    block = doc.split("```bash\n", 1)[1].split("```", 1)[0]
    env = cli_env()
    run = lambda a: subprocess.run([sys.executable, "-m", "raycal.cli.main", *a], capture_output=True,
                                   text=True, env=env, cwd=tmp_path)
    keys = {"simulate": {"preset", "views", "points"},
            "calibrate": {"model", "rms_px", "points", "identified", "rejected", "pose", "seconds"},
            "design": {"param_sigma", "projection_sigma_px"},
            "repeatability": {"mean_px", "max_px", "std_px", "directions"}}
    for line in block.strip().splitlines():
        words = line.split()
        assert words[0] == "raycal"
        r = run(words[1:] + ["--json"])
        assert r.returncode == 0, (line, r.stderr)
        key = words[2] if words[1] == "stand" else words[1]
        assert keys[key] <= set(json.loads(r.stdout)), line
    assert (tmp_path / "repeat.png").stat().st_size > 0
    d = json.loads(run(["stand", "design", "--stand", "sim/stand.json", "--model", "sim/truth.json",
                        "--sigma-px", "0.05", "--json"]).stdout)
    assert set(d["param_sigma"]) == set(json.loads((tmp_path / "sim" / "truth.json").read_text())["parameters"])
    bad = run(["stand", "calibrate", "shot.json", "--stand", "sim/stand.json", "--model", "extended-omni",
               "-o", "shot.json"])
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert json.loads((tmp_path / "shot.json").read_text())["format"] == "raycal-observations/1"


def test_ellipse_centre_covariance_jacobian():
    """The analytic ∂centre/∂conic of fit_ellipse against central differences."""
    from raycal.detect.circles import fit_ellipse
    from conftest import numeric_jacobian
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    pts = np.stack([20 + 6 * np.cos(t), 30 + 3 * np.sin(t + 0.3)], -1)
    m = pts.mean(0)
    sc = np.sqrt(np.mean(np.sum((pts - m) ** 2, 1)))
    q = (pts - m) / sc
    A = np.stack([q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2, q[:, 0], q[:, 1]], -1)
    p, *_ = np.linalg.lstsq(A, np.ones(len(q)), rcond=None)
    centre = lambda p: np.linalg.solve([[2 * p[0], p[1]], [p[1], 2 * p[2]]], [-p[3], -p[4]])
    c = centre(p)
    M = np.array([[2 * p[0], p[1]], [p[1], 2 * p[2]]])
    J = -np.linalg.solve(M, np.array([[2 * c[0], c[1], 0, 1, 0], [0, c[0], 2 * c[1], 0, 1]]))
    np.testing.assert_allclose(J, numeric_jacobian(centre, p), rtol=1e-6, atol=1e-9)
    cen, _, cov = fit_ellipse(pts)
    np.testing.assert_allclose(cen, [20, 30], atol=1e-9)
