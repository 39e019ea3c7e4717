"""One camera, one frame: detect -> filter -> track -> 3D box -> road plane -> kinematics ->
danger -> events (DESIGN.md "Pipeline").  No I/O here: frames in, states and alerts out."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.box3d import Box3D, boxes3d_from_contours
from service.calibration import Calibration
from service.danger import FrameMeasures
from service.danger_config import DangerConfig
from service.detect.base import Detector
from service.detect.filters import FilterConfig, filter_detections
from service.events import EventEngine
from service.geometry import image_to_road, road_to_image
from service.kinematics import KinematicsConfig, RoadKinematics, road_noise_std
from service.safety import VehicleBatch, batch_from_state
from service.schemas import Alert, FrameState, VehicleState
from service.tracking import Tracker, TrackerConfig
from service.types import Track

KMH = 3.6
REPORTED_HORIZONS = (0.12, 0.24)  # the paper's, written into every vehicle state
DANGER_HORIZONS = (0.12, 0.24, 0.5, 1.0, 1.5, 2.0)
STAGES = ("detect", "track", "box3d", "kinematics", "danger")


@dataclass
class PipelineConfig:
    """Per-camera knobs of the whole chain; each stage keeps its own config type."""

    roi: Sequence[Sequence[float]] | None = None  # road region polygon, image pixels
    danger: DangerConfig = field(default_factory=DangerConfig)
    tracker: TrackerConfig = field(default_factory=lambda: TrackerConfig(report_coasting=5))
    kinematics: KinematicsConfig = field(default_factory=KinematicsConfig)
    filters: FilterConfig | None = None
    horizons: tuple[float, ...] = DANGER_HORIZONS
    max_box_residual_px: float = 12.0  # a contour a box explains worse than this is not measured
    # Footprint noise in image pixels (box fit on a motion contour); turned into metres per
    # vehicle with the local metres-per-pixel, so far-away vehicles count for less.
    measurement_px: float = 1.5
    max_measurement_std_m: float = 2.5  # beyond this a footprint says too little to be used
    min_report_obs: int = 3  # a vehicle is reported once its velocity rests on this many fixes
    # A vehicle does not change size: once a track has `dims_history` boxes, a box whose length
    # or width strays from the track's median by more than this fraction (two blobs merged,
    # a body cut by the shadow filter) is not measured.
    dims_history: int = 5
    dims_tolerance: float = 0.35
    dims_floor_m: float = 0.8
    # ... but never for long: blobs that stay merged (two cars stopped together after a crash)
    # are measured again rather than left coasting on an old velocity.
    dims_max_rejects: int = 4


@dataclass
class VehicleRecord:
    """What the pipeline remembers of one track between frames."""

    footprint_rel: np.ndarray  # (4,2) last measured footprint relative to its centre, metres
    box3d: Box3D | None = None
    contact_px: np.ndarray | None = None  # image point of the footprint centre (BrnoCompSpeed posX/posY)
    measured: bool = False  # measured this frame
    dims: list[tuple[float, float]] = field(default_factory=list)  # recent (length, width), metres
    size_rejects: int = 0  # boxes in a row refused for their size


@dataclass
class FrameResult:
    state: FrameState
    alerts: list[Alert]
    batch: VehicleBatch
    tracks: list[Track]
    records: dict[int, VehicleRecord]
    measures: FrameMeasures | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)


class CameraPipeline:
    """The per-camera chain.  Call `process` once per frame with increasing timestamps."""

    def __init__(self, calibration: Calibration, detector: Detector, config: PipelineConfig | None = None) -> None:
        self.cal = calibration
        self.config = config or PipelineConfig()
        self.detector = detector
        self.tracker = Tracker(self.config.tracker)
        self.kinematics = RoadKinematics(self.config.kinematics)
        self.events = EventEngine(self.config.danger)
        self.records: dict[int, VehicleRecord] = {}
        self.horizons = np.asarray(self.config.horizons, dtype=np.float64)
        self._reported = [int(np.argmin(np.abs(self.horizons - h))) for h in REPORTED_HORIZONS]
        self._frame_size: tuple[int, int] | None = None

    def process(self, frame: np.ndarray, t: float, frame_idx: int) -> FrameResult:
        timing: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timing[stage] = (now - clock) * 1e3
            clock = now

        h, w = frame.shape[:2]
        self._frame_size = (w, h)
        dets = self.detector.detect(frame, t)
        dets, fully_visible = filter_detections(dets, (w, h), self.config.roi, self.config.filters)
        lap("detect")
        tracks = self.tracker.update(dets, t)
        lap("track")
        measured = self._measure(tracks, dets, fully_visible)
        lap("box3d")
        batch = self._kinematics(tracks, measured, t)
        lap("kinematics")
        measures = self.events.analyzer.update(frame_idx, t, batch)
        alerts = self.events.step(frame_idx, t, batch, measures)
        lap("danger")
        state = self._frame_state(frame_idx, t, batch, tracks)
        state.danger_max = float(measures.danger.max_danger) if len(batch) >= 2 else 0.0
        return FrameResult(state, alerts, batch, tracks, self.records, measures, timing)

    # ------------------------------------------------------------------ stages
    def _measure(
        self, tracks: list[Track], dets: list, fully_visible: np.ndarray
    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """3D boxes of the tracks matched this frame to a fully visible detection -> road centres."""
        todo = [
            tr
            for tr in tracks
            if tr.time_since_update == 0
            and tr.contour is not None
            and tr.extra.get("det_index") is not None
            and fully_visible[tr.extra["det_index"]]
        ]
        for rec in self.records.values():
            rec.measured = False
        if not todo:
            return {}
        boxes, _ = boxes3d_from_contours([tr.contour for tr in todo], self.cal)
        ok = [
            (tr, b)
            for tr, b in zip(todo, boxes, strict=True)
            if b is not None and b.residual_px <= self.config.max_box_residual_px
        ]
        if not ok:
            return {}
        bottoms = np.concatenate([b.corners[:4] for _, b in ok])
        fps = image_to_road(self.cal, bottoms).reshape(-1, 4, 2)
        good = np.all(np.isfinite(fps), axis=(1, 2))
        contact = road_to_image(self.cal, np.where(good[:, None], fps.mean(axis=1), 0.0))
        std = road_noise_std(self.cal, contact, self.config.measurement_px)
        good &= np.all(np.isfinite(std), axis=1) & (std[:, 0] <= self.config.max_measurement_std_m)
        out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for (tr, b), fp, g, sd in zip(ok, fps, good, std, strict=True):
            if not g:
                continue
            centre = fp.mean(axis=0)
            rec = self.records.get(tr.id)
            if rec is None:
                rec = self.records[tr.id] = VehicleRecord(footprint_rel=fp - centre)
            if not self._plausible_size(rec, fp):
                continue
            rec.footprint_rel = fp - centre
            rec.box3d = b
            rec.measured = True
            out[tr.id] = (centre, sd)
        return out

    def _plausible_size(self, rec: VehicleRecord, fp: np.ndarray) -> bool:
        """Whether footprint `fp` has the size this track has shown so far (and remember it)."""
        cfg = self.config
        size = np.ptp(fp, axis=0)  # road-aligned box: extent along and across the road
        ok = True
        if len(rec.dims) >= cfg.dims_history:
            med = np.median(np.asarray(rec.dims), axis=0)
            ok = bool(np.all(np.abs(size - med) <= np.maximum(cfg.dims_tolerance * med, cfg.dims_floor_m)))
        if not ok and rec.size_rejects < cfg.dims_max_rejects:
            rec.size_rejects += 1
            return False
        if not ok:
            rec.dims = []  # the vehicle's outline has changed for good: learn it again
        rec.size_rejects = 0
        rec.dims = [*rec.dims[-(4 * cfg.dims_history - 1) :], (float(size[0]), float(size[1]))]
        return True

    def _kinematics(
        self, tracks: list[Track], measured: dict[int, tuple[np.ndarray, np.ndarray]], t: float
    ) -> VehicleBatch:
        gone = [i for i in self.tracker.removed_ids if i in self.records]
        if gone:
            self.kinematics.forget(gone)
            for i in gone:
                del self.records[i]
        if measured:
            ids = np.fromiter(measured, dtype=np.int64, count=len(measured))
            xy = np.stack([measured[i][0] for i in ids.tolist()])
            sd = np.stack([measured[i][1] for i in ids.tolist()])
            self.kinematics.update(ids, t, xy, meas_std=sd)
        known = set(self.kinematics.ids.tolist())
        report = np.array([tr.id for tr in tracks if tr.id in known and tr.id in self.records], dtype=np.int64)
        cls_of = {tr.id: tr.cls for tr in tracks}
        rel = np.stack([self.records[i].footprint_rel for i in report.tolist()]) if report.size else np.zeros((0, 4, 2))
        classes = [cls_of[i] for i in report.tolist()]
        return batch_from_state(
            self.kinematics, report, rel, classes, self.horizons, min_obs=self.config.min_report_obs
        )

    def _frame_state(self, frame_idx: int, t: float, batch: VehicleBatch, tracks: list[Track]) -> FrameState:
        boxes = {tr.id: tr.box for tr in tracks}
        if len(batch):
            contact = road_to_image(self.cal, batch.pos)
            for i, p in zip(batch.ids.tolist(), contact, strict=True):
                self.records[i].contact_px = p
        vehicles = [
            VehicleState(
                id=int(i),
                cls=str(batch.cls[k]),
                x_m=float(batch.pos[k, 0]),
                y_m=float(batch.pos[k, 1]),
                speed_kmh=float(batch.speed[k] * KMH),
                footprint_m=[(float(a), float(b)) for a, b in batch.footprint[k]],
                image_box=tuple(float(v) for v in boxes[int(i)]),
                pred={
                    f"{REPORTED_HORIZONS[j]:g}": (
                        float(batch.pred_mean[k, hi, 0]),
                        float(batch.pred_mean[k, hi, 1]),
                    )
                    for j, hi in enumerate(self._reported)
                },
                heading_deg=float(np.degrees(np.arctan2(batch.vel[k, 1], batch.vel[k, 0]))),
                accel_mps2=float(np.linalg.norm(batch.acc[k])),
            )
            for k, i in enumerate(batch.ids.tolist())
        ]
        return FrameState(frame=frame_idx, t=t, vehicles=vehicles)
