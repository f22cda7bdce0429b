"""Finding targets in images, with a covariance for every detected point.

API
    ``detect_chessboard(image, cols, rows) -> Detection | None``   (:mod:`.chessboard`)
    ``detect_charuco(image, target) -> Detection | None``          (:mod:`.charuco`)
    ``detect_circle_grid(image, target, ...) -> Detection | None``  (:mod:`.circles`)
    ``detect_image(image, target) -> Detection | None``             dispatch on ``target.kind``
    ``detect_images(paths, target) -> Observations``               one view per detected image
    ``detect_stand(image, target, camera, pose=None)``              3-D dot stands with coded groups
                                                                   (:mod:`.coded`)
    ``correct_centres(det, camera, target, rvec, tvec)``            ellipse-centre bias (:mod:`.circles`)

A :class:`Detection` holds ``ids (K,)``, ``pixels (K, 2)`` and ``cov_px (K, 2, 2)`` (px², estimated
from the image: :mod:`.covariance`, :mod:`.refine`). Pixel convention: CONVENTIONS §1 (integer
coordinates at pixel centres).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..observations import Observations, Target, View
from .chessboard import Detection, detect_chessboard  # noqa: F401

__all__ = ["Detection", "detect_chessboard", "detect_charuco", "detect_circle_grid", "detect_image",
           "detect_images", "detect_stand", "correct_centres", "read_gray", "probe_chessboard_size"]


def detect_charuco(image, target, **kw):
    from .charuco import detect_charuco as f
    return f(image, target, **kw)


def detect_circle_grid(image, target, **kw):
    from .circles import detect_circle_grid as f
    return f(image, target, **kw)


def detect_stand(image, target, camera, pose=None, **kw):
    from .coded import detect_stand as f
    return f(image, target, camera, pose, **kw)


def correct_centres(det, camera, target, rvec, tvec):
    from .circles import correct_centres as f
    return f(det, camera, target, rvec, tvec)


def read_gray(path) -> np.ndarray:
    """Read an image file as 8-bit grey; :class:`InputError` naming the file when unreadable."""
    import cv2
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: image file not found")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"{p}: cannot read the image (not an image file OpenCV can decode?)")
    return img


def detect_image(image, target: Target, *, mirrored: bool | None = False, partial: bool = False):
    """Detect ``target`` (by its kind) in one grey image; ``None`` when not found."""
    kind = target.kind
    if kind == "chessboard":
        cols, rows = int(target.extra["cols"]), int(target.extra["rows"])
        return detect_chessboard(image, cols, rows, mirrored=mirrored, partial=partial)
    if kind == "charuco":
        return detect_charuco(image, target)
    if kind == "circles":
        return detect_circle_grid(image, target)
    raise InputError(f"target {target.name!r}: kind {kind!r} cannot be detected automatically "
                     "(points fields need raycal.detect.coded with an approximate pose)")


def probe_chessboard_size(image, cols: int, rows: int) -> tuple[int, int] | None:
    """When a ``cols × rows`` board is not found: the inner-corner size of a chessboard that is
    (checked by a full detection), among the size OpenCV's ``CALIB_CB_LARGER`` search reports and
    the sizes one corner off; None when none is found."""
    import cv2
    cand = []
    try:
        ok, c, meta = cv2.findChessboardCornersSBWithMeta(
            image, (3, 3), cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_LARGER)
        if ok and meta is not None:
            cand += [(int(meta.shape[1]), int(meta.shape[0])), (int(meta.shape[0]), int(meta.shape[1]))]
    except cv2.error:
        pass
    cand += [(cols + dc, rows + dr) for dc in (-1, 0, 1) for dr in (-1, 0, 1) if dc or dr]
    seen = set()
    for cc, rr in cand:
        if (cc, rr) in seen or cc < 2 or rr < 2 or (cc, rr) == (cols, rows):
            continue
        seen.add((cc, rr))
        ok, _ = cv2.findChessboardCornersSB(image, (cc, rr), cv2.CALIB_CB_EXHAUSTIVE)
        if ok and detect_chessboard(image, cc, rr, mirrored=None) is not None:
            return cc, rr
    return None


def detect_images(paths, target: Target, *, mirrored: bool | None = False, partial: bool = False,
                  progress_desc: str = "detect") -> Observations:
    """Detect ``target`` in every image; one view per image where it is found.

    All images must be readable and of one size (:class:`InputError` otherwise, before any
    detection result is returned). Views carry ``cov_px`` and ``extra`` (detector method,
    noise level). Images without a detection are listed in ``Observations.extra["undetected"]``.
    """
    from ..progress import track
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("detect: no images given")
    views = []
    size = None
    missed = []
    for p in track(paths, desc=progress_desc):
        img = read_gray(p)
        s = (int(img.shape[1]), int(img.shape[0]))
        if size is None:
            size = s
        elif s != size:
            raise InputError(f"{p}: image size {s[0]}x{s[1]} differs from {size[0]}x{size[1]} of "
                             f"{paths[0]}; one observation file holds one camera")
        det = detect_image(img, target, mirrored=mirrored, partial=partial)
        if det is None or det.n == 0:
            missed.append(p)
            continue
        extra = {"detector": det.extra.get("method", "")}
        if "sigma_n" in det.extra:
            extra["noise_sigma"] = round(float(det.extra["sigma_n"]), 4)
        if det.extra.get("partial"):
            extra["partial"] = True
        views.append(View(p, target.name, det.ids.astype(np.int64), det.pixels, det.cov_px, extra))
    obs = Observations(size, {target.name: target}, views, "m",
                       f"raycal detect ({target.kind})", {})
    if missed:
        obs.extra["undetected"] = missed
    return obs
