"""Pose-independent rays of the renderer's sample lattice for one camera, built once.

``render_target`` traces one ray per pixel corner (the lattice) and interpolates the sub-pixel
samples inside cells whose four corners hit the target; a view of the same camera at another
pose needs the same back-projections again. ``RayLattice(camera, supersample)`` computes them
once (and the sub-sample rays the renderer traces exactly in cells next to pixels without a
ray), so rendering a series of views costs one back-projection of the image instead of one per
view: ``rays = RayLattice(cam, 2); [render_target(cam, tgt, r, t, supersample=2, rays=rays) ...]``.

For central cameras it also stores, per lattice cell, ``kappa``: an upper bound of the distance
between the unit ray of any of the cell's sub-samples and that of any of its corners (``inf``
where a sub-sample has no ray). A cell whose corner misses the target plane cannot contain a sample
that hits the target within distance ``D`` when ``kappa < |v_h| / D`` (|v · d| is 1-Lipschitz in
the unit direction ``d``); the renderer then skips tracing it without changing a single sample.
The camera must not change after the lattice is built (``render_target`` checks the identity).
Memory: 3 (central) or 6 float64 per pixel corner, plus one float64 per pixel.
"""
from __future__ import annotations

import numpy as np


def sample_offsets(ss: int) -> np.ndarray:
    """Sub-sample offsets ``(i + ½)/s − ½`` of a pixel (the renderer's box filter)."""
    return (np.arange(ss) + 0.5) / ss - 0.5


def corners4(m):
    """The four corner values of every lattice cell: ``(top-left, top-right, bottom-left,
    bottom-right)`` views of a ``(rows + 1, cols + 1, ...)`` lattice array."""
    return m[:-1, :-1], m[:-1, 1:], m[1:, :-1], m[1:, 1:]


def _unit(d):
    return d / np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)[..., None]


def _dist(a, b):
    e = a - b
    return np.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2 + e[..., 2] ** 2)


class RayLattice:
    """Back-projections of the render lattice of ``camera`` at ``supersample`` (see the module)."""

    def __init__(self, camera, supersample: int = 4, chunk_rows: int = 32):
        self.camera = camera
        self.ss = ss = int(supersample)
        self.central = bool(getattr(camera, "central", False))
        w, h = (int(v) for v in camera.image_size)
        self.size = (w, h)
        k = 3 if self.central else 6
        self.lattice = np.empty((h + 1, w + 1, k))
        self.noray = np.empty((h + 1, w + 1), bool)
        self.kappa = np.full((h, w), np.inf) if self.central else None
        lx = np.arange(w + 1) - 0.5
        off = sample_offsets(ss)
        sx = (np.arange(w)[:, None] + off[None]).ravel()
        idx, rays = [], []
        for y0 in range(0, h, chunk_rows):
            y1 = min(h, y0 + chunk_rows)
            nr = y1 - y0
            LX, LY = np.meshgrid(lx, np.arange(y0, y1 + 1) - 0.5)
            L = camera.backproject(np.stack([LX.ravel(), LY.ravel()], -1))
            self.lattice[y0:y1 + 1] = L[:, :k].reshape(nr + 1, w + 1, k)
            self.noray[y0:y1 + 1] = ~np.all(np.isfinite(L), -1).reshape(nr + 1, w + 1)
            nrc = np.logical_or.reduce(corners4(self.noray[y0:y1 + 1]))      # (nr, w)
            sy = (np.arange(y0, y1)[:, None] + off[None]).ravel()
            if self.central:
                todo = np.ones((nr, w), bool)          # every cell: kappa
            else:
                todo = nrc                              # only the cells traced exactly
            rows = np.flatnonzero(todo.any(1))
            if rows.size == 0:
                continue
            r0, r1 = rows[0], rows[-1] + 1
            SX, SY = np.meshgrid(sx, sy[r0 * ss:r1 * ss])
            cellm = np.repeat(np.repeat(todo[r0:r1], ss, 0), ss, 1)
            q = np.stack([SX[cellm], SY[cellm]], -1)
            Ls = camera.backproject(q)
            nos = ~np.all(np.isfinite(Ls), -1)
            flat = (np.nonzero(cellm)[0] + (y0 + r0) * ss) * (w * ss) + np.nonzero(cellm)[1]
            if self.central:
                ds = _unit(Ls[:, :3])
                D = np.full((r1 - r0, ss, w, ss, 3), np.nan)
                D.reshape(-1, 3)[cellm.ravel()] = ds
                dl = _unit(self.lattice[y0 + r0:y0 + r1 + 1])
                # an upper bound of max over samples s and corners c of |d_s − d_c|:
                # max_s |d_s − d_00| + max_c |d_00 − d_c| (NaN, no ray, propagates)
                c00, c01, c10, c11 = corners4(dl)
                e = D - c00[:, None, :, None, :]
                e2 = e[..., 0] ** 2 + e[..., 1] ** 2 + e[..., 2] ** 2          # (r, ss, w, ss)
                m2 = e2[:, 0, :, 0]
                for i in range(ss):
                    for j in range(ss):
                        m2 = np.maximum(m2, e2[:, i, :, j])
                kap = np.sqrt(m2) + np.maximum(np.maximum(_dist(c00, c01), _dist(c00, c10)), _dist(c00, c11))
                kap[~np.isfinite(kap)] = np.inf
                self.kappa[y0 + r0:y0 + r1] = kap
                keep = np.repeat(np.repeat(nrc[r0:r1], ss, 0), ss, 1)[cellm]
            else:
                keep = np.ones(len(q), bool)
            keep &= ~nos
            idx.append(flat[keep])
            rays.append(Ls[keep][:, :k])
        #: the sub-samples WITH a ray in the cells with a corner without one (the others have
        #: no ray): flat index into the (h·ss, w·ss) sample image (ascending) and their rays
        self.nr_index = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        self.nr_rays = np.concatenate(rays) if rays else np.zeros((0, k))
        self.nr_cell = np.logical_or.reduce(corners4(self.noray))

    def matches(self, camera, supersample) -> bool:
        return camera is self.camera and int(supersample) == self.ss

    def lattice_rows(self, y0, y1):
        """Rays of lattice rows ``y0 .. y1`` (inclusive), ``((y1 − y0 + 1)(w + 1), k)``."""
        return self.lattice[y0:y1 + 1].reshape(-1, self.lattice.shape[-1])

    def nr_samples(self, y0, y1):
        """Slice of the stored exact samples in sample rows of pixel rows ``y0 .. y1 − 1``."""
        w = self.size[0] * self.ss
        a, b = np.searchsorted(self.nr_index, [y0 * self.ss * w, y1 * self.ss * w])
        return slice(int(a), int(b))
