"""3-D test stands (001 §6.3): geometry, visibility, rendered markers and ring codes."""
from __future__ import annotations

import cv2
import numpy as np

from raycal.geometry import so3
from raycal.observations import Observations, View, to_dict, parse
from raycal.sim import observe, presets, stands


def test_spherical_helix_215_points_150_visible():
    st = stands.spherical_helix_stand()
    assert len(st.ids) == 215 and st.kind == "points" and not st.planar    # 001 L1865
    r = np.linalg.norm(st.points, axis=-1)
    assert r.min() >= 0.25 - 1e-12 and r.max() <= 0.70 + 1e-12               # the adopted design
    # ten coded groups; the plain helix points evenly spread in direction (nearest-neighbour
    # angles within a factor 2 of each other)
    grouped = {i for g in st.extra["groups"] for i in g["ids"]}
    assert len(st.extra["groups"]) == 10 and len(grouped) == 40
    plain = np.array([i not in grouped for i in st.ids])
    u = st.points[plain] / r[plain, None]
    d = np.arccos(np.clip(u @ u.T, -1, 1))
    np.fill_diagonal(d, np.inf)
    nn = d.min(1)
    assert nn.max() / nn.min() < 2.0
    nrc = presets.camera("thesis-nrc")
    for seed in range(3):
        vis = stands.visible_markers(nrc, st, stands.mounting_pose(seed))
        assert vis.sum() >= 150
    assert all(len(g) == 4 for g in st.extra["point_sets"][:-1])


def test_multi_plane_stand_depths_and_groups():
    st = stands.multi_plane_stand()
    z = np.unique(np.round(st.points[:, 2], 9))
    np.testing.assert_allclose(z, 1.0 + 0.24 * np.arange(5) / 4)
    # outer plates centred at x = ±x1 = ±0.45 m (Table 6.4: x1 = 400…500 mm)
    np.testing.assert_allclose(st.points[:25, 0].mean(), -0.45)
    np.testing.assert_allclose(st.points[-33:-8, 0].mean(), 0.45)
    g = st.extra["groups"]
    assert sorted(x["code"] for x in g) == list(range(10)) and all(len(x["ids"]) == 4 for x in g)
    # the groups are the shared coded-group geometry (raycal.targets.coded)
    from raycal.targets.coded import coded_group_points
    for x in g:
        P = st.points[x["ids"]]
        q = coded_group_points(x["code"], 0.045 * 1.5)
        np.testing.assert_allclose(P[:, :2] - P[0, :2], q - q[0], atol=1e-12)
    mpc = presets.camera("thesis-mpc")
    assert stands.visible_markers(mpc, st, stands.mounting_pose(0)).sum() > 140


def test_rendered_markers_centres_and_codes():
    nrc = presets.camera("thesis-nrc")
    st = stands.spherical_helix_stand()
    pose = stands.mounting_pose(1)
    res = stands.render_stand(nrc, st, pose, coded=False, active=True)
    assert len(res.ids) >= 150
    n, lab, stats, cents = cv2.connectedComponentsWithStats((res.image > 128).astype(np.uint8))
    # moment centroids of the bright discs against the exact centre projections
    img = res.image.astype(float) - res.image.min()
    errs = []
    for k in range(1, n):
        x, y, w, h, a = stats[k]
        if a < 20 or x < 3 or y < 3 or x + w > img.shape[1] - 3 or y + h > img.shape[0] - 3:
            continue
        sub = img[y - 2:y + h + 2, x - 2:x + w + 2]
        yy, xx = np.mgrid[y - 2:y + h + 2, x - 2:x + w + 2]
        c = np.array([(sub * xx).sum(), (sub * yy).sum()]) / sub.sum()
        errs.append(np.linalg.norm(res.pixels - c, axis=-1).min())
    errs = np.array(errs)
    assert len(errs) >= 140
    assert np.median(errs) < 0.1                       # centroid vs projected centre (small bias)
    # ring codes: sample the sector centres of a few coded markers and read the bits back
    mpc = presets.camera("thesis-mpc")
    ps = stands.multi_plane_stand()
    pose = stands.mounting_pose(2)
    rc = stands.render_stand(mpc, ps, pose, coded=True, active=True)
    dark = stands.render_stand(mpc, ps, pose, coded=False)
    assert np.median(dark.image) > 200 and dark.image.min() < 60        # dark dots on white
    R = so3.exp(pose[:3]); t = pose[3:]
    for i in rc.ids[::17]:
        X = ps.points[i] @ R.T + t
        nrm = np.asarray(ps.extra["normals"][i]) @ R.T
        a = np.cross(nrm, [1.0, 0, 0]); a /= np.linalg.norm(a)
        b = np.cross(nrm, a)
        ang = (np.arange(12) + 0.5) / 12 * 2 * np.pi
        S = X + 0.004 * 2.0 * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
        uv = np.rint(mpc.project(S)).astype(int)
        bits = (rc.image[uv[:, 1], uv[:, 0]] > 128).astype(int)
        code = int(sum(int(v) << k for k, v in enumerate(bits)))
        assert code == ps.extra["ring_codes"][i]


def test_stand_observations_roundtrip():
    nrc = presets.camera("thesis-nrc")
    st = stands.spherical_helix_stand()
    obs, truth = observe.observe(nrc, st, stands.mounting_pose(0)[None], noise=0.05, seed=1)
    assert obs.views[0].n >= 150
    back = parse(to_dict(obs))
    assert back.targets["stand"].kind == "points" and back.targets["stand"].extra["point_sets"][0] == [0, 1, 2, 3]


def test_render_target_dispatches_3d_point_fields():
    from raycal.sim import render
    from raycal.targets.coded import stand_target
    nrc = presets.camera("thesis-nrc")
    st = stands.spherical_helix_stand()
    plain = stand_target(st.points, radius=0.004)           # H5's constructor: no normals
    res = render.render_target(nrc, plain, np.zeros(3), np.zeros(3), supersample=2)
    assert len(res.ids) >= 150
    # dark dots on white at the exact centres
    uv = np.rint(res.pixels[:20]).astype(int)
    assert np.all(res.image[uv[:, 1], uv[:, 0]] < 100) and np.median(res.image) > 200
