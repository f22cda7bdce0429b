"""Shared fixtures. ``real_data`` is the small real subset kept in the repository (tests/data/real,
see its README); the full development sets outside the repository are read only by benchmarks."""
from __future__ import annotations

import os
from pathlib import Path

# One BLAS thread per test process (and per CLI subprocess, which inherits the environment): the
# suite runs one worker per core (pytest-xdist, `-n auto` in pyproject.toml), and BLAS threads on
# top of that would oversubscribe the cores. Set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT / "tests" / "data" / "real"


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core, at most four (each worker holds a few hundred MB)."""
    return max(1, min(4, os.cpu_count() or 1))


@pytest.fixture(scope="session")
def real_data() -> Path:
    return REAL


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def numeric_jacobian(f, x, eps=1e-6):
    """Central finite differences of ``f: (n,) -> (m,)`` at ``x``; returns ``(m, n)``."""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for k in range(x.size):
        h = eps * max(1.0, abs(x[k]))
        xp = x.copy(); xp[k] += h
        xm = x.copy(); xm[k] -= h
        cols.append((np.asarray(f(xp)) - np.asarray(f(xm))) / (2 * h))
    return np.stack(cols, -1)


def cli_env(**extra) -> dict:
    """Environment for ``python -m raycal`` subprocesses: the same raycal the tests import (the
    installed package in CI, ``src/`` in a development checkout), not whatever ``src/`` holds."""

    import raycal
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(raycal.__file__).resolve().parents[1])
    env.update(extra)
    return env
