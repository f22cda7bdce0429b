"""The detections' scatter (``quality.detection_scatter``, the broken-fit check's reference) with
the local fits computed once per target point set: the same value, bit for bit, as fitting every
view on its own (the reference loop below), on real boards where views share the point set and
where they do not (partial views)."""
import numpy as np

from raycal import observations
from raycal.calibrate import quality
from raycal.calibrate.init import plane_frame


def _reference(obs):
    z = []
    for v in obs.views:
        X = obs.object_points(v)
        q = np.asarray(v.pixels, float)
        pf = plane_frame(X) if len(X) >= 3 else None
        P = pf[2] if pf is not None else X
        K = quality.LOCAL_NEIGHBOURS if P.shape[1] == 2 else 20
        if len(q) < K:
            continue
        D = np.linalg.norm(P[:, None] - P[None], axis=-1)
        nb = np.argsort(D, axis=1, kind="stable")[:, :K]
        nb[:, 0] = np.arange(len(q))
        d = P[nb] - P[:, None]
        s = np.maximum(np.abs(d).max(axis=(1, 2)), 1e-300)
        Ainv = np.linalg.pinv(quality._quadratic_terms(d / s[:, None, None]))
        c = Ainv @ q[nb]
        h = Ainv[:, 0, 0]
        ok = (h < 1.0 - 1e-6) & np.all(np.isfinite(c[:, 0]), axis=1)
        z.append(((q - c[:, 0])[ok] / np.sqrt(1.0 - h[ok])[:, None]).ravel())
    return float(np.median(np.abs(np.concatenate(z))) / 0.6744897501960817)


def test_shared_local_fits_give_the_same_scatter(real_data):
    obs = observations.load(real_data / "ocamcalib" / "Ladybug" / "urban_subpixel.obs.json")
    assert quality.detection_scatter(obs) == _reference(obs)
    # a partial view (other point set) next to the full ones
    v = obs.views[0]
    keep = np.arange(len(v.ids)) % 3 != 0
    obs.views[0] = type(v)(**{**v.__dict__, "ids": np.asarray(v.ids)[keep],
                              "pixels": np.asarray(v.pixels)[keep]})
    assert quality.detection_scatter(obs) == _reference(obs)
