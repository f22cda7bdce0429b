"""Import/export of other tools' camera files (issue 15).

* Round trips: every format × every raycal model it holds, export → import gives the same model
  (parameters equal to round-off: 17 significant digits are written; COLMAP's ±0.5 px shift of the
  principal point costs at most one ulp).
* Real consumers: OpenCV reads the exported opencv file with its own cv::FileStorage and projects
  with cv2.projectPoints / cv2.fisheye.projectPoints / cv2.omnidir.projectPoints to 1e-9 px of
  raycal (the maths is identical, so only float64 round-off may differ); ROS image_geometry's
  rectification (cv2.initUndistortRectifyMap with the CameraInfo's K, D, R, P) agrees with raycal's
  rays; Debian's python3-mrcal reads the exported .cameramodel and projects to 1e-6 px; COLMAP
  (pycolmap) reads the exported cameras.txt and projects to 1e-9 px (after its 0.5 px shift).
* The CLI: refusals name the models a format holds (exit 2), --fit reports the conversion error,
  COLMAP's pixel-corner convention, malformed files give one line and exit 2.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import cli_env

import raycal
from raycal.errors import InputError
from raycal.io import formats
from raycal.models import registry

ZERO3 = np.zeros(3)

# raycal models with values typical of real calibrations; variants with the constraints of the
# formats that hold a model only partly (kalibr radtan: k3 = 0, omni: s = 0; basalt ucm/pinhole)
MODELS = {
    "pinhole": ("pinhole", [812.4, 790.3, 641.7, 398.2, -0.291, 0.0864, 6.1e-4, -3.2e-4, -0.0107],
                (1280, 800)),
    "pinhole-k3=0": ("pinhole", [812.4, 790.3, 641.7, 398.2, -0.291, 0.0864, 6.1e-4, -3.2e-4, 0.0],
                     (1280, 800)),
    "pinhole-nodist": ("pinhole", [812.4, 790.3, 641.7, 398.2, 0, 0, 0, 0, 0], (1280, 800)),
    "rational": ("rational", [812.4, 790.3, 641.7, 398.2, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001,
                              0.95, 0.11, -0.002], (1280, 800)),
    "rational-thinprism": ("rational-thinprism",
                           [812.4, 790.3, 641.7, 398.2, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001, 0.95,
                            0.11, -0.002, 1.3e-3, -2.1e-4, -8.7e-4, 1.5e-4], (1280, 800)),
    "rational-tilted": ("rational-tilted",
                        [812.4, 790.3, 641.7, 398.2, 0.6, -0.02, 2.1e-4, -4.4e-4, 0.001, 0.95,
                         0.11, -0.002, 1.3e-3, -2.1e-4, -8.7e-4, 1.5e-4, 0.0121, -0.0083],
                        (1280, 800)),
    "kannala-brandt": ("kannala-brandt", [458.1, 457.6, 641.3, 511.8, 0.0181, -0.0052, 0.00087,
                                          -6.1e-5], (1280, 1024)),
    "mei": ("mei", [1.12, 735.4, 734.9, 0.21, 639.6, 401.3, -0.262, 0.0715, 4.1e-4, -2.7e-4],
            (1280, 800)),
    "mei-s=0": ("mei", [1.12, 735.4, 734.9, 0.0, 639.6, 401.3, -0.262, 0.0715, 4.1e-4, -2.7e-4],
                (1280, 800)),
    "mei-ucm": ("mei", [0.83, 735.4, 734.9, 0.0, 639.6, 401.3, 0, 0, 0, 0], (1280, 800)),
    "double-sphere": ("double-sphere", [156.82, 156.71, 254.93, 256.90, -0.175, 0.591],
                      (512, 512)),
    "eucm": ("eucm", [157.23, 157.16, 254.88, 256.95, 0.601, 1.082], (512, 512)),
}

# which of MODELS each format holds exactly (the module docstrings of raycal.io.formats.*)
HELD = {
    "opencv": ["pinhole", "pinhole-k3=0", "pinhole-nodist", "rational", "rational-thinprism",
               "rational-tilted", "kannala-brandt", "mei", "mei-s=0", "mei-ucm"],
    "ros": ["pinhole", "pinhole-k3=0", "pinhole-nodist", "rational", "kannala-brandt"],
    "kalibr": ["pinhole-k3=0", "pinhole-nodist", "kannala-brandt", "mei-s=0", "mei-ucm",
               "double-sphere", "eucm"],
    "basalt": ["pinhole-nodist", "kannala-brandt", "mei-ucm", "double-sphere", "eucm"],
    "colmap": ["pinhole", "pinhole-k3=0", "pinhole-nodist", "rational", "kannala-brandt", "eucm"],
    "mrcal": ["pinhole", "pinhole-k3=0", "pinhole-nodist", "rational", "rational-thinprism"],
}
SUFFIX = {"opencv": ".yml", "ros": ".yaml", "kalibr": ".yaml", "basalt": ".json",
          "colmap": ".txt", "mrcal": ".cameramodel"}


def make(key):
    kind, p, size = MODELS[key]
    return registry.get(kind)(p, size)


def sample_points(m, n=2000, seed=3, min_z=None):
    """Points 0.3–30 m along the rays of random valid pixels (so inside the model's domain)."""
    rng = np.random.default_rng(seed)
    w, h = m.image_size
    q = rng.uniform([0, 0], [w - 1, h - 1], (4 * n, 2))
    d = m.backproject(q)[:, :3]
    ok = np.all(np.isfinite(d), -1)
    if min_z is not None:
        ok &= d[:, 2] > min_z
    d = d[ok][:n]
    return d * rng.uniform(0.3, 30.0, (len(d), 1))


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "raycal.cli.main", *map(str, args)], cwd=cwd,
                          env=cli_env(), capture_output=True, text=True)


