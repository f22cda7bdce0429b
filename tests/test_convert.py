"""``raycal convert``: surface and parametric targets, CLI contract and bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest

import raycal
from raycal.calibrate.convert import convert
from raycal.cli.main import main
from raycal.errors import InputError
from raycal.sim import presets


def test_pinhole_to_rational_is_exact():
    src = presets.camera("thesis-pinhole")
    m, r = convert(src, "rational")
    assert r["model"] == "rational" and r["rms_px"] < 1e-6 and r["max_px"] < 1e-5
    np.testing.assert_allclose(m.params[:4], [1200, 1200, 512, 384], atol=1e-5)


def test_surface_round_trip_through_conversion():
    """pinhole → surface (d_d = 42, 8×8 over the thesis square) → pinhole recovers the camera."""
    src = presets.camera("thesis-pinhole")
    s, r = convert(src, "surface", region=(134, 6, 890, 762), spacing=42, control=(8, 8))
    assert s.kind == "surface" and s.config["control"] == [8, 8]
    assert r["rms_px"] < 0.01 and r["max_px"] < 0.05
    p, r2 = convert(s, "pinhole")
    np.testing.assert_allclose(p.params[:4], [1200, 1200, 512, 384], atol=0.05)
    assert r2["rms_px"] < 0.02


def test_cli_contract(tmp_path, capsys):
    raycal.save(presets.camera("thesis-hypercatadioptric"), tmp_path / "h.json")
    rc = main(["convert", str(tmp_path / "h.json"), "--to", "surface", "--spacing", "56",
               "--control", "12x12", "--region", "148,20,876,748", "-o", str(tmp_path / "s.json"),
               "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"model", "rms_px", "max_px"} and out["model"] == "surface"
    assert out["rms_px"] < 0.05
    m = raycal.load(tmp_path / "s.json")
    assert m.config["control"] == [12, 12] and not m.central


@pytest.mark.parametrize("argv, msg", [
    (["--to", "surface", "--region", "1,2,3"], "--region"),
    (["--to", "surface", "--control", "3x9"], "--control"),
    (["--to", "rational", "--spacing", "20"], "--spacing"),
    (["--to", "no-such-model"], "unknown model"),
])
def test_bad_input_exit_2_and_no_output(tmp_path, capsys, argv, msg):
    raycal.save(presets.camera("thesis-pinhole"), tmp_path / "p.json")
    rc = main(["convert", str(tmp_path / "p.json")] + argv + ["-o", str(tmp_path / "o.json")])
    assert rc == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


def test_region_outside_view_is_input_error():
    src = presets.camera("thesis-conic-realistic")
    with pytest.raises(InputError):
        convert(src, "surface", region=(500, 370, 520, 390), spacing=4, control=(4, 4))
