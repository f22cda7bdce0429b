"""The bad-input corpus (issue 11, "Input read loosely" / "Files lost or damaged"): every case runs
the real CLI as a subprocess and must give exit status 2, exactly one line on stderr that names
the file/field/option, no traceback, and leave every file in the folder as it was (nothing
written, no input replaced). Plus: target lengths in mm/cm/in are metres after loading, so a board
in mm gives the same poses as the same board in m."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import raycal
from raycal import observations as ob
from raycal.calibrate import calibrate
from raycal.calibrate.synthetic import simulate_views
from raycal.cli.main import main
from raycal.models import registry
from conftest import cli_env


@pytest.fixture(scope="module")
def good() -> dict:
    """A valid observation file (pinhole camera, 5 views of an 8x6 board, 30 mm squares)."""
    truth = registry.get("pinhole").example_model()
    obs, _ = simulate_views(truth, n_views=5, cols=8, rows=6, spacing=0.03, sigma_px=0.1, seed=7)
    return ob.to_dict(obs)


def _run(args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "raycal"] + [str(a) for a in args],
                          capture_output=True, text=True, env=env or cli_env(), cwd=cwd, timeout=300)


def _snapshot(folder: Path) -> dict:
    """Every file (content, mode) and folder below ``folder``."""
    return {p.relative_to(folder): (p.read_bytes() if p.is_file() else None, p.stat().st_mode)
            for p in sorted(folder.rglob("*"))}


def _refused(r, needles=()):
    """Exit 2, nothing on stdout, one line on stderr holding every needle, no traceback."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _set(path, value):
    """``d -> None`` that sets ``d[path[0]][path[1]]... = value``."""
    def f(d):
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return f


BAD_FILES = [
    # (case, mutation of a valid file, text the message must hold)
    ("units-unknown", _set(["units"], "furlong"), "'units'"),
    ("units-not-string", _set(["units"], 1), "'units'"),
    ("pixel-string", _set(["views", 1, "pixels", 2, 0], "12.5"), "views[1].pixels[2]"),
    ("pixel-bool", _set(["views", 0, "pixels", 0, 1], True), "views[0].pixels[0]"),
    ("pixel-null", _set(["views", 0, "pixels", 3], [None, 1.0]), "views[0].pixels[3]"),
    ("pixel-overflow", _set(["views", 0, "pixels", 0, 0], 10 ** 400), "views[0].pixels"),
    ("point-overflow", _set(["targets", "board", "points", 1, 0], 10 ** 400), "targets.board.points"),
    ("id-huge", _set(["views", 0, "ids", 0], 10 ** 30), "views[0].ids[0]"),
    ("id-negative", _set(["targets", "board", "ids", 0], -1), "targets.board.ids[0]"),
    ("id-fraction", _set(["views", 0, "ids", 1], 1.5), "views[0].ids[1]"),
    ("id-integral-float", _set(["views", 0, "ids", 1], 1.0), "views[0].ids[1]"),
    ("id-string", _set(["views", 0, "ids", 1], "1"), "views[0].ids[1]"),
    ("id-bool", _set(["targets", "board", "ids", 1], True), "targets.board.ids[1]"),
    ("sigma-and-cov", lambda d: d["views"][2].update(
        sigma_px=[0.1] * len(d["views"][2]["ids"]),
        cov_px=[[0.01, 0.0, 0.01]] * len(d["views"][2]["ids"])), "views[2]"),
    ("unknown-target", _set(["views", 3, "target"], "other"), "views[3].target"),
    ("duplicate-view-ids", lambda d: d["views"][0]["ids"].__setitem__(1, d["views"][0]["ids"][0]),
     "views[0].ids"),
    ("duplicate-target-ids", _set(["targets", "board", "ids", 1], 0), "targets.board.ids"),
    ("image-size-bool", _set(["image_size", 0], True), "'image_size'"),
    ("image-not-string", _set(["views", 0, "image"], 5), "views[0].image"),
    ("spacing-string", _set(["targets", "board", "spacing"], "0.03"), "targets.board.spacing"),
]


