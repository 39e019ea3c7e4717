"""Multi-object tracking of vehicle boxes in the image (SORT / ByteTrack style).

Each track carries a filterpy ``KalmanFilter`` on the image box with state
``(cx, cy, w, h, vcx, vcy, vw, vh)``; the noise is proportional to the box height (as in
Deep-SORT), so near (big) and far (small) vehicles are treated alike.  The filters' predict and
update steps are filterpy's equations, run for all tracks at once on their stacked ``x`` and
``P`` (per-track calls were the tracker's main cost).  Every frame:

1. all tracks are predicted to the frame time (timestamps, when given, set the step so a
   dropped frame is a longer step, not a miss of the model);
2. high-score detections are assigned to all live tracks by the Hungarian algorithm on
   ``1 - IoU`` of buffered boxes (grown by ``buffer`` of their size, more for a track that has
   coasted), optionally blended with a colour-histogram distance, gated by a minimum IoU;
3. low-score detections get a second chance against the tracks still unmatched that were
   seen on the previous frame (ByteTrack's idea: an occluded vehicle's detection often
   survives with a low score, and it is far more likely to be that vehicle than a new one);
4. unmatched high-score detections start tentative tracks; a tentative track is confirmed
   after ``min_hits`` hits and dropped on ``max_age_tentative`` misses; a confirmed track
   coasts on its prediction and is dropped after ``max_age`` missed frames.

``Tracker.update`` returns, by default, the confirmed tracks matched in this frame
(``report_coasting=0``): those are the ones with a fresh box and contour to measure.  With
``report_coasting=k`` confirmed tracks that coast for up to ``k`` frames are returned as well,
with their predicted box, ``time_since_update > 0`` and ``contour=None``.  Ids are stable
through such gaps either way: a track that reappears within ``max_age`` frames keeps its id.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from service.types import Detection, Track

__all__ = ["TrackerConfig", "Tracker", "box_histogram", "buffered", "buffered_iou", "iou_matrix"]

_BIG = 1e6  # cost of a forbidden (gated-out) pairing in the assignment


@dataclass
class TrackerConfig:
    """Tracker knobs.  Frame counts are in frames of the nominal frame interval."""

    high_score: float = 0.5  # detections at or above this score take part in the first pass
    low_score: float = 0.1  # detections in [low_score, high_score) only in the second pass; below: ignored
    new_track_score: float | None = None  # minimum score to start a track; None: high_score
    match_iou: float = 0.2  # first pass: minimum (buffered) IoU between predicted track box and detection
    buffer: float = 0.3  # first pass: boxes grow by this fraction of their size on each side (buffered IoU)
    coast_buffer_growth: float = 0.15  # extra buffer of a track's box per frame it has coasted (max +1)
    low_match_iou: float = 0.4  # second pass is stricter: a low-score box must overlap well
    min_hits: int = 3  # hits before a track is confirmed (reported)
    max_age: int = 30  # a confirmed track is dropped after missing more than this many frames (Deep-SORT, ByteTrack)
    max_age_tentative: int = 1  # same for an unconfirmed track
    report_coasting: int = 0  # also report confirmed tracks coasting for at most this many frames
    appearance_weight: float = 0.0  # weight of the colour-histogram distance in the cost (0: off)
    appearance_momentum: float = 0.8  # EMA factor of a track's histogram
    hist_bins: tuple[int, int] = (8, 4)  # hue x saturation bins of the appearance histogram
    pos_noise: float = 1.0 / 20.0  # process noise std of position/size per frame, relative to box height
    vel_noise: float = 1.0 / 160.0  # process noise std of velocities per frame, relative to box height
    meas_noise: float = 1.0 / 20.0  # measurement noise std of a detection box, relative to its height
    frame_dt: float | None = None  # nominal frame interval in seconds; None: learnt from timestamps

    def __post_init__(self) -> None:
        if not 0.0 <= self.low_score <= self.high_score <= 1.0:
            raise ValueError(
                f"TrackerConfig: need 0 <= low_score <= high_score <= 1, got low_score={self.low_score}, "
                f"high_score={self.high_score}"
            )
        nts = self.high_score if self.new_track_score is None else self.new_track_score
        if not self.high_score <= nts <= 1.0:
            raise ValueError(f"TrackerConfig: new_track_score must be in [high_score, 1], got {nts}")
        for name in ("match_iou", "low_match_iou"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"TrackerConfig: {name} must be in (0, 1], got {v}")
        for name in ("min_hits", "max_age", "max_age_tentative"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrackerConfig: {name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.report_coasting, int) or not 0 <= self.report_coasting <= self.max_age:
            raise ValueError(
                f"TrackerConfig: report_coasting must be an integer in [0, max_age={self.max_age}], "
                f"got {self.report_coasting!r}"
            )
        if not 0.0 <= self.appearance_weight < 1.0:
            raise ValueError(f"TrackerConfig: appearance_weight must be in [0, 1), got {self.appearance_weight}")
        if not 0.0 <= self.appearance_momentum < 1.0:
            raise ValueError(f"TrackerConfig: appearance_momentum must be in [0, 1), got {self.appearance_momentum}")
        if not (0.0 <= self.buffer <= 2.0 and 0.0 <= self.coast_buffer_growth <= 1.0):
            raise ValueError(
                f"TrackerConfig: buffer must be in [0, 2] and coast_buffer_growth in [0, 1], got {self.buffer}, "
                f"{self.coast_buffer_growth}"
            )
        if min(self.pos_noise, self.vel_noise, self.meas_noise) <= 0:
            raise ValueError("TrackerConfig: pos_noise, vel_noise and meas_noise must be > 0")
        if self.frame_dt is not None and not self.frame_dt > 0:
            raise ValueError(f"TrackerConfig: frame_dt must be > 0 seconds or None, got {self.frame_dt}")

    @property
    def start_score(self) -> float:
        return self.high_score if self.new_track_score is None else self.new_track_score


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` (N,4) with every box in ``b`` (M,4), boxes x1,y1,x2,y2 -> (N,M)."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0.0, None) * np.clip(iy2 - iy1, 0.0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(union > 0, inter / union, 0.0)
    return out


def buffered(boxes: np.ndarray, b: float | np.ndarray) -> np.ndarray:
    """Boxes (N,4) grown by ``b`` (scalar or (N,)) times their width/height on each side.

    Matching on the IoU of buffered boxes (Yang et al., "buffered IoU", 2023) keeps small, fast
    or irregularly moving boxes matchable -- far vehicles in a traffic camera are a few pixels
    high and their detected boxes jitter by more than their own size.
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    b = np.broadcast_to(np.asarray(b, dtype=float), (boxes.shape[0],))[:, None]
    w = boxes[:, 2:3] - boxes[:, 0:1]
    h = boxes[:, 3:4] - boxes[:, 1:2]
    return boxes + b * np.concatenate([-w, -h, w, h], axis=1)


