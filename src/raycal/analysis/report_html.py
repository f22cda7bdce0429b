"""The calibration report as one self-contained HTML file: the figures of
:mod:`raycal.analysis.report` drawn with matplotlib and inlined as base64 PNG (no network, no
side files), and the summary tables."""
from __future__ import annotations

import base64
import html
import io

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    _plt().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _image_axes(size, title):
    plt = _plt()
    w, h = size
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * h / w + 0.6))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    return fig, ax


def _heat(ax, fig, xs, ys, z, label, step, cmap="viridis", log=False):
    from matplotlib.colors import LogNorm
    norm = None
    fin = z[np.isfinite(z) & (z > 0)]
    if log and fin.size and fin.max() > 3 * fin.min():
        norm = LogNorm(vmin=fin.min(), vmax=fin.max())
    im = ax.imshow(z, extent=(xs[0] - step / 2, xs[-1] + step / 2, ys[-1] + step / 2,
                              ys[0] - step / 2), cmap=cmap, interpolation="nearest", norm=norm)
    fig.colorbar(im, ax=ax, label=label, shrink=0.8)
    return im


def fig_residual_vectors(data):
    v = data["views"]
    q = np.concatenate([x["pixels"] for x in v])
    r = np.concatenate([x["residuals"] for x in v])
    inl = np.concatenate([x["inliers"] for x in v])
    mag = np.linalg.norm(r, axis=-1)
    scale = np.nanpercentile(mag[inl], 95) if inl.any() else 1.0
    w, _ = data["summary"]["image_size"]
    k = 0.04 * w / max(scale, 1e-12)                  # 95th percentile drawn 4 % of the width
    fig, ax = _image_axes(data["summary"]["image_size"],
                          f"residual vectors (model − observed), ×{k:.3g}")
    ax.quiver(q[inl, 0], q[inl, 1], k * r[inl, 0], k * r[inl, 1], mag[inl], angles="xy",
              scale_units="xy", scale=1, cmap="plasma", width=0.002)
    ax.plot([], [], " ", label=f"arrow of {scale:.3g} px = {k * scale:.0f} px on the plot")
    ax.legend(loc="lower right", fontsize=8)
    return "Residual vectors over the image", _png(fig), \
        "Inlier residuals of every view (robust pose, intrinsics fixed). A pattern (swirl, radial " \
        "trend) means the model does not fit; noise-like arrows mean it does."


def fig_histogram(data):
    plt = _plt()
    v = data["views"]
    r = np.concatenate([x["residuals"] for x in v])
    inl = np.concatenate([x["inliers"] for x in v])
    mag = np.linalg.norm(r, axis=-1)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    fin = np.isfinite(mag)
    hi = np.nanpercentile(mag[fin], 99.5) if fin.any() else 1.0
    bins = np.linspace(0, max(hi, 1e-9), 50)
    a1.hist(mag[inl], bins=bins, color="tab:blue", label="inliers")
    a1.hist(mag[~inl & fin], bins=bins, color="tab:red", label="rejected")
    a1.set_xlabel("|residual| (px)")
    a1.set_ylabel("points")
    a1.legend()
    a1.set_title("residual histogram")
    names = [x["image"] or f"view {x['view']}" for x in v]
    rms = [np.sqrt(np.mean(np.sum(x["residuals"][x["inliers"]] ** 2, -1)))
           if x["inliers"].any() else np.nan for x in v]
    a2.bar(range(len(v)), rms, color="tab:green")
    a2.set_xticks(range(len(v)))
    a2.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    a2.set_ylabel("RMS (px, inliers)")
    a2.set_title("per-view RMS")
    return "Residual histogram and per-view RMS", _png(fig), \
        "A view whose RMS stands out is worth looking at (blur, a misdetected corner, a bent board)."


