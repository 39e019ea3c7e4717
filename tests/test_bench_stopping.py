"""bench/stopping.py: the stop it simulates and the figures it prints."""

from __future__ import annotations

import numpy as np
import pytest

import bench.stopping as bs
from service.kinematics import KinematicsConfig


def test_the_simulated_vehicle_cruises_brakes_and_stands() -> None:
    v0, decel = 20.0, 8.0
    t, x, t_stop = bs.stop_positions(v0, decel)
    assert t_stop == pytest.approx(bs.CRUISE_S + v0 / decel)
    assert t[-1] == pytest.approx(t_stop + bs.STAND_S, abs=2.0 / bs.FPS)
    assert np.all(np.diff(x) >= 0)  # never backwards
    cruise = t <= bs.CRUISE_S
    assert np.allclose(np.diff(x[cruise]), v0 / bs.FPS)
    stand = t >= t_stop
    assert np.allclose(x[stand], v0 * bs.CRUISE_S + v0**2 / (2 * decel))


def test_a_run_measures_overshoot_and_settling() -> None:
    run = bs.run_stop(KinematicsConfig(model="imm"), 20.0, 8.0, 0.05, seed=0)
    assert run.overshoot_mps < 0  # the known fault the bench is there to measure (README, Known limits)
    assert 0.0 <= run.settle_s <= bs.STAND_S
    assert run.late_kmh >= 0
    s = bs.summarise([run, bs.run_stop(KinematicsConfig(model="imm"), 20.0, 8.0, 0.05, seed=1)])
    assert s["overshoot_worst_mps"] <= s["overshoot_mps"] and s["settle_worst_s"] >= s["settle_mean_s"]


def test_the_table_has_a_row_per_model_deceleration_and_noise(capsys: pytest.CaptureFixture[str]) -> None:
    bs.main(["--seeds", "2", "--decel", "3", "8", "--noise", "0.05", "--models", "imm", "cv"])
    rows = [
        line for line in capsys.readouterr().out.splitlines() if line.startswith("| imm |") or line.startswith("| cv |")
    ]
    assert [r.split("|")[1:4] for r in rows] == [
        [" imm ", " 3 ", " 0.05 "],
        [" imm ", " 8 ", " 0.05 "],
        [" cv ", " 3 ", " 0.05 "],
        [" cv ", " 8 ", " 0.05 "],
    ]


@pytest.mark.parametrize("args", [["--seeds", "0"], ["--decel", "0"], ["--noise", "-0.1"]])
def test_bad_arguments_are_refused(args: list[str]) -> None:
    with pytest.raises(SystemExit):
        bs.main(args)
