"""Start values by parameter role (issue 11): every estimable model fits mild simulated cameras
at 640×480 and 4000×3000 with the principal point 5 % off centre from the same start procedure;
nothing of a class's ``example`` leaks into a start; units in model files and ``raycal info``
come from the same per-parameter metadata."""
from __future__ import annotations

import json

import numpy as np
import pytest

from raycal.calibrate import calibrate
from raycal.calibrate.init import fit_model_to_rays, start_values
from raycal.calibrate.synthetic import simulate_views
from raycal.io import modelfile
from raycal.models import registry
from raycal.models.base import ROLES, Param

SIGMA = 0.1                      # px, per coordinate
#: a fit reaching the truth leaves residuals of the noise: per-point RMS σ√2 (a little less, by
#: the degrees of freedom the fit absorbs); 1.5× that is the Done-when limit of issue 11
LIMIT = 1.5 * SIGMA * np.sqrt(2)
SIZES = [(640, 480), (4000, 3000)]
#: registered names that calibrate(obs, name) does not estimate from corners: "surface" is
#: refused (built from another model by `raycal convert`), "free-function" is the layer that
#: "X+ff" puts over a calibrated model X; both are covered by their own tests
NOT_FROM_CORNERS = {"surface", "free-function"}
ESTIMABLE = [n for n in registry.names()
             if registry.get(n).estimable and n not in NOT_FROM_CORNERS]
#: roles perturbed in the truth (the start puts them at their neutral value)
PERTURBED = ("aspect", "skew", "affine", "tilt", "distortion")


def off_centre(w, h):
    """The principal point 5 % of the image size off the image centre."""
    return np.array([(w - 1) / 2 + 0.05 * w, (h - 1) / 2 + 0.05 * h])


def mild_truth(cls, w, h, seed=0):
    """A mild camera of ``cls`` itself (so the class represents it exactly): focal 0.8 W
    (≈ 38° off axis at the image corners), centre 5 % off, mirror shapes 0.25 away from their
    start and each aspect / skew / affine / tilt / distortion parameter set so that alone it
    moves some image point by (0.4 % of the diagonal) / (their number), random signs."""
    rng = np.random.default_rng(seed)
    specs = cls.specs_for()
    c, f = off_centre(w, h), 0.8 * w
    p = start_values(cls, c, f)
    lo, hi = cls(p, (w, h)).bounds()
    for i, s in enumerate(specs):
        if s.role == "mirror":
            p[i] = np.clip(s.start - 0.25, lo[i] + 0.05, hi[i] - 0.05)
    m0 = cls(p, (w, h))
    g = np.stack(np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 7)), -1).reshape(-1, 2)
    d = m0.backproject(g)[:, :3]
    _, _, Jt = m0.project(d[np.all(np.isfinite(d), 1)], jacobians=True)
    k = [i for i, s in enumerate(specs) if s.role in PERTURBED]
    amp = 0.004 * np.hypot(w, h) / max(len(k), 1)
    for i in k:
        p[i] += rng.choice([-1.0, 1.0]) * amp / np.nanmax(np.linalg.norm(Jt[:, :, i], axis=1))
    return cls(p, (w, h))


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("name", ESTIMABLE)
def test_every_model_fits_a_mild_camera_to_the_noise(name, size):
    cls = registry.get(name)
    truth = mild_truth(cls, *size)
    obs, _ = simulate_views(truth, n_views=6, cols=8, rows=5, spacing=0.035, sigma_px=SIGMA,
                            seed=7)
    # the default start procedure; the refinement capped at 50 iterations (stricter than the
    # default 200, and keeps the 42 fits fast): a good start reaches the noise well within it
    r = calibrate(obs, name, max_iter=50)
    assert r.n_points >= 0.95 * sum(len(v.pixels) for v in obs.views)
    assert r.rms_px <= LIMIT, (name, size, r.rms_px)


def test_start_takes_nothing_from_the_example(monkeypatch):
    # before roles, tschebycheff at 4000×3000 started at its example's centre (645.3, 482.1)
    # and legendre, fourier, brown-fraser, extended-omni ... likewise
    c, f = off_centre(4000, 3000), 3200.0
    for name in ESTIMABLE:
        cls = registry.get(name)
        p = start_values(cls, c, f)
        monkeypatch.setattr(cls, "example", None)
        assert np.array_equal(start_values(cls, c, f), p), name
        for s, v in zip(cls.specs_for(), p):
            expect = {"focal": s.scale * f, "centre_x": c[0], "centre_y": c[1],
                      "mirror": s.start}.get(s.role, ROLES[s.role][1])
            assert v == expect, (name, s.name, v, expect)


