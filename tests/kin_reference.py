"""Frozen reference: the Kalman F, Q builder the kinematics used before `_mode_mats` (one model at a
time, the IMM's CV mode embedded by hand), kept for the equivalence tests that compare against it."""

from __future__ import annotations

import numpy as np

from service.kinematics import KinematicsConfig, _templates, _unique_steps

_MATS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # its own cache, apart from the product's


def _unique_mats(
    dt: np.ndarray, order: int, q: np.ndarray, period: int | None = None, cv6: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F, Q (U,S,S) of the distinct steps of ``dt`` and each step's index into them (cached per steps).

    ``cv6``: the CV model (order 2) embedded in the CA state (acceleration rows zero), the IMM's steady mode.
    """
    d = np.asarray(dt, dtype=float).reshape(-1)
    u, inv = _unique_steps(d, period)
    qa = np.asarray(q, dtype=float)
    key = (order, cv6, qa.tobytes(), u.tobytes())
    mats = _MATS.get(key)
    if mats is None:
        if cv6:
            F4, Q4, _ = _unique_mats(u, 2, qa)
            F = np.zeros((len(u), 6, 6))
            Q = np.zeros((len(u), 6, 6))
            F[:, :4, :4], Q[:, :4, :4] = F4, Q4
            mats = (F, Q)
        else:
            eF, cF, eQ, cQ, axis = _templates(order)
            qm = np.where(axis >= 0, qa[np.maximum(axis, 0)], 0.0) * cQ
            uu = u[:, None, None]
            mats = (uu**eF * cF, uu**eQ * qm)
        if len(_MATS) >= 256:  # steps and horizons repeat frame after frame; bound the cache all the same
            _MATS.clear()
        _MATS[key] = mats
    return mats[0], mats[1], inv


def _full_mats(dt: np.ndarray, order: int, q: np.ndarray, period: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Transition F and white-noise covariance Q (M,S,S) for steps dt (M,), state (x, y, vx, vy[, ax, ay]).

    Per axis, with k derivatives (0 = position): ``F[i, j] = dt^(j-i) / (j-i)!`` and
    ``Q[i, j] = q dt^(2k-1-i-j) / ((k-1-i)! (k-1-j)! (2k-1-i-j))`` -- the exact discretisation of
    white noise on the k-th derivative.  Built for the distinct steps only: in a frame nearly all
    vehicles share the same step (``period``: see `_unique_steps`).
    """
    F, Q, inv = _unique_mats(dt, order, q, period)
    return F[inv], Q[inv]


def _model_mats(dt: np.ndarray, cfg: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """F, Q (M,S,S) of the single Kalman model (cv or ca)."""
    return _full_mats(dt, cfg.order, cfg.process_density())
