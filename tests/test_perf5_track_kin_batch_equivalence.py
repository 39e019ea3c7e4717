"""Tracking, kinematics and the frame's `VehicleBatch` give, cheaper, the numbers they gave before.

`Tracker.update` (buffered IoU and boxes with x and y at once, ...), `RoadKinematics` (the IMM's
two-mode sums as additions, coasting vehicles' prediction tables per distinct age, no copies of
copies in the state) and `batch_from_state` / `VehicleBatch` (one id lookup for state and
prediction, the checks a frame's batch still needs, `take` without re-checking a checked batch)
were rewritten to cost less per frame.  The replaced code is kept below, frozen and verbatim but
for the names: the subclasses override exactly the rewritten methods.  Scripted scenes (vehicles
entering and leaving, missed and low-score detections, crossing tracks, coasting, empty frames,
irregular timestamps, per-fix noise, every model) run through both, and every number must be the
same, bit for bit; every bad input must raise the same error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest

import service.tracking as trk_mod
from service.kinematics import (
    KinematicsConfig,
    KinematicState,
    RoadKinematics,
    _dot_last,
    _kf_step,
    _mode_mats,
    _sandwich,
    _step_mats,
    _sym,
    _unique_steps,
)
from service.safety import VehicleBatch, batch_from_state
from service.tracking import Tracker, TrackerConfig, _hist_distance, box_histogram, iou_matrix
from service.types import Detection, Track

# ---------------------------------------------------------------------------- the frozen reference
# ---- tracking, module level


def buffered_iou(a: np.ndarray, b: np.ndarray, buf: np.ndarray) -> np.ndarray:
    """IoU (N,M) of boxes ``a`` (N,4) and ``b`` (M,4), both grown by the buffer ``buf[i]`` of row i.

    Both boxes of a pair get the same buffer: growing only one would make a good match (a small
    box inside a big buffered one) score a low IoU.
    """
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    k = np.asarray(buf, dtype=float).reshape(-1, 1)
    # The buffered corners one coordinate at a time, a's (N,1) and b's (N,M): the numbers of
    # `buffered` and of one (N,M,4) array, without building those.
    wa, ha = a[:, 2:3] - a[:, 0:1], a[:, 3:4] - a[:, 1:2]
    ax1, ay1 = a[:, 0:1] + k * -wa, a[:, 1:2] + k * -ha
    ax2, ay2 = a[:, 2:3] + k * wa, a[:, 3:4] + k * ha
    wb = (b[:, 2] - b[:, 0])[None, :]
    hb = (b[:, 3] - b[:, 1])[None, :]
    bx1, by1 = b[None, :, 0] + k * -wb, b[None, :, 1] + k * -hb
    bx2, by2 = b[None, :, 2] + k * wb, b[None, :, 3] + k * hb
    ix = np.clip(np.minimum(ax2, bx2) - np.maximum(ax1, bx1), 0.0, None)
    iy = np.clip(np.minimum(ay2, by2) - np.maximum(ay1, by1), 0.0, None)
    inter = ix * iy
    area_a = (ax2 - ax1) * (ay2 - ay1)
    area_b = (bx2 - bx1) * (by2 - by1)
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def _boxes_of(X: np.ndarray) -> np.ndarray:
    """Boxes x1,y1,x2,y2 (T,4) of filter states (T,8); sizes below 1 px count as 1 px (as ``_TrackState.box``)."""
    if len(X) == 0:
        return np.zeros((0, 4))
    cx, cy = X[:, 0], X[:, 1]
    w, h = np.maximum(X[:, 2], 1.0), np.maximum(X[:, 3], 1.0)
    return np.column_stack([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])


class _OldTracker(Tracker):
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
        for s in self._tracks:
            s.age += 1
            s.time_since_update += steps
            s.det_index = None
            s.contour = None

        n_trk = len(self._tracks)
        trk_boxes = _boxes_of(X)
        iou = None  # the plain IoU, only where a pass needs it (entry by entry the same numbers)
        if c.buffer > 0 or c.coast_buffer_growth > 0:
            tsu = np.array([s.time_since_update for s in self._tracks], dtype=float)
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
        X[:, 6] = np.where(X[:, 2] + steps * X[:, 6] <= 1.0, 0.0, X[:, 6])
        X[:, 7] = np.where(X[:, 3] + steps * X[:, 7] <= 1.0, 0.0, X[:, 7])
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
        z = np.column_stack(
            [
                (boxes[:, 0] + boxes[:, 2]) / 2.0,
                (boxes[:, 1] + boxes[:, 3]) / 2.0,
                boxes[:, 2] - boxes[:, 0],
                boxes[:, 3] - boxes[:, 1],
            ]
        )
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


class _OldKinematics(RoadKinematics):
    def predict(
        self, horizons: Sequence[float] | np.ndarray, ids: np.ndarray | Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted centre mean (N,H,2) and covariance (N,H,2,2) at ``t_now + h`` for each horizon h.

        ``t_now`` is the time of the latest update; a vehicle last seen earlier (coasting) is
        predicted over the longer interval from its own last observation.
        """
        h = np.asarray(horizons, dtype=float).reshape(-1)
        if h.size == 0 or not np.isfinite(h).all() or (h < 0).any():
            raise ValueError(f"RoadKinematics.predict: horizons must be finite seconds >= 0, got {horizons!r}")
        ids_a = self._last_ids if ids is None else self._check_ids(ids)
        slots = self._lookup(ids_a)
        n, nh = slots.size, h.size
        if n == 0:
            return np.zeros((0, nh, 2)), np.zeros((0, nh, 2, 2))
        t_now = self._t_now if self._t_now is not None else 0.0
        age = t_now - self._t[slots]  # (N,) time since each vehicle's last observation
        if self.config.model == "smooth":
            return self._smooth_predict(slots, age[:, None] + h[None, :])
        if not self._imm:
            mean, cov = self._mode_predict(age, h, self._x[slots][None], self._P[slots][None])
            return mean[0], cov[0]
        # IMM: moment-matched mixture of the two modes' predictions (mode probabilities held).
        first = self._n[slots] < 2  # one observation: the combined prior is the whole story
        xj = self._xm[slots].swapaxes(0, 1)
        Pj = self._Pm[slots].swapaxes(0, 1)
        mu = self._mu[slots]
        if np.any(first):
            xj = np.where(first[None, :, None], self._x[slots][None], xj)
            Pj = np.where(first[None, :, None, None], self._P[slots][None], Pj)
            mu = np.where(first[:, None], np.array([1.0, 0.0]), mu)
        (m0, m1), (c0, c1) = self._mode_predict(age, h, xj, Pj)
        # The sums over the two modes, in the order the (N,H,2,...) sums over the mode axis take.
        mu0, mu1 = mu[:, 0, None, None], mu[:, 1, None, None]
        mean = mu0 * m0 + mu1 * m1
        d0, d1 = m0 - mean, m1 - mean
        cov = mu0[..., None] * (c0 + d0[..., :, None] * d0[..., None, :]) + mu1[..., None] * (
            c1 + d1[..., :, None] * d1[..., None, :]
        )
        return mean, _sym(cov)

    def _mode_predict(
        self, age: np.ndarray, h: np.ndarray, xj: np.ndarray, Pj: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted centre means (J,N,H,2) and covariances (J,N,H,2,2) of the J mode states xj, Pj.

        The numbers of `_gauss_predict` at the effective horizons ``age[:, None] + h``.  When every
        vehicle was seen at the same time (the usual frame) they share one set of horizons: the
        position rows of F of all modes and horizons are stacked into one (J*2H,S) matrix and each
        product of ``F P Fᵀ`` is one matrix product for all vehicles and modes (the wanted 2x2
        blocks, same mode and horizon, are on its diagonal).
        """
        J, n, S = xj.shape
        nh = h.size
        if (age == age[0]).all():
            F, Q = _mode_mats(age[0] + h, self.config)  # (H,J,S,S)
            Fp = F[:, :, :2, :].transpose(1, 0, 2, 3)  # (J,H,2,S)
            mean = _dot_last(Fp[:, None] * xj[:, :, None, None, :])
            G = _sandwich(Fp.reshape(J, 2 * nh, S), Pj).reshape(J, n, nh, 2, nh, 2)
            hh = np.arange(nh)
            cov = G[:, :, hh, :, hh, :].transpose(1, 2, 0, 3, 4)  # same horizon: (J,N,H,2,2)
            # (since frozen: braking constant-acceleration modes stop at rest, `RoadKinematics._rest`)
            mean = self._rest(xj, np.broadcast_to(age[0] + h, (n, nh)), mean)
            return mean, _sym(cov + Q[:, :, :2, :2].transpose(1, 0, 2, 3)[:, None])
        u, inv = _unique_steps((age[:, None] + h[None, :]).reshape(-1), nh)
        F, Q = _mode_mats(u, self.config)
        F, Q = F[inv], Q[inv]  # (N*H,J,S,S)
        Fp = F[:, :, :2, :].transpose(1, 0, 2, 3).reshape(J, n, nh, 2, S)
        mean = _dot_last(Fp * xj[:, :, None, None, :])
        Fv = Fp.reshape(J, n, 2 * nh, S)
        B = ((Fv @ Pj) @ np.swapaxes(Fv, -1, -2)).reshape(J, n, nh, 2, nh, 2)
        hh = np.arange(nh)
        cov = B[:, :, hh, :, hh, :].transpose(1, 2, 0, 3, 4)  # (J,N,H,2,2)
        mean = self._rest(xj, age[:, None] + h[None, :], mean)  # (since frozen, as above)
        return mean, _sym(cov + Q[:, :, :2, :2].transpose(1, 0, 2, 3).reshape(J, n, nh, 2, 2))

    def _imm_step(self, slots: np.ndarray, dt: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        """One interacting-multiple-model cycle (mixing, two Kalman steps, mode update, merge)."""
        c = self.config
        n = slots.size
        stay0 = np.exp(-dt / c.imm_steady_time_s)
        stay1 = np.exp(-dt / c.imm_maneuver_time_s)
        Pi = np.empty((n, 2, 2))  # Pi[i, j] = P(mode j now | mode i before)
        Pi[:, 0, 0], Pi[:, 0, 1], Pi[:, 1, 0], Pi[:, 1, 1] = stay0, 1 - stay0, 1 - stay1, stay1
        mu = self._mu[slots]
        xm = self._xm[slots]
        Pm = self._Pm[slots]
        cbar = np.einsum("ni,nij->nj", mu, Pi)
        w = mu[:, :, None] * Pi / cbar[:, None, :]  # mixing weights mu_{i|j}
        x0 = np.einsum("nij,nis->njs", w, xm)
        d = xm[:, :, None, :] - x0[:, None, :, :]  # (n, i, j, S)
        P0 = np.einsum("nij,nist->njst", w, Pm) + np.einsum("nijs,nijt->njst", w[..., None] * d, d)
        # Both modes' Kalman steps in one batch (rows :n steady, n: manoeuvre): the rows are independent.
        # A single vehicle keeps one call per mode: numpy sums a multi-operand einsum in another order
        # over a length-1 batch axis than over a longer one, and the numbers must not depend on that.
        S = x0.shape[2]
        P0 = P0.swapaxes(0, 1).reshape(2 * n, S, S)
        F, FPFQ = _step_mats(dt, c, P0)
        if n > 1:
            xn, Pn, _, _, lj, d2j = _kf_step(
                x0.swapaxes(0, 1).reshape(2 * n, S),
                P0,
                F,
                None,
                np.concatenate([z, z]),
                np.concatenate([R, R]),
                c.gate_chi2,
                FPFQ,
            )
        else:
            steps = [
                _kf_step(x0[:, j], P0[j : j + 1], F[j : j + 1], None, z, R, c.gate_chi2, FPFQ[j : j + 1])
                for j in (0, 1)
            ]
            xn, Pn, _, _, lj, d2j = (np.concatenate(parts) for parts in zip(*steps, strict=True))
        L = lj.reshape(2, n).T
        L = np.exp(L - L.max(axis=1, keepdims=True))
        mu_new = cbar * L
        mu_new /= mu_new.sum(axis=1, keepdims=True)
        mu_new = np.clip(mu_new, 1e-6, 1.0)  # never lose a mode entirely
        mu_new /= mu_new.sum(axis=1, keepdims=True)
        X = xn.reshape(2, n, S).swapaxes(0, 1)
        PP = Pn.reshape(2, n, S, S).swapaxes(0, 1)
        jump = self._jumps(slots, np.minimum(d2j[:n], d2j[n:]))  # a jump only if both modes reject it
        if jump.any():
            X[jump], PP[jump] = self._anchor(X[jump], PP[jump], z[jump, None, :], R[jump, None])
        x = np.einsum("nj,njs->ns", mu_new, X)
        dx = X - x[:, None, :]
        P = np.einsum("nj,njst->nst", mu_new, PP + dx[..., :, None] * dx[..., None, :])
        self._xm[slots], self._Pm[slots], self._mu[slots] = X, PP, mu_new
        self._x[slots], self._P[slots] = x, _sym(P)

    def _state(self, slots: np.ndarray, ids: np.ndarray) -> KinematicState:
        x = self._x[slots]
        vel = x[:, 2:4].copy()
        acc = x[:, 4:6].copy() if self._S == 6 else np.zeros_like(vel)
        return KinematicState(
            ids=ids.copy(),
            pos=x[:, :2].copy(),
            vel=vel,
            acc=acc,
            speed=np.hypot(vel[:, 0], vel[:, 1]),
            pos_cov=self._P[slots, :2, :2].copy(),
            n_obs=self._n[slots].copy(),
            t=self._t[slots].copy(),
            n_steady=self._n[slots] - self._n_at_jump[slots],
        )


# ---- safety
@dataclass
class _OldVehicleBatch:
    """The vehicles of one frame, as the kinematics stage hands them on (road frame, SI units).

    ``speed`` is in m/s (``|vel|`` as the filter reports it); ``pred_mean``/``pred_cov`` are the
    predicted centre and its covariance at each of ``horizons`` seconds ahead.
    """

    ids: np.ndarray  # (N,) int
    cls: np.ndarray  # (N,) str
    pos: np.ndarray  # (N, 2) m, footprint centre
    vel: np.ndarray  # (N, 2) m/s
    acc: np.ndarray  # (N, 2) m/s²
    speed: np.ndarray  # (N,) m/s
    footprint: np.ndarray  # (N, 4, 2) m
    pred_mean: np.ndarray  # (N, H, 2) m
    pred_cov: np.ndarray  # (N, H, 2, 2) m²
    horizons: np.ndarray  # (H,) s
    n_obs: np.ndarray  # (N,) int

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        n = len(self.ids)
        self.horizons = np.asarray(self.horizons, dtype=np.float64).reshape(-1)
        h = len(self.horizons)
        self.cls = np.asarray(self.cls, dtype=str).reshape(-1) if n else np.zeros(0, dtype=str)
        expect = {
            "pos": (n, 2),
            "vel": (n, 2),
            "acc": (n, 2),
            "speed": (n,),
            "footprint": (n, 4, 2),
            "pred_mean": (n, h, 2),
            "pred_cov": (n, h, 2, 2),
            "n_obs": (n,),
        }
        for name, shape in expect.items():
            arr = np.asarray(getattr(self, name), dtype=np.int64 if name == "n_obs" else np.float64)
            if arr.size == 0 and n == 0:
                arr = arr.reshape(shape)
            if arr.shape != shape:
                raise ValueError(f"VehicleBatch.{name}: expected shape {shape} for {n} vehicles, got {arr.shape}")
            setattr(self, name, arr)
        if self.cls.shape != (n,):
            raise ValueError(f"VehicleBatch.cls: expected shape ({n},), got {self.cls.shape}")
        if len(set(self.ids.tolist())) != n:  # (np.unique's sort costs more at these sizes)
            raise ValueError("VehicleBatch.ids: ids must be unique within a frame")
        if np.any(np.diff(self.horizons) <= 0) or np.any(self.horizons <= 0):
            raise ValueError(f"VehicleBatch.horizons: expected increasing positive seconds, got {self.horizons}")
        for name in ("pos", "vel", "footprint"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"VehicleBatch.{name}: values must be finite")

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx: np.ndarray) -> _OldVehicleBatch:
        """The batch of vehicles ``idx`` (indices or a boolean mask), in that order."""
        return _OldVehicleBatch(
            ids=self.ids[idx],
            cls=self.cls[idx],
            pos=self.pos[idx],
            vel=self.vel[idx],
            acc=self.acc[idx],
            speed=self.speed[idx],
            footprint=self.footprint[idx],
            pred_mean=self.pred_mean[idx],
            pred_cov=self.pred_cov[idx],
            horizons=self.horizons,
            n_obs=self.n_obs[idx],
        )

    @classmethod
    def from_kinematics(
        cls,
        ids: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        footprint: np.ndarray,
        horizons: np.ndarray = (0.12, 0.24, 0.5, 1.0, 1.5, 2.0),
        sigma0_m: float = 0.1,
        sigma_rate_mps: float = 0.3,
        n_obs: int | np.ndarray = 25,
        classes: np.ndarray | None = None,
        acc: np.ndarray | None = None,
    ) -> _OldVehicleBatch:
        """A batch with exact kinematic predictions and an isotropic sigma ``sigma0 + rate·h``.

        Constant velocity, or constant acceleration when ``acc`` is given (a braking vehicle
        stops rather than reverses).  For tests, benchmarks and replaying ground-truth
        trajectories (the synthetic world).
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = len(ids)
        pos = np.asarray(pos, dtype=np.float64).reshape(n, 2)
        vel = np.asarray(vel, dtype=np.float64).reshape(n, 2)
        a = np.zeros((n, 2)) if acc is None else np.asarray(acc, dtype=np.float64).reshape(n, 2)
        hz = np.asarray(horizons, dtype=np.float64).reshape(-1)
        # Braking (a against v) ends at standstill: t_stop = |v|² / (-a·v).
        av = np.einsum("nk,nk->n", a, vel)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_stop = np.where(av < 0, np.einsum("nk,nk->n", vel, vel) / -av, np.inf)
        h = np.minimum(hz[None, :], t_stop[:, None])[..., None]  # (N, H, 1)
        mean = pos[:, None, :] + vel[:, None, :] * h + 0.5 * a[:, None, :] * h**2
        sig = sigma0_m + sigma_rate_mps * hz
        cov = np.zeros((n, len(hz), 2, 2))
        cov[..., 0, 0] = sig**2
        cov[..., 1, 1] = sig**2
        return cls(
            ids=ids,
            cls=np.array(["car"] * n) if classes is None else np.asarray(classes, dtype=str),
            pos=pos,
            vel=vel,
            acc=a,
            speed=np.linalg.norm(vel, axis=1),
            footprint=footprint,
            pred_mean=mean,
            pred_cov=cov,
            horizons=hz,
            n_obs=np.broadcast_to(np.asarray(n_obs), (n,)).copy(),
        )


def _old_batch_from_state(
    kin: RoadKinematics,
    ids: np.ndarray | Sequence[int],
    footprint_rel: np.ndarray,
    classes: np.ndarray | Sequence[str],
    horizons: np.ndarray | Sequence[float],
    min_obs: int = 0,
) -> _OldVehicleBatch:
    """The frame's batch of vehicles ``ids`` with at least ``min_obs`` fixes: one state, one prediction call.

    ``footprint_rel`` (N, 4, 2) are the footprints relative to their centres, ``classes`` (N,) the
    class names.  Horizon 0 is predicted along with ``horizons``: a coasting vehicle then stands
    where the filter expects it now, not where it was last seen, and its footprint is placed there.
    """
    ids_a = np.asarray(ids, dtype=np.int64).reshape(-1)
    hz = np.asarray(horizons, dtype=np.float64).reshape(-1)
    n = len(ids_a)
    rel = np.asarray(footprint_rel, dtype=np.float64)
    if rel.size == 0:
        rel = rel.reshape(0, 4, 2)
    if rel.shape != (n, 4, 2):
        raise ValueError(f"batch_from_state: footprint_rel must have shape ({n}, 4, 2) for {n} ids, got {rel.shape}")
    cls = np.asarray(classes, dtype=str).reshape(-1)
    st = kin.state(ids_a) if n else None
    keep = st.n_obs >= min_obs if st is not None else np.zeros(0, dtype=bool)
    ids_a, rel, cls = ids_a[keep], rel[keep], cls[keep]
    if st is None or len(ids_a) == 0:
        return _OldVehicleBatch(
            ids=ids_a,
            cls=np.zeros(0, dtype=str),
            pos=np.zeros((0, 2)),
            vel=np.zeros((0, 2)),
            acc=np.zeros((0, 2)),
            speed=np.zeros(0),
            footprint=np.zeros((0, 4, 2)),
            pred_mean=np.zeros((0, len(hz), 2)),
            pred_cov=np.zeros((0, len(hz), 2, 2)),
            horizons=hz,
            n_obs=np.zeros(0, dtype=np.int64),
        )
    mean, cov = kin.predict(np.concatenate([[0.0], hz]), ids_a)
    pos = mean[:, 0, :]
    return _OldVehicleBatch(
        ids=ids_a,
        cls=cls,
        pos=pos,
        vel=st.vel[keep],
        acc=st.acc[keep],
        speed=st.speed[keep],
        footprint=rel + pos[:, None, :],
        pred_mean=mean[:, 1:],
        pred_cov=cov[:, 1:],
        horizons=hz,
        # what the safety measures may trust: fixes since the track last jumped onto another blob
        n_obs=st.n_steady[keep],
    )


# ---------------------------------------------------------------------------- comparison
def _flat(o) -> list:
    if isinstance(o, (tuple, list)):
        return [type(o).__name__, len(o), *[v for item in o for v in _flat(item)]]
    if isinstance(o, dict):
        return [v for k in sorted(o) for v in [k, *_flat(o[k])]]
    if hasattr(o, "__dataclass_fields__"):
        return [v for k in o.__dataclass_fields__ for v in [k, *_flat(getattr(o, k))]]
    return [o]


def _assert_same(got, want) -> None:
    """The same structure, and every array of ``got`` bit for bit ``want``'s (dtype, shape, NaN included)."""
    a, b = _flat(got), _flat(want)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
            if x.dtype.kind == "f":  # the bits themselves: -0.0 and NaN payloads included
                assert np.array_equal(x.view(np.uint8), y.view(np.uint8)) or np.array_equal(x, y, equal_nan=True)
                np.testing.assert_array_equal(np.signbit(x), np.signbit(y))
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y or (x != x and y != y), (x, y)


def _raised(fn, *args, **kw) -> tuple[str, str] | None:
    try:
        fn(*args, **kw)
    except Exception as e:  # noqa: BLE001 - the comparison is of whatever is raised
        return type(e).__name__, str(e)
    return None


def _batch(b) -> dict:
    # (``travel`` came after the frozen implementation: the directions of standing vehicles, tested in test_safety_gaps)
    return {k: getattr(b, k) for k in VehicleBatch.__dataclass_fields__ if k != "travel"}


# ---------------------------------------------------------------------------- tracker scenes
def _trk_scene(cls: type, seed: int, cfg: dict, timestamps: bool = True, frames: int = 70, n: int = 20) -> list:
    """Vehicles entering and leaving, misses, low scores, crossing paths, false alarms, empty frames."""
    rng = np.random.default_rng(seed)
    tr = cls(TrackerConfig(**cfg))
    pos = rng.uniform(100, 1800, (n, 2))
    vel = rng.normal(0, 8, (n, 2))
    vel[:4] = [[15, 0], [-15, 0], [0, 12], [0, -12]]  # two pairs that cross each other
    pos[:4] = [[800, 500], [1100, 500], [950, 350], [950, 650]]
    size = rng.uniform(3, 200, (n, 1)) * np.array([[1.6, 1.0]])  # far (tiny) to near boxes
    born = rng.integers(0, frames // 2, n)
    born[:6] = 0
    gone = born + rng.integers(15, frames, n)
    frame = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8) if cfg.get("appearance_weight") else None
    out, t = [], 0.0
    for f in range(frames):
        dt = 0.04 * (rng.choice([1, 1, 1, 2, 3]) if timestamps else 1) * rng.uniform(0.97, 1.03)
        t += dt
        pos = pos + vel * (dt / 0.04)
        size = size * rng.uniform(0.97, 1.03, (n, 1))
        dets = []
        for i in rng.permutation(n):  # detections in any order
            if not born[i] <= f < gone[i] or f % 23 == 22:  # not in view yet / any more; a blank frame
                continue
            r = rng.random()
            if r < 0.12:
                continue  # missed: the track coasts
            score = 0.9 if r > 0.25 else float(rng.uniform(0.05, 0.5))  # low scores: the second pass
            c = pos[i] + rng.normal(0, 2, 2)
            wh = size[i] * rng.uniform(0.85, 1.15, 2)
            box = np.r_[c - wh / 2, c + wh / 2]
            dets.append(Detection(box=box, score=score, cls=str(rng.choice(["car", "car", "truck"])), contour=None))
        if rng.random() < 0.2:  # a false alarm: a tentative track that dies
            c = rng.uniform(0, 1900, 2)
            dets.append(Detection(box=np.r_[c, c + 30], score=0.95, cls="car"))
        out += [tr.update(dets, t if timestamps else None, frame=frame), list(tr.removed_ids), tr.live_tracks()]
        out.append([(s.id, s.kf.x, s.kf.P, s.hits, s.age, s.time_since_update, s.confirmed) for s in tr._tracks])
        if f == 30 and tr._tracks:  # someone else replaces a filter's state: it must be taken as it is
            tr._tracks[0].kf.x = tr._tracks[0].kf.x + 1.0
        if f == 40 and tr._tracks:
            tr.split(tr._tracks[-1].id)
    return out


@pytest.mark.parametrize(
    "cfg",
    [
        {},
        {"report_coasting": 5},
        {"buffer": 0.0, "coast_buffer_growth": 0.0},
        {"buffer": 0.0, "coast_buffer_growth": 0.3},
        {"min_hits": 1, "max_age": 3, "max_age_tentative": 2},
        {"appearance_weight": 0.3},
        {"frame_dt": 0.04, "low_score": 0.3, "new_track_score": 0.8},
    ],
)
@pytest.mark.parametrize("timestamps", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_tracker_matches_the_frozen_implementation(cfg: dict, timestamps: bool, seed: int) -> None:
    _assert_same(_trk_scene(Tracker, seed, cfg, timestamps), _trk_scene(_OldTracker, seed, cfg, timestamps))


def test_tracker_bench_traffic_matches() -> None:
    """The benchmark's traffic: 30 vehicles on four lanes, every one detected every frame."""

    def run(cls: type) -> list:
        rng = np.random.default_rng(30)
        tr = cls(TrackerConfig(report_coasting=5))
        x = rng.uniform(0, 1800, 30)
        y = np.repeat([300.0, 420.0, 560.0, 700.0], 8)[:30]
        v = rng.uniform(8, 14, 30) * np.where(np.arange(30) % 2, 1, -1)
        out = []
        for f in range(60):
            xs = x + v * f
            dets = [
                Detection(box=np.array([a - 40, b - 25, a + 40, b + 25]), score=0.9, cls="car")
                for a, b in zip(xs, y, strict=True)
                if 0 < a < 1920
            ]
            out.append(tr.update(dets, f * 0.04))
        return out

    _assert_same(run(Tracker), run(_OldTracker))


def test_box_helpers_are_unchanged() -> None:
    rng = np.random.default_rng(3)
    for n, m in ((20, 13), (1, 1), (0, 5), (5, 0), (60, 60)):
        a = rng.uniform(0, 100, (n, 4))
        a[:, 2:] = a[:, :2] + rng.uniform(0, 30, (n, 2))
        if n > 3:
            a[3, 2:] = a[3, :2]  # a degenerate box
        b = rng.uniform(0, 100, (m, 4))
        b[:, 2:] = b[:, :2] + rng.uniform(0, 30, (m, 2))
        for buf in (np.zeros(n), rng.uniform(0, 1.3, n), 0.3):
            _assert_same(trk_mod.buffered_iou(a, b, buf), buffered_iou(a, b, buf))
        X = rng.normal(50, 30, (n, 8))
        X[: n // 2, 2:4] = rng.uniform(-2, 1.5, (n // 2, 2))  # sizes below one pixel count as one
        _assert_same(trk_mod._boxes_of(X), _boxes_of(X))
    assert _raised(trk_mod.buffered_iou, a, b, np.ones(3))[0] == "ValueError"


# ---------------------------------------------------------------------------- kinematics scenes
_H = np.array([0.0, 0.12, 0.24, 0.5, 1.0, 1.5, 2.0])


def _kin_scene(cls: type, model: str, seed: int, n: int = 12, frames: int = 50, irregular: bool = True) -> list:
    """Everything ``cls`` gives over a scene: updates, states, predictions, frame batches."""
    rng = np.random.default_rng(seed)
    kin = cls(KinematicsConfig(model=model))
    build = batch_from_state if cls is RoadKinematics else _old_batch_from_state
    out = []
    pos = rng.uniform(0, 100, (n, 2))
    vel = rng.uniform(-25, 25, (n, 2))
    t = 0.0
    for f in range(frames):
        t += 0.04 * rng.uniform(0.5, 3.0) if irregular and rng.random() < 0.5 else 0.04
        pos = pos + vel * 0.04 + rng.normal(0, 0.05, (n, 2))
        seen = rng.random(n) < (0.75 if f > 3 else 1.0)  # coasting vehicles (several ages), late newcomers
        if f > 5:
            seen[: n // 4] = True
        ids = np.flatnonzero(seen) + 1
        if f % 11 == 10:
            ids = ids[:0]  # nobody measured this frame
        xy = pos[ids - 1] + rng.normal(0, 0.15, (len(ids), 2))
        if f % 17 in (9, 10, 11) and len(ids) > 2:
            xy[1] += 8.0  # a jump: gated, then re-anchored
        kind = f % 3
        if len(ids):
            if kind == 0 or model == "smooth":
                out.append(kin.update(ids, t, xy))
            elif kind == 1:
                out.append(kin.update(ids, t, xy, meas_std=rng.uniform(0.1, 0.5, len(ids))))
            else:
                a = rng.uniform(0.05, 0.4, (len(ids), 2))
                cov = np.zeros((len(ids), 2, 2))
                cov[:, 0, 0], cov[:, 1, 1] = a[:, 0] ** 2, a[:, 1] ** 2
                cov[:, 0, 1] = cov[:, 1, 0] = 0.3 * a[:, 0] * a[:, 1]
                out.append(kin.update(ids, t, xy, meas_cov=cov))
        if f == 30:
            kin.forget([2, 5])
        known = kin.ids
        out += [kin.state(known), kin.state(), kin.predict(_H), kin.predict(_H[1:], known)]
        out += [kin.predict(np.array([0.5]), known), kin.predict([0.0, 0.3], known[::-1])]
        if len(known):
            out.append(kin.predict(_H, known[:1]))
            rel = rng.normal(0, 2, (len(known), 4, 2))
            cls_names = rng.choice(["car", "truck", "bus"], len(known))
            for min_obs in (0, 3, 10**6):
                out.append(_batch(build(kin, known, rel, cls_names, _H[1:], min_obs=min_obs)))
        out.append(_batch(build(kin, known[:0], np.zeros((0, 4, 2)), [], _H[1:])))
    out.append((kin._x, kin._P, kin._n, kin._t, kin._out, kin._n_at_jump))
    if model == "imm":
        out.append((kin._xm, kin._Pm, kin._mu))
    return out


@pytest.mark.parametrize("model", ["imm", "cv", "ca", "smooth"])
@pytest.mark.parametrize(
    "scene",
    [{}, {"irregular": False}, {"n": 1, "seed": 3}, {"n": 2, "seed": 1}, {"n": 40, "frames": 25, "seed": 2}],
)
def test_kinematics_match_the_frozen_implementation(model: str, scene: dict) -> None:
    kw = {"seed": 0, **scene}
    _assert_same(_kin_scene(RoadKinematics, model, **kw), _kin_scene(_OldKinematics, model, **kw))


# ---------------------------------------------------------------------------- batches and their errors
def _kin_pair(n: int = 8) -> tuple[RoadKinematics, _OldKinematics]:
    rng = np.random.default_rng(9)
    pair = (RoadKinematics(), _OldKinematics())
    for f in range(6):
        xy = rng.uniform(0, 50, (n, 2))
        for k in pair:
            k.update(np.arange(1, n + 1) if f < 5 else np.arange(1, n), f * 0.04, xy if f < 5 else xy[1:])
    return pair


def test_batch_errors_are_unchanged() -> None:
    new, old = _kin_pair()
    ids = np.arange(1, 9)
    rel = np.zeros((8, 4, 2))
    cls_names = ["car"] * 8
    nan_rel = rel.copy()
    nan_rel[3, 2, 1] = np.nan
    cases = [
        (ids, rel, cls_names, _H[1:], {}),
        (np.r_[ids, 99], np.zeros((9, 4, 2)), cls_names + ["car"], _H[1:], {}),  # an unknown id
        (ids, rel[:7], cls_names, _H[1:], {}),  # footprints of another count
        (np.r_[ids, 3], np.zeros((9, 4, 2)), cls_names + ["car"], _H[1:], {}),  # a repeated id
        (ids, rel, cls_names, np.array([0.5, 0.5, 1.0]), {}),  # not increasing
        (ids, rel, cls_names, np.array([-0.5, 1.0]), {}),  # negative
        (ids, rel, cls_names, np.array([0.5, np.nan, 1.0]), {}),  # NaN (passes, as before)
        (ids, rel, cls_names, np.array([0.5, np.inf]), {}),  # inf
        (ids, rel, cls_names, np.zeros(0), {}),  # no horizons
        (ids, nan_rel, cls_names, _H[1:], {}),  # a non-finite footprint
        (ids, rel, cls_names, _H[1:], {"min_obs": 6}),  # a vehicle left out
        (ids[:0], rel[:0], [], _H[1:], {}),
        (ids.reshape(2, 4), rel, np.array(cls_names).reshape(4, 2), _H[1:], {}),
    ]
    # Deliberate changes since the frozen copy: a class list of another count is refused in words
    # (it was an IndexError from the boolean mask, whatever the horizons), and bad horizons are
    # refused by the kinematics' check even when no vehicle has the fixes asked for.
    for c, h in ((cls_names[:5], _H[1:]), (cls_names[:5], -_H[1:])):
        assert _raised(_old_batch_from_state, old, ids, rel, c, h)[0] == "IndexError"
        with pytest.raises(ValueError, match="classes must name the 8 ids' classes, got 5 names"):
            batch_from_state(new, ids, rel, c, h)
    assert _raised(_old_batch_from_state, old, ids[:0], rel[:0], ["car"], _H[1:]) is None  # (it was let through)
    with pytest.raises(ValueError, match="classes must name the 0 ids' classes, got 1 names"):
        batch_from_state(new, ids[:0], rel[:0], ["car"], _H[1:])
    # as when vehicles are kept: horizon 0 is checked with the rest
    nobody = _raised(batch_from_state, new, ids, rel, cls_names, -_H[1:], min_obs=10**6)
    assert nobody == _raised(new.predict, np.concatenate([[0.0], -_H[1:]]))
    for a, r, c, h, kw in cases:
        got, want = (
            _raised(batch_from_state, new, a, r, c, h, **kw),
            _raised(_old_batch_from_state, old, a, r, c, h, **kw),
        )
        assert got == want, (got, want)
        if got is None:
            _assert_same(
                _batch(batch_from_state(new, a, r, c, h, **kw)), _batch(_old_batch_from_state(old, a, r, c, h, **kw))
            )
    # A state gone non-finite (absurd fixes): the same checks, in the same order, find it.
    for broken in ("_x", "_xm"):
        for k in (new, old):
            if broken == "_x":
                k._x[k._slot[4], 2] = np.inf  # a velocity
            else:
                k._xm[k._slot[5], :, 0] = np.nan  # both modes' positions: the predicted centre
        got, want = (
            _raised(batch_from_state, new, ids, rel, cls_names, _H[1:]),
            _raised(_old_batch_from_state, old, ids, rel, cls_names, _H[1:]),
        )
        assert got == want and got is not None and got[0] == "ValueError", (got, want)


def test_batch_constructor_and_take_are_unchanged() -> None:
    rng = np.random.default_rng(4)
    n, h = 7, len(_H) - 1
    fields = {
        "ids": np.arange(10, 10 + n),
        "cls": rng.choice(["car", "truck"], n),
        "pos": rng.normal(size=(n, 2)),
        "vel": rng.normal(size=(n, 2)),
        "acc": rng.normal(size=(n, 2)),
        "speed": rng.uniform(0, 30, n),
        "footprint": rng.normal(size=(n, 4, 2)),
        "pred_mean": rng.normal(size=(n, h, 2)),
        "pred_cov": rng.normal(size=(n, h, 2, 2)),
        "horizons": _H[1:],
        "n_obs": rng.integers(0, 40, n),
    }
    bad = [
        {},
        {"horizons": [0.5, 0.4]},
        {"horizons": [0.0, 0.4]},
        {"horizons": [np.nan, 0.4]},
        {"horizons": [0.4]},
        {"ids": np.r_[10, 10, np.arange(12, 17)]},
        {"pos": np.full((n, 2), np.inf)},
        {"vel": np.full((n, 2), np.nan)},
        {"footprint": np.full((n, 4, 2), np.nan)},
        {"pos": np.zeros((n, 3))},
        {"cls": ["car"]},
        {"ids": [], "cls": [], "pos": [], "vel": [], "acc": [], "speed": [], "footprint": [], "pred_mean": []}
        | {"pred_cov": [], "n_obs": []},
    ]
    for change in bad:
        f = {**fields, **change}
        got, want = _raised(VehicleBatch, **f), _raised(_OldVehicleBatch, **f)
        assert got == want, (change, got, want)
        if got is None:
            _assert_same(_batch(VehicleBatch(**f)), _batch(_OldVehicleBatch(**f)))
    new, old = VehicleBatch(**fields), _OldVehicleBatch(**fields)
    mask = rng.random(n) < 0.5
    for idx in (
        mask,
        ~mask,
        np.ones(n, dtype=bool),
        np.zeros(n, dtype=bool),
        np.array([3, 1, 0]),
        np.array([3, 1, 3]),  # repeated: ids no longer unique
        np.array([-1, 2], dtype=np.int32),
        np.array([2, 4], dtype=np.uint8),
        np.array([9]),  # out of range
        np.ones(n + 1, dtype=bool),  # a mask of another length
        np.array([[0, 1]]),
        np.array([], dtype=int),
        [0, 2],
        [True] * n,
        slice(1, 4),
        3,
    ):
        got, want = _raised(new.take, idx), _raised(old.take, idx)
        assert got == want, (idx, got, want)
        if got is None:
            _assert_same(_batch(new.take(idx)), _batch(old.take(idx)))
    empty = VehicleBatch(**{**fields, **bad[-1]})
    for idx in (np.zeros(0, dtype=bool), np.zeros(0, dtype=int)):
        _assert_same(_batch(empty.take(idx)), _batch(_OldVehicleBatch(**{**fields, **bad[-1]}).take(idx)))
