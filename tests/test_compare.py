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


class _Moved:
    """A model's rays moved rigidly, ``X' = R X + t`` (a camera-frame change, nothing else)."""

    def __init__(self, m, R, t):
        self.m, self.R, self.t, self.image_size = m, np.asarray(R), np.asarray(t), m.image_size

    def backproject(self, q):
        L = self.m.backproject(q)
        d = L[:, :3] @ self.R.T
        return np.concatenate([d, L[:, 3:] @ self.R.T + np.cross(self.t, d)], -1)

    def project(self, X):
        return self.m.project((np.asarray(X) - self.t) @ self.R)


def test_alignment_removes_a_frame_rotation_and_translation(tmp_path):
    """B = A in a rotated (2°) and, for the rigid case, shifted (5 mm) frame: unaligned, the
    rays differ by about the rotation; aligned, by nothing (the truth of the construction), and
    the reported motion is the inverse of the one applied."""
    from raycal.geometry import so3
    A = presets.camera("thesis-hypercatadioptric")
    R = so3.exp(np.radians(2.0) * np.array([0.6, -0.8, 0.0]))
    B = _Moved(A, R, np.zeros(3))
    plain = compare(A, B, grid=40)
    assert plain["mean_deg"] > 1.0 and "align" not in plain
    r = compare(A, B, grid=40, align="rotation")
    assert r["mean_deg"] < 1e-8 and r["max_px"] < 1e-6
    assert abs(r["align"]["rotation_deg"] - 2.0) < 1e-8
    np.testing.assert_allclose(np.array(r["align"]["R"]), R.T, atol=1e-10)
    # non-central: a rotation alone leaves the shift; the rigid transform removes both
    t = np.array([0.005, -0.002, 0.001])
    Bt = _Moved(A, R, t)
    assert compare(A, Bt, grid=40, align="rotation")["mean_mm"] > 1.0
    rr = compare(A, Bt, grid=40, align="rigid")
    assert rr["mean_deg"] < 1e-8 and rr["max_mm"] < 1e-6
    np.testing.assert_allclose(rr["align"]["t_m"], -R.T @ t, atol=1e-9)
    with pytest.raises(InputError):
        compare(A, B, align="mirror")


def test_cli_align_reports_the_motion(tmp_path):
    """``raycal compare --align rotation --json``: the contract's keys, figures after the
    motion, and the motion itself; a surface model in its start's rotated frame (the gauge
    the surface calibration keeps) compares with its source to its conversion error only."""
    from raycal.calibrate.surface import ba
    from raycal.geometry import so3
    from raycal.models.surface import SurfaceModel
    A = presets.camera("thesis-fisheye190")
    S0 = SurfaceModel.from_model(A, control=(8, 10))
    R = so3.exp(np.radians(1.0) * np.array([0.0, 0.6, 0.8]))
    S = S0.with_params(ba.transform_lines(S0.ctrl, R, np.zeros(3)).reshape(-1))
    raycal.save(A, tmp_path / "a.json")
    raycal.save(S, tmp_path / "s.json")
    out = {}
    for align in ("none", "rotation"):
        r = subprocess.run([sys.executable, "-m", "raycal", "compare", str(tmp_path / "a.json"),
                            str(tmp_path / "s.json"), "--align", align, "--json"],
                           capture_output=True, text=True, env=cli_env())
        assert r.returncode == 0, r.stderr
        out[align] = json.loads(r.stdout)
        assert all(k in out[align] for k in KEYS)
    assert "align" not in out["none"] and out["none"]["mean_deg"] > 0.5
    conv = compare(A, S0)["mean_deg"]
    assert out["rotation"]["mean_deg"] < conv + 1e-3
    assert abs(out["rotation"]["align"]["rotation_deg"] - 1.0) < 0.01
