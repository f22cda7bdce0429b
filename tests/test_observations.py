"""raycal-observations/1: round trip, and one clear error per kind of malformed input."""
from __future__ import annotations

import json

import numpy as np
import pytest

from raycal import observations as ob
from raycal.errors import InputError


def _good():
    t = ob.chessboard_target(3, 2, 0.025)
    return {"format": "raycal-observations/1", "image_size": [640, 480], "units": "m",
            "source": "test", "targets": {"board": {"kind": "chessboard", "spacing": 0.025,
                                                    "ids": t.ids.tolist(), "points": t.points.tolist()}},
            "views": [{"image": "a.png", "target": "board", "ids": [0, 1, 2],
                       "pixels": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.5]], "sigma_px": [0.1, 0.2, 0.1]},
                      {"image": "b.png", "target": "board", "ids": [3, 4],
                       "pixels": [[1.0, 2.0], [3.0, 4.0]], "cov_px": [[0.01, 0.002, 0.02], [0.01, 0, 0.01]]}]}


def test_chessboard_ids_and_points():
    t = ob.chessboard_target(9, 6, 0.025)
    assert len(t.ids) == 54
    k = 2 * 9 + 5
    np.testing.assert_allclose(t.points[k], [5 * 0.025, 2 * 0.025, 0.0])
    assert t.planar


def test_roundtrip(tmp_path):
    p = tmp_path / "o.json"
    p.write_text(json.dumps(_good()))
    o = ob.load(p)
    assert o.n_points == 5 and o.image_size == (640, 480)
    np.testing.assert_allclose(o.views[0].cov_px[1], 0.04 * np.eye(2))
    np.testing.assert_allclose(o.views[1].cov_px[0], [[0.01, 0.002], [0.002, 0.02]])
    np.testing.assert_allclose(o.object_points(o.views[1])[1], [0.025, 0.025, 0])
    ob.save(o, tmp_path / "o2.json")
    o2 = ob.load(tmp_path / "o2.json")
    for v, v2 in zip(o.views, o2.views):
        assert np.array_equal(v.pixels, v2.pixels) and np.array_equal(v.ids, v2.ids)
        np.testing.assert_allclose(v.cov_px, v2.cov_px, rtol=1e-15)


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.update(format="raycal-observations/2"), "'format'"),
    (lambda d: d.update(image_size=[640]), "'image_size'"),
    (lambda d: d["views"][0].update(target="nope"), "views[0].target"),
    (lambda d: d["views"][0].update(pixels=[[1, 2], [3, 4]]), "views[0]"),
    (lambda d: d["views"][0]["pixels"].__setitem__(0, [float("nan"), 1.0]), "views[0].pixels"),
    (lambda d: d["views"][1].update(ids=[3, 99]), "views[1].ids"),
    (lambda d: d["views"][0].update(sigma_px=[0.1, -1, 0.1]), "sigma_px"),
    (lambda d: d["views"][1].update(cov_px=[[0.01, 0.5, 0.01], [0.01, 0, 0.01]]), "cov_px"),
    (lambda d: d["targets"]["board"].update(kind="hexagons"), "targets.board.kind"),
    (lambda d: d["targets"]["board"]["ids"].__setitem__(1, 0), "duplicates"),
])
def test_malformed_files_name_the_field(tmp_path, mutate, needle):
    d = _good()
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d).replace("NaN", "NaN"))
    with pytest.raises(InputError) as e:
        ob.load(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_truncated_and_missing(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(json.dumps(_good())[:-40])
    with pytest.raises(InputError, match="not valid JSON"):
        ob.load(p)
    with pytest.raises(InputError, match="cannot read"):
        ob.load(tmp_path / "missing.json")


def test_target_spec():
    assert ob.parse_target_spec("chessboard:9x6:0.025") == ("chessboard", 9, 6, 0.025)
    for bad in ("chessboard:9x6", "board:9x6:0.1", "chessboard:9by6:0.1", "chessboard:9x6:-1"):
        with pytest.raises(InputError, match="--target"):
            ob.parse_target_spec(bad)


def test_real_files_load(real_data):
    files = sorted(real_data.rglob("*.obs.json"))
    assert len(files) == 4                       # the four OCamCalib cameras' corner sets
    for p in files:
        o = ob.load(p)
        assert o.n_points > 0 and len(o.views) > 0
