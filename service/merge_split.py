"""Vehicles that touch in the image: one motion blob, several tracks.

Background subtraction cannot see where one vehicle ends and the next begins when their
silhouettes touch (a queue, a follower closing in, the moment of a crash).  Without help the
tracker gives the blob to one track and lets the others coast and die, and the surviving
track's box jumps to the union.  But the tracks know what is inside: each vehicle's last 3D
box, moved to its predicted road position, predicts its image box.  The blob's box is the union
of its members' boxes, so each of its sides is the side of one member: the one likeliest to
make it, given where each member's side is predicted and how sure that prediction is
(`side_owners`, which refuses sides that two members could make alike).  Each member's 3D box is
then moved on the road until the sides it owns match, while its other sides stay inside the blob
(`shift_fit`): a fix with a covariance that says which direction those sides measure.  The parts given to the
tracker are the images of the fitted boxes, so every vehicle keeps its track, its size and a
measured position through the merge.

(Measuring the members from the bounds of a 3D box fitted to the whole blob was tried first:
a box fitted to two vehicles' union is not the union of their boxes, and positions jumped.)

Image extents are ``(x1, y1, x2, y2)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr

from service.calibration import Calibration
from service.geometry import road_to_image

__all__ = [
    "MergeConfig",
    "MergeSplit",
    "box_extents",
    "clipped_extents",
    "extent_jacobian",
    "predicted_side_std",
    "shift_fit",
    "side_gaps",
    "side_owners",
    "side_tolerance",
    "split_merged",
]


@dataclass
class MergeConfig:
    """When a blob counts as several tracked vehicles, and how sure its sides must be."""

    enabled: bool = True
    # A track is inside a blob when this fraction of its predicted box lies in the blob's box.
    min_cover: float = 0.6
    # A blob side is a member's when the member's predicted side is within this fraction of the
    # member's size (or `side_tol_px`, whichever is larger) of it.
    side_tol: float = 0.35
    side_tol_px: float = 3.0
    # ... and only when it is this likely to be the one making it, given where the members' sides
    # are predicted and how sure those predictions are (`side_owners`): where two members reach
    # about as far, either could make the blob's side, and giving it to the wrong one drags that
    # one along (a stopped car "moving" with the car that passes it).
    owner_share: float = 0.9
    # A predicted side is as sure as the vehicle's predicted road position makes it, and no surer than
    # this fraction of the vehicle's image size (its 3D box's size is itself a measurement).
    side_size_std: float = 0.05
    # Members whose predicted boxes overlap more than this are not told apart.
    max_mutual_iou: float = 0.6
    # A member's fit farther from its prediction than this (squared Mahalanobis, 2 dof; 99 %) is refused.
    gate_chi2: float = 9.21

    def __post_init__(self) -> None:
        if not 0.0 < self.min_cover <= 1.0:
            raise ValueError(f"MergeConfig: min_cover must be in (0, 1], got {self.min_cover}")
        if not 0.0 <= self.side_tol <= 1.0 or self.side_tol_px < 0:
            raise ValueError("MergeConfig: side_tol must be in [0, 1] and side_tol_px >= 0")
        if not 0.5 <= self.owner_share < 1.0:
            raise ValueError(f"MergeConfig: owner_share must be in [0.5, 1), got {self.owner_share}")
        if not 0.0 <= self.side_size_std <= 1.0:
            raise ValueError(f"MergeConfig: side_size_std must be in [0, 1], got {self.side_size_std}")
        if not self.gate_chi2 > 0:
            raise ValueError(f"MergeConfig: gate_chi2 must be > 0, got {self.gate_chi2}")
        if not 0.0 < self.max_mutual_iou <= 1.0:
            raise ValueError(f"MergeConfig: max_mutual_iou must be in (0, 1], got {self.max_mutual_iou}")


@dataclass
class MergeSplit:
    """One blob (detection ``det``) told apart into members (indices into the predicted boxes)."""

    det: int
    members: np.ndarray  # (K,) int
    owned: np.ndarray  # (K,4) bool, which of the blob's sides are the member's


def side_gaps(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(K,4) pixels: how far inside each side of ``outer`` (4,), or of each ``outer[k]`` (K,4), each
    ``inner`` extent's (K,4) side lies (negative: it reaches beyond)."""
    outer = np.asarray(outer, dtype=float).reshape(-1, 4)
    inner = np.asarray(inner, dtype=float).reshape(-1, 4)
    return np.concatenate([inner[:, :2] - outer[:, :2], outer[:, 2:] - inner[:, 2:]], axis=1)


