"""Prediction errors against the track's own later estimate (`crashcast eval`'s truth-free rows)."""

from __future__ import annotations

import numpy as np
import pytest

from service.evaluation import _true_speed_over, _visible_while, own_track_errors, track_series
from service.synth.truth import VehicleTruth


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


def _vehicle(speeds: list[float], first_frame: int = 10) -> VehicleTruth:
    n = len(speeds)
    return VehicleTruth(
        id=1,
        **{"class": "car"},
        kind="car",
        length_m=4.5,
        width_m=1.8,
        height_m=1.5,
        colour_bgr=(90, 90, 90),
        frame=list(range(first_frame, first_frame + n)),
        t=[f / 25 for f in range(n)],
        x_m=[0.0] * n,
        y_m=[0.0] * n,
        speed_kmh=speeds,
    )


def test_a_cars_true_speed_is_taken_over_the_frames_it_was_measured() -> None:
    # Braking from 100 to 50 km/h: a car measured only while it went 100 is scored against 100, not
    # against the mean of a run it was not seen for.
    v = _vehicle([100.0] * 20 + [50.0] * 20)
    assert _true_speed_over(v, list(range(10, 25))) == 100.0
    assert _true_speed_over(v, list(range(40, 50))) == 50.0
    assert _true_speed_over(v, [28, 29, 30, 31]) == 75.0  # (the median of an even count: the middle two's mean)


def test_frames_the_vehicle_was_not_in_count_for_nothing() -> None:
    v = _vehicle([80.0] * 5 + [60.0] * 5)
    assert _true_speed_over(v, [0, 1, 2, 17, 18, 19]) == 60.0  # frames 0-2 are before it entered
    assert _true_speed_over(v, [0, 1, 99]) is None
    assert _true_speed_over(v, []) is None


def test_a_wreck_hidden_behind_the_other_counts_as_mostly_out_of_view_while_it_stands() -> None:
    # 25 fps, stopping at 1 s: in view whole until then, a third of it afterwards (behind the other wreck).
    v = _vehicle([50.0] * 25 + [0.0] * 200, first_frame=0)
    v.visible_frac = [1.0] * 25 + [0.36] * 200
    assert _visible_while(v, 1.0, 6.0) == 0.36
    assert _visible_while(v, 0.0, 0.9) == 1.0
    assert _visible_while(v, 20.0, 25.0) == 0.0  # (no frames then: gone from the video)
