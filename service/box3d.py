"""3D bounding box of a vehicle from its image contour (DESIGN.md step 4).

The paper's Algorithm 2 intersects the six tangent lines that the three vanishing points
``u, v, w`` cast on the contour, names the corners A..H for one viewing configuration and
picks the missing corner E from two candidates (``E_F`` or ``E_H``).  Its corner names only
fit one configuration (its last line also overwrites ``H``).  We solve the same problem in a
form that holds for every configuration:

* Each tangent line through a vanishing point is the image of a plane through the camera
  that contains that road direction and supports the vehicle.  Projected along that
  direction (``u``: onto the across/up plane, ``v``: along/up, ``w``: along/across), the box
  becomes a rectangle, the camera a point, and the tangent a line from that point touching
  one rectangle corner.  Which corner is *read off the line's normal*: the supporting line
  ``n·(q - P) = 0`` with the box on its positive side touches the corner minimising ``n·q``,
  i.e. the low bound of an axis where ``n`` is positive and the high bound where it is
  negative.  No case table of "coming / going / left / right" is needed.
* Each tangent is then one linear equation in the box bounds ``x0, x1, y0, y1, z1``
  (plane units, road frame of the calibration; ``z0 = 0``: a vehicle stands on the road).
  Six equations, five unknowns: for a true box they agree exactly; for a real silhouette the
  weighted least-squares solution is the consistent compromise that the paper's choice
  between ``E_F`` and ``E_H`` approximates.  The weights make residuals angles seen from
  the camera, so near and far tangents count alike, and favour tangents touching the
  bottom face (`TOP_TANGENT_WEIGHT`): real vehicles narrow upwards, and the footprint is
  what we measure.
* The eight corners are the projection of that road-aligned 3-D box, so every one of the
  twelve edges passes through its vanishing point by construction, including vanishing
  points far away or at infinity (we never dehomogenise one: tangents are found from the
  camera rays, in 3-D, not from vanishing point pixel coordinates).

The bottom face (corners 0-3) is the face on the road, chosen by the calibration's ``up``;
its centre projected to the road is the vehicle's position.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from service.calibration import Calibration
from service.geometry import image_to_road

# Contour points from cv2.findContours are centres of the outermost mask pixels.  A tangent
# touches the single most extreme of them, which on a slanted edge lies almost on the true
# outline, so by default tangents are not moved; ``edge_offset_px`` moves them outwards for
# sources whose outlines are known to sit inside the object.  (Measured on rasterised box
# silhouettes at 1080p: median corner error 0.7 px with 0, 1.0 px with 0.25, 1.2 px with 0.5.)
EDGE_OFFSET_PX = 0.0
# Relative weight of tangents touching the box's top face in the least squares.  Measured on
# rasterised silhouettes at 1080p: a car-like body with a cabin (half the length, 0.55 of the
# height) has its footprint centre off by a median 0.19 m with weight 1, 0.06 m with 0.3,
# 0.02 m with 0.1; true boxes keep a median corner error of 0.7 px at 1 and 0.3 but their
# worst case grows below 0.3 (5 px at 0.1).
TOP_TANGENT_WEIGHT = 0.3

# Corner order: bottom face 0-3, top face 4-7 with 4 above 0; 0-1 along u, 1-2 along v.
# Entry k gives (x bound, y bound, z bound) indices, 0 = low, 1 = high.
_CORNER_BOUNDS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.int64,
)
# Cross-section axes per family: u-tangents live in the (y, z) plane, v in (x, z), w in (x, y).
_FAMILY_AXES = np.array([[1, 2], [0, 2], [0, 1]], dtype=np.int64)
_CORNER_LUT = np.zeros((2, 2, 2), dtype=np.int64)
_CORNER_LUT[_CORNER_BOUNDS[:, 0], _CORNER_BOUNDS[:, 1], _CORNER_BOUNDS[:, 2]] = np.arange(8)
_FAM6 = np.repeat(np.arange(3), 2)
_AXES6 = np.repeat(_FAMILY_AXES, 2, axis=0)  # (6, 2): the two road axes of each tangent
_PZ6 = np.where(_AXES6[:, 1] == 2, 1.0, 0.0)  # camera point's second coordinate, in units of h
_FREE = np.array([0, 1, 2, 3, 5])  # unknown bounds: z0 is fixed on the road
_FAM_I = np.arange(3)[:, None, None]  # index grids picking each family's axes out of its rays
_SIDE_I = np.arange(2)[None, :, None]
# The corner tangent r touches, by which of its normal's two components are negative (the high bound on
# that axis; the family's own axis is free and taken at its low bound).
_TOUCHED = np.zeros((6, 2, 2), dtype=np.int64)
for _r in range(6):
    for _a in range(2):
        for _b in range(2):
            _bits = [0, 0, 0]
            _bits[_AXES6[_r, 0]], _bits[_AXES6[_r, 1]] = _a, _b
            _TOUCHED[_r, _a, _b] = _CORNER_LUT[tuple(_bits)]
# The 12 edges as corner pairs, grouped by the vanishing point they pass through.
EDGES_U = ((0, 1), (3, 2), (4, 5), (7, 6))
EDGES_V = ((1, 2), (0, 3), (5, 6), (4, 7))
EDGES_W = ((0, 4), (1, 5), (2, 6), (3, 7))


class Box3DError(ValueError):
    """A contour from which no 3D box can be built; the message says why."""


@dataclass(frozen=True, eq=False)
class Box3D:
    """A road-aligned 3D box seen in the image.

    ``corners`` (8,2) are image pixels, bottom face 0-3 (on the road), top face 4-7 with
    ``4`` above ``0``; edges 0-1 run along ``u`` (the traffic), 1-2 along ``v`` (across).
    ``bounds`` (6,) are ``x0, x1, y0, y1, z0, z1`` in the calibration's plane units (road
    frame: x along the traffic, y across, z up; ``z0 = 0``).  ``residual_px`` is the RMS
    distance in pixels between the box corners and the six tangent lines they should touch:
    zero for a perfect box silhouette, larger for shapes a box explains badly.
    """

    corners: np.ndarray
    bounds: np.ndarray
    residual_px: float

    @property
    def bottom(self) -> np.ndarray:
        """(4,2) image corners of the face on the road."""
        return self.corners[:4]

    @property
    def top(self) -> np.ndarray:
        return self.corners[4:]


def _as_points(contour: np.ndarray) -> np.ndarray:
    """(K, 2) points of a contour, int32 as `cv2.findContours` gives them or float64."""
    try:
        pts = np.asarray(contour)
        if pts.dtype.kind not in "iuf":
            pts = pts.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise Box3DError(f"contour must be an array of (x, y) pixel points, got {type(contour).__name__}") from exc
    if pts.ndim == 3 and pts.shape[1] == 1:  # cv2.findContours layout (K, 1, 2)
        pts = pts[:, 0, :]
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise Box3DError(f"contour must have shape (K, 2) or (K, 1, 2), got {pts.shape}")
    if len(pts) < 3:
        raise Box3DError(f"contour has {len(pts)} point(s); at least 3 non-collinear points are needed")
    if pts.dtype.kind == "f":
        pts = pts.astype(np.float64, copy=False)
        if not np.all(np.isfinite(pts)):
            raise Box3DError("contour contains NaN or infinite coordinates; expected finite pixel positions")
    elif pts.dtype != np.int32:
        if np.abs(pts).max() >= 2**31:
            raise Box3DError("contour coordinates are out of range; expected pixel positions")
        pts = pts.astype(np.int32)
    return pts


def _basis(cal: Calibration) -> np.ndarray:
    """(3,3) rows e_u, e_v, up: the road frame in camera-centred coordinates."""
    return np.stack([cal.e_u, cal.e_v, cal.up])


def _hull(pts: np.ndarray) -> np.ndarray:
    """(H, 2) float64 convex hull.  Integer contours go to OpenCV as they are; float ones
    through float32 for OpenCV's choice of hull vertices only, which are then taken at full
    precision."""
    if pts.dtype == np.int32:
        hull = cv2.convexHull(pts).reshape(-1, 2)
        area = cv2.contourArea(hull)
        hull = hull.astype(np.float64)
    else:
        idx = cv2.convexHull(pts.astype(np.float32), returnPoints=False).reshape(-1)
        hull = pts[idx]
        area = cv2.contourArea(hull.astype(np.float32))
    if len(hull) < 3 or abs(area) < 1e-6:
        raise Box3DError("contour is degenerate (all its points lie on one line); expected an outline with an area")
    return hull


_FRAMES: weakref.WeakKeyDictionary[Calibration, tuple[np.ndarray, np.ndarray]] = weakref.WeakKeyDictionary()


def _frame_of(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """`_basis` and the homogeneous vanishing points of a calibration, built once (it is frozen)."""
    got = _FRAMES.get(cal)
    if got is None:
        got = _FRAMES[cal] = (_basis(cal), cal.vanishing_points_h())
    return got


def _rays_road(cal: Calibration, pts: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Camera rays of image points (..., 2) in road-frame components (..., 3): e_u, e_v, up."""
    return (pts - cal.pp) @ basis[:, :2].T + cal.focal * basis[:, 2]