def fig_coverage(data):
    v = data["views"]
    size = data["summary"]["image_size"]
    q = np.concatenate([x["pixels"] for x in v])
    fig, ax = _image_axes(size, "coverage of the observations")
    w, h = size
    H, xe, ye = np.histogram2d(q[:, 0], q[:, 1], bins=(12, max(2, round(12 * h / w))),
                               range=[[-0.5, w - 0.5], [-0.5, h - 0.5]])
    im = ax.imshow(H.T, extent=(xe[0], xe[-1], ye[-1], ye[0]), cmap="Greens", alpha=0.8)
    fig.colorbar(im, ax=ax, label="points per cell", shrink=0.8)
    for x in v:
        ax.plot(x["pixels"][:, 0], x["pixels"][:, 1], ".", ms=2)
    return "Coverage map", _png(fig), \
        "Where the calibration has seen the board. Empty cells, especially corners, are where " \
        "the model extrapolates."


def fig_uncertainty(data):
    n = data["next"]
    step = float(n["xs"][1] - n["xs"][0]) if len(n["xs"]) > 1 else 1.0
    fig, ax = _image_axes(data["summary"]["image_size"], "projection uncertainty (1σ)")
    _heat(ax, fig, n["xs"], n["ys"], n["sigma_map"], "σ (px, log scale)", step, log=True)
    q = np.concatenate([x["pixels"] for x in data["views"]])
    ax.plot(q[:, 0], q[:, 1], ".", ms=1, color="w", alpha=0.35)
    return "Projection-uncertainty map", _png(fig), \
        f"σ of re-projecting each pixel's ray through the calibrated intrinsics " \
        f"(first order, from the parameter covariance): mean {n['now_mean_sigma_px']:.3g} px, " \
        f"max {n['now_max_sigma_px']:.3g} px. It excludes model error."


def _pinhole_ref(model):
    p = model.param_dict()
    c = model.project(np.array([[0.0, 0.0, 1.0]]))[0]
    if "fx" in p and "fy" in p:
        return p["fx"], p["fy"], c
    q1 = model.project(np.array([[1e-3, 0.0, 1.0], [0.0, 1e-3, 1.0]]))
    return (q1[0, 0] - c[0]) / 1e-3, (q1[1, 1] - c[1]) / 1e-3, c


