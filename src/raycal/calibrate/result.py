"""The outcome of a calibration: model with covariance, poses, residuals, fit statistics."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CalibrationResult:
    model: object                   # the calibrated model, ``covariance`` set
    poses: np.ndarray               # (V, 6) rvec | tvec per view of the input, NaN rows if rejected
    residuals: list                 # per view (K, 2) observed − predicted (NaN where unprojectable)
    inliers: list                   # per view (K,) bool
    rms_px: float                   # per-point RMS over inliers (CONVENTIONS §1)
    n_points: int                   # points used (inliers)
    n_outliers: int                 # points rejected (incl. those of rejected views)
    converged: bool
    sigma0: float                   # a-posteriori σ of unit weight (px if no σ given)
    view_rms: np.ndarray            # (V,) per-point RMS of each view's inliers (NaN if rejected)
    views_used: int = 0
    pose_cov: np.ndarray | None = None     # (V, 6, 6)
    sigma_known: bool = False
    init_rms_px: float = float("nan")      # fit of the requested model to the initial rays
    info: dict = field(default_factory=dict)
    observations: object = None            # the Observations calibrated on (views align with poses)
    n_unprojectable: int = 0               # points of the used views the model cannot project (in n_outliers)
    undetermined: list = field(default_factory=list)   # parameter names the data cannot determine (σ = inf)
    fit_failure: str | None = None         # why the fit is broken (only when forced), else None
    n_outside_domain: int = 0              # fitted points (in n_points) outside the model's valid domain
    target_adjustment: object = None       # the target-point adjustment solved (warp.TargetAdjustment), else None

    def view_name(self, i: int) -> str:
        """View ``i`` as the user knows it: its image (the observation file's view name), else
        ``view i``."""
        views = getattr(self.observations, "views", None)
        if views is not None and i < len(views) and getattr(views[i], "image", ""):
            return str(views[i].image)
        return f"view {i}"

    def per_view(self) -> list[dict]:
        """``[{"view": image, "rms_px": x | None, "rejected": bool}]`` in the input's order."""
        rej = set(self.rejected_views)
        return [{"view": self.view_name(i),
                 "rms_px": float(r) if np.isfinite(r) else None, "rejected": i in rej}
                for i, r in enumerate(np.asarray(self.view_rms, float))]

    @property
    def rejected_views(self) -> list[int]:
        return [i for i in range(len(self.poses)) if not np.all(np.isfinite(self.poses[i]))]

    def to_json(self) -> dict:
        """The ``raycal calibrate --json`` object (CONVENTIONS §3), extended by ``unprojectable``
        (points counted in ``outliers`` because the model returns NaN for them),
        ``outside_domain`` (fitted points, in ``points``, beyond the estimated model's valid
        domain: the fit's formula reaches them, its ``project`` gives NaN), ``undetermined``
        (parameters the data cannot determine), ``fit_failure`` (``null`` unless forced), the
        ``parameters`` with their ``sigma`` (``null`` where undetermined) and ``per_view`` (each
        view's RMS named by its image, :meth:`per_view`)."""
        m = self.model
        sd = (np.sqrt(np.clip(np.diag(m.covariance), 0, None)) if m.covariance is not None
              else np.full(m.n_params, np.nan))
        return {"model": m.kind, "rms_px": float(self.rms_px), "views": int(self.views_used),
                "points": int(self.n_points), "outliers": int(self.n_outliers),
                "converged": bool(self.converged), "unprojectable": int(self.n_unprojectable),
                "outside_domain": int(self.n_outside_domain),
                "undetermined": list(self.undetermined), "fit_failure": self.fit_failure,
                # a generic model's thousands of control points stay in the model file
                "parameters": m.param_dict() if m.n_params <= 200 else None,
                "sigma": ({n: float(s) if np.isfinite(s) else None for n, s in zip(m.names(), sd)}
                          if m.n_params <= 200 else None),
                "per_view": self.per_view()}

    def summary(self) -> str:
        m = self.model
        lines = [f"model {m.kind}  {m.image_size[0]}x{m.image_size[1]}  "
                 f"views {self.views_used}/{len(self.poses)}  points {self.n_points}  "
                 f"outliers {self.n_outliers}  converged {self.converged}",
                 f"RMS {self.rms_px:.4f} px per point ({self.rms_px / np.sqrt(2):.4f} per coordinate), "
                 f"sigma0 {self.sigma0:.4g}" + ("" if self.sigma_known else " px (estimated)")]
        sd = (np.sqrt(np.clip(np.diag(m.covariance), 0, None)) if m.covariance is not None
              else np.full(m.n_params, np.nan))
        if m.n_params <= 60:
            for n, v, s in zip(m.names(), m.params, sd):
                lines.append(f"  {n:>10s} = {v: .8g}  ± {s:.3g}")
        else:       # e.g. a surface model's control points: a summary, not thousands of lines
            ok = sd > 0
            lines.append(f"  {m.n_params} parameters ({int(ok.sum())} free)" +
                         (f", σ median {np.median(sd[ok]):.3g}, max {sd[ok].max():.3g}" if ok.any() else ""))
        if self.n_unprojectable:
            lines.append(f"unprojectable: {self.n_unprojectable} points (counted as outliers; "
                         "the RMS is over the projectable inliers)")
        if self.n_outside_domain:
            lines.append(f"outside the valid domain: {self.n_outside_domain} fitted points (the "
                         "model's project/backproject give NaN there)")
        if self.undetermined:
            lines.append("undetermined by the data (σ = inf): " + ", ".join(self.undetermined))
        if self.fit_failure:
            lines.append("BROKEN FIT (kept by --force): " + self.fit_failure)
        if self.info.get("note"):
            lines.append("note: " + self.info["note"])
        if self.rejected_views:
            lines.append("rejected views: " + ", ".join(self.view_name(i) for i in self.rejected_views))
        worst = np.argsort(np.nan_to_num(self.view_rms, nan=-1))[::-1][:3]
        lines.append("worst views: " + ", ".join(f"{self.view_name(i)} ({self.view_rms[i]:.3f} px)"
                                                   for i in worst if np.isfinite(self.view_rms[i])))
        return "\n".join(lines)