class _Batch:
    """Per-box failure reasons collected while the vectorised fit runs."""

    def __init__(self, n: int) -> None:
        self.reason: list[str | None] = [None] * n

    def fail(self, mask: np.ndarray, message: str) -> None:
        for i in np.flatnonzero(mask):
            if self.reason[i] is None:
                self.reason[i] = message

    @property
    def ok(self) -> np.ndarray:
        return np.array([r is None for r in self.reason])


def _fit_hulls(cal: Calibration, hulls: list[np.ndarray], offset_px: float, batch: _Batch) -> list[Box3D | None]:
    """Vectorised fit of many convex hulls at once (boxes whose fit fails come back None)."""
    nb = len(hulls)
    basis, vps = _frame_of(cal)
    h = abs(cal.offset)
    hmax = max(len(q) for q in hulls)
    # Pad each hull by repeating its first vertex: duplicates change no extreme angle.
    P = np.empty((nb, hmax, 2))
    for i, q in enumerate(hulls):
        P[i, : len(q)] = q
        P[i, len(q) :] = q[0]
    # --- tangent lines: extreme angles of the rays seen along each road direction ---------
    r = _rays_road(cal, P, basis)  # (B, H, 3)
    d = np.moveaxis(r[..., _FAMILY_AXES], 2, 1)  # (B, 3, H, 2) directions per cross-section
    with np.errstate(divide="ignore", invalid="ignore"):
        d /= np.sqrt(np.einsum("bfhk,bfhk->bfh", d, d))[..., None]
    on_vp = ~np.all(np.isfinite(d), axis=(1, 2, 3))  # a hull point sits exactly on a vanishing point
    batch.fail(on_vp, "a vanishing point lies on the contour; its tangent lines are undefined")
    d[on_vp] = [1.0, 0.0]  # placeholder so the batch's arithmetic stays finite
    m = d.sum(axis=2)  # mean direction: inside the cone of rays whenever the cone is under pi
    mn = np.sqrt(np.einsum("bfk,bfk->bf", m, m))
    m /= np.where(mn > 1e-12, mn, 1.0)[..., None]
    ang = np.arctan2(m[:, :, None, 0] * d[..., 1] - m[:, :, None, 1] * d[..., 0], np.einsum("bfk,bfhk->bfh", m, d))
    i_lo, i_hi = ang.argmin(axis=2), ang.argmax(axis=2)
    spread = ang.max(axis=2) - ang.min(axis=2)
    batch.fail(
        np.any((spread >= np.pi - 1e-9) | (mn <= 1e-12), axis=1),
        "a vanishing point lies inside or on the contour, so no tangent lines pass through it; "
        "expected a vehicle that does not surround a vanishing point in the image",
    )
    idx = np.stack([i_lo, i_hi], axis=2)  # (B, 3, 2)
    touch = P[np.arange(nb)[:, None, None], idx]  # (B, 3, 2, 2) image points where tangents touch
    if offset_px:
        # Move each touching point outwards, perpendicular to its image tangent line; the
        # line's direction toward the vanishing point is homogeneous-safe: vp_xy - vp_w * p.
        t = vps[None, :, None, :2] - vps[None, :, None, 2:3] * touch
        tn = np.sqrt(np.einsum("bfjk,bfjk->bfj", t, t))
        batch.fail(np.any(tn < 1e-9, axis=(1, 2)), "a vanishing point lies on the contour; its tangents are undefined")
        nrm = np.stack([-t[..., 1], t[..., 0]], axis=-1) / np.where(tn > 1e-9, tn, 1.0)[..., None]
        centre = P.mean(axis=1)[:, None, None, :]
        out = np.where(np.einsum("bfjk,bfjk->bfj", nrm, touch - centre) < 0, -1.0, 1.0)
        touch = touch + (offset_px * out)[..., None] * nrm
    rt = _rays_road(cal, touch, basis)  # (B, 3, 2, 3)
    dsel = rt[:, _FAM_I, _SIDE_I, _FAMILY_AXES[:, None, :]]  # (B, 3, 2, 2): each family's two road axes
    # Normal: the low tangent turned counter-clockwise, the high one clockwise, so that the
    # vehicle's rays lie on the positive side of both.
    n = np.stack([-dsel[..., 1], dsel[..., 0]], axis=-1)
    n[:, :, 1] *= -1.0
    n = (n / np.sqrt(np.einsum("bfjk,bfjk->bfj", n, n))[..., None]).reshape(nb, 6, 2)
    # --- one linear equation per tangent in the bounds (x0, x1, y0, y1, z0, z1) ----------
    # The supporting line n·(q - P) = 0 touches the corner that minimises n·q: the low bound
    # on an axis where n is positive, the high bound where it is negative.
    high = (n < 0).astype(np.int64)  # which bound of each axis the tangent touches
    bound = 2 * _AXES6[None] + high  # (B, 6, 2)
    A = np.zeros((nb, 6, 6))
    bi, ri = np.arange(nb)[:, None], np.arange(6)[None, :]
    A[bi, ri, bound[..., 0]] = n[..., 0]
    A[bi, ri, bound[..., 1]] = n[..., 1]
    rhs = n[..., 1] * _PZ6 * h  # n·P with P = (0, h) for u and v tangents, (0, 0) for w ones
    M = A[..., _FREE]  # z0 = 0: the vehicle stands on the road
    dead = ~batch.ok | ~np.all(np.isfinite(M), axis=(1, 2)) | ~np.all(np.isfinite(rhs), axis=1)
    batch.fail(dead, "the tangent lines are not finite; expected a contour of finite pixel positions")
    M[dead] = np.eye(6)[:, :5]  # failed boxes get a harmless system so the batched SVD runs
    rhs[dead] = 0.0
    # Tangents that touch the top face (bound z1) weigh less: real vehicles narrow upwards
    # (cabin, roof), so their top tangents agree least with a box, and the footprint is
    # what we measure.  Exact boxes are unaffected (all six equations agree).
    prior = np.where(bound[..., 1] == 5, TOP_TANGENT_WEIGHT, 1.0)
    w = prior.copy()
    sol = np.zeros((nb, 6))
    pz = _PZ6 * h
    for _ in range(2):  # second pass weights by 1/distance: residuals become angles
        Mw = M * w[..., None]
        U, s, Vt = np.linalg.svd(Mw, full_matrices=False)
        good = s[:, -1] > 1e-9 * s[:, 0]
        coef = np.einsum("bri,br->bi", U, rhs * w) / np.where(good[:, None], s, 1.0)
        sol[:, _FREE] = np.einsum("bij,bi->bj", Vt, coef)
        q0 = sol[bi, bound[..., 0]]
        q1 = sol[bi, bound[..., 1]] - pz
        w = prior / np.maximum(np.sqrt(q0 * q0 + q1 * q1), 1e-6 * max(h, 1.0))
    batch.fail(~good, "the tangent lines do not determine a box (degenerate view of the vehicle)")
    x0, x1, y0, y1, z1 = sol[:, 0], sol[:, 1], sol[:, 2], sol[:, 3], sol[:, 5]
    batch.fail(
        ~((x1 > x0) & (y1 > y0)),
        "the tangent lines give an inverted box (negative length or width); "
        "expected the outline of a vehicle seen from above the road",
    )
    batch.fail(
        ~((z1 > 0) & (z1 < h)),
        "the box height is not between the road and the camera; expected a vehicle below the camera on the road",
    )
    # --- corners: project the road-aligned box ------------------------------------------
    xyz = sol.reshape(nb, 3, 2)[:, np.arange(3), _CORNER_BOUNDS]  # (B, 8, 3)
    xyz[..., 2] -= h
    X = xyz @ basis
    batch.fail(np.any(X[..., 2] <= 1e-9 * h, axis=1), "part of the box lies behind the camera; expected it in view")
    zc = np.where(X[..., 2:3] > 1e-9 * h, X[..., 2:3], 1.0)
    corners = cal.pp + cal.focal * X[..., :2] / zc
    # Residual: pixel distance of each touching corner from its tangent line.  The bound on
    # the family's own axis is free (both ends of that edge lie on the line): take the low.
    pc = corners[bi, _TOUCHED[ri, high[..., 0], high[..., 1]]]  # (B, 6, 2)
    # Image line through each touching point (x, y, 1) and its vanishing point: their cross product,
    # written out (np.cross's own sequence of products, without building the homogeneous points).
    th = touch.reshape(nb, 6, 2)
    tx, ty = th[..., 0], th[..., 1]
    vx, vy, vz = (vps[_FAM6, k] for k in range(3))
    lines = np.stack([ty * vz - vy, vx - tx * vz, tx * vy - ty * vx], axis=-1)
    lines /= np.hypot(lines[..., 0], lines[..., 1])[..., None]
    resid = np.sqrt(np.mean((lines[..., 0] * pc[..., 0] + lines[..., 1] * pc[..., 1] + lines[..., 2]) ** 2, axis=1))
    ok = batch.ok
    return [Box3D(corners=corners[i], bounds=sol[i], residual_px=float(resid[i])) if ok[i] else None for i in range(nb)]


