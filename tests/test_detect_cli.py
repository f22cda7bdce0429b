"""``raycal detect``: the CONVENTIONS §3 output, cov_px in the file, clear errors, no partial file."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from conftest import cli_env

ROOT = Path(__file__).resolve().parents[1]


def run(*args):
    env = cli_env()
    return subprocess.run([sys.executable, "-m", "raycal", "detect", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=ROOT)


def test_detect_writes_observations(shared_data, tmp_path):
    from raycal.observations import load
    imgs = sorted((shared_data / "opencv_samples").glob("left0[1-3].jpg"))
    out = tmp_path / "obs.json"
    p = run(*imgs, "--target", "chessboard:9x6:0.025", "-o", out, "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r == {"views": 3, "images": 3, "points": 162}
    obs = load(out)
    assert obs.image_size == (640, 480) and len(obs.views) == 3
    assert obs.has_uncertainty
    assert all(np.all(np.linalg.eigvalsh(v.cov_px) > 0) for v in obs.views)
    raw = json.loads(out.read_text())
    assert "cov_px" in raw["views"][0] and raw["targets"]["board"]["cols"] == 9
    # published-reference sanity: left01's first corner (OpenCV's sample ordering, rot180 here)
    px = obs.views[0].pixels[obs.views[0].ids == 0][0]
    assert np.linalg.norm(px - [244.4, 94.1]) < 0.5


def test_errors_exit_2_and_no_file(shared_data, tmp_path):
    img = shared_data / "opencv_samples" / "left01.jpg"
    out = tmp_path / "o.json"
    p = run(img, "--target", "chessboard:8x6:0.025", "-o", out, "--json")
    assert p.returncode == 2 and not out.exists()
    assert "9x6" in p.stderr and "Traceback" not in p.stderr          # says what the board is
    bad = tmp_path / "x.jpg"
    bad.write_text("not an image")
    p = run(img, bad, "--target", "chessboard:9x6:0.025", "-o", out)
    assert p.returncode == 2 and not out.exists() and "x.jpg" in p.stderr
    p = run(tmp_path / "missing.jpg", "--target", "chessboard:9x6:0.025", "-o", out)
    assert p.returncode == 2 and "not found" in p.stderr
    p = run(img, "--target", "chessboard:nine:0.025", "-o", out)
    assert p.returncode == 2 and "--target" in p.stderr
    blank = tmp_path / "blank.png"
    import cv2
    cv2.imwrite(str(blank), np.full((100, 120), 200, np.uint8))
    p = run(blank, "--target", "chessboard:9x6:0.025", "-o", out)
    assert p.returncode == 2 and "no chessboard" in p.stderr and not out.exists()
