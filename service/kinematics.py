"""Road-plane kinematics: position, velocity, acceleration and predictions with uncertainty.

Everything is in metres and seconds on the road plane (x along the traffic, y across it, as
``service.geometry.image_to_road`` returns them) and is driven by timestamps, so a dropped
frame is simply a longer step.  All vehicles of a frame are processed in one vectorised call.

Four models, chosen by ``KinematicsConfig.model`` (``bench/kinematics.py`` compares them on
realistic noisy trajectories and on the synthetic world; ``"imm"`` wins and is the default):

``"smooth"``  the paper's method (Yu et al., AVSS 2018): the position is the measured centre,
    the raw speed is the finite difference of consecutive centres and the smoothed velocity is
    ``v_s = δ v_s,prev + (1 - δ) v_r`` (``δ = 0.86`` per 1/25 s step; for other steps
    ``δ**(dt / 0.04)`` so that the smoothing time constant stays the same in seconds).
    Prediction is linear (zero acceleration).  Its covariance is empirical: the measurement
    noise is estimated per vehicle from the one-step prediction residuals and propagated through
    the smoother's own (closed-form) noise gain, plus the lag and drift that a white-noise
    acceleration (the CV model's density) causes.
``"cv"``      a constant-velocity Kalman filter, state ``(x, y, vx, vy)``, with continuous
    white-noise acceleration whose spectral density follows Singer's model from the RMS
    acceleration of road traffic and its manoeuvre time (``q = 2 σ_a² τ``), separately along
    and across the road.
``"ca"``      a constant-acceleration Kalman filter, state ``(x, y, vx, vy, ax, ay)``, with
    white-noise jerk (``q = 2 σ_j² τ_j``).
``"imm"``     interacting multiple models (Blom & Bar-Shalom): a quiet constant-velocity mode for
    steady driving (RMS acceleration 0.25 m/s²) and a constant-acceleration mode for
    manoeuvres (RMS jerk 5 m/s³: braking at 6-9 m/s² builds up in well under a second), with
    Markov switching (10 s mean steady time, 2 s mean manoeuvre).  Steady traffic gets the
    quiet filter's low speed noise, braking gets the CA filter's fast response, and the
    prediction covariance is the moment-matched mixture of both.

The Kalman models are robust to gross outliers (a merged or broken 3D box): an innovation
whose Mahalanobis distance exceeds ``gate_chi2`` is down-weighted by inflating its
measurement covariance, instead of dragging the state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = [
    "KinematicsConfig",
    "KinematicState",
    "RoadKinematics",
    "TrackEstimate",
    "road_noise_std",
    "smooth_track",
]

ModelName = Literal["cv", "ca", "smooth", "imm"]
_MODELS = ("cv", "ca", "smooth", "imm")


@dataclass
class KinematicsConfig:
    """Kinematics knobs; the defaults come from the physics of road traffic, not from a scene."""

    model: ModelName = "imm"
    delta: float = 0.86  # the paper's smoothing factor, per step of delta_ref_dt seconds
    delta_ref_dt: float = 0.04  # the paper's step (25 fps)
    measurement_std_m: float = 0.2  # position noise along the road (3D-box footprint centre), metres
    measurement_std_across_m: float = 0.1  # position noise across the road, metres
    accel_std_along: float = 0.7  # RMS acceleration of traffic along the road, m/s^2 (CV model)
    accel_std_across: float = 0.4  # RMS lateral acceleration (lane changes), m/s^2
    maneuver_time_s: float = 2.0  # correlation time of accelerations (Singer's tau), s
    jerk_std_along: float = 1.5  # RMS jerk along the road, m/s^3 (CA model)
    jerk_std_across: float = 1.0  # RMS lateral jerk, m/s^3
    jerk_time_s: float = 0.5  # correlation time of jerk, s
    imm_quiet_accel_std_along: float = 0.25  # IMM steady mode: RMS acceleration of cruising, m/s^2
    imm_quiet_accel_std_across: float = 0.15
    imm_jerk_std_along: float = 5.0  # IMM manoeuvre mode (CA): RMS jerk of braking/accelerating, m/s^3
    imm_jerk_std_across: float = 2.0
    imm_steady_time_s: float = 10.0  # mean time a vehicle drives steadily before a manoeuvre, s
    imm_maneuver_time_s: float = 2.0  # mean duration of a manoeuvre, s
    imm_prior_maneuver: float = 0.1  # probability that a new vehicle is manoeuvring
    init_speed_std_along: float = 40.0  # prior on the speed of a new vehicle, m/s (any direction)
    init_speed_std_across: float = 5.0
    init_accel_std: float = 3.0  # prior on a new vehicle's acceleration, m/s^2 (CA model)
    gate_chi2: float = 16.0  # innovations beyond this Mahalanobis^2 are down-weighted; inf disables
    jump_frames: int = 2  # this many gated innovations in a row: the position jumped, re-anchor (0: never)
    max_idle_s: float = 5.0  # vehicles not updated for longer than this are forgotten
    # A vehicle's direction of travel: the way its velocity has carried it, over its last `travel_memory_m`
    # metres, once that is `travel_min_m` or more.  Standing, the direction of its (noise) velocity is none,
    # but it still faces the way it came; a filter's brief overshoot after an abrupt stop (a crash) moves that
    # sum by a few decimetres only.
    travel_memory_m: float = 20.0
    travel_min_m: float = 1.0

    def __post_init__(self) -> None:
        if self.model not in _MODELS:
            raise ValueError(f"KinematicsConfig.model must be one of {_MODELS}, got {self.model!r}")
        if not 0.0 <= self.delta < 1.0:
            raise ValueError(f"KinematicsConfig.delta must be in [0, 1), got {self.delta}")
        positive = (
            "delta_ref_dt",
            "measurement_std_m",
            "measurement_std_across_m",
            "accel_std_along",
            "accel_std_across",
            "maneuver_time_s",
            "jerk_std_along",
            "jerk_std_across",
            "jerk_time_s",
            "imm_quiet_accel_std_along",
            "imm_quiet_accel_std_across",
            "imm_jerk_std_along",
            "imm_jerk_std_across",
            "imm_steady_time_s",
            "imm_maneuver_time_s",
            "init_speed_std_along",
            "init_speed_std_across",
            "init_accel_std",
            "gate_chi2",
            "max_idle_s",
        )
        for name in positive:
            v = float(getattr(self, name))
            if not v > 0 or np.isnan(v):
                raise ValueError(f"KinematicsConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if not isinstance(self.jump_frames, int) or self.jump_frames < 0:
            raise ValueError(f"KinematicsConfig.jump_frames must be an integer >= 0, got {self.jump_frames!r}")
        if not 0.0 < self.imm_prior_maneuver < 1.0:
            raise ValueError(f"KinematicsConfig.imm_prior_maneuver must be in (0, 1), got {self.imm_prior_maneuver}")

    @property
    def order(self) -> int:
        """Derivatives per axis in the state (2: position+velocity, 3: +acceleration)."""
        return 3 if self.model in ("ca", "imm") else 2

    def accel_density(self) -> np.ndarray:
        """CV white-acceleration spectral density (along, across), m^2/s^3: Singer's q = 2 σ_a² τ."""
        return 2.0 * np.array([self.accel_std_along, self.accel_std_across]) ** 2 * self.maneuver_time_s

    def jerk_density(self) -> np.ndarray:
        """CA white-jerk spectral density (along, across), m^2/s^5."""
        return 2.0 * np.array([self.jerk_std_along, self.jerk_std_across]) ** 2 * self.jerk_time_s

    def process_density(self) -> np.ndarray:
        """White-noise spectral density per axis of the single Kalman model (cv, ca)."""
        return self.jerk_density() if self.model == "ca" else self.accel_density()

    def imm_densities(self) -> tuple[np.ndarray, np.ndarray]:
        """(steady CV white-acceleration density, manoeuvre CA white-jerk density) of the IMM."""
        quiet = 2.0 * np.array([self.imm_quiet_accel_std_along, self.imm_quiet_accel_std_across]) ** 2
        quiet = quiet * self.maneuver_time_s
        jerk = 2.0 * np.array([self.imm_jerk_std_along, self.imm_jerk_std_across]) ** 2 * self.jerk_time_s
        return quiet, jerk

    def measurement_var(self) -> np.ndarray:
        return np.array([self.measurement_std_m, self.measurement_std_across_m]) ** 2


