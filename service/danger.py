"""Danger recognition for one camera (DESIGN.md step 6): the per-frame measures the events build on.

`DangerAnalyzer.update` takes the frame's `VehicleBatch` and returns `FrameMeasures`: the all-pairs
surrogate safety measures (`service.safety`), the post-encroachment events of this frame (which
need the short occupancy history the analyzer keeps), and the danger map with the crashes it
predicts (`service.danger_map`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.danger_config import DangerConfig
from service.danger_map import CrashPrediction, DangerGrid, DangerMapResult, combine_danger, danger_map
from service.safety import (
    CONFLICT_TYPES,
    PairMeasures,
    PetEvent,
    PetTracker,
    VehicleBatch,
    box_footprint,
    conflict_type,
    pair_measures,
)

__all__ = [
    "CONFLICT_TYPES",
    "CrashPrediction",
    "DangerAnalyzer",
    "DangerConfig",
    "DangerGrid",
    "DangerMapResult",
    "FrameMeasures",
    "PairMeasures",
    "PetEvent",
    "VehicleBatch",
    "box_footprint",
    "combine_danger",
    "conflict_type",
    "danger_map",
    "pair_measures",
]


@dataclass
class FrameMeasures:
    frame: int
    t: float
    pairs: PairMeasures
    pet: list[PetEvent]
    danger: DangerMapResult


class DangerAnalyzer:
    """Stateful only for PET (the occupancy history); everything else is a pure function of the frame."""

    def __init__(self, cfg: DangerConfig | None = None, keep_grid: bool = False) -> None:
        self.cfg = cfg or DangerConfig()
        self.keep_grid = keep_grid
        self._pet = PetTracker(self.cfg)
        self._t_last = -np.inf

    def update(self, frame: int, t: float, batch: VehicleBatch, gaps: np.ndarray | None = None) -> FrameMeasures:
        if not np.isfinite(t):
            raise ValueError(f"DangerAnalyzer.update: t must be a finite time in seconds, got {t}")
        if t < self._t_last:
            raise ValueError(f"DangerAnalyzer.update: time went backwards ({t} s after {self._t_last} s)")
        self._t_last = t
        pairs = pair_measures(batch, self.cfg, gaps)
        pet = self._pet.update(t, batch, pairs.heading)
        dm = danger_map(batch, self.cfg, keep_grid=self.keep_grid)
        return FrameMeasures(frame, t, pairs, pet, dm)