def test_tschebycheff_starts_at_the_measured_centre_at_4000x3000():
    # the ray fit that converts the linear initialisation: the distortion centre it finds must be
    # that of the camera (truth: a mild tschebycheff camera 200, 150 px off the image centre)
    truth = mild_truth(registry.get("tschebycheff"), 4000, 3000)
    g = np.stack(np.meshgrid(np.linspace(100, 3900, 20), np.linspace(100, 2900, 15)), -1).reshape(-1, 2)
    d = truth.backproject(g)[:, :3]
    c0 = off_centre(4000, 3000) + [30.0, -20.0]          # what a linear init might measure
    m, rms = fit_model_to_rays(type(truth), (4000, 3000), g, d, centre=c0, focal=3150.0)
    assert rms < 1e-3
    xh, yh = m.param_dict()["xh"], m.param_dict()["yh"]
    assert np.hypot(xh - truth.param_dict()["xh"], yh - truth.param_dict()["yh"]) < 0.5


def test_units_in_model_files(tmp_path):
    # before roles every parameter but fx fy cx cy f was written as "1"
    expect = {"rational-tilted": {"tau_x": "rad", "tau_y": "rad", "k1": "1", "fx": "px"},
              "mei": {"s": "px", "xi": "1", "cx": "px"},
              "brown-fraser": {"Cy": "px", "xh": "px", "yh": "px", "Sxy": "1", "C2": "1"},
              "tschebycheff": {"xh": "px", "P0": "px"},
              "kannala-brandt": {"k1": "rad^-2", "k4": "rad^-8"},
              "scaramuzza": {"p0": "px", "p2": "px", "c": "1"},
              "extended-omni": {"a1": "px", "xo": "px", "a2": "1"},
              "modified-orthogonal": {"c": "px", "B": "px rad^-2", "C": "px rad^-4"}}
    for name, units in expect.items():
        m = registry.get(name).example_model()
        path = tmp_path / f"{name}.json"
        modelfile.save(m, path)
        written = json.loads(path.read_text())["units"]["parameters"]
        assert list(written) == list(m.names())
        for k, u in units.items():
            assert written[k] == u, (name, k, written[k])


def test_info_shows_units_and_roles(tmp_path, capsys):
    from raycal.cli.main import main
    path = tmp_path / "mei.json"
    modelfile.save(registry.get("mei").example_model(), path)
    assert main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["units"]["s"] == "px" and out["roles"]["s"] == "skew"
    assert out["roles"]["xi"] == "mirror" and out["roles"]["fx"] == "focal"


def test_names_for_a_config_without_an_instance(tmp_path):
    for name in registry.names():
        cls = registry.get(name)
        if name == "catadioptric":       # no parameters, a ray-traced simulator without example
            assert cls.names_for() == ()
            continue
        m = cls.example_model()
        assert cls.names_for(m.config) == m.names(), name
        assert [p.name for p in m.specs()] == list(m.names())
    # names that depend on the config: the model file checks them before building the model
    cls = registry.get("legendre")
    names = cls.names_for({"mx": 5, "ny": 2})
    assert len(names) == 3 + 17 + 13 and names != cls.names_for()     # 17 terms, 4 shared in Δy
    m = cls(np.r_[500.0, 320.0, 240.0, np.zeros(len(names) - 3)], (640, 480),
            config={"mx": 5, "ny": 2})
    modelfile.save(m, tmp_path / "l.json")
    assert modelfile.load(tmp_path / "l.json").names() == names


def test_unknown_role_is_refused():
    with pytest.raises(ValueError, match="unknown role"):
        Param("k9", "distorsion", "1")
    with pytest.raises(ValueError, match="declares its start"):
        Param("xi", "mirror", "1")


def test_a_model_without_roles_is_refused_at_import():
    from raycal.models.base import CentralModel
    with pytest.raises(TypeError, match="params_spec"):
        class NamesOnly(CentralModel):      # noqa: F841 — names without roles and units
            param_names = ("f", "cx", "cy")
    with pytest.raises(TypeError, match="_param_specs"):
        class NamesMethod(CentralModel):    # noqa: F841
            def names(self):
                return ("f",)


def test_a_config_probe_without_init_still_names_its_parameters():
    # code that checks a config on an object made by cls.__new__ (running _configure only)
    cls = registry.get("scaramuzza")
    probe = cls.__new__(cls)
    probe.config = cls.full_config({"degree": 6})
    probe._configure()
    assert probe.names() == cls.names_for({"degree": 6}) and probe.names()[-1] == "p6"
