"""The model file: bit-exact round trip and one clear error for each kind of damage."""
from __future__ import annotations

import json

import numpy as np
import pytest

import raycal
from raycal.errors import InputError


@pytest.fixture
def model_path(tmp_path):
    m = raycal.models.get("pinhole").example_model()
    p = tmp_path / "cam.json"
    raycal.save(m, p)
    return p


def _edit(p, f):
    d = json.loads(p.read_text())
    f(d)
    p.write_text(json.dumps(d))
    return p


def test_roundtrip_bit_exact(model_path):
    m = raycal.load(model_path)
    raycal.save(m, model_path.with_name("again.json"))
    assert model_path.read_text() == model_path.with_name("again.json").read_text()


def test_truncated(model_path):
    model_path.write_text(model_path.read_text()[:-30])
    with pytest.raises(InputError, match="not valid JSON.*truncated"):
        raycal.load(model_path)


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d.update(format="raycal-model/9"), "'format'"),
    (lambda d: d.update(model="no-such-model"), "unknown model"),
    (lambda d: d.update(image_size=[640.5, 480]), "'image_size'"),
    (lambda d: d["parameters"].update(fx="500"), "parameter 'fx' must be a number"),
    (lambda d: d["parameters"].pop("k1"), "missing ['k1']"),
    (lambda d: d["parameters"].update(zz=1.0), "unexpected ['zz']"),
    (lambda d: d.update(covariance=[[1.0]]), "'covariance'"),
    (lambda d: d.update(config={"bogus": 1}), "unknown keys"),
])
def test_damaged_fields(model_path, mutate, needle):
    _edit(model_path, mutate)
    with pytest.raises(InputError) as e:
        raycal.load(model_path)
    assert str(model_path) in str(e.value) and needle in str(e.value)


def test_nan_parameter(model_path):
    model_path.write_text(model_path.read_text().replace('"fx": ', '"fx": NaN, "_x": ', 1))
    with pytest.raises(InputError, match="non-finite"):
        raycal.load(model_path)


def test_sidecar_tamper_detected(tmp_path):
    from raycal.models import registry
    m = registry.get("surface").example_model()
    p = tmp_path / "s.json"
    raycal.save(m, p)
    side = p.parent / json.loads(p.read_text())["arrays"]["file"]   # content-addressed name
    blob = bytearray(side.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    side.write_bytes(bytes(blob))
    with pytest.raises(InputError, match="checksum"):
        raycal.load(p)
    side.unlink()
    with pytest.raises(InputError, match="cannot be read"):
        raycal.load(p)