# -- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt,key", [(f, k) for f in formats.FORMATS for k in HELD[f]])
def test_round_trip_is_exact(fmt, key, tmp_path):
    m = make(key)
    assert formats.get(fmt).why_not(m) is None
    path = tmp_path / f"cam{SUFFIX[fmt]}"
    path.write_text(formats.dumps(m, fmt))
    back, guessed = formats.load(path)                 # the format is recognised from the file
    assert guessed == fmt
    assert back.kind == m.kind and back.image_size == m.image_size
    # 17 significant digits round-trip exactly; COLMAP's (cx + 0.5) - 0.5 and basalt's ucm
    # reparametrisation (alpha = xi/(1+xi), f/(1+xi)) cost a few ulps
    exact = fmt not in ("colmap", "basalt")
    tol = 0.0 if exact else 4 * np.finfo(float).eps
    np.testing.assert_allclose(back.params, m.params, rtol=tol, atol=tol * 1e3)


@pytest.mark.parametrize("fmt", formats.FORMATS)
def test_models_a_format_cannot_hold_are_refused(fmt):
    refused = [k for k in MODELS if k not in HELD[fmt]]
    assert refused, "every format misses at least one raycal model"
    for key in refused:
        m = make(key)
        with pytest.raises(InputError, match=f"format {fmt} cannot hold .* holds"):
            formats.dumps(m, fmt)


