"""One rotation (``(3,)`` / ``(3, 3)``) takes ``so3``'s scalar path; it must give the values of
the broadcasting path bit for bit — angles near 0 (the series), ordinary ones, near π (``log``'s
axis branch) and exactly 0."""
import numpy as np

from raycal.geometry import so3


def _vectors(rng):
    vs = [rng.normal(size=3) * s for s in (1e-7, 5e-5, 1e-3, 0.3, 1.0, 3.0) for _ in range(300)]
    vs += [v / np.linalg.norm(v) * (np.pi - e) for v in rng.normal(size=(100, 3))
           for e in (1e-2, 2e-3, 5e-4)]
    return vs + [np.zeros(3), np.array([1e-4, 0.0, 0.0])]


def test_one_rotation_is_the_broadcast_one(rng):
    for v in _vectors(rng):
        assert so3.exp(v).tobytes() == so3.exp(v[None])[0].tobytes()
        assert so3.left_jacobian(v).tobytes() == so3.left_jacobian(v[None])[0].tobytes()
        R = so3.exp(v[None])[0]
        assert so3.log(R).tobytes() == so3.log(R[None])[0].tobytes()


def test_one_rotation_round_trip(rng):
    # exp ∘ log is the identity on [0, π) (the scalar path's log, the truth's rotation vector)
    for v in _vectors(rng):
        th = np.linalg.norm(v)
        if th < np.pi - 1e-3:
            np.testing.assert_allclose(so3.log(so3.exp(v)), v, atol=1e-12 * max(th, 1.0))
