"""Checks every registered camera model must pass, on its own example (test values beside the
model): round trip project(backproject(p)) == p over a dense grid of its valid region, analytic
Jacobians against central finite differences, model-file round trip bit-exact."""
from __future__ import annotations

import numpy as np
import pytest

import raycal
from raycal.models import registry

from conftest import numeric_jacobian


def _examples():
    out = []
    for name in registry.names():
        cls = registry.get(name)
        try:
            m = cls.example_model()
        except NotImplementedError:
            continue
        out.append(pytest.param(m, id=name))
    return out


EXAMPLES = _examples()


def _grid(m, n=61):
    w, h = m.image_size
    x, y = np.meshgrid(np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n))
    return np.stack([x.ravel(), y.ravel()], -1)


@pytest.mark.parametrize("model", EXAMPLES)
def test_roundtrip_dense_grid(model):
    q = _grid(model)
    L = model.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    assert ok.mean() > 0.3, "valid region suspiciously small"
    d, mom = L[ok, :3], L[ok, 3:]
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(d * mom, -1), 0.0, atol=1e-9)
    # a point 3 m along each ray: foot point of the moment + 3 d
    foot = np.cross(d, mom)
    P = foot + 3.0 * d
    q2 = model.project(P)
    err = np.linalg.norm(q2 - q[ok], axis=-1)
    assert np.nanmax(err) < 1e-9, f"max round-trip error {np.nanmax(err):.3g} px"
    assert np.all(np.isfinite(q2))


@pytest.mark.parametrize("model", EXAMPLES)
def test_project_jacobians(model, rng):
    q = _grid(model, 9)
    L = model.backproject(q)
    ok = np.all(np.isfinite(L), -1)
    P = (np.cross(L[ok, :3], L[ok, 3:]) + 2.0 * L[ok, :3])[::3]
    uv, JP, Jt = model.project(P, jacobians=True)
    for k in range(len(P)):
        Jn = numeric_jacobian(lambda X: model.project(X[None])[0], P[k])
        np.testing.assert_allclose(JP[k], Jn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jn).max()))
        Jtn = numeric_jacobian(lambda th: model.with_params(th).project(P[k][None])[0],
                               model.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-6, atol=1e-6 * max(1, np.abs(Jtn).max()))


@pytest.mark.parametrize("model", EXAMPLES)
def test_backproject_jacobians(model):
    q = _grid(model, 7)
    L = model.backproject(q)
    q = q[np.all(np.isfinite(L), -1)][::2]
    L, Jq, Jt = model.backproject(q, jacobians=True)
    for k in range(len(q)):
        Jn = numeric_jacobian(lambda x: model.backproject(x[None])[0], q[k], eps=1e-4)
        np.testing.assert_allclose(Jq[k], Jn, rtol=1e-5, atol=1e-7)
        Jtn = numeric_jacobian(lambda th: model.with_params(th).backproject(q[k][None])[0],
                               model.params)
        np.testing.assert_allclose(Jt[k], Jtn, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("model", EXAMPLES)
def test_modelfile_roundtrip_bit_exact(model, tmp_path):
    m = model.copy()
    n = m.n_params
    A = np.random.default_rng(1).normal(size=(n, n)) * 1e-3
    m.covariance = A @ A.T
    raycal.save(m, tmp_path / "m.json")
    m2 = raycal.load(tmp_path / "m.json")
    assert m2.kind == m.kind and m2.image_size == m.image_size
    assert np.array_equal(m2.params, m.params)
    assert np.array_equal(m2.covariance, m.covariance)
    for k, v in m.arrays().items():
        assert np.array_equal(m2.arrays()[k], v)
    q = _grid(m, 11)
    np.testing.assert_array_equal(m2.backproject(q), m.backproject(q))
