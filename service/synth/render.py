"""Rendering: the static background once, then per frame shadows and vehicles far to near.

Vehicles are shaded boxes (Lambert faces, a darker window band, lights), drawn with the
painter's algorithm; an id buffer drawn in the same order gives each vehicle's visible
fraction.  Truth and pixels come from the same state, so they agree exactly: vehicles and
shadows are drawn with exact coverage (`composite_polygons`, `darken_polygons`), each pixel
taking the share of it that a polygon covers.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.calibration_file import save_calibration
from service.output_folder import output_folder
from service.synth.camera import SynthCamera
from service.synth.motion import Agent, World
from service.synth.road import line_groups, render_background
from service.synth.scenes import SceneSpec, build_world
from service.synth.truth import (
    CameraTruth,
    CollisionTruth,
    LaneTruth,
    SceneTruth,
    StoppedTruth,
    VehicleTruth,
    save_truth,
)
from service.synth.vehicles import boxes3d, footprints

NEAR = 0.2  # metres: geometry closer to the camera plane is clipped
SHIFT = 4  # sub-pixel bits for cv2 polygon filling
SCALE = float(1 << SHIFT)
# Vehicles and shadows are drawn at this many samples per pixel side and averaged down: each pixel takes the
# share of it that the polygon covers.  (OpenCV's anti-aliased fill draws a one-pixel anti-aliased line
# round the filled polygon, which moved every outline about 0.6 px outwards of the geometry the truth
# records: far away, a metre of road.)  Windows larger than `SUPERSAMPLE_BUDGET` canvas pixels at that rate
# (vehicles near the camera, where a fraction of a pixel is millimetres) take fewer samples.
SUPERSAMPLE = 4
SUPERSAMPLE_BUDGET = 2_400_000


def _roi(polys: list[np.ndarray], w: int, h: int) -> tuple[int, int, int, int, int] | None:
    """Integer pixel window (x0, y0, x1, y1) holding polygons (k,2) of float pixels, inside a w x h frame,
    and the samples per pixel side to draw it with."""
    allp = np.concatenate(polys)
    x0, y0 = (max(int(math.floor(v)) - 1, 0) for v in allp.min(axis=0))
    x1 = min(int(math.ceil(allp[:, 0].max())) + 2, w)
    y1 = min(int(math.ceil(allp[:, 1].max())) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return None
    ss = max(1, min(SUPERSAMPLE, int(math.sqrt(SUPERSAMPLE_BUDGET / ((x1 - x0) * (y1 - y0))))))
    return x0, y0, x1, y1, ss


def inset_convex(polys: np.ndarray, d: float) -> np.ndarray:
    """Convex polygons (B,k,2), either winding, with every edge moved ``d`` inwards (the vertices where the
    moved neighbouring edges meet).  Polygons too thin for it, or degenerate, stay as they are."""
    p = np.asarray(polys, dtype=np.float64)
    k = p.shape[1]
    if k < 3:
        return p
    nxt, prv = (np.arange(k) + 1) % k, (np.arange(k) - 1) % k
    e = p[:, nxt] - p  # edge i: vertex i -> i+1
    ln = np.hypot(e[..., 0], e[..., 1])
    area2 = np.sum(p[..., 0] * p[:, nxt, 1] - p[:, nxt, 0] * p[..., 1], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = np.sign(area2)[:, None, None] * np.stack([-e[..., 1], e[..., 0]], axis=-1) / ln[..., None]
        c = np.einsum("bij,bij->bi", n, p) + d  # moved edge i: n_i . x = c_i
        na, ca = n[:, prv], c[:, prv]  # edge i-1, the other one through vertex i
        det = na[..., 0] * n[..., 1] - na[..., 1] * n[..., 0]
        out = np.stack([(ca * n[..., 1] - c * na[..., 1]) / det, (na[..., 0] * c - n[..., 0] * ca) / det], axis=-1)
        kept = np.einsum("bij,bij->bi", out[:, nxt] - out, e)
    # Degenerate (a zero edge, parallel neighbours) or thinner than 2d (a moved edge turns round).
    ok = (area2 != 0) & np.all(ln > 0, axis=1) & np.all(np.abs(det) > 1e-9, axis=1) & np.all(kept > 0, axis=1)
    return np.where(ok[:, None, None], out, p)


def _supersampled(polys: list[np.ndarray], x0: int, y0: int, ss: int) -> list[np.ndarray]:
    """Fixed-point polygons for the ``ss``-times canvas of the window at (x0, y0): pixel centres stay
    centres.  OpenCV's fill takes in every canvas pixel the outline touches, half a canvas pixel beyond the
    polygon, so its edges are moved in by that much (in one batch per vertex count)."""
    out: list[np.ndarray] = [np.empty(0)] * len(polys)
    for k in {len(q) for q in polys}:
        idx = [i for i, q in enumerate(polys) if len(q) == k]
        batch = inset_convex(np.clip(np.stack([polys[i] for i in idx]), -4e4, 4e4), 0.5 / ss)
        q = np.round(((batch - (x0, y0) + 0.5) * ss - 0.5) * SCALE).astype(np.int32)
        for j, i in enumerate(idx):
            out[i] = q[j]
    return out


def _canvas(img: np.ndarray, polys: list[np.ndarray]) -> tuple[tuple[int, int, int, int, int], list[np.ndarray]] | None:
    """The window of ``img`` that polygons (k,2 float pixels) touch with its samples per pixel side
    (`_roi`), and the polygons in fixed point on its supersampled canvas (`_supersampled`); None: none in view."""
    win = _roi(polys, img.shape[1], img.shape[0]) if polys else None
    if win is None:
        return None
    x0, y0, _, _, ss = win
    return win, _supersampled(polys, x0, y0, ss)


def composite_polygons(img: np.ndarray, polys: list[np.ndarray], colours: list[tuple[float, float, float]]) -> None:
    """Paint convex polygons (k,2 float pixels), later over earlier, onto ``img`` (BGR uint8) in place, each
    pixel blended by the exact share of it they cover (to 1/`SUPERSAMPLE` of a pixel)."""
    canvas = _canvas(img, polys)
    if canvas is None:
        return
    (x0, y0, x1, y1, ss), qs = canvas
    size = ((y1 - y0) * ss, (x1 - x0) * ss)
    col = np.zeros((*size, 3), np.uint8)
    cover = np.zeros(size, np.uint8)
    for q, c in zip(qs, colours, strict=True):
        cv2.fillConvexPoly(col, q, tuple(float(v) for v in c), cv2.LINE_8, SHIFT)
        cv2.fillConvexPoly(cover, q, 255, cv2.LINE_8, SHIFT)
    down = (x1 - x0, y1 - y0)
    # The canvas is black outside the polygons, so its average is the colour already weighted by cover.
    paint = cv2.resize(col, down, interpolation=cv2.INTER_AREA).astype(np.float32)
    alpha = cv2.resize(cover, down, interpolation=cv2.INTER_AREA).astype(np.float32) * (1.0 / 255.0)
    sub = img[y0:y1, x0:x1]
    sub[:] = np.clip(sub * (1.0 - alpha[..., None]) + paint + 0.5, 0, 255).astype(np.uint8)


def darken_polygons(img: np.ndarray, polys: list[np.ndarray], strengths: list[int]) -> None:
    """Multiply ``img`` (BGR uint8) in place by ``(255 - strength) / 255`` inside each polygon (k,2 float
    pixels; later ones replace earlier where they overlap), pixels by the share covered (`composite_polygons`)."""
    canvas = _canvas(img, polys)
    if canvas is None:
        return
    (x0, y0, x1, y1, ss), qs = canvas
    keep = np.full(((y1 - y0) * ss, (x1 - x0) * ss), 255, np.uint8)
    for q, strength in zip(qs, strengths, strict=True):
        cv2.fillConvexPoly(keep, q, 255 - strength, cv2.LINE_8, SHIFT)
    keep = cv2.resize(keep, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    sub = img[y0:y1, x0:x1]
    sub[:] = cv2.multiply(sub, cv2.cvtColor(keep, cv2.COLOR_GRAY2BGR), scale=1.0 / 255.0)


# faces: (corner indices, outward normal in the vehicle frame [forward, left, up])
FACES = {
    "top": ((4, 5, 6, 7), (0.0, 0.0, 1.0)),
    "front": ((0, 1, 5, 4), (1.0, 0.0, 0.0)),
    "right": ((1, 2, 6, 5), (0.0, -1.0, 0.0)),
    "rear": ((2, 3, 7, 6), (-1.0, 0.0, 0.0)),
    "left": ((3, 0, 4, 7), (0.0, 1.0, 0.0)),
}


def clip_near(pc: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (k,3) to ``z >= near``."""
    if np.all(pc[:, 2] >= near):
        return pc
    out = []
    k = len(pc)
    for i in range(k):
        a, b = pc[i], pc[(i + 1) % k]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _glow_sprite(size: int = 64) -> np.ndarray:
    r = np.linspace(-1, 1, size)
    xx, yy = np.meshgrid(r, r)
    d2 = xx**2 + yy**2
    return (np.exp(-d2 * 6.0) + 0.6 * np.exp(-d2 * 40.0)).astype(np.float32)