def buffered_iou(a: np.ndarray, b: np.ndarray, buf: np.ndarray) -> np.ndarray:
    """IoU (N,M) of boxes ``a`` (N,4) and ``b`` (M,4), both grown by the buffer ``buf[i]`` of row i.

    Both boxes of a pair get the same buffer: growing only one would make a good match (a small
    box inside a big buffered one) score a low IoU.
    """
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    k = np.asarray(buf, dtype=float).reshape(-1, 1)
    # The buffered corners, x and y at once (leading axis): a's (2,N,1) and b's (2,N,M), the
    # numbers of `buffered` (``x - k w`` is ``x + k (-w)`` exactly) with half the calls of one
    # coordinate at a time (their per-call cost is the time at these sizes).
    kk = k[None]
    at, bt = a.T.copy()[:, :, None], b.T.copy()[:, None, :]  # (4,N,1), (4,1,M), C order throughout
    kwa = kk * (at[2:] - at[:2])
    lo_a, hi_a = at[:2] - kwa, at[2:] + kwa
    kwb = kk * (bt[2:] - bt[:2])
    lo_b, hi_b = bt[:2] - kwb, bt[2:] + kwb
    ov = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0.0, None)
    inter = ov[0] * ov[1]
    size_a, size_b = hi_a - lo_a, hi_b - lo_b
    area_a = size_a[0] * size_a[1]
    area_b = size_b[0] * size_b[1]
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def box_histogram(frame: np.ndarray, box: np.ndarray, bins: tuple[int, int] = (8, 4)) -> np.ndarray:
    """Normalised hue x saturation histogram of the box region (a cheap appearance cue).

    Sub-sampled to at most ~64x64 pixels: the cue only needs the dominant colours, and it keeps
    the cost flat whatever the box size.
    """
    import cv2

    h_img, w_img = frame.shape[:2]
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    x1, x2 = max(0, min(x1, w_img - 1)), max(1, min(x2, w_img))
    y1, y2 = max(0, min(y1, h_img - 1)), max(1, min(y2, h_img))
    if x2 <= x1 or y2 <= y1:
        return np.full(bins[0] * bins[1], 1.0 / (bins[0] * bins[1]), dtype=np.float32)
    sy = max(1, (y2 - y1) // 64)
    sx = max(1, (x2 - x1) // 64)
    patch = np.ascontiguousarray(frame[y1:y2:sy, x1:x2:sx])
    if patch.ndim == 2:  # grey frames: hue is meaningless, use a grey-level histogram in the same layout
        hist = np.histogram(patch, bins=bins[0] * bins[1], range=(0, 256))[0].astype(np.float32)
    else:
        hsv = cv2.cvtColor(patch, cv2.COLOR_BGR2HSV)
        hist = cv2.calcHist([hsv], [0, 1], None, list(bins), [0, 180, 0, 256]).ravel()
    s = float(hist.sum())
    return (hist / s).astype(np.float32) if s > 0 else hist.astype(np.float32)


def _hist_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hellinger (Bhattacharyya-type) distance between rows of a (N,K) and b (M,K) -> (N,M) in [0, 1]."""
    bc = np.sqrt(a)[:, None, :] * np.sqrt(b)[None, :, :]
    return np.sqrt(np.clip(1.0 - bc.sum(axis=2), 0.0, 1.0))


def _box_to_z(box: np.ndarray) -> np.ndarray:
    x1, y1, x2, y2 = box
    return np.array([(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1])


def _boxes_of(X: np.ndarray) -> np.ndarray:
    """Boxes x1,y1,x2,y2 (T,4) of filter states (T,8); sizes below 1 px count as 1 px (as ``_TrackState.box``)."""
    if len(X) == 0:
        return np.zeros((0, 4))
    half = np.maximum(X[:, 2:4], 1.0) / 2.0  # (both corners from the centre and the half sizes at once)
    out = np.empty((len(X), 4))
    np.subtract(X[:, :2], half, out=out[:, :2])
    np.add(X[:, :2], half, out=out[:, 2:])
    return out


def _majority(votes: Counter) -> str:
    """The most voted class; ties go to the first one voted (``Counter.most_common(1)``'s answer)."""
    if len(votes) == 1:
        return next(iter(votes))
    return max(votes, key=votes.__getitem__)


@dataclass
class _TrackState:
    id: int
    kf: KalmanFilter
    cls_votes: Counter
    score: float
    contour: np.ndarray | None
    hits: int = 1
    age: int = 1
    time_since_update: int = 0
    confirmed: bool = False
    hist: np.ndarray | None = None
    det_index: int | None = None
    extra: dict = field(default_factory=dict)

    def box(self) -> np.ndarray:
        cx, cy, w, h = self.kf.x[:4]
        w, h = max(float(w), 1.0), max(float(h), 1.0)
        return np.array([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])


class Tracker:
    """Tracks vehicle boxes over frames; call ``update`` once per frame, in time order."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._tracks: list[_TrackState] = []
        self._next_id = 1
        self._frame = 0
        self._t_last: float | None = None
        self._dt_nominal: float | None = self.config.frame_dt
        # Ids of the confirmed tracks dropped by the latest update (so that per-vehicle state
        # elsewhere, e.g. RoadKinematics, can be forgotten at the same moment).
        self.removed_ids: list[int] = []
        c = self.config
        self._H = np.eye(4, 8)

        # Unit-noise templates, scaled per track by its box height (built once: this is the hot path).
        self._Q_unit = np.diag(np.r_[np.full(4, c.pos_noise**2), np.full(4, c.vel_noise**2)])
        self._R_unit = np.eye(4) * c.meas_noise**2
        self._F_cache: dict[int, np.ndarray] = {}
        self._eye8 = np.eye(8)
        # The stacked states (T,8), (T,8,8) of the last update, the row views the filters were handed
        # (`_store`) and each live track's row: the next prediction gathers them instead of stacking.
        self._stack: tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]], np.ndarray] | None = None

    # ------------------------------------------------------------------ public
    @property
    def frame_count(self) -> int:
        return self._frame

    def live_tracks(self) -> list[Track]:
        """All tracks still alive (tentative, confirmed and coasting), for debugging and drawing."""
        return [self._public(s) for s in self._tracks]

    def update(
        self,
        detections: Sequence[Detection],
        t: float | None = None,
        frame: np.ndarray | None = None,
    ) -> list[Track]:
        """Advance one frame with this frame's detections (at time ``t`` seconds, if known).

        ``frame`` (BGR image) is only used when the appearance cue is on.  Returns the confirmed
        tracks matched this frame, plus those coasting for at most ``report_coasting`` frames;
        ``Track.extra["det_index"]`` is the index in ``detections`` of the matched detection
        (None for a coasting track).
        """
        c = self.config
        boxes, scores = self._validate(detections)
        steps = self._steps(t)
        self._frame += 1

        use_app = c.appearance_weight > 0 and frame is not None and len(detections) > 0
        det_hists = np.stack([box_histogram(frame, b, c.hist_bins) for b in boxes]) if use_app else None

        # 1. predict every track to this frame (all filters in one batched step).
        X, P = self._predict_all(steps)
        tsu_l = []
        for s in self._tracks:
            s.age += 1
            s.time_since_update += steps
            s.det_index = None
            s.contour = None
            tsu_l.append(s.time_since_update)

        n_trk = len(self._tracks)
        trk_boxes = _boxes_of(X)
        iou = None  # the plain IoU, only where a pass needs it (entry by entry the same numbers)
        if c.buffer > 0 or c.coast_buffer_growth > 0:
            tsu = np.array(tsu_l, dtype=float)
            b_trk = c.buffer + np.minimum(c.coast_buffer_growth * np.maximum(tsu - steps, 0.0), 1.0)
            biou = buffered_iou(trk_boxes, boxes, b_trk)
        else:
            biou = iou = iou_matrix(trk_boxes, boxes)

        high = np.flatnonzero(scores >= c.high_score)
        low = np.flatnonzero((scores >= c.low_score) & (scores < c.high_score))

        # 2. first pass: high-score detections against all tracks.
        cost = 1.0 - biou[:, high]
        if use_app and n_trk and high.size:
            uniform = np.full(det_hists.shape[1], 1.0 / det_hists.shape[1], dtype=np.float32)
            trk_hists = np.stack([s.hist if s.hist is not None else uniform for s in self._tracks])
            app = _hist_distance(trk_hists, det_hists[high])
            cost = (1.0 - c.appearance_weight) * cost + c.appearance_weight * app
        m1_t, m1_d = self._assign(cost, biou[:, high] >= c.match_iou)
        matched_t = set(m1_t.tolist())
        pairs = list(zip(m1_t.tolist(), high[m1_d].tolist(), strict=True))

        # 3. second pass: low-score detections against unmatched tracks seen last frame.
        cand = np.array(
            [i for i in range(n_trk) if i not in matched_t and self._tracks[i].time_since_update <= steps],
            dtype=int,
        )
        if cand.size and low.size:
            sub = iou[np.ix_(cand, low)] if iou is not None else iou_matrix(trk_boxes[cand], boxes[low])
            m2_t, m2_d = self._assign(1.0 - sub, sub >= c.low_match_iou)
            pairs += list(zip(cand[m2_t].tolist(), low[m2_d].tolist(), strict=True))

        used_d = set()
        if pairs:
            ti_a = np.array([ti for ti, _ in pairs], dtype=np.int64)
            self._correct_all(ti_a, boxes[[di for _, di in pairs]], X, P)
        self._store(X, P)  # every filter's predicted, or corrected, state: one pass over the tracks
        for ti, di in pairs:
            s = self._tracks[ti]
            self._matched(s, detections[di])
            s.det_index = di
            if det_hists is not None:
                s.hist = (
                    det_hists[di]
                    if s.hist is None
                    else c.appearance_momentum * s.hist + (1.0 - c.appearance_momentum) * det_hists[di]
                )
            used_d.add(di)

        # 4. expire, then start new tracks from unmatched confident detections.
        alive = [s.time_since_update <= (c.max_age if s.confirmed else c.max_age_tentative) for s in self._tracks]
        self.removed_ids = [s.id for s, a in zip(self._tracks, alive, strict=True) if not a and s.confirmed]
        self._tracks = [s for s, a in zip(self._tracks, alive, strict=True) if a]
        if self._stack is not None and not all(alive):
            X0, P0, views, rows = self._stack
            self._stack = (X0, P0, views, rows[np.flatnonzero(alive)])
        n_live = len(self._tracks)
        for di in high.tolist():
            if di in used_d or scores[di] < c.start_score:
                continue
            s = self._new_track(boxes[di], detections[di])
            s.det_index = di
            if det_hists is not None:
                s.hist = det_hists[di]
            self._tracks.append(s)
        if len(self._tracks) != n_live:
            self._stack = None  # new filters: stack them all next frame

        k_out = [k for k, s in enumerate(self._tracks) if s.confirmed and s.time_since_update <= c.report_coasting]
        out = [self._tracks[k] for k in k_out]
        if not out:
            return []
        # The reported filters' states: their rows of the stack when every filter holds one.
        X_out = X[self._stack[3][k_out]] if self._stack is not None else np.stack([s.kf.x for s in out])
        vel = list(X_out[:, 4:6])  # one copy for all (each track's own row)
        return [self._public(s, b, v) for s, b, v in zip(out, _boxes_of(X_out), vel, strict=True)]

    def split(self, track_id: int) -> int:
        """Give the live track ``track_id`` a new id, and return it.

        For a caller that saw the track's road course break (its image box went on with another
        vehicle): the old identity ends here, and the vehicle now in the box starts as a new one.
        """
        for s in self._tracks:
            if s.id == track_id:
                s.id = self._next_id
                self._next_id += 1
                return s.id
        raise KeyError(f"Tracker.split: no live track with id {track_id}")

    def adopt(self, track_id: int, as_id: int) -> None:
        """Let the live track ``track_id`` go on as the track ``as_id``, which it is found to continue.

        For a caller that tells, by other means than the image (the vehicle's course on the road),
        that a track just started is a vehicle the tracker lost: the lost track, if still coasting,
        ends here (not listed in ``removed_ids``: its identity lives on), and the new one takes its
        id, its class votes and its hits.
        """
        new = next((s for s in self._tracks if s.id == track_id), None)
        if new is None:
            raise KeyError(f"Tracker.adopt: no live track with id {track_id}")
        old = next((s for s in self._tracks if s.id == as_id), None)
        if old is not None:
            if old.time_since_update == 0:
                raise ValueError(f"Tracker.adopt: track {as_id} was matched this frame; it is not lost")
            new.cls_votes += old.cls_votes
            new.hits += old.hits
            self._tracks.remove(old)
            self._stack = None  # (one filter fewer: stack them all next frame)
        new.id = as_id

    # ------------------------------------------------------------------ internals
    def _validate(self, detections: Sequence[Detection]) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(detections, Detection) or not isinstance(detections, Sequence):
            raise TypeError(f"Tracker.update expects a list of Detection, got {type(detections).__name__}")
        n = len(detections)
        for i, d in enumerate(detections):
            if not isinstance(d, Detection):
                raise TypeError(f"Tracker.update: detections[{i}] is a {type(d).__name__}, expected a Detection")
        try:  # all at once; on any doubt, the per-detection checks below say which one is wrong
            boxes = np.array([d.box for d in detections], dtype=float).reshape(n, 4)
            scores = np.array([d.score for d in detections], dtype=float).reshape(n)
        except (TypeError, ValueError):
            boxes = scores = None
        if (
            boxes is not None
            and np.isfinite(boxes).all()
            and ((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])).all()
            and np.isfinite(scores).all()
        ):
            return boxes, scores
        boxes = np.empty((n, 4))
        scores = np.empty(n)
        for i, d in enumerate(detections):
            b = np.asarray(d.box, dtype=float)
            if b.shape != (4,) or not np.all(np.isfinite(b)):
                raise ValueError(
                    f"Tracker.update: detections[{i}].box must be 4 finite numbers x1,y1,x2,y2, got {d.box!r}"
                )
            if not (b[2] > b[0] and b[3] > b[1]):
                raise ValueError(f"Tracker.update: detections[{i}].box must have x2 > x1 and y2 > y1, got {b.tolist()}")
            sc = float(d.score)
            if not np.isfinite(sc):
                raise ValueError(f"Tracker.update: detections[{i}].score must be finite, got {d.score!r}")
            boxes[i] = b
            scores[i] = sc
        return boxes, scores

    def _steps(self, t: float | None) -> int:
        """Number of nominal frame intervals since the previous update (1 without timestamps)."""
        if t is None:
            if self._t_last is not None:
                raise ValueError("Tracker.update: t is missing; give a timestamp on every frame or on none")
            return 1
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"Tracker.update: t must be a finite time in seconds, got {t}")
        if self._t_last is None:
            self._t_last = t
            return 1
        dt = t - self._t_last
        if dt <= 0:
            raise ValueError(f"Tracker.update: timestamps must increase, got t={t} after t={self._t_last}")
        self._t_last = t
        if self._dt_nominal is None:
            self._dt_nominal = dt
        elif self.config.frame_dt is None and dt < 1.5 * self._dt_nominal:
            # Learn the nominal interval from regular steps only (jitter, not drops).
            self._dt_nominal = 0.9 * self._dt_nominal + 0.1 * dt if dt > 0.5 * self._dt_nominal else dt
        return max(1, int(round(dt / self._dt_nominal)))

    def _transition(self, steps: int) -> np.ndarray:
        F = self._F_cache.get(steps)
        if F is None:
            F = np.eye(8)
            F[:4, 4:] = steps * np.eye(4)
            self._F_cache[steps] = F
        return F

    def _predict_all(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """``KalmanFilter.predict`` of every track at once; returns the stacked states (T,8), (T,8,8).

        The same maths as filterpy's ``predict(F, Q)`` per track (x = F x, P = F P Fᵀ + Q, with Q
        scaled by the box height), as batched matrix products: the per-track calls were the
        tracker's main cost.  `_store` then hands each filter its rows, once the matched ones are corrected.
        """
        if not self._tracks:
            return np.zeros((0, 8)), np.zeros((0, 8, 8))
        X = P = None
        if self._stack is not None and len(self._stack[3]) == len(self._tracks):
            # Every filter still holds its row of the previous frame's stack: gather the rows
            # instead of stacking the filters (a filter whose x or P was replaced forces the stack).
            X0, P0, views, rows = self._stack
            held = zip(self._tracks, rows.tolist(), strict=True)
            if all(s.kf.x is views[r][0] and s.kf.P is views[r][1] for s, r in held):
                X, P = X0[rows], P0[rows]
        if X is None:
            X = np.stack([s.kf.x for s in self._tracks])
            P = np.stack([s.kf.P for s in self._tracks])
        # A size that would collapse: freeze the size change.
        X[:, 6:8] = np.where(X[:, 2:4] + steps * X[:, 6:8] <= 1.0, 0.0, X[:, 6:8])  # (width and height at once)
        F = self._transition(steps)
        scale = np.maximum(X[:, 3], 1.0) ** 2 * steps  # noise proportional to the box height
        X = X @ F.T
        P = F @ P @ F.T + self._Q_unit * scale[:, None, None]
        return X, P

    def _correct_all(self, ti: np.ndarray, boxes: np.ndarray, X: np.ndarray, P: np.ndarray) -> None:
        """``KalmanFilter.update`` of tracks ``ti`` with boxes (K,4), batched, on the rows of ``X``, ``P``.

        filterpy's update with H = [I 0]: S = H P Hᵀ + R, K = P Hᵀ S⁻¹, x += K (z - H x) and the
        Joseph form P = (I - K H) P (I - K H)ᵀ + K R Kᵀ.
        """
        z = np.empty((len(boxes), 4))  # centre and size, x and y at once
        np.add(boxes[:, :2], boxes[:, 2:], out=z[:, :2])
        z[:, :2] /= 2.0
        np.subtract(boxes[:, 2:], boxes[:, :2], out=z[:, 2:])
        x, Pk = X[ti], P[ti]
        R = self._R_unit * (z[:, 3] ** 2)[:, None, None]
        PHT = Pk[:, :, :4]
        S = Pk[:, :4, :4] + R
        K = PHT @ np.linalg.inv(S)
        x = x + (K @ (z - x[:, :4])[:, :, None])[:, :, 0]
        I_KH = np.repeat(self._eye8[None], len(ti), axis=0)
        I_KH[:, :, :4] -= K
        Pk = I_KH @ Pk @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
        X[ti], P[ti] = x, Pk

    def _store(self, X: np.ndarray, P: np.ndarray) -> None:
        """Hand each track's filter its row of the stacked states (T,8), (T,8,8)."""
        views = list(zip(X, P, strict=True))
        for s, (x, p) in zip(self._tracks, views, strict=True):
            kf = s.kf
            kf.x, kf.P = x, p
        self._stack = (X, P, views, np.arange(len(views)))

    def _matched(self, s: _TrackState, det: Detection) -> None:
        s.hits += 1
        s.time_since_update = 0
        s.score = float(det.score)
        s.contour = det.contour
        s.cls_votes[det.cls] += 1
        if not s.confirmed and s.hits >= self.config.min_hits:
            s.confirmed = True

    def _new_track(self, box: np.ndarray, det: Detection) -> _TrackState:
        z = _box_to_z(box)
        kf = KalmanFilter(dim_x=8, dim_z=4)
        kf.H = self._H.copy()
        kf.x = np.r_[z, np.zeros(4)]
        h = z[3]
        c = self.config
        # Unknown velocity at birth: wide prior so the second hit sets it almost entirely.
        kf.P = np.diag(np.r_[np.full(4, (2 * c.meas_noise * h) ** 2), np.full(4, (10 * c.vel_noise * h) ** 2)])
        s = _TrackState(
            id=self._next_id, kf=kf, cls_votes=Counter({det.cls: 1}), score=float(det.score), contour=det.contour
        )
        s.confirmed = c.min_hits <= 1
        self._next_id += 1
        return s

    @staticmethod
    def _assign(cost: np.ndarray, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if cost.size == 0:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        r, c = linear_sum_assignment(np.where(allowed, cost, _BIG))
        ok = allowed[r, c]
        return r[ok], c[ok]

    def _public(self, s: _TrackState, box: np.ndarray | None = None, vel: np.ndarray | None = None) -> Track:
        return Track(
            id=s.id,
            box=s.box() if box is None else box,
            cls=_majority(s.cls_votes),
            score=s.score,
            contour=s.contour,
            hits=s.hits,
            age=s.age,
            time_since_update=s.time_since_update,
            confirmed=s.confirmed,
            extra={"det_index": s.det_index, "velocity_px": s.kf.x[4:6].copy() if vel is None else vel},
        )