def side_owners(
    outer: np.ndarray, inner: np.ndarray, tol: np.ndarray, std: np.ndarray | float = 1.0, min_share: float = 0.9
) -> np.ndarray:
    """For each side of ``outer`` (4,), the index of the ``inner`` extent (K,4) that makes it, or -1.

    The blob's low side is the lowest of its members' low sides, its high side the highest.  With
    each member's side predicted at ``inner`` to within ``std`` (K,4, pixels), the likelihood that
    member j makes a side is the density of j's side at the blob's times the chance that every
    other member's side lies inside it.  The likeliest member owns the side when its share of the
    likelihood is at least ``min_share`` (otherwise it is not clear whose it is) and it reaches
    within ``tol`` (K,4) of it (otherwise something else, unknown, makes that side).
    """
    outer = np.asarray(outer, dtype=float)
    inner = np.asarray(inner, dtype=float).reshape(-1, 4)
    k = inner.shape[0]
    if k == 0:
        return np.full(4, -1)
    gap = side_gaps(outer, inner)
    sd = np.broadcast_to(np.asarray(std, dtype=float), (k, 4))
    z = gap / sd
    inside = log_ndtr(z)  # log P(member's side within the blob's)
    log_l = -0.5 * z**2 - np.log(sd) + inside.sum(axis=0, keepdims=True) - inside
    owner = np.argmax(log_l, axis=0)
    sides = np.arange(4)
    share = 1.0 / np.exp(log_l - log_l[owner, sides]).sum(axis=0)
    ok = (share >= min_share) & (
        gap[owner, sides] <= np.broadcast_to(np.asarray(tol, dtype=float), (k, 4))[owner, sides]
    )
    return np.where(ok, owner, -1)


def side_tolerance(extents: np.ndarray, frac: float, floor: float) -> np.ndarray:
    """Per-side tolerance (K,4): ``frac`` of the extent's size on that axis, at least ``floor``."""
    extents = np.asarray(extents, dtype=float).reshape(-1, 4)
    size = extents[:, 2:] - extents[:, :2]
    return np.tile(np.maximum(frac * size, floor), (1, 2))


def _area(b: np.ndarray) -> np.ndarray:
    return np.clip(b[..., 2] - b[..., 0], 0, None) * np.clip(b[..., 3] - b[..., 1], 0, None)


