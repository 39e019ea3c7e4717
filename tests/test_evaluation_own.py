"""Prediction errors against the track's own later estimate (`crashcast eval`'s truth-free rows)."""

from __future__ import annotations

import numpy as np
import pytest

from service.evaluation import own_track_errors, track_series


def _states(n: int = 50, fps: float = 25.0) -> list[dict]:
    # Track 1 drives at 20 m/s (72 km/h) along x; track 2 appears late and stands still.
    out = []
    for f in range(n):
        t = f / fps
        vehicles = [{"id": 1, "x_m": 20.0 * t, "y_m": 3.5, "speed_kmh": 72.0}]
        if f >= 40:
            vehicles.append({"id": 2, "x_m": 5.0, "y_m": 0.0, "speed_kmh": 0.0})
        out.append({"frame": f, "t": t, "vehicles": vehicles})
    return out


def test_a_prediction_is_scored_against_the_tracks_own_position_at_the_horizon() -> None:
    series = track_series(_states())
    t, h = 10 / 25.0, 0.12
    exact = [20.0 * (t + h), 3.5]
    near = [exact[0] + 0.01, 3.5]
    assert own_track_errors(series, 1, t + h, near, 72.0, 0.02) == pytest.approx((0.01, 0.0), abs=1e-9)
    off = own_track_errors(series, 1, t + h, [exact[0] + 0.3, 3.5 + 0.4], 90.0, 0.02)
    assert off == pytest.approx((0.5, 18.0))


def test_no_score_where_the_track_reported_nothing_at_the_horizon() -> None:
    series = track_series(_states())
    assert own_track_errors(series, 1, 49 / 25.0 + 0.24, [0.0, 0.0], 72.0, 0.02) is None  # the video ended
    assert own_track_errors(series, 2, 10 / 25.0 + 0.12, [5.0, 0.0], 0.0, 0.02) is None  # not yet there
    assert own_track_errors(series, 2, 45 / 25.0, [5.0, 0.1], 0.0, 0.02) == pytest.approx((0.1, 0.0))


def test_a_track_that_reports_the_prediction_itself_is_no_test_of_it() -> None:
    # Coasting (no fix since the prediction), the track's later position is that very prediction.
    series = track_series(_states())
    t, h = 10 / 25.0, 0.12
    assert own_track_errors(series, 1, t + h, [20.0 * (t + h), 3.5], 72.0, 0.02) is None


def test_series_are_in_time_order_whatever_the_file_order() -> None:
    states = _states()
    ts, xy, spd = track_series(states[::-1])[1]
    assert np.all(np.diff(ts) > 0) and xy.shape == (50, 2) and np.allclose(spd, 72.0)
