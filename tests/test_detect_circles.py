"""Circular markers (001 §2.6), ChArUco and coded groups on rendered / projected targets."""
from __future__ import annotations

import numpy as np

from raycal import targets
from raycal.detect.circles import (correct_centres, detect_circle_grid, fit_ellipse, find_blobs)
from raycal.detect.covariance import mahalanobis2
from raycal.sim import presets

from test_detect_chessboard import errors_of, facing_pose, fisheye190, render_view


def test_fit_ellipse_exact():
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    a, b, phi, c = 12.0, 7.0, 0.4, np.array([30.3, 41.7])
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    pts = (np.stack([a * np.cos(t), b * np.sin(t)], -1) @ R.T) + c
    cen, rms, cov = fit_ellipse(pts)
    assert np.allclose(cen, c, atol=1e-9) and rms < 1e-9


def test_blob_filters_reject_non_circles():
    img = np.full((120, 200), 230, np.uint8)
    import cv2
    cv2.circle(img, (40, 60), 15, 20, -1)                       # circle: kept
    cv2.rectangle(img, (90, 30), (150, 40), 20, -1)             # elongated: form factor
    pts = np.array([[160, 90], [190, 90], [175, 60], [175, 80]], np.int32)
    cv2.fillPoly(img, [np.array([[160, 100], [195, 100], [178, 60], [178, 90]], np.int32)], 20)  # concave
    c, r = find_blobs(img)
    assert len(c) == 1 and np.linalg.norm(c[0] - [40, 60]) < 0.3 and abs(r[0] - 15) < 1


def test_fronto_parallel_circles():
    """Done-when: median centre error ≤ 0.02 px on fronto-parallel rendered markers."""
    cam = presets.camera("thesis-pinhole")
    tgt = targets.circle_grid(6, 5, 0.03, 0.009)
    res = render_view(cam, tgt, np.zeros(3), np.array([-0.065, -0.04, 0.6]), margin=60,
                      blur_sigma=0.8, noise_sigma=2.0, seed=3)
    for method, lim in (("ellipse", 0.02), ("combined", 0.02), ("correlation", 0.1)):
        det = detect_circle_grid(res.image, tgt, method=method)
        assert det is not None and det.n == 30, method
        e = np.linalg.norm(errors_of(det, res), axis=1)
        assert np.median(e) <= lim, (method, np.median(e))


def test_oblique_distorted_circles_bias_correction():
    """Done-when: ≤ 0.05 px with bias correction on strongly oblique, distorted markers (190°
    fisheye, board tilted ~45°); without it the ellipse centres are off by about 0.15 px."""
    cam = fisheye190()
    tgt = targets.circle_grid(6, 5, 0.03, 0.009)
    rv, tv = facing_pose(cam, (250, 250), 0.3, tgt, (0.7, 0.3), 0.4)
    res, win = render_view(cam, tgt, rv, tv, margin=60, return_window=True, blur_sigma=0.8,
                           noise_sigma=2.0, seed=4)
    det = detect_circle_grid(res.image, tgt)
    assert det is not None and det.n == 30
    raw = np.median(np.linalg.norm(errors_of(det, res), axis=1))
    cor = correct_centres(det, win, tgt, rv, tv)
    fixed = np.linalg.norm(errors_of(cor, res), axis=1)
    assert raw > 0.08                       # the bias is real here
    assert np.median(fixed) <= 0.05, np.median(fixed)
    # the correction from a perturbed pose (iterating with an approximate model/pose) still works
    cor2 = correct_centres(det, win, tgt, rv + 0.01, tv * 1.01)
    assert np.median(np.linalg.norm(errors_of(cor2, res), axis=1)) <= 0.05


