"""``raycal simulate``: contract outputs, files, determinism, bad input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import raycal
from raycal import observations as obsio
from raycal.cli.main import main
from raycal.geometry import so3
from conftest import cli_env

ROOT = Path(__file__).resolve().parents[1]


def _run(args):
    env = cli_env()
    return subprocess.run([sys.executable, "-m", "raycal"] + args, capture_output=True, text=True,
                          env=env, cwd=ROOT)


def test_simulate_contract(tmp_path):
    out = tmp_path / "sim"
    r = _run(["simulate", "thesis-conic-realistic", "--views", "4", "--noise", "0.1", "--seed", "2",
              "-o", str(out), "--json"])
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["preset"] == "thesis-conic-realistic" and d["views"] == 4
    obs = obsio.load(out / "observations.json")
    assert d["points"] == obs.n_points and len(obs.views) == 4
    m = raycal.load(out / "truth.json")
    assert m.kind == "catadioptric" and not m.central
    truth = json.loads((out / "poses.json").read_text())
    # the truth sidecar reproduces the exact pixels through the saved model; the noisy
    # observations scatter around them with sigma 0.1
    res = []
    for v, tv in zip(obs.views, truth["views"]):
        X = obs.object_points(v) @ so3.exp(np.array(tv["rvec"])).T + np.array(tv["tvec"])
        np.testing.assert_allclose(m.project(X), tv["pixels_exact"], atol=1e-8)
        res.append(v.pixels - np.array(tv["pixels_exact"]))
        np.testing.assert_allclose(v.cov_px[:, 0, 0], 0.01)
    assert 0.07 < np.concatenate(res).std() < 0.13


def test_simulate_deterministic_and_images(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for o in (a, b):
        assert main(["simulate", "thesis-pinhole", "--views", "1", "--seed", "9", "--images", "-o", str(o), "--json"]) == 0
    for f in ("observations.json", "poses.json", "truth.json", "images/view000.png"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    import cv2
    img = cv2.imread(str(a / "images" / "view000.png"), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (768, 1024)
    ok, corners = cv2.findChessboardCornersSB(img, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
    truth = json.loads((a / "poses.json").read_text())["views"][0]
    e = np.linalg.norm(corners.reshape(-1, 2)[:, None] - np.array(truth["pixels_exact"])[None], axis=-1).min(1)
    assert ok and np.median(e) < 0.1
    assert main(["simulate", "thesis-pinhole", "--views", "2", "--seed", "10", "-o", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "observations.json").read_bytes() != (a / "observations.json").read_bytes()


def test_simulate_bad_input(tmp_path):
    r = _run(["simulate", "no-such-preset", "-o", str(tmp_path / "x"), "--json"])
    assert r.returncode == 2 and "unknown preset" in r.stderr and "Traceback" not in r.stderr
    r = _run(["simulate", "thesis-pinhole", "--views", "0", "-o", str(tmp_path / "x")])
    assert r.returncode == 2 and "--views" in r.stderr
    r = _run(["simulate", "thesis-pinhole", "--noise", "-1", "-o", str(tmp_path / "x")])
    assert r.returncode == 2 and "--noise" in r.stderr
    assert not (tmp_path / "x").exists()
    (tmp_path / "f").write_text("")
    r = _run(["simulate", "thesis-pinhole", "-o", str(tmp_path / "f")])
    assert r.returncode == 2


def test_simulate_any_model_file(tmp_path):
    from raycal.sim import presets
    raycal.save(presets.camera("panomorph"), tmp_path / "m.json")
    assert main(["simulate", str(tmp_path / "m.json"), "--views", "2", "-o", str(tmp_path / "s")]) == 0
    m = raycal.load(tmp_path / "s" / "truth.json")
    assert m.kind == "panomorph"
    obs = obsio.load(tmp_path / "s" / "observations.json")
    assert len(obs.views) == 2 and obs.image_size == (2592, 1944)
