"""Batch calibration of camera fleets (issue 16): kill/resume on SQLite and PostgreSQL, failing
cameras recorded with their reasons, fleet statistics.

The fleets are simulated (``thesis-fisheye190`` with per-camera jitter of focal length and
principal point, 8 views, 0.3 px noise), so every recorded model is checked against its camera's
simulated truth as well as against its recorded file hash.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

import raycal
from raycal.batch import fleet_summary, load_manifest, run
from raycal.batch.db import CameraResult, Database
from raycal.batch.simulated import simulate_fleet
from raycal.batch.tasks import file_sha256
from raycal.errors import InputError

from conftest import cli_env

N_CAMERAS = 24


def _batch_cmd(manifest, url, *extra):
    return [sys.executable, "-m", "raycal", "batch", str(manifest), "--db", url, "--json", *extra]


def _count(db: Database) -> tuple[int, int]:
    with Session(db.engine) as s:
        return (s.scalar(select(func.count()).select_from(CameraResult)),
                s.scalar(select(func.count(func.distinct(CameraResult.camera_id)))))


def _kill_halfway(manifest, url, n, workers=2):
    """Start ``raycal batch`` (its LocalCluster's scheduler lives in that process), SIGKILL it
    once about half the cameras are recorded; returns the number recorded at the kill."""
    db = Database(url)                   # tables exist before the batch starts
    p = subprocess.Popen(_batch_cmd(manifest, url, "--workers", str(workers)), env=cli_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.time() + 240
        while _count(db)[0] < n // 2:
            if p.poll() is not None:
                pytest.fail(f"batch ended before the kill: {p.stderr.read().decode()[-2000:]}")
            if time.time() > deadline:
                pytest.fail("batch recorded fewer than half the cameras in 240 s")
            time.sleep(0.2)
        os.kill(p.pid, signal.SIGKILL)   # the scheduler and the client, mid-run
        p.wait()
    finally:
        try:                             # the orphaned worker processes of that run
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.stdout.close()
        p.stderr.close()
    killed_at = _count(db)[0]
    for r in db.results():               # every row recorded before the kill is complete
        assert r.status == "ok" and file_sha256(r.model_path) == r.model_sha256
    db.close()
    return killed_at


def _check_fleet(url, truths, n):
    db = Database(url)
    assert _count(db) == (n, n)          # exactly n rows, none duplicated
    rows = db.results()
    assert sorted(r.camera_id for r in rows) == sorted(truths)
    for r in rows:
        assert r.status == "ok", (r.camera_id, r.error)
        assert file_sha256(r.model_path) == r.model_sha256
        m = raycal.load(r.model_path)
        assert m.kind == "kannala-brandt"
        t = dict(zip(truths[r.camera_id].names(), truths[r.camera_id].params))
        for name in ("fx", "fy", "cx", "cy"):
            # the simulation's truth within 5 of the recorded σ (covariance of the fit)
            assert abs(r.parameters[name] - t[name]) < 5 * r.sigmas[name], (r.camera_id, name)
        # 0.3 px noise per coordinate: per-point RMS ≈ 0.3·√2 = 0.42 px (simulation truth)
        assert 0.3 < r.rms_px < 0.55
        assert r.heldout == "even-odd" and np.isfinite(r.heldout_rms_px)
        assert r.raycal_version == raycal.__version__ and r.timings["total_s"] > 0
    db.close()


@pytest.fixture(scope="module")
def fleet24(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet24")
    # 12 views: the even/odd halves of a 190° fisheye need six views each to calibrate reliably
    return simulate_fleet(d, N_CAMERAS, views=12, seed=3)


def test_sqlite_batch_killed_halfway_then_resumed(fleet24, tmp_path):
    manifest, truths = fleet24
    url = f"sqlite:///{tmp_path / 'results.db'}"
    killed_at = _kill_halfway(manifest, url, N_CAMERAS)
    assert N_CAMERAS // 2 <= killed_at < N_CAMERAS
    r = subprocess.run(_batch_cmd(manifest, url, "--workers", "2"), env=cli_env(),
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out == {"cameras": N_CAMERAS, "ok": N_CAMERAS, "failed": 0, "skipped": killed_at}
    _check_fleet(url, truths, N_CAMERAS)
    # idempotent: a third run does nothing
    r = subprocess.run(_batch_cmd(manifest, url), env=cli_env(), capture_output=True, text=True,
                       timeout=120)
    assert json.loads(r.stdout)["skipped"] == N_CAMERAS
    # raycal fleet: the CONVENTIONS §3 object
    r = subprocess.run([sys.executable, "-m", "raycal", "fleet", url, "--json"], env=cli_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    f = json.loads(r.stdout)
    assert set(f) == {"cameras", "ok", "failed", "parameters", "outliers", "results"}
    assert (f["cameras"], f["ok"], f["failed"]) == (N_CAMERAS, N_CAMERAS, 0)
    assert set(f["results"][0]) == {"id", "status", "rms_px", "model_path", "model_sha256"}
    fx_true = [dict(zip(t.names(), t.params))["fx"] for t in truths.values()]
    # the fleet's focal spread is the simulated 1 % jitter, not the fit noise (σ_fx ≈ 1 px)
    assert abs(f["parameters"]["fx"]["mean"] - np.mean(fx_true)) < 1.0
    assert abs(f["parameters"]["fx"]["std"] / np.std(fx_true, ddof=1) - 1) < 0.2


def _postgres():
    """A throwaway PostgreSQL cluster on a unix socket in a temp dir (as user postgres when run
    as root); yields its URL. Skips, saying why, where no server can be started."""
    import glob
    bins = [os.path.dirname(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))]
    path = os.pathsep.join([os.environ.get("PATH", "")] + bins[-1:])   # Debian keeps them there
    initdb, pg_ctl = shutil.which("initdb", path=path), shutil.which("pg_ctl", path=path)
    if not (initdb and pg_ctl):
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not installed; "
                    "apt-get install postgresql")
    d = Path(tempfile.mkdtemp(prefix="raycal-pg-"))
    as_user = []
    if os.geteuid() == 0:
        import pwd
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(d)
            pytest.skip("running as root and no 'postgres' user to run the server as")
        os.chown(d, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, sock = d / "data", d
    r = subprocess.run(as_user + [initdb, "-D", str(data), "-A", "trust", "-U", "postgres"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        shutil.rmtree(d, ignore_errors=True)
        pytest.skip(f"initdb failed: {r.stderr.strip()[-300:]}")
    r = subprocess.run(as_user + [pg_ctl, "-D", str(data), "-l", str(d / "log"), "-w", "-o",
                                  f"-k {sock} -c listen_addresses='' -c fsync=on", "start"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        log = (d / "log").read_text()[-300:] if (d / "log").exists() else r.stderr
        shutil.rmtree(d, ignore_errors=True)
        pytest.skip(f"PostgreSQL server did not start: {log.strip()}")
    return d, as_user, [pg_ctl, "-D", str(data), "-m", "immediate", "stop"], \
        f"postgresql://postgres@/postgres?host={sock}"


@pytest.fixture(scope="module")
def postgres_url():
    d, as_user, stop, url = _postgres()
    yield url
    subprocess.run(as_user + stop, capture_output=True)
    shutil.rmtree(d, ignore_errors=True)


def test_postgresql_batch_killed_halfway_then_resumed(postgres_url, tmp_path):
    # 8 cameras (not 24) keep the suite short; the kill/resume path is the one tested above
    n = 8
    manifest, truths = simulate_fleet(tmp_path, n, views=8, seed=5)
    killed_at = _kill_halfway(manifest, postgres_url, n)
    assert n // 2 <= killed_at < n
    r = subprocess.run(_batch_cmd(manifest, postgres_url, "--workers", "2"), env=cli_env(),
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"cameras": n, "ok": n, "failed": 0, "skipped": killed_at}
    _check_fleet(postgres_url, truths, n)


@pytest.fixture
def threaded_client():
    from distributed import Client, LocalCluster
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                           dashboard_address=None)
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


def test_broken_cameras_recorded_as_failed_others_unaffected(fleet24, tmp_path, threaded_client):
    manifest24, truths = fleet24
    src = manifest24.parent
    for k in (0, 1):
        shutil.copy(src / f"cam-{k:03d}.json", tmp_path / f"good{k}.json")
    (tmp_path / "corrupt.json").write_text('{"format": "raycal-observations/1", "views": [')
    import cv2
    cv2.imwrite(str(tmp_path / "img0.png"), np.full((48, 64), 128, np.uint8))
    cams = [{"id": "good0", "observations": "good0.json"},
            {"id": "corrupt", "observations": "corrupt.json"},
            {"id": "no-target", "images": ["img0.png"]},
            {"id": "good1", "observations": "good1.json", "model": "kannala-brandt",
             "options": {"holdout": "none"}}]
    (tmp_path / "m.yaml").write_text(
        "cameras:\n" + "".join(f"  - {json.dumps(c)}\n" for c in cams))
    url = str(tmp_path / "r.db")
    seen = []
    out = run(tmp_path / "m.yaml", url, client=threaded_client, on_result=seen.append)
    assert out == {"cameras": 4, "ok": 2, "failed": 2, "skipped": 0}
    assert sorted(r["camera_id"] for r in seen) == ["corrupt", "good0", "good1", "no-target"]
    rows = {r.camera_id: r for r in Database(url).results()}
    assert rows["corrupt"].status == "failed" and rows["corrupt"].error_kind == "input"
    assert "corrupt.json" in rows["corrupt"].error and "not valid JSON" in rows["corrupt"].error
    assert "\n" not in rows["corrupt"].error
    assert rows["no-target"].status == "failed"
    assert "without a 'target'" in rows["no-target"].error
    for cid, truth_id in (("good0", "cam-000"), ("good1", "cam-001")):
        r = rows[cid]
        assert r.status == "ok" and file_sha256(r.model_path) == r.model_sha256
        t = dict(zip(truths[truth_id].names(), truths[truth_id].params))
        assert abs(r.parameters["fx"] - t["fx"]) < 5 * r.sigmas["fx"]
    assert rows["good1"].heldout == "none" and rows["good1"].heldout_rms_px is None
    # rerun: deterministic failures are not retried, nothing changes
    assert run(tmp_path / "m.yaml", url, client=threaded_client)["skipped"] == 4
    # a changed option changes the content hash: that camera alone runs again
    cams[3]["options"] = {"holdout": "even-odd"}
    (tmp_path / "m.yaml").write_text(
        "cameras:\n" + "".join(f"  - {json.dumps(c)}\n" for c in cams))
    assert run(tmp_path / "m.yaml", url, client=threaded_client)["skipped"] == 3
    assert Database(url).get("good1").heldout == "even-odd"


def test_manifest_structure_errors_stop_before_any_work(tmp_path):
    (tmp_path / "dup.json").write_text(json.dumps(
        {"cameras": [{"id": "a", "observations": "x.json"}, {"id": "a", "observations": "y.json"}]}))
    with pytest.raises(InputError, match="appears twice"):
        load_manifest(tmp_path / "dup.json")
    (tmp_path / "noid.json").write_text(json.dumps({"cameras": [{"observations": "x.json"}]}))
    with pytest.raises(InputError, match=r"cameras\[0\].*'id'"):
        load_manifest(tmp_path / "noid.json")
    r = subprocess.run([sys.executable, "-m", "raycal", "batch", str(tmp_path / "dup.json"),
                        "--db", str(tmp_path / "r.db")], env=cli_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    # raycal fleet on a database that does not exist: refused, and not created
    r = subprocess.run([sys.executable, "-m", "raycal", "fleet", str(tmp_path / "none.db")],
                       env=cli_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no such results database" in r.stderr
    assert not (tmp_path / "none.db").exists()
    # a stand camera needs its shot besides the stand file: that camera's problem, not a stop
    (tmp_path / "stand.json").write_text(json.dumps({"cameras": [{"id": "s", "stand": "st.json"}]}))
    cam = load_manifest(tmp_path / "stand.json").cameras[0]
    assert cam.source == "stand" and "needs its shot" in cam.problem


def test_stand_camera_task(tmp_path):
    """A test-stand camera of the manifest runs the single-shot calibration (issue 13) and records
    the camera's alignment in the fixture with its model."""
    from raycal.batch.tasks import calibrate_camera
    from raycal.observations import save as save_obs
    from raycal.sim import presets, stands
    from raycal.targets import standfile
    cam = presets.camera("thesis-nrc")
    _, meas, pose, obs, _, _ = stands.simulate_stand(cam, "helix", seed=4, noise=0.02)
    standfile.save(meas, tmp_path / "stand.json")
    save_obs(obs, tmp_path / "shot.json")
    (tmp_path / "m.json").write_text(json.dumps({"cameras": [
        {"id": "nrc-1", "stand": "stand.json", "observations": "shot.json", "model": "extended-omni"}]}))
    spec = load_manifest(tmp_path / "m.json").cameras[0]
    task = dict(spec.to_task(), input_sha256=spec.content_hash())
    row = calibrate_camera(task)
    assert row["status"] == "ok", row.get("error")
    m = raycal.load(row["model_path"])
    assert np.allclose(m.metadata["alignment"]["T_cam_stand"]["tvec_m"], pose[3:], atol=2e-4)
    assert row["model_sha256"] == file_sha256(row["model_path"])


def test_fleet_statistics_and_outliers(tmp_path):
    url = str(tmp_path / "f.db")
    db = Database(url)
    rng = np.random.default_rng(7)
    fx = 300 + rng.normal(0, 1.0, 15)
    fx[4] = 320.0                        # one camera with a 7 % focal error
    rms = np.full(15, 0.42) + rng.normal(0, 0.01, 15)
    rms[9] = 1.5                         # one camera that fits badly
    for k in range(15):
        db.record({"camera_id": f"c{k:02d}", "input_sha256": "x", "status": "ok",
                   "model": "kannala-brandt", "rms_px": rms[k], "heldout_rms_px": rms[k],
                   "parameters": {"fx": fx[k], "k1": 0.01}, "sigmas": {"fx": 0.5, "k1": 0.001},
                   "model_path": f"/m/c{k:02d}.json", "model_sha256": "0" * 64,
                   "raycal_version": raycal.__version__})
    db.record({"camera_id": "bad", "input_sha256": "x", "status": "failed", "error_kind": "input",
               "error": "x", "raycal_version": raycal.__version__})
    s = fleet_summary(url)
    assert (s["cameras"], s["ok"], s["failed"]) == (16, 15, 1)
    assert s["parameters"]["fx"]["mean"] == pytest.approx(fx.mean())
    assert s["parameters"]["fx"]["std"] == pytest.approx(fx.std(ddof=1))
    assert s["outliers"] == ["c04", "c09"]


def test_crashing_task_is_retried_and_recorded_internal(fleet24, tmp_path, threaded_client,
                                                        monkeypatch):
    import raycal.calibrate as rc
    manifest24, _ = fleet24
    shutil.copy(manifest24.parent / "cam-000.json", tmp_path / "a.json")
    (tmp_path / "m.json").write_text(json.dumps(
        {"cameras": [{"id": "a", "observations": "a.json", "options": {"holdout": "none"}}]}))
    real, calls = rc.calibrate, []

    def flaky(*a, **k):                  # the first call crashes (a bug, not bad input)
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("simulated crash")
        return real(*a, **k)

    monkeypatch.setattr(rc, "calibrate", flaky)   # the worker is a thread of this process
    url = str(tmp_path / "r.db")
    out = run(tmp_path / "m.json", url, client=threaded_client, retries=0)
    assert out == {"cameras": 1, "ok": 0, "failed": 1, "skipped": 0}
    row = Database(url).get("a")
    assert row.error_kind == "internal" and "RuntimeError: simulated crash" in row.error
    # an internal failure is not final: the rerun runs the camera again
    assert run(tmp_path / "m.json", url, client=threaded_client) == \
        {"cameras": 1, "ok": 1, "failed": 0, "skipped": 0}
    calls.clear()
    (tmp_path / "m.json").write_text(json.dumps(
        {"cameras": [{"id": "a", "observations": "a.json", "options": {"holdout": "none",
                                                                        "max_iter": 100}}]}))
    # with --retries 1 the crash is absorbed by Dask's retry
    assert run(tmp_path / "m.json", url, client=threaded_client, retries=1)["ok"] == 1
    assert len(calls) == 2
