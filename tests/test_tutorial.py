"""docs/tutorial.md runs as written: every command of its ```bash blocks, in order, in a fresh
folder holding the repository's tests/data/real (the tutorial's paths are relative to the
repository root), with ``raycal`` the raycal under test; then its ```python block. Each command
must exit 0; the files the tutorial promises must exist, and the figures it quotes must hold."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, cli_env

TUTORIAL = ROOT / "docs" / "tutorial.md"


def blocks(lang):
    return re.findall(rf"```{lang}\n(.*?)```", TUTORIAL.read_text(), flags=re.S)


def commands():
    out = []
    for b in blocks("bash"):
        for line in b.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                out.append(line)
    return out


def test_the_tutorial_lists_the_full_path():
    cmds = commands()
    assert all(c.startswith("raycal ") for c in cmds), cmds
    assert any(" --format ros " in c for c in cmds) and any(" --format kalibr " in c for c in cmds)
    assert any(c.startswith("raycal report ") for c in cmds)
    assert (ROOT / "docs" / "report-opencv-samples.png").is_file()


@pytest.mark.slow
def test_every_tutorial_command_runs(tmp_path, real_data):
    (tmp_path / "tests" / "data").mkdir(parents=True)
    os.symlink(real_data, tmp_path / "tests" / "data" / "real")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    wrapper = bin_dir / "raycal"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m raycal.cli.main "$@"\n')
    wrapper.chmod(0o755)
    env = cli_env(PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    work = tmp_path
    for cmd in commands():
        r = subprocess.run(["bash", "-c", cmd + " --json"], cwd=work, env=env,
                           capture_output=True, text=True)
        assert r.returncode == 0, f"{cmd}\n{r.stderr}"
        out = json.loads(r.stdout)
        if cmd.startswith("raycal evaluate left.model.json left_test.json"):
            # the tutorial quotes 0.155 px held-out on left06 (OpenCV's calibration.cpp gets
            # 0.39 px over its 13 left images, left_intrinsics.yml; 0.173 px before the board's
            # point σ was estimated, calibrate/target_variance.py)
            assert out["rms_px"] == pytest.approx(0.155, abs=0.01)
        if "--format kalibr --fit" in cmd:
            assert out["model"] == "kannala-brandt" and out["fit_max_px"] > 0
    for f in ("left_camera_info.yaml", "camchain.yaml", "camchain_fit.yaml", "report.html",
              "from_kalibr.json", "opencv_sample.json"):
        assert (work / f).is_file(), f
    # the refusal the tutorial describes
    r = subprocess.run(["bash", "-c", "raycal export left.model.json --format kalibr -o x.yaml"],
                       cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "no k3" in r.stderr and not (work / "x.yaml").exists()
    for code in blocks("python"):
        r = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stderr