# -- real consumers ---------------------------------------------------------------------------
def _read_opencv(path):
    """The file as OpenCV reads it (its own FileStorage), independent of raycal's reader."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    D = fs.getNode("distortion_coefficients").mat()
    xi = fs.getNode("xi")
    fish = fs.getNode("fisheye_model")
    size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
    return K, D, (None if xi.empty() else xi.mat()), (not fish.empty() and fish.real() == 1), size


@pytest.mark.parametrize("key", HELD["opencv"])
@pytest.mark.parametrize("ext", [".yml", ".xml"])
def test_opencv_projects_the_exported_file_like_raycal(key, ext, tmp_path):
    m = make(key)
    path = tmp_path / f"cam{ext}"
    path.write_text(formats.dumps(m, "opencv", xml=ext == ".xml"))
    K, D, xi, fisheye, size = _read_opencv(path)
    assert size == m.image_size
    if m.kind == "mei":
        P = sample_points(m)
        ref, _ = cv2.omnidir.projectPoints(P[None], ZERO3, ZERO3, K, float(xi[0, 0]), D)
    elif m.kind == "kannala-brandt":
        assert fisheye
        P = sample_points(m, min_z=0.05)            # cv2.fisheye uses atan(r/z): z > 0 only
        ref, _ = cv2.fisheye.projectPoints(P[None], ZERO3, ZERO3, K, D)
    else:
        assert not fisheye and xi is None
        P = sample_points(m)
        ref, _ = cv2.projectPoints(P, ZERO3, ZERO3, K, D)
    err = np.abs(m.project(P) - ref.reshape(-1, 2)).max()
    # the same formulas evaluated in float64 by two programs: round-off only (1e-9 px, issue 15)
    assert err <= 1e-9, f"{key}: max |raycal - OpenCV| = {err:.3g} px"


@pytest.mark.parametrize("key", ["pinhole", "rational", "kannala-brandt"])
@pytest.mark.parametrize("rect_fov", [None, 70.0])
def test_ros_rectification_matches_image_geometry(key, rect_fov, tmp_path):
    """image_geometry rectifies with cv::initUndistortRectifyMap (cv::fisheye for equidistant)
    from the CameraInfo's K, D, R, P; the map must send each rectified pixel to the raw pixel
    where raycal projects that rectified pixel's ray."""
    import yaml
    m = make(key)
    info = yaml.safe_load(formats.dumps(m, "ros", rect_fov=rect_fov))
    K = np.reshape(info["camera_matrix"]["data"], (3, 3))
    D = np.array(info["distortion_coefficients"]["data"])
    R = np.reshape(info["rectification_matrix"]["data"], (3, 3))
    P = np.reshape(info["projection_matrix"]["data"], (3, 4))
    size = (info["image_width"], info["image_height"])
    if info["distortion_model"] == "equidistant":
        mx, my = cv2.fisheye.initUndistortRectifyMap(K, D, R, P, size, cv2.CV_32FC1)
    else:
        mx, my = cv2.initUndistortRectifyMap(K, D, R, P, size, cv2.CV_32FC1)
    w, h = size
    vs, us = np.mgrid[0:h:37, 0:w:41]
    rays = np.linalg.solve(P[:, :3], np.stack([us.ravel(), vs.ravel(), np.ones(us.size)]))
    uv = m.project(rays.T)
    ok = np.all(np.isfinite(uv), -1) & (uv[:, 0] > 0) & (uv[:, 0] < w - 1) \
        & (uv[:, 1] > 0) & (uv[:, 1] < h - 1)
    assert ok.sum() > 100
    ref = np.stack([mx[vs.ravel(), us.ravel()], my[vs.ravel(), us.ravel()]], -1)
    err = np.abs(uv[ok] - ref[ok]).max()
    # the maps are float32: |coordinate| < 1280 carries ≈ 1.2e-4 px of rounding (2^-13)
    assert err < 2e-4, f"{key}: max |raycal - initUndistortRectifyMap| = {err:.3g} px"
    if rect_fov is None:
        np.testing.assert_array_equal(P[:, :3], K)


MRCAL_PROBE = "import mrcal, numpy; print(mrcal.__version__ if hasattr(mrcal, '__version__') else 'ok')"


def _system_mrcal():
    py = shutil.which("python3", path="/usr/bin")
    if py is None:
        return None
    r = subprocess.run([py, "-c", MRCAL_PROBE], capture_output=True, text=True)
    return py if r.returncode == 0 else None