@pytest.mark.parametrize("case, mutate, needle", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_observation_file_is_refused(good, tmp_path, case, mutate, needle):
    d = json.loads(json.dumps(good))
    mutate(d)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    before = _snapshot(tmp_path)
    r = _run(["calibrate", bad, "--model", "pinhole", "-o", tmp_path / "model.json", "--json"], tmp_path)
    _refused(r, [str(bad), needle])
    assert _snapshot(tmp_path) == before


def _square(value):
    """A mutation setting the model's covariance to an n x n array of ``value``."""
    return lambda d: d.update(covariance=[[value] * len(d["parameters"])] * len(d["parameters"]))


BAD_MODELS = [
    ("parameter-overflow", lambda d: d["parameters"].update(fx=10 ** 400), "'fx'"),
    ("parameter-string", lambda d: d["parameters"].update(fx="400"), "'fx'"),
    ("image-size-huge", _set(["image_size", 0], 10 ** 30), "'image_size'"),
    ("covariance-overflow", _square(10 ** 400), "'covariance'"),
    ("covariance-string", _square("1e-6"), "'covariance'"),
    ("covariance-bool", _square(True), "'covariance'"),
]


@pytest.mark.parametrize("case, mutate, needle", BAD_MODELS, ids=[c[0] for c in BAD_MODELS])
def test_bad_model_file_is_refused(tmp_path, case, mutate, needle):
    p = tmp_path / "model.json"
    raycal.save(registry.get("pinhole").example_model(), p)
    d = json.loads(p.read_text())
    mutate(d)
    p.write_text(json.dumps(d))
    before = _snapshot(tmp_path)
    r = _run(["info", p, "--json"], tmp_path)
    _refused(r, [str(p), needle])
    assert _snapshot(tmp_path) == before


@pytest.fixture
def files(good, tmp_path):
    """A folder with a valid observation file, a model file and an image."""
    import cv2
    obs = tmp_path / "obs.json"
    obs.write_text(json.dumps(good))
    model = tmp_path / "model.json"
    raycal.save(registry.get("pinhole").example_model(), model)
    (tmp_path / "sim").mkdir()
    raycal.save(registry.get("pinhole").example_model(), tmp_path / "sim" / "truth.json")
    imgs = tmp_path / "images"
    imgs.mkdir()
    w, h = raycal.load(model).image_size
    cv2.imwrite(str(imgs / "a.png"), np.full((h, w), 128, np.uint8))
    (tmp_path / "broken.png").write_bytes(b"not an image")
    return tmp_path


def _cli_cases(t: Path):
    """(case, argv, needles, extra environment) of refused command lines in folder ``t``."""
    nompl = t / "nompl"
    return [
        ("calibrate-onto-input", ["calibrate", t / "obs.json", "--model", "pinhole", "-o", t / "obs.json"],
         ["-o", "input"], None),
        ("calibrate-onto-input-other-spelling", ["calibrate", "obs.json", "--model", "pinhole",
                                                 "-o", t / "images" / ".." / "obs.json"], ["input"], None),
        ("calibrate-plot-onto-input", ["calibrate", "obs.json", "--model", "pinhole", "-o", "m2.json",
                                       "--uncertainty-plot", "obs.json"], ["--uncertainty-plot"], None),
        ("calibrate-plot-is-output", ["calibrate", "obs.json", "--model", "pinhole", "-o", "m2.json",
                                      "--uncertainty-plot", "m2.json"], ["same file"], None),
        ("calibrate-output-is-folder", ["calibrate", "obs.json", "--model", "pinhole", "-o", t / "images"],
         ["-o", "folder"], None),
        ("calibrate-output-unwritable", ["calibrate", "obs.json", "--model", "pinhole",
                                         "-o", t / "obs.json" / "m2.json"], ["-o", "cannot be written"], None),
        ("calibrate-plot-without-matplotlib", ["calibrate", "obs.json", "--model", "pinhole", "-o", "m2.json",
                                               "--uncertainty-plot", "u.png"], ["matplotlib"],
         {"PYTHONPATH": f"{nompl}:{cli_env()['PYTHONPATH']}"}),
        ("calibrate-config-wrong-type", ["calibrate", "obs.json", "--model", "scaramuzza", "-o", "m2.json",
                                         "--config", "degree=x"], ["degree", "integer"], None),
        ("calibrate-config-out-of-range", ["calibrate", "obs.json", "--model", "scaramuzza", "-o", "m2.json",
                                           "--config", "degree=1"], ["--config", "scaramuzza"], None),
        ("calibrate-config-unknown", ["calibrate", "obs.json", "--model", "pinhole", "-o", "m2.json",
                                      "--config", "degree=4"], ["--config", "degree"], None),
        ("calibrate-config-with-auto", ["calibrate", "obs.json", "--model", "auto", "-o", "m2.json",
                                        "--config", "degree=4"], ["--config", "auto"], None),
        ("calibrate-usage", ["calibrate", "obs.json"], ["--model"], None),
        ("detect-onto-image", ["detect", t / "images" / "a.png", "--target", "chessboard:9x6:0.025",
                               "-o", t / "images" / "a.png"], ["input"], None),
        ("convert-onto-input", ["convert", "model.json", "--to", "rational", "-o", "model.json"],
         ["input"], None),
        ("undistort-into-input-folder", ["undistort", "model.json", t / "images" / "a.png",
                                         "-o", t / "images"], ["a.png", "overwrite"], None),
        ("undistort-bad-second-image", ["undistort", "model.json", t / "images" / "a.png", t / "broken.png",
                                        "-o", t / "out"], ["broken.png"], None),
        ("simulate-onto-input-model", ["simulate", t / "sim" / "truth.json", "--views", "3", "-o", t / "sim"],
         ["truth.json", "overwrite"], None),
    ]


CASE_NAMES = [c[0] for c in _cli_cases(Path("."))]


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_command_line_is_refused(files, case):
    (_, argv, needles, env), = [c for c in _cli_cases(files) if c[0] == case]
    nompl = files / "nompl" / "matplotlib"
    if env:                          # a matplotlib that cannot be imported, first on the path
        nompl.mkdir(parents=True)
        (nompl / "__init__.py").write_text("raise ImportError('matplotlib absent (test)')\n")
    before = _snapshot(files)
    r = _run(argv + ["--json"], files, cli_env(**env) if env else None)
    _refused(r, needles)
    assert _snapshot(files) == before


def test_internal_error_is_one_line_exit_1(monkeypatch, capsys):
    """A bug (an unexpected exception) is not bad input: exit 1, one line naming it as an internal
    error; the traceback only with --debug."""
    import raycal.cli.info as info

    def boom(args):
        raise KeyError("no_such_key")
    monkeypatch.setattr(info, "run", boom)
    assert main(["info", "whatever.json"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("raycal info: internal error: KeyError")
    assert main(["--debug", "info", "whatever.json"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "boom" in err


def _scaled(d: dict, units: str, per_metre: float) -> dict:
    d = json.loads(json.dumps(d))
    d["units"] = units
    t = d["targets"]["board"]
    t["points"] = [[x * per_metre for x in p] for p in t["points"]]
    t["spacing"] = t["spacing"] * per_metre
    return d


def test_board_in_mm_gives_the_poses_of_the_board_in_m(good, tmp_path):
    """The same board written in mm and in m calibrates to the same poses (metres) and the same
    intrinsics: units are applied on load. Before, the mm board gave translations 1000x too large."""
    pm, pmm = tmp_path / "m.json", tmp_path / "mm.json"
    pm.write_text(json.dumps(good))
    pmm.write_text(json.dumps(_scaled(good, "mm", 1000.0)))
    om, omm = ob.load(pm), ob.load(pmm)
    assert omm.units == "m"
    np.testing.assert_allclose(omm.targets["board"].points, om.targets["board"].points, rtol=1e-15, atol=1e-17)
    assert omm.targets["board"].extra["spacing"] == pytest.approx(0.03, rel=1e-15)
    rm, rmm = calibrate(om, "pinhole"), calibrate(omm, "pinhole")
    # both fits start from data equal to rounding (1e-16): the solver's convergence tolerance,
    # not the units, bounds the difference
    np.testing.assert_allclose(rmm.poses[:, 3:], rm.poses[:, 3:], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rmm.poses[:, :3], rm.poses[:, :3], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(rmm.model.params, rm.model.params, rtol=1e-7)


@pytest.mark.parametrize("units, per_metre", [("cm", 100.0), ("in", 1 / 0.0254), ("m", 1.0)])
def test_length_units_are_metres_after_loading(good, tmp_path, units, per_metre):
    p = tmp_path / "o.json"
    p.write_text(json.dumps(_scaled(good, units, per_metre)))
    o = ob.load(p)
    np.testing.assert_allclose(o.targets["board"].points, np.array(good["targets"]["board"]["points"]),
                               rtol=1e-14, atol=1e-16)
    # written back in metres: a round trip does not scale twice
    ob.save(o, tmp_path / "o2.json")
    o2 = ob.load(tmp_path / "o2.json")
    assert o2.units == "m" and np.array_equal(o2.targets["board"].points, o.targets["board"].points)


def test_unspecified_units_are_kept_unscaled(good, tmp_path):
    """'unspecified' (e.g. the OpenCV omnidir tutorial's board) is read as is and written back so."""
    p = tmp_path / "o.json"
    p.write_text(json.dumps(_scaled(good, "unspecified", 5.0)))
    o = ob.load(p)
    assert o.units == "unspecified"
    np.testing.assert_allclose(o.targets["board"].points, 5.0 * np.array(good["targets"]["board"]["points"]))
