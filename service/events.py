"""Alerts from the danger measures (DESIGN.md step 7): typed, one incident per pair, updated not repeated.

`EventEngine.step(frame, t, batch, measures)` turns a frame's `FrameMeasures` (computed here when
not given) into `service.schemas.Alert`s:

- ``close_following``: time headway below ``headway_s`` (above ``headway_min_speed_kmh``), sustained;
- ``conflict``: TTC at or below ``ttc_s`` or, between vehicles heading the same way (rear-end angle),
  DRAC at or above ``drac_mps2`` (sustained); or PET at or below ``pet_s`` for lane-change/crossing
  angles (PET of following traffic is just its headway);
- ``crash_predicted``: the danger map reaches ``crash_danger`` within the horizon;
- ``crash_detected``: footprints meet with a relative speed, then the impact signature (a speed drop
  steeper than ``impact_decel_mps2`` or a vehicle stopping) follows within ``impact_window_s``, so
  momentary box-noise overlaps between neighbours in adjacent lanes raise nothing;
- ``stopped_vehicle``: slower than ``stopped_speed_kmh`` for ``stopped_min_s`` while vehicles pass
  nearby (a live lane) and not merely queued behind another stopped vehicle;
- ``speeding``: above the camera's limit plus tolerance, sustained.

Pairs whose faster vehicle is slower than ``min_conflict_speed_kmh`` raise nothing (standing queues),
nor do tracks younger than ``min_obs`` observations.  An incident keeps its ``id`` while its condition
recurs within ``incident_close_s``; it is re-sent (``update`` + 1) only when its severity rises by
``severity_step`` or every ``update_period_s``.  Conflicts are kept as SSAM-like records
(`write_ssam_csv`), and every close call is added to the `HotspotMap`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from service.danger import DangerAnalyzer, FrameMeasures
from service.danger_config import DangerConfig
from service.safety import CONFLICT_TYPES, KMH, PairMeasures, VehicleBatch, conflict_type, upper_triangle
from service.schemas import Alert

# Longest frame interval over which a contact between frames is inferred from the closing speed (`step`):
# beyond it (a stall in the stream) the last positions say too little of where the vehicles met.
MAX_SWEEP_S = 0.1
CLOSE_CALL_TYPES = ("close_following", "conflict", "crash_predicted", "crash_detected")
# A vehicle's direction of travel is that of its displacement over the last seconds (its velocity
# integrated with this time constant), taken once that displacement is this long: the velocity of a
# vehicle at rest is the tracker's noise, and one frame's of it must not turn the vehicle round.
TRAVEL_TAU_S = 2.0
TRAVEL_MIN_M = 1.0


def _num(x: float) -> float | None:
    """A measure for JSON: None where it is undefined (inf / nan)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _overlap_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """Area shared by convex footprints a, b (4,2) m over the smaller one's area."""
    area, _ = cv2.intersectConvexConvex(a.astype(np.float32), b.astype(np.float32))
    smaller = min(abs(cv2.contourArea(a.astype(np.float32))), abs(cv2.contourArea(b.astype(np.float32))))
    return float(area) / smaller if smaller > 0 else 0.0


def _std_within(cov: np.ndarray, limit: float) -> np.ndarray:
    """``sqrt(eigvalsh(cov)[:, -1]) <= limit`` for symmetric 2x2 covariances (N, 2, 2), mostly without LAPACK.

    The larger eigenvalue in closed form agrees with LAPACK's to a few ulps (a relative 1e-15),
    so only values within a relative 1e-9 of the limit (or not finite) could compare otherwise:
    those few, if any, are decided by eigvalsh itself.
    """
    a, b, d = cov[:, 0, 0], cov[:, 1, 0], cov[:, 1, 1]  # (eigvalsh reads the lower triangle)
    h = 0.5 * (a - d)
    with np.errstate(invalid="ignore"):  # (a covariance that is none gives NaN: decided below)
        std = np.sqrt(0.5 * (a + d) + np.sqrt(h * h + b * b))
    out = std <= limit
    unsure = np.nonzero(~(np.abs(std - limit) > 1e-9 * abs(limit)))[0]
    if len(unsure):
        out[unsure] = np.sqrt(np.linalg.eigvalsh(cov[unsure])[:, -1]) <= limit
    return out


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x))) if math.isfinite(x) else 0.0


# --------------------------------------------------------------------------------------------
# Hot spots
# --------------------------------------------------------------------------------------------