@pytest.mark.parametrize("key", HELD["mrcal"])
def test_mrcal_reads_and_projects_the_exported_cameramodel(key, tmp_path):
    py = _system_mrcal()
    if py is None:
        pytest.skip("/usr/bin/python3 has no mrcal module (Debian: apt-get install python3-mrcal,"
                    " which .ci/run does where apt is available)")
    m = make(key)
    path = tmp_path / "cam.cameramodel"
    path.write_text(formats.dumps(m, "mrcal"))
    P = sample_points(m, n=500)
    np.save(tmp_path / "P.npy", P)
    script = ("import sys, numpy, mrcal\n"
              "m = mrcal.cameramodel(sys.argv[1])\n"
              "P = numpy.load(sys.argv[2])\n"
              "numpy.save(sys.argv[3], mrcal.project(P, *m.intrinsics()))\n"
              "print(m.intrinsics()[0], m.imagersize().tolist())\n")
    r = subprocess.run([py, "-c", script, path, tmp_path / "P.npy", tmp_path / "q.npy"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lensmodel, imagersize = r.stdout.split(" ", 1)
    assert lensmodel == {"pinhole": "LENSMODEL_OPENCV5", "rational": "LENSMODEL_OPENCV8",
                         "rational-thinprism": "LENSMODEL_OPENCV12"}[m.kind]
    assert json.loads(imagersize) == list(m.image_size)
    err = np.abs(np.load(tmp_path / "q.npy") - m.project(P)).max()
    assert err <= 1e-6, f"{key}: max |raycal - mrcal.project| = {err:.3g} px"   # issue 15


# -- conventions of the formats ---------------------------------------------------------------
def test_colmap_principal_point_is_shifted_to_the_pixel_corner_origin(tmp_path):
    m = make("kannala-brandt")
    line = [ln for ln in formats.dumps(m, "colmap").splitlines() if not ln.startswith("#")][0]
    t = line.split()
    assert t[1] == "OPENCV_FISHEYE" and t[2:4] == ["1280", "1024"]
    assert float(t[6]) == pytest.approx(641.3 + 0.5, abs=1e-12)   # COLMAP pixel centre = +0.5
    assert float(t[7]) == pytest.approx(511.8 + 0.5, abs=1e-12)
    # a hand-written COLMAP line (SIMPLE_RADIAL: f cx cy k) reads with cx - 0.5
    p = tmp_path / "cameras.txt"
    p.write_text("# Camera list\n7 SIMPLE_RADIAL 640 480 500.0 320.0 240.0 -0.1\n")
    back, fmt = formats.load(p)
    assert fmt == "colmap" and back.kind == "pinhole"
    assert back.param_dict() == {"fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5, "k1": -0.1,
                                 "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}


def test_kalibr_parameter_orders(tmp_path):
    import yaml
    ds = yaml.safe_load(formats.dumps(make("double-sphere"), "kalibr"))["cam0"]
    assert ds["camera_model"] == "ds" and ds["distortion_model"] == "none"
    assert ds["intrinsics"] == [-0.175, 0.591, 156.82, 156.71, 254.93, 256.90]  # xi alpha fu fv pu pv
    eu = yaml.safe_load(formats.dumps(make("eucm"), "kalibr"))["cam0"]
    assert eu["intrinsics"] == [0.601, 1.082, 157.23, 157.16, 254.88, 256.95]   # alpha beta fu ...
    om = yaml.safe_load(formats.dumps(make("mei-s=0"), "kalibr"))["cam0"]
    assert om["camera_model"] == "omni" and om["intrinsics"][0] == 1.12          # xi fu fv pu pv
    assert om["distortion_coeffs"] == [-0.262, 0.0715, 4.1e-4, -2.7e-4]


def test_basalt_ucm_is_mei_without_distortion():
    """Basalt's ucm ``fx x/(alpha |X| + (1-alpha) z) + cx`` projects like the exported mei."""
    m = make("mei-ucm")
    c = json.loads(formats.dumps(m, "basalt"))["value0"]["intrinsics"][0]
    assert c["camera_type"] == "ucm"
    q = c["intrinsics"]
    P = sample_points(m, n=300)
    d = np.linalg.norm(P, axis=-1)
    den = q["alpha"] * d + (1 - q["alpha"]) * P[:, 2]
    uv = np.stack([q["fx"] * P[:, 0] / den + q["cx"], q["fy"] * P[:, 1] / den + q["cy"]], -1)
    assert np.abs(uv - m.project(P)).max() < 1e-9


# -- the CLI -----------------------------------------------------------------------------------
def test_cli_refuses_without_fit_and_converts_with_it(tmp_path):
    raycal.save(make("double-sphere"), tmp_path / "ds.json")
    r = run_cli("export", "ds.json", "--format", "ros", "-o", "ci.yaml", cwd=tmp_path)
    assert r.returncode == 2 and not (tmp_path / "ci.yaml").exists()
    assert len(r.stderr.strip().splitlines()) == 1 and "kannala-brandt (equidistant)" in r.stderr
    r = run_cli("export", "ds.json", "--format", "ros", "-o", "ci.yaml", "--fit", "--json",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["format"] == "ros" and out["model"] == "kannala-brandt"
    assert set(out) >= {"format", "path", "model", "fit_max_px"}
    # a 512x512 double-sphere fisheye seen by KB4 over the part of the image both cover: the
    # conversion error is reported, not hidden; KB4 fits DS lenses to well below 0.1 px
    # (Usenko et al. 2018, Table 2: KB4 and DS reach the same reprojection error on TUM-VI)
    assert 0 < out["fit_max_px"] < 0.1
    back, fmt = formats.load(tmp_path / "ci.yaml")
    assert fmt == "ros" and back.kind == "kannala-brandt"
    r = run_cli("export", "ds.json", "--format", "kalibr", "-o", "k.yaml", "--json", cwd=tmp_path)
    assert r.returncode == 0 and json.loads(r.stdout)["fit_max_px"] is None


def test_cli_import_round_trip_and_bad_files(tmp_path):
    raycal.save(make("eucm"), tmp_path / "m.json")
    assert run_cli("export", "m.json", "--format", "basalt", "-o", "calib.json",
                   cwd=tmp_path).returncode == 0
    r = run_cli("import", "calib.json", "-o", "back.json", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"format": "basalt", "model": "eucm", "path": "back.json"}
    np.testing.assert_array_equal(raycal.load(tmp_path / "back.json").params, make("eucm").params)
    bad = {"noformat.txt": "hello\n",
           "kalibr.yaml": "cam0:\n  camera_model: pinhole\n  intrinsics: [1, 2, 3]\n"
                          "  distortion_model: radtan\n  distortion_coeffs: [0, 0, 0, 0]\n"
                          "  resolution: [640, 480]\n",
           "fov.yaml": "cam0:\n  camera_model: pinhole\n  intrinsics: [400, 400, 320, 240]\n"
                       "  distortion_model: fov\n  distortion_coeffs: [0.9]\n"
                       "  resolution: [640, 480]\n",
           "ros.yaml": "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                       "  data: [1, 0, 1, 0, 1, 1, 0, 0, 1]\ndistortion_model: weird\n",
           "cameras.txt": "1 OPENCV 640 480 500 500 320\n"}
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
        r = run_cli("import", name, "-o", "x.json", cwd=tmp_path)
        assert r.returncode == 2, (name, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and name in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "x.json").exists()
    r = run_cli("import", "calib.json", "-o", "calib.json", cwd=tmp_path)
    assert r.returncode == 2 and "input" in r.stderr


def _colmap_camera(tmp_path, text):
    """The camera COLMAP itself reads from a cameras.txt (pycolmap's text reader)."""
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (COLMAP's Python bindings) is "
                                   "not installed; pip install pycolmap")
    d = tmp_path / "sparse"
    d.mkdir(exist_ok=True)
    (d / "cameras.txt").write_text(text)
    (d / "images.txt").write_text("")
    (d / "points3D.txt").write_text("")
    rec = pycolmap.Reconstruction()
    rec.read_text(str(d))
    (cam,) = rec.cameras.values()
    return cam


@pytest.mark.parametrize("key", HELD["colmap"])
def test_colmap_projects_the_exported_cameras_txt_like_raycal(key, tmp_path):
    m = make(key)
    cam = _colmap_camera(tmp_path, formats.dumps(m, "colmap"))
    assert (cam.width, cam.height) == m.image_size
    P = sample_points(m, n=1000, min_z=0.05)          # COLMAP projects points in front only
    q = np.asarray(cam.img_from_cam(P))
    # COLMAP's pixel origin is the corner of the top-left pixel: raycal's pixel + 0.5
    err = np.abs(q - 0.5 - m.project(P)).max()
    assert err <= 1e-9, f"{key}: max |raycal - COLMAP| = {err:.3g} px"


@pytest.mark.parametrize("line", [
    "3 THIN_PRISM_FISHEYE 1280 1024 458.1 457.6 641.8 512.3 0.0181 -0.0052 0 0 0.00087 -6.1e-5 0 0",
    "3 RAD_TAN_THIN_PRISM_FISHEYE 1280 1024 458.1 457.6 641.8 512.3 0.0181 -0.0052 0.00087 "
    "-6.1e-5 0 0 0 0 0 0 0 0",
    "3 SIMPLE_RADIAL 640 480 500.0 320.0 240.0 -0.1",
    "3 FULL_OPENCV 1280 800 812.4 790.3 642.2 398.7 0.6 -0.02 2.1e-4 -4.4e-4 0.001 0.95 0.11 -0.002",
])
def test_colmap_models_read_as_colmap_projects_them(line, tmp_path):
    cam = _colmap_camera(tmp_path, line + "\n")
    (tmp_path / "cameras.txt").write_text(line + "\n")
    m, _ = formats.load(tmp_path / "cameras.txt")
    P = sample_points(m, n=1000, min_z=0.05)
    err = np.abs(np.asarray(cam.img_from_cam(P)) - 0.5 - m.project(P)).max()
    assert err <= 1e-9, f"{line.split()[1]}: max |raycal - COLMAP| = {err:.3g} px"


SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=10_Ny=8_fov_x_deg=170"


def test_mrcal_splined_stereographic_imports_by_conversion_to_the_surface_model(tmp_path):
    """mrcal writes a splined-stereographic .cameramodel; raycal's reading of it projects as
    mrcal does (1e-9 px), and ``raycal import`` converts it to the surface model with the
    conversion error reported — and that report is true (checked against mrcal.project)."""
    py = _system_mrcal()
    if py is None:
        pytest.skip("/usr/bin/python3 has no mrcal module (Debian: apt-get install python3-mrcal,"
                    " which .ci/run does where apt is available)")
    rng = np.random.default_rng(5)
    intr = np.concatenate([[200.0, 205.0, 319.5, 199.5], rng.normal(0, 0.02, 2 * 10 * 8)])
    np.save(tmp_path / "I.npy", intr)
    write = ("import sys, numpy, mrcal\n"
             "m = mrcal.cameramodel(intrinsics=(sys.argv[1], numpy.load(sys.argv[2])),"
             " imagersize=numpy.array([640, 400]))\n"
             "m.write(sys.argv[3])\n")
    r = subprocess.run([py, "-c", write, SPLINED, tmp_path / "I.npy", tmp_path / "sp.cameramodel"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    oracle, fmt = formats.load(tmp_path / "sp.cameramodel")
    assert fmt == "mrcal" and oracle.convert_to == "surface"
    rng2 = np.random.default_rng(6)
    q = rng2.uniform([0, 0], [639, 399], (1500, 2))
    d = oracle.backproject(q)[:, :3]
    ok = np.all(np.isfinite(d), -1)
    assert ok.mean() > 0.95
    P = d[ok] * rng2.uniform(0.5, 20, (ok.sum(), 1))
    np.save(tmp_path / "P.npy", P)
    proj = ("import sys, numpy, mrcal\n"
            "m = mrcal.cameramodel(sys.argv[1])\n"
            "numpy.save(sys.argv[3], mrcal.project(numpy.load(sys.argv[2]), *m.intrinsics()))\n")
    r = subprocess.run([py, "-c", proj, tmp_path / "sp.cameramodel", tmp_path / "P.npy",
                        tmp_path / "q.npy"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ref = np.load(tmp_path / "q.npy")
    assert np.abs(oracle.project(P) - ref).max() <= 1e-9           # the same lens model
    assert np.abs(ref - q[ok]).max() <= 1e-9                       # and its back projection
    r = run_cli("import", "sp.cameramodel", "-o", "sp.json", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["model"] == "surface" and out["converted_from"] == SPLINED
    surf = raycal.load(tmp_path / "sp.json")
    e = np.linalg.norm(surf.project(P) - ref, axis=-1)
    e = e[np.isfinite(e)]
    assert len(e) > 0.9 * len(P)
    # the reported conversion error describes the converted model: its check-grid RMS is the
    # RMS over these independent points to within a factor 2 (both sample the whole image)
    rms = float(np.sqrt(np.mean(e ** 2)))
    assert 0.5 * out["conversion_rms_px"] < rms < 2 * out["conversion_rms_px"]
    assert out["conversion_max_px"] < 0.5                          # a smooth lens: sub-pixel
