"""The embeddable C++ runtime compiles with plain g++ (no Python, no OpenCV) and passes its own
test program cpp/tests/test_runtime.cpp (integer shifts exact, bilinear = exact weighted mean
within rounding, mono8 / RGB8 / 16-bit / 4-channel, threads identical, spans, C2W directions)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flags", [["-O2"], ["-O2", "-DRAYCAL_NO_AVX2"], ["-O2", "-DRAYCAL_NO_AVX2", "-mno-sse2"]],
                         ids=["native-dispatch", "sse2", "portable-scalar"])
def test_cpp_runtime_program(tmp_path, flags):
    gxx = shutil.which("g++")
    if gxx is None:
        pytest.skip("g++ not available")
    exe = tmp_path / "test_runtime"
    cmd = [gxx, "-std=c++17", "-Wall", *flags, "-I", str(ROOT / "cpp" / "include"),
           str(ROOT / "cpp" / "tests" / "test_runtime.cpp"), "-o", str(exe), "-lpthread"]
    if "-mno-sse2" in flags:
        # x86-64 requires SSE2 for its float ABI; the scalar path is checked by disabling the
        # SIMD kernels instead
        cmd = [c for c in cmd if c != "-mno-sse2"] + ["-U__SSE2__"]
    build = subprocess.run(cmd, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-3000:]
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "all runtime tests passed" in run.stdout
