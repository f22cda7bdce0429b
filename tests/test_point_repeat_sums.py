"""The point-repeat test's per-point sums (``target_variance._sums_by_point``) against adding
``Jk.T @ Jk`` and ``Jk.T @ rk`` one point at a time into a dict (the loop they replace): the same
bits, the same key order, so the test's F, p-value and moment σ are unchanged."""
import numpy as np

from raycal.calibrate import target_variance as tv


def test_sums_by_point_are_the_one_at_a_time_sums(rng):
    for trial in range(20):
        n_keys = int(rng.integers(1, 60))
        index, keys, JJ, Jr = {}, [], [], []
        A, b, n = {}, {}, {}
        for v in range(int(rng.integers(1, 12))):               # views
            ids = rng.choice(n_keys, int(rng.integers(0, n_keys + 1)), replace=False)
            Jw = rng.normal(size=(len(ids), 2, 3)) * 10.0 ** rng.uniform(-4, 4, (len(ids), 1, 1))
            rw = rng.normal(size=(len(ids), 2))
            keys.append([index.setdefault(("t", int(i)), len(index)) for i in ids])
            JJ.append(np.swapaxes(Jw, 1, 2) @ Jw)
            Jr.append((np.swapaxes(Jw, 1, 2) @ rw[..., None])[..., 0])
            for i, Jk, rk in zip(ids, Jw, rw):                   # the reference
                key = ("t", int(i))
                A[key] = A.get(key, 0.0) + Jk.T @ Jk
                b[key] = b.get(key, 0.0) + Jk.T @ rk
                n[key] = n.get(key, 0) + 1
        A2, b2, n2 = tv._sums_by_point(keys, JJ, Jr, len(index))
        assert list(A) == list(index)                            # first-appearance order
        for key, p in index.items():
            assert np.array_equal(A2[p], A[key]) and np.array_equal(b2[p], b[key])
            assert n2[p] == n[key]


def test_point_keys_number_points_in_order_of_first_appearance(rng):
    """``_point_keys`` (one ``np.unique`` over all views) against the dict filled point after
    point that it replaces: the same key of every point, several targets, negative and sparse
    ids, an empty view."""
    for trial in range(30):
        views, index, ref = [], {}, []
        for v in range(int(rng.integers(1, 10))):
            t = int(rng.integers(0, 3))
            ids = rng.choice(np.arange(-50, 400, 7), int(rng.integers(0, 40)), replace=False)
            views.append((t, ids))
            ref.append([index.setdefault((t, int(i)), len(index)) for i in ids])
        keys, n = tv._point_keys(views)
        assert n == len(index)
        assert [list(map(int, k)) for k in keys] == ref
