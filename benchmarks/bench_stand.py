"""Single-shot test-stand calibration (001 ch. 5–7): accuracy over seeds, repeatability over
re-mountings, the pre-analysis against Monte Carlo, stand designs, and the end-to-end time.

    python benchmarks/bench_stand.py [--seeds 20] [--mc 200] [--repeat 5]

Every shot is rendered (1280×960 fisheye NRC, 1280×720 perspective MPC; blur 0.8 px, noise 2 grey
levels), the stand's coordinates carry 50 µm measurement error (001 L1839, L1874), the camera is
mounted within 0.5 mm / 0.2° per axis. References: the simulation's truth, the thesis's 0.1 px
requirement (001 §6.2.2), its repeatability (RMS < 0.2 px, max < 1 px, L1948/L1989), its 5 s
budget per camera (L1602), and OpenCV's resection of the same identified points in the same run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from _report import table, write_section
from raycal.analysis.compare import compare
from raycal.analysis.design import predict
from raycal.analysis.repeatability import repeatability
from raycal.calibrate import calibrate
from raycal.calibrate.stand import calibrate_stand, equivalent_cov
from raycal.observations import Observations, Target, View
from raycal.sim import presets, stands

CASES = [("thesis-nrc", "helix", "extended-omni"), ("thesis-mpc", "multiplane", "tschebycheff+ff")]
SIGMA = 5e-5


def accuracy(seeds):
    rows = []
    for preset, kind, model in CASES:
        cam = presets.camera(preset)
        errs, frac, wrong, secs = [], [], 0, []
        for seed in range(seeds):
            true, meas, pose, obs, truth, image = stands.simulate_stand(cam, kind, seed=seed, images=True)
            exact = dict(zip(*(lambda r: (r.ids.tolist(), r.pixels))(stands.render_stand(cam, true, pose))))
            whole = set(obs.views[0].ids.tolist())
            t = time.perf_counter()
            res = calibrate_stand([image], meas, model)
            secs.append(time.perf_counter() - t)
            v = res.observations.views[0]
            wrong += int(sum(np.linalg.norm(exact[int(i)] - p) > 1.0 for i, p in zip(v.ids, v.pixels)))
            frac.append(len(set(v.ids.tolist()) & whole) / len(whole))
            errs.append(compare(cam, res.model)["mean_px"])
        errs = np.array(errs)
        rows.append([preset, kind, model, seeds, wrong, float(np.min(frac)), float(np.mean(errs)),
                     float(np.max(errs)), int(np.sum(errs <= 0.1)), float(np.median(secs))])
    return table(["camera", "stand", "model", "seeds", "misidentified", "min identified fraction",
                  "mean px (mean over seeds)", "max px (worst seed)", "seeds ≤ 0.1 px",
                  "median s"], rows)


def remount(n=10):
    cam = presets.camera("thesis-nrc")
    true = stands.spherical_helix_stand()
    meas = stands.measured_stand(true, SIGMA, seed=5)
    models = []
    for seed in range(n):
        pose = stands.mounting_pose(seed)
        image = stands.render_stand(cam, true, pose, blur_sigma=0.8, noise_sigma=2.0, seed=seed).image
        models.append(calibrate_stand([image], meas, "extended-omni").model)
    r = repeatability(models)
    return table(["re-mountings", "directions", "max angle °", "mean px", "max px", "std px"],
                 [[n, r["directions"], r["max_angle_deg"], r["mean_px"], r["max_px"], r["std_px"]]])


def monte_carlo(runs):
    rows = []
    for preset, kind, _ in CASES:
        cam = presets.camera(preset)
        st = stands.STANDS[kind]()
        sp = 0.02
        pred = predict(cam, st, sigma_px=sp, stand_sigma=SIGMA)["param_sigma"]
        vis = stands.visible_markers(cam, st, np.zeros(6), whole=True)
        uv = cam.project(st.points[vis])
        rng = np.random.default_rng(11)
        est = []
        for _ in range(runs):
            meas = stands.measured_stand(st, SIGMA, seed=int(rng.integers(2 ** 31)))
            q = uv + rng.normal(0, sp, uv.shape)
            C = equivalent_cov(cam, meas, st.ids[vis], np.zeros(6), np.tile(np.eye(2) * sp ** 2, (len(q), 1, 1)))
            obs = Observations(cam.image_size, {st.name: meas}, [View("a", st.name, st.ids[vis], q, C)])
            est.append(calibrate(obs, cam, loss="linear", reject=False).model.params)
        sd = np.std(est, axis=0, ddof=1)
        ratio = sd / np.array([pred[n] for n in cam.names()])
        rows.append([preset, runs, float(ratio.min()), float(ratio.max()),
                     ", ".join(f"{n} {r:.2f}" for n, r in zip(cam.names(), ratio))])
    return table(["camera", "runs", "min ratio", "max ratio", "MC σ / predicted σ per intrinsic"], rows)


def designs():
    rows = []
    nrc, mpc = presets.camera("thesis-nrc"), presets.camera("thesis-mpc")
    for te, lo, hi in [(100, 0.37, 0.5), (100, 0.25, 0.7), (110, 0.37, 0.5), (110, 0.25, 0.7)]:
        st = stands.spherical_helix_stand(theta_end_deg=te, r_min=lo, r_max=hi)
        d = predict(nrc, st, sigma_px=0.02, stand_sigma=SIGMA)
        rows.append(["thesis-nrc", f"helix θ ≤ {te}°, r {lo}–{hi} m", d["visible"],
                     d["projection_sigma_px"]["mean"], d["projection_sigma_px"]["max"]])
    for label, st in [("Table 6.4 plates 1.0–1.24 m, x1 0.45 m", stands.multi_plane_stand()),
                      ("tiles 1.5–3.5 m", stands.tiled_plane_stand(z1=1.5, h=2.0)),
                      ("tiles 2–6 m (adopted)", stands.tiled_plane_stand())]:
        d = predict(mpc, st, sigma_px=0.02, stand_sigma=SIGMA)
        rows.append(["thesis-mpc", label, d["visible"], d["projection_sigma_px"]["mean"],
                     d["projection_sigma_px"]["max"]])
    return table(["camera", "stand design", "visible", "predicted mean px", "predicted max px"], rows)


def timing(repeat):
    """End to end from a 1280×960 image against OpenCV's pinhole resection of the same points."""
    import cv2
    cam = presets.camera("thesis-nrc")
    true, meas, pose, obs, truth, image = stands.simulate_stand(cam, "helix", seed=1, images=True)
    best, best_cv, res = np.inf, np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        res = calibrate_stand([image], meas, "extended-omni")
        best = min(best, time.perf_counter() - t)
        v = res.observations.views[0]
        X = meas.lookup(v.ids).astype(np.float32)
        q = v.pixels.astype(np.float32)
        K0 = np.array([[600.0, 0, 640], [0, 600.0, 480], [0, 0, 1]])
        t = time.perf_counter()
        cv2.calibrateCamera([X], [q], cam.image_size, K0, None, flags=cv2.CALIB_USE_INTRINSIC_GUESS)
        best_cv = min(best_cv, time.perf_counter() - t)
    return table(["image", "markers", "raycal end-to-end s", "thesis budget s", "OpenCV resection s (pinhole, points given)",
                  "ratio to OpenCV"], [["1280×960 NRC helix", int(res.calibration.n_points), best, 5.0, best_cv,
                                        best / best_cv]])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--mc", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    body = ("Rendered single shots (blur 0.8 px, noise 2 grey levels), stand σ 50 µm, mount within 0.5 mm / "
            "0.2°. 'identified fraction' counts markers whose whole disc is in the image; 'mean px' is "
            "`raycal compare` of the single-shot model against the true camera (mean reprojection "
            "difference over the image).\n\n### Accuracy over seeds\n\n" + accuracy(a.seeds)
            + "\n### Repeatability over re-mountings (same stand file, NRC)\n\n" + remount()
            + "\n### Pre-analysis against Monte Carlo (marker σ 0.02 px, stand σ 50 µm)\n\n" + monte_carlo(a.mc)
            + "\n### Stand designs by pre-analysis (marker σ 0.02 px, stand σ 50 µm)\n\n" + designs()
            + "\n### End-to-end time (best of %d)\n\n" % a.repeat + timing(a.repeat))
    write_section("stand", "Single-shot test-stand calibration", body)
    print(body)


if __name__ == "__main__":
    main()
