"""Target constructors: ids, points and the conventions shared with the renderer and OpenCV."""
from __future__ import annotations

import numpy as np
import pytest

from raycal import targets
from raycal.errors import InputError
from raycal.observations import Observations, View, parse, to_dict


def test_chessboard_ids_and_points():
    t = targets.chessboard(9, 6, 0.025)
    assert t.kind == "chessboard" and len(t.ids) == 54
    assert np.allclose(t.lookup([0, 1, 9, 53]), [[0, 0, 0], [0.025, 0, 0], [0, 0.025, 0], [0.2, 0.125, 0]])
    assert t.planar


def test_charuco_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    t = targets.charuco(6, 4, 0.04, 0.03, "DICT_5X5_100")
    b = cv2.aruco.CharucoBoard((6, 4), 0.04, 0.03, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    assert np.allclose(t.points, b.getChessboardCorners(), atol=1e-7)
    assert t.extra["dictionary"] == "DICT_5X5_100" and t.extra["squares_x"] == 6


def test_circle_grid_and_round_trip():
    t = targets.circle_grid(4, 3, 0.02, 0.005)
    assert t.kind == "circles" and t.extra["radius"] == 0.005 and len(t.ids) == 12
    obs = Observations((640, 480), {t.name: t},
                       [View("a.png", t.name, np.array([0, 5]), np.array([[1.0, 2.0], [3.0, 4.0]]),
                             np.array([np.eye(2) * 0.01, [[0.02, 0.001], [0.001, 0.03]]]))])
    back = parse(to_dict(obs))
    assert back.targets[t.name].extra["radius"] == 0.005
    assert np.allclose(back.views[0].cov_px, obs.views[0].cov_px)


def test_coded_groups_geometry():
    from raycal.targets.coded import CODES, TRIPLES, coded_group_points
    assert len(CODES) == 2 * len(TRIPLES) == 10
    for code in CODES:
        q = coded_group_points(code, 0.05)
        tri, d = q[:3], q[3]
        T = np.array([tri[0] - tri[2], tri[1] - tri[2]]).T
        l1, l2 = np.linalg.solve(T, d - tri[2])
        assert np.allclose([l1, l2, 1 - l1 - l2], TRIPLES[code // 2])
        a, b = tri[1] - tri[0], tri[2] - tri[0]
        assert np.sign(a[0] * b[1] - a[1] * b[0]) == (1 if code % 2 == 0 else -1)
    # codes are separated in every weight
    diff = np.abs(TRIPLES[:, None] - TRIPLES[None]).max(-1) + np.eye(len(TRIPLES))
    assert diff.min() >= 0.08 - 1e-12


def test_stand_target():
    st = targets.stand_target(np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [0, 1, 1]],
                              [(2, [0, 0, 0.5], [1, 0, 0], [0, 0, 1], 0.1)])
    assert st.kind == "points" and len(st.ids) == 7 and st.extra["groups"][0]["ids"] == [3, 4, 5, 6]
    assert not st.planar


@pytest.mark.parametrize("call", [
    lambda: targets.chessboard(1, 6, 0.02),
    lambda: targets.chessboard(9, 6, -1),
    lambda: targets.charuco(5, 4, 0.04, 0.05),
    lambda: targets.charuco(5, 4, 0.04, 0.03, "DICT_NOPE"),
    lambda: targets.circle_grid(4, 3, 0.02, 0.011),
    lambda: targets.stand_target(None, [(99, [0, 0, 0], [1, 0, 0], [0, 1, 0], 0.1)]),
    lambda: targets.stand_target(None, [(1, [0, 0, 0], [1, 0, 0], [1, 0, 0], 0.1)]),
])
def test_bad_input(call):
    with pytest.raises(InputError):
        call()
