"""The road: lane layout, markings, and the static background image (rendered once).

The carriageway runs along world X.  Traffic keeps right: lanes for travel towards +X lie
at Y below the road's centre line, lanes towards -X above it, separated by a painted
median.  Lane ``k = 0`` of each direction is its outer (slow) lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.synth.camera import SynthCamera

SKY_DISTANCE_M = 2500.0  # ground farther than this is drawn as haze/sky (no useful detail)


@dataclass(frozen=True)
class Lane:
    id: int
    direction: int  # +1: traffic towards world +X; -1: towards -X
    index: int  # 0 = outer (slow) lane of its direction
    centre_y: float  # world Y of the lane centre, metres
    width: float


@dataclass(frozen=True)
class Marking:
    y: float  # world Y of the line's centre
    width: float
    dashed: bool


@dataclass(frozen=True)
class RoadSpec:
    lanes_pos: int = 2  # lanes towards +X
    lanes_neg: int = 2  # lanes towards -X
    lane_width: float = 3.5
    median_m: float = 1.0
    shoulder_m: float = 2.5
    offset_y: float = 0.0  # world Y of the road's centre line
    dash_m: float = 3.0
    gap_m: float = 6.0
    dash_phase_m: float = 0.0
    joint_spacing_m: float = 25.0  # transverse seams across the whole road (expansion joints)
    lamp_spacing_m: float = 40.0  # street lamps (visible only at night)

    @property
    def period(self) -> float:
        return self.dash_m + self.gap_m

    def lanes(self) -> list[Lane]:
        out: list[Lane] = []
        half = self.median_m / 2.0
        for k in range(self.lanes_pos):
            y = self.offset_y - half - (self.lanes_pos - k - 0.5) * self.lane_width
            out.append(Lane(len(out), +1, k, y, self.lane_width))
        for k in range(self.lanes_neg):
            y = self.offset_y + half + (self.lanes_neg - k - 0.5) * self.lane_width
            out.append(Lane(len(out), -1, k, y, self.lane_width))
        return out

    @property
    def y_min(self) -> float:
        """World Y of the carriageway's outer edge on the +X side (edge line centre)."""
        return self.offset_y - self.median_m / 2.0 - self.lanes_pos * self.lane_width

    @property
    def y_max(self) -> float:
        return self.offset_y + self.median_m / 2.0 + self.lanes_neg * self.lane_width

    def markings(self) -> list[Marking]:
        half = self.median_m / 2.0
        out: list[Marking] = []
        for sign, n in ((-1, self.lanes_pos), (+1, self.lanes_neg)):
            if n == 0:
                continue
            inner = self.offset_y + sign * half
            out.append(Marking(inner, 0.15, False))
            for k in range(1, n):
                out.append(Marking(inner + sign * k * self.lane_width, 0.15, True))
            out.append(Marking(inner + sign * n * self.lane_width, 0.2, False))
        return out

    def dashed_on(self, x: np.ndarray) -> np.ndarray:
        return np.mod(x - self.dash_phase_m, self.period) < self.dash_m


def _value_noise(rng: np.random.Generator, size: int, octaves: tuple[int, ...]) -> np.ndarray:
    """Tileable smooth noise in [-1, 1] (sum of upsampled random grids)."""
    acc = np.zeros((size, size), np.float32)
    total = 0.0
    for cells in octaves:
        g = rng.standard_normal((cells, cells)).astype(np.float32)
        g = np.tile(g, (3, 3))
        up = cv2.resize(g, (size * 3, size * 3), interpolation=cv2.INTER_CUBIC)[size : 2 * size, size : 2 * size]
        w = 1.0 / math.sqrt(cells)
        acc += w * up
        total += w
    acc /= total
    return np.clip(acc / (3 * acc.std() + 1e-6), -1, 1)


