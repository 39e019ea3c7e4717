"""Distance measurement on BrnoCompSpeed's measured road segments (the paper's Table 1).

Two experiments over each recording's ``distanceMeasurement`` segments:

* with a given calibration (the published ones): measure every segment with
  ``service.geometry.road_distance`` and compare with the tape-measured length;
* calibrated from the segments themselves: those towards vp1 are ``lines_u``, the others
  ``lines_v``; one segment's length fixes the scale and the others are measured; this is
  repeated with every segment as the reference (leave-one-out over the reference).

Errors are split as the paper splits them: along the road (towards vp1) and across it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from service.brno.data import GroundTruth
from service.calibration import Calibration, CalibrationError, calibrate_from_lines, scale_from_reference
from service.geometry import road_distance

# The paper's Table 1 (Yu et al., AVSS 2018), all BrnoCompSpeed videos.
PAPER_TABLE1 = {
    "along": {"mean_abs_m": 0.2618, "median_abs_m": 0.1684, "mean_rel_pct": 1.80, "median_rel_pct": 1.42},
    "across": {"mean_abs_m": 0.1633, "median_abs_m": 0.1646, "mean_rel_pct": 2.06, "median_rel_pct": 2.07},
}


@dataclass(frozen=True)
class SegmentErrors:
    """Measured vs true lengths of a set of segments (one row each)."""

    measured_m: np.ndarray
    truth_m: np.ndarray
    to_vp1: np.ndarray  # bool

    @property
    def abs_m(self) -> np.ndarray:
        return np.abs(self.measured_m - self.truth_m)

    @property
    def rel_pct(self) -> np.ndarray:
        return self.abs_m / self.truth_m * 100.0

    def subset(self, mask: np.ndarray) -> SegmentErrors:
        return SegmentErrors(self.measured_m[mask], self.truth_m[mask], self.to_vp1[mask])

    @staticmethod
    def concat(parts: list[SegmentErrors]) -> SegmentErrors:
        if not parts:
            return SegmentErrors(np.empty(0), np.empty(0), np.empty(0, dtype=bool))
        return SegmentErrors(
            np.concatenate([p.measured_m for p in parts]),
            np.concatenate([p.truth_m for p in parts]),
            np.concatenate([p.to_vp1 for p in parts]),
        )


@dataclass(frozen=True)
class GroupStats:
    n: int
    mean_abs_m: float
    median_abs_m: float
    mean_rel_pct: float
    median_rel_pct: float


@dataclass(frozen=True)
class DistanceTable:
    """The paper's Table 1: errors along the road (towards vp1) and across it."""

    along: GroupStats
    across: GroupStats

    @classmethod
    def of(cls, errors: SegmentErrors) -> DistanceTable:
        def stats(mask: np.ndarray) -> GroupStats:
            a, r = errors.abs_m[mask], errors.rel_pct[mask]
            if a.size == 0:
                return GroupStats(0, math.nan, math.nan, math.nan, math.nan)
            return GroupStats(int(a.size), float(a.mean()), float(np.median(a)), float(r.mean()), float(np.median(r)))

        return cls(stats(errors.to_vp1), stats(~errors.to_vp1))

    def to_dict(self) -> dict:
        return asdict(self)


def measure_with_calibration(gt: GroundTruth, cal: Calibration) -> SegmentErrors:
    """Every measured segment of the recording, measured with ``cal``."""
    return SegmentErrors(road_distance(cal, gt.distance_pairs), gt.distance_m, gt.to_vp1)


def calibration_from_segments(gt: GroundTruth, pp: np.ndarray) -> Calibration:
    """Vanishing points from the recording's own measured segments (no scale yet).

    Raises ``CalibrationError`` naming the reason when a group has fewer than two
    segments, its segments all lie on one image line, or the vanishing points do not
    make a camera.
    """
    pairs, to_vp1 = gt.distance_pairs, gt.to_vp1
    n_u, n_v = int(to_vp1.sum()), int((~to_vp1).sum())
    if n_u < 2 or n_v < 2:
        raise CalibrationError(f"{n_u} segment(s) along the road and {n_v} across; at least 2 in each group are needed")
    return calibrate_from_lines(pairs[to_vp1], pairs[~to_vp1], np.asarray(pp, dtype=np.float64))


def leave_one_out(gt: GroundTruth, pp: np.ndarray) -> tuple[Calibration, SegmentErrors, np.ndarray]:
    """Calibrate from the segments; each segment in turn is the reference length and the
    others are measured.  Returns the (scale-less) calibration, all measurements, and for
    each measurement whether its reference segment ran along the road."""
    cal = calibration_from_segments(gt, pp)
    pairs, truth, to_vp1 = gt.distance_pairs, gt.distance_m, gt.to_vp1
    k = len(pairs)
    # Plane-unit lengths once (scale 1); each reference choice only rescales them.
    unit = road_distance(cal.with_scale(1.0), pairs)
    if not np.all(np.isfinite(unit)):
        raise CalibrationError("a measured segment end lies above the horizon of the fitted calibration")
    measured, true_len, along, ref_along = [], [], [], []
    for ref in range(k):
        scale = scale_from_reference(cal, pairs[ref].reshape(2, 2), float(truth[ref]))
        others = np.arange(k) != ref
        measured.append(scale * unit[others])
        true_len.append(truth[others])
        along.append(to_vp1[others])
        ref_along.append(np.full(k - 1, bool(to_vp1[ref])))
    errors = SegmentErrors(np.concatenate(measured), np.concatenate(true_len), np.concatenate(along))
    return cal, errors, np.concatenate(ref_along)
