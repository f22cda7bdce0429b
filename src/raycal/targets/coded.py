"""Coded point groups and test-stand point fields (001 §2.5.3).

A coded group is four dots: the vertices ``V0, V1, V2`` of an equilateral triangle of side
``size`` and one interior dot ``D = λ0 V0 + λ1 V1 + λ2 V2``. Barycentric coordinates are affine
invariants, and a small group is imaged almost affinely (perspective and lens distortion are
smooth), so the sorted triple ``λ0 > λ1 > λ2`` read back from the four image points identifies the
group with no pose and no labelling: the interior dot is the one inside the triangle of the other
three, and the order of its barycentric weights names the vertices. The turning sense of
``V0 → V1 → V2`` (counter-clockwise in the object's x-y frame for even codes, clockwise for odd
ones) doubles the number of codes; an odd number of mirrors in the optical path flips it (pass
``mirrored=True`` to the decoder).

The triples are separated by at least 0.08 in every weight and have ``λ2 ≥ 0.1``, which leaves
±0.04 for the affine approximation and the point noise; 10 codes in all (:data:`CODES`).
A stand must keep a clear zone around every group: no other dot within 1.3× the group's radius
of its centre (the decoder, :func:`raycal.detect.coded.decode_groups`, checks it to reject chance
configurations of plain points).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..observations import Target

#: barycentric weights (λ0, λ1, λ2) of the interior dot, one triple per pair of codes
TRIPLES = np.array([[0.72, 0.18, 0.10], [0.64, 0.26, 0.10], [0.56, 0.34, 0.10],
                    [0.56, 0.26, 0.18], [0.48, 0.34, 0.18]])
CODES = tuple(range(2 * len(TRIPLES)))

_TRI = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3.0) / 2.0]])


def coded_group_points(code: int, size: float = 1.0) -> np.ndarray:
    """The four dots of group ``code`` in the group's own plane: ``(4, 2)`` = V0, V1, V2, D."""
    if int(code) not in CODES:
        raise InputError(f"coded group: code must be one of 0..{len(CODES) - 1}, got {code!r}")
    tri = _TRI.copy()
    if int(code) % 2 == 1:
        tri = tri * [1.0, -1.0]           # clockwise V0 → V1 → V2
    lam = TRIPLES[int(code) // 2]
    d = lam @ tri
    return np.vstack([tri, d]) * float(size)


def stand_target(points=None, groups=(), radius: float = 0.004, name: str = "stand") -> Target:
    """A 3-D point field (kind ``points``) with optional coded groups.

    ``points``: ``(N, 3)`` plain control points (ids ``0..N-1``). ``groups``: iterable of
    ``(code, origin, u, v, size)`` — group ``code`` placed at 3-D ``origin`` in the plane spanned by
    the unit vectors ``u`` (the group's x) and ``v`` (its y), triangle side ``size`` (metres); its
    four dots get the next ids. ``extra["groups"]`` lists ``{"code", "ids"}`` (ids in the order
    V0, V1, V2, D) and ``extra["radius"]`` the dot radius.
    """
    pts = [] if points is None else [np.asarray(points, dtype=np.float64).reshape(-1, 3)]
    n = 0 if points is None else len(pts[0])
    glist = []
    used = set()
    for g in groups:
        code, origin, u, v, size = g
        if int(code) in used:
            raise InputError(f"stand target: coded group {code} appears twice")
        used.add(int(code))
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        if abs(np.linalg.norm(u) - 1) > 1e-9 or abs(np.linalg.norm(v) - 1) > 1e-9 or abs(u @ v) > 1e-9:
            raise InputError(f"stand target: group {code} axes u, v must be orthonormal")
        q = coded_group_points(code, size)
        P = np.asarray(origin, float) + q[:, :1] * u + q[:, 1:] * v
        glist.append({"code": int(code), "ids": list(range(n, n + 4))})
        pts.append(P)
        n += 4
    if n == 0:
        raise InputError("stand target: needs points or coded groups")
    allp = np.vstack(pts)
    if radius <= 0:
        raise InputError("stand target: radius must be positive")
    extra = {"radius": float(radius)}
    if glist:
        extra["groups"] = glist
    return Target(name, "points", np.arange(n, dtype=np.int64), allp, extra)
