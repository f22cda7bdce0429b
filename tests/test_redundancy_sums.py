"""Data snooping's per-block normal-equation sums (``raycal.solver.redundancy``) without
``np.add.at``: the same sums in the same order, so the hat blocks, tests and refits are the same
bits as before (every snooping figure of BENCHMARKS.md unchanged)."""
import numpy as np

from raycal.solver import redundancy


def test_block_sums_are_add_at_bit_for_bit(rng):
    for trial in range(60):
        nb = int(rng.integers(1, 12))
        sizes = rng.integers(0, 80, nb)                    # empty blocks included
        K = int(sizes.sum())
        shape = [(9, 6), (6, 6), (6,), (1,)][trial % 4]    # Bb, Db, bl, and a 1-element row
        X = rng.normal(size=(K,) + shape) * 10.0 ** rng.uniform(-6, 6, (K,) + (1,) * len(shape))
        if K and trial % 5 == 0:
            X[: min(3, K)] = -0.0                          # −0 rows: add.at from zeros gives +0
        ref = np.zeros((nb,) + shape)
        np.add.at(ref, np.repeat(np.arange(nb), sizes), X)
        got = redundancy._block_sums(X, sizes)
        assert got.shape == ref.shape
        assert np.array_equal(got, ref) and np.array_equal(np.signbit(got), np.signbit(ref))


def test_batched_pinv_is_one_at_a_time(rng):
    Y = rng.normal(size=(10, 8, 6))
    D = np.swapaxes(Y, 1, 2) @ Y
    D[3] = np.outer(Y[3, 0], Y[3, 0])                      # a rank-1 block: the cut-off matters
    ref = np.stack([np.linalg.pinv(d, hermitian=True) for d in D])
    assert np.array_equal(redundancy._pinv_blocks(D), ref)
    assert redundancy._pinv_blocks(np.zeros((0, 6, 6))).shape == (0, 6, 6)