def fig_distortion(model):
    from .report import grid
    step = max(4, max(model.image_size) // 96)
    xs, ys, q = grid(model, step)
    d = model.backproject(q)[:, :3]
    fx, fy, c = _pinhole_ref(model)
    with np.errstate(invalid="ignore", divide="ignore"):
        front = d[:, 2] > 0.05
        pin = np.stack([fx * d[:, 0] / d[:, 2] + c[0], fy * d[:, 1] / d[:, 2] + c[1]], -1)
        disp = np.where(front, np.linalg.norm(pin - q, axis=-1), np.nan).reshape(len(ys), len(xs))
    fig, ax = _image_axes(model.image_size, "distortion: displacement from a pinhole")
    _heat(ax, fig, xs, ys, disp, "|pinhole − model| (px)", step, cmap="magma")
    if np.isfinite(disp).sum() > 4:
        X, Y = np.meshgrid(xs, ys)
        lv = np.nanpercentile(disp, [25, 50, 75, 90])
        lv = np.unique(np.round(lv, 3))
        if len(lv) > 1:
            cs = ax.contour(X, Y, disp, levels=lv, colors="w", linewidths=0.7)
            ax.clabel(cs, fontsize=7, fmt="%.3g")
    return "Distortion map", _png(fig), \
        f"How far each pixel lies from where a distortion-free pinhole with the same focal " \
        f"lengths ({fx:.1f}, {fy:.1f} px) and centre ({c[0]:.1f}, {c[1]:.1f}) would image its " \
        "ray (rays beyond ≈87° off axis are blank)."


def fig_rejected(data):
    v = data["views"]
    fig, ax = _image_axes(data["summary"]["image_size"], "rejected points")
    q = np.concatenate([x["pixels"] for x in v])
    inl = np.concatenate([x["inliers"] for x in v])
    ax.plot(q[inl, 0], q[inl, 1], ".", ms=2.5, color="tab:blue", label=f"kept ({inl.sum()})")
    ax.plot(q[~inl, 0], q[~inl, 1], "x", ms=6, color="tab:red",
            label=f"rejected by the robust pose ({(~inl).sum()})")
    ax.legend(loc="lower right", fontsize=8)
    rows = [(x["image"] or f"view {x['view']}", int((~x["inliers"]).sum())) for x in v
            if (~x["inliers"]).any()]
    text = ("Rejected per view: " + ", ".join(f"{a}: {b}" for a, b in rows)) if rows else \
        "No point was rejected."
    return "Rejected points", _png(fig), text


def fig_next_views(data):
    n = data["next"]
    step = float(n["xs"][1] - n["xs"][0]) if len(n["xs"]) > 1 else 1.0
    fig, ax = _image_axes(data["summary"]["image_size"],
                          "which views next: the 3 best board placements")
    _heat(ax, fig, n["xs"], n["ys"], n["sigma_map"], "σ now (px, log scale)", step, log=True)
    iy, ix = np.unravel_index(np.nanargmax(n["sigma_map"]), n["sigma_map"].shape)
    ax.plot(n["xs"][ix], n["ys"][iy], "*", ms=16, color="r", label="highest uncertainty")
    colours = ["#ff4040", "#ffa040", "#ffff60"]
    for k, c in enumerate(n["candidates"][:3]):
        b = c["board_px"]
        import cv2
        hull = cv2.convexHull(b.astype(np.float32)).reshape(-1, 2)
        hull = np.vstack([hull, hull[:1]])
        ax.plot(hull[:, 0], hull[:, 1], "-", lw=2, color=colours[k])
        ax.plot(b[:, 0], b[:, 1], ".", ms=4, color=colours[k],
                label=f"#{k + 1}: region {c['region']}, {c['tilt']} → mean σ "
                      f"{c['mean_sigma_px']:.3g} px")
    ax.legend(loc="lower right", fontsize=7)
    return "Which views next", _png(fig), None


def _table(rows, head=None):
    h = "" if head is None else "<tr>" + "".join(f"<th>{html.escape(str(x))}</th>" for x in head) + "</tr>"
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in r) + "</tr>"
                   for r in rows)
    return f"<table>{h}{body}</table>"


def _f(x, fmt=".4g"):
    return "—" if x is None else format(x, fmt)


CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;
text-align:right}th{background:#eee}figure{margin:1.5em 0}img{max-width:100%}
figcaption{color:#444;font-size:0.9em}h2{border-bottom:1px solid #ccc}"""


def _page(title, sections, figures):
    figs = "".join(
        f'<figure class="figure"><h2>{html.escape(t)}</h2>'
        f'<img alt="{html.escape(t)}" src="data:image/png;base64,{b}">'
        + (f"<figcaption>{html.escape(c)}</figcaption>" if c else "") + "</figure>"
        for t, b, c in figures)
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{sections}{figs}"
            "</body></html>\n")


def render(model, data, title) -> tuple[str, int]:
    """``(html, number of figures)`` of a calibration report."""
    s = data["summary"]
    rows = [("model", s["model"]), ("image size", f"{s['image_size'][0]}×{s['image_size'][1]}"),
            ("views posed / in file", f"{s['views']} / {s['views_in_file']}"),
            ("points / rejected", f"{s['points']} / {s['rejected']}"),
            ("RMS, all points (px per point)", _f(s["rms_all_px"])),
            ("RMS, robust: inliers (px per point)", _f(s["rms_robust_px"])),
            ("RMS stored by the calibration (px)", _f(s["calibration_rms_px"])),
            ("σ̂0 (variance factor, 1 = noise as expected)", _f(s["sigma0"]))]
    if "heldout_rms_px" in s:
        rows.append(("held-out RMS, test file (px per point)",
                     f"{_f(s['heldout_rms_px'])} ({s['heldout_views']} views, "
                     f"{s['heldout_points']} points)"))
    params = [(k, f"{v:.8g}", _f(s["sigma"].get(k)), s["units"].get(k, ""))
              for k, v in s["parameters"].items()]
    sec = ("<h2>Summary</h2>" + _table(rows)
           + "<p>All RMS figures are per point, sqrt(mean(dx²+dy²)), with the intrinsics fixed and "
             "each view re-posed robustly (the protocol of <code>raycal evaluate</code>).</p>"
           + "<h2>Parameters</h2>" + _table(params, ("parameter", "value", "σ", "unit")))
    figures = [fig_residual_vectors(data), fig_histogram(data), fig_coverage(data)]
    if "next" in data:
        figures.append(fig_uncertainty(data))
    figures.append(fig_distortion(model))
    figures.append(fig_rejected(data))
    if "next" in data:
        n = data["next"]
        figures.append(fig_next_views(data))
        best = n["candidates"][:5]
        sec_next = ("<h2>Which views next</h2><p>Highest projection uncertainty: "
                    f"{n['now_max_sigma_px']:.3g} px (mean {n['now_mean_sigma_px']:.3g} px). "
                    f"Board placements at {n['distance_m']:.2f} m (the median distance of the "
                    "observed boards), ranked by the mean σ over the image they would leave "
                    "(the information of one more view, its pose eliminated):</p>"
                    + _table([(i + 1, f"{c['region'][0]},{c['region'][1]}",
                               f"({c['centre_px'][0]:.0f}, {c['centre_px'][1]:.0f})", c["tilt"],
                               f"{c['mean_sigma_px']:.3g}", f"{c['max_sigma_px']:.3g}")
                              for i, c in enumerate(best)],
                             ("rank", "region col,row (0,0 = top left)", "centre px", "tilt",
                              "mean σ after (px)", "max σ after (px)")))
    else:
        sec_next = ("<h2>Which views next</h2><p>The model has no parameter covariance, so "
                    "there is no uncertainty map and no next-view advice.</p>")
    return _page(title, sec + sec_next, figures), len(figures)


def render_diff(A, B, d, title) -> tuple[str, int]:
    """``(html, number of figures)`` of the projection difference of two models."""
    plt = _plt()
    f, s = d["fields"], d["summary"]
    q = f["pixels"]
    figs = []
    for key, label, name in (("reproj_px", "reprojection difference (px)", "Projection difference"),
                             ("angle_deg", "ray angle (deg)", "Ray angle difference")):
        fig, ax = _image_axes(A.image_size, label)
        sc = ax.scatter(q[:, 0], q[:, 1], c=f[key], s=9, marker="s", cmap="inferno")
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
        figs.append((name, _png(fig), None))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    r = f["reproj_px"][np.isfinite(f["reproj_px"])]
    ax.hist(r, bins=50, color="tab:purple")
    ax.set_xlabel("reprojection difference (px)")
    ax.set_ylabel("pixels")
    figs.append(("Histogram of the projection difference", _png(fig), None))
    rows = [("A", A.kind), ("B", B.kind), ("pixels valid in both", s["pixels"]),
            ("reprojection mean / max (px)", f"{s['mean_px']:.4g} / {s['max_px']:.4g}"),
            ("ray angle mean / p95 / max (deg)",
             f"{s['mean_deg']:.4g} / {s['p95_deg']:.4g} / {s['max_deg']:.4g}"),
            (f"ray distance at {s['distance_m']:g} m mean / max (mm)",
             f"{s['mean_mm']:.4g} / {s['max_mm']:.4g}")]
    sec = ("<h2>Summary</h2>" + _table(rows) + "<p>For each pixel: the ray of A, the point "
           f"{s['distance_m']:g} m along it, and where B projects that point (as "
           "<code>raycal compare</code>; mrcal's show-projection-diff without fitting a rotation)."
           "</p>")
    return _page(title, sec, figs), len(figs)
