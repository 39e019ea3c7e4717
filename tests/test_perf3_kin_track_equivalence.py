"""The cheaper per-frame tracker and kinematics give the numbers of the implementation they replaced.

`Tracker.update` (stacked filter states kept between frames, the plain IoU only where a pass needs
it, ...) and `RoadKinematics.update` / `predict` / `state` (F and Q of a frame's shared step and
horizons from precomputed tables, ``F P Fᵀ`` of all vehicles and modes in two matrix products,
einsum's tiny dot products as whole-array sums, ...) were rewritten to cost less per frame.  The
replaced implementation is kept below, frozen, as the reference; scripted scenes (irregular
timestamps, coasting and new vehicles, jumps and outliers, per-fix noise, every model) are run
through both.

Where the platform's einsum and BLAS sum the way the rewrite relies on (probed below: the case on
x86-64 with OpenBLAS) the numbers must be identical, bit for bit; elsewhere the rewrite may round
differently in the last place, and they must agree to 1e-12 of each array's scale.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from kin_reference import _full_mats, _model_mats, _unique_mats

import service.kinematics as kin_mod
import service.tracking as trk_mod
from service.kinematics import (
    KinematicsConfig,
    KinematicState,
    RoadKinematics,
    _check_cov,
    _sym,
    _unique_steps,
)
from service.tracking import (
    Tracker,
    TrackerConfig,
    _boxes_of,
    _hist_distance,
    _TrackState,
    box_histogram,
    iou_matrix,
)
from service.types import Detection, Track

# ---------------------------------------------------------------------------- the frozen reference
# The implementation before the rewrite (same maths, per-matrix products and einsums), verbatim
# but for the class names: a subclass overrides exactly the methods that were rewritten.
_MATS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


# ---- kinematics, module level
def _imm_mats(dt: np.ndarray, cfg: KinematicsConfig, period: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """F, Q (2M,S,S) of the IMM's two modes, steady CV (rows :M) then manoeuvre CA (rows M:), for steps dt (M,)."""
    u, inv = _unique_steps(np.asarray(dt, dtype=float).reshape(-1), period)
    quiet, jerk = cfg.imm_densities()
    key = ("imm", quiet.tobytes(), jerk.tobytes(), u.tobytes())
    mats = _MATS.get(key)
    if mats is None:  # both modes' matrices of the distinct steps, stacked
        F0, Q0, _ = _unique_mats(u, 2, quiet, cv6=True)
        F1, Q1, _ = _unique_mats(u, 3, jerk)
        mats = (np.concatenate([F0, F1]), np.concatenate([Q0, Q1]))
        if len(_MATS) >= 256:
            _MATS.clear()
        _MATS[key] = mats
    both = np.concatenate([inv, inv + len(u)])
    return mats[0][both], mats[1][both]


def _inv2(S: np.ndarray) -> np.ndarray:
    """Inverse of a stack of 2x2 matrices (closed form: faster than np.linalg.inv for tiny ones)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(S)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def _kf_step(
    x: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    gate_chi2: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predict with F, Q then update with position z, for a batch.

    Returns x, P, x_pred, P_pred, the log-likelihood of each measurement (N,) and its squared
    Mahalanobis distance before any down-weighting (N,).
    """
    xp = np.einsum("nij,nj->ni", F, x)
    Pp = _sym(F @ P @ np.swapaxes(F, -1, -2) + Q)
    y = z - xp[:, :2]
    S = Pp[:, :2, :2] + R
    Si = _inv2(S)
    d2 = np.einsum("ni,nij,nj->n", y, Si, y)
    d2_raw = d2
    if np.isfinite(gate_chi2):
        scale = np.maximum(1.0, d2 / gate_chi2)
        if np.any(scale > 1.0):
            # Inflate R so that the outlier sits on the gate: a Huber-like bounded influence.
            S = Pp[:, :2, :2] + R * scale[:, None, None]
            Si = _inv2(S)
            d2 = np.einsum("ni,nij,nj->n", y, Si, y)
    K = Pp[:, :, :2] @ Si
    xn = xp + np.einsum("nij,nj->ni", K, y)
    Pn = _sym(Pp - K @ S @ np.swapaxes(K, -1, -2))
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    loglik = -0.5 * (d2 + np.log(det)) - np.log(2 * np.pi)
    return xn, Pn, xp, Pp, loglik, d2_raw