def _intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas (N,M) of boxes a (N,4) and b (M,4)."""
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    return np.prod(np.clip(hi - lo, 0, None), axis=2)


def split_merged(
    det_boxes: np.ndarray,
    pred_boxes: np.ndarray,
    config: MergeConfig | None = None,
    side_std: Callable[[np.ndarray], np.ndarray] | None = None,
    open_sides: np.ndarray | None = None,
) -> list[MergeSplit]:
    """The detections (N,4) that hold two or more predicted track boxes (M,4), told apart.

    A track belongs to the detection covering most of its predicted box (at least
    ``min_cover``).  A detection is split when at least two of its tracks own one of its sides
    (`side_owners`; ``side_std(members)`` gives, in pixels (len(members),4), how sure those tracks'
    predicted sides are from where they are predicted on the road, 1 px without it, to which the box's
    own size uncertainty is added: asked only of the members of a blob that is told apart); members
    owning none (hidden behind the others) get no box of their own.  A detection with a side the
    frame's edge made (``open_sides``, (N,4)) is not told apart (returned with no side owned): how far
    its members go on beyond the frame is unknown, so its sides say too little of them.
    """
    cfg = config or MergeConfig()
    det = np.asarray(det_boxes, dtype=float).reshape(-1, 4)
    pred = np.asarray(pred_boxes, dtype=float).reshape(-1, 4)
    if det.shape[0] == 0 or pred.shape[0] < 2:
        return []
    with np.errstate(invalid="ignore", divide="ignore"):
        cover = _intersection(pred, det) / _area(pred)[:, None]  # (M,N)
    cover = np.nan_to_num(cover)
    best = np.argmax(cover, axis=1)
    inside = cover[np.arange(pred.shape[0]), best] >= cfg.min_cover
    out: list[MergeSplit] = []
    for d in np.unique(best[inside]).tolist():
        members = np.flatnonzero(inside & (best == d))
        if members.size < 2:
            continue
        if open_sides is not None and open_sides[d].any():
            out.append(MergeSplit(det=d, members=members, owned=np.zeros((members.size, 4), dtype=bool)))
            continue
        pm = pred[members]
        inter = _intersection(pm, pm)
        area = _area(pm)
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = inter / (area[:, None] + area[None, :] - inter)
        np.fill_diagonal(iou, 0.0)
        if np.nan_to_num(iou).max() > cfg.max_mutual_iou:
            continue
        road_std = np.ones_like(pm) if side_std is None else side_std(members)
        std = np.hypot(road_std, side_tolerance(pm, cfg.side_size_std, 0.0))
        owner = side_owners(det[d], pm, side_tolerance(pm, cfg.side_tol, cfg.side_tol_px), std, cfg.owner_share)
        holders = np.unique(owner[owner >= 0])
        if holders.size < 2:
            continue
        owned = owner[None, :] == holders[:, None]
        out.append(MergeSplit(det=d, members=members[holders], owned=owned))
    return out


def box_extents(cal: Calibration, rel_corners: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Image extents (K,4) of 3D boxes with corners ``rel_corners`` (K,8,3) m about road ``centres`` (K,2)."""
    k = rel_corners.shape[0]
    pts = rel_corners + np.concatenate([centres, np.zeros((k, 1))], axis=1)[:, None, :]
    img = road_to_image(cal, pts.reshape(-1, 3)).reshape(k, 8, 2)
    return np.concatenate([img.min(axis=1), img.max(axis=1)], axis=1)


# The 28 segments between a box's 8 corners, as (first, second) corner indices.
_SEG_A, _SEG_B = np.triu_indices(8, k=1)


def clipped_extents(
    cal: Calibration, rel_corners: np.ndarray, centres: np.ndarray, frame_size: tuple[int, int]
) -> np.ndarray:
    """Image extents (K,4) of the part of each 3D box (as `box_extents`) inside a (width, height) frame.

    What a detector sees of a vehicle the frame's edge cuts: the box's image hull clipped to the frame.
    The clipped hull's extremes are corners inside the frame or points where a hull edge crosses a
    border; every segment between two corners lies in the (convex) hull, so the extremes of the
    corners inside and of all 28 segments' border crossings are the clipped hull's (NaN: none inside).
    """
    k = rel_corners.shape[0]
    pts = rel_corners + np.concatenate([centres, np.zeros((k, 1))], axis=1)[:, None, :]
    img = road_to_image(cal, pts.reshape(-1, 3)).reshape(k, 8, 2)
    hi = np.array([frame_size[0] - 1.0, frame_size[1] - 1.0])
    a, b = img[:, _SEG_A], img[:, _SEG_B]  # (K,28,2)
    cand, ok = [img], [np.all((img >= 0.0) & (img <= hi), axis=2)]
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            for line in (0.0, hi[axis]):
                s = (line - a[..., axis]) / (b[..., axis] - a[..., axis])  # (K,28) where the segment meets it
                p = a + s[..., None] * (b - a)
                p[..., axis] = line
                other = p[..., 1 - axis]
                cand.append(p)
                ok.append((s >= 0.0) & (s <= 1.0) & (other >= 0.0) & (other <= hi[1 - axis]))
    q = np.concatenate(cand, axis=1)  # (K, 8 + 4*28, 2)
    valid = np.concatenate(ok, axis=1)[..., None]
    lo_q = np.where(valid, q, np.inf).min(axis=1)
    hi_q = np.where(valid, q, -np.inf).max(axis=1)
    out = np.concatenate([lo_q, hi_q], axis=1)
    out[~valid.any(axis=(1, 2))] = np.nan
    return out