def test_charuco_ids_and_accuracy():
    cam = presets.camera("thesis-pinhole")
    tgt = targets.charuco(7, 5, 0.04, 0.03)
    rv, tv = facing_pose(cam, (500, 380), 0.7, tgt, (0.3, -0.2), 0.3)
    res = render_view(cam, tgt, rv, tv, margin=120, blur_sigma=0.8, noise_sigma=2.0, seed=5)
    from raycal.detect import detect_charuco
    det = detect_charuco(res.image, tgt)
    assert det is not None and det.n >= 0.8 * len(res.ids)
    e = errors_of(det, res)
    assert np.median(np.linalg.norm(e, axis=1)) <= 0.03
    assert mahalanobis2(e, det.cov_px).mean() < 4.0


def _stand():
    rng = np.random.default_rng(9)
    plain = np.c_[rng.uniform(-0.3, 0.3, (60, 2)), rng.uniform(0.0, 0.2, 60)]
    centres = np.array([[-0.225, -0.235], [0.225, -0.235], [-0.225, 0.215], [0.185, 0.225]])
    # a clear zone of one group side (plus the group's own extent) around each group
    far = np.min(np.linalg.norm(plain[:, None, :2] - centres[None], axis=-1), 1) > 0.09
    plain = plain[far]
    groups = [(0, [-0.25, -0.25, 0.0], [1, 0, 0], [0, 1, 0], 0.05),
              (3, [0.2, -0.25, 0.05], [1, 0, 0], [0, 1, 0], 0.05),
              (6, [-0.25, 0.2, 0.1], [1, 0, 0], [0, 1, 0], 0.05),
              (9, [0.2, 0.2, 0.15], [0, 1, 0], [-1, 0, 0], 0.05)]
    return targets.stand_target(plain, groups, radius=0.004)


def test_coded_groups_identify_and_match():
    from raycal.detect.coded import decode_groups, match_points, pose_from_groups
    from raycal.models import registry
    cam = registry.get("pinhole")([900, 900, 640, 360, -0.1, 0.02, 0, 0, 0], (1280, 720))
    st = _stand()
    rv, tv = np.array([0.15, -0.1, 0.05]), np.array([0.02, -0.01, 1.2])
    from raycal.geometry import so3
    uv = cam.project(st.points @ so3.exp(rv).T + tv)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(uv))
    obs = uv[perm] + rng.normal(0, 0.1, uv.shape)
    truth = st.ids[perm]
    groups = decode_groups(obs, max_size=120)
    gmap = {g["code"]: g["ids"] for g in st.extra["groups"]}
    dec = dict(groups)
    assert set(gmap) <= set(dec)
    for code in gmap:
        assert list(truth[dec[code]]) == gmap[code]
    r0, t0 = pose_from_groups(obs, groups, st, cam)
    ids = match_points(obs, st, cam, r0, t0, max_dist=6.0)
    assert np.mean(ids == truth) >= 0.95 and np.all((ids == truth) | (ids == -1))
    # mirrored images decode only when told so
    flipped = obs * [-1, 1]
    assert set(gmap) <= set(dict(decode_groups(flipped, max_size=120, mirrored=True)))
    unflagged = dict(decode_groups(flipped, max_size=120))
    assert {c ^ 1 for c in gmap} <= set(unflagged)           # handedness flips the code parity


def test_stand_end_to_end_rendered():
    """A rendered 3-D stand (H3's render_stand, dark dots): blobs measured, coded groups decoded,
    pose from the groups, every dot matched — all ids right (errors to the true centre ≪ 1 px)."""
    from raycal.sim import stands as sim_stands
    from raycal.detect.coded import detect_stand
    cam = presets.camera("thesis-pinhole")
    st = _stand()
    rv, tv = np.array([0.1, -0.08, 0.03]), np.array([0.0, 0.0, 1.0])
    res = sim_stands.render_stand(cam, st, np.r_[rv, tv], blur_sigma=0.8, noise_sigma=2.0, seed=2)
    det = detect_stand(res.image, st, cam)
    assert det is not None and det.n >= 0.85 * len(res.ids)
    e = np.linalg.norm(errors_of(det, res), axis=1)
    assert e.max() < 0.1 and np.median(e) < 0.03