class _OldKinematics(RoadKinematics):
    def update(
        self,
        ids: np.ndarray | Sequence[int],
        t: float,
        xy: np.ndarray,
        meas_std: np.ndarray | None = None,
        meas_cov: np.ndarray | None = None,
    ) -> KinematicState:
        """Add one frame's road positions ``xy`` (N,2) m of vehicles ``ids`` (N,) seen at time ``t`` s.

        ``meas_std`` optionally gives each measurement's noise, (N,) along-road std or (N,2)
        along/across, in metres (e.g. larger far from the camera, where a pixel covers more
        road); by default the configured stds apply.  ``meas_cov`` (N,2,2) m² instead gives full
        covariances, for fixes that measure one direction far better than the other (a vehicle
        in a merged blob).  Returns the states of ``ids``, same order.
        """
        ids_a, xy_a, t = self._check_update(ids, t, xy)
        R = self._meas_cov(meas_std, len(ids_a)) if meas_cov is None else _check_cov(meas_cov, len(ids_a))
        self._t_now = t if self._t_now is None else max(self._t_now, t)
        self._expire(t)
        slots, new = self._slots_for(ids_a)
        old = ~new
        if np.any(new):
            self._init(slots[new], xy_a[new], R[new], t)
        if np.any(old):
            so = slots[old]
            dt = t - self._t[so]
            if np.any(dt <= 0):
                bad = ids_a[old][dt <= 0]
                raise ValueError(
                    f"RoadKinematics.update: time t={t} is not after the last observation of vehicle(s) "
                    f"{bad.tolist()}; observations of a vehicle must have increasing timestamps"
                )
            if self.config.model == "smooth":
                self._smooth_step(so, dt, xy_a[old])
            else:
                second = self._n[so] == 1
                if np.any(second):
                    self._two_point_init(so[second], dt[second], xy_a[old][second], R[old][second])
                rest = ~second
                if np.any(rest):
                    sr = so[rest]
                    if self._imm:
                        self._imm_step(sr, dt[rest], xy_a[old][rest], R[old][rest])
                    else:
                        F, Q = _model_mats(dt[rest], self.config)
                        zr, Rr = xy_a[old][rest], R[old][rest]
                        xn, Pn, _, _, _, d2 = _kf_step(self._x[sr], self._P[sr], F, Q, zr, Rr, self.config.gate_chi2)
                        jump = self._jumps(sr, d2)
                        if np.any(jump):
                            xn[jump], Pn[jump] = self._anchor(xn[jump], Pn[jump], zr[jump], Rr[jump])
                        self._x[sr], self._P[sr] = xn, Pn
            self._t[so] = t
            self._dt[so] = dt
            self._n[so] += 1
        self._last_ids = ids_a
        return self._state(slots, ids_a)

    def predict(
        self, horizons: Sequence[float] | np.ndarray, ids: np.ndarray | Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted centre mean (N,H,2) and covariance (N,H,2,2) at ``t_now + h`` for each horizon h.

        ``t_now`` is the time of the latest update; a vehicle last seen earlier (coasting) is
        predicted over the longer interval from its own last observation.
        """
        h = np.asarray(horizons, dtype=float).reshape(-1)
        if h.size == 0 or not np.all(np.isfinite(h)) or np.any(h < 0):
            raise ValueError(f"RoadKinematics.predict: horizons must be finite seconds >= 0, got {horizons!r}")
        ids_a = self._last_ids if ids is None else self._check_ids(ids)
        slots = self._lookup(ids_a)
        n, nh = slots.size, h.size
        if n == 0:
            return np.zeros((0, nh, 2)), np.zeros((0, nh, 2, 2))
        t_now = self._t_now if self._t_now is not None else 0.0
        he = (t_now - self._t[slots])[:, None] + h[None, :]  # (N,H) effective horizons
        if self.config.model == "smooth":
            return self._smooth_predict(slots, he)
        if not self._imm:
            F, Q = _full_mats(he.reshape(-1), self.config.order, self.config.process_density(), period=nh)
            mean, cov = self._gauss_predict(self._x[slots], self._P[slots], F, Q, n, nh)
            # (since frozen: braking constant-acceleration modes stop at rest, `RoadKinematics._rest`)
            return self._rest(self._x[slots][None], he, mean[None])[0], cov
        # IMM: moment-matched mixture of the two modes' predictions (mode probabilities held).
        first = self._n[slots] < 2  # one observation: the combined prior is the whole story
        # Both modes in one batch (rows :n steady, n: manoeuvre): the rows are independent.
        F, Q = _imm_mats(he.reshape(-1), self.config, period=nh)
        xj = np.where(first[None, :, None], self._x[slots][None], self._xm[slots].swapaxes(0, 1))
        Pj = np.where(first[None, :, None, None], self._P[slots][None], self._Pm[slots].swapaxes(0, 1))
        S = xj.shape[2]
        if n > 1:
            m_j, c_j = self._gauss_predict(xj.reshape(2 * n, S), Pj.reshape(2 * n, S, S), F, Q, 2 * n, nh)
        else:  # one call per mode for a single vehicle (see `_imm_step`)
            parts = [
                self._gauss_predict(xj[j], Pj[j], F[j * nh : (j + 1) * nh], Q[j * nh : (j + 1) * nh], 1, nh)
                for j in (0, 1)
            ]
            m_j, c_j = np.concatenate([m for m, _ in parts]), np.concatenate([cv for _, cv in parts])
        m_j = self._rest(xj, he, m_j.reshape(2, n, nh, 2)).reshape(2 * n, nh, 2)  # (since frozen, as above)
        mu = np.where(first[:, None], np.array([1.0, 0.0]), self._mu[slots])[:, None, :, None]  # (N,1,2,1)
        M = m_j.reshape(2, n, nh, 2).transpose(1, 2, 0, 3)  # (N,H,2modes,2)
        mean = (mu * M).sum(2)
        d = M - mean[:, :, None, :]
        C = c_j.reshape(2, n, nh, 2, 2).transpose(1, 2, 0, 3, 4)
        cov = (mu[..., None] * (C + d[..., :, None] * d[..., None, :])).sum(2)
        return mean, _sym(cov)

    @staticmethod
    def _gauss_predict(
        x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray, n: int, nh: int
    ) -> tuple[np.ndarray, np.ndarray]:
        S = x.shape[1]
        Fp = F.reshape(n, nh, S, S)[:, :, :2, :]
        Qp = Q.reshape(n, nh, S, S)[:, :, :2, :2]
        mean = np.einsum("nhij,nj->nhi", Fp, x)
        cov = _sym(Fp @ P[:, None] @ np.swapaxes(Fp, -1, -2) + Qp)
        return mean, cov

    def forget(self, ids: np.ndarray | Sequence[int] | int) -> None:
        """Drop vehicles (e.g. tracks the tracker has ended).  Unknown ids are ignored."""
        for i in np.atleast_1d(np.asarray(ids, dtype=np.int64)).tolist():
            s = self._slot.pop(int(i), None)
            if s is not None:
                self._free.append(s)
        keep = np.array([i in self._slot for i in self._last_ids.tolist()], dtype=bool)
        self._last_ids = self._last_ids[keep] if keep.size else self._last_ids

    def _check_update(self, ids, t, xy) -> tuple[np.ndarray, np.ndarray, float]:
        ids_a = self._check_ids(ids)
        xy_a = np.asarray(xy, dtype=float)
        if xy_a.shape != (ids_a.size, 2):
            raise ValueError(
                f"RoadKinematics.update: xy must have shape (N, 2) = ({ids_a.size}, 2) for {ids_a.size} ids, "
                f"got {xy_a.shape}"
            )
        if not np.all(np.isfinite(xy_a)):
            bad = ids_a[~np.all(np.isfinite(xy_a), axis=1)]
            raise ValueError(
                f"RoadKinematics.update: positions must be finite metres; vehicle(s) {bad.tolist()} have NaN/inf "
                "(a point above the horizon?)"
            )
        if len(set(ids_a.tolist())) != ids_a.size:  # (np.unique's sort costs more at these sizes)
            raise ValueError(f"RoadKinematics.update: ids must be unique within a frame, got {ids_a.tolist()}")
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"RoadKinematics.update: t must be a finite time in seconds, got {t}")
        return ids_a, xy_a, t

    def _meas_cov(self, meas_std: np.ndarray | None, n: int) -> np.ndarray:
        if meas_std is None:
            var = np.broadcast_to(self.config.measurement_var(), (n, 2))
        else:
            s = np.asarray(meas_std, dtype=float)
            if s.shape == (n,):
                ratio = self.config.measurement_std_across_m / self.config.measurement_std_m
                s = np.stack([s, s * ratio], axis=1)
            if s.shape != (n, 2) or not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(
                    f"RoadKinematics.update: meas_std must be positive metres of shape ({n},) or ({n}, 2), "
                    f"got shape {s.shape}"
                )
            var = s**2
        R = np.zeros((n, 2, 2))
        R[:, 0, 0], R[:, 1, 1] = var[:, 0], var[:, 1]
        return R

    def _expire(self, t: float) -> None:
        if not self._slot:
            return
        known = np.fromiter(self._slot.keys(), dtype=np.int64, count=len(self._slot))
        slots = np.fromiter(self._slot.values(), dtype=np.int64, count=len(self._slot))
        stale = known[t - self._t[slots] > self.config.max_idle_s]
        if stale.size:
            self.forget(stale)

    def _slots_for(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        slots = np.empty(ids.size, dtype=np.int64)
        new = np.zeros(ids.size, dtype=bool)
        for k, i in enumerate(ids.tolist()):
            s = self._slot.get(i)
            if s is None:
                if not self._free:
                    cap = self._x.shape[0]
                    self._grow(cap + 1)
                    self._free.extend(range(self._x.shape[0] - 1, cap - 1, -1))
                s = self._free.pop()
                self._slot[i] = s
                new[k] = True
            slots[k] = s
        return slots, new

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
        F, Q = _imm_mats(dt, c)
        S = x0.shape[2]
        if n > 1:
            xn, Pn, _, _, lj, d2j = _kf_step(
                x0.swapaxes(0, 1).reshape(2 * n, S),
                P0.swapaxes(0, 1).reshape(2 * n, S, S),
                F,
                Q,
                np.concatenate([z, z]),
                np.concatenate([R, R]),
                c.gate_chi2,
            )
        else:
            steps = [_kf_step(x0[:, j], P0[:, j], F[j : j + 1], Q[j : j + 1], z, R, c.gate_chi2) for j in (0, 1)]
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
        if np.any(jump):
            X[jump], PP[jump] = self._anchor(X[jump], PP[jump], z[jump, None, :], R[jump, None])
        x = np.einsum("nj,njs->ns", mu_new, X)
        dx = X - x[:, None, :]
        P = np.einsum("nj,njst->nst", mu_new, PP + dx[..., :, None] * dx[..., None, :])
        self._xm[slots], self._Pm[slots], self._mu[slots] = X, PP, mu_new
        self._x[slots], self._P[slots] = x, _sym(P)


# ---- tracking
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
    return boxes + b * np.hstack([-w, -h, w, h])


def buffered_iou(a: np.ndarray, b: np.ndarray, buf: np.ndarray) -> np.ndarray:
    """IoU (N,M) of boxes ``a`` (N,4) and ``b`` (M,4), both grown by the buffer ``buf[i]`` of row i.

    Both boxes of a pair get the same buffer: growing only one would make a good match (a small
    box inside a big buffered one) score a low IoU.
    """
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    k = np.asarray(buf, dtype=float).reshape(-1, 1, 1)
    ga = buffered(a, np.asarray(buf, dtype=float).reshape(-1))[:, None, :]  # (N,1,4)
    wb = (b[:, 2] - b[:, 0])[None, :, None]
    hb = (b[:, 3] - b[:, 1])[None, :, None]
    gb = b[None, :, :] + k * np.concatenate([-wb, -hb, wb, hb], axis=2)  # (N,M,4)
    ix = np.clip(np.minimum(ga[..., 2], gb[..., 2]) - np.maximum(ga[..., 0], gb[..., 0]), 0.0, None)
    iy = np.clip(np.minimum(ga[..., 3], gb[..., 3]) - np.maximum(ga[..., 1], gb[..., 1]), 0.0, None)
    inter = ix * iy
    area_a = (ga[..., 2] - ga[..., 0]) * (ga[..., 3] - ga[..., 1])
    area_b = (gb[..., 2] - gb[..., 0]) * (gb[..., 3] - gb[..., 1])
    union = area_a + area_b - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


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
        iou = iou_matrix(trk_boxes, boxes)
        if c.buffer > 0 or c.coast_buffer_growth > 0:
            tsu = np.array([s.time_since_update for s in self._tracks], dtype=float)
            b_trk = c.buffer + np.minimum(c.coast_buffer_growth * np.maximum(tsu - steps, 0.0), 1.0)
            biou = buffered_iou(trk_boxes, boxes, b_trk)
        else:
            biou = iou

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
            sub = iou[np.ix_(cand, low)]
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
        for di in high.tolist():
            if di in used_d or scores[di] < c.start_score:
                continue
            s = self._new_track(boxes[di], detections[di])
            s.det_index = di
            if det_hists is not None:
                s.hist = det_hists[di]
            self._tracks.append(s)

        out = [s for s in self._tracks if s.confirmed and s.time_since_update <= c.report_coasting]
        out_boxes = _boxes_of(np.stack([s.kf.x for s in out])) if out else np.zeros((0, 4))
        return [self._public(s, b) for s, b in zip(out, out_boxes, strict=True)]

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
            and np.all(np.isfinite(boxes))
            and np.all((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]))
            and np.all(np.isfinite(scores))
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

    def _predict_all(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """``KalmanFilter.predict`` of every track at once; returns the stacked states (T,8), (T,8,8).

        The same maths as filterpy's ``predict(F, Q)`` per track (x = F x, P = F P Fᵀ + Q, with Q
        scaled by the box height), as batched matrix products: the per-track calls were the
        tracker's main cost.  `_store` then hands each filter its rows, once the matched ones are corrected.
        """
        if not self._tracks:
            return np.zeros((0, 8)), np.zeros((0, 8, 8))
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
        I_KH = np.broadcast_to(np.eye(8), Pk.shape).copy()
        I_KH[:, :, :4] -= K
        Pk = I_KH @ Pk @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
        X[ti], P[ti] = x, Pk

    def _store(self, X: np.ndarray, P: np.ndarray) -> None:
        """Hand each track's filter its row of the stacked states (T,8), (T,8,8)."""
        for s, x, p in zip(self._tracks, X, P, strict=True):
            kf = s.kf
            kf.x, kf.P = x, p

    def _public(self, s: _TrackState, box: np.ndarray | None = None) -> Track:
        return Track(
            id=s.id,
            box=s.box() if box is None else box,
            cls=max(s.cls_votes, key=s.cls_votes.__getitem__),  # most_common(1)'s answer, ties included
            score=s.score,
            contour=s.contour,
            hits=s.hits,
            age=s.age,
            time_since_update=s.time_since_update,
            confirmed=s.confirmed,
            extra={"det_index": s.det_index, "velocity_px": s.kf.x[4:6].copy()},
        )


