"""The learnt cast-shadow band: a sharp peak of candidate ratios is shadow, a broad spread is bodies."""

from __future__ import annotations

import numpy as np
import pytest

from service.detect.shadow_model import ShadowModel


def _candidates(rng: np.random.Generator, shadow_ratio: float | None, n_shadow: int, n_body: int) -> np.ndarray:
    """Shadow pixels at one ratio (with sensor noise) plus body pixels spread over the whole band."""
    parts = [rng.uniform(0.5, 1.0, n_body)]
    if shadow_ratio is not None:
        parts.append(rng.normal(shadow_ratio, 0.01, n_shadow))
    return np.concatenate(parts)


def test_sharp_peak_is_the_shadow_band_and_bodies_are_not() -> None:
    rng = np.random.default_rng(0)
    m = ShadowModel(min_ratio=0.5, min_mass=5000)
    for k in range(20):
        m.update(_candidates(rng, 0.62, 1500, 1500), t=k * 0.04)
    assert m.ready and m.band is not None
    assert m.band.lo <= 0.62 < m.band.hi and m.band.hi - m.band.lo <= 0.1
    verdict = m.is_shadow(np.array([0.62, 0.6, 0.64, 0.52, 0.75, 0.9]))
    assert verdict.tolist() == [True, True, True, False, False, False]


def test_no_peak_leaves_mog2s_call() -> None:
    """No single shadow ratio (overcast, soft or patchy shadows): the model has no evidence, MOG2's labels stand."""
    rng = np.random.default_rng(1)
    m = ShadowModel(min_ratio=0.5, min_mass=5000)
    for k in range(20):
        m.update(_candidates(rng, None, 0, 3000), t=k * 0.04)
    assert m.ready and m.band is None
    assert m.is_shadow(np.linspace(0.5, 1.0, 11)).all()


def test_until_ready_mog2s_labels_stand() -> None:
    m = ShadowModel(min_ratio=0.5, min_mass=5000)
    m.update(np.full(100, 0.7), t=0.0)
    assert not m.ready and m.is_shadow(np.array([0.55, 0.9])).all()


def test_the_band_follows_the_sun() -> None:
    """Old evidence fades with the memory time: a new shadow ratio takes over."""
    rng = np.random.default_rng(2)
    m = ShadowModel(min_ratio=0.5, min_mass=5000, memory_s=10.0)
    t = 0.0
    for _ in range(50):
        m.update(_candidates(rng, 0.55, 2000, 1000), t)
        t += 0.04
    assert m.band is not None and m.band.lo <= 0.55 < m.band.hi
    for _ in range(1500):  # 60 s later, six memory times
        m.update(_candidates(rng, 0.7, 2000, 1000), t)
        t += 0.04
    assert m.band is not None and m.band.lo <= 0.7 < m.band.hi and not m.is_shadow(np.array([0.55]))[0]


@pytest.mark.parametrize("ratio", [0.9, 0.95])
def test_a_peak_lighter_than_any_sunlit_shadow_is_not_taken(ratio: float) -> None:
    rng = np.random.default_rng(3)
    m = ShadowModel(min_ratio=0.5, min_mass=5000)
    for k in range(20):
        m.update(_candidates(rng, ratio, 3000, 500), t=k * 0.04)
    assert m.band is None
