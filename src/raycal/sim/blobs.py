"""Local lens distortion "blobs" (001 §7.3, L2151) added to any camera model.

Registered as ``blobs``: a wrapper :class:`CameraModel` whose ``config`` holds the base model
(its model-file dict, :func:`raycal.io.modelfile.to_dict`) and the blob list. Each blob ``k``
has a centre ``c_k`` (px), a radius ``R_k`` (px; the "effective size" ≈ 350 px is the diameter
``2 R``) and an amplitude vector ``A_k`` (px). With ``s = |p − c_k| / R_k``::

    w(s) = 1 − 3 s² + 2 s³   (s < 1),   0 otherwise
    Δ(p) = Σ_k A_k w(|p − c_k| / R_k)
    pixel = p + Δ(p),   p = base.project(P)

``w`` is a smooth cone-like bump, cubic in the radial distance from the centre (value 1 and zero
slope at the centre, 0 with zero slope at the rim), so Δ is C¹. The thesis describes its blobs
only as "smooth cone-like functions ... based on the third power of the radial distance" with an
"effective size" of 350 px (L2151); a blob's optional ``"profile": "cone"`` gives the other
reading of that sentence, ``w(s) = 1 − s³`` (C⁰: a kink of slope 3|A|/R at the rim), which has
2.6 times the squared volume (benchmarks/bench_freefunction.py compares the readings). The
thesis's pair of blobs acts in y only (``A = (0, ±8)`` px). Back projection inverts
``p + Δ(p) = q`` by fixed-point iteration ``p ← q − Δ(p)`` (a contraction: ``|∂Δ/∂p| ≤ g |A|/R``
with ``g`` = 1.5 smooth, 3 cone, ≈ 0.07 / 0.14 for the thesis's blobs), polished by Newton steps
with the analytic ``∂Δ/∂p`` — exact to round-off — then uses the base model's rays; the blobs
must satisfy ``Σ g |A_k| / R_k < 0.9`` (checked). The wrapper is central iff the base is.
Parameters: the base model's (Jacobians chain through ``I + ∂Δ/∂p``).
"""
from __future__ import annotations

import numpy as np

from ..models.base import CameraModel, as_pixels, as_points
from ..models.registry import register


#: blob profiles and the bound g of |dw/ds| (the contraction constant of the inversion is g|A|/R)
PROFILES = {"smooth": 1.5, "cone": 3.0}


def _blob_terms(q, blobs):
    """Δ ``(N, 2)`` and ∂Δ/∂q ``(N, 2, 2)`` at pixels ``q``."""
    D = np.zeros_like(q)
    J = np.zeros(q.shape[:-1] + (2, 2))
    for b in blobs:
        c = np.asarray(b["centre"], dtype=np.float64)
        R = float(b["radius"])
        A = np.asarray(b["amplitude"], dtype=np.float64)
        v = q - c
        r = np.hypot(v[..., 0], v[..., 1])
        s = r / R
        inside = s < 1
        if b.get("profile", "smooth") == "cone":
            # w = 1 − s³, dw/dp = −3 s² / R * v / r = −3 s v / R²
            w = np.where(inside, 1 - s ** 3, 0.0)
            dw = np.where(inside[..., None], -3.0 * s[..., None] * v / R ** 2, 0.0)
        else:
            w = np.where(inside, 1 - 3 * s ** 2 + 2 * s ** 3, 0.0)
            # dw/dp = w'(s) / R * v / r = (−6 s + 6 s²)/R * v/r = 6 (s − 1) v / R²
            dw = np.where(inside[..., None], 6.0 * (s - 1.0)[..., None] * v / R ** 2, 0.0)
        D += w[..., None] * A
        J += A[:, None] * dw[..., None, :]
    return D, J