# ---------------------------------------------------------------------------- comparison
def _probe_exact() -> bool:
    """Whether einsum's dot kernel and BLAS sum as the rewrite's whole-array forms assume."""
    rng = np.random.default_rng(0)
    F = rng.normal(size=(40, 7, 2, 6))
    x = rng.normal(size=(40, 6))
    if not np.array_equal(np.einsum("nhij,nj->nhi", F, x), kin_mod._dot_last(F * x[:, None, None, :])):
        return False
    Fm = rng.normal(size=(2, 14, 6))
    P = rng.normal(size=(2, 40, 6, 6))
    want = np.stack([Fm[j] @ P[j] @ Fm[j].T for j in range(2)])
    return bool(np.array_equal(kin_mod._sandwich(Fm, P), want))


EXACT = _probe_exact()


def _flat(o) -> list:
    if isinstance(o, (tuple, list)):
        return [v for item in o for v in _flat(item)]
    if isinstance(o, dict):
        return [v for k in sorted(o) for v in [k, *_flat(o[k])]]
    if hasattr(o, "__dataclass_fields__"):
        return [type(o).__name__, *[v for k in o.__dataclass_fields__ for v in _flat(getattr(o, k))]]
    return [o]


def _assert_same(got, want) -> None:
    """Every number of ``got`` is ``want``'s (see the module docstring); everything else equal."""
    a, b = _flat(got), _flat(want)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
            if EXACT or x.dtype.kind != "f":
                np.testing.assert_array_equal(x, y)
            else:
                np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y))
                scale = np.max(np.abs(y[np.isfinite(y)]), initial=0.0)
                np.testing.assert_allclose(x, y, rtol=0.0, atol=1e-12 * scale)
        else:
            assert x == y or (x != x and y != y), (x, y)


