"""Written files (issue 11, "Files lost or damaged"): modes follow the umask, writes are synced,
and a model file with its .npz sidecar is one unit that a crash cannot split."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import raycal
from raycal import observations as ob
from raycal.errors import InputError
from raycal.io import atomic
from raycal.io import modelfile
from raycal.models import registry
from conftest import cli_env


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.fixture
def umask():
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


@pytest.fixture(scope="module")
def surface():
    return registry.get("surface").example_model()


def test_cli_outputs_are_0644_under_umask_022(tmp_path):
    """Every file `raycal simulate` writes (model, observations, poses) gets 0666 & ~umask, as
    `open(path, "w")` would give, not mkstemp's 0600."""
    r = subprocess.run([sys.executable, "-m", "raycal", "simulate", "thesis-pinhole", "--views", "3",
                        "-o", str(tmp_path / "sim"), "--json"], capture_output=True, text=True,
                       env=cli_env(), preexec_fn=lambda: os.umask(0o022), timeout=300)
    assert r.returncode == 0, r.stderr
    files = sorted(p for p in (tmp_path / "sim").rglob("*") if p.is_file())
    assert {p.name for p in files} >= {"truth.json", "observations.json", "poses.json"}
    assert {p.name: _mode(p) for p in files} == {p.name: 0o644 for p in files}


def test_modes_follow_the_umask_and_keep_a_replaced_files_mode(tmp_path, umask, surface):
    raycal.save(surface, tmp_path / "s.json")
    side = tmp_path / json.loads((tmp_path / "s.json").read_text())["arrays"]["file"]
    assert _mode(tmp_path / "s.json") == 0o644 and _mode(side) == 0o644
    umask(0o077)
    atomic.atomic_write_text(tmp_path / "private.txt", "x")
    assert _mode(tmp_path / "private.txt") == 0o600
    os.chmod(tmp_path / "private.txt", 0o640)
    umask(0o022)
    atomic.atomic_write_text(tmp_path / "private.txt", "y")   # replacing keeps the file's mode
    assert _mode(tmp_path / "private.txt") == 0o640 and (tmp_path / "private.txt").read_text() == "y"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["s.json", side.name, "private.txt"])


def test_file_is_synced_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(
        "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"), real_fsync(fd)))
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append("rename"), real_replace(a, b)))
    atomic.atomic_write_text(tmp_path / "a.json", "{}")
    assert events == ["file", "rename", "dir"]


def test_unwritable_target_is_one_input_error_and_leaves_no_temporary(tmp_path):
    (tmp_path / "f").write_text("a file, not a folder")
    with pytest.raises(InputError, match="cannot write"):
        atomic.atomic_write_text(tmp_path / "f" / "x.json", "{}")
    (tmp_path / "d").mkdir()
    with pytest.raises(InputError, match="cannot write"):
        atomic.atomic_write_text(tmp_path / "d", "{}")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["d", "f"]


def _other(model):
    """A copy of ``model`` whose arrays differ (so its sidecar differs)."""
    m = model.copy()
    arrays = {k: np.asarray(v) * 1.0 for k, v in model.arrays().items()}
    k0 = sorted(arrays)[0]
    arrays[k0] = arrays[k0] + 1e-3
    m.arrays = lambda: arrays
    return m


def test_crash_between_sidecar_and_model_keeps_the_previous_model(tmp_path, monkeypatch, surface):
    """Saving over a model and dying after the sidecar is written but before the JSON is: the old
    file must still load as the old model. (With a fixed sidecar name the new sidecar replaced the
    old one and the old JSON's checksum no longer matched: the model was lost.)"""
    p = tmp_path / "s.json"
    raycal.save(surface, p)
    first_side = json.loads(p.read_text())["arrays"]["file"]

    def crash(path, text):
        raise RuntimeError("power cut")
    with monkeypatch.context() as mp:
        mp.setattr(modelfile, "atomic_write_text", crash)
        with pytest.raises(RuntimeError):
            raycal.save(_other(surface), p)
    back = raycal.load(p)
    for k, v in surface.arrays().items():
        assert np.array_equal(back.arrays()[k], v)
    np.testing.assert_array_equal(back.params, surface.params)
    # a completed save replaces the unit and removes the old sidecar (the crash's orphan stays:
    # it is named by its own hash, so it never shadows a valid sidecar)
    raycal.save(surface, tmp_path / "t.json")
    raycal.save(_other(surface), tmp_path / "t.json")
    names = json.loads((tmp_path / "t.json").read_text())["arrays"]
    assert (tmp_path / names["file"]).is_file()
    assert [p.name for p in tmp_path.glob("t.*.npz")] == [names["file"]]


@pytest.mark.parametrize("edit, needle", [
    (lambda a: a.pop("sha256"), "arrays.sha256"),
    (lambda a: a.update(sha256="0" * 63), "arrays.sha256"),
    (lambda a: a.update(file="../elsewhere.npz"), "beside the model"),
    (lambda a: a.update(file="/tmp/elsewhere.npz"), "beside the model"),
])
def test_sidecar_checksum_required_and_beside_the_model(tmp_path, surface, edit, needle):
    p = tmp_path / "s.json"
    raycal.save(surface, p)
    d = json.loads(p.read_text())
    edit(d["arrays"])
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="s.json") as e:
        raycal.load(p)
    assert needle in str(e.value)


def test_model_files_of_earlier_versions_still_load(tmp_path, surface):
    """Earlier raycal wrote the sidecar as STEM.npz (with its sha256): still readable."""
    p = tmp_path / "s.json"
    raycal.save(surface, p)
    d = json.loads(p.read_text())
    (tmp_path / d["arrays"]["file"]).rename(tmp_path / "s.npz")
    d["arrays"]["file"] = "s.npz"
    p.write_text(json.dumps(d))
    back = raycal.load(p)
    for k, v in surface.arrays().items():
        assert np.array_equal(back.arrays()[k], v)
    raycal.save(back, p)            # saving it again moves it to the content-addressed sidecar
    assert not (tmp_path / "s.npz").exists() and raycal.load(p).kind == "surface"


def test_observation_files_are_written_with_the_umask(tmp_path, umask):
    t = ob.chessboard_target(3, 2, 0.025)
    obs = ob.Observations((640, 480), {"board": t}, [ob.View("a.png", "board", t.ids[:3],
                                                             np.ones((3, 2)))])
    ob.save(obs, tmp_path / "o.json")
    assert _mode(tmp_path / "o.json") == 0o644


def test_batch_writes_all_files_or_none(tmp_path):
    with atomic.AtomicBatch() as b:
        b.write_bytes(tmp_path / "out" / "a.bin", b"a")
        b.write_bytes(tmp_path / "out" / "b.bin", b"b")
        assert list(tmp_path.rglob("*.bin")) == []          # nothing visible before the end
    assert (tmp_path / "out" / "a.bin").read_bytes() == b"a" and (tmp_path / "out" / "b.bin").read_bytes() == b"b"
    with pytest.raises(InputError):
        with atomic.AtomicBatch() as b:
            b.write_bytes(tmp_path / "new" / "deeper" / "c.bin", b"c")
            raise InputError("a bad second image")
    assert not (tmp_path / "new").exists()                  # no file, no temporary, no folder left
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a.bin", "b.bin", "out"]