@dataclass
class VehicleView:
    """What one frame's render knows about a vehicle (for the truth)."""

    agent: Agent
    box_world: np.ndarray  # (8,3)
    box_px: np.ndarray | None  # (8,2) or None when a corner is behind the camera
    hull: np.ndarray  # (k,2) silhouette polygon, pixels
    area: float
    depth: float


class FrameRenderer:
    def __init__(self, spec: SceneSpec, background: np.ndarray) -> None:
        self.spec = spec
        self.cam: SynthCamera = spec.camera
        self.bg = background
        self.h, self.w = background.shape[:2]
        self.sun = spec.lighting.sun
        self.night = spec.lighting.night
        self.glow = _glow_sprite()
        self._Rt, self._t = self.cam.R.T.copy(), self.cam.t.copy()
        self._f, self._pp = self.cam.focal, np.array(self.cam.pp)
        self.haze_col = np.array([24, 16, 12.0]) if self.night else np.array([200, 190, 180.0])
        rng = np.random.default_rng(spec.seed + 424242)
        # A bank of sensor-noise frames (positive and negative parts), cycled.
        self.noise: list[tuple[np.ndarray, np.ndarray]] = []
        if spec.noise_sigma > 0:
            for _ in range(8):
                n = np.round(rng.normal(0, spec.noise_sigma, (self.h, self.w, 3)))
                self.noise.append((np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)))

    # -- geometry -------------------------------------------------------------------
    def views(self, agents: list[Agent]) -> list[VehicleView]:
        if not agents:
            return []
        X = np.array([a.X for a in agents])
        Y = np.array([a.Y for a in agents])
        hd = np.array([a.heading for a in agents])
        L = np.array([a.body.length for a in agents])
        W = np.array([a.body.width for a in agents])
        H = np.array([a.body.height for a in agents])
        boxes = boxes3d(footprints(X, Y, hd, L, W), H)
        pc = self.cam.to_camera(boxes.reshape(-1, 3)).reshape(-1, 8, 3)
        out = []
        for i, a in enumerate(agents):
            z = pc[i, :, 2]
            if np.all(z < NEAR):
                continue
            if np.all(z >= NEAR):
                px = self.cam.project_camera(pc[i])
                pts = px
                box_px = px
            else:
                # silhouette of the clipped box: clip every face, keep all the vertices
                box_px = None
                parts = [clip_near(pc[i, list(idx)]) for idx, _ in FACES.values()]
                parts.append(clip_near(pc[i, [0, 1, 2, 3]]))
                allp = np.concatenate([p for p in parts if len(p)], axis=0)
                pts = self.cam.project_camera(allp)
            hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
            x0, y0 = hull.min(axis=0)
            x1, y1 = hull.max(axis=0)
            if x1 < 0 or y1 < 0 or x0 > self.w - 1 or y0 > self.h - 1:
                continue
            centre = boxes[i].mean(axis=0)
            depth = float(np.linalg.norm(centre - self.cam.centre))
            out.append(VehicleView(a, boxes[i], box_px, hull, float(cv2.contourArea(hull.astype(np.float32))), depth))
        out.sort(key=lambda v: -v.depth)  # painter's order: far to near
        return out

    def _poly_px(self, world_pts: np.ndarray) -> np.ndarray | None:
        pc = world_pts @ self._Rt + self._t
        if pc[:, 2].min() < NEAR:
            pc = clip_near(pc)
            if len(pc) < 3:
                return None
        px = pc[:, :2] * (self._f / pc[:, 2:3]) + self._pp
        # keep coordinates in a range cv2 accepts after the sub-pixel shift
        return np.clip(px, -4 * self.w, 5 * self.w)

    # -- drawing --------------------------------------------------------------------

    def _shadow(self, img: np.ndarray, v: VehicleView) -> None:
        """Cast shadow (sun) and contact shadow (ambient occlusion), darkened in one ROI pass."""
        fp = v.box_world[:4]
        polys: list[tuple[np.ndarray, int]] = []
        if not self.night and self.sun[2] > 0.1:
            top = v.box_world[4:]
            sh = top - (top[:, 2:3] / self.sun[2]) * self.sun
            pts2 = np.concatenate([fp[:, :2], sh[:, :2]]).astype(np.float32)
            hull = cv2.convexHull(pts2).reshape(-1, 2).astype(np.float64)
            p = self._poly_px(np.column_stack([hull, np.zeros(len(hull))]))
            if p is not None:
                polys.append((p, 115))  # to 55 %
        c = fp.sum(axis=0) * 0.25
        p = self._poly_px(c + (fp - c) * np.array([1.06, 1.06, 0.0]))
        if p is not None:
            polys.append((p, 140 if not self.night else 102))
        if polys:  # the contact shadow (darker) last, replacing the cast one where they overlap
            darken_polygons(img, [q for q, _ in polys], [k for _, k in polys])

    def _shade(self, colour: np.ndarray, normal: np.ndarray, haze: float) -> tuple[float, float, float]:
        if self.night:
            lit = 0.22 + 0.05 * max(0.0, float(normal[2]))
        else:
            sun = self.sun
            lit = 0.5 + 0.55 * max(0.0, float(normal[0] * sun[0] + normal[1] * sun[1] + normal[2] * sun[2]))
            lit += 0.08 * float(normal[2])
        hz = self.haze_col
        return tuple(min(float(colour[k]) * lit, 255.0) * (1 - haze) + float(hz[k]) * haze for k in range(3))

    def _vehicle(self, img: np.ndarray, v: VehicleView) -> None:
        a = v.agent
        b = v.box_world
        c, s = math.cos(a.heading), math.sin(a.heading)
        fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        up = np.array([0.0, 0.0, 1.0])
        haze = 1 - math.exp(-v.depth / 900.0)
        body = np.array(a.body.colour)
        glass = np.array([52.0, 44.0, 40.0]) if not self.night else np.array([14.0, 12.0, 12.0])
        cam_c = self.cam.centre
        kind = a.body.kind
        H = a.body.height
        # Collect every polygon of the visible faces, then project them all at once.
        polys: list[tuple[np.ndarray, tuple[float, float, float]]] = []
        lights: list[tuple[np.ndarray, tuple[float, float, float], float]] = []
        for name, (idx, n_local) in FACES.items():
            n = n_local[0] * fwd + n_local[1] * left + n_local[2] * up
            quad = b[list(idx)]
            if float((cam_c - quad.sum(axis=0) * 0.25) @ n) <= 0:
                continue  # back face
            polys.append((quad, self._shade(body, n, haze)))
            if name == "top":
                continue
            # face frame: p(a, z) = q0 + a*(q1 - q0) + z*H*up  (a in [0,1] along the bottom edge)
            q0, q1 = quad[0], quad[1]
            win = _window(kind, name)
            if win is not None:
                a0, a1, z0, z1 = win
                e = q1 - q0
                pts = np.array(
                    [
                        q0 + a0 * e + z0 * H * up,
                        q0 + a1 * e + z0 * H * up,
                        q0 + a1 * e + z1 * H * up,
                        q0 + a0 * e + z1 * H * up,
                    ]
                )
                gc = self._shade(glass, n, haze)
                if not self.night:
                    gc = (gc[0] + 10, gc[1] + 10, gc[2] + 10)
                polys.append((pts, gc))
            if self.night and name in ("front", "rear"):
                zl = (0.3 if name == "front" else 0.4) * H
                for frac in (0.15, 0.85):
                    p = q0 + frac * (q1 - q0) + zl * up + 0.01 * n
                    if name == "front":
                        lights.append((p, (235.0, 245.0, 255.0), 0.11))
                    else:
                        lights.append((p, (40.0, 40.0, 230.0), 0.08))
        if v.box_px is not None:
            allw = np.concatenate([p for p, _ in polys])
            pc = allw @ self.cam.R.T + self.cam.t
            uv = np.clip(pc[:, :2] * (self.cam.focal / pc[:, 2:3]) + np.array(self.cam.pp), -4 * self.w, 5 * self.w)
            cuts = np.cumsum([len(p) for p, _ in polys])[:-1]
            px_polys = np.split(uv, cuts)
            colours = [c for _, c in polys]
        else:
            px_polys, colours = [], []
            for p, col in polys:
                q = self._poly_px(p)
                if q is not None:
                    px_polys.append(q)
                    colours.append(col)
        composite_polygons(img, px_polys, colours)
        for p, col, r in lights:
            self._light(img, p, col, r)

    def _light(self, img: np.ndarray, p: np.ndarray, col: tuple[float, float, float], radius_m: float) -> None:
        pc = self.cam.to_camera(p[None])[0]
        if pc[2] < NEAR:
            return
        uv = self.cam.project_camera(pc)
        f = self.cam.focal
        r = max(1.0, f * radius_m / pc[2])
        colour = col if self.night else tuple(0.6 * c for c in col)
        if -50 < uv[0] < self.w + 50 and -50 < uv[1] < self.h + 50:
            cv2.circle(
                img,
                (int(round(uv[0] * SCALE)), int(round(uv[1] * SCALE))),
                int(r * SCALE),
                colour,
                -1,
                cv2.LINE_AA,
                SHIFT,
            )
        if not self.night:
            return
        g = int(min(300, max(5, f * radius_m * 4 / pc[2])))
        x0, y0 = int(uv[0]) - g, int(uv[1]) - g
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + 2 * g + 1, self.w), min(y0 + 2 * g + 1, self.h)
        if xb <= xa or yb <= ya:
            return
        spr = cv2.resize(self.glow, (2 * g + 1, 2 * g + 1), interpolation=cv2.INTER_LINEAR)
        spr = spr[ya - y0 : yb - y0, xa - x0 : xb - x0]
        sub = img[ya:yb, xa:xb].astype(np.float32)
        sub += spr[..., None] * (np.array(col, np.float32) * 0.55)
        img[ya:yb, xa:xb] = np.clip(sub, 0, 255).astype(np.uint8)

    def render(self, frame_index: int, agents: list[Agent]) -> tuple[np.ndarray, list[tuple[VehicleView, dict]]]:
        img = self.bg.copy()
        views = self.views(agents)
        for v in views:
            self._shadow(img, v)
        for v in views:
            self._vehicle(img, v)
        if self.noise:
            pos, neg = self.noise[frame_index % len(self.noise)]
            cv2.add(img, pos, dst=img)
            cv2.subtract(img, neg, dst=img)
        return img, self._visibility(views)

    def _visibility(self, views: list[VehicleView]) -> list[tuple[VehicleView, dict]]:
        """Per vehicle: silhouette box in the frame, visible fraction, fully visible.

        Views are in painter's order, so a vehicle is covered by the hulls after it; each
        vehicle's region of interest is rasterised with those of the later hulls that reach it.
        """
        polys, boxes = [], []
        for v in views:
            polys.append(np.round(np.clip(v.hull, -4 * self.w, 5 * self.w) * SCALE).astype(np.int32))
            boxes.append((v.hull[:, 0].min(), v.hull[:, 1].min(), v.hull[:, 0].max(), v.hull[:, 1].max()))
        out = []
        for k, v in enumerate(views):
            bx0, by0, bx1, by1 = boxes[k]
            x0, y0 = max(int(math.floor(bx0)) - 1, 0), max(int(math.floor(by0)) - 1, 0)
            x1, y1 = min(int(math.ceil(bx1)) + 2, self.w), min(int(math.ceil(by1)) + 2, self.h)
            if x1 <= x0 or y1 <= y0:
                continue
            off = np.array([x0, y0], np.int32) * int(SCALE)
            own = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.fillConvexPoly(own, polys[k] - off, 1, cv2.LINE_8, SHIFT)
            n_own = int(cv2.countNonZero(own))
            if n_own == 0:
                continue
            for j in range(k + 1, len(views)):
                ox0, oy0, ox1, oy1 = boxes[j]
                if ox1 < x0 or oy1 < y0 or ox0 > x1 or oy0 > y1:
                    continue
                cv2.fillConvexPoly(own, polys[j] - off, 0, cv2.LINE_8, SHIFT)
            n_vis = int(cv2.countNonZero(own))
            inside = bool(bx0 >= 0 and by0 >= 0 and bx1 <= self.w - 1 and by1 <= self.h - 1)
            box = [
                float(max(bx0, 0.0)),
                float(max(by0, 0.0)),
                float(min(bx1, self.w - 1.0)),
                float(min(by1, self.h - 1.0)),
            ]
            frac = n_vis / n_own if inside else n_vis / max(v.area, float(n_own))
            out.append(
                (
                    v,
                    {
                        "image_box": box,
                        "visible_frac": float(min(frac, 1.0)),
                        "fully_visible": inside and n_vis == n_own,
                    },
                )
            )
        return out