class HotspotMap:
    """Close calls accumulated on a road grid (the paper's proactive safety check).

    Sparse (a dict of cells), so an unbounded road costs nothing.
    """

    def __init__(self, cell_m: float = 2.0) -> None:
        if not cell_m > 0:
            raise ValueError(f"HotspotMap: cell_m must be positive, got {cell_m}")
        self.cell_m = float(cell_m)
        self._cells: dict[tuple[int, int], dict[str, float]] = {}

    def add(self, xy: Iterable[float], kind: str = "close_call", severity: float = 1.0) -> None:
        x, y = (float(v) for v in xy)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"HotspotMap.add: location must be finite metres, got {(x, y)}")
        key = (math.floor(x / self.cell_m), math.floor(y / self.cell_m))
        cell = self._cells.setdefault(key, {"count": 0.0, "severity": 0.0})
        cell["count"] += 1
        cell["severity"] += float(severity)
        cell[kind] = cell.get(kind, 0.0) + 1

    def __len__(self) -> int:
        return len(self._cells)

    def total(self) -> float:
        return float(sum(c["count"] for c in self._cells.values()))

    def _entry(self, key: tuple[int, int], cell: dict[str, float]) -> dict:
        return {
            "x_m": (key[0] + 0.5) * self.cell_m,
            "y_m": (key[1] + 0.5) * self.cell_m,
            **{k: (int(v) if k != "severity" else round(v, 4)) for k, v in cell.items()},
        }

    def top(self, k: int = 10) -> list[dict]:
        """The ``k`` cells with most close calls (ties: higher summed severity first)."""
        ranked = sorted(self._cells.items(), key=lambda kv: (-kv[1]["count"], -kv[1]["severity"], kv[0]))
        return [self._entry(key, cell) for key, cell in ranked[: max(0, int(k))]]

    def to_json(self) -> dict:
        return {"cell_m": self.cell_m, "cells": [self._entry(k, c) for k, c in sorted(self._cells.items())]}

    @classmethod
    def from_json(cls, data: dict) -> HotspotMap:
        hm = cls(float(data["cell_m"]))
        for e in data.get("cells", []):
            key = (math.floor(e["x_m"] / hm.cell_m), math.floor(e["y_m"] / hm.cell_m))
            hm._cells[key] = {k: float(v) for k, v in e.items() if k not in ("x_m", "y_m")}
        return hm

    def to_array(self, extent: tuple[float, float, float, float]) -> np.ndarray:
        """Counts on a dense grid [rows = y, cols = x] over ``extent`` (x0, x1, y0, y1), e.g. for a heat-map image."""
        x0, x1, y0, y1 = extent
        i0, j0 = math.floor(x0 / self.cell_m), math.floor(y0 / self.cell_m)
        w = max(1, math.ceil(x1 / self.cell_m) - i0)
        h = max(1, math.ceil(y1 / self.cell_m) - j0)
        out = np.zeros((h, w))
        for (ix, iy), cell in self._cells.items():
            if 0 <= ix - i0 < w and 0 <= iy - j0 < h:
                out[iy - j0, ix - i0] = cell["count"]
        return out


# --------------------------------------------------------------------------------------------
# SSAM-like conflict records
# --------------------------------------------------------------------------------------------

SSAM_COLUMNS = (
    "incident_id",
    "t_start_s",
    "t_end_s",
    "t_min_ttc_s",
    "vehicle_a",
    "vehicle_b",
    "ttc_s",
    "pet_s",
    "drac_mps2",
    "max_speed_kmh",
    "delta_v_kmh",
    "angle_deg",
    "conflict_type",
    "x_m",
    "y_m",
)


@dataclass
class ConflictRecord:
    """One conflict incident as SSAM reports it: extremes of the measures over its duration."""

    incident_id: str
    vehicles: tuple[int, int]
    t_start: float
    t_end: float
    ttc_s: float = math.inf  # minimum
    t_min_ttc: float | None = None
    pet_s: float = math.inf  # minimum
    drac_mps2: float = 0.0  # maximum
    max_speed_kmh: float = 0.0
    delta_v_kmh: float = 0.0  # at the minimum TTC (SSAM's DeltaS), else the largest seen
    angle_deg: float = 0.0  # at the minimum TTC, else at the minimum PET
    location: tuple[float, float] = (math.nan, math.nan)

    def add(self, t: float, m: dict[str, float | None], location: tuple[float, float]) -> None:
        self.t_end = t
        ttc, pet, drac = m.get("ttc_s"), m.get("pet_s"), m.get("drac_mps2")
        self.max_speed_kmh = max(self.max_speed_kmh, m.get("speed_kmh") or 0.0)
        if ttc is not None and ttc < self.ttc_s:
            self.ttc_s, self.t_min_ttc = ttc, t
            self.delta_v_kmh = m.get("delta_v_kmh") or 0.0
            self.angle_deg = m.get("angle_deg") or 0.0
            self.location = location
        elif self.t_min_ttc is None:
            self.delta_v_kmh = max(self.delta_v_kmh, m.get("delta_v_kmh") or 0.0)
        if pet is not None and pet < self.pet_s:
            self.pet_s = pet
            if self.t_min_ttc is None:
                self.angle_deg = m.get("angle_deg") or 0.0
                self.location = location
        if drac is not None:
            self.drac_mps2 = max(self.drac_mps2, drac)
        if not math.isfinite(self.location[0]):
            self.location = location

    def conflict_type(self, cfg: DangerConfig | None = None) -> str:
        return CONFLICT_TYPES[int(conflict_type(self.angle_deg, cfg))]

    def row(self, cfg: DangerConfig | None = None) -> dict[str, object]:
        def f(x: float | None, nd: int = 3) -> str:
            return "" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"

        return {
            "incident_id": self.incident_id,
            "t_start_s": f(self.t_start),
            "t_end_s": f(self.t_end),
            "t_min_ttc_s": f(self.t_min_ttc),
            "vehicle_a": self.vehicles[0],
            "vehicle_b": self.vehicles[1],
            "ttc_s": f(self.ttc_s),
            "pet_s": f(self.pet_s),
            "drac_mps2": f(self.drac_mps2 if self.drac_mps2 > 0 else None),
            "max_speed_kmh": f(self.max_speed_kmh, 2),
            "delta_v_kmh": f(self.delta_v_kmh, 2),
            "angle_deg": f(self.angle_deg, 1),
            "conflict_type": self.conflict_type(cfg),
            "x_m": f(self.location[0], 2),
            "y_m": f(self.location[1], 2),
        }


