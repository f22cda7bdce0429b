"""The free-function refinement (001 chapter 4): local distortion field from the residuals of an
initial calibration, separable U2D/D2U tables, and ``refine(result)`` for ``raycal calibrate
--model X+ff``. One concern per file: :mod:`.field` (local field estimators), :mod:`.joint` (field
and poses together), :mod:`.holdout` (its held-out checks), :mod:`.views` (per-view arrays),
:mod:`.refinement` (``refine``), :mod:`.redundancy` (the refined fit's own σ̂0), :mod:`.gate`
(``refine`` only where the model-error test finds systematic error); the tables themselves are :mod:`raycal.tables`.

Process (001 §4.4, Fig 4.5): 1 initial calibration with model X (done by the caller);
102/103 local distortion field from X's residuals; 4/5 free-function tables; 6/7 store and use.

**Local distortion field** (the residual ``r_k = observed − X(P_k)`` at the predicted pixel
``u_k``, weight ``w_k = 1/σ_k²``). Two estimators, chosen by held-out error (:func:`fit_local_field`):

* ``pulses`` — the thesis's Gaussian pulses (Eq 4.21) with the defaults "distribution domain
  size = 300, standard deviation factor = 1/5" read as: each pulse lives on a 300 × 300 px
  square window around its point, σ = 300 · 1/5 = 60 px. The thesis does not say how overlapping
  pulses are combined (brief D4); the normalisation used here is explicit::

      Δ(x) = Σ_k w_k r_k g(x − u_k) / (Σ_k w_k g(x − u_k) + λ),    λ = τ · median(w),
      g(d) = γ(d_x) γ(d_y),  γ(t) = max(e^{−t²/2σ²} − e^{−R²/2σ²}, 0) / (1 − e^{−R²/2σ²}),  R = 150

  i.e. a weighted local mean of the residuals (Nadaraya–Watson) shrunk towards zero by τ = ½ of a
  typical point's weight, so that it equals the local residual mean inside dense data, decays
  smoothly to zero where data thin out, and is exactly zero (continuously) beyond the window.
* ``gp`` — Gaussian-process regression (kriging) of each component with a squared-exponential
  covariance ``a² exp(−|x − x'|²/2ℓ²)`` and the residual variances as heteroscedastic noise:
  ``Δ(x) = k(x, U)(K + diag σ²)⁻¹ r``. The noise variance, when no σ is given, is estimated from
  nearest-neighbour residual differences; ``a²`` from the residual variance minus the noise; ℓ
  by held-out error. Far from data the GP mean returns to zero, with the statistically right
  amount of smoothing in between.
* ``zero`` — no local field; kept as a candidate so that the refinement never makes held-out
  error worse than the initial model.

The held-out error is the weighted mean squared prediction error of whole held-out views (k-fold
over views when the view of each point is known), so a field that merely follows one view's
pose error does not win.

**Tables** (:mod:`raycal.tables`): degree ``n`` and step ``s`` of least memory that
reproduce the field within ``threshold_px`` (001 L1455), U2D fitted separably, D2U by exact
inversion and a second separable fit.
"""

from .gate import refine_if_systematic
from .field import LocalField, fit_local_field, gaussian_pulses, gp_field, local_outliers, noise_variance
from .joint import JOINT_BLAS_THREADS, joint_field
from .refinement import refine
from .views import view_arrays

__all__ = ["LocalField", "gaussian_pulses", "gp_field", "noise_variance", "local_outliers",
           "fit_local_field", "joint_field", "JOINT_BLAS_THREADS", "refine", "refine_if_systematic",
           "view_arrays"]
