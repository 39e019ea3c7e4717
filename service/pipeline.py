"""One camera, one frame: detect -> filter -> track -> 3D box -> road plane -> kinematics ->
danger -> events (DESIGN.md "Pipeline").  No I/O here: frames in, states and alerts out."""

from __future__ import annotations

import math
import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from service.appearance_motion import (
    AppearanceConfig,
    alignment_image,
    box_surface_points,
    road_shifts,
    silhouette_samples,
    unexplained_fraction,
)
from service.box3d import Box3D, boxes3d_from_contours, road_corners_m
from service.calibration import Calibration
from service.danger import FrameMeasures
from service.danger_config import DangerConfig
from service.detect.base import Detector
from service.detect.filters import FilterConfig, border_sides, boxes_of, filter_detections
from service.events import EventEngine
from service.geometry import image_to_road, road_to_camera, road_to_image
from service.kinematics import KinematicsConfig, RoadKinematics, road_noise_std
from service.merge_split import (
    MergeConfig,
    box_extents,
    extent_jacobian,
    predicted_side_std,
    shift_fit,
    side_gaps,
    side_tolerance,
    split_merged,
)
from service.safety import VehicleBatch, batch_from_state
from service.schemas import Alert, FrameState, VehicleState
from service.tracking import Tracker, TrackerConfig
from service.types import Detection, Track

KMH = 3.6
REPORTED_HORIZONS = (0.12, 0.24)  # the paper's, written into every vehicle state
# A vehicle's speed is settled once its track has had six fixes on one course (since its position last
# jumped: the batch's ``n_obs``, what the danger engine's ``predict_min_obs`` counts too).  A younger course's
# velocity is mostly the filter's first guesses: two fixes 0.04 s apart, each off by tenths of a metre, give
# metres a second (a far track's first speeds read 100-650 km/h), and the paper leaves a track's first five
# out of its figures.  States say so (``speed_settled``), so that a dashboard does not show such a guess.
SETTLED_FIXES = 6
# The danger map looks at snapshots: between two of them a fast-closing pair can touch and, in its
# constant-velocity prediction, pass through the other (4.5 m bodies closing at 20 m/s overlap for
# under half a second).  0.75 s closes the widest gap where a warning still has time to act.
DANGER_HORIZONS = (0.12, 0.24, 0.5, 0.75, 1.0, 1.5, 2.0)
STAGES = ("detect", "track", "box3d", "kinematics", "motion", "danger")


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
    # Each vehicle measured whole in two frames in a row also gives how far it moved between them, from
    # its appearance (`service.appearance_motion`): a velocity measurement for the kinematics tens of
    # times more precise than the difference of two fixes.  None: fixes only.
    appearance: AppearanceConfig | None = field(default_factory=AppearanceConfig)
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
    # A box of another size that still holds the vehicle's predicted footprint (within `dims_floor_m`)
    # is mostly the vehicle merged with another: where the vehicle is inside it, the blob does not say,
    # so the track coasts on its course for up to this long.  A wreck, stopped, leaves its course at
    # once, and is measured again after `dims_max_rejects` as before.
    merged_hold_s: float = 2.0
    # No road vehicle is longer (the EU's longest combinations, 25.25 m): a footprint beyond is a blob of
    # several, tracked on until it splits but not reported as one vehicle (nor raising events).
    max_vehicle_length_m: float = 25.25
    # Touching vehicles in one blob told apart by their tracks' predictions (merge_split.py).
    merge: MergeConfig = field(default_factory=MergeConfig)
    # A known vehicle cut by the frame's edge (leaving the picture, or stopped at its edge) is still
    # measured: its last whole 3D box is moved on the road until the sides of its image box that the
    # frame did not cut match (`shift_fit`, as for a merged blob's members), within `merge.gate_chi2`
    # of its course.  False: such vehicles coast unmeasured.
    measure_cut: bool = True
    # A fix this far from the track's kinematic prediction, in metres and in standard deviations
    # (both), is another vehicle: the image box went on with it (a track that left the picture
    # taken over by one entering there, a blob handed across).  The track gets a new id, so that
    # neither vehicle's speed or course is the other's.  Only after `switch_fixes` such fixes in a
    # row: one bad fix (an occluded box, a box flickering between two blobs) is no new vehicle.
    # Until then the far fixes are held back, then start the new vehicle's course, or are dropped
    # as outliers once a fix agrees with the old course again, or once `switch_hold_s` old (the
    # track went unmeasured meanwhile).  switch_min_jump_m 0 disables.
    switch_min_jump_m: float = 9.0
    switch_sigmas: float = 5.0
    switch_fixes: int = 2
    switch_hold_s: float = 0.5
    # After a coast this long the prediction's spread covers lanes and metres (a young or far track's
    # velocity, run on for a second), so the sigmas say nothing: a fix beyond `switch_min_jump_m` is then
    # another vehicle, whatever its Mahalanobis distance (the relink's test, `relink_gap_s`). 0 disables.
    switch_stale_s: float = 1.0
    # A road vehicle does not turn round at speed.  A track whose fixes of the last `reverse_window_s` (at
    # least `reverse_min_fixes`) run along the road against its course, both faster than
    # `reverse_min_speed_mps` and the fixes' steps `reverse_sigmas` of their own noise from standing, has
    # taken over a vehicle going the other way (one entering the picture where another left it), with a
    # jump too small for the switch test, or its course was never the vehicle's (a young track's first
    # velocity, run on because every fix since was gated).  It gets a new id, its course starting from the
    # fixes since it turned, as after a switch.  reverse_window_s 0 disables.
    reverse_window_s: float = 0.4
    reverse_min_fixes: int = 5
    reverse_min_speed_mps: float = 5.0
    reverse_sigmas: float = 4.0
    # Far away a fix's steps are too noisy for that test (at 170 m fixes lie metres apart), yet the
    # course shows it: a track whose kinematic velocity ran with one course along the road at
    # `reverse_min_speed_mps` or faster for `reverse_course_s` (at its fixes) and then runs against
    # it as fast has taken over a vehicle going the other way (a track that lost its vehicle far down
    # the road, where both directions' blobs lie a few pixels apart, and took an oncoming one).  It gets a
    # new id as above, its course starting from its fixes of the last `reverse_window_s`.  0 disables.
    reverse_course_s: float = 1.0
    # A track starting where a lost vehicle was due (the tracker lost it: its image box drifted while
    # it was missed for a few frames, or hidden in another's blob) is that vehicle: its first fix
    # within `relink_chi2` (squared Mahalanobis, 2 dof: 99 %) of the lost vehicle's predicted
    # position, nearer than `switch_min_jump_m` (what the switch test calls the same vehicle), and of
    # its size, it takes the lost vehicle's id and course.  Only vehicles last measured at most
    # `relink_gap_s` ago, with a course (`min_report_obs` fixes), and without a fix this frame: their image
    # track coasting, gone on with another vehicle (a switch), or matched to a box that gave no fix (then
    # the new fix must lie within their footprint); 0 disables.
    relink_gap_s: float = 1.0
    relink_chi2: float = 9.21
    # A vehicle tracked in the picture but not measured (cut by the frame's edge, in an unsplit blob,
    # missed for a few frames) coasts on the road.  It is reported only while its road estimate
    # projects into its image box grown by this many box sizes on each side: once the two disagree
    # (a stopped car coasting on at its last speed, a track that took another vehicle's blob), the
    # camera contradicts the estimate and the vehicle is left out until it is measured again.
    # None: always reported.
    coast_box_margin: float | None = 1.0

    def __post_init__(self) -> None:
        w = self.reverse_window_s
        if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
            raise ValueError(f"PipelineConfig.reverse_window_s must be a number of seconds >= 0, got {w!r}")
        n = self.reverse_min_fixes
        if not isinstance(n, int) or isinstance(n, bool) or n < 3:
            raise ValueError(f"PipelineConfig.reverse_min_fixes must be an integer >= 3 (two steps), got {n!r}")
        c = self.reverse_course_s
        if not (isinstance(c, int | float) and math.isfinite(c) and c >= 0):
            raise ValueError(f"PipelineConfig.reverse_course_s must be a number of seconds >= 0, got {c!r}")
        for name in ("reverse_min_speed_mps", "reverse_sigmas"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"PipelineConfig.{name} must be a number > 0, got {v!r}")