def _window(kind: str, face: str) -> tuple[float, float, float, float] | None:
    """(a0, a1, z0, z1): the window band on a face, fractions of its width and height.

    Side faces run rear to front on the right side and front to rear on the left side
    (corner order), so the band is mirrored there.
    """
    if kind == "truck":
        if face == "front":
            return (0.06, 0.94, 0.6, 0.86)
        if face == "right":
            return (0.02, 0.12, 0.6, 0.84)  # cab window, near the front (corner 1 is front-right)
        if face == "left":
            return (0.88, 0.98, 0.6, 0.84)
        return None
    if kind == "van":
        if face in ("front", "rear"):
            return (0.08, 0.92, 0.58, 0.88) if face == "front" else (0.1, 0.9, 0.6, 0.85)
        return (0.08, 0.55, 0.58, 0.85) if face == "right" else (0.45, 0.92, 0.58, 0.85)
    if face in ("front", "rear"):
        return (0.1, 0.9, 0.56, 0.9)
    return (0.18, 0.8, 0.56, 0.88)


@dataclass
class RenderResult:
    out_dir: Path
    n_frames: int
    seconds: float
    truth: SceneTruth


class _VideoSink:
    """cv2.VideoWriter fed from a thread: encoding (cv2 releases the GIL) overlaps rendering."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not self.writer.isOpened():
            raise RuntimeError(f"cannot open a video writer for {path} (codec mp4v, {size[0]}x{size[1]})")
        self.queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=6)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            img = self.queue.get()
            if img is None:
                return
            try:
                self.writer.write(img)
            except BaseException as err:  # surfaced in close()
                self.error = err

    def write(self, img: np.ndarray) -> None:
        self.queue.put(img)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join()
        self.writer.release()
        if self.error is not None:
            raise RuntimeError(f"writing the video failed: {self.error}")


def _lane_of(world: World, y: float) -> int:
    return min(world.lanes, key=lambda ln: abs(ln.centre_y - y)).id


def render_scene(spec: SceneSpec, out_dir: str | Path, progress: bool = True, write_video: bool = True) -> RenderResult:
    """Simulate and render ``spec``; write video.mp4, calibration.json, lines.json, truth.json."""
    t_start = time.perf_counter()
    out = output_folder(out_dir, "the scene")
    cam = spec.camera
    world = build_world(spec)
    bg = render_background(cam, spec.road, spec.lighting, spec.seed)
    renderer = FrameRenderer(spec, bg)
    writer = _VideoSink(out / "video.mp4", spec.fps, (cam.width, cam.height)) if write_video else None
    vehicles: dict[int, VehicleTruth] = {}
    n = spec.n_frames
    sx, sy = cam.road_signs

    def record(f: int, t: float, agents: list[Agent]) -> None:
        img, vis = renderer.render(f, agents)
        if writer is not None:
            writer.write(img)
        for v, info in vis:
            a = v.agent
            vt = vehicles.get(a.id)
            if vt is None:
                vt = VehicleTruth(
                    id=a.id,
                    cls=a.body.cls,
                    kind=a.body.kind,
                    length_m=a.body.length,
                    width_m=a.body.width,
                    height_m=a.body.height,
                    colour_bgr=a.body.colour,
                )
                vehicles[a.id] = vt
            road_xy = cam.world_to_road(np.array([a.X, a.Y]))
            vt.frame.append(f)
            vt.t.append(round(t, 6))
            vt.x_m.append(round(float(road_xy[0]), 5))
            vt.y_m.append(round(float(road_xy[1]), 5))
            vt.speed_kmh.append(round(a.speed * 3.6, 4))
            vt.heading.append(round(math.degrees(float(cam.heading_to_road(a.heading))), 4))
            vt.lane.append(_lane_of(world, a.Y))
            fp = cam.world_to_road(v.box_world[:4, :2])
            vt.footprint_m.append([(round(float(p[0]), 5), round(float(p[1]), 5)) for p in fp])
            vt.image_box.append(tuple(round(c, 3) for c in info["image_box"]))
            vt.box3d_px.append(
                None if v.box_px is None else [(round(float(p[0]), 6), round(float(p[1]), 6)) for p in v.box_px]
            )
            vt.visible_frac.append(round(info["visible_frac"], 4))
            vt.fully_visible.append(bool(info["fully_visible"]))
        if progress and (f % 25 == 0 or f == n - 1):
            el = time.perf_counter() - t_start
            print(f"\r{spec.name}: frame {f + 1}/{n}  {el:5.1f} s", end="", file=sys.stderr, flush=True)

    try:
        world.run(spec.duration, spec.fps, spec.substeps, record)
    finally:
        if writer is not None:
            writer.close()
    if progress:
        print(file=sys.stderr)

    def road_pt(xy: tuple[float, float]) -> tuple[float, float]:
        r = cam.world_to_road(np.array(xy))
        return (round(float(r[0]), 5), round(float(r[1]), 5))

    collisions = []
    for c in world.collisions:
        if c.t > spec.duration:
            continue
        fps_ = cam.world_to_road(c.footprints)
        collisions.append(
            CollisionTruth(
                t=round(c.t, 6),
                frame=int(math.ceil(c.t * spec.fps - 1e-9)),
                vehicles=(c.a, c.b),
                type=c.kind,
                location_m=road_pt(c.location),
                footprints_m=tuple([[(float(p[0]), float(p[1])) for p in q] for q in fps_]),
                speeds_kmh=(c.speeds[0] * 3.6, c.speeds[1] * 3.6),
            )
        )
    stopped = []
    seen: set[int] = set()
    for a in _all_agents(world):
        if a.t_stop is not None and a.id not in seen and a.t_stop <= spec.duration and a.stop_reason:
            seen.add(a.id)
            stopped.append(
                StoppedTruth(id=a.id, t_stop=round(a.t_stop, 6), location_m=road_pt((a.X, a.Y)), reason=a.stop_reason)
            )
    lanes = [
        LaneTruth(
            id=ln.id,
            index=ln.index,
            centre_y_m=float(sy * ln.centre_y),
            width_m=ln.width,
            direction=int(sx * ln.direction),
        )
        for ln in world.lanes
    ]
    truth = SceneTruth(
        scene=spec.name,
        seed=spec.seed,
        fps=spec.fps,
        n_frames=n,
        duration_s=spec.duration,
        image_size=(cam.width, cam.height),
        camera=CameraTruth(**cam.params(), focal_px=cam.focal, road_signs=cam.road_signs),
        lanes=lanes,
        speed_limit_kmh=spec.speed_limit_kmh,
        vehicles=sorted(vehicles.values(), key=lambda v: v.id),
        collisions=collisions,
        stopped=sorted(stopped, key=lambda s: s.t_stop),
    )
    save_truth(truth, out / "truth.json")
    cal = cam.calibration()
    save_calibration(cal, out / "calibration.json")
    cal_doc = json.loads((out / "calibration.json").read_text())
    cal_doc["image_size"] = [cam.width, cam.height]
    (out / "calibration.json").write_text(json.dumps(cal_doc, indent=1))
    (out / "calibration.json").chmod(0o644)  # save_calibration's temp file is private
    lines = line_groups(cam, spec.road, np.random.default_rng(spec.seed + 99), noise_px=0.5)
    (out / "lines.json").write_text(json.dumps(lines, indent=1))
    return RenderResult(out, n, time.perf_counter() - t_start, truth)


def _all_agents(world: World) -> list[Agent]:
    return list(world.agents) + list(world.retired)