def boxes3d_from_contours(
    contours: list[np.ndarray], cal: Calibration, *, edge_offset_px: float = EDGE_OFFSET_PX
) -> tuple[list[Box3D | None], list[str | None]]:
    """3D boxes of many contours in one vectorised fit.

    Returns the boxes (None where no box fits) and, per contour, None or the reason it failed.
    """
    batch = _Batch(len(contours))
    hulls: list[np.ndarray] = []
    where: list[int] = []
    for i, c in enumerate(contours):
        try:
            hulls.append(_hull(_as_points(c)))
            where.append(i)
        except Box3DError as exc:
            batch.reason[i] = str(exc)
    boxes: list[Box3D | None] = [None] * len(contours)
    if hulls:
        sub = _Batch(len(hulls))
        for i, b, r in zip(where, _fit_hulls(cal, hulls, edge_offset_px, sub), sub.reason, strict=True):
            boxes[i] = b
            batch.reason[i] = r
    return boxes, batch.reason


def box3d_from_contour(
    contour: np.ndarray, cal: Calibration, *, raise_errors: bool = False, edge_offset_px: float = EDGE_OFFSET_PX
) -> Box3D | None:
    """The road-aligned 3D box of a vehicle from its contour (K,2) or (K,1,2) in pixels.

    Returns None for input that no box can explain (fewer than three points, NaN, a line, a
    vanishing point inside the silhouette, a box that would not stand on the road below the
    camera); with ``raise_errors=True`` raises `Box3DError` saying which.
    """
    boxes, reasons = boxes3d_from_contours([contour], cal, edge_offset_px=edge_offset_px)
    if boxes[0] is None and raise_errors:
        raise Box3DError(reasons[0])
    return boxes[0]