@dataclass
class KinematicState:
    """States of N vehicles, in the order they were asked for."""

    ids: np.ndarray  # (N,) int64
    pos: np.ndarray  # (N, 2) metres
    vel: np.ndarray  # (N, 2) m/s
    acc: np.ndarray  # (N, 2) m/s^2 (zero for the models that assume none)
    speed: np.ndarray  # (N,) m/s
    pos_cov: np.ndarray  # (N, 2, 2) m^2
    n_obs: np.ndarray  # (N,) observations so far (velocity is meaningless while n_obs < 2)
    t: np.ndarray  # (N,) time of each vehicle's last observation, s
    # (N,) observations since the position last jumped (re-anchored: the track took over another
    # blob); what the motion estimate rests on for this object.  Equals n_obs without jumps.
    n_steady: np.ndarray

    @property
    def speed_kmh(self) -> np.ndarray:
        return self.speed * 3.6


@dataclass
class FrameMotion:
    """`RoadKinematics.frame_motion`: of the N vehicles asked for, the K kept ones' motion."""

    keep: np.ndarray  # (N,) bool: which of the asked vehicles have the fixes asked for
    vel: np.ndarray  # (K, 2) m/s
    acc: np.ndarray  # (K, 2) m/s^2 (zero for the models that assume none)
    speed: np.ndarray  # (K,) m/s
    n_steady: np.ndarray  # (K,) observations since the position last jumped (as in KinematicState)
    mean: np.ndarray  # (K, H, 2) predicted centres at the horizons asked for
    cov: np.ndarray  # (K, H, 2, 2) their covariances
    travel: np.ndarray  # (K, 2) unit direction of its last travel_memory_m (zero: under travel_min_m)


@dataclass
class TrackEstimate:
    """Per-time-step estimates for one recorded track (``smooth_track``)."""

    t: np.ndarray  # (T,)
    pos: np.ndarray  # (T, 2)
    vel: np.ndarray  # (T, 2)
    acc: np.ndarray  # (T, 2)
    speed: np.ndarray  # (T,)
    pos_cov: np.ndarray  # (T, 2, 2)
    vel_cov: np.ndarray  # (T, 2, 2)

    @property
    def speed_kmh(self) -> np.ndarray:
        return self.speed * 3.6