def ssam_csv(records: Iterable[ConflictRecord], cfg: DangerConfig | None = None) -> str:
    """The conflict records as CSV text (columns `SSAM_COLUMNS`; undefined measures are empty)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SSAM_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in sorted(records, key=lambda r: (r.t_start, r.incident_id)):
        w.writerow(r.row(cfg))
    return buf.getvalue()


def write_ssam_csv(records: Iterable[ConflictRecord], path: str | Path, cfg: DangerConfig | None = None) -> Path:
    path = Path(path)
    path.write_text(ssam_csv(records, cfg))
    return path


# --------------------------------------------------------------------------------------------
# Engine state
# --------------------------------------------------------------------------------------------


@dataclass
class _Incident:
    id: str
    type: str
    vehicles: tuple[int, ...]
    first_t: float
    last_t: float
    last_emit_t: float
    severity: float  # highest so far
    emitted_severity: float
    updates: int = 0


@dataclass
class _Vehicle:
    """What the engine remembers of one track between frames."""

    times: deque = field(default_factory=deque)
    speeds: deque = field(default_factory=deque)
    vel: np.ndarray | None = None  # this frame's velocity
    prev_vel: np.ndarray | None = None  # previous frame's velocity
    prev_speed: float | None = None  # previous frame's speed
    heading: tuple[float, float] | None = None  # direction of travel (unit), once known
    travel: tuple[float, float] = (0.0, 0.0)  # recent displacement, m (decaying)
    crashed_with: set[int] = field(default_factory=set)  # vehicles it was in a detected crash with
    last_seen: float = -math.inf
    last_live: float = -math.inf  # last time vehicles passed it fast (its lane is live)
    decel: float = 0.0  # speed drop rate over decel_window_s, m/s²
    n_obs: int = -1  # fixes its track had at the last frame
    last_fix: float = -math.inf  # when its fix count last changed (a new measurement)

    def push(self, t: float, speed: float, vel: np.ndarray, vxy: tuple[float, float], window: float) -> None:
        """This frame's estimate; ``vxy`` is ``vel`` as Python floats (the displacement's arithmetic)."""
        self.prev_speed = self.speeds[-1] if self.speeds else None
        self.prev_vel = self.vel
        if self.times:
            dt = t - self.times[-1]
            keep = math.exp(-dt / TRAVEL_TAU_S)
            tx, ty = self.travel[0] * keep + vxy[0] * dt, self.travel[1] * keep + vxy[1] * dt
            self.travel = (tx, ty)
            dist = math.hypot(tx, ty)
            if dist >= TRAVEL_MIN_M:
                self.heading = (tx / dist, ty / dist)
        self.times.append(t)
        self.speeds.append(speed)
        self.last_seen = t
        # Keep only the window; the speed drop rate is against its oldest sample (at least half of it back).
        while len(self.times) > 1 and t - self.times[0] > window + 1e-9:
            self.times.popleft()
            self.speeds.popleft()
        dt = t - self.times[0]
        self.decel = (self.speeds[0] - speed) / dt if dt >= 0.5 * window else 0.0
        self.vel = vel


@dataclass
class _Contact:
    first_t: float
    last_t: float
    dv_kmh: float  # relative speed at first contact (before the impact changes it)
    speed_kmh: float  # faster vehicle at first contact
    pre_kmh: tuple[float, float] = (0.0, 0.0)  # each vehicle's speed just before the contact
    where: tuple[float, float] = (math.nan, math.nan)  # mid-point of the pair at first contact
    opposing: bool = False  # on opposite courses at first contact (head-on)
    key: tuple | None = None  # the crash incident it reports to (one per crash site)
    max_decel: float = 0.0
    max_overlap: float = 0.0  # deepest overlap of the footprints, as a fraction of the smaller one
    slow_since: float | None = None  # since when a vehicle of the pair has lost most of its speed
    rest_since: float | None = None  # since when the one vehicle of the pair still in view stands (`_rests_alone`)
    approached: bool = False  # seen apart and closing just before: a conflict or crash warning of the pair was open
    fired: bool = False


class _Sustain:
    """Per-key timers: a condition active since when, tolerating lapses up to ``grace`` seconds."""

    def __init__(self, grace: float) -> None:
        self.grace = grace
        self._on: dict[tuple, list[float]] = {}  # key -> [start, last]
        self._pruned = -math.inf  # when `prune` last ran

    def update(self, key: tuple, t: float) -> float:
        """Mark ``key`` active at ``t``; returns how long it has been active."""
        rec = self._on.get(key)
        if rec is None or t - rec[1] > self.grace:
            rec = [t, t]
            self._on[key] = rec
        rec[1] = t
        return t - rec[0]

    PRUNE_PERIOD_S = 1.0

    def prune(self, t: float) -> None:
        """Forget timers lapsed for longer than ``grace``, at most once every PRUNE_PERIOD_S.

        Forgetting only saves memory: `update` restarts a lapsed timer whether it is still kept or
        not, so pruning now and then (not on every frame, which cost a dict per frame) changes nothing.
        """
        if t - self._pruned < self.PRUNE_PERIOD_S:
            return
        self._pruned = t
        self._on = {k: v for k, v in self._on.items() if t - v[1] <= self.grace}


class EventEngine:
    """Alert logic of one camera; feed it every frame in time order."""

    def __init__(
        self,
        config: DangerConfig | None = None,
        camera: str | None = None,
        analyzer: DangerAnalyzer | None = None,
    ) -> None:
        self.cfg = config or DangerConfig()
        self.camera = camera
        self.analyzer = analyzer or DangerAnalyzer(self.cfg)
        self.hotspots = HotspotMap(self.cfg.hotspot_cell_m)
        self._vehicles: dict[int, _Vehicle] = {}
        self._contacts: dict[tuple[int, int], _Contact] = {}
        self._incidents: dict[tuple, _Incident] = {}
        self._sites: dict[tuple, tuple[float, float]] = {}  # open crash incidents -> where
        self._records: dict[str, ConflictRecord] = {}
        self._timers = _Sustain(self.cfg.grace_s)
        self._t_last = -math.inf

    # ---------------------------------------------------------------------------- public API

    def step(self, frame: int, t: float, batch: VehicleBatch, measures: FrameMeasures | None = None) -> list[Alert]:
        """Alerts raised or updated by this frame (empty for most frames)."""
        t = float(t)
        if not math.isfinite(t) or t < self._t_last:
            raise ValueError(f"EventEngine.step: t must be finite and non-decreasing, got {t} after {self._t_last}")
        dt = min(t - self._t_last, MAX_SWEEP_S) if math.isfinite(self._t_last) else 0.0  # (first frame: none)
        self._t_last = t
        if measures is None:
            measures = self.analyzer.update(frame, t, batch)
        elif measures.pairs.gap.shape != (len(batch), len(batch)):
            raise ValueError("EventEngine.step: measures do not belong to this batch (pair arrays of another size)")
        cfg = self.cfg
        out: list[Alert] = []
        ids = batch.ids
        n = len(batch)
        index = {int(v): k for k, v in enumerate(ids.tolist())}
        speed = batch.speed
        valid = batch.n_obs >= cfg.min_obs
        # Far away (a pixel is metres of road) or coasting, a footprint may touch another by chance, and a
        # PET over 0.5 m cells or a TTC is the position noise's: contacts and conflicts need this.
        placed = (
            _std_within(batch.pred_cov[:, 0], cfg.contact_max_pos_std_m)
            if batch.pred_cov.shape[1]
            else np.ones(n, dtype=bool)
        )
        self._remember(t, batch)
        pm = measures.pairs

        may_conflict = None  # (N, N): pairs that may raise a conflict, by TTC / DRAC or by PET
        if n >= 2:
            # Pair tests on the dense (N, N) tables, pairs i < j taken in row order (as triu_indices
            # lists them): cheaper than gathering every pair's values first.
            fast = np.maximum(speed[:, None], speed[None, :]) >= cfg.min_conflict_speed_kmh / KMH
            gate = valid[:, None] & valid[None, :] & fast
            # Touching footprints are a contact, the crash detector's business, not a near miss (SSAM's
            # conflicts have TTC > 0): merged blobs' tracks touch for seconds with TTC 0.
            may_conflict = gate & (pm.gap > cfg.contact_gap_m) & placed[:, None] & placed[None, :]
            # conflicts by TTC / DRAC (sustained)
            # DRAC is a car-following measure (the follower's braking to match the leader); between
            # vehicles on other courses it mostly measures how far a constant velocity is extrapolated.
            following = pm.angle < cfg.rear_end_max_deg
            # (NaN DRAC compares False, as zero does against the positive drac_mps2: no nan_to_num needed)
            hit = may_conflict & upper_triangle(n) & ((pm.ttc <= cfg.ttc_s) | (following & (pm.drac >= cfg.drac_mps2)))
            for i, j in zip(*(k.tolist() for k in np.nonzero(hit)), strict=True):
                if pm.angle[i, j] >= cfg.opposite_min_deg and not self._paths_meet(batch, i, j):
                    continue  # oncoming traffic passing in its own lane
                if self._too_wide(pm, i, j, cfg.conflict_max_width_m):
                    continue  # (a box no vehicle's: its measures are a phantom's)
                key = ("conflict", *sorted((int(ids[i]), int(ids[j]))))
                if self._timers.update(key, t) >= cfg.conflict_sustain_s:
                    m = self._pair_dict(batch, pm, i, j)
                    self._conflict(out, frame, t, key, m, self._mid(batch, i, j))
            # contacts (crash detection)
            mature = (batch.n_obs >= cfg.contact_min_obs) & placed
            # (after the conflicts: their records may have made some gaps exact)
            # Footprints are seen once a frame: two vehicles that close at v m/s touch between two frames, and
            # the frame nearest the touch shows them up to half an interval's closing apart (a rear-end at
            # 40 km/h: 0.22 m at 25 fps), after which the struck one's blob may swallow the other's.
            with np.errstate(divide="ignore", invalid="ignore"):
                rate = np.maximum(pm.closing, np.where(pm.ttc > 0, pm.gap / pm.ttc, 0.0))
            reach = cfg.contact_gap_m + 0.5 * np.nan_to_num(np.maximum(rate, 0.0), posinf=0.0) * dt
            touch = gate & upper_triangle(n) & mature[:, None] & mature[None, :] & (pm.gap <= reach)
            for i, j in zip(*(k.tolist() for k in np.nonzero(touch)), strict=True):
                if pm.angle[i, j] >= cfg.opposite_min_deg and not self._paths_meet(batch, i, j):
                    continue  # oncoming vehicles whose outlines merged in the image as they passed
                pair = tuple(sorted((int(ids[i]), int(ids[j]))))
                if pair not in self._contacts:
                    self._contacts[pair] = self._new_contact(t, batch, pm, i, j)
                c = self._contacts[pair]
                c.last_t = t
                c.max_overlap = max(c.max_overlap, _overlap_fraction(batch.footprint[i], batch.footprint[j]))
        # conflicts by PET (instantaneous: the measure already spans the two passages)
        for ev in measures.pet:
            i, j = index.get(ev.first), index.get(ev.second)
            if i is None or j is None or ev.pet_s > cfg.pet_s or ev.angle_deg < cfg.rear_end_max_deg:
                continue
            if may_conflict is None or not may_conflict[i, j]:
                continue  # (too young, too slow, touching or placed too loosely: as above)
            if self._too_wide(pm, i, j, cfg.conflict_max_width_m):
                continue
            key = ("conflict", *sorted((ev.first, ev.second)))
            m = self._pair_dict(batch, pm, i, j)
            m["pet_s"] = ev.pet_s
            m["angle_deg"] = ev.angle_deg
            m["conflict_type_code"] = float(conflict_type(ev.angle_deg, cfg))
            self._conflict(out, frame, t, key, m, ev.location)
        self._crash_detected(out, frame, t, batch, pm, index)
        self._close_following(out, frame, t, batch, pm, valid)
        self._crash_predicted(out, frame, t, batch, pm, measures, index, valid)
        self._stopped(out, frame, t, batch, valid)
        self._speeding(out, frame, t, batch, valid)
        self._expire(t, n)
        return out

    MAX_RECORDS = 10_000  # a long-running camera keeps this many conflict records (oldest dropped first)

    def conflict_records(self) -> list[ConflictRecord]:
        return sorted(self._records.values(), key=lambda r: (r.t_start, r.incident_id))

    def drain_conflict_records(self, closed_only: bool = True) -> list[ConflictRecord]:
        """Hand over (and forget) the conflict records, by default only those of closed incidents."""
        t = self._t_last
        done = [k for k, r in self._records.items() if not closed_only or t - r.t_end > self.cfg.incident_close_s]
        out = [self._records.pop(k) for k in done]
        return sorted(out, key=lambda r: (r.t_start, r.incident_id))

    def ssam_csv(self) -> str:
        return ssam_csv(self._records.values(), self.cfg)

    def write_ssam_csv(self, path: str | Path) -> Path:
        return write_ssam_csv(self._records.values(), path, self.cfg)

    def hotspots_json(self) -> str:
        return json.dumps(self.hotspots.to_json())

    # ---------------------------------------------------------------------------- helpers

    def _remember(self, t: float, batch: VehicleBatch) -> None:
        w = self.cfg.decel_window_s
        vel = batch.vel
        for k, (vid, sp, n, vxy) in enumerate(
            zip(batch.ids.tolist(), batch.speed.tolist(), batch.n_obs.tolist(), vel.tolist(), strict=True)
        ):
            mem = self._vehicles.get(vid)
            if mem is None:
                mem = self._vehicles[vid] = _Vehicle()
            mem.push(t, sp, vel[k], vxy, w)
            if n != mem.n_obs:
                mem.n_obs, mem.last_fix = n, t

    @staticmethod
    def _mid(batch: VehicleBatch, i: int, j: int) -> tuple[float, float]:
        p = 0.5 * (batch.pos[i] + batch.pos[j])
        return float(p[0]), float(p[1])

    def _pair_dict(self, batch: VehicleBatch, pm, i: int, j: int) -> dict[str, float | None]:
        hw = min(pm.headway[i, j], pm.headway[j, i])
        return {
            "ttc_s": _num(pm.ttc[i, j]),
            "pet_s": None,
            "drac_mps2": _num(pm.drac[i, j]),
            "headway_s": _num(hw),
            "gap_m": pm.exact_gap(i, j),  # pm.gap is a lower bound for far pairs
            "speed_kmh": float(max(batch.speed[i], batch.speed[j]) * KMH),
            "delta_v_kmh": float(pm.delta_v[i, j] * KMH),
            "closing_mps": float(pm.closing[i, j]),
            "angle_deg": float(pm.angle[i, j]),
            "conflict_type_code": float(conflict_type(pm.angle[i, j], self.cfg)),
        }

    def _emit(
        self,
        out: list[Alert],
        key: tuple,
        kind: str,
        vehicles: tuple[int, ...],
        frame: int,
        t: float,
        severity: float,
        location: tuple[float, float],
        measures: dict[str, float | None] | Callable[[], dict[str, float | None]],
    ) -> _Incident:
        """Open or update the incident ``key``; append an Alert to ``out`` when it is to be sent.

        ``measures`` may be a function that builds them: it is called only for an alert that is sent
        (most frames of an open incident send nothing).
        """
        cfg = self.cfg
        severity = _clip01(severity)
        inc = self._incidents.get(key)
        if inc is not None and t - inc.last_t > cfg.incident_close_s:
            inc = None  # closed: a new incident with a new id
        send = False
        if inc is None:
            prefix = f"{self.camera}:" if self.camera else ""
            inc = _Incident(
                id=f"{prefix}{kind}:{'-'.join(str(v) for v in vehicles)}:{frame}",
                type=kind,
                vehicles=vehicles,
                first_t=t,
                last_t=t,
                last_emit_t=t,
                severity=severity,
                emitted_severity=severity,
            )
            self._incidents[key] = inc
            send = True
            if kind in CLOSE_CALL_TYPES:
                self.hotspots.add(location, kind, severity)
        else:
            inc.last_t = t
            inc.severity = max(inc.severity, severity)
            period = cfg.update_period_s
            if inc.severity >= inc.emitted_severity + cfg.severity_step - 1e-12 or (
                period is not None and t - inc.last_emit_t >= period
            ):
                inc.updates += 1
                send = True
        if send:
            inc.last_emit_t = t
            inc.emitted_severity = inc.severity
            out.append(
                Alert(
                    id=inc.id,
                    type=kind,
                    frame=int(frame),
                    t=t,
                    vehicles=list(vehicles),
                    location_m=(float(location[0]), float(location[1])),
                    severity=inc.severity,
                    measures=measures() if callable(measures) else measures,
                    update=inc.updates,
                    camera=self.camera,
                )
            )
        return inc

    # ---------------------------------------------------------------------------- alert types

    def _conflict(self, out, frame, t, key, m, loc) -> None:
        cfg = self.cfg
        terms = [0.0]
        if m.get("ttc_s") is not None:
            terms.append(1.0 - m["ttc_s"] / cfg.ttc_s)
        if m.get("pet_s") is not None:
            terms.append(1.0 - m["pet_s"] / cfg.pet_s)
        if m.get("drac_mps2") is not None:
            terms.append(m["drac_mps2"] / cfg.max_decel_mps2)
        inc = self._emit(out, key, "conflict", key[1:], frame, t, max(terms), loc, m)
        rec = self._records.get(inc.id)
        if rec is None:
            rec = self._records[inc.id] = ConflictRecord(inc.id, key[1:], t, t)
        rec.add(t, m, loc)

    def _new_contact(self, t: float, batch: VehicleBatch, pm, i: int, j: int) -> _Contact:
        if batch.ids[i] > batch.ids[j]:
            i, j = j, i  # ``pre_kmh`` is read in the pair's order: ascending ids, not the batch's
        dv = float(pm.delta_v[i, j])
        a, b = self._vehicles.get(int(batch.ids[i])), self._vehicles.get(int(batch.ids[j]))
        sp = max(batch.speed[i], batch.speed[j])
        if a is not None and b is not None and a.prev_vel is not None and b.prev_vel is not None:
            dv = max(dv, float(np.linalg.norm(a.prev_vel - b.prev_vel)))
        # The velocities a frame before contact, before any impact shows in the filter.
        pre = []
        for mem, k in ((a, i), (b, j)):
            v = float(batch.speed[k])
            if mem is not None and mem.prev_speed is not None:
                v = max(v, mem.prev_speed)
            pre.append(v * KMH)
        sp = max(sp, *(p / KMH for p in pre))
        pair = (int(batch.ids[i]), int(batch.ids[j]))
        approached = any(
            (inc := self._incidents.get((kind, *pair))) is not None and t - inc.last_t <= self.cfg.incident_close_s
            for kind in ("conflict", "crash_predicted")
        )
        return _Contact(
            first_t=t,
            last_t=t,
            dv_kmh=dv * KMH,
            speed_kmh=float(sp) * KMH,
            pre_kmh=(pre[0], pre[1]),
            where=self._mid(batch, i, j),
            opposing=bool(pm.angle[i, j] >= self.cfg.opposite_min_deg),
            approached=approached,
        )

    def _crash_detected(self, out, frame, t, batch: VehicleBatch, pm, index: dict[int, int]) -> None:
        cfg = self.cfg
        for pair, c in list(self._contacts.items()):
            # Vehicles part after an impact: an unfired contact waits out the impact window.
            if (c.fired and t - c.last_t > cfg.incident_close_s) or (
                not c.fired and t - c.first_t > cfg.impact_window_s
            ):
                del self._contacts[pair]
                continue
            i, j = index.get(pair[0]), index.get(pair[1])
            present = [k for k in (i, j) if k is not None]
            if not present:
                continue
            # After an impact one vehicle may leave the view (or its track): judge on who is left.
            c.max_decel = max([c.max_decel] + [self._vehicles[int(batch.ids[k])].decel for k in present])
            if i is not None and j is not None:
                m = self._pair_dict(batch, pm, i, j)
                loc = self._mid(batch, i, j)
            else:
                k = present[0]
                m = {"speed_kmh": float(batch.speed[k]) * KMH}
                loc = (float(batch.pos[k, 0]), float(batch.pos[k, 1]))
            m["delta_v_kmh"] = c.dv_kmh
            m["impact_decel_mps2"] = c.max_decel
            sev = 0.6 + 0.4 * _clip01(c.dv_kmh / 40.0)
            key = c.key or ("crash_detected", *pair)
            loc = c.where  # where they hit, not where they came to rest: where help is needed
            if c.fired:
                if c.last_t == t:  # still in contact: keep the incident alive
                    self._emit(out, key, "crash_detected", pair, frame, t, sev, loc, m)
                continue
            if t - c.first_t + 1e-9 < cfg.contact_min_s or c.dv_kmh < cfg.min_impact_dv_kmh:
                continue
            # A hard contact after which one of the pair is gone (its blob merged into the other's, the usual
            # sight of two wrecks) has not "gone on": it waits the whole impact window for the one left to stop.
            hard_alone = len(present) == 1 and c.dv_kmh >= cfg.impact_min_drop_kmh
            if c.slow_since is None and t - c.last_t > cfg.impact_onset_s and not hard_alone:
                del self._contacts[pair]  # they touched and went on: no impact followed
                continue
            # One outline inside another is a blob of a bigger vehicle, not a second one hitting it, unless the
            # two were seen apart and closing just before: then it is the wrecks' merged blob, and only the
            # one left coming to rest can tell (its outline no longer says where either is).
            deep = c.max_overlap > cfg.max_contact_overlap
            if deep and not (hard_alone and c.approached):
                continue
            # (a merged blob's outline says nothing of either vehicle's speed: only the rest below can tell)
            lost, drop_kmh = (False, 0.0) if deep else self._speed_lost(c, t, batch, i, j)
            if lost and i is not None and j is not None:
                # A collision changes the pair's relative motion: they end up moving alike, or (side by
                # side) one stops, a sideswiped car spinning out.  Vehicles whose speed difference at
                # contact survives went past each other (an overlap in the image); head-on, both stop.
                rel_kmh = float(np.linalg.norm(batch.vel[i] - batch.vel[j])) * KMH
                allowed = (
                    cfg.impact_rel_speed_frac * c.dv_kmh
                    if c.opposing
                    else max(cfg.impact_rel_speed_frac * c.dv_kmh, drop_kmh)
                )
                lost = rel_kmh <= max(allowed, cfg.min_impact_dv_kmh)
            if (
                not lost
                and hard_alone
                and self._rests_alone(c, t, batch, present[0], c.pre_kmh[0 if i is not None else 1])
            ):
                lost, c.slow_since = True, c.rest_since  # (sustained from the start of this rest)
            if not lost:
                # With one of the pair out of view (the wreck hidden in the other's blob, its track lost), the
                # one left that lost little says nothing of the other: the signature waits, it is not undone.
                if i is not None and j is not None:
                    c.slow_since = None
                continue
            c.slow_since = t if c.slow_since is None else c.slow_since
            if t - c.slow_since + 1e-9 >= cfg.impact_sustain_s:
                c.fired = True
                for a, b in (pair, pair[::-1]):
                    if a in self._vehicles:
                        self._vehicles[a].crashed_with.add(b)
                c.key = key = self._crash_site(key, loc, t)
                self._emit(out, key, "crash_detected", pair, frame, t, sev, loc, m)

    def _speed_lost(
        self, c: _Contact, t: float, batch: VehicleBatch, i: int | None, j: int | None
    ) -> tuple[bool, float]:
        """(whether a vehicle of the pair has lost most of its pre-contact speed, fast; the largest drop, km/h).

        The impact signature: a vehicle of the pair keeps most of its speed lost.  Box noise and blobs merging
        in the image make momentary overlaps and speed dips, not this.  It must also come fast: a car slowing
        gently into a queue behind a stopped one (whose footprints touch through box noise) is no impact.
        """
        cfg = self.cfg
        lost, drop_kmh = False, 0.0
        elapsed = max(t - c.first_t, 1e-3)
        for n, k in enumerate((i, j)):
            if k is not None:
                p, v = c.pre_kmh[n], float(batch.speed[k]) * KMH
                big = p - v >= max(cfg.impact_min_drop_kmh, cfg.impact_drop_frac * p)
                fast = c.slow_since is not None or (p - v) / KMH / elapsed >= cfg.impact_mean_decel_mps2
                lost |= big and fast
                drop_kmh = max(drop_kmh, p - v)
        return lost, drop_kmh

    def _rests_alone(self, c: _Contact, t: float, batch: VehicleBatch, k: int, pre_kmh: float) -> bool:
        """Whether vehicle ``k``, the one of a hard contact's pair still in view, has come to rest from
        ``pre_kmh`` before the contact: that was at least ``impact_min_drop_kmh`` (a standing vehicle that a
        passing one's blob merged with lost nothing), it is now under ``impact_rest_kmh``, and not in a queue
        behind another slow vehicle (``c.rest_since``: since when).

        A car struck from behind is first pushed on, then brakes, so its speed drops below the one it had
        before the contact only seconds later, and with the other wreck merged into its blob there is no
        second track to compare with; coming to rest within the impact window after a contact this hard
        is the impact's signature."""
        cfg = self.cfg
        kmh = batch.speed * KMH
        slowish = np.nonzero(kmh < cfg.live_speed_kmh)[0]
        mem = self._vehicles[int(batch.ids[k])]
        if pre_kmh < cfg.impact_min_drop_kmh or kmh[k] > cfg.impact_rest_kmh or self._queued(batch, k, slowish, mem):
            c.rest_since = None
            return False
        c.rest_since = t if c.rest_since is None else c.rest_since
        return True

    def _crash_site(self, key: tuple, loc: tuple[float, float], t: float) -> tuple:
        """One incident per crash site: vehicles piling into an open crash nearby update it."""
        cfg = self.cfg
        for k, site in list(self._sites.items()):
            inc = self._incidents.get(k)
            if inc is None or t - inc.last_t > cfg.incident_close_s:
                del self._sites[k]
            elif math.hypot(loc[0] - site[0], loc[1] - site[1]) <= cfg.crash_site_m:
                return k
        self._sites[key] = loc
        return key

    def _close_following(self, out, frame, t, batch: VehicleBatch, pm, valid: np.ndarray) -> None:
        cfg = self.cfg
        lead = pm.leader
        has = np.nonzero(lead >= 0)[0]
        hw_all = pm.headway[has, lead[has]]
        near = valid[has] & valid[lead[has]] & (hw_all < cfg.headway_s)
        if not near.any():
            return
        close, hws = has[near], hw_all[near]
        # Every close pair's numbers at once, as Python numbers (the values the per-pair numpy
        # scalars had): ids, headways and the pairs' mid-points (`_mid`, elementwise the same).
        mids = (0.5 * (batch.pos[close] + batch.pos[lead[close]])).tolist()
        rows = zip(
            close.tolist(),
            lead[close].tolist(),
            batch.ids[close].tolist(),
            batch.ids[lead[close]].tolist(),
            hws.tolist(),
            mids,
            strict=True,
        )
        for i, j, vi, vj, hw, mid in rows:
            key = ("close_following", vi, vj)
            if self._timers.update(key, t) < cfg.close_following_sustain_s:
                continue
            sev = 1.0 - hw / cfg.headway_s

            def measures(i: int = i, j: int = j, hw: float = hw) -> dict[str, float | None]:
                # (leader pairs' gaps are exact already: building these later changes nothing in pm)
                return {**self._pair_dict(batch, pm, i, j), "headway_s": float(hw)}

            self._emit(out, key, "close_following", key[1:], frame, t, sev, (mid[0], mid[1]), measures)

    def _crash_predicted(self, out, frame, t, batch, pm, measures: FrameMeasures, index, valid) -> None:
        cfg = self.cfg
        for pr in measures.danger.predictions:
            i, j = index.get(pr.pair[0]), index.get(pr.pair[1])
            if i is None or j is None or not (valid[i] and valid[j]):
                continue
            if min(batch.n_obs[i], batch.n_obs[j]) < cfg.predict_min_obs:
                continue
            if t - min(self._vehicles[p].last_fix for p in pr.pair) > cfg.predict_max_coast_s:
                continue  # a coasting track's course is an extrapolation already
            if max(batch.speed[i], batch.speed[j]) * KMH < cfg.min_conflict_speed_kmh:
                continue
            # A prediction is about vehicles still apart and closing; touching ones are the
            # crash detector's business.
            if pm.gap[i, j] <= cfg.contact_gap_m or self._gap_closing(pm, i, j) < cfg.predict_min_closing_mps:
                continue
            if pr.contact_s is not None and pr.contact_s < cfg.predict_min_lead_s:
                continue
            if self._too_wide(pm, i, j, cfg.predict_max_width_m):
                continue
            if pm.angle[i, j] >= cfg.opposite_min_deg and not self._paths_meet(batch, i, j):
                continue
            key = ("crash_predicted", *pr.pair)
            if self._timers.update(key, t) + 1e-9 < cfg.crash_predicted_sustain_s:
                continue
            m = self._pair_dict(batch, pm, i, j)
            m["danger"] = pr.danger
            m["horizon_s"] = pr.horizon_s
            m["contact_in_s"] = pr.contact_s
            self._emit(out, key, "crash_predicted", pr.pair, frame, t, pr.danger, pr.location, m)

    @staticmethod
    def _gap_closing(pm: PairMeasures, i: int, j: int) -> float:
        """How fast the footprints of pair (i, j) approach, m/s: on a collision course the mean rate at which
        their gap closes until contact (gap / TTC), else (and at least) the rate at which their centres approach.

        The centres' rate alone misses a sideswipe: side by side, the one drifting across its lane closes the
        gap at its lateral speed (1-2 m/s) while their centres, a car length apart along the road, barely
        approach (0.3 m/s in `sideswipe_mast_coming`) or part, when the drifting one is the faster.
        """
        closing = float(pm.closing[i, j])
        ttc = float(pm.ttc[i, j])
        if math.isfinite(ttc) and ttc > 0:
            closing = max(closing, pm.exact_gap(i, j) / ttc)
        return closing

    @staticmethod
    def _too_wide(pm: PairMeasures, i: int, j: int, limit: float) -> bool:
        """Whether either footprint of pair (i, j) is wider across its heading than ``limit`` m: no road vehicle's."""
        return max(float(pm.width[i]), float(pm.width[j])) > limit

    def _paths_meet(self, batch: VehicleBatch, i: int, j: int) -> bool:
        """Whether two opposing vehicles' paths overlap laterally (else they pass in their lanes), across the
        velocity of ``i`` (a standing ``i``: zero, so they meet)."""
        d = batch.vel[i] / max(float(batch.speed[i]), 1e-6)
        normal = np.array([-d[1], d[0]])
        lateral = abs(float((batch.pos[j] - batch.pos[i]) @ normal))
        half = [0.5 * float(np.ptp(batch.footprint[k] @ normal)) for k in (i, j)]
        return lateral <= half[0] + half[1] + self.cfg.opposite_lateral_margin_m

    def _stopped(self, out, frame, t, batch: VehicleBatch, valid: np.ndarray) -> None:
        cfg = self.cfg
        kmh = batch.speed * KMH
        stopped = np.nonzero(valid & (kmh <= cfg.stopped_speed_kmh))[0]
        if len(stopped) == 0:
            return
        moving = np.nonzero(kmh >= cfg.live_speed_kmh)[0]
        slowish = np.nonzero(kmh < cfg.live_speed_kmh)[0]
        for i in stopped.tolist():
            vid = int(batch.ids[i])
            mem = self._vehicles[vid]
            if len(moving) and np.min(np.linalg.norm(batch.pos[moving] - batch.pos[i], axis=1)) <= cfg.live_radius_m:
                mem.last_live = t
            if t - mem.last_live > cfg.live_window_s:
                continue  # the whole road stands: a jam, not a breakdown
            if self._queued(batch, i, slowish, mem):
                continue
            key = ("stopped_vehicle", vid)
            dur = self._timers.update(key, t)
            if dur + 1e-9 < cfg.stopped_min_s:
                continue
            m = {"speed_kmh": float(kmh[i]), "stopped_s": dur}
            sev = 0.4 + 0.6 * _clip01(dur / 60.0)
            loc = (float(batch.pos[i, 0]), float(batch.pos[i, 1]))
            self._emit(out, key, "stopped_vehicle", (vid,), frame, t, sev, loc, m)

    def _queued(self, batch: VehicleBatch, i: int, slowish: np.ndarray, mem: _Vehicle) -> bool:
        """Whether another slow vehicle stands just ahead of ``i`` in its lane (then ``i`` waits in a queue).

        Not one it crashed with: the car that ran into another stands behind it because of the crash.
        """
        others = slowish[slowish != i]
        if mem.crashed_with and len(others):
            others = others[~np.isin(batch.ids[others], list(mem.crashed_with))]
        if len(others) == 0:
            return False
        d = np.array(mem.heading if mem.heading is not None else (1.0, 0.0))
        rel = batch.pos[others] - batch.pos[i]
        lon = rel @ d
        lat = np.abs(rel @ np.array([-d[1], d[0]]))
        return bool(np.any((lon > 0) & (lon <= self.cfg.queue_gap_m) & (lat <= 1.5)))

    def _speeding(self, out, frame, t, batch: VehicleBatch, valid: np.ndarray) -> None:
        cfg = self.cfg
        limit = cfg.speed_limit_kmh
        if limit is None:
            return
        kmh = batch.speed * KMH
        for i in np.nonzero(valid & (kmh > limit + cfg.speeding_tolerance_kmh))[0].tolist():
            vid = int(batch.ids[i])
            key = ("speeding", vid)
            if self._timers.update(key, t) + 1e-9 < cfg.speeding_sustain_s:
                continue
            m = {"speed_kmh": float(kmh[i]), "limit_kmh": float(limit), "excess_kmh": float(kmh[i] - limit)}
            sev = (kmh[i] - limit) / (0.5 * limit)
            self._emit(out, key, "speeding", (vid,), frame, t, sev, (float(batch.pos[i, 0]), float(batch.pos[i, 1])), m)

    def _expire(self, t: float, n_now: int) -> None:
        """Forget what is over; ``n_now`` vehicles are in this frame (all remembered by `_remember`)."""
        cfg = self.cfg
        self._timers.prune(t)
        if len(self._incidents) > 64:
            self._incidents = {k: v for k, v in self._incidents.items() if t - v.last_t <= cfg.incident_close_s}
        if len(self._records) > self.MAX_RECORDS:
            excess = len(self._records) - self.MAX_RECORDS
            for k in sorted(self._records, key=lambda k: self._records[k].t_end)[:excess]:
                del self._records[k]
        if len(self._vehicles) == n_now:
            return  # every vehicle remembered is in this frame (seen now): none to forget
        old = [k for k, v in self._vehicles.items() if t - v.last_seen > cfg.incident_close_s]
        for k in old:
            del self._vehicles[k]
