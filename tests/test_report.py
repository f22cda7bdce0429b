"""``raycal report`` on the OpenCV sample images (tests/data/real/opencv_samples, left01–05 to
calibrate, left06 held out): one self-contained HTML file whose every figure is present and
non-blank (the inline PNGs decoded and checked), rendered by headless Chromium where installed;
the next-view advice checked against a simulation (the predicted covariance after one more view
is the covariance a recalibration with that view gets); ``--diff`` of two models."""
from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import cli_env

import raycal

SECTIONS = ("Residual vectors over the image", "Residual histogram and per-view RMS",
            "Coverage map", "Projection-uncertainty map", "Distortion map", "Rejected points",
            "Which views next")


def run_cli(*args, cwd):
    r = subprocess.run([sys.executable, "-m", "raycal.cli.main", *map(str, args)], cwd=cwd,
                       env=cli_env(), capture_output=True, text=True)
    return r


@pytest.fixture(scope="module")
def opencv_report(real_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    imgs = sorted((real_data / "opencv_samples").glob("left0*.jpg"))
    assert len(imgs) == 6
    for args in (["detect", *imgs[:5], "--target", "chessboard:9x6:0.025", "-o", "train.json"],
                 ["detect", imgs[5], "--target", "chessboard:9x6:0.025", "-o", "test.json"],
                 ["calibrate", "train.json", "--model", "pinhole", "-o", "pinhole.json"]):
        r = run_cli(*args, "--json", cwd=d)
        assert r.returncode == 0, r.stderr
    r = run_cli("report", "pinhole.json", "train.json", "test.json", "-o", "report.html", "--json",
                cwd=d)
    assert r.returncode == 0, r.stderr
    return d, json.loads(r.stdout)


def _pngs(text):
    return re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)


def test_report_holds_every_figure_inline_and_non_blank(opencv_report):
    d, out = opencv_report
    assert out == {"path": "report.html", "figures": len(SECTIONS)}
    text = (d / "report.html").read_text()
    # self-contained: no network, no side files, no scripts
    assert not re.search(r'(src|href)="(?!data:)', text) and "<script" not in text
    imgs = _pngs(text)
    assert [a for a, _ in imgs] == list(SECTIONS)
    for title, b64 in imgs:
        im = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert im is not None and im.shape[0] > 200 and im.shape[1] > 300, title
        grey = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(float)
        inked = np.mean(grey < 200)
        colour = np.mean(im.max(-1).astype(int) - im.min(-1) > 60)   # plotted data, not just axes
        assert grey.std() > 20 and inked > 0.02 and colour > 0.002, \
            f"{title}: figure looks blank (std {grey.std():.1f}, inked {inked:.3f}, " \
            f"colour {colour:.4f})"
    # the summary: robust RMS of the sample set (OpenCV's own calibration.cpp reports 0.39 px
    # over all 13 left images, left_intrinsics.yml; five clean views fit better) and held-out RMS
    s = re.search(r"RMS, robust: inliers \(px per point\)</td><td>([0-9.]+)", text)
    h = re.search(r"held-out RMS, test file \(px per point\)</td><td>([0-9.]+)", text)
    assert s and h
    assert 0.05 < float(s.group(1)) < 0.39 and 0.05 < float(h.group(1)) < 1.0
    for name in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
        assert re.search(rf"<td>{name}</td><td>[-0-9.e]+</td><td>[0-9.e-]+</td>", text), name


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def test_chromium_renders_the_report(opencv_report, tmp_path):
    chrome = _chromium()
    if chrome is None:
        pytest.skip("no chromium on this machine (Debian: apt-get install chromium, which "
                    ".ci/run does where apt is available)")
    d, _ = opencv_report
    text = (d / "report.html").read_text()
    # the test (not the report) adds a script that lists, for each figure, what Chromium
    # decoded and where it laid it out; the screenshot is then checked figure by figure
    probe = ("<script>window.onload=function(){var o=[];for(const i of document.images){"
             "var r=i.getBoundingClientRect();o.push([i.alt,i.naturalWidth,i.naturalHeight,"
             "Math.round(r.left),Math.round(r.top+window.scrollY),Math.round(r.width),"
             "Math.round(r.height)].join(';'));}"
             "var p=document.createElement('pre');p.id='probe';"
             "p.textContent=document.body.scrollHeight+'|'+o.join('|');"
             "document.body.appendChild(p);}</script></body>")
    page = tmp_path / "probe.html"
    page.write_text(text.replace("</body>", probe))
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             "--force-device-scale-factor=1", "--virtual-time-budget=5000"]
    r = subprocess.run([chrome, *flags, "--window-size=1200,8000", "--dump-dom", page.as_uri()],
                       capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="probe">([^<]*)</pre>', r.stdout)
    assert m, f"chromium did not run the probe: {r.stderr[-500:]}"
    height, *figs = m.group(1).split("|")
    figs = [f.split(";") for f in figs]
    assert [f[0] for f in figs] == list(SECTIONS)
    shot = tmp_path / "report.png"
    r = subprocess.run([chrome, *flags, f"--window-size=1200,{int(height) + 20}",
                        f"--screenshot={shot}", (d / "report.html").as_uri()],
                       capture_output=True, text=True, timeout=120)
    im = cv2.imread(str(shot))
    assert im is not None, r.stderr[-500:]
    for title, nw, nh, x, y, w, h in figs:
        assert int(nw) > 300 and int(nh) > 200, f"chromium decoded {title} as {nw}x{nh}"
        crop = im[int(y):int(y) + int(h), int(x):int(x) + int(w)]
        assert crop.shape[0] > 150 and crop.shape[1] > 250, f"{title} laid out as {w}x{h}"
        grey = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY).astype(float)
        colour = np.mean(crop.max(-1).astype(int) - crop.min(-1) > 60)
        assert grey.std() > 20 and colour > 0.002, f"{title} is blank on the screenshot"
    shutil.copy(shot, d / "report.png")


