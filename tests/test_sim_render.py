"""Photometric rendering checked by independent detectors (OpenCV) against the exact corners."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from raycal.observations import chessboard_target
from raycal.sim import presets, render


@pytest.fixture(scope="module")
def pinhole():
    return presets.camera("thesis-pinhole")


@pytest.fixture(scope="module")
def small():
    """A small pinhole (480×360) for the appearance checks that need no full-size image."""
    from raycal.models import registry
    return registry.get("pinhole")([560.0, 560.0, 240.0, 180.0, 0, 0, 0, 0, 0], (480, 360))


def _match(found, truth):
    d = np.linalg.norm(found[:, None] - truth[None], axis=-1)
    return d[np.arange(len(found)), d.argmin(1)]


@pytest.mark.parametrize("pose", [((0.25, -0.3, 0.1), (-0.15, -0.1, 0.8)),
                                  ((0.0, 0.0, 0.0), (-0.16, -0.1, 0.7))], ids=["oblique", "fronto"])
def test_chessboard_sb_within_005px(pinhole, pose):
    tg = chessboard_target(9, 6, 0.04)
    res = render.render_target(pinhole, tg, *pose, supersample=2, blur_sigma=0.7, noise_sigma=0.5, seed=3)
    assert res.image.shape == (768, 1024) and res.image.dtype == np.uint8
    assert len(res.ids) == 54
    ok, corners = cv2.findChessboardCornersSB(res.image, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
    assert ok
    e = _match(corners.reshape(-1, 2), res.pixels)
    assert np.median(e) <= 0.05, f"median {np.median(e):.4f} px"
    assert e.max() < 0.15
    # corner id 0 at the object origin, id = r*cols + c: order of SB's output matches ours
    # (up to the board's 180° symmetry)
    c = corners.reshape(-1, 2)
    direct = np.linalg.norm(c - res.pixels, axis=-1).max()
    flipped = np.linalg.norm(c[::-1] - res.pixels, axis=-1).max()
    assert min(direct, flipped) < 0.2


def test_chessboard_appearance_convention(small):
    """The square x∈(−s,0), y∈(−s,0) is black, a white margin square surrounds the board."""
    tg = chessboard_target(4, 3, 0.05)
    rv, tv = (0.0, 0.0, 0.0), (-0.075, -0.05, 1.0)
    res = render.render_target(small, tg, rv, tv, supersample=2)
    f = 560.0
    def px(x, y):
        u = f * (x + tv[0]) / tv[2] + 240.0
        v = f * (y + tv[1]) / tv[2] + 180.0
        return res.image[int(round(v)), int(round(u))]
    s = 0.05
    assert px(-s / 2, -s / 2) < 60                 # black
    assert px(s / 2, -s / 2) > 200                 # white neighbour
    assert px(s / 2, s / 2) < 60                   # alternating
    assert px(-1.5 * s, -1.5 * s) > 200            # margin square is white
    assert abs(int(px(-3 * s, 0.0)) - round(255 * render.BACKGROUND)) <= 1   # background beyond


def test_charuco_detected_with_opencv_ids(small):
    tg = render.charuco_target(7, 5, 0.04, 0.03, "DICT_4X4_50")
    res = render.render_target(small, tg, (0.2, -0.25, 0.05), (-0.14, -0.1, 0.6), supersample=2,
                               blur_sigma=0.6)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    board = cv2.aruco.CharucoBoard((7, 5), 0.04, 0.03, d)
    det = cv2.aruco.CharucoDetector(board)
    cc, ci, _, mi = det.detectBoard(res.image)
    assert mi is not None and len(mi) >= 15
    assert ci is not None and len(ci) >= 20
    truth = dict(zip(res.ids.tolist(), res.pixels))
    err = np.array([np.linalg.norm(c - truth[int(i)]) for c, i in zip(cc.reshape(-1, 2), ci.ravel())])
    assert np.median(err) < 0.1, f"charuco median {np.median(err):.3f} px"
    # OpenCV's own corner positions agree with our target definition
    np.testing.assert_allclose(board.getChessboardCorners(), tg.points, atol=1e-12)


def test_circles_grid_centres(small):
    tg = render.circles_target(6, 5, 0.04, 0.01)
    res = render.render_target(small, tg, (0.1, -0.15, 0.0), (-0.1, -0.08, 0.55), supersample=2, blur_sigma=0.6)
    ok, centres = cv2.findCirclesGrid(res.image, (6, 5), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    assert ok
    e = _match(centres.reshape(-1, 2), res.pixels)
    # blob centroids are biased by perspective (the imaged centre is not the ellipse centre);
    # the bias here is tiny (≈0.01–0.03 px), the check is that the geometry is right
    assert np.median(e) < 0.1


def test_render_through_noncentral_mirror():
    cam = presets.camera("thesis-hypercatadioptric")
    tg = chessboard_target(6, 5, 0.04)
    # a board behind the pinhole (rays go backwards), facing the mirror
    rv, tv = (np.pi, 0.0, 0.0), (-0.1, 0.08, -0.5)
    res = render.render_target(cam, tg, rv, tv, supersample=1, chunk_rows=64)
    assert len(res.ids) > 10
    # the exact corner pixels see the board: pixel values around them mix black and white
    for q in res.pixels[:5]:
        x, y = int(round(q[0])), int(round(q[1]))
        patch = res.image[y - 3:y + 4, x - 3:x + 4].astype(int)
        assert patch.max() - patch.min() > 80
    assert res.coverage.sum() > 1000


def test_mosaic_vignetting_noise_determinism(small):
    pinhole = small
    tg = chessboard_target(5, 4, 0.05)
    pose = ((0.1, 0.1, 0.0), (-0.1, -0.08, 1.0))
    a = render.render_target(pinhole, tg, *pose, supersample=1, noise_sigma=2.0, seed=7)
    b = render.render_target(pinhole, tg, *pose, supersample=1, noise_sigma=2.0, seed=7)
    c = render.render_target(pinhole, tg, *pose, supersample=1, noise_sigma=2.0, seed=8)
    assert np.array_equal(a.image, b.image) and not np.array_equal(a.image, c.image)
    flat = render.render_target(pinhole, tg, *pose, supersample=1)
    vig = render.render_target(pinhole, tg, *pose, supersample=1, vignetting=0.5)
    assert vig.image[0, 0] < 0.6 * flat.image[0, 0] + 1 and abs(int(vig.image[180, 240]) - int(flat.image[180, 240])) <= 1
    m = render.render_target(pinhole, tg, *pose, supersample=1, mosaic="RGGB")
    # background pixels: R (0,0) darker than G (0,1) darker ... B (1,1) darkest
    g = m.image[0:2, 0:2].astype(float) / flat.image[0:2, 0:2]
    np.testing.assert_allclose(g, render.MOSAICS["RGGB"], atol=0.02)
    with pytest.raises(Exception):
        render.render_target(pinhole, tg, *pose, mosaic="XYZW")


def _small_fisheye():
    """A 240×180 equidistant fisheye, 190° across the width (the image corners have no ray, the
    board plane's horizon crosses every view): every cell class of the restricted renderer."""
    from raycal.models import registry
    f = 120.0 / np.radians(95.0)
    return registry.get("equidistant")([f, f, 119.5, 89.5], (240, 180), config={"theta_max_deg": 95.0})


@pytest.mark.parametrize("kind", ["chessboard", "charuco", "circles"])
def test_restricted_render_equals_full_lattice(kind, small):
    """Shading only the cells that can see the board, with and without the camera's stored
    back-projections (RayLattice), gives the same image and coverage, bit for bit, as shading
    the whole lattice (restrict=False): fronto-parallel, oblique, near edge-on, partly outside
    the field of view, behind the camera."""
    from raycal.sim.lattice import RayLattice
    if kind == "chessboard":
        tg = chessboard_target(7, 5, 0.04)
    elif kind == "charuco":
        tg = render.charuco_target(6, 4, 0.05, 0.035)
    else:
        tg = render.circles_target(6, 4, 0.05, 0.012)
    poses = [((0.0, 0.0, 0.0), (-0.12, -0.08, 0.5)), ((0.5, -0.6, 0.2), (-0.1, -0.05, 0.35)),
             ((0.0, 1.45, 0.0), (-0.05, -0.1, 0.3)), ((0.2, 0.3, 0.1), (0.35, -0.05, 0.1)),
             ((0.0, 0.0, 0.0), (-0.1, -0.1, -0.4))]
    cams = (_small_fisheye(), small) if kind == "chessboard" else (_small_fisheye(),)
    for cam in cams:
        rays = RayLattice(cam, 2)
        for rv, tv in (poses if cam is cams[0] else poses[1:4]):
            kw = dict(supersample=2, blur_sigma=0.8, noise_sigma=1.5, seed=1)
            ref = render.render_target(cam, tg, rv, tv, restrict=False, **kw)
            for r in (None, rays):
                res = render.render_target(cam, tg, rv, tv, rays=r, **kw)
                assert np.array_equal(res.image, ref.image)
                assert np.array_equal(res.coverage, ref.coverage)


def test_restricted_render_through_noncentral_mirror_equals_full_lattice():
    """Non-central cameras: no skipping of cells by ray spread, and the masked conic mirror's
    cells without rays from the stored sub-sample rays; the same images as the full lattice."""
    from raycal.sim.lattice import RayLattice
    tg = chessboard_target(6, 5, 0.04)
    for name, (rv, tv) in (("thesis-conic-realistic", ((0.0, np.pi / 2, 0.0), (0.3, -0.1, 0.05))),):
        cam = presets.camera(name)
        ref = render.render_target(cam, tg, rv, tv, supersample=1, restrict=False)
        res = render.render_target(cam, tg, rv, tv, supersample=1, rays=RayLattice(cam, 1))
        assert ref.coverage.sum() > 100
        assert np.array_equal(res.image, ref.image) and np.array_equal(res.coverage, ref.coverage)


def test_ray_lattice_removes_per_view_backprojection():
    """With a RayLattice the renderer back-projects (almost) nothing per view: the lattice and
    the sub-samples next to pixels without a ray are stored; only cells whose ray spread cannot
    exclude the board are traced (none for this smooth fisheye); what is left is the validity
    check of the projected corners (``visible_points``), one point each."""
    from raycal.sim.lattice import RayLattice
    cam = _small_fisheye()
    rays = RayLattice(cam, 2)
    calls = []
    orig = cam.backproject
    cam.backproject = lambda q, **k: (calls.append(len(q)), orig(q, **k))[1]
    tg = chessboard_target(7, 5, 0.04)
    render.render_target(cam, tg, (0.5, -0.6, 0.2), (-0.1, -0.05, 0.35), supersample=2, rays=rays)
    assert 0 < sum(calls) <= len(tg.points)
    calls.clear()
    render.render_target(cam, tg, (0.5, -0.6, 0.2), (-0.1, -0.05, 0.35), supersample=2)
    assert sum(calls) > 241 * 321            # without it: the whole lattice, every view
    with pytest.raises(Exception):
        render.render_target(cam, tg, (0, 0, 0), (0, 0, 0.5), supersample=4, rays=rays)
