"""The overlap probability of two predicted footprints, against closed forms and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from service.collision import collision_probability, gaussian_polygon_mass, minkowski_region
from service.danger_config import DangerConfig
from service.danger_map import danger_map
from service.gaps import quads_touch
from service.safety import VehicleBatch, box_footprint


def _rect(length: float, width: float, heading: float) -> np.ndarray:
    return box_footprint([0.0, 0.0], length, width, heading)


def test_polygon_mass_matches_closed_forms():
    square = np.array([[[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]])
    one_sigma = ndtr(1.0) - ndtr(-1.0)
    assert gaussian_polygon_mass(square, np.zeros((1, 2)), np.eye(2)[None])[0] == pytest.approx(one_sigma**2, rel=1e-9)
    # clockwise vertices, a quadrant (origin on two edges), a far-off box, a shifted anisotropic box
    quadrant = np.array([[[0.0, 0.0], [0.0, 50.0], [50.0, 50.0], [50.0, 0.0]]])
    assert gaussian_polygon_mass(quadrant, np.zeros((1, 2)), np.eye(2)[None])[0] == pytest.approx(0.25, abs=1e-12)
    assert gaussian_polygon_mass(square, np.array([[30.0, 0.0]]), np.eye(2)[None])[0] == pytest.approx(0.0, abs=1e-12)
    cov = np.diag([4.0, 0.25])[None]
    box = np.array([[[0.0, -1.0], [3.0, -1.0], [3.0, 0.5], [0.0, 0.5]]])
    want = (ndtr(3 / 2) - ndtr(0)) * (ndtr(0.5 / 0.5) - ndtr(-1 / 0.5))
    assert gaussian_polygon_mass(box, np.zeros((1, 2)), cov)[0] == pytest.approx(want, rel=1e-9)


def test_minkowski_region_is_where_the_shapes_touch():
    a, b = _rect(4.5, 1.8, 0.3), _rect(12.0, 2.5, -1.1)
    region = minkowski_region(a[None], b[None])[0]
    # Its vertices are differences of vertices, it is convex and counter-clockwise, and a relative
    # shift inside it makes the shapes overlap while one outside does not.
    d = a[:, None, :] - b[None, :, :]
    assert all(np.min(np.linalg.norm(d.reshape(-1, 2) - v, axis=1)) < 1e-9 for v in region)
    e = np.roll(region, -1, axis=0) - region
    assert np.all(e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1) >= -1e-9)
    rng = np.random.default_rng(3)
    shifts = rng.uniform(-10, 10, (4000, 2))
    touch = quads_touch(np.broadcast_to(a, (4000, 4, 2)), b[None] + shifts[:, None, :])
    x, y = region[:, 0], region[:, 1]
    ex, ey = np.roll(x, -1) - x, np.roll(y, -1) - y
    inside = np.all(ex * (shifts[:, 1, None] - y) - ey * (shifts[:, 0, None] - x) >= 0, axis=1)
    assert inside.any() and (~inside).any()
    assert np.array_equal(touch, inside)


def test_collision_probability_matches_monte_carlo():
    rng = np.random.default_rng(7)
    n = 200_000
    for _ in range(6):
        sa = _rect(rng.uniform(3, 12), rng.uniform(1.5, 2.6), rng.uniform(0, np.pi))
        sb = _rect(rng.uniform(3, 12), rng.uniform(1.5, 2.6), rng.uniform(0, np.pi))
        ma = rng.normal(0, 1, 2)
        mb = ma + rng.normal(0, 2.5, 2)
        ka, kb = rng.normal(0, 0.8, (2, 2)), rng.normal(0, 0.6, (2, 2))
        ca, cb = ka @ ka.T, kb @ kb.T
        p = collision_probability(sa[None], sb[None], ma[None], mb[None], ca[None], cb[None])[0]
        xa = rng.multivariate_normal(ma, ca, n)
        xb = rng.multivariate_normal(mb, cb, n)
        hit = quads_touch(sa[None] + xa[:, None], sb[None] + xb[:, None]).mean()
        assert p == pytest.approx(hit, abs=4 * np.sqrt(max(hit * (1 - hit), 1e-4) / n) + 1e-3)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="expected polygons"):
        gaussian_polygon_mass(np.zeros((2, 4, 2)), np.zeros((1, 2)), np.zeros((2, 2, 2)))


def _sideswipe(measure: str):
    # Two cars side by side, the left one drifting across at 1.5 m/s: at 0.5 s their mean footprints
    # overlap by a 0.25 m sliver across the road, each side uncertain by its prediction's 0.35 m.
    fp = np.stack([box_footprint([0.0, 0.0], 4.5, 1.8), box_footprint([1.0, 2.3], 4.5, 1.8)])
    b = VehicleBatch.from_kinematics(
        [1, 2],
        [[0.0, 0.0], [1.0, 2.3]],
        [[25.0, 0.0], [25.0, -1.5]],
        fp,
        horizons=[0.25, 0.5],
        sigma0_m=0.1,
        sigma_rate_mps=0.5,
    )
    return danger_map(b, DangerConfig(crash_measure=measure))


def test_a_sliver_of_overlap_is_a_likely_collision_but_no_likely_cell():
    cell, coll = _sideswipe("cell"), _sideswipe("collision")
    assert cell.max_danger < 0.5 and cell.predictions == []
    [pred] = coll.predictions
    assert pred.pair == (1, 2) and pred.horizon_s == 0.5 and 0.5 <= pred.danger < 1.0
    # the mean footprints touch when the 0.5 m gap is crossed at 1.5 m/s
    assert pred.contact_s == pytest.approx(1 / 3, abs=0.5 / 32 + 1e-9)
    # the overlap probability bounds every cell's danger (both on one cell means overlapping)
    assert pred.danger >= cell.max_danger


def test_an_unknown_crash_measure_is_refused():
    with pytest.raises(ValueError, match="crash_measure"):
        DangerConfig(crash_measure="peak")
