"""The camera-model interface every raycal model implements.

A model maps camera-frame points to pixels (``project``) and pixels to Plücker lines leaving the
camera (``backproject``), both broadcasting over leading array dimensions, in float64, NaN outside
the valid domain, with optional analytic Jacobians. Conventions (../shared/CONVENTIONS.md §1):
pixel (0, 0) is the centre of the top-left pixel, camera frame x right, y down, z forward; a line
is ``[d, m]`` with ``|d| = 1`` and ``m = P × d``.

Two base classes:

* :class:`CameraModel` — the general (possibly non-central) interface.
* :class:`CentralModel` — a central camera. A subclass implements ``_project(P, want_jac)`` on
  ``(N, 3)`` points and ``_unproject(uv)`` giving directions on ``(N, 2)`` pixels; the base class
  derives back-projection Jacobians analytically from the projection Jacobians by the implicit
  function theorem: for a unit direction ``d`` with ``π(d) = uv`` and ``π`` homogeneous of degree 0
  (``J_X d = 0``), ``∂d/∂uv = J_X⁺`` and ``∂d/∂θ = −J_X⁺ J_θ`` (``J_X⁺`` the Moore–Penrose inverse of
  the 2×3 point Jacobian, whose rows span the tangent plane of the unit sphere at ``d``).

Valid domain. Each model states its own (behind the camera, where its radial map stops being
monotonic, where its distortion folds, ...) and every model's domain ends at its *field*
(:meth:`CameraModel.in_field`): the disc of radius one image diagonal ``√(w² + h²)`` about the
image centre ``((w − 1)/2, (h − 1)/2)`` — the image plus half a diagonal on every side. A model is
fitted to its image and says nothing far beyond it, while its formulas go on: the pinhole the
OpenCV sample images give has a radial map that never stops increasing, and without the field
``project([[10, 0, 1]])`` (84° off axis) is 1.3e9 px and ``backproject([[-5000, -5000]])`` a ray.
Points that project outside the field and pixels outside it are NaN, in ``project`` and
``backproject`` alike (and in the compiled kernels), so every finite pixel back-projects and every
finite ray projects back.

Parameters are a named float64 vector with bounds; ``config`` holds fixed, non-estimated settings
(for example the polynomial degree). ``covariance`` is an optional parameter covariance.

Each parameter is described by a :class:`Param` (name, role, unit), declared beside the model's
maths (``params_spec`` for a fixed list, :meth:`CameraModel._param_specs` where the list depends on
``config``). The role says what the parameter does in the camera, from a small fixed vocabulary
(:data:`ROLES`): calibration starts every parameter from its role (focal lengths and the centre
from the linear initialisation, everything else at the value where it does nothing), model files
write the unit and ``raycal info`` shows both.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

#: the parameter roles: role → (what it is, its neutral start value; ``None`` = no fixed neutral)
ROLES: dict[str, tuple[str, float | None]] = {
    "focal": ("a focal length or image scale; starts at ``scale`` × the initial focal length "
              "(the near-axis focal the linear initialisation measured)", None),
    "centre_x": ("x of the principal point / centre of distortion (px); starts at the initial "
                 "centre", None),
    "centre_y": ("y of the principal point / centre of distortion (px); starts at the initial "
                 "centre", None),
    "aspect": ("ratio of the two image scales; neutral 1", 1.0),
    "skew": ("non-orthogonality of the image axes; neutral 0", 0.0),
    "affine": ("another term of an affine sensor map (OCamCalib's d, e); neutral 0", 0.0),
    "tilt": ("sensor tilt angle (Scheimpflug); neutral 0", 0.0),
    "distortion": ("a lens-distortion coefficient or additional parameter; neutral 0 (no "
                   "distortion)", 0.0),
    "mirror": ("shape of the projection surface (unified-sphere ξ, double-sphere / EUCM α, β, "
               "modified-orthogonal α); starts at the model's declared ``start``", None),
    "control": ("a control-point coordinate of a surface model (built from another model, "
                "never started from roles)", None),
}


@dataclass(frozen=True)
class Param:
    """One parameter: ``name``, ``role`` (a key of :data:`ROLES`) and ``unit`` (``px``, ``1``
    dimensionless, ``rad``, ``m``, ``rad^-2``, ``px rad^-2``, ...). ``start``: the start value of
    a ``mirror`` parameter (dimensionless, independent of the image size); ``scale``: for a
    ``focal`` parameter, its start as a multiple of the near-axis focal length (e.g. 2 for
    Mei's ``fx`` with ``ξ`` starting at 1, whose near-axis focal is ``fx / (1 + ξ)``)."""

    name: str
    role: str
    unit: str
    start: float | None = None
    scale: float = 1.0

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"parameter {self.name!r}: unknown role {self.role!r}; roles: "
                             f"{', '.join(ROLES)}")
        if self.role == "mirror" and self.start is None:
            raise ValueError(f"parameter {self.name!r}: a mirror parameter declares its start")