@register("blobs")
class Blobs(CameraModel):
    """Any model plus local blob distortion; see the module docstring."""

    central = False
    estimable = False          # a simulator: ground truth, never fitted
    example = {
        "params": [812.4, 810.9, 641.7, 398.2, -0.291, 0.0864, 6.1e-4, -3.2e-4, -0.0107],
        "image_size": [1280, 800],
        "config": {
            "base": {"format": "raycal-model/1", "model": "pinhole", "image_size": [1280, 800],
                     "parameters": {"fx": 812.4, "fy": 810.9, "cx": 641.7, "cy": 398.2, "k1": -0.291,
                                    "k2": 0.0864, "p1": 6.1e-4, "p2": -3.2e-4, "k3": -0.0107},
                     "config": {}},
            "blobs": [{"centre": [420.0, 400.0], "radius": 175.0, "amplitude": [0.0, 8.0]},
                      {"centre": [860.0, 380.0], "radius": 175.0, "amplitude": [3.0, -8.0]}]},
    }

    def __init__(self, params, image_size, config=None, covariance=None, metadata=None):
        super().__init__(params, image_size, config=config, covariance=covariance, metadata=metadata)
        self.base = self.base.with_params(self.params)

    @classmethod
    def default_config(cls) -> dict:
        return {"base": None, "blobs": []}

    def _configure(self) -> None:
        from ..io.modelfile import from_dict
        base = self.config["base"]
        if not isinstance(base, dict):
            raise ValueError("blobs: config.base must be a model-file dict of the base model")
        self.base = from_dict(base, "<blobs.base>")
        k = 0.0
        for b in self.config["blobs"]:
            if not ({"centre", "radius", "amplitude"} <= set(b) <= {"centre", "radius", "amplitude", "profile"}) \
                    or float(b["radius"]) <= 0 or b.get("profile", "smooth") not in PROFILES:
                raise ValueError("blobs: each blob needs centre [x, y], radius > 0, amplitude [ax, ay] and "
                                 f"optionally profile ({' or '.join(PROFILES)})")
            k += PROFILES[b.get("profile", "smooth")] * float(np.linalg.norm(b["amplitude"])) / float(b["radius"])
        if k >= 0.9:
            raise ValueError(f"blobs: the blob field is not invertible (Σ g|A|/R = {k:.2f} ≥ 0.9)")
        self.central = self.base.central

    @classmethod
    def _param_specs(cls, config):
        from ..models import registry
        base = config["base"]
        if not isinstance(base, dict) or not isinstance(base.get("model"), str):
            raise ValueError("blobs: config.base must be a model-file dict of the base model")
        return registry.get(base["model"]).specs_for(base.get("config", {}))

    def bounds(self):
        return self.base.bounds()

    def _params_changed(self) -> None:
        self.base = self.base.with_params(self.params)

    def distort(self, p):
        return p + _blob_terms(p, self.config["blobs"])[0]

    def undistort(self, q):
        blobs = self.config["blobs"]
        p = q.copy()
        for _ in range(30):
            p = q - _blob_terms(p, blobs)[0]
        for _ in range(2):
            D, J = _blob_terms(p, blobs)
            F = p + D - q
            Jf = np.eye(2) + J
            p = p - np.linalg.solve(Jf, F[..., None])[..., 0]
        return p

    def project(self, points, jacobians: bool = False):
        P, shape = as_points(points)
        if not jacobians:
            p = self.base.project(P)
            return self.distort(p).reshape(shape + (2,))
        p, JP, Jt = self.base.project(P, jacobians=True)
        D, J = _blob_terms(p, self.config["blobs"])
        M = np.eye(2) + J
        n = self.n_params
        return ((p + D).reshape(shape + (2,)), (M @ JP).reshape(shape + (2, 3)),
                (M @ Jt).reshape(shape + (2, n)))

    def backproject(self, pixels, jacobians: bool = False):
        q, shape = as_pixels(pixels)
        p = self.undistort(q)
        if not jacobians:
            L = self.base.backproject(p)
            return L.reshape(shape + (6,))
        L, Jq, Jt = self.base.backproject(p, jacobians=True)
        _, J = _blob_terms(p, self.config["blobs"])
        Minv = np.linalg.inv(np.eye(2) + J)                 # ∂p/∂q
        Jq = Jq @ Minv
        # q fixed: p depends on θ only through nothing (blobs are fixed) → dL/dθ = base's
        n = self.n_params
        return (L.reshape(shape + (6,)), Jq.reshape(shape + (6, 2)), Jt.reshape(shape + (6, n)))

    def valid_region(self):
        return self.base.valid_region()


def wrap(base, blobs) -> Blobs:
    """``base`` plus the given blobs (list of dicts ``centre``, ``radius``, ``amplitude``)."""
    from ..io.modelfile import to_dict
    bd = to_dict(base)
    bd["covariance"] = None
    cfg = {"base": bd, "blobs": [{"centre": [float(c) for c in b["centre"]], "radius": float(b["radius"]),
                                  "amplitude": [float(a) for a in b["amplitude"]],
                                  **({"profile": b["profile"]} if b.get("profile", "smooth") != "smooth" else {})}
                                 for b in blobs]}
    return Blobs(base.params, base.image_size, config=cfg)


def thesis_pair(image_size, size_px: float = 350.0, amplitude_px: float = 8.0, profile: str = "smooth"):
    """The pair of y-blobs of 001 §7.3: diameter ``size_px``, amplitudes ``±amplitude_px``, centred
    at a third and two thirds of the image width on the horizontal mid-line; ``profile`` "smooth"
    (the adopted reading) or "cone" (see the module docstring)."""
    w, h = image_size
    R = size_px / 2
    extra = {} if profile == "smooth" else {"profile": profile}
    return [{"centre": [w / 3, h / 2], "radius": R, "amplitude": [0.0, amplitude_px], **extra},
            {"centre": [2 * w / 3, h / 2], "radius": R, "amplitude": [0.0, -amplitude_px], **extra}]
