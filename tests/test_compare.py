"""``raycal compare`` and raycal.analysis.compare against hand-computed differences."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import raycal
from raycal.analysis.compare import compare, compare_fields
from raycal.errors import InputError
from raycal.models import registry
from raycal.sim import presets
from conftest import cli_env

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("pixels", "mean_deg", "std_deg", "p95_deg", "max_deg", "mean_mm", "max_mm", "mean_px", "max_px")


def _pin(fx, cx=512.0):
    return registry.get("pinhole")([fx, fx, cx, 384.0, 0, 0, 0, 0, 0], (1024, 768))


def test_identical_models_zero():
    m = presets.camera("thesis-hypercatadioptric")
    r = compare(m, m, grid=40)
    assert r["pixels"] == 40 * 30
    assert r["max_deg"] == 0 and r["max_mm"] < 1e-9 and r["max_px"] < 1e-9


def test_shifted_principal_point_matches_closed_form():
    A, B = _pin(1200.0), _pin(1200.0, cx=513.0)
    f = compare_fields(A, B, distance=10.0, grid=64)
    q = f["pixels"]
    # B sees A's 10 m point 1 px to the right everywhere
    np.testing.assert_allclose(f["reproj_px"], 1.0, atol=1e-9)
    dA = np.stack([(q[:, 0] - 512) / 1200, (q[:, 1] - 384) / 1200, np.ones(len(q))], -1)
    dB = np.stack([(q[:, 0] - 513) / 1200, (q[:, 1] - 384) / 1200, np.ones(len(q))], -1)
    dA /= np.linalg.norm(dA, axis=-1, keepdims=True); dB /= np.linalg.norm(dB, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(dA * dB, -1), -1, 1)))
    np.testing.assert_allclose(f["angle_deg"], ang, atol=1e-6)
    # central models: the distance at 10 m is 10 m · sin(angle)
    np.testing.assert_allclose(f["dist_mm"], 1e4 * np.sin(np.radians(f["angle_deg"])), rtol=1e-9, atol=1e-9)


def test_noncentral_offset_distance():
    """A pure 1 mm translation of the origin: angle 0, distance 1 mm (perpendicular part)."""
    m = presets.camera("thesis-pinhole")
    from raycal.sim.mirrors import Catadioptric
    cfg = dict(presets.camera("thesis-hypercatadioptric").config)
    A = Catadioptric((), (1024, 768), config=cfg)
    cfg2 = dict(cfg); cfg2["origin"] = [0.001, 0.0, 0.0]
    B = Catadioptric((), (1024, 768), config=cfg2)
    f = compare_fields(A, B, grid=24)
    assert f["angle_deg"].max() < 1e-9
    d = A.backproject(f["pixels"])[:, :3]
    np.testing.assert_allclose(f["dist_mm"], np.linalg.norm(np.cross(d, [1.0, 0, 0]), axis=-1), atol=1e-6)


def test_size_mismatch_and_cli(tmp_path):
    with pytest.raises(InputError):
        compare(_pin(1200.0), registry.get("pinhole")([1200.0, 1200.0, 640, 360, 0, 0, 0, 0, 0], (1280, 720)))
    raycal.save(presets.camera("thesis-mpc"), tmp_path / "a.json")
    raycal.save(presets.camera("thesis-mpc-blobs"), tmp_path / "b.json")
    env = cli_env()
    r = subprocess.run([sys.executable, "-m", "raycal", "compare", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
                        "--distance", "5", "--json"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert all(k in d for k in KEYS)
    # the blobs move pixels by at most 8 px in y, exactly 8 px at their centres
    assert 7.0 < d["max_px"] <= 8.0 + 1e-6 and d["mean_px"] > 0.1
    r = subprocess.run([sys.executable, "-m", "raycal", "compare", str(tmp_path / "a.json"), str(tmp_path / "zz.json"),
                        "--json"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr
