"""cpp/include/raycal/central_models.hpp compiles with plain g++ (no Python) and passes its own
test program cpp/tests/test_central_models.cpp: dense-grid round trips of the Brown family,
Kannala–Brandt and Mei, block (SIMD / lockstep) vs scalar back projection (same NaN pattern, same
root), SSE2 vs AVX2 kernels bit-identical, the radial limit vs a brute-force scan — once with the
vector kernels and once on the portable path."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flags", [[], ["-DRAYCAL_CENTRAL_NO_VECTOR"]], ids=["vector", "portable"])
def test_central_models_program(tmp_path, flags):
    gxx = shutil.which("g++")
    if gxx is None:
        pytest.skip("g++ not available")
    exe = tmp_path / "test_central_models"
    cmd = [gxx, "-std=c++17", "-O2", "-Wall", "-Wno-psabi", *flags,
           "-I", str(ROOT / "cpp" / "include"),
           str(ROOT / "cpp" / "tests" / "test_central_models.cpp"), "-o", str(exe)]
    build = subprocess.run(cmd, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-3000:]
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "all central model tests passed" in run.stdout