#: ``fx fy cx cy``, the intrinsics most models begin with
FOCAL_CENTRE = (Param("fx", "focal", "px"), Param("fy", "focal", "px"),
                Param("cx", "centre_x", "px"), Param("cy", "centre_y", "px"))


def as_points(points) -> tuple[np.ndarray, tuple[int, ...]]:
    """``points (..., 3)`` as float64 ``(N, 3)`` and the leading shape (to reshape results);
    ValueError for another last dimension."""
    P = np.asarray(points, dtype=np.float64)
    if P.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {P.shape}")
    return P.reshape(-1, 3), P.shape[:-1]


def as_pixels(pixels) -> tuple[np.ndarray, tuple[int, ...]]:
    """``pixels (..., 2)`` as float64 ``(N, 2)`` and the leading shape; ValueError otherwise."""
    q = np.asarray(pixels, dtype=np.float64)
    if q.shape[-1] != 2:
        raise ValueError(f"pixels must have shape (..., 2), got {q.shape}")
    return q.reshape(-1, 2), q.shape[:-1]


_as_points, _as_pixels = as_points, as_pixels          # the names the model files use


class CameraModel:
    """Abstract camera model. See the module docstring for the contract.

    Subclasses set the class attributes ``kind`` (registry name), ``params_spec`` (a tuple of
    :class:`Param`; ``param_names`` follows from it) or override :meth:`_param_specs` where the
    parameters depend on ``config``, ``central`` and implement :meth:`project` /
    :meth:`backproject` or, for central models, derive from :class:`CentralModel`.
    """

    kind: ClassVar[str] = "abstract"
    central: ClassVar[bool] = True
    #: the parameters (fixed list); models whose list depends on ``config`` override _param_specs
    params_spec: ClassVar[tuple[Param, ...]] = ()
    #: their names, in parameter-vector order (derived from ``params_spec``)
    param_names: ClassVar[tuple[str, ...]] = ()
    #: False for simulators (ray-traced mirrors, blob wrappers) that calibration must not fit
    estimable: ClassVar[bool] = True
    #: test values beside the model: a typical parameter vector (used by the generic tests)
    example: ClassVar[dict[str, Any] | None] = None

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        # names without roles and units would start from guesses: refuse them at import
        for old in ("param_names", "names"):
            if old in cls.__dict__:
                raise TypeError(f"{cls.__name__}: declare the parameters as params_spec = "
                                "(Param(name, role, unit), ...) or override the classmethod "
                                f"_param_specs(config), not {old}")
        if "params_spec" in cls.__dict__:
            cls.param_names = tuple(p.name for p in cls.params_spec)

    def __init__(self, params, image_size, config: dict | None = None, covariance=None,
                 metadata: dict | None = None):
        self.config = self.full_config(config)
        self._configure()
        self._specs = tuple(type(self)._param_specs(self.config))
        self._pnames = tuple(p.name for p in self._specs)
        p = np.array(params, dtype=np.float64).reshape(-1)
        if p.size != len(self.names()):
            raise ValueError(f"{self.kind}: expected {len(self.names())} parameters "
                             f"{list(self.names())}, got {p.size}")
        self.params = p
        w, h = image_size
        self.image_size = (int(w), int(h))
        self.covariance = None if covariance is None else np.array(covariance, dtype=np.float64)
        self.metadata = dict(metadata or {})

    # -- parameters ---------------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        """Fixed settings of the model (not estimated); JSON-serialisable."""
        return {}

    @classmethod
    def full_config(cls, config: dict | None = None) -> dict:
        """``config`` over the defaults; ValueError naming unknown keys."""
        cfg = dict(cls.default_config())
        if config:
            unknown = set(config) - set(cfg)
            if unknown:
                raise ValueError(f"{cls.kind}: unknown config keys {sorted(unknown)}")
            cfg.update(config)
        return cfg

    @classmethod
    def _param_specs(cls, config: dict) -> tuple[Param, ...]:
        """The parameters under a complete ``config`` (override where they depend on it; raise
        ValueError for a config that is not valid)."""
        return cls.params_spec

    @classmethod
    def specs_for(cls, config: dict | None = None) -> tuple[Param, ...]:
        """The parameters (name, role, unit) of this model under ``config`` (over the defaults),
        without building a model; ValueError for an invalid config."""
        return cls._param_specs(cls.full_config(config))

    @classmethod
    def names_for(cls, config: dict | None = None) -> tuple[str, ...]:
        """Parameter names under ``config``, in parameter-vector order (see :meth:`specs_for`)."""
        return tuple(p.name for p in cls.specs_for(config))

    def _configure(self) -> None:
        """Hook run after ``config`` is set (e.g. to build basis tables from a degree)."""

    def specs(self) -> tuple[Param, ...]:
        """This model's parameters (:class:`Param`), in parameter-vector order."""
        s = self.__dict__.get("_specs")
        if s is None:          # an object made without __init__ (a probe of its config)
            s = tuple(type(self)._param_specs(self.config))
        return s

    def names(self) -> tuple[str, ...]:
        """Parameter names, in parameter-vector order."""
        n = self.__dict__.get("_pnames")
        return n if n is not None else tuple(p.name for p in self.specs())

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of each parameter (``±inf`` where free)."""
        n = len(self.names())
        return np.full(n, -np.inf), np.full(n, np.inf)

    def param_units(self) -> dict[str, str]:
        """Unit of each parameter (written to the model file), from its :class:`Param`."""
        return {p.name: p.unit for p in self.specs()}

    def param_roles(self) -> dict[str, str]:
        """Role of each parameter (a key of :data:`ROLES`), from its :class:`Param`."""
        return {p.name: p.role for p in self.specs()}

    @property
    def n_params(self) -> int:
        return len(self.names())

    def param_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.names(), self.params)}

    def with_params(self, params, covariance=None) -> "CameraModel":
        """A copy with a new parameter vector (clamped to the bounds)."""
        lo, hi = self.bounds()
        p = np.clip(np.asarray(params, dtype=np.float64), lo, hi)
        m = self.copy()
        m.params = p
        m.covariance = None if covariance is None else np.array(covariance, dtype=np.float64)
        m._params_changed()
        return m

    def _params_changed(self) -> None:
        """Hook: invalidate caches derived from the parameters."""

    def copy(self) -> "CameraModel":
        import copy
        # the parameter specs and names are tuples of immutable values: shared, not traversed
        # (most of a deep copy's time; the calibration copies models dozens of times)
        memo = {id(v): v for v in (self.__dict__.get("_specs"), self.__dict__.get("_pnames"))
                if isinstance(v, tuple)}
        return copy.deepcopy(self, memo)

    #: False only on a copy made by :meth:`unrestricted`
    domain_enforced: ClassVar[bool] = True
    #: the registered model this one contains exactly: its parameters by name, every other
    #: parameter at its role's neutral value, give the same camera (``rational`` nests
    #: ``pinhole``); calibration starts from that model's fit too. ``None``: no such model
    nests: ClassVar[str | None] = None

    def unrestricted(self) -> "CameraModel":
        """A copy whose ``project`` evaluates the model's formula beyond the valid domain (no
        NaN at the monotonic limit, at folds or outside the field; NaN only where the formula
        itself is undefined), with the same Jacobians. For estimation only: the least-squares
        objective over every point is then a smooth function of the parameters, as in OpenCV's
        ``calibrateCamera``, and the domain applies to the estimated model (the calibration
        counts the points outside it). A model whose formula has no continuation beyond its
        domain returns a plain copy (the default)."""
        return self.copy()

    # -- the interface -------------------------------------------------------------------------
    def project(self, points, jacobians: bool = False):
        """Camera-frame points ``(..., 3)`` → pixels ``(..., 2)``, NaN where invalid.

        With ``jacobians=True`` returns ``(pixels, J_point (..., 2, 3), J_params (..., 2, P))``.
        """
        raise NotImplementedError

    def backproject(self, pixels, jacobians: bool = False):
        """Pixels ``(..., 2)`` → Plücker lines ``(..., 6)`` ``[d, m]``, ``|d| = 1``, NaN where invalid.

        With ``jacobians=True`` returns ``(lines, J_pixel (..., 6, 2), J_params (..., 6, P))``.
        """
        raise NotImplementedError

    # -- uncertainty (first order from the parameter covariance; models may override) ----------
    def backproject_cov(self, pixels, pixel_cov=None):
        """Lines ``(..., 6)`` and their covariance ``(..., 6, 6)`` from the parameter covariance
        (``self.covariance``) and optional pixel covariances ``(..., 2, 2)``, to first order.
        The surface model overrides this with its own control-point covariance."""
        q, shape = _as_pixels(pixels)
        L, Jq, Jt = self.backproject(q, jacobians=True)
        C = np.zeros((len(q), 6, 6))
        if self.covariance is not None:
            C += Jt @ self.covariance @ np.swapaxes(Jt, -1, -2)
        if pixel_cov is not None:
            S = np.broadcast_to(np.asarray(pixel_cov, dtype=np.float64), shape + (2, 2)).reshape(-1, 2, 2)
            C += Jq @ S @ np.swapaxes(Jq, -1, -2)
        return L.reshape(shape + (6,)), C.reshape(shape + (6, 6))

    def project_cov(self, points, point_cov=None):
        """Pixels ``(..., 2)`` and their covariance ``(..., 2, 2)`` from the parameter covariance
        and optional point covariances ``(..., 3, 3)``, to first order (the surface model uses
        the unscented transform instead)."""
        P, shape = _as_points(points)
        q, JP, Jt = self.project(P, jacobians=True)
        C = np.zeros((len(P), 2, 2))
        if self.covariance is not None:
            C += Jt @ self.covariance @ np.swapaxes(Jt, -1, -2)
        if point_cov is not None:
            S = np.broadcast_to(np.asarray(point_cov, dtype=np.float64), shape + (3, 3)).reshape(-1, 3, 3)
            C += JP @ S @ np.swapaxes(JP, -1, -2)
        return q.reshape(shape + (2,)), C.reshape(shape + (2, 2))

    def valid_pixels(self, pixels) -> np.ndarray:
        """Boolean mask of pixels where back projection is defined (inside the image and the
        model's valid region)."""
        L = self.backproject(pixels)
        return np.all(np.isfinite(L), axis=-1)

    def valid_points(self, points) -> np.ndarray:
        """Boolean mask of camera-frame points the model can project."""
        q = self.project(points)
        return np.all(np.isfinite(q), axis=-1)

    def field(self) -> tuple[float, float, float]:
        """The field disc ``(centre x, centre y, radius)`` in pixels: radius one image diagonal
        about the image centre (see the module docstring); no model's domain reaches beyond."""
        w, h = self.image_size
        return (w - 1) / 2.0, (h - 1) / 2.0, float(np.hypot(w, h))

    def in_field(self, pixels) -> np.ndarray:
        """Boolean mask of pixels inside the field disc (NaN pixels: False)."""
        q = np.asarray(pixels, dtype=np.float64)
        cx, cy, rad = self.field()
        return (q[..., 0] - cx) ** 2 + (q[..., 1] - cy) ** 2 <= rad * rad

    def in_image(self, pixels, margin: float = 0.0) -> np.ndarray:
        q = np.asarray(pixels, dtype=np.float64)
        w, h = self.image_size
        return ((q[..., 0] >= -0.5 - margin) & (q[..., 0] <= w - 0.5 + margin)
                & (q[..., 1] >= -0.5 - margin) & (q[..., 1] <= h - 0.5 + margin))

    def valid_region(self) -> np.ndarray | None:
        """Optional explicit valid region (e.g. a circle or mask); ``None`` = the whole image."""
        return None

    # -- serialisation -------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        """Large arrays stored in the model file's sidecar ``.npz`` (surface control points,
        look-up tables). Default: none."""
        return {}

    @classmethod
    def from_parts(cls, params, image_size, config, covariance, arrays, metadata):
        """Rebuild from the parts written by :func:`raycal.io.modelfile.save`."""
        if arrays:
            raise ValueError(f"{cls.kind} takes no arrays, file has {sorted(arrays)}")
        return cls(params, image_size, config=config, covariance=covariance, metadata=metadata)

    @classmethod
    def example_model(cls) -> "CameraModel":
        """A typical instance (test values beside the model), used by the generic model tests."""
        if cls.example is None:
            raise NotImplementedError(f"{cls.kind} has no example")
        ex = cls.example
        return cls(ex["params"], ex["image_size"], config=ex.get("config"))

    def __repr__(self) -> str:
        ps = ", ".join(f"{k}={v:.6g}" for k, v in list(self.param_dict().items())[:8])
        more = "" if self.n_params <= 8 else f", ... ({self.n_params} params)"
        return f"<{self.kind} {self.image_size[0]}x{self.image_size[1]} {ps}{more}>"

    # -- OpenCV interop (overridden where a model has an OpenCV equivalent) ----------------------
    def to_opencv(self) -> dict:
        raise NotImplementedError(f"{self.kind} has no OpenCV equivalent")


class CentralModel(CameraModel):
    """A central camera: every ray passes through the camera-frame origin."""

    central = True

    def _project(self, P: np.ndarray, want_jac: bool):
        """``(N, 3)`` points → ``uv (N, 2)`` (NaN where invalid) and, if ``want_jac``,
        ``J_P (N, 2, 3)``, ``J_theta (N, 2, P)``. Subclasses implement this."""
        raise NotImplementedError

    def _unproject(self, uv: np.ndarray) -> np.ndarray:
        """``(N, 2)`` pixels → directions ``(N, 3)`` (any positive scale), NaN where invalid."""
        raise NotImplementedError

    def project(self, points, jacobians: bool = False):
        P, shape = _as_points(points)
        if not jacobians:
            uv = self._project(P, False)[0]
            if self.domain_enforced:
                uv[~self.in_field(uv)] = np.nan
            return uv.reshape(shape + (2,))
        uv, JP, Jt = self._project(P, True)
        out = ~self.in_field(uv) if self.domain_enforced else np.zeros(len(uv), bool)
        uv[out], JP[out], Jt[out] = np.nan, np.nan, np.nan
        n = self.n_params
        return (uv.reshape(shape + (2,)), JP.reshape(shape + (2, 3)), Jt.reshape(shape + (2, n)))

    def _field_pixels(self, q: np.ndarray) -> np.ndarray:
        """``q`` with the rows outside the field set to NaN (a copy only when needed)."""
        out = ~self.in_field(q)
        if out.any():
            q = q.copy()
            q[out] = np.nan
        return q

    def unproject(self, pixels) -> np.ndarray:
        """Pixels → unit direction vectors ``(..., 3)``."""
        q, shape = _as_pixels(pixels)
        d = self._unproject(self._field_pixels(q))
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        return d.reshape(shape + (3,))

    def backproject(self, pixels, jacobians: bool = False):
        q, shape = _as_pixels(pixels)
        d = self._unproject(self._field_pixels(q))
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        # m = 0 for a central ray; the whole line is NaN where the pixel is invalid
        L = np.concatenate([d, np.where(np.isfinite(d), 0.0, np.nan)], axis=-1)
        if not jacobians:
            return L.reshape(shape + (6,))
        n = self.n_params
        Jq = np.full((len(q), 6, 2), np.nan)
        Jt = np.full((len(q), 6, n), np.nan)
        ok = np.all(np.isfinite(d), axis=-1)
        if ok.any():
            _, JP, JT = self._project(d[ok], True)
            Jpinv = np.linalg.pinv(JP)            # (k, 3, 2)
            Jq[ok, :3] = Jpinv
            Jq[ok, 3:] = 0.0
            Jt[ok, :3] = -Jpinv @ JT
            Jt[ok, 3:] = 0.0
        return (L.reshape(shape + (6,)), Jq.reshape(shape + (6, 2)), Jt.reshape(shape + (6, n)))