def test_next_view_prediction_matches_a_recalibration(tmp_path):
    """Simulated pinhole camera, six boards in the left half of the image: the report's
    predicted mean projection σ after adding its best candidate view must match the σ of the
    calibration that really adds that view (same noise), and beat its worst candidate's."""
    from raycal.analysis import report
    from raycal.calibrate import calibrate
    from raycal.geometry import so3
    from raycal.observations import Observations, View, chessboard_target
    rng = np.random.default_rng(7)
    truth = raycal.from_opencv([[800.0, 0, 639.5], [0, 800.0, 399.5], [0, 0, 1]],
                               [-0.25, 0.08, 0, 0, 0], (1280, 800))
    board = chessboard_target(9, 6, 0.04)
    noise = 0.2

    def view(R, t, name):
        q = truth.project(board.points @ R.T + t) + rng.normal(0, noise, (len(board.points), 2))
        return View(name, "board", board.ids.copy(), q)

    views = []
    for k in range(6):
        R = so3.exp(rng.normal(0, 0.35, 3))
        t = np.array([-0.35 + rng.uniform(-0.05, 0.05), rng.uniform(-0.25, 0.05), 1.0])
        views.append(view(R, t, f"v{k}"))
    obs = Observations((1280, 800), {"board": board}, views)
    model = calibrate(obs, "pinhole").model
    data = report.collect(model, obs, step=40)
    nxt = data["next"]
    best, worst = nxt["candidates"][0], nxt["candidates"][-1]
    assert best["mean_sigma_px"] < nxt["now_mean_sigma_px"]
    # the boards cover the left half: the most informative placement is on the right
    assert best["region"][0] == 2

    # recalibrate with the best candidate's board placement, observed by the true camera
    axis, sgn = {"facing": (None, 0), "tilted about x +": ((1, 0, 0), 1),
                 "tilted about x −": ((1, 0, 0), -1), "tilted about y +": ((0, 1, 0), 1),
                 "tilted about y −": ((0, 1, 0), -1)}[best["tilt"]]
    R, t = report.board_pose(model, board.points, best["centre_px"], nxt["distance_m"], axis,
                              sgn * np.radians(report.TILT_DEG))
    obs2 = Observations((1280, 800), {"board": board}, views + [view(R, t, "new")])
    m2 = calibrate(obs2, "pinhole").model
    xs, ys, Jq = report.grid_jacobians(m2, 40)
    after = np.nanmean(report.sigma_map(Jq, m2.covariance, (len(ys), len(xs))))
    # first-order prediction vs the recalibration's own covariance (re-estimated sigma0 and
    # linearisation point differ): within 25 %
    assert after == pytest.approx(best["mean_sigma_px"], rel=0.25)
    assert best["mean_sigma_px"] < worst["mean_sigma_px"]


def test_report_diff_of_two_models(tmp_path):
    a = raycal.from_opencv([[800.0, 0, 639.5], [0, 800.0, 399.5], [0, 0, 1]],
                           [-0.25, 0.08, 0, 0, 0], (1280, 800))
    b = raycal.from_opencv([[800.0, 0, 640.5], [0, 800.0, 399.5], [0, 0, 1]],
                           [-0.25, 0.08, 0, 0, 0], (1280, 800))
    raycal.save(a, tmp_path / "a.json")
    raycal.save(b, tmp_path / "b.json")
    r = run_cli("report", "a.json", "b.json", "--diff", "-o", "diff.html", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"path": "diff.html", "figures": 3}
    text = (tmp_path / "diff.html").read_text()
    assert len(_pngs(text)) == 3
    # B is A with the principal point 1 px to the right: every ray of A lands 1 px off in B
    m = re.search(r"reprojection mean / max \(px\)</td><td>([0-9.]+) / ([0-9.]+)", text)
    assert m and float(m.group(1)) == pytest.approx(1.0, abs=1e-3)
    assert float(m.group(2)) == pytest.approx(1.0, abs=1e-3)
    r = run_cli("report", "a.json", "-o", "x.html", cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.html").exists()