# ---------------------------------------------------------------------------- kinematics scenes
_H = np.array([0.0, 0.12, 0.24, 0.5, 1.0, 1.5, 2.0])


def _kin_scene(cls: type, model: str, seed: int, n: int = 12, frames: int = 50, **kw) -> list:
    """Everything ``cls`` returns over a scripted scene: updates, states, predictions."""
    irregular, single = kw.get("irregular", True), kw.get("single", False)
    rng = np.random.default_rng(seed)
    kin = cls(KinematicsConfig(model=model))
    out = []
    pos = rng.uniform(0, 100, (n, 2))
    vel = rng.uniform(-25, 25, (n, 2))
    t = 0.0
    for f in range(frames):
        t += 0.04 * rng.uniform(0.5, 3.0) if irregular and rng.random() < 0.5 else 0.04
        pos = pos + vel * 0.04 + rng.normal(0, 0.05, (n, 2))
        if single:
            seen = np.zeros(n, dtype=bool)
            seen[0] = True
        else:
            seen = rng.random(n) < (0.8 if f > 3 else 1.0)  # coasting vehicles, late newcomers
            if f > 5:
                seen[: n // 4] = True
        ids = np.flatnonzero(seen) + 1
        xy = pos[seen] + rng.normal(0, 0.15, (seen.sum(), 2))
        if f % 17 in (9, 10, 11) and len(ids) > 2:
            xy[1] += 8.0  # a jump: gated three times, then re-anchored
            if f % 17 == 9:
                xy[2] += np.array([0.0, 12.0])  # a one-off outlier
        kind = f % 3
        if kind == 0 or model == "smooth":
            st = kin.update(ids, t, xy)
        elif kind == 1:
            st = kin.update(ids, t, xy, meas_std=rng.uniform(0.1, 0.5, len(ids)))
        else:
            a = rng.uniform(0.05, 0.4, (len(ids), 2))
            cov = np.zeros((len(ids), 2, 2))
            cov[:, 0, 0], cov[:, 1, 1] = a[:, 0] ** 2, a[:, 1] ** 2
            cov[:, 0, 1] = cov[:, 1, 0] = 0.3 * a[:, 0] * a[:, 1]
            st = kin.update(ids, t, xy, meas_cov=cov)
        out.append(st)
        if f == 30 and not single:
            kin.forget([2, 5])
        known = kin.ids
        out += [kin.state(known), kin.state(), kin.predict(_H), kin.predict(_H[1:], known)]
        out += [kin.predict(np.array([0.5]), known), kin.predict(np.array([0.0]), known[::-1])]
        if len(known) > 1:
            out.append(kin.predict(_H, known[:1]))
    out.append((kin._x, kin._P, kin._n, kin._t, kin._out, kin._n_at_jump))
    return out


@pytest.mark.parametrize("model", ["imm", "cv", "ca", "smooth"])
@pytest.mark.parametrize(
    "scene",
    [
        {},
        {"irregular": False},  # a steady frame rate: one step and one set of horizons for all
        {"single": True},  # one vehicle (length-1 batches)
        {"n": 2, "seed": 1},
        {"n": 40, "frames": 25, "seed": 2},
    ],
)
def test_kinematics_match_the_frozen_implementation(model: str, scene: dict) -> None:
    kw = dict(scene)
    seed, n, frames = kw.pop("seed", 0), kw.pop("n", 12), kw.pop("frames", 50)
    _assert_same(
        _kin_scene(RoadKinematics, model, seed, n, frames, **kw),
        _kin_scene(_OldKinematics, model, seed, n, frames, **kw),
    )


def test_kinematics_bench_scene_matches() -> None:
    """The benchmark's traffic (30 vehicles, 25 fps, every vehicle seen every frame)."""

    def run(cls: type) -> list:
        rng = np.random.default_rng(30)
        n = 30
        speed = rng.uniform(22, 28, n) * np.where(np.arange(n) % 4 < 2, 1, -1)
        x0 = 20 + 25.0 * (np.arange(n) // 4)
        lane_y = np.array([9.3, 12.8, 17.3, 20.8])[np.arange(n) % 4]
        kin, ids, out = cls(), np.arange(1, n + 1), []
        for f in range(60):
            t = f * 0.04
            out.append(kin.update(ids, t, np.column_stack([x0 + speed * t, lane_y]) + rng.normal(0, 0.1, (n, 2))))
            out += [kin.state(ids), kin.predict(_H, ids)]
        return out

    _assert_same(run(RoadKinematics), run(_OldKinematics))


def test_offline_smoothing_is_unchanged() -> None:
    """`smooth_track` runs the online filters step by step (and `_kf_step` directly)."""
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.03, 0.1, 40))
    xy = np.column_stack([20 * t, 3 + 0.5 * np.sin(t)]) + rng.normal(0, 0.1, (40, 2))
    xy[20] += 6.0
    for model in ("imm", "cv", "ca"):
        got = kin_mod.smooth_track(t, xy, KinematicsConfig(model=model))
        kin_mod.RoadKinematics, saved = _OldKinematics, kin_mod.RoadKinematics
        kin_mod._kf_step, saved_kf = _kf_step, kin_mod._kf_step
        try:
            want = kin_mod.smooth_track(t, xy, KinematicsConfig(model=model))
        finally:
            kin_mod.RoadKinematics, kin_mod._kf_step = saved, saved_kf
        _assert_same(got, want)


