"""The non-central start's handling of a cone mirror's tip (issue 12, thesis-conic-catadioptric)."""
from __future__ import annotations

import numpy as np
import pytest

from raycal.calibrate.surface import parse_config
from raycal.calibrate.surface.axial import AxialRays, tip_discontinuity
from raycal.errors import InputError
from raycal.models.surface import SurfaceModel


def test_tip_discontinuity_of_a_cone_and_of_a_lens():
    """A cone mirror of opening angle 120° seen along its axis (000 §4.2.1.3) sends the tip's
    pixel sideways: rays leave at θ(0) = 60° (or 120°) in every azimuth, a 120° jump of the
    direction across that pixel. A lens-like axial field (θ(0) = 0) has none."""
    cone = AxialRays((512.0, 384.0), [np.pi / 3, 0.4], [0.05], 400.0, 0.0, (1024, 768))
    assert tip_discontinuity(cone) == pytest.approx(120.0)
    mirrored = AxialRays((512.0, 384.0), [2 * np.pi / 3, -0.4], [0.05], 400.0, 0.0, (1024, 768))
    assert tip_discontinuity(mirrored) == pytest.approx(120.0)
    lens = AxialRays((512.0, 384.0), [0.0, 1.2], [0.01], 400.0, 0.0, (1024, 768))
    assert tip_discontinuity(lens) == 0.0
    # directions on both sides of the tip pixel differ by the jump
    d = cone.backproject(np.array([[511.9, 384.0], [512.1, 384.0]]))[:, :3]
    assert np.degrees(np.arccos(d[0] @ d[1])) == pytest.approx(120.0, abs=0.1)


def test_masked_axial_rays_leave_the_tip_to_the_mask():
    """The tip mask: no rays within the radius (the surface is built from the rays outside it,
    its validity mask excludes the disc) and the rays outside are the field's."""
    cone = AxialRays((512.0, 384.0), [np.pi / 3, 0.4], [0.05], 400.0, 0.0, (1024, 768))
    m = cone.masked(60.0)
    q = np.array([[512.0, 384.0], [550.0, 384.0], [512.0, 460.0]])
    L = m.backproject(q)
    assert np.all(np.isnan(L[:2])) and np.allclose(L[2], cone.backproject(q[2:])[0])
    s = SurfaceModel.from_model(m, region=(100.0, 50.0, 924.0, 718.0), spacing=30.0,
                                control=(12, 14), mask_step=2.0)
    assert not s.valid_pixels(q[:2]).any() and s.valid_pixels(q[2:]).all()


def test_axial_setting():
    assert parse_config({})["axial"] == "auto"
    assert parse_config({"axial": "true"})["axial"] == "true"
    with pytest.raises(InputError, match="expected auto, true or false"):
        parse_config({"axial": "sometimes"})