def road_corners_m(cal: Calibration, bounds: np.ndarray) -> np.ndarray:
    """(K,8,3) corners in road metres (x along, y across, z up) of boxes with ``bounds`` (K,6), in corner order."""
    b = np.asarray(bounds, dtype=float).reshape(-1, 3, 2)
    return b[:, np.arange(3), _CORNER_BOUNDS] * cal.metres_per_unit


def box_road_corners_m(cal: Calibration, box: Box3D) -> np.ndarray:
    """(8,3) corners in road metres (x along, y across, z up), in the box's corner order."""
    return road_corners_m(cal, box.bounds)[0]


def footprint_m(cal: Calibration, box: Box3D) -> np.ndarray:
    """(4,2) road coordinates in metres of the bottom face (the footprint)."""
    return image_to_road(cal, box.corners[:4])


def footprint_centre_m(cal: Calibration, box: Box3D) -> np.ndarray:
    """(2,) road position in metres: the centre of the footprint (a rectangle on the road)."""
    return footprint_m(cal, box).mean(axis=0)


def box_dimensions_m(cal: Calibration, box: Box3D) -> tuple[float, float, float]:
    """(length along the road, width across it, height) in metres."""
    x0, x1, y0, y1, z0, z1 = box.bounds * cal.metres_per_unit
    return float(x1 - x0), float(y1 - y0), float(z1 - z0)