def test_step_tables_are_the_per_step_matrices() -> None:
    """`_mode_mats` (precomputed tables, both IMM modes at once) gives `_unique_mats`' matrices."""
    u = np.array([0.0, 0.04, 0.0400000001, 0.12, 1.0, 2.0, 5.3])
    for model in ("imm", "cv", "ca"):
        cfg = KinematicsConfig(model=model)
        F, Q = kin_mod._mode_mats(u, cfg)
        if model == "imm":
            quiet, jerk = cfg.imm_densities()
            refs = [_unique_mats(u, 2, quiet, cv6=True)[:2], _unique_mats(u, 3, jerk)[:2]]
        else:
            refs = [_unique_mats(u, cfg.order, cfg.process_density())[:2]]
        for j, (Fr, Qr) in enumerate(refs):
            np.testing.assert_array_equal(F[:, j], Fr)
            np.testing.assert_array_equal(Q[:, j], Qr)
        Fi, Qi = kin_mod._imm_mats(np.tile(u, 3), KinematicsConfig(), period=7)
        Fo, Qo = _imm_mats(np.tile(u, 3), KinematicsConfig(), period=7)
        np.testing.assert_array_equal(Fi, Fo)
        np.testing.assert_array_equal(Qi, Qo)


# ---------------------------------------------------------------------------- tracker scenes
def _trk_scene(cls: type, seed: int, cfg: dict, timestamps: bool = True, frames: int = 60, n: int = 15) -> list:
    rng = np.random.default_rng(seed)
    tr = cls(TrackerConfig(**cfg))
    pos = rng.uniform(100, 1800, (n, 2))
    vel = rng.normal(0, 8, (n, 2))
    size = rng.uniform(10, 200, (n, 1)) * np.array([[1.6, 1.0]])
    frame = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8) if cfg.get("appearance_weight") else None
    out, t = [], 0.0
    for f in range(frames):
        dt = 0.04 * (rng.choice([1, 1, 1, 2, 3]) if timestamps else 1) * rng.uniform(0.97, 1.03)
        t += dt
        pos = pos + vel * (dt / 0.04)
        size = size * rng.uniform(0.98, 1.02, (n, 1))
        dets = []
        for i in range(n):
            r = rng.random()
            if r < 0.12:
                continue  # missed: the track coasts
            score = 0.9 if r > 0.25 else float(rng.uniform(0.1, 0.5))  # low scores: the second pass
            c = pos[i] + rng.normal(0, 2, 2)
            wh = size[i] * rng.uniform(0.9, 1.1, 2)
            box = np.r_[c - wh / 2, c + wh / 2]
            cls_name = str(rng.choice(["car", "car", "truck"]))
            dets.append(Detection(box=box, score=score, cls=cls_name, contour=box.reshape(2, 2)))
        if rng.random() < 0.2:  # a false alarm: a tentative track that dies
            c = rng.uniform(0, 1900, 2)
            dets.append(Detection(box=np.r_[c, c + 30], score=0.95, cls="car"))
        out += [tr.update(dets, t if timestamps else None, frame=frame), list(tr.removed_ids), tr.live_tracks()]
        out.append([(s.id, s.kf.x, s.kf.P, s.hits, s.age, s.time_since_update, s.confirmed) for s in tr._tracks])
        if f == 30 and tr._tracks:  # someone else replaces a filter's state: it must be taken as it is
            tr._tracks[0].kf.x = tr._tracks[0].kf.x + 1.0
    return out


