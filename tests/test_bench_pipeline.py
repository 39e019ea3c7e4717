"""The per-frame cost benchmark's workload: steady flow, vehicles leaving and coming back as new tracks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import bench.pipeline as bp
from service.synth.scenes import make_scene
from service.tracking import Tracker


def test_per_frame_cost_times_a_steady_flow_with_new_tracks(monkeypatch) -> None:
    cal = make_scene("steady", seed=7).camera.calibration()
    ids: set[int] = set()
    real_update = Tracker.update

    def watch(self: Tracker, *a, **k):
        tracks = real_update(self, *a, **k)
        ids.update(tr.id for tr in tracks)
        return tracks

    monkeypatch.setattr(Tracker, "update", watch)
    out = bp.per_frame_cost(cal, 8, frames=20)
    assert set(out) == {"track", "kinematics", "danger", "total", "worst", "startup"}
    assert all(np.isfinite(v) and v > 0 for v in out.values())
    assert out["worst"] >= out["total"]
    assert np.isclose(out["total"], out["track"] + out["kinematics"] + out["danger"])
    # 8 vehicles on 4 lanes of a 50 m stretch at 22-28 m/s go round at least once before the timed frames:
    # each comes back as a new vehicle, so the tracker has reported more tracks than there are vehicles.
    assert len(ids) > 8


def test_compare_alternates_which_checkout_runs_first(monkeypatch, capsys, tmp_path) -> None:
    order: list[tuple[Path, int]] = []

    def cost_in(root: Path, calibration: Path, n: int) -> dict[str, float]:
        order.append((root, n))
        return dict.fromkeys(("track", "kinematics", "danger", "total", "worst", "startup"), float(len(order)))

    monkeypatch.setattr(bp, "_cost_in", cost_in)
    here = Path(bp.__file__).resolve().parents[1]
    bp.compare(tmp_path / "cal.json", tmp_path, reps=2, counts=(10, 30))
    # Each vehicle count's pair of runs starts with the other checkout from one repetition to the next.
    assert order == [(tmp_path, 10), (here, 10), (here, 30), (tmp_path, 30)] + [
        (here, 10),
        (tmp_path, 10),
        (tmp_path, 30),
        (here, 30),
    ]
    out = capsys.readouterr().out
    assert "| 10 | before |" in out and "| 30 | after |" in out


def test_the_per_frame_table_is_the_median_of_rounds_over_the_counts(monkeypatch, capsys) -> None:
    order: list[int] = []
    totals = {10: [3.0, 9.0, 4.0], 30: [5.0, 4.0, 20.0]}  # a burst of noise slows one run of each

    def cost(cal, n: int) -> dict[str, float]:
        order.append(n)
        t = totals[n][sum(1 for m in order if m == n) - 1]
        return {"track": t / 4, "kinematics": t / 4, "danger": t / 2, "total": t, "worst": 2 * t, "startup": t}

    monkeypatch.setattr(bp, "per_frame_cost", cost)
    bp._print_costs(None, reps=3, counts=(10, 30))
    assert order == [10, 30, 10, 30, 10, 30]  # rounds over the counts, not a count's runs back to back
    rows = {line.split("|")[1].strip(): line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")}
    assert "| 4.00 | 8.00 | 4.00 | 3.00-9.00 |" in rows["10"]  # medians: total, worst, startup; the spread
    assert "| 5.00 | 10.00 | 5.00 | 4.00-20.00 |" in rows["30"]