# ---------------------------------------------------------------------------- batched maths
def _templates(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exponent and coefficient tables of F and Q for ``order`` derivatives per axis (cached).

    State (x, y, vx, vy[, ax, ay]); per axis, with k derivatives (0 = position):
    ``F[i, j] = dt^(j-i) / (j-i)!`` and ``Q[i, j] = q dt^(2k-1-i-j) / ((k-1-i)! (k-1-j)! (2k-1-i-j))``,
    the exact discretisation of white noise on the k-th derivative: ``F = dt^eF * cF`` and
    ``Q = dt^eQ * cQ * q[axis]``.
    """
    if order in _TEMPLATES:
        return _TEMPLATES[order]
    k, S = order, 2 * order
    fact = (1.0, 1.0, 2.0)
    eF, cF = np.zeros((S, S)), np.zeros((S, S))
    eQ, cQ, axis = np.zeros((S, S)), np.zeros((S, S)), np.full((S, S), -1)
    for i in range(k):
        for j in range(k):
            for a in range(2):
                r, c = 2 * i + a, 2 * j + a
                eQ[r, c] = 2 * k - 1 - i - j
                cQ[r, c] = 1.0 / (fact[k - 1 - i] * fact[k - 1 - j] * (2 * k - 1 - i - j))
                axis[r, c] = a
                if j >= i:
                    eF[r, c], cF[r, c] = j - i, 1.0 / fact[j - i]
    _TEMPLATES[order] = (eF, cF, eQ, cQ, axis)
    return _TEMPLATES[order]


_TEMPLATES: dict[int, tuple[np.ndarray, ...]] = {}
_MATS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # (F, Q) per distinct steps


def _unique_steps(d: np.ndarray, period: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(d, return_inverse=True)`` of steps ``d`` (M,), with the frame's usual layouts first.

    One step for all (a frame's update), or -- with ``period`` -- the same increasing run of
    ``period`` steps repeated (a prediction: every vehicle seen now, at the same horizons).  Both
    give exactly np.unique's answer without its sort, which is the cost at these sizes.
    """
    if d.size and np.all(d == d[0]):
        return d[:1], np.zeros(d.size, dtype=np.intp)
    if period is not None and period > 1 and d.size % period == 0:
        r = d.reshape(-1, period)
        if np.all(r == r[0]) and np.all(r[0, 1:] > r[0, :-1]):
            return r[0].copy(), np.tile(np.arange(period, dtype=np.intp), len(r))
    u, inv = np.unique(d, return_inverse=True)
    return u, inv.reshape(-1)


def _imm_mats(dt: np.ndarray, cfg: KinematicsConfig, period: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """F, Q (2M,S,S) of the IMM's two modes, steady CV (rows :M) then manoeuvre CA (rows M:), for steps dt (M,)."""
    u, inv = _unique_steps(np.asarray(dt, dtype=float).reshape(-1), period)
    F, Q = _mode_mats(u, cfg)
    return F[inv].swapaxes(0, 1).reshape(-1, 6, 6), Q[inv].swapaxes(0, 1).reshape(-1, 6, 6)


_TABLES: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _mode_key(cfg: KinematicsConfig) -> tuple:
    """The knobs that set the F, Q tables of ``cfg``'s Kalman model (both modes for the IMM)."""
    if cfg.model == "imm":
        return (
            "imm",
            cfg.imm_quiet_accel_std_along,
            cfg.imm_quiet_accel_std_across,
            cfg.maneuver_time_s,
            cfg.imm_jerk_std_along,
            cfg.imm_jerk_std_across,
            cfg.jerk_time_s,
        )
    if cfg.model == "ca":
        return ("ca", cfg.jerk_std_along, cfg.jerk_std_across, cfg.jerk_time_s)
    return ("cv", cfg.accel_std_along, cfg.accel_std_across, cfg.maneuver_time_s)


def _mode_tables(cfg: KinematicsConfig) -> tuple[tuple, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Key and (J,S,S) exponent / coefficient tables of F and Q for the J modes of ``cfg``'s model.

    `_templates`' tables with the process noise densities in (a CV mode of the IMM embedded in the
    CA state, zero outside its block), precomputed once so that a frame's new step costs two powers.
    """
    key = _mode_key(cfg)
    tab = _TABLES.get(key)
    if tab is None:
        if cfg.model == "imm":
            modes, S = tuple(zip((2, 3), cfg.imm_densities(), strict=True)), 6
        else:
            modes, S = ((cfg.order, cfg.process_density()),), 2 * cfg.order
        e_f, c_f, e_q, q_m = (np.zeros((len(modes), S, S)) for _ in range(4))
        for j, (order, q) in enumerate(modes):
            eF, cF, eQ, cQ, axis = _templates(order)
            k = 2 * order
            qa = np.asarray(q, dtype=float)
            e_f[j, :k, :k], c_f[j, :k, :k], e_q[j, :k, :k] = eF, cF, eQ
            q_m[j, :k, :k] = np.where(axis >= 0, qa[np.maximum(axis, 0)], 0.0) * cQ
        tab = (e_f, c_f, e_q, q_m)
        if len(_TABLES) >= 64:  # one entry per model configuration; bound it all the same
            _TABLES.clear()
        _TABLES[key] = tab
    return (key, *tab)


def _mode_mats(u: np.ndarray, cfg: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """F, Q (U,J,S,S) of every mode of ``cfg``'s model for the steps u (U,) (cached per steps).

    Entry by entry ``dt^e * c``, so that any grouping of the steps gives the same matrices.
    """
    key, e_f, c_f, e_q, q_m = _mode_tables(cfg)
    k = (key, u.tobytes())
    mats = _MATS.get(k)
    if mats is None:
        uu = u[:, None, None, None]
        mats = (uu**e_f * c_f, uu**e_q * q_m)
        if len(_MATS) >= 256:
            _MATS.clear()
        _MATS[k] = mats
    return mats


def _sandwich(F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``F_j P_jm F_jᵀ`` (J,M,R,R) for each mode's F_j (J,R,S) and its covariances P_j (J,M,S,S).

    ``F @ P @ Fᵀ`` per matrix costs one BLAS call per matrix and product.  With F shared by all
    vehicles of a mode, every mode's F (stacked) multiplies all the P laid side by side, then the
    mode's F P (stacked) multiply all the Fᵀ: two calls in all, keeping the blocks of the same
    mode.  Every entry is the same dot product of the same numbers as the per-matrix product's.
    """
    J, R, S = F.shape
    M = P.shape[1]
    Fall = F.reshape(J * R, S)
    FP = Fall @ P.transpose(2, 0, 1, 3).reshape(S, J * M * S)  # every F_j times every P
    FP = np.diagonal(FP.reshape(J, R, J, M, S), axis1=0, axis2=2)  # F_j P_jm: (R,M,S,J)
    G = (FP.transpose(3, 1, 0, 2).reshape(J * M * R, S) @ Fall.T).reshape(J, M, R, J, R)
    return np.diagonal(G, axis1=0, axis2=3).transpose(3, 0, 1, 2)  # (J,M,R,R)


def _step_mats(dt: np.ndarray, cfg: KinematicsConfig, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F and ``F P Fᵀ + Q`` (J*M,S,S) of one Kalman step of dt (M,) for the covariances P (J*M,S,S).

    Rows mode-major (J modes of ``cfg``'s model, M vehicles each), as `_imm_mats` stacks them.  In
    a frame nearly always every vehicle has the same step: then each mode's F is shared
    (`_sandwich`).
    """
    d = np.asarray(dt, dtype=float).reshape(-1)
    M = d.size
    if M and (d == d[0]).all():
        Fu, Qu = _mode_mats(d[:1], cfg)
        J, S = Fu.shape[1], Fu.shape[-1]
        FPFQ = _sandwich(Fu[0], P.reshape(J, M, S, S)) + Qu[0][:, None]
        return np.repeat(Fu[0], M, axis=0), FPFQ.reshape(J * M, S, S)
    u, inv = _unique_steps(d)
    Fu, Qu = _mode_mats(u, cfg)
    S = Fu.shape[-1]
    F, Q = Fu[inv].swapaxes(0, 1).reshape(-1, S, S), Qu[inv].swapaxes(0, 1).reshape(-1, S, S)
    return F, F @ P @ np.swapaxes(F, -1, -2) + Q


def _dot_last(t: np.ndarray) -> np.ndarray:
    """Sum of the products ``t`` over the last axis (even length), in the order ``np.einsum`` takes.

    einsum's dot kernel adds two lanes (even and odd terms) and then the lanes; a prediction's
    few rows of F times the state cost one such tiny dot per row, for which einsum's per-row
    overhead was most of the time.  The same additions on whole arrays give the same numbers.
    """
    even, odd = t[..., 0], t[..., 1]
    for k in range(2, t.shape[-1], 2):
        even = even + t[..., k]
        odd = odd + t[..., k + 1]
    return even + odd


def _inv2(S: np.ndarray, with_det: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Inverse of a stack of 2x2 matrices (closed form: faster than np.linalg.inv for tiny ones).

    ``with_det``: also their determinants (the ones the inverse divides by).
    """
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(S)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return (out, det) if with_det else out


_LOG_2PI = np.log(2 * np.pi)


def _sym(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _model_mats(dt: np.ndarray, cfg: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """F, Q (M,S,S) of the single Kalman model (cv or ca) for steps dt (M,), built for the distinct steps."""
    u, inv = _unique_steps(np.asarray(dt, dtype=float).reshape(-1))
    F, Q = _mode_mats(u, cfg)
    return F[inv, 0], Q[inv, 0]


def _kf_step(
    x: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    gate_chi2: float,
    FPFQ: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predict with F, Q then update with position z, for a batch.

    ``FPFQ``: ``F P Fᵀ + Q`` when the caller has it already (`_step_mats`; Q is then unused).
    Returns x, P, x_pred, P_pred, the log-likelihood of each measurement (N,) and its squared
    Mahalanobis distance before any down-weighting (N,).
    """
    xp = np.einsum("nij,nj->ni", F, x)
    Pp = _sym(F @ P @ np.swapaxes(F, -1, -2) + Q if FPFQ is None else FPFQ)
    y = z - xp[:, :2]
    S, Si, det, d2, d2_raw = _gated_innovation(Pp[:, :2, :2], R, y, gate_chi2)
    K = Pp[:, :, :2] @ Si
    xn = xp + np.einsum("nij,nj->ni", K, y)
    Pn = _sym(Pp - K @ S @ np.swapaxes(K, -1, -2))
    loglik = -0.5 * (d2 + np.log(det)) - _LOG_2PI
    return xn, Pn, xp, Pp, loglik, d2_raw


def _gated_innovation(
    hph: np.ndarray, R: np.ndarray, y: np.ndarray, gate_chi2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Innovation covariance S = ``hph`` + R (N,2,2) of innovations y (N,2), its inverse, determinant and the
    squared Mahalanobis distance, after gating, and before it.  Beyond ``gate_chi2`` R is inflated so that
    the outlier sits on the gate: a Huber-like bounded influence."""
    S = hph + R
    Si, det = _inv2(S, with_det=True)
    d2 = np.einsum("ni,nij,nj->n", y, Si, y)
    d2_raw = d2
    if math.isfinite(gate_chi2):
        scale = np.maximum(1.0, d2 / gate_chi2)
        if (scale > 1.0).any():
            S = hph + R * scale[:, None, None]
            Si, det = _inv2(S, with_det=True)
            d2 = np.einsum("ni,nij,nj->n", y, Si, y)
    return S, Si, det, d2, d2_raw


def _mode_probabilities(prior: np.ndarray, loglik: np.ndarray) -> np.ndarray:
    """IMM mode probabilities (n,2) from the predicted ones ``prior`` (n,2) and each mode's measurement
    log-likelihood (n,2).  Max, sums and clip over the two modes as elementwise operations on the columns:
    the same numbers (a sum of two is one addition) without the reductions' per-call cost."""
    L = np.exp(loglik - np.maximum(loglik[:, :1], loglik[:, 1:]))
    mu = prior * L
    mu /= mu[:, :1] + mu[:, 1:]
    mu = np.minimum(np.maximum(mu, 1e-6), 1.0)  # never lose a mode entirely
    mu /= mu[:, :1] + mu[:, 1:]
    return mu


def _linear_update(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray, gate_chi2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kalman update (N,S) / (N,S,S) with a 2-vector measurement z (N,2) = H x + noise R (N,2,2), H (2,S),
    gated like `_kf_step` (R inflated to put an outlier on the gate).  Returns x, P, log-likelihoods (N,)."""
    y = z - x @ H.T
    PHt = P @ H.T  # (N, S, 2)
    S, Si, det, d2, _ = _gated_innovation(H @ PHt, R, y, gate_chi2)
    K = PHt @ Si
    xn = x + np.einsum("nij,nj->ni", K, y)
    Pn = _sym(P - K @ S @ np.swapaxes(K, -1, -2))
    return xn, Pn, -0.5 * (d2 + np.log(det)) - _LOG_2PI


def _stop_times(x: np.ndarray) -> np.ndarray:
    """When each constant-acceleration state x (..., 6) brakes to rest: inf unless it decelerates.

    Braking is acceleration against the velocity; the speed along the direction of travel
    ``|v| + (a . v/|v|) t`` reaches zero at ``t = -|v|^2 / (a . v)``.
    """
    v0, v1, a0, a1 = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    av = a0 * v0 + a1 * v1
    braking = av < 0.0
    return np.where(braking, -(v0 * v0 + v1 * v1) / np.where(braking, av, -1.0), np.inf)


def _stop_at_rest(x: np.ndarray, he: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Constant-acceleration predicted centres ``mean`` (N,H,2) of states x (N,6) at horizons he (N,H)
    that stay where the vehicle comes to rest, instead of backing up along the parabola past its vertex.

    A braking vehicle stops; the model's constant deceleration would reverse it (a stopped vehicle that
    coasts for seconds, unseen, would drive off backwards).  Rows that do not stop by ``he`` are kept.
    """
    ts = _stop_times(x)  # (N,)
    past = he > ts[:, None]
    if not past.any():
        return mean
    t = np.where(np.isfinite(ts), ts, 0.0)[:, None]
    rest = x[:, :2] + x[:, 2:4] * t + 0.5 * x[:, 4:6] * t * t  # (N, 2)
    return np.where(past[..., None], rest[:, None, :], mean)


def _check_horizons(horizons: Sequence[float] | np.ndarray) -> np.ndarray:
    """Prediction horizons (H,) s, checked finite and >= 0 (one at a time: a few numbers, numpy's per-call cost)."""
    h = np.asarray(horizons, dtype=float).reshape(-1)
    if h.size == 0 or not all(math.isfinite(v) and v >= 0 for v in h.tolist()):
        raise ValueError(f"RoadKinematics.predict: horizons must be finite seconds >= 0, got {horizons!r}")
    return h


def _smooth_noise_gains(delta_eff: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form noise gains of the paper's smoother for white position noise of unit variance.

    With ``c_t = truth + n_t`` and ``v_s = EMA_δ((c_t - c_{t-1}) / dt)`` one finds
    ``Var(v_s) = (1-δ)² / dt² · 2 / (1+δ)``, ``Cov(n_t, v_s) = (1-δ) / dt`` and, for the
    one-step residual ``e_t = c_t - c_{t-1} - dt·v_s,t-1``, ``Var(e) = 1 + (2-δ)² + (1-δ)⁴/(1-δ²)``.
    """
    d = delta_eff
    var_v = (1 - d) ** 2 / dt**2 * 2 / (1 + d)
    cov_pv = (1 - d) / dt
    var_e = 1 + (2 - d) ** 2 + (1 - d) ** 4 / (1 - d**2)
    return var_v, cov_pv, var_e


# ---------------------------------------------------------------------------- the estimator
def _check_cov(cov: np.ndarray, n: int) -> np.ndarray:
    """Measurement covariances (n,2,2), checked symmetric positive definite."""
    R = np.asarray(cov, dtype=float)
    ok = R.shape == (n, 2, 2) and bool(np.all(np.isfinite(R)))
    if ok:
        ok = bool(np.allclose(R, np.swapaxes(R, 1, 2))) and bool(
            np.all(R[:, 0, 0] > 0) and np.all(R[:, 0, 0] * R[:, 1, 1] - R[:, 0, 1] * R[:, 1, 0] > 0)
        )
    if not ok:
        raise ValueError(
            f"RoadKinematics.update: meas_cov must be finite symmetric positive definite m² of shape ({n}, 2, 2), "
            f"got shape {R.shape}"
        )
    return R.copy()


class RoadKinematics:
    """Kinematic state of every vehicle of one camera, updated one frame at a time."""

    def __init__(self, config: KinematicsConfig | None = None) -> None:
        self.config = config or KinematicsConfig()
        c = self.config
        self._S = 2 * c.order
        self._slot: dict[int, int] = {}
        self._free: list[int] = []
        cap = 16
        self._x = np.zeros((cap, self._S))
        self._P = np.zeros((cap, self._S, self._S))
        self._t = np.zeros(cap)
        self._n = np.zeros(cap, dtype=np.int64)
        self._dt = np.full(cap, c.delta_ref_dt)  # last step (smooth model's covariance needs it)
        self._emp = np.zeros((cap, 2, 2))  # smooth model: empirical measurement covariance
        self._out = np.zeros(cap, dtype=np.int64)  # consecutive gated innovations (jump detection)
        self._n_at_jump = np.zeros(cap, dtype=np.int64)  # observation count when the position last jumped
        self._travel = np.zeros((cap, 2))  # displacement by the velocity, m, at most travel_memory_m long
        self._imm = c.model == "imm"
        if self._imm:  # per-mode states (0: steady CV, 1: manoeuvre CA) and mode probabilities
            self._xm = np.zeros((cap, 2, 6))
            self._Pm = np.zeros((cap, 2, 6, 6))
            self._mu = np.zeros((cap, 2))
        self._t_now: float | None = None
        self._last_ids = np.zeros(0, dtype=np.int64)
        self._var_default: tuple[tuple, np.ndarray] = ((), np.zeros(2))  # (stds, their variances)
        self._known: tuple[np.ndarray, np.ndarray] | None = None  # (ids, slots) of _slot, until it changes

    # ------------------------------------------------------------------ public
    @property
    def ids(self) -> np.ndarray:
        """Ids of every vehicle currently known."""
        return np.array(sorted(self._slot), dtype=np.int64)

    @property
    def clock(self) -> float | None:
        """Time (s) of the latest `update` or `advance`, the time states are predicted to; None before any."""
        return self._t_now

    def __contains__(self, vid: object) -> bool:
        """Whether vehicle ``vid`` is known (cheaper than a search of `ids`)."""
        return isinstance(vid, (int, np.integer)) and int(vid) in self._slot

    def last_seen(self, ids: np.ndarray | Sequence[int]) -> np.ndarray:
        """Times (N,) of the last fix of each of the known vehicles ``ids``."""
        return self._t[self._lookup(self._check_ids(ids))].copy()

    def fix_counts(self, ids: np.ndarray | Sequence[int]) -> np.ndarray:
        """Fixes (N,) each of the known vehicles ``ids`` has had (its state's ``n_obs``)."""
        return self._n[self._lookup(self._check_ids(ids))].copy()

    @property
    def last_ids(self) -> np.ndarray:
        """Ids passed to the most recent ``update``."""
        return self._last_ids.copy()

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
        any_new = bool(new.any())
        if any_new:
            self._init(slots[new], xy_a[new], R[new], t)
        if not new.all():
            # (the usual frame: every vehicle known, none new -- no sub-selection to copy)
            old = ~new if any_new else slice(None)
            so, z_o, R_o = (slots[old], xy_a[old], R[old]) if any_new else (slots, xy_a, R)
            dt = t - self._t[so]
            if (dt <= 0).any():
                bad = ids_a[old][dt <= 0]
                raise ValueError(
                    f"RoadKinematics.update: time t={t} is not after the last observation of vehicle(s) "
                    f"{bad.tolist()}; observations of a vehicle must have increasing timestamps"
                )
            if self.config.model == "smooth":
                self._smooth_step(so, dt, z_o)
            else:
                second = self._n[so] == 1
                any_second = bool(second.any())
                if any_second:
                    self._two_point_init(so[second], dt[second], z_o[second], R_o[second])
                if not second.all():
                    if any_second:
                        rest = ~second
                        sr, dr, zr, Rr = so[rest], dt[rest], z_o[rest], R_o[rest]
                    else:
                        sr, dr, zr, Rr = so, dt, z_o, R_o
                    if self._imm:
                        self._imm_step(sr, dr, zr, Rr)
                    else:
                        Pr = self._P[sr]
                        F, FPFQ = _step_mats(dr, self.config, Pr)
                        xn, Pn, _, _, _, d2 = _kf_step(self._x[sr], Pr, F, None, zr, Rr, self.config.gate_chi2, FPFQ)
                        jump = self._jumps(sr, d2)
                        if jump.any():
                            xn[jump], Pn[jump] = self._anchor(xn[jump], Pn[jump], zr[jump], Rr[jump])
                        self._x[sr], self._P[sr] = xn, Pn
            self._t[so] = t
            self._dt[so] = dt
            self._n[so] += 1
            tr = self._travel[so] + self._x[so, 2:4] * dt[:, None]
            length = np.hypot(tr[:, 0], tr[:, 1])
            cap = self.config.travel_memory_m
            self._travel[so] = tr * np.minimum(1.0, cap / np.maximum(length, 1e-12))[:, None]
        self._last_ids = ids_a
        return self._state(slots, ids_a)

    def update_shift(self, ids: np.ndarray | Sequence[int], shift: np.ndarray, cov: np.ndarray, span_s: float) -> None:
        """Add how far vehicles ``ids`` (N,) moved on the road over the last ``span_s`` seconds up to their
        latest fix: ``shift`` (N,2) m with covariances ``cov`` (N,2,2) m² (`service.appearance_motion`).

        A measurement of the mean velocity over that interval, i.e. of the velocity at its middle: for the
        Kalman models ``v - a span/2`` (the acceleration's share where the state has one).  Gated as the
        fixes are (Huber-like beyond ``gate_chi2``); the IMM updates both modes and their probabilities.
        Vehicles must have had their fix at the clock's time (`update` first, in the same frame); the
        ``smooth`` model takes no such measurement (ignored).
        """
        ids_a = self._check_ids(ids)
        d = np.asarray(shift, dtype=float).reshape(-1, 2)
        R = np.asarray(cov, dtype=float).reshape(-1, 2, 2)
        span = float(span_s)
        if d.shape[0] != ids_a.size or R.shape[0] != ids_a.size:
            raise ValueError(
                f"RoadKinematics.update_shift: expected shift (N, 2) and cov (N, 2, 2) for N = {ids_a.size} ids, "
                f"got {d.shape} and {R.shape}"
            )
        if not (np.isfinite(d).all() and np.isfinite(R).all() and span > 0 and math.isfinite(span)):
            raise ValueError("RoadKinematics.update_shift: shifts, covariances and span_s must be finite, span_s > 0")
        if ids_a.size == 0 or self.config.model == "smooth":
            return
        slots = self._lookup(ids_a)
        if self._t_now is None or np.any(self._t[slots] != self._t_now):
            raise ValueError(
                "RoadKinematics.update_shift: every vehicle needs its fix at the clock's time first (`update`)"
            )
        v = d / span
        Rv = _sym(R) / span**2
        H = np.zeros((2, self._S if not self._imm else 6))
        H[0, 2] = H[1, 3] = 1.0
        if H.shape[1] == 6:
            H[0, 4] = H[1, 5] = -0.5 * span
        gate = self.config.gate_chi2
        if self._imm:
            n = slots.size
            X = self._xm[slots].reshape(2 * n, 6)
            P = self._Pm[slots].reshape(2 * n, 6, 6)
            X, P, ll = _linear_update(X, P, H, np.repeat(v, 2, axis=0), np.repeat(Rv, 2, axis=0), gate)
            mu = _mode_probabilities(self._mu[slots], ll.reshape(n, 2))
            self._store_modes(slots, X.reshape(n, 2, 6), P.reshape(n, 2, 6, 6), mu)
        else:
            X, P, _ = _linear_update(self._x[slots], self._P[slots], H, v, Rv, gate)
            self._x[slots], self._P[slots] = X, P

    def advance(self, t: float) -> None:
        """Move the clock on to ``t`` s without fixes: a frame in which no vehicle was measured.

        States' predictions (`predict`, `frame_motion`: horizons count from the clock) are then of time
        ``t``, each vehicle's from its last fix, as after an `update` at ``t``; vehicles unseen for longer
        than ``max_idle_s`` are forgotten, as there.  A time before the clock is refused.
        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"RoadKinematics.advance: time must be a finite number of seconds, got {t}")
        if self._t_now is not None and t < self._t_now:
            raise ValueError(f"RoadKinematics.advance: time t={t} is before the clock's {self._t_now}")
        self._t_now = t
        self._expire(t)

    def state(self, ids: np.ndarray | Sequence[int] | None = None) -> KinematicState:
        """Current states (as of each vehicle's last observation) of ``ids`` (default: last updated)."""
        ids_a = self._last_ids if ids is None else self._check_ids(ids)
        return self._state(self._lookup(ids_a), ids_a)

    def predict(
        self, horizons: Sequence[float] | np.ndarray, ids: np.ndarray | Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted centre mean (N,H,2) and covariance (N,H,2,2) at ``t_now + h`` for each horizon h.

        ``t_now`` is the time of the latest update; a vehicle last seen earlier (coasting) is
        predicted over the longer interval from its own last observation.
        """
        h = _check_horizons(horizons)
        ids_a = self._last_ids if ids is None else self._check_ids(ids)
        return self._predict_slots(h, self._lookup(ids_a))

    def frame_motion(self, ids: np.ndarray, horizons: np.ndarray, min_obs: int = 0) -> FrameMotion:
        """The motion of the known vehicles ``ids`` (N,) int64 with at least ``min_obs`` fixes.

        What a frame's `VehicleBatch` takes: the numbers of `state` and `predict` (at ``horizons``)
        from one id lookup, without the state's other (copied) fields.
        """
        slots = self._lookup(ids)
        keep = self._n[slots] >= min_obs
        slots = slots[keep]
        mean, cov = self._predict_slots(_check_horizons(horizons), slots)
        x = self._x[slots]
        vel = x[:, 2:4].copy()
        acc = x[:, 4:6].copy() if self._S == 6 else np.zeros_like(vel)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        n_steady = self._n[slots] - self._n_at_jump[slots]
        tr = self._travel[slots]
        length = np.hypot(tr[:, 0], tr[:, 1])
        travel = np.where((length >= self.config.travel_min_m)[:, None], tr / np.maximum(length, 1e-12)[:, None], 0.0)
        return FrameMotion(keep, vel, acc, speed, n_steady, mean, cov, travel)

    def _predict_slots(self, h: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`predict` of checked horizons h (H,) for the vehicles in ``slots``."""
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
        if first.any():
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

        The numbers of `_gauss_predict` at the effective horizons ``age[:, None] + h`` (with the
        constant-acceleration mode's braking vehicles held where they come to rest, `_rest`).  When every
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
            return self._rest(xj, np.broadcast_to(age[0] + h, (n, nh)), mean), _sym(
                cov + Q[:, :, :2, :2].transpose(1, 0, 2, 3)[:, None]
            )
        # The tables of the distinct ages' horizons (a frame's coasting vehicles share a few ages):
        # entry by entry each step's own matrices, without sorting all N*H steps.
        ua, ia = _unique_steps(age)
        F, Q = _mode_mats((ua[:, None] + h[None, :]).reshape(-1), self.config)
        rows = (ia[:, None] * nh + np.arange(nh)).reshape(-1)
        F, Q = F[rows], Q[rows]  # (N*H,J,S,S)
        Fp = F[:, :, :2, :].transpose(1, 0, 2, 3).reshape(J, n, nh, 2, S)
        mean = _dot_last(Fp * xj[:, :, None, None, :])
        Fv = Fp.reshape(J, n, 2 * nh, S)
        B = ((Fv @ Pj) @ np.swapaxes(Fv, -1, -2)).reshape(J, n, nh, 2, nh, 2)
        hh = np.arange(nh)
        cov = B[:, :, hh, :, hh, :].transpose(1, 2, 0, 3, 4)  # (J,N,H,2,2)
        mean = self._rest(xj, age[:, None] + h[None, :], mean)
        return mean, _sym(cov + Q[:, :, :2, :2].transpose(1, 0, 2, 3).reshape(J, n, nh, 2, 2))

    def _rest(self, xj: np.ndarray, he: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """`_stop_at_rest` on the constant-acceleration mode of ``mean`` (J,N,H,2): the IMM's second, the CA model's."""
        j = {"imm": 1, "ca": 0}.get(self.config.model)
        if j is None:
            return mean
        mj = mean[j]
        rested = _stop_at_rest(xj[j], he, mj)
        if rested is mj:
            return mean
        mean = mean.copy()
        mean[j] = rested
        return mean

    def _predict_full(self, slots: np.ndarray, he: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full-state prediction (N,S), (N,S,S) of Kalman-model vehicles over horizons he (N,)."""
        if self.config.model == "smooth":
            raise ValueError("full-state prediction needs a Kalman model (cv, ca or imm)")
        if not self._imm:
            F, Q = _model_mats(he, self.config)
            x = np.einsum("nij,nj->ni", F, self._x[slots])
            return x, _sym(F @ self._P[slots] @ np.swapaxes(F, -1, -2) + Q)
        first = self._n[slots] < 2
        mu = np.where(first[:, None], np.array([1.0, 0.0]), self._mu[slots])
        n = slots.size
        F2, Q2 = _imm_mats(he, self.config)  # rows :n steady CV, n: manoeuvre CA
        xs, Ps = [], []
        for j in (0, 1):
            F, Q = F2[j * n : (j + 1) * n], Q2[j * n : (j + 1) * n]
            xj = np.where(first[:, None], self._x[slots], self._xm[slots, j])
            Pj = np.where(first[:, None, None], self._P[slots], self._Pm[slots, j])
            xs.append(np.einsum("nij,nj->ni", F, xj))
            Ps.append(F @ Pj @ np.swapaxes(F, -1, -2) + Q)
        X, PP = np.stack(xs, 1), np.stack(Ps, 1)
        x = np.einsum("nj,njs->ns", mu, X)
        d = X - x[:, None, :]
        return x, _sym(np.einsum("nj,njst->nst", mu, PP + d[..., :, None] * d[..., None, :]))

    @staticmethod
    def _gauss_predict(
        x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray, n: int, nh: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Centre mean (n,nh,2) and covariance (n,nh,2,2) of states x, P under F, Q (n*nh,S,S), matrix by matrix.

        The plain formulation of one mode's prediction, which `_mode_predict` computes in fewer,
        larger operations (kept as the reference the equivalence tests compare with).
        """
        S = x.shape[1]
        Fp = F.reshape(n, nh, S, S)[:, :, :2, :]
        Qp = Q.reshape(n, nh, S, S)[:, :, :2, :2]
        mean = _dot_last(Fp * x[:, None, None, :])
        cov = _sym(Fp @ P[:, None] @ np.swapaxes(Fp, -1, -2) + Qp)
        return mean, cov

    def forget(self, ids: np.ndarray | Sequence[int] | int) -> None:
        """Drop vehicles (e.g. tracks the tracker has ended).  Unknown ids are ignored."""
        for i in np.atleast_1d(np.asarray(ids, dtype=np.int64)).tolist():
            s = self._slot.pop(int(i), None)
            if s is not None:
                self._free.append(s)
                self._known = None
        keep = np.array([i in self._slot for i in self._last_ids.tolist()], dtype=bool)
        self._last_ids = self._last_ids[keep] if keep.size else self._last_ids

    # ------------------------------------------------------------------ internals
    def _check_ids(self, ids: np.ndarray | Sequence[int]) -> np.ndarray:
        a = np.asarray(ids)
        if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"RoadKinematics: ids must be a 1-D array of integers, got shape {a.shape} {a.dtype}")
        return a.astype(np.int64)

    def _check_update(self, ids, t, xy) -> tuple[np.ndarray, np.ndarray, float]:
        ids_a = self._check_ids(ids)
        xy_a = np.asarray(xy, dtype=float)
        if xy_a.shape != (ids_a.size, 2):
            raise ValueError(
                f"RoadKinematics.update: xy must have shape (N, 2) = ({ids_a.size}, 2) for {ids_a.size} ids, "
                f"got {xy_a.shape}"
            )
        if not np.isfinite(xy_a).all():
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
            c = self.config
            key = (c.measurement_std_m, c.measurement_std_across_m)
            if self._var_default[0] != key:
                self._var_default = (key, c.measurement_var())
            var = self._var_default[1][None, :]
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
        if self._known is None:
            self._known = (
                np.fromiter(self._slot.keys(), dtype=np.int64, count=len(self._slot)),
                np.fromiter(self._slot.values(), dtype=np.int64, count=len(self._slot)),
            )
        known, slots = self._known
        stale = known[t - self._t[slots] > self.config.max_idle_s]
        if stale.size:
            self.forget(stale)

    def _grow(self, need: int) -> None:
        cap = self._x.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        pad = new - cap
        self._x = np.concatenate([self._x, np.zeros((pad, self._S))])
        self._P = np.concatenate([self._P, np.zeros((pad, self._S, self._S))])
        self._t = np.concatenate([self._t, np.zeros(pad)])
        self._n = np.concatenate([self._n, np.zeros(pad, dtype=np.int64)])
        self._dt = np.concatenate([self._dt, np.full(pad, self.config.delta_ref_dt)])
        self._emp = np.concatenate([self._emp, np.zeros((pad, 2, 2))])
        self._out = np.concatenate([self._out, np.zeros(pad, dtype=np.int64)])
        self._n_at_jump = np.concatenate([self._n_at_jump, np.zeros(pad, dtype=np.int64)])
        self._travel = np.concatenate([self._travel, np.zeros((pad, 2))])
        if self._imm:
            self._xm = np.concatenate([self._xm, np.zeros((pad, 2, 6))])
            self._Pm = np.concatenate([self._Pm, np.zeros((pad, 2, 6, 6))])
            self._mu = np.concatenate([self._mu, np.zeros((pad, 2))])

    def _slots_for(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        got = [self._slot.get(i) for i in ids.tolist()]
        if None not in got:  # every vehicle known already (the usual frame)
            return np.array(got, dtype=np.int64), np.zeros(ids.size, dtype=bool)
        self._known = None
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

    def _lookup(self, ids: np.ndarray) -> np.ndarray:
        try:
            return np.array([self._slot[i] for i in ids.tolist()], dtype=np.int64)
        except KeyError as e:
            raise KeyError(f"RoadKinematics: unknown vehicle id {e.args[0]} (never updated, or forgotten)") from None

    def _init(self, slots: np.ndarray, xy: np.ndarray, R: np.ndarray, t: float) -> None:
        c = self.config
        self._x[slots] = 0.0
        self._x[slots, :2] = xy
        P = np.zeros((slots.size, self._S, self._S))
        P[:, :2, :2] = R
        P[:, 2, 2], P[:, 3, 3] = c.init_speed_std_along**2, c.init_speed_std_across**2
        if self._S == 6:
            P[:, 4, 4] = P[:, 5, 5] = c.init_accel_std**2
        self._P[slots] = P
        self._t[slots] = t
        self._n[slots] = 1
        self._dt[slots] = c.delta_ref_dt
        self._emp[slots] = R
        self._out[slots] = 0
        self._n_at_jump[slots] = 0
        self._travel[slots] = 0.0

    def _jumps(self, slots: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """Count gated innovations in a row; True where they reach ``jump_frames`` (a jump)."""
        c = self.config
        if c.jump_frames == 0 or not np.isfinite(c.gate_chi2):
            return np.zeros(slots.size, dtype=bool)
        cnt = np.where(d2 > c.gate_chi2, self._out[slots] + 1, 0)
        jump = cnt >= c.jump_frames
        self._out[slots] = np.where(jump, 0, cnt)
        self._n_at_jump[slots[jump]] = self._n[slots[jump]]  # the jumping fix is the first of the new run
        return jump

    @staticmethod
    def _anchor(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Re-anchor states (..., S) on the measured position after a jump, keeping the motion.

        A persistent offset is no outlier: the measured point moved (a box that grew onto a
        neighbour, a re-detected vehicle), and down-weighting it for ever would drag the velocity.
        The position becomes the measurement (covariance R, no correlation with the rest);
        velocity and acceleration keep their estimates.
        """
        x = x.copy()
        P = P.copy()
        x[..., :2] = z
        P[..., :2, :] = 0.0
        P[..., :, :2] = 0.0
        P[..., :2, :2] = R
        return x, P

    def _two_point_init(self, slots: np.ndarray, dt: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        """Second observation of a Kalman-model vehicle: velocity from the two points.

        Exact on exact data (no bias from the speed prior), with the covariance of a finite
        difference; acceleration (CA) keeps its zero-mean prior.
        """
        R0 = self._P[slots, :2, :2]  # the first observation's noise, stored at birth
        d = dt[:, None, None]
        P = np.zeros((slots.size, self._S, self._S))
        P[:, :2, :2] = R
        P[:, :2, 2:4] = P[:, 2:4, :2] = R / d
        P[:, 2:4, 2:4] = (R + R0) / d**2
        if self._S == 6:
            P[:, 4, 4] = P[:, 5, 5] = self.config.init_accel_std**2
        x = np.zeros((slots.size, self._S))
        x[:, :2] = z
        x[:, 2:4] = (z - self._x[slots, :2]) / dt[:, None]
        self._x[slots], self._P[slots] = x, P
        if self._imm:
            self._xm[slots] = x[:, None, :]
            P0 = P.copy()
            P0[:, 4:, :] = 0.0
            P0[:, :, 4:] = 0.0
            self._Pm[slots] = np.stack([P0, P], 1)
            pm = self.config.imm_prior_maneuver
            self._mu[slots] = [1.0 - pm, pm]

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
        mu_new = _mode_probabilities(cbar, lj.reshape(2, n).T)
        X = xn.reshape(2, n, S).swapaxes(0, 1)
        PP = Pn.reshape(2, n, S, S).swapaxes(0, 1)
        jump = self._jumps(slots, np.minimum(d2j[:n], d2j[n:]))  # a jump only if both modes reject it
        if jump.any():
            X[jump], PP[jump] = self._anchor(X[jump], PP[jump], z[jump, None, :], R[jump, None])
        self._store_modes(slots, X, PP, mu_new)

    def _store_modes(self, slots: np.ndarray, X: np.ndarray, PP: np.ndarray, mu: np.ndarray) -> None:
        """The IMM's mode states (n,2,S), covariances (n,2,S,S) and probabilities (n,2), and their merge."""
        x = np.einsum("nj,njs->ns", mu, X)
        dx = X - x[:, None, :]
        P = np.einsum("nj,njst->nst", mu, PP + dx[..., :, None] * dx[..., None, :])
        self._xm[slots], self._Pm[slots], self._mu[slots] = X, PP, mu
        self._x[slots], self._P[slots] = x, _sym(P)

    def _smooth_step(self, slots: np.ndarray, dt: np.ndarray, xy: np.ndarray) -> None:
        c = self.config
        pos_prev = self._x[slots, :2]
        v_prev = self._x[slots, 2:4]
        v_r = (xy - pos_prev) / dt[:, None]
        d_eff = c.delta ** (dt / c.delta_ref_dt)
        first = self._n[slots] < 2  # no velocity yet: the first difference is the velocity
        v_s = np.where(first[:, None], v_r, d_eff[:, None] * v_prev + (1 - d_eff[:, None]) * v_r)
        # Empirical noise: residuals of the one-step linear prediction, scaled by the smoother's gain.
        have_v = ~first
        if np.any(have_v):
            e = xy[have_v] - (pos_prev[have_v] + v_prev[have_v] * dt[have_v, None])
            _, _, var_e = _smooth_noise_gains(d_eff[have_v], dt[have_v])
            sample = e[:, :, None] * e[:, None, :] / var_e[:, None, None]
            sv = slots[have_v]
            # Running mean (the prior counts as one sample), then an EMA with a ~20-step memory.
            w = np.maximum(1.0 / (self._n[sv] + 1.0), 0.05)[:, None, None]
            self._emp[sv] = (1 - w) * self._emp[sv] + w * sample
        self._x[slots, :2] = xy
        self._x[slots, 2:4] = v_s
        self._P[slots, :2, :2] = self._emp[slots]

    def _smooth_predict(self, slots: np.ndarray, he: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        pos = self._x[slots, :2]
        vel = self._x[slots, 2:4]
        mean = pos[:, None, :] + vel[:, None, :] * he[:, :, None]
        dt = self._dt[slots]
        d_eff = c.delta ** (dt / c.delta_ref_dt)
        var_v, cov_pv, _ = _smooth_noise_gains(d_eff, dt)
        emp = self._emp[slots]
        h = he[:, :, None, None]
        cov = emp[:, None] * (1 + 2 * h * cov_pv[:, None, None, None] + h**2 * var_v[:, None, None, None])
        # Few observations: velocity barely known; widen by the prior until it settles.
        n = self._n[slots]
        v_prior = np.array([c.init_speed_std_along, c.init_speed_std_across]) ** 2
        cov[:, :, [0, 1], [0, 1]] += np.where(n[:, None, None] < 2, v_prior[None, None, :], 0.0) * he[:, :, None] ** 2
        # Unknown acceleration, as white noise of the CV model's density q: the EMA lags a drifting
        # velocity (error variance q·dt·δ²/(1-δ²)) and the future drift adds q·h³/3.
        q = 2.0 * np.array([c.accel_std_along, c.accel_std_across]) ** 2 * c.maneuver_time_s
        lag_var = dt * d_eff**2 / (1 - d_eff**2)
        proc = lag_var[:, None] * he**2 + he**3 / 3.0
        cov[:, :, [0, 1], [0, 1]] += proc[:, :, None] * q[None, None, :]
        return mean, cov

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
            # (fancy indexing copies already)
            pos_cov=self._P[slots, :2, :2],
            n_obs=self._n[slots],
            t=self._t[slots],
            n_steady=self._n[slots] - self._n_at_jump[slots],
        )


def road_noise_std(cal, image_points: np.ndarray, pixel_std: float = 1.0, floor_m: float = 0.02) -> np.ndarray:
    """Road-plane noise (N,2) std in metres (along, across) of image points measured to ``pixel_std`` px.

    A pixel covers much more road far from the camera than near it, so the measurement noise of
    a footprint centre grows along the road; pass the result (times a few pixels of box error)
    as ``meas_std`` to ``RoadKinematics.update``.  From the Jacobian of ``image_to_road`` at each
    point (central differences of one pixel): ``cov = pixel_std² J Jᵀ``.  NaN for points at or
    above the horizon.
    """
    from service.geometry import image_to_road

    p = np.asarray(image_points, dtype=float).reshape(-1, 2)
    if not (np.isfinite(pixel_std) and pixel_std > 0):
        raise ValueError(f"road_noise_std: pixel_std must be > 0 pixels, got {pixel_std}")
    n = p.shape[0]
    offs = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]])
    r = image_to_road(cal, (p[None, :, :] + offs[:, None, :]).reshape(-1, 2)).reshape(4, n, 2)
    J = np.stack([r[0] - r[1], r[2] - r[3]], axis=-1)  # (N, 2 road, 2 pixel): metres per pixel
    var = pixel_std**2 * np.einsum("nij,nij->ni", J, J)
    return np.maximum(np.sqrt(var), floor_m)


# ---------------------------------------------------------------------------- offline
def smooth_track(
    t: np.ndarray,
    xy: np.ndarray,
    config: KinematicsConfig | None = None,
    meas_std: np.ndarray | None = None,
    rts: bool = True,
) -> TrackEstimate:
    """Re-estimate one recorded track: per-time-step position, velocity and speed.

    ``t`` (T,) strictly increasing seconds, ``xy`` (T,2) road metres.  For the Kalman models the
    forward filter is followed by a Rauch-Tung-Striebel backward pass (``rts=True``), which uses
    the whole track and so gives the best speed at every step; the ``"smooth"`` model is the
    paper's causal smoother and has no backward pass.
    """
    cfg = config or KinematicsConfig()
    t = np.asarray(t, dtype=float).reshape(-1)
    xy = np.asarray(xy, dtype=float)
    T = t.size
    if xy.shape != (T, 2):
        raise ValueError(f"smooth_track: xy must have shape (T, 2) = ({T}, 2), got {xy.shape}")
    if T == 0:
        raise ValueError("smooth_track: the track is empty")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy))):
        raise ValueError("smooth_track: t and xy must be finite")
    if T > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("smooth_track: timestamps must be strictly increasing")
    if meas_std is not None:
        ms = np.asarray(meas_std, dtype=float)
        if ms.shape[0] != T:
            raise ValueError(f"smooth_track: meas_std must have one row per time step ({T}), got {ms.shape}")

    # Offline, nothing may be forgotten in a long gap.
    run_cfg = KinematicsConfig(**{**cfg.__dict__, "max_idle_s": float(max(cfg.max_idle_s, t[-1] - t[0] + 1.0))})
    if cfg.model == "imm":
        return _imm_two_filter(t, xy, meas_std, run_cfg, rts)
    kin = RoadKinematics(run_cfg)
    S = kin._S
    xs = np.zeros((T, S))
    Ps = np.zeros((T, S, S))
    xps = np.zeros((T, S))
    Pps = np.zeros((T, S, S))
    Fs = np.zeros((T, S, S))
    anchor = np.zeros(T, dtype=bool)  # a jump re-anchored step k: the smoother must not cross it
    one = np.array([0])
    for k in range(T):
        ms_k = None if meas_std is None else np.asarray(meas_std, dtype=float)[k : k + 1]
        if cfg.model == "smooth" or k <= 1:  # birth and the two-point start are not Kalman steps
            kin.update(one, t[k], xy[k : k + 1], ms_k)
            s = kin._slot[0]
            xs[k], Ps[k] = kin._x[s], kin._P[s]
            continue
        s = kin._slot[0]
        R = kin._meas_cov(ms_k, 1)
        dt = np.array([t[k] - kin._t[s]])
        F, Q = _model_mats(dt, run_cfg)
        xn, Pn, xp, Pp, _, d2 = _kf_step(
            kin._x[s : s + 1], kin._P[s : s + 1], F, Q, xy[k : k + 1], R, run_cfg.gate_chi2
        )
        jump = kin._jumps(np.array([s]), d2)
        if jump[0]:
            xn, Pn = kin._anchor(xn, Pn, xy[k : k + 1], R)
            anchor[k] = True
        kin._x[s], kin._P[s], kin._t[s] = xn[0], Pn[0], t[k]
        xs[k], Ps[k], xps[k], Pps[k], Fs[k] = xn[0], Pn[0], xp[0], Pp[0], F[0]
    if cfg.model != "smooth" and rts and T > 1:
        for k in range(T - 2, 0, -1):
            if anchor[k + 1]:
                continue  # k ends the segment before a jump: its filtered state is its smoothed one
            G = Ps[k] @ Fs[k + 1].T @ np.linalg.inv(Pps[k + 1])
            xs[k] = xs[k] + G @ (xs[k + 1] - xps[k + 1])
            Ps[k] = _sym(Ps[k] + G @ (Ps[k + 1] - Pps[k + 1]) @ G.T)
        # The first point only served to start the second: extrapolate the smoothed motion back.
        F0, _ = _model_mats(np.array([t[0] - t[1]]), run_cfg)
        xs[0] = F0[0] @ xs[1]
        Ps[0] = Ps[1]
    vel = xs[:, 2:4]
    acc = xs[:, 4:6] if S == 6 else np.zeros_like(vel)
    vel_cov = Ps[:, 2:4, 2:4] if cfg.model != "smooth" else np.full((T, 2, 2), np.nan)
    return TrackEstimate(
        t=t,
        pos=xs[:, :2].copy(),
        vel=vel.copy(),
        acc=acc.copy(),
        speed=np.hypot(vel[:, 0], vel[:, 1]),
        pos_cov=Ps[:, :2, :2].copy(),
        vel_cov=vel_cov.copy(),
    )


def _imm_two_filter(
    t: np.ndarray, xy: np.ndarray, meas_std: np.ndarray | None, cfg: KinematicsConfig, smooth: bool
) -> TrackEstimate:
    """IMM offline: forward IMM fused with a backward IMM (run on reversed time) -- two-filter smoothing.

    At each step the forward posterior (data up to k) is fused in information form with the
    backward filter's prediction to k (data after k only, so no measurement counts twice).  The
    fusion is on position and velocity; acceleration is the forward filter's.
    """
    T = t.size
    ms = None if meas_std is None else np.asarray(meas_std, dtype=float)
    one = np.array([0])

    def run(times: np.ndarray, pts: np.ndarray, ms_: np.ndarray | None, prior: bool):
        kin = RoadKinematics(cfg)
        xs, Ps, xb, Pb = np.zeros((T, 6)), np.zeros((T, 6, 6)), np.full((T, 6), np.nan), np.zeros((T, 6, 6))
        for k in range(T):
            if prior and k > 0:
                s = kin._slot[0]
                xp, Pp = kin._predict_full(np.array([s]), np.array([times[k] - kin._t[s]]))
                xb[k], Pb[k] = xp[0], Pp[0]
            kin.update(one, times[k], pts[k : k + 1], None if ms_ is None else ms_[k : k + 1])
            s = kin._slot[0]
            xs[k], Ps[k] = kin._x[s], kin._P[s]
        return xs, Ps, xb, Pb

    xf, Pf, _, _ = run(t, xy, ms, prior=False)
    x, P = xf.copy(), Pf.copy()
    if smooth and T > 1:
        _, _, xb, Pb = run(-t[::-1], xy[::-1], None if ms is None else ms[::-1], prior=True)
        flip = np.array([1.0, 1, -1, -1, 1, 1])  # reversed time: velocities change sign
        xb, Pb = xb[::-1] * flip, Pb[::-1] * flip[:, None] * flip[None, :]
        have = np.all(np.isfinite(xb), axis=1)
        If = np.linalg.inv(Pf[have, :4, :4])
        Ib = np.linalg.inv(Pb[have, :4, :4])
        P4 = np.linalg.inv(If + Ib)
        x[have, :4] = np.einsum(
            "nij,nj->ni", P4, np.einsum("nij,nj->ni", If, xf[have, :4]) + np.einsum("nij,nj->ni", Ib, xb[have, :4])
        )
        P[have, :4, :4] = _sym(P4)
    vel = x[:, 2:4]
    return TrackEstimate(
        t=t,
        pos=x[:, :2].copy(),
        vel=vel.copy(),
        acc=x[:, 4:6].copy(),
        speed=np.hypot(vel[:, 0], vel[:, 1]),
        pos_cov=P[:, :2, :2].copy(),
        vel_cov=P[:, 2:4, 2:4].copy(),
    )
