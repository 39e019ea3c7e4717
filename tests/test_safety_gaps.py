"""pair_measures with near-only exact gaps: the same measures as with every gap exact."""

from __future__ import annotations

import numpy as np

from service.danger_config import DangerConfig
from service.gaps import pairwise_gaps
from service.safety import NEAR_GAP_M, VehicleBatch, box_footprint, near_gaps, pair_measures


def _scene(n: int, seed: int) -> VehicleBatch:
    # Vehicles on six lanes, both directions, some crowded (touching, overlapping), some closing fast
    # and some crossing, so that every measure has finite values somewhere.
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(0, 80, n), rng.choice([-5.25, -1.75, 1.75, 5.25, 8.75, 12.25], n)], 1)
    pos[:, 1] += rng.normal(0, 0.3, n)
    speed = rng.uniform(5, 30, n) * np.where(pos[:, 1] > 0, 1.0, -1.0)
    heading = rng.normal(0, 0.05, n)
    heading[: n // 8] += np.pi / 2  # a few crossing
    vel = np.stack([speed * np.cos(heading), speed * np.sin(heading)], 1)
    fp = np.stack([box_footprint(p, 4.5, 1.8, heading=h) for p, h in zip(pos, heading, strict=True)])
    return VehicleBatch.from_kinematics(np.arange(1, n + 1), pos, vel, fp, horizons=[0.5, 1.0])


def test_near_gaps_are_exact_near_and_a_lower_bound_far():
    b = _scene(60, 1)
    exact_all = pairwise_gaps(b.footprint)
    gap, exact = near_gaps(b.footprint)
    np.testing.assert_allclose(gap[exact], exact_all[exact], rtol=1e-12, atol=1e-12)
    assert np.all(gap[~exact] <= exact_all[~exact] + 1e-12)
    assert np.all(gap[~exact] > NEAR_GAP_M) and exact.sum() > 60 and (~exact).sum() > 1000
    np.testing.assert_array_equal(gap, gap.T)


def test_pair_measures_match_the_all_exact_ones():
    cfg = DangerConfig()
    for seed in range(4):
        b = _scene(60, seed)
        fast, full = pair_measures(b, cfg), pair_measures(b, cfg, pairwise_gaps(b.footprint))
        for name in ("ttc", "closing", "delta_v", "angle", "headway"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(full, name), err_msg=name)
        np.testing.assert_allclose(fast.drac, full.drac, rtol=1e-12, equal_nan=True)
        np.testing.assert_array_equal(fast.leader, full.leader)
        assert np.isfinite(full.ttc).sum() > 0 and np.isfinite(full.headway).sum() > 0
        # every gap a threshold is applied to (contact, DRAC) is exact; the rest on demand
        ex = fast.gap_exact
        assert np.all(ex[np.isfinite(full.ttc)]) and np.all(ex[full.gap <= cfg.contact_gap_m + 0.5])
        np.testing.assert_allclose(fast.gap[ex], full.gap[ex], rtol=1e-12, atol=1e-12)
        i, j = np.nonzero(~ex)
        got = [fast.exact_gap(a, c) for a, c in zip(i[:50].tolist(), j[:50].tolist(), strict=True)]
        np.testing.assert_allclose(got, full.gap[i[:50], j[:50]], rtol=1e-12)