def _matched(tracks: list[Track], parts: Collection[int]) -> list[Track]:
    """The tracks matched this frame to a detection that is not a merged blob's part (indices ``parts``)."""
    return [
        tr
        for tr in tracks
        if tr.time_since_update == 0 and tr.extra.get("det_index") is not None and tr.extra["det_index"] not in parts
    ]


def _retag(tracks: list[Track], old: int, new: int) -> None:
    """This frame's reported tracks with the id the tracker now gives track ``old``."""
    for tr in tracks:
        if tr.id == old:
            tr.id = new


def _row_medians(a: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median of each row of ``a`` (R,K) over its ``n`` (R,) finite values, the others NaN (np.nanmedian's
    numbers, without its per-row cost)."""
    srt = np.sort(a, axis=1)  # NaN last
    lo = np.take_along_axis(srt, ((n - 1) // 2)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(srt, (n // 2)[:, None], axis=1)[:, 0]
    return (lo + hi) / 2


def _along_std(noise: np.ndarray) -> float:
    """The along-road std of a fix's noise, given as per-axis stds (2,) or a full covariance (2,2)."""
    return float(noise[0]) if noise.shape == (2,) else float(np.sqrt(noise[0, 0]))


def _noise_cov(noise: list[np.ndarray]) -> np.ndarray:
    """(N,2,2) covariances of fixes given as per-axis stds (2,) or full covariances (2,2)."""
    return np.stack([np.diag(n**2) if n.shape == (2,) else n for n in noise])


@dataclass
class VehicleRecord:
    """What the pipeline remembers of one track between frames."""

    footprint_rel: np.ndarray  # (4,2) last measured footprint relative to its centre, metres
    box3d: Box3D | None = None
    contact_px: np.ndarray | None = None  # image point of the footprint centre (BrnoCompSpeed posX/posY)
    measured: bool = False  # measured this frame
    cut: bool = False  # ... from an image box the frame's edge cut (`measure_cut`): not its whole outline
    dims: list[tuple[float, float]] = field(default_factory=list)  # recent (length, width), metres
    size_rejects: int = 0  # boxes in a row refused for their size
    rejects_since: float = 0.0  # time of the first of them
    # Fixes in a row far beyond the kinematic prediction (`switch_*`), held back from the kinematics
    # until they make a new vehicle or turn out to be outliers: (t, centre, noise).
    far_fixes: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    # The fixes handed to the kinematics in the last `reverse_window_s`: (t, centre, noise).
    recent: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    # The vehicle's course along the road (+1 / -1; 0: none yet), once its velocity held it
    # (`reverse_course_s`), and the run of its velocity towards one direction: its sign and since when.
    course: int = 0
    run: int = 0
    run_since: float = 0.0
    whole: bool = False  # measured this frame from its whole outline (its 3D box fitted to it)
    outline: np.ndarray | None = None  # that outline (K,2), image pixels
    # Pixels of its silhouette (or of its share of a blob) in the last frame it was measured (N,2), their
    # points on its box (N,3) m, that fix's road centre, its time and whether it was measured whole: what
    # the next frame's appearance shift starts from.
    appearance: tuple[np.ndarray, np.ndarray, np.ndarray, float, bool] | None = None


@dataclass
class _Part:
    """One vehicle's share of a merged blob: the track it was cut for and where it was fitted."""

    track_id: int
    corners: np.ndarray  # (8,3) its 3D box on the road, metres
    cov: np.ndarray  # (2,2) covariance of the box's road position, m²
    visible: bool  # the blob is fully visible: its sides are the vehicles'
    blob: np.ndarray | None = None  # the merged blob's outline (K,2), image pixels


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
        self._untracked: set[int] = set()  # vehicles whose image track went on with another (`_relink`)
        self.horizons = np.asarray(self.config.horizons, dtype=np.float64)
        self._reported = [int(np.argmin(np.abs(self.horizons - h))) for h in REPORTED_HORIZONS]
        self._frame_size: tuple[int, int] | None = None
        # The known vehicles' centres predicted to this frame's time, by id: (index, mean, cov).
        self._now: tuple[dict[int, int], np.ndarray, np.ndarray] | None = None
        # The appearance shift's images: this frame (made when first needed) and the last frame's, with its time.
        self._frame: np.ndarray | None = None
        self._image: np.ndarray | None = None
        self._image_prev: tuple[float, np.ndarray] | None = None
        self._motion_ms = 0.0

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
        self._now = None  # (the kinematics move on each frame)
        self._frame, self._image, self._motion_ms = frame, None, 0.0
        dets = self.detector.detect(frame, t)
        dets, fully_visible = filter_detections(dets, (w, h), self.config.roi, self.config.filters)
        dets, fully_visible, parts = self._split_merged(dets, fully_visible, t)
        lap("detect")
        tracks = self.tracker.update(dets, t)
        lap("track")
        measured = self._measure(tracks, dets, fully_visible, set(parts), t)
        measured.update(self._measure_parts(tracks, parts))
        measured.update(self._measure_cut(tracks, dets, fully_visible, parts, t))
        lap("box3d")
        batch = self._kinematics(tracks, measured, t)
        lap("kinematics")
        timing["kinematics"] -= self._motion_ms
        timing["motion"] = self._motion_ms
        if self.config.appearance is not None:
            self._image_prev = (t, self._image) if self._image is not None else None
        self._frame = self._image = None
        measures = self.events.analyzer.update(frame_idx, t, batch)
        alerts = self.events.step(frame_idx, t, batch, measures)
        lap("danger")
        state = self._frame_state(frame_idx, t, batch, tracks)
        state.danger_max = float(measures.danger.max_danger) if len(batch) >= 2 else 0.0
        return FrameResult(state, alerts, batch, tracks, self.records, measures, timing)

    # ------------------------------------------------------------------ stages
    def _split_merged(
        self, dets: list[Detection], fully_visible: np.ndarray, t: float
    ) -> tuple[list[Detection], np.ndarray, dict[int, _Part | None]]:
        """Blobs holding several known vehicles replaced by one box per vehicle (`merge_split.py`).

        Each known vehicle's last 3D box, moved to its predicted road position, gives its
        predicted image box.  A blob that holds several is cut: every member's box is moved on
        the road until the blob sides it owns match, its other sides held inside the blob
        (`shift_fit`), and the parts are the images of those boxes, so their sizes stay the
        vehicles' own; a blob the frame's edge cuts is left whole.  Returns the detections
        and, per part (by index), the fix `_measure_parts` hands on if the tracker agrees (None
        for a merged blob left whole: measured by no one).
        """
        cfg = self.config
        if not cfg.merge.enabled or not dets or self.kinematics.clock is None:
            return dets, fully_visible, {}
        ids = [
            i
            for i, rec in self.records.items()
            if i in self.kinematics and rec.box3d is not None and len(rec.dims) >= cfg.dims_history
        ]
        if len(ids) < 2:
            return dets, fully_visible, {}
        centres, pcov = self._predicted_now(np.asarray(ids, dtype=np.int64), t)
        rel = self._known_shapes(ids)
        det_boxes = boxes_of(dets)
        cut = border_sides(det_boxes, self._frame_size, (cfg.filters or FilterConfig()).border_margin)

        predicted = box_extents(self.cal, rel, centres)

        def side_std(m: np.ndarray) -> np.ndarray:
            _, jac = extent_jacobian(lambda c: box_extents(self.cal, rel[m], c), centres[m], base=predicted[m])
            return predicted_side_std(jac, pcov[m], 2.0 * cfg.measurement_px)

        splits = split_merged(det_boxes, predicted, cfg.merge, side_std, cut)
        if not splits:
            return dets, fully_visible, {}
        fits = {}
        for s in splits:
            if not s.owned.any():
                continue  # cut by the frame: left whole
            m = s.members
            blob = np.broadcast_to(np.asarray(dets[s.det].box, dtype=float), (len(m), 4))
            xy, cov = shift_fit(self.cal, rel[m], centres[m], blob, s.owned, 2.0 * cfg.measurement_px, bounded=~s.owned)
            boxes = box_extents(self.cal, rel[m], xy)
            ok = self._fit_agrees(xy, cov, centres[m], pcov[m], boxes)
            if ok.sum() >= 2:
                fits[s.det] = [
                    (ids[j], boxes[k], rel[j] + np.append(xy[k], 0.0), cov[k])
                    for k, j in enumerate(m.tolist())
                    if ok[k]
                ]
        # A blob known to hold several vehicles but not told apart stays whole for the tracker, and
        # unmeasured: its outline is no one vehicle's (measured, it would drag one track onto the union).
        whole = {s.det for s in splits} - set(fits)
        kept = [i for i in range(len(dets)) if i not in fits]
        out = [dets[i] for i in kept]
        vis = [bool(fully_visible[i]) for i in kept]
        parts: dict[int, _Part | None] = {k: None for k, i in enumerate(kept) if i in whole}
        for di, members in fits.items():
            parent = dets[di]
            for tid, box, corners, cov in members:
                parts[len(out)] = _Part(tid, corners, cov, bool(fully_visible[di]), parent.contour)
                out.append(Detection(box=box, score=parent.score, cls=parent.cls))
                vis.append(bool(fully_visible[di]))
        return out, np.asarray(vis, dtype=bool), parts

    def _measure_parts(
        self, tracks: list[Track], parts: dict[int, _Part | None]
    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """The fixes of merged-blob parts whose track took the part cut for it."""
        out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for tr in tracks:
            part = parts.get(tr.extra.get("det_index")) if tr.time_since_update == 0 else None
            if part is None or part.track_id != tr.id or not part.visible or tr.id not in self.records:
                continue
            rec = self.records[tr.id]
            out[tr.id] = (self._place_box(rec, part.corners), part.cov)
            rec.outline = part.blob
        return out

    def _known_shapes(self, ids: list[int]) -> np.ndarray:
        """Corners (K,8,3) m of each known vehicle's last 3D box about its footprint centre."""
        bounds = np.stack([self.records[i].box3d.bounds for i in ids])
        rel = road_corners_m(self.cal, bounds)
        rel[..., :2] -= ((bounds[:, [0, 2]] + bounds[:, [1, 3]]) / 2 * self.cal.metres_per_unit)[:, None, :]
        return rel

    def _measure_cut(
        self, tracks: list[Track], dets: list, fully_visible: np.ndarray, parts: dict[int, _Part | None], t: float
    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Fixes of known vehicles whose detection the frame's edge cuts (`measure_cut`).

        The sides of the image box that keep off the border are the vehicle's own; its last whole 3D
        box, moved on the road from its predicted centre until its projected sides meet those, is the
        fix, with the covariance of what those sides measure.  Refused when the moved box would not
        reach the border on a cut side (the blob is then not the vehicle cut, but something else), when
        it lies beyond the gate of the vehicle's course, or when the sides say too little.
        """
        cfg = self.config
        if not cfg.measure_cut or self._frame_size is None or not self._clock_behind(t):
            return {}
        todo = [
            tr
            for tr in _matched(tracks, parts)
            if not fully_visible[tr.extra["det_index"]]
            and tr.id in self.kinematics
            and (rec := self.records.get(tr.id)) is not None
            and rec.box3d is not None
            and len(rec.dims) >= cfg.dims_history
        ]
        if not todo:
            return {}
        ids = [tr.id for tr in todo]
        obs = np.stack([np.asarray(dets[tr.extra["det_index"]].box, dtype=float) for tr in todo])
        margin = (cfg.filters or FilterConfig()).border_margin
        cut = border_sides(obs, self._frame_size, margin)
        rel = self._known_shapes(ids)
        centres, pcov = self._predicted_now(np.asarray(ids, dtype=np.int64), t)
        xy, cov = shift_fit(self.cal, rel, centres, obs, ~cut, 2.0 * cfg.measurement_px, frame_size=self._frame_size)
        fit = box_extents(self.cal, rel, xy)
        w, h = self._frame_size
        tol = side_tolerance(fit, cfg.merge.side_tol, cfg.merge.side_tol_px)
        # On a cut side the whole box must reach the border (to the tolerance of a side fit): how far
        # each fitted side stays inside the frame, in pixels.
        inside = side_gaps(np.array([margin, margin, w - 1 - margin, h - 1 - margin]), fit)
        ok = self._fit_agrees(xy, cov, centres, pcov, fit) & np.all(~cut | (inside <= tol), axis=1)
        out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for k in np.nonzero(ok)[0].tolist():
            rec = self.records[ids[k]]
            self._place_box(rec, rel[k] + np.append(xy[k], 0.0))
            rec.cut = True
            rec.outline = todo[k].contour
            out[ids[k]] = (xy[k], cov[k])
        return out

    def _fit_agrees(
        self, xy: np.ndarray, cov: np.ndarray, centres: np.ndarray, pcov: np.ndarray, extents: np.ndarray
    ) -> np.ndarray:
        """(K,) bool: which `shift_fit` fixes (K,2) with covariances (K,2,2) are fixes of their vehicles.

        A fit the prediction (``centres``, ``pcov``) cannot explain (a third, unknown vehicle in a
        blob; a box that was wrong) is none, nor one whose sides say too little (far away, a pixel is
        metres of road), nor one whose box ``extents`` (K,4) do not project: that vehicle coasts
        rather than jumps.
        """
        cfg = self.config
        d = xy - centres
        with np.errstate(invalid="ignore"):
            d2 = np.einsum("ka,kab,kb->k", d, np.linalg.inv(pcov + cov), d)
            best = np.sqrt(np.linalg.eigvalsh(cov)[:, 0])
        return np.all(np.isfinite(extents), axis=1) & (d2 <= cfg.merge.gate_chi2) & (best <= cfg.max_measurement_std_m)

    def _place_box(self, rec: VehicleRecord, corners: np.ndarray) -> np.ndarray:
        """The vehicle measured this frame by its known box moved to ``corners`` (8,3) m: that box is
        drawn, and is its shape for the next frame.  Returns the road centre (2,)."""
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        bounds = np.array([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]) / self.cal.metres_per_unit
        rec.box3d = Box3D(road_to_image(self.cal, corners), bounds, rec.box3d.residual_px)
        rec.measured = True
        rec.size_rejects = 0
        return (lo[:2] + hi[:2]) / 2

    def _measure(
        self, tracks: list[Track], dets: list, fully_visible: np.ndarray, parts: set[int], t: float
    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """3D boxes of the tracks matched this frame to a fully visible detection -> road centres.

        Parts of merged blobs (detection indices ``parts``) are measured by `_measure_parts`.
        """
        todo = [tr for tr in _matched(tracks, parts) if tr.contour is not None and fully_visible[tr.extra["det_index"]]]
        for rec in self.records.values():
            rec.measured = rec.cut = rec.whole = False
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
            if not self._plausible_size(tr.id, rec, fp, t):
                continue
            rec.footprint_rel = fp - centre
            rec.box3d = b
            rec.measured = rec.whole = True
            rec.outline = tr.contour
            out[tr.id] = (centre, sd)
        return out

    def _plausible_size(self, tid: int, rec: VehicleRecord, fp: np.ndarray, t: float) -> bool:
        """Whether footprint `fp` has the size track ``tid`` has shown so far (and remember it)."""
        cfg = self.config
        size = np.ptp(fp, axis=0)  # road-aligned box: extent along and across the road
        ok = len(rec.dims) < cfg.dims_history or self._same_size(rec, size)
        if not ok and rec.size_rejects == 0:
            rec.rejects_since = t
        if not ok and (
            rec.size_rejects < cfg.dims_max_rejects
            or (t - rec.rejects_since <= cfg.merged_hold_s and self._holds_course(tid, rec, fp, t))
        ):
            rec.size_rejects += 1
            return False
        if not ok:
            rec.dims = []  # the vehicle's outline has changed for good: learn it again
        rec.size_rejects = 0
        rec.dims = [*rec.dims[-(4 * cfg.dims_history - 1) :], (float(size[0]), float(size[1]))]
        return True

    def _clock_behind(self, t: float) -> bool:
        """Whether the kinematics have a clock and frame time ``t`` is past it: the tests that compare this
        frame's fixes with the vehicles' courses need predictions to ``t`` (`_predicted_now`)."""
        clock = self.kinematics.clock
        return clock is not None and t > clock

    def _holds_course(self, tid: int, rec: VehicleRecord, fp: np.ndarray, t: float) -> bool:
        """Whether footprint `fp` contains track ``tid``'s footprint where the track's course puts it now
        (to `dims_floor_m`): a box of another size that still holds the vehicle (`merged_hold_s`)."""
        if not self._clock_behind(t) or tid not in self.kinematics:
            return False
        mean, _ = self._predicted_now(np.array([tid], dtype=np.int64), t)
        pred = mean[0] + rec.footprint_rel
        m = self.config.dims_floor_m
        return bool(np.all(pred.min(axis=0) >= fp.min(axis=0) - m) and np.all(pred.max(axis=0) <= fp.max(axis=0) + m))

    def _kinematics(
        self, tracks: list[Track], measured: dict[int, tuple[np.ndarray, np.ndarray]], t: float
    ) -> VehicleBatch:
        gone = [i for i in self.tracker.removed_ids if i in self.records]
        if gone:
            self.kinematics.forget(gone)
            for i in gone:
                del self.records[i]
        for i in [i for i in self._untracked if i not in self.kinematics]:  # (their course expired unclaimed)
            self._untracked.discard(i)
            self.records.pop(i, None)
        switched = self._switched(measured, t)
        for i, held in self._reversed(measured, t).items():
            switched.setdefault(i, held)  # (a switch's held fixes are the new vehicle's already)
        for old, held in switched.items():
            new = self.tracker.split(old)
            measured[new] = measured.pop(old)
            rec = self.records[old]
            # The image track went on with another vehicle, which starts afresh: its size, course and
            # appearance are to learn.  The vehicle it left is still on the road, where its course puts it;
            # its course and size stay (no image track holds them) for a track that starts there (`_relink`).
            self.records[new] = replace(
                rec, dims=[], size_rejects=0, far_fixes=[], recent=list(held), course=0, run=0, appearance=None
            )
            rec.box3d, rec.outline, rec.far_fixes = None, None, []
            rec.measured = rec.whole = rec.cut = False
            self._untracked.add(old)
            for t_h, xy_h, noise_h in held:  # the new vehicle's course starts with its held fixes
                self._update_kinematics(np.array([new]), t_h, xy_h[None], [noise_h])
            _retag(tracks, old, new)
        self._relink(tracks, measured, t)
        if measured:
            ids = np.fromiter(measured, dtype=np.int64, count=len(measured))
            xy = np.stack([measured[i][0] for i in ids.tolist()])
            self._update_kinematics(ids, t, xy, [measured[i][1] for i in ids.tolist()])
            self._appearance_shifts(ids, xy, t)
            if self.config.reverse_window_s > 0:
                since = t - self.config.reverse_window_s
                for i, (c, noise) in measured.items():
                    recent = self.records[i].recent
                    while recent and recent[0][0] < since:
                        del recent[0]
                    recent.append((t, c, noise))
                if self.config.reverse_course_s > 0:
                    self._follow_course(ids, t)
        elif self._clock_behind(t):
            # No fix this frame: the vehicles that coast are still reported where they are now, not
            # where the last fix of any vehicle left the clock.
            self.kinematics.advance(t)
        kin = self.kinematics
        report = np.array([tr.id for tr in tracks if tr.id in kin and tr.id in self.records], dtype=np.int64)
        rel = np.stack([self.records[i].footprint_rel for i in report.tolist()]) if report.size else np.zeros((0, 4, 2))
        whole = np.ptp(rel[:, :, 0], axis=1) <= self.config.max_vehicle_length_m  # (longer: a blob of several)
        if not whole.all():
            report, rel = report[whole], rel[whole]
        cls_of = {tr.id: tr.cls for tr in tracks}
        classes = [cls_of[i] for i in report.tolist()]
        batch = batch_from_state(
            self.kinematics, report, rel, classes, self.horizons, min_obs=self.config.min_report_obs
        )
        return self._seen_where_estimated(batch, tracks, measured)

    def _appearance_shifts(self, ids: np.ndarray, xy: np.ndarray, t: float) -> None:
        """Vehicles ``ids`` just fixed at ``xy`` (N,2): how far those with samples from last frame moved
        since, from their appearance (`service.appearance_motion`), into the kinematics; then the samples
        of those measured whole now (with `AppearanceConfig.shares`, of those measured by their known box
        too: `_share_of_blob`), for the next frame."""
        cfg = self.config.appearance
        if cfg is None or self._frame is None:
            return
        t0 = time.perf_counter()
        prev = self._image_prev
        recs = [self.records[i] for i in ids.tolist()]
        use = [
            k
            for k, rec in enumerate(recs)
            if prev is not None and rec.appearance is not None and rec.appearance[3] == prev[0]
        ]
        # Vehicles whose samples are taken now: the whole ones, and with `shares` those placed by their known box.
        sampled = [
            k
            for k, rec in enumerate(recs)
            if (rec.whole or (cfg.shares and rec.measured)) and rec.outline is not None and rec.box3d is not None
        ]
        if use or sampled:
            self._image = alignment_image(self._frame, cfg.blur_sigma_px)
        if use:
            pts = np.concatenate([recs[k].appearance[0] for k in use])
            pts_m = np.concatenate([recs[k].appearance[1] for k in use])
            owner = np.repeat(np.arange(len(use)), [len(recs[k].appearance[0]) for k in use])
            start = np.stack([xy[k] - recs[k].appearance[2] for k in use])
            # A fix from a known box placed in a blob steps by whole work pixels: start from the course instead.
            boxed = [j for j, k in enumerate(use) if cfg.shares and not (recs[k].whole and recs[k].appearance[4])]
            if boxed:
                st = self.kinematics.state(ids[np.asarray(use)[boxed]])
                span = t - prev[0]
                settled = st.n_obs >= SETTLED_FIXES
                start[np.asarray(boxed)[settled]] = st.vel[settled] * span
            shift, cov, ok = road_shifts(self.cal, prev[1], self._image, pts, pts_m, owner, start, cfg)
            if ok.any():
                sel = np.asarray(use)[ok]
                self.kinematics.update_shift(ids[sel], shift[ok], cov[ok], t - prev[0])
        for rec in recs:
            rec.appearance = None
        if sampled:
            size = self._frame_size or (self._frame.shape[1], self._frame.shape[0])
            corners = road_corners_m(self.cal, np.stack([recs[k].box3d.bounds for k in sampled]))
            known = self._known_boxes() if not all(recs[k].whole for k in sampled) else None
            px = [
                silhouette_samples(recs[k].outline, cfg.max_points, size, cfg.erode_px)
                if recs[k].whole
                else self._share_of_blob(recs[k], size, known)
                for k in sampled
            ]
            owner = np.repeat(np.arange(len(sampled)), [len(p) for p in px])
            pts_m = box_surface_points(self.cal, corners, np.concatenate(px), owner)
            keep = np.all(np.isfinite(pts_m), axis=1)
            bounds = np.cumsum([0, *(len(p) for p in px)])
            for j, k in enumerate(sampled):
                sub = keep[bounds[j] : bounds[j + 1]]
                if sub.sum() >= cfg.min_points:
                    rec = recs[k]
                    rec.appearance = (px[j][sub], pts_m[bounds[j] : bounds[j + 1]][sub], xy[k].copy(), t, rec.whole)
        self._motion_ms += (time.perf_counter() - t0) * 1e3

    def _known_boxes(self) -> tuple[list[VehicleRecord], list[np.ndarray], np.ndarray]:
        """Every vehicle with a 3D box: its record, the image hull of its last box, and that box's distance
        from the camera (m)."""
        recs = [rec for rec in self.records.values() if rec.box3d is not None]
        if not recs:
            return [], [], np.zeros(0)
        hulls = [cv2.convexHull(rec.box3d.corners.astype(np.float32)).reshape(-1, 2) for rec in recs]  # (float32)
        centres = road_corners_m(self.cal, np.stack([rec.box3d.bounds for rec in recs])).mean(axis=1)
        return recs, hulls, np.linalg.norm(road_to_camera(self.cal, centres), axis=1)

    def _share_of_blob(
        self, rec: VehicleRecord, size: tuple[int, int], known: tuple[list[VehicleRecord], list[np.ndarray], np.ndarray]
    ) -> np.ndarray:
        """Silhouette samples of a vehicle measured by its known box in a blob it shares, or one the frame
        cuts: the blob's pixels inside its own box's image; none when that share is not surely its own
        (``known``: `_known_boxes`)."""
        cfg = self.config.appearance
        recs, hulls, depth = known
        mine = next(k for k, other in enumerate(recs) if other is rec)
        # A blob the known vehicles' boxes leave partly unexplained holds one more, unknown, which may lie
        # inside this vehicle's box image and move otherwise (a queue's standing car): no share of it is sure.
        if unexplained_fraction(rec.outline, hulls) > cfg.max_unexplained:
            return np.zeros((0, 2))
        # Nor is a share that a nearer vehicle's box image reaches into: that vehicle hides part of this one,
        # and the pixels between the two (the road that the blob bridges, the edge of the nearer one's body
        # beyond its box) move otherwise; taken for this one's, they drag a follower's course onto its
        # leader's just before a rear-end (README, "Shares of blobs").
        for k in np.flatnonzero(depth < depth[mine]).tolist():
            if cv2.intersectConvexConvex(hulls[mine], hulls[k])[0] > 0:
                return np.zeros((0, 2))
        return silhouette_samples(rec.outline, cfg.max_points, size, cfg.erode_px, hulls[mine])

    def _relink(self, tracks: list[Track], measured: dict[int, tuple[np.ndarray, np.ndarray]], t: float) -> None:
        """New tracks that continue a lost vehicle's course take its id (`relink_*`): in the tracker,
        the records, ``measured`` and ``tracks`` (whose lost entry, if it was coasting there, goes; if it was
        matched to another box, that image track goes on under a new id)."""
        cfg = self.config
        if cfg.relink_gap_s <= 0 or not self._clock_behind(t):
            return
        new = [i for i in measured if i not in self.kinematics]
        known = self.kinematics.ids
        if not new or not known.size:
            return
        seen = {tr.id for tr in tracks if tr.time_since_update == 0}
        lost = known[
            (t - self.kinematics.last_seen(known) <= cfg.relink_gap_s)
            & (self.kinematics.fix_counts(known) >= cfg.min_report_obs)
            & np.array([i not in measured for i in known.tolist()], dtype=bool)
        ]
        if not lost.size:
            return
        mean, cov = self._predicted_now(lost, t)
        xy = np.stack([measured[i][0] for i in new])
        R = _noise_cov([measured[i][1] for i in new])
        d = xy[:, None, :] - mean[None, :, :]  # (new, lost, 2)
        S = cov[None, :, :, :] + R[:, None, :, :]
        m2 = np.einsum("nla,nlab,nlb->nl", d, np.linalg.inv(S), d)
        ok = (m2 <= cfg.relink_chi2) & (np.hypot(d[..., 0], d[..., 1]) <= cfg.switch_min_jump_m)
        # A vehicle whose image track was matched this frame but gave no fix may have had its box taken by
        # another vehicle as a blob they shared came apart (a car passing a wreck): the image tracker handed
        # the vehicle's own piece to a new track.  Then that new track's fix lies within the vehicle's own
        # footprint where its course puts it, a spot no other vehicle can occupy at the same time.
        elsewhere = np.array([i in seen for i in lost.tolist()], dtype=bool)
        if elsewhere.any():
            recs = [self.records.get(i) for i in lost[elsewhere].tolist()]
            half = np.stack([np.ptp(r.footprint_rel, axis=0) / 2 if r is not None else np.zeros(2) for r in recs])
            ok[:, elsewhere] &= np.all(np.abs(d[:, elsewhere]) <= half[None], axis=2)
        size = [np.ptp(self.records[i].footprint_rel, axis=0) for i in new]  # (extent along, across the road)
        for a, b in zip(*np.nonzero(ok), strict=True):  # (a size that is not the lost vehicle's: another)
            rec = self.records.get(int(lost[b]))
            ok[a, b] = rec is None or self._same_size(rec, size[a])
        if not ok.any():
            return
        r, c = linear_sum_assignment(np.where(ok, m2, 1e9))
        for a, b in zip(r.tolist(), c.tolist(), strict=True):
            if not ok[a, b]:
                continue
            nid, oid = new[a], int(lost[b])
            if elsewhere[b]:  # (its image track goes on with the other vehicle, as a new one)
                _retag(tracks, oid, self.tracker.split(oid))
            self.tracker.adopt(nid, oid)
            measured[oid] = measured.pop(nid)
            rec = self.records.pop(nid)
            old = self.records.get(oid)
            if old is not None:
                rec.dims = [*old.dims, *rec.dims]
            self.records[oid] = rec
            self._untracked.discard(oid)
            tracks[:] = [tr for tr in tracks if tr.id != oid]
            _retag(tracks, nid, oid)

    def _same_size(self, rec: VehicleRecord, size: np.ndarray) -> bool:
        """Whether a footprint's size (2,) (extent along and across the road) is the one track record ``rec``
        has shown (`dims_tolerance`)."""
        cfg = self.config
        n = len(rec.dims)
        if not n:
            return True
        # (Every fix of every track asks: plain Python on its <= 20 sizes is ten times np.median's speed.)
        for axis in (0, 1):
            v = sorted(d[axis] for d in rec.dims)
            med = (v[n // 2] + v[(n - 1) // 2]) / 2  # np.median's: the middle two's mean for an even count
            if not abs(float(size[axis]) - med) <= max(cfg.dims_tolerance * med, cfg.dims_floor_m):
                return False
        return True

    def _seen_where_estimated(
        self, batch: VehicleBatch, tracks: list[Track], measured: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> VehicleBatch:
        """``batch`` without the unmeasured vehicles whose image box contradicts their road estimate
        (`coast_box_margin`), or whose estimate has coasted out of the range where the camera could
        measure it (a fix there would be noisier than `max_measurement_std_m`: near the horizon a box
        grown by its size spans hundreds of metres of road, so it contradicts no estimate), or has grown
        vaguer than such a fix itself (along the road, at the first horizon: a young track coasting on
        a far blob it cannot measure, a ghost metres from any vehicle); each kept vehicle's record gets
        the image point of its centre."""
        if not len(batch):
            return batch
        contact = road_to_image(self.cal, batch.pos)  # (a point behind the camera projects to NaN)
        grow = self.config.coast_box_margin
        seen = {tr.id: tr.box for tr in tracks}  # (a coasting track's box is the image tracker's own course)
        ids = batch.ids.tolist()
        check = np.array([k for k, i in enumerate(ids) if i in seen and i not in measured], dtype=int)
        if grow is not None and check.size:
            p = contact[check]
            b = np.stack([seen[ids[k]] for k in check.tolist()])
            w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
            inside = (np.abs(p[:, 0] - (b[:, 0] + b[:, 2]) / 2) <= (0.5 + grow) * w) & (
                np.abs(p[:, 1] - (b[:, 1] + b[:, 3]) / 2) <= (0.5 + grow) * h
            )
            if inside.any():  # (a NaN std, above the horizon, is out of range too)
                std = road_noise_std(self.cal, p[inside], self.config.measurement_px)
                inside[inside] = std[:, 0] <= self.config.max_measurement_std_m
            if batch.pred_cov.shape[1]:  # ... and the estimate itself no vaguer than a fix that would be used
                inside &= np.sqrt(batch.pred_cov[check, 0, 0, 0]) <= self.config.max_measurement_std_m
            if not inside.all():
                keep = np.ones(len(batch), dtype=bool)
                keep[check[~inside]] = False
                batch, contact = batch.take(np.nonzero(keep)[0]), contact[keep]
        for i, c in zip(batch.ids.tolist(), contact, strict=True):
            self.records[i].contact_px = c
        return batch

    def _predicted_now(self, ids: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Centres (N,2) and covariances (N,2,2) of the known vehicles ``ids`` predicted to ``t``, a frame
        after the last kinematics update: one prediction of every known vehicle a frame, shared by the
        blob splitting and the id-switch test (the kinematics do not change in between)."""
        if self._now is None:
            known = self.kinematics.ids
            mean, cov = self.kinematics.predict([max(t - self.kinematics.clock, 0.0)], known)
            self._now = ({i: k for k, i in enumerate(known.tolist())}, mean[:, 0], cov[:, 0])
        index, mean, cov = self._now
        rows = np.array([index[i] for i in ids.tolist()], dtype=np.int64)
        return mean[rows], cov[rows]

    def _update_kinematics(self, ids: np.ndarray, t: float, xy: np.ndarray, noise: list[np.ndarray]) -> None:
        # Plain fixes carry per-axis stds, merged-blob fixes full covariances; one call takes both.
        if all(n.shape == (2,) for n in noise):
            self.kinematics.update(ids, t, xy, meas_std=np.stack(noise))
        else:
            self.kinematics.update(ids, t, xy, meas_cov=_noise_cov(noise))

    def _reversed(
        self, measured: dict[int, tuple[np.ndarray, np.ndarray]], t: float
    ) -> dict[int, list[tuple[float, np.ndarray, np.ndarray]]]:
        """Tracks whose fixes of the last `reverse_window_s`, with this frame's, run against their course
        along the road (`reverse_*`) -> their fixes since they turned, which start the new vehicle's course."""
        cfg = self.config
        if cfg.reverse_window_s <= 0 or not self._clock_behind(t):
            return {}
        since = t - cfg.reverse_window_s
        ids = [i for i in measured if i in self.kinematics and self.records[i].recent]
        if not ids:
            return {}
        course = self.kinematics.state(np.asarray(ids, dtype=np.int64)).vel[:, 0]
        # A turned track's last step runs against its course too: only those are looked at further.
        last = np.array(
            [(self.records[i].recent[-1][0], self.records[i].recent[-1][1][0], measured[i][0][0]) for i in ids]
        )
        last_step = (last[:, 2] - last[:, 1]) / (t - last[:, 0]) * np.sign(course)
        moving = (np.abs(course) >= cfg.reverse_min_speed_mps) & (last_step <= -cfg.reverse_min_speed_mps)
        # Against the course it kept (0 while it has none, or with `reverse_course_s` 0): turned round already,
        # the kinematics having followed the other vehicle.
        kept = np.array([self.records[i].course for i in ids])
        turned = kept * course <= -cfg.reverse_min_speed_mps

        def window(i: int) -> list[tuple[float, np.ndarray, np.ndarray]]:
            return [f for f in self.records[i].recent if f[0] >= since]

        out = {i: window(i) for i, m in zip(ids, turned.tolist(), strict=True) if m}
        moving &= ~turned
        windows = {
            i: w
            for i, m in zip(ids, moving.tolist(), strict=True)
            if m and len(w := window(i)) + 1 >= cfg.reverse_min_fixes
        }
        if not windows:
            return out
        course = course[[k for k, i in enumerate(ids) if i in windows]]
        ids = list(windows)
        # (time, along-road position, its std) of each window's fixes and this frame's, NaN-padded in front
        k = max(len(windows[i]) for i in ids) + 1
        ts, xs, sd = (np.full((len(ids), k), np.nan) for _ in range(3))
        start = [k - 1 - len(windows[i]) for i in ids]
        for r, i in enumerate(ids):
            c, noise = measured[i]
            fixes = [*windows[i], (t, c, noise)]
            ts[r, start[r] :] = [f[0] for f in fixes]
            xs[r, start[r] :] = [f[1][0] for f in fixes]
            # (the along-road std only here: the few tracks that ran against their course last step)
            sd[r, start[r] :] = [_along_std(f[2]) for f in fixes]
        dt = np.diff(ts, axis=1)
        # Step by step, so that one jump in the window (a track handed to the vehicle behind) is one step of
        # many, not the slope; > 0: with the course.
        step = np.diff(xs, axis=1) / dt * np.sign(course)[:, None]
        noise = np.hypot(sd[:, 1:], sd[:, :-1]) / dt
        n_steps = np.sum(np.isfinite(step), axis=1)
        with np.errstate(invalid="ignore"):
            against = -_row_medians(step, n_steps)
            rev = (against >= cfg.reverse_min_speed_mps) & (
                against * np.sqrt(n_steps) >= cfg.reverse_sigmas * _row_medians(noise, n_steps)
            )
        for r in np.flatnonzero(rev).tolist():
            # The vehicle's own fixes: those after the last step with the course (step j joins fixes j, j + 1).
            with_course = np.flatnonzero(step[r, start[r] :] >= 0)
            first = with_course[-1] + 2 if with_course.size else 0
            out[ids[r]] = windows[ids[r]][first:]
        return out

    def _follow_course(self, ids: np.ndarray, t: float) -> None:
        """Each measured track's run of velocities towards one direction along the road, and its course
        once the run lasted `reverse_course_s` (see `_reversed`)."""
        cfg = self.config
        vx = self.kinematics.state(ids).vel[:, 0]
        sign = np.where(np.abs(vx) >= cfg.reverse_min_speed_mps, np.sign(vx), 0.0).astype(np.int64)
        for i, s in zip(ids.tolist(), sign.tolist(), strict=True):
            rec = self.records[i]
            if s != rec.run:
                rec.run, rec.run_since = s, t
            elif s and not rec.course and t - rec.run_since >= cfg.reverse_course_s:
                rec.course = s

    def _switched(
        self, measured: dict[int, tuple[np.ndarray, np.ndarray]], t: float
    ) -> dict[int, list[tuple[float, np.ndarray, np.ndarray]]]:
        """Tracks whose last `switch_fixes` fixes all lay beyond `switch_min_jump_m` and `switch_sigmas`
        of their kinematic prediction -> the earlier ones of those fixes (held back until now).

        A far fix short of that count is taken out of ``measured`` and held; a near one drops the
        held fixes (outliers), and so does a hold older than `switch_hold_s`.
        """
        cfg = self.config
        if cfg.switch_min_jump_m <= 0 or not self._clock_behind(t):
            return {}
        ids = np.array([i for i in measured if i in self.kinematics], dtype=np.int64)
        if ids.size == 0:
            return {}
        mean, cov = self._predicted_now(ids, t)
        xy = np.stack([measured[i][0] for i in ids.tolist()])
        R = _noise_cov([measured[i][1] for i in ids.tolist()])
        d = xy - mean
        m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov + R), d)
        stale = t - self.kinematics.last_seen(ids) > cfg.switch_stale_s if cfg.switch_stale_s > 0 else False
        far = (np.hypot(d[:, 0], d[:, 1]) > cfg.switch_min_jump_m) & ((m2 > cfg.switch_sigmas**2) | stale)
        out = {}
        for i, f in zip(ids.tolist(), far.tolist(), strict=True):
            rec = self.records[i]
            if rec.far_fixes and t - rec.far_fixes[0][0] > cfg.switch_hold_s:
                rec.far_fixes = []
            if not f:
                rec.far_fixes = []
            elif len(rec.far_fixes) + 1 >= cfg.switch_fixes:
                out[i], rec.far_fixes = rec.far_fixes, []
            else:
                rec.far_fixes.append((t, *measured.pop(i)))
                rec.measured = False
        return out

    def _frame_state(self, frame_idx: int, t: float, batch: VehicleBatch, tracks: list[Track]) -> FrameState:
        boxes = {tr.id: tr.box for tr in tracks}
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
                speed_settled=bool(batch.n_obs[k] >= SETTLED_FIXES),
            )
            for k, i in enumerate(batch.ids.tolist())
        ]
        return FrameState(frame=frame_idx, t=t, vehicles=vehicles)