@pytest.mark.parametrize(
    "cfg",
    [
        {},
        {"report_coasting": 5},
        {"buffer": 0.0, "coast_buffer_growth": 0.0},
        {"min_hits": 1, "max_age": 3},
        {"appearance_weight": 0.3},
        {"frame_dt": 0.04, "low_score": 0.3},
    ],
)
@pytest.mark.parametrize("timestamps", [True, False])
def test_tracker_matches_the_frozen_implementation(cfg: dict, timestamps: bool) -> None:
    seed = 1 if timestamps else 0
    _assert_same(_trk_scene(Tracker, seed, cfg, timestamps), _trk_scene(_OldTracker, seed, cfg, timestamps))


def test_buffered_iou_is_unchanged() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 100, (20, 4))
    a[:, 2:] = a[:, :2] + rng.uniform(0, 30, (20, 2))
    a[3, 2:] = a[3, :2]  # a degenerate box
    b = np.concatenate([a[:8] + rng.normal(0, 3, (8, 4)), rng.uniform(0, 100, (5, 4))])
    b[:, 2:] = np.maximum(b[:, 2:], b[:, :2])
    for buf in (np.zeros(20), rng.uniform(0, 1.3, 20)):
        np.testing.assert_array_equal(trk_mod.buffered_iou(a, b, buf), buffered_iou(a, b, buf))
        np.testing.assert_array_equal(trk_mod.buffered(a, buf), buffered(a, buf))
    assert trk_mod.buffered_iou(a[:0], b, np.zeros(0)).shape == (0, len(b))
    np.testing.assert_array_equal(trk_mod.buffered_iou(a, b, 0.3), buffered_iou(a, b, 0.3))  # one buffer for all
    with pytest.raises(ValueError):
        trk_mod.buffered_iou(a, b, np.ones(3))
