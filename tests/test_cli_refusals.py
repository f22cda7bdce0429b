"""Model names that calibration must refuse: exit status 2, one clear line, no output file."""
from __future__ import annotations

import numpy as np
import pytest

from raycal import observations as ob
from raycal.cli.main import main
from raycal.models import registry


@pytest.fixture(scope="module")
def obs_file(tmp_path_factory):
    from raycal.calibrate.synthetic import simulate_views
    truth = registry.get("kannala-brandt").example_model()
    obs, _ = simulate_views(truth, n_views=4, cols=8, rows=6, spacing=0.03, sigma_px=0.1, seed=3)
    p = tmp_path_factory.mktemp("obs") / "obs.json"
    ob.save(obs, p)
    return p


@pytest.mark.parametrize("name, needle", [
    ("catadioptric", "simulated ground-truth camera"),
    ("blobs", "simulated ground-truth camera"),
    ("no-such-model", "unknown model"),
])
def test_refused_models(obs_file, tmp_path, capsys, name, needle):
    out = tmp_path / "m.json"
    assert main(["calibrate", str(obs_file), "--model", name, "-o", str(out), "--json"]) == 2
    err = capsys.readouterr()
    assert err.out == ""
    assert needle in err.err and len(err.err.strip().splitlines()) == 1
    assert not out.exists()