@dataclass(frozen=True)
class Lighting:
    night: bool = False
    sun_azimuth_deg: float = 35.0
    sun_elevation_deg: float = 50.0

    @property
    def sun(self) -> np.ndarray:
        az, el = math.radians(self.sun_azimuth_deg), math.radians(self.sun_elevation_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def render_background(cam: SynthCamera, road: RoadSpec, light: Lighting, seed: int, supersample: int = 2) -> np.ndarray:
    """The static scene (road, shoulders, grass, sky) as a BGR uint8 image.

    Every pixel's ray is intersected with the road plane and shaded from world
    coordinates, supersampled ``supersample``^2 times so that far markings are antialiased.
    """
    rng = np.random.default_rng(seed + 7919)
    tex_fine = _value_noise(rng, 256, (64, 128))  # 5 cm cells over 12.8 m
    tex_coarse = _value_noise(rng, 256, (4, 8, 16))  # 1 m cells over 256 m
    w, h = cam.width, cam.height
    ss = max(1, int(supersample))
    out = np.empty((h * ss, w * ss, 3), np.float32)
    f = cam.focal
    # Rays are separable: d = R0 * a(u) + R1 * b(v) + R2 with a, b the normalised pixel offsets.
    a = (((np.arange(w * ss) + 0.5) / ss - 0.5 - cam.pp[0]) / f).astype(np.float32)
    rows_per_chunk = max(1, 400000 // (w * ss))
    for r0 in range(0, h * ss, rows_per_chunk):
        r1 = min(h * ss, r0 + rows_per_chunk)
        b = (((np.arange(r0, r1) + 0.5) / ss - 0.5 - cam.pp[1]) / f).astype(np.float32)
        d = [(cam.R[0, k] * a[None, :] + cam.R[1, k] * b[:, None] + cam.R[2, k]).astype(np.float32) for k in range(3)]
        out[r0:r1] = _shade(cam, road, light, d, tex_fine, tex_coarse)
    if ss > 1:
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(out, 0, 255).astype(np.uint8)


def _sample(tex: np.ndarray, x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
    n = tex.shape[0]
    i = (np.floor(x * (1.0 / cell)).astype(np.int32)) & (n - 1)
    j = (np.floor(y * (1.0 / cell)).astype(np.int32)) & (n - 1)
    return tex[j, i]


def _shade(
    cam: SynthCamera, road: RoadSpec, light: Lighting, d: list[np.ndarray], tex_fine: np.ndarray, tex_coarse: np.ndarray
) -> np.ndarray:
    """Colours (rows, cols, 3) float32 for world ray directions ``d`` = [dx, dy, dz] (unnormalised)."""
    dx, dy, dz = d
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(dz < -1e-9 * norm, np.float32(-cam.height_m) / dz, np.float32(np.inf))
    dist = s * norm  # distance from the camera along the ray
    ground = dist < SKY_DISTANCE_M
    s = np.where(ground, s, 0).astype(np.float32)
    X = dx * s
    Y = dy * s
    dist = np.where(ground, dist, SKY_DISTANCE_M).astype(np.float32)
    col = np.empty(X.shape + (3,), np.float32)

    # Texture detail fades with distance: it cannot be resolved far away and would alias.
    nf = _sample(tex_fine, X, Y, 0.05) * np.exp(-dist / 25.0)
    nc = _sample(tex_coarse, X, Y, 1.0) * np.exp(-dist / 250.0)

    on_carriage = (road.y_min - 0.1 <= Y) & (road.y_max + 0.1 >= Y)
    paved = (road.y_min - road.shoulder_m <= Y) & (road.y_max + road.shoulder_m >= Y)
    asphalt = np.array([92, 94, 97], np.float32)
    shoulder = np.array([108, 110, 112], np.float32)
    grass = np.array([52, 112, 78], np.float32)
    col[:] = grass + (14 * nf + 16 * nc)[..., None] * np.array([0.6, 1.0, 0.7], np.float32)
    base = np.where(on_carriage[..., None], asphalt, shoulder)
    tex = (10 * nf + 8 * nc)[..., None]
    col = np.where(paved[..., None], base + tex, col)
    # Wheel tracks: slightly darker bands in each lane.
    lane_ys = np.sort(np.array([ln.centre_y for ln in road.lanes()], np.float32))
    if len(lane_ys):
        nearest = lane_ys[np.searchsorted((lane_ys[1:] + lane_ys[:-1]) / 2, Y)]
        off = np.abs(np.abs(Y - nearest) - 0.9)
        col -= (3.0 * ((off < 0.4) & on_carriage))[..., None]
    # Transverse joints (dark seams across the whole paved width).
    if road.joint_spacing_m > 0:
        ph = np.mod(X, road.joint_spacing_m)
        seam = (np.minimum(ph, road.joint_spacing_m - ph) < 0.06) & paved
        col[seam] = np.array([55, 56, 58], np.float32)
    # Lane markings.
    white = np.array([225, 228, 230], np.float32)
    dash = road.dashed_on(X)
    for m in road.markings():
        hit = np.abs(Y - m.y) < m.width / 2.0
        if m.dashed:
            hit &= dash
        hit &= ground
        col[hit] = white + 5 * nf[hit, None]

    if light.night:
        col *= 0.16
        col += np.array([6, 3, 2], np.float32)
        if road.lamp_spacing_m > 0:
            # Pools of light from lamps on the +X side shoulder.
            lx = np.round(X / road.lamp_spacing_m) * road.lamp_spacing_m
            ly = road.y_min - road.shoulder_m * 0.6
            r2 = (X - lx) ** 2 + (Y - ly) ** 2
            pool = np.exp(-r2 / (2 * 7.0**2)) * np.where(paved, 1.0, 0.3).astype(np.float32)
            col *= (1 + 2.2 * pool)[..., None]
            col += (pool * 18)[..., None] * np.array([0.6, 0.85, 1.0], np.float32)

    # Haze towards the horizon, then the sky.
    haze_col = np.array([200, 190, 180], np.float32) if not light.night else np.array([24, 16, 12], np.float32)
    haze = (1 - np.exp(-dist / 900.0))[..., None]
    col = col * (1 - haze) + haze_col * haze
    sky = ~ground
    if np.any(sky):
        elev = np.clip(dz[sky] / norm[sky], 0, 1)[:, None]
        if light.night:
            sky_col = np.array([26, 16, 12], np.float32) * (1 - elev) + np.array([20, 8, 4], np.float32) * elev
        else:
            sky_col = haze_col * (1 - elev) + np.array([225, 170, 120], np.float32) * elev
        blend = np.clip(elev * 30, 0, 1)
        col[sky] = sky_col * blend + haze_col * (1 - blend)
    return col


def visible_x_range(cam: SynthCamera, road: RoadSpec, max_dist: float = 260.0) -> tuple[float, float]:
    """World X interval of the carriageway that is seen in the image (within max_dist)."""
    u = np.linspace(0, cam.width - 1, 97)
    v = np.linspace(0, cam.height - 1, 61)
    uu, vv = np.meshgrid(u, v)
    g = cam.image_to_ground(np.column_stack([uu.ravel(), vv.ravel()]))
    ok = np.isfinite(g[:, 0])
    g = g[ok]
    on = (g[:, 1] > road.y_min - 5) & (g[:, 1] < road.y_max + 5) & (np.hypot(g[:, 0], g[:, 1]) < max_dist)
    xs = g[on, 0]
    # Rays beyond max_dist that hit the road also count: the far end is then max_dist.
    far = (g[:, 1] > road.y_min - 5) & (g[:, 1] < road.y_max + 5) & (np.hypot(g[:, 0], g[:, 1]) >= max_dist)
    if np.any(far):
        xs = np.append(xs, np.sign(g[far, 0]) * np.sqrt(np.maximum(max_dist**2 - g[far, 1] ** 2, 0)))
    if xs.size == 0:
        raise ValueError(
            "the road is not visible from this camera; expected the carriageway (world Y "
            f"{road.y_min:.1f}..{road.y_max:.1f} m) below the horizon; change yaw, pitch or the road offset"
        )
    return float(xs.min()), float(xs.max())


def default_road_offset(cam: SynthCamera, fraction: float = 0.5) -> float:
    """A road centre line through the ground point of the image's central column.

    ``fraction`` picks the image row (0 top, 1 bottom) whose ground point sets the offset.
    """
    v = cam.pp[1] + (fraction - 0.5) * cam.height
    for vv in (v, cam.height * 0.75, cam.height - 1):
        g = cam.image_to_ground(np.array([[cam.pp[0], vv]]))[0]
        if np.isfinite(g[1]) and np.hypot(*g) < 400:
            return float(g[1])
    return 0.0


def _visible_run(cam: SynthCamera, pts_world: np.ndarray, margin: float = 2.0) -> np.ndarray | None:
    """First and last of ``pts_world`` (ordered along a line) that project inside the image."""
    uv = cam.project(pts_world)
    ok = (
        np.isfinite(uv[:, 0])
        & (uv[:, 0] >= margin)
        & (uv[:, 0] <= cam.width - 1 - margin)
        & (uv[:, 1] >= margin)
        & (uv[:, 1] <= cam.height - 1 - margin)
    )
    idx = np.nonzero(ok)[0]
    if len(idx) < 2:
        return None
    return pts_world[[idx[0], idx[-1]]]


def line_groups(
    cam: SynthCamera, road: RoadSpec, rng: np.random.Generator, noise_px: float = 0.5, max_dist: float = 100.0
) -> dict:
    """The line-group calibration file of the rendered markings, endpoints with pixel noise.

    ``lines_u``: each lane marking between its first and last visible points (within
    ``max_dist``); ``lines_v``: the transverse joints across the paved width; the
    reference: two dash starts on a dashed line (a whole number of dash periods apart),
    or two joints along an edge line when no dashed line is seen.
    """
    lo, hi = visible_x_range(cam, road, max_dist=max_dist)
    xs = np.linspace(lo, hi, 800)
    seg_u, seg_v = [], []

    def noisy(p: np.ndarray) -> list[float]:
        q = cam.project(p) + rng.normal(0.0, noise_px, (len(p), 2))
        return [float(v) for v in q.reshape(-1)]

    def long_enough(p: np.ndarray, px: float = 40.0) -> bool:
        uv = cam.project(p)
        return bool(np.hypot(*(uv[1] - uv[0])) >= px)

    for m in road.markings():
        run = _visible_run(cam, np.column_stack([xs, np.full_like(xs, m.y), np.zeros_like(xs)]))
        if run is not None and long_enough(run):
            seg_u.append(noisy(run))
    y_lo, y_hi = road.y_min - road.shoulder_m, road.y_max + road.shoulder_m
    ys = np.linspace(y_lo, y_hi, 200)
    if road.joint_spacing_m > 0:
        k0, k1 = math.ceil(lo / road.joint_spacing_m), math.floor(hi / road.joint_spacing_m)
        for k in range(k0, k1 + 1):
            x = k * road.joint_spacing_m
            run = _visible_run(cam, np.column_stack([np.full_like(ys, x), ys, np.zeros_like(ys)]))
            if run is not None and long_enough(run):
                seg_v.append(noisy(run))
    # Dash ends line up across the road (all dashed lines share one phase): the segments
    # joining the outermost dashed lines at each dash start and end are across the road too.
    dashed = sorted(m.y for m in road.markings() if m.dashed)
    if len(dashed) >= 2:
        k0 = math.ceil((lo - road.dash_phase_m) / road.period)
        k1 = math.floor((hi - road.dash_phase_m) / road.period)
        for k in range(k0, k1 + 1):
            for x in (road.dash_phase_m + k * road.period, road.dash_phase_m + k * road.period + road.dash_m):
                p = np.array([[x, dashed[0], 0.0], [x, dashed[-1], 0.0]])
                uv = cam.project(p)
                inside = np.all(np.isfinite(uv)) and np.all((uv >= 2) & (uv <= [cam.width - 3, cam.height - 3]))
                if inside and long_enough(p) and np.hypot(x, road.offset_y) <= max_dist:
                    seg_v.append(noisy(p))
    ref = _reference(cam, road, lo, hi)
    out: dict = {
        "lines_u": seg_u,
        "lines_v": seg_v,
        "pp": [float(cam.pp[0]), float(cam.pp[1])],
        "image_size": [cam.width, cam.height],
    }
    if ref is not None:
        pts, dist = ref
        out["reference"] = {"points": np.asarray(noisy(pts)).reshape(2, 2).tolist(), "distance_m": dist}
    return out


def _reference(cam: SynthCamera, road: RoadSpec, lo: float, hi: float) -> tuple[np.ndarray, float] | None:
    def inside(p: np.ndarray) -> np.ndarray:
        uv = cam.project(p)
        return (
            np.isfinite(uv[:, 0])
            & (uv[:, 0] >= 2)
            & (uv[:, 0] <= cam.width - 3)
            & (uv[:, 1] >= 2)
            & (uv[:, 1] <= cam.height - 3)
        )

    best: tuple[float, np.ndarray, float] | None = None
    for m in road.markings():
        if m.dashed:
            step, phase = road.period, road.dash_phase_m
        elif road.joint_spacing_m > 0:
            step, phase = road.joint_spacing_m, 0.0
        else:
            continue
        ks = np.arange(math.ceil((lo - phase) / step), math.floor((hi - phase) / step) + 1)
        if len(ks) < 2:
            continue
        p = np.column_stack([phase + ks * step, np.full(len(ks), m.y), np.zeros(len(ks))])
        ok = np.nonzero(inside(p))[0]
        if len(ok) < 2:
            continue
        i, j = ok[0], ok[-1]
        px = float(np.hypot(*(cam.project(p[j : j + 1])[0] - cam.project(p[i : i + 1])[0])))
        score = px + (1e6 if m.dashed else 0.0)  # prefer what an annotator would use: dashes
        if best is None or score > best[0]:
            best = (score, p[[i, j]], float((ks[j] - ks[i]) * step))
    if best is None:
        return None
    return best[1], best[2]
