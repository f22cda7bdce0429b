"""``scaramuzza`` against published OCamCalib / Improved-OCamCalib results.

For every camera in ``tests/data/real/ocamcalib/*/reference.json`` and its ``urban_subpixel`` corner
set (the one the repository holds; all five corner sets of each camera, 20 published values, are
checked by ``benchmarks/bench_ocamcalib_reference.py`` on the full data), the stored model and extrinsics (``RRfin`` columns ``r1 r2 t`` in mm, OCamCalib camera frame) with the
board points of the matching ``<method>.obs.json`` reproduce the stored ``rms_per_point_px`` to
1e-6 relative. What OCamCalib computes (``reprojectpoints``/``world2cam``): ``xx = RRfin · [X; Y; 1]``
(board in mm), projection through the polynomial root *with* the affine ``c, d, e``, error
against the 1-based corner coordinates. Urban's Improved OCamCalib stores ``xc``/``yc`` swapped
(``xc`` = column); the test checks that the swap is exactly that and builds the model from the
stored values accordingly.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from raycal.models.scaramuzza import Scaramuzza, from_ocamcalib

CAMERAS = ["Fisheye2", "KaidanOmni", "Ladybug", "MiniOmni"]


def _model_from_stored(r, image_size):
    ms = r["model_as_stored"]
    urban = "Urban" in r["tool"]
    xc, yc = (ms["yc"], ms["xc"]) if urban else (ms["xc"], ms["yc"])   # (row, col)
    # the stored centre, read with the tool's convention, is the documented row/column
    assert xc == r["center_row_1based"] and yc == r["center_col_1based"]
    return from_ocamcalib(ms["ss"], xc, yc, ms["c"], ms["d"], ms["e"], image_size)


def _reprojection(model, r, obs):
    tgt = obs["targets"]["board"]
    pts = dict(zip(tgt["ids"], np.asarray(tgt["points"], dtype=np.float64) * 1000.0))   # mm
    views = obs["views"]
    assert len(views) == len(r["extrinsics_RRfin_r1_r2_t_mm"])
    err = []
    for v, RR in zip(views, r["extrinsics_RRfin_r1_r2_t_mm"]):
        RR = np.asarray(RR, dtype=np.float64)          # rows; columns r1 r2 t
        B = np.array([pts[i] for i in v["ids"]])
        M = np.stack([B[:, 0], B[:, 1], np.ones(len(B))])
        xoc = RR @ M                                    # OCamCalib camera frame (x rows, y cols, z back)
        P = np.stack([xoc[1], xoc[0], -xoc[2]], -1)     # raycal camera frame
        q = model.project(P)
        err.append(np.sum((q - np.asarray(v["pixels"])) ** 2, -1))
    return np.concatenate(err)


def check_published_rms(cam_dir, method):
    """The stored model and extrinsics of ``method`` in ``cam_dir/reference.json`` reproduce its
    published per-point and per-coordinate RMS on ``cam_dir/<method>.obs.json`` to 1e-6 relative;
    returns the RMS."""
    r = json.loads((cam_dir / "reference.json").read_text())["results"][method]
    obs = json.loads((cam_dir / f"{method}.obs.json").read_text())
    model = _model_from_stored(r, tuple(obs["image_size"]))
    e2 = _reprojection(model, r, obs)
    assert e2.size == r["n_points"] and np.all(np.isfinite(e2)), method
    rms = float(np.sqrt(np.mean(e2)))
    assert rms == pytest.approx(r["rms_per_point_px"], rel=1e-6), (cam_dir.name, method, rms)
    # per-coordinate RMS is the per-point RMS / sqrt(2)
    assert rms / np.sqrt(2) == pytest.approx(r["rms_per_coord_px"], rel=1e-6)
    return rms


@pytest.mark.parametrize("cam", CAMERAS)
def test_ocamcalib_reference_rms(real_data, cam):
    check_published_rms(real_data / "ocamcalib" / cam, "urban_subpixel")


def test_without_affine_does_not_match(real_data):
    """The stored RMS needs the affine c, d, e (OCamCalib's world2cam), not the bare
    polynomial: dropping it changes the Urban results by far more than the tolerance."""
    cam = "Fisheye2"
    ref = json.loads((real_data / "ocamcalib" / cam / "reference.json").read_text())
    r = ref["results"]["urban_subpixel"]
    obs = json.loads((real_data / "ocamcalib" / cam / "urban_subpixel.obs.json").read_text())
    m = _model_from_stored(r, tuple(obs["image_size"]))
    p = m.params.copy()
    p[2:5] = [1.0, 0.0, 0.0]
    m0 = Scaramuzza(p, m.image_size, config=m.config)
    rms0 = float(np.sqrt(np.mean(_reprojection(m0, r, obs))))
    assert abs(rms0 / r["rms_per_point_px"] - 1) > 0.1


def test_stored_inverse_polynomial_vs_root(real_data):
    """Urban's stored ``pol`` (world2cam_fast: ρ = polyval(pol, atan(z_oc/n))) approximates the
    root projection; our Chebyshev inverse polynomial is at least as accurate over the image."""
    cam = "Fisheye2"
    ref = json.loads((real_data / "ocamcalib" / cam / "reference.json").read_text())
    r = ref["results"]["urban_subpixel"]
    obs = json.loads((real_data / "ocamcalib" / cam / "urban_subpixel.obs.json").read_text())
    m = _model_from_stored(r, tuple(obs["image_size"]))
    pol = np.asarray(r["model_as_stored"]["pol_inverse"], dtype=np.float64)
    # rays of the pixels inside the image disc the corners occupy
    allpx = np.concatenate([np.asarray(v["pixels"]) for v in obs["views"]])
    d = m.unproject(allpx)
    P = d * 2000.0
    exact = m.project(P)
    xoc = np.stack([P[:, 1], P[:, 0], -P[:, 2]], -1)
    n = np.hypot(xoc[:, 0], xoc[:, 1])
    rho = np.polyval(pol, np.arctan(xoc[:, 2] / n))
    cx, cy, c, dd, e = m.params[:5]
    u, v = xoc[:, 0] / n * rho, xoc[:, 1] / n * rho
    fast = np.stack([e * u + v + cx, c * u + dd * v + cy], -1)
    err_stored = np.linalg.norm(fast - exact, axis=-1).max()
    np.testing.assert_allclose(exact, allpx, atol=1e-9)         # round trip of the corners
    mp = Scaramuzza(m.params, m.image_size, config=dict(m.config, projection="inverse-poly"))
    err_ours = np.linalg.norm(mp.project(P) - exact, axis=-1).max()
    assert err_stored < 0.01                                    # stored pol: ~2e-3 px at the corners
    assert err_ours <= max(err_stored, mp.inverse_poly_report["max_err_px"] * 1.01)
    assert mp.inverse_poly_report["max_err_px"] <= 1e-6


@pytest.mark.parametrize("cam", CAMERAS)
def test_bracketed_root_is_the_companion_matrix_root(real_data, cam):
    """The projection's root finder (safeguarded Newton on the monotone interval) returns the
    root OCamCalib's ``world2cam`` takes: the smallest real root in ``[0, ρ_lim]`` of
    ``f(ρ) + m ρ`` from the polynomial's companion matrix (``numpy.roots``), on each published
    model, for rays over the whole field, to 1e-9 relative; and NaN exactly where that
    reference has no admissible root."""
    from raycal.models.scaramuzza import _bracketed_root
    r = json.loads((real_data / "ocamcalib" / cam / "reference.json").read_text())
    r = r["results"]["urban_subpixel"]
    obs = json.loads((real_data / "ocamcalib" / cam / "urban_subpixel.obs.json").read_text())
    model = _model_from_stored(r, tuple(obs["image_size"]))
    ss, lim = model.ss, model.rho_lim
    a = np.trim_zeros(ss, "b")
    psi = np.linspace(1e-3, np.pi - 1e-3, 400)
    m = np.cos(psi) / np.sin(psi)                    # slope Z / n of the ray
    got = _bracketed_root(ss, m, lim)
    ref = np.full_like(m, np.nan)
    for i, mi in enumerate(m):
        c = a.copy()
        c[1] += mi
        z = np.roots(c[::-1])
        z = z[np.abs(z.imag) <= 1e-9 * np.maximum(1, np.abs(z))].real
        z = z[(z >= 0) & (z <= lim)]
        if len(z):
            ref[i] = z.min()
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    ok = np.isfinite(ref)
    assert ok.sum() > 100
    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-9, atol=1e-9 * lim)
