"""The theses' simulated cameras as named presets (CONVENTIONS.md §3), each with its source.

``camera(name)`` returns the true camera (a :class:`~raycal.models.base.CameraModel`, ray-traced
ones included); ``simulate(name, ...)`` adds board poses, observations and optionally images;
``names()`` lists the presets. Lengths in metres, pixels in the CONVENTIONS frame (the theses'
principal points are used as given, e.g. ``p = (512, 384)``).

=============================  =============================================================
preset                         reproduces
=============================  =============================================================
thesis-pinhole                 000 Table 4.2.1: 1024×768, f = 6 mm, s = 5 µm (α = 1200 px),
                               p = (512, 384), no distortion
thesis-hypercatadioptric       000 §4.2.1.2: that pinhole + hyperboloid a = 12.5 mm,
                               √(a²+b²) = 20 mm, camera 10 mm beyond the outer focus
                               (non-central); frame = the pinhole's, caustic centre
                               (0, 0, 51.27) mm (thesis: 51.28)
thesis-conic                   000 §4.2.1.3: that pinhole + cone, tip 150 mm along the axis,
                               opening angle α = 120°; the tip maps to x = 512
thesis-conic-realistic         000 §4.2.1.4: as thesis-conic, occluded within 40 px of the
                               centre and invalid beyond 380 px (NaN there)
thesis-fisheye190              000 §5.1.3.1: central equidistant fisheye, 190° across the
                               1024 px width, 1024×768; boards (40 mm squares) on three
                               hemispheres, mean distance ≈ 0.71 m
thesis-conic-catadioptric      000 §5.1.3.2: pinhole 1024×768, f = 2 mm (5 µm pixels assumed:
                               400 px), aligned cone α = 120°, optical centre 200 mm from the
                               tip; boards on rings, mean distance ≈ 0.97 m
thesis-mpc                     001 Table 6.1: perspective MPC, 1280×720, 3.75 µm, 5.2 mm
                               (1387 px); the thesis's HFOV ≈ 45°, VFOV ≈ 24.9° do not
                               match its own sensor and focal length (49.7°, 29.2° here)
thesis-nrc                     001 Table 6.2: fisheye NRC, 1280×960, HFOV ≈ 192°, VFOV ≈ 144°
thesis-mpc-blobs               001 §7.3: thesis-mpc plus a pair of cone-like y-blobs
                               (≈350 px, ≈8 px, cubic in the radial distance)
panomorph                      000 §3.2.1.1 / §6.2: a panomorph-like lens, 182° FOV, elliptical
                               image, not rotationally symmetric, 2592×1944
=============================  =============================================================
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .mirrors import hyperbolic, mirror_camera

PINHOLE_000 = {"kind": "pinhole", "fx": 1200.0, "fy": 1200.0, "cx": 512.0, "cy": 384.0}


def _model(name, params, size, config=None):
    from ..models import registry
    cls = registry.get(name)
    return cls(params, size, config=config)


def _thesis_pinhole():
    return _model("pinhole", [1200.0, 1200.0, 512.0, 384.0, 0, 0, 0, 0, 0], (1024, 768))


def _thesis_hyper():
    a = 0.0125
    b = float(np.sqrt(0.020 ** 2 - a ** 2))
    return hyperbolic(a, b, PINHOLE_000, (1024, 768), camera_offset=0.010)


def _thesis_conic():
    return mirror_camera({"type": "cone", "half_angle": 60.0}, PINHOLE_000, (1024, 768), 0.150)


def _thesis_conic_realistic():
    return mirror_camera({"type": "cone", "half_angle": 60.0}, PINHOLE_000, (1024, 768), 0.150,
                         mask={"centre": [512.0, 384.0], "inner_radius": 40.0, "outer_radius": 380.0})


def _thesis_conic_cata():
    cam = {"kind": "pinhole", "fx": 400.0, "fy": 400.0, "cx": 512.0, "cy": 384.0}
    return mirror_camera({"type": "cone", "half_angle": 60.0}, cam, (1024, 768), 0.200)


def _thesis_fisheye190():
    # equidistant r = f θ with θ = 95° at the left/right image border (x = -0.5, 1023.5)
    f = 512.0 / np.radians(95.0)
    return _model("equidistant", [f, f, 511.5, 383.5], (1024, 768), {"theta_max_deg": 95.0})


MPC_F = 5.2e-3 / 3.75e-6            # 1386.67 px (001 Table 6.1)


def _thesis_mpc():
    # Tschebycheff model (001 Eq 2.21-2.24), the thesis's initial model for perspective
    # cameras; a moderate barrel-like distortion of a few pixels at the border
    p = [MPC_F, 1.0, 643.1, 357.6,
         0.4, -1.5, 0.6, -0.8, 0.9, -6.0, 0.5, -0.7, 0.4, -4.5, 0.3, 0.25, -0.35]
    return _model("tschebycheff", p, (1280, 720), {"degree": 3})


def _thesis_nrc():
    # extended omnidirectional model (001 ch. 3): r = a1 sin φ/(a2 + cos φ) with
    # r(96°) = 640 px (HFOV 192°) and r(72°) = 480 px (VFOV 144°) → a2 = 1.6075, a1 = 967.3,
    # plus small Brown APs
    s96, c96, s72, c72 = np.sin(np.radians(96)), np.cos(np.radians(96)), np.sin(np.radians(72)), np.cos(np.radians(72))
    a2 = (4 / 3 * s72 * c96 - s96 * c72) / (s96 - 4 / 3 * s72)
    a1 = 640.0 * (a2 + c96) / s96
    return _model("extended-omni", [a1, a2, 641.3, 478.2, -0.012, 0.003, -0.0004, 2e-4, -1.5e-4], (1280, 960))


def _thesis_mpc_blobs():
    from .blobs import thesis_pair, wrap
    base = _thesis_mpc()
    return wrap(base, thesis_pair(base.image_size))


def _panomorph():
    from .panomorph import thesis_like
    return thesis_like()


CAMERAS = {
    "panomorph": _panomorph,
    "thesis-fisheye190": _thesis_fisheye190,
    "thesis-mpc": _thesis_mpc,
    "thesis-nrc": _thesis_nrc,
    "thesis-mpc-blobs": _thesis_mpc_blobs,
    "thesis-pinhole": _thesis_pinhole,
    "thesis-hypercatadioptric": _thesis_hyper,
    "thesis-conic": _thesis_conic,
    "thesis-conic-realistic": _thesis_conic_realistic,
    "thesis-conic-catadioptric": _thesis_conic_cata,
}

ALL = ("thesis-pinhole", "thesis-hypercatadioptric", "thesis-conic", "thesis-conic-realistic",
       "thesis-fisheye190", "thesis-conic-catadioptric", "thesis-mpc", "thesis-nrc",
       "thesis-mpc-blobs", "panomorph")


def names() -> list[str]:
    """All preset names of CONVENTIONS.md §3."""
    return list(ALL)


def camera(name: str):
    """The true camera of preset ``name``."""
    if name not in ALL:
        raise InputError(f"unknown preset {name!r}; presets: {', '.join(ALL)}")
    m = CAMERAS[name]()
    m.metadata = dict(m.metadata, preset=name, reproduces=SCENES[name].source.split(";")[0])
    return m


# -- scenes ---------------------------------------------------------------------------------
@dataclass
class Scene:
    """How a preset's boards are laid out: inner corners, square size (m), default view count,
    sphere/ring radii (m) around the camera origin, maximum tilt, and the layout (hemispheres or
    rings; both built by :func:`raycal.sim.poses.balanced`)."""
    cols: int
    rows: int
    spacing: float
    views: int
    radii: tuple
    max_tilt_deg: float = 40.0
    min_visible: float = 1.0
    generator: str = "hemispheres"          # or "rings", "coverage"
    source: str = ""


SCENES = {
    "thesis-pinhole": Scene(9, 6, 0.04, 20, (0.6, 0.8, 1.0), 45.0, 1.0, "hemispheres",
                            "000 Table 4.2.1 camera; boards 9x6 corners, 40 mm"),
    "thesis-hypercatadioptric": Scene(12, 9, 0.04, 50, (0.45, 0.6, 0.75), 35.0, 1.0, "rings",
                                      "000 §4.2.1.2 camera; boards on rings around the mirror"),
    "thesis-conic": Scene(12, 9, 0.04, 60, (0.6, 0.8, 1.0), 35.0, 1.0, "rings",
                          "000 §4.2.1.3 camera; boards on rings"),
    "thesis-conic-realistic": Scene(12, 9, 0.04, 40, (0.6, 0.8, 1.0), 35.0, 1.0, "rings",
                                    "000 §4.2.1.4 camera; boards on rings"),
    # 000 §5.1.3.1 (L2391): 115 planes on three hemispheres, mean distance 713 mm, 40 mm squares
    "thesis-fisheye190": Scene(10, 8, 0.04, 115, (0.5, 0.7, 0.94), 40.0, 1.0, "hemispheres",
                               "000 §5.1.3.1: 115 boards on three hemispheres, 40 mm squares"),
    # 000 §5.1.3.2 (L2418): 87 planes, mean distance 970 mm, 40 mm squares, on rings (L3094)
    "thesis-conic-catadioptric": Scene(15, 11, 0.04, 87, (0.75, 0.97, 1.19), 40.0, 1.0, "rings",
                                       "000 §5.1.3.2: 87 boards on rings, 40 mm squares"),
    # 001 §6: bundle-block calibrations use about 40 images (L1913)
    "thesis-mpc": Scene(11, 8, 0.06, 40, (1.6, 2.0, 2.5), 40.0, 1.0, "hemispheres",
                        "001 Table 6.1 camera; 40 board views (001 L1913)"),
    "thesis-nrc": Scene(11, 8, 0.05, 40, (0.45, 0.6, 0.8), 45.0, 1.0, "hemispheres",
                        "001 Table 6.2 camera; 40 board views"),
    "thesis-mpc-blobs": Scene(11, 8, 0.06, 40, (1.6, 2.0, 2.5), 40.0, 1.0, "hemispheres",
                              "001 §7.3: MPC + blobs; 40 board views"),
    # 000 §6.2 (L3262): 218 images, 50 mm squares, hemispheres at ≈75, 100, 125 cm
    "panomorph": Scene(9, 6, 0.05, 218, (0.75, 1.0, 1.25), 40.0, 1.0, "hemispheres",
                       "000 §6.2: 218 boards on hemispheres at 0.75/1.0/1.25 m, 50 mm squares"),
}

#: the scene for an arbitrary model given to :func:`simulate` instead of a preset name
DEFAULT_SCENE = Scene(9, 6, 0.04, 20, (0.6, 0.8, 1.0), 40.0, 1.0, "hemispheres",
                      "any model; boards 9x6 corners, 40 mm, on three hemispheres")


@dataclass
class SimResult:
    preset: str
    camera: object
    observations: object                 # raycal.observations.Observations
    poses: np.ndarray                    # (V, 6) [rvec | tvec], X_cam = R X_obj + t
    truth: object                        # raycal.sim.observe.Truth
    images: list | None = None
    target: object = None
    noise: object = None
    seed: int = 0


def _imperfect_points(target, board_warp, target_sigma, seed):
    """The imaged points of a warped and/or inaccurately made board (``None``: the nominal
    board). The point errors have their own random stream (seed-derived), so a warp or point
    noise leaves the poses and pixel noise of a seed unchanged."""
    if board_warp is None and not target_sigma:
        return None
    P = np.asarray(target.points, dtype=np.float64).copy()
    if board_warp is not None:
        from ..targets.warp import warp_points
        P = warp_points(P, board_warp)
    if target_sigma:
        if not (np.isfinite(target_sigma) and target_sigma > 0):
            raise InputError("simulate: target_sigma must be a positive length in metres")
        trng = np.random.default_rng([int(seed), 0x7A26])
        P = P + float(target_sigma) * trng.standard_normal(P.shape)
    return P


def scene(name: str) -> Scene:
    camera(name)                          # validates the name
    return SCENES[name]


def simulate(name: str, views: int | None = None, noise=None, seed: int = 0, images: bool = False,
             *, outliers: float = 0.0, partial: float = 0.0, render_kw: dict | None = None,
             scene: str | None = None, board_warp=None, target_sigma: float | None = None,
             board=None) -> SimResult:
    """Simulate preset ``name`` (or any camera model passed instead of a name, with
    :data:`DEFAULT_SCENE`, or with the scene of preset ``scene``): its true camera, ``views``
    boards (default: the thesis's count) placed by the preset's generator, observations with
    optional pixel ``noise`` (σ in px, or ``(σ_major, σ_minor[, θ])`` anisotropic), optional
    outliers/partial views, and with ``images=True`` the rendered images (uint8). Deterministic
    for a given ``seed``.

    Imperfect targets (the observations keep the nominal flat board; the truth sidecar's
    ``extra`` holds the imaged points): ``board_warp = (s_x, s_y)`` metres of paraboloid sag
    (:mod:`raycal.targets.warp`); ``target_sigma`` metres of independent Gaussian error of each
    point coordinate, also written to the target as ``point_sigma`` (the board's stated
    accuracy, which the calibration then models). ``board = (cols, rows, spacing)`` replaces
    the scene's board."""
    from ..observations import chessboard_target
    from . import observe as _obs
    from . import poses as _poses
    if isinstance(name, str):
        cam = camera(name)
        sc = SCENES[name]
    else:                                   # any raycal model as ground truth
        if scene is not None and scene not in SCENES:
            raise InputError(f"simulate: unknown scene {scene!r}; choose a preset name")
        cam, sc = name, (DEFAULT_SCENE if scene is None else SCENES[scene])
        name = cam.kind
    n = int(views if views is not None else sc.views)
    if n < 1:
        raise InputError("simulate: --views must be at least 1")
    cols, rows, spacing = (sc.cols, sc.rows, sc.spacing) if board is None else board
    target = chessboard_target(int(cols), int(rows), float(spacing))
    rng = np.random.default_rng(seed)
    pose_seed = int(rng.integers(2 ** 31))
    obs_seed = int(rng.integers(2 ** 31))
    true_points = _imperfect_points(target, board_warp, target_sigma, seed)
    if target_sigma:
        target.extra["point_sigma"] = float(target_sigma)
    # a third of the boards fully visible anywhere in the view, the rest aimed at the
    # least-covered pixels (≥ 30 % visible) so the whole image gets covered (000 L3090);
    # for ring-shaped catadioptric images this puts the boards on rings (000 L3094)
    P = _poses.balanced(cam, target, n, sc.radii, first=0.3, edge_visible=0.3,
                        max_tilt_deg=sc.max_tilt_deg, min_visible=sc.min_visible, seed=pose_seed)
    names_ = [f"view{v:03d}.png" for v in range(len(P))]
    obs, truth = _obs.observe(cam, target, P, noise=noise, outliers=outliers, partial=partial,
                              seed=obs_seed, image_names=names_,
                              source=f"raycal simulate {name} (seed {seed}; {sc.source})",
                              true_points=true_points)
    if true_points is not None:
        truth.extra.update(true_points=true_points.tolist(),
                           board_warp=None if board_warp is None else [float(x) for x in board_warp],
                           target_sigma=target_sigma)
    imgs = None
    if images:
        from .render import render_target
        kw = {"supersample": 2, "blur_sigma": 0.7, "noise_sigma": 1.0}
        kw.update(render_kw or {})
        if len(truth.poses) > 1 and target.planar and "rays" not in kw and not kw.get("exact_rays"):
            from .lattice import RayLattice
            kw["rays"] = RayLattice(cam, kw["supersample"])     # back-projections once, all views
        imgs = []
        from ..progress import track
        for k, p in track(list(enumerate(truth.poses)), desc="render"):
            imgs.append(render_target(cam, target, p[:3], p[3:], seed=obs_seed + k, **kw).image)
    return SimResult(name, cam, obs, truth.poses, truth, imgs, target, noise, seed)