def extent_jacobian(
    extents: Callable[[np.ndarray], np.ndarray],
    centres: np.ndarray,
    step: float = 0.05,
    base: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The image extents (K,4) ``extents(centres)`` of boxes at road centres (K,2) (``base``, where the
    caller has them already), and (K,4,2) pixels per metre how each side moves with the centre (finite
    differences of ``step`` m)."""
    base = extents(centres) if base is None else base
    return base, np.stack([(extents(centres + step * e) - base) / step for e in np.eye(2)], axis=2)


def predicted_side_std(jac: np.ndarray, cov: np.ndarray, noise_px: float) -> np.ndarray:
    """(K,4) pixels: how sure each image side of boxes moving with ``jac`` (K,4,2, `extent_jacobian`)
    is, from their road centres' covariances (K,2,2) and a side's own noise ``noise_px``."""
    return np.sqrt(np.einsum("ksa,kab,ksb->ks", jac, cov, jac) + noise_px**2)


def shift_fit(
    cal: Calibration,
    rel_corners: np.ndarray,
    centres: np.ndarray,
    observed: np.ndarray,
    owned: np.ndarray,
    side_std_px: float,
    prior_std_m: float = 100.0,
    iterations: int = 2,
    frame_size: tuple[int, int] | None = None,
    bounded: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Road centres (K,2) and their covariances (K,2,2) that put each vehicle's known 3D box where
    the image sides it owns are seen.

    Each member of a merged blob keeps its shape (``rel_corners``, from its own earlier box) and
    is moved on the road from its predicted centre until its projected box's owned sides meet
    the blob's (Gauss-Newton on the road shift; side noise ``side_std_px``).  One owned side
    measures one direction only: the covariance is then long (``prior_std_m``) across it, which
    a Kalman update reads as no information there.  With ``frame_size`` the projected boxes are
    clipped to the frame first (`clipped_extents`): a vehicle the frame's edge cuts.

    ``bounded`` (K,4) marks sides that the observed side bounds without being the vehicle's: a
    member of a blob lies inside the blob, so a side of its box that would stick out of the blob's
    by more than the side noise is held to the blob's.  This is what measures two vehicles that
    reach a side alike (two wrecks of one lane, one behind the other): neither owns that side, yet
    neither can be beyond it, and without the bound both drift across the road together until
    their boxes leave the blob.
    """
    rel = np.asarray(rel_corners, dtype=float).reshape(-1, 8, 3)
    c = np.asarray(centres, dtype=float).reshape(-1, 2).copy()
    obs = np.asarray(observed, dtype=float).reshape(-1, 4)
    own = np.asarray(owned, dtype=bool).reshape(-1, 4)
    bound = np.zeros_like(own) if bounded is None else np.asarray(bounded, dtype=bool).reshape(-1, 4) & ~own
    k = c.shape[0]
    prior = np.eye(2) / prior_std_m**2
    info = np.broadcast_to(prior, (k, 2, 2))

    def extents(centre: np.ndarray) -> np.ndarray:
        if frame_size is None:
            return box_extents(cal, rel, centre)
        return clipped_extents(cal, rel, centre, frame_size)

    for _ in range(iterations):
        base, jac = extent_jacobian(extents, c)
        w = (own | (bound & (side_gaps(obs, base) < -side_std_px))) / side_std_px**2
        r = np.where(w > 0, obs - base, 0.0)
        info = np.einsum("ksa,ks,ksb->kab", jac, w, jac) + prior
        grad = np.einsum("ksa,ks,ks->ka", jac, w, r)
        c = c + np.linalg.solve(info, grad[..., None])[..., 0]
    return c, np.linalg.inv(info)
