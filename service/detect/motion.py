"""Background-subtraction vehicle detector for fixed cameras (the zero-weights default).

Per frame: shrink to `work_width` (640 px by default), run OpenCV's MOG2 (or KNN) with shadow detection,
drop the shadow label (127) where it is the scene's cast shadow (`learn_shadows`: MOG2's per-pixel test
also takes grey bodies darker than the asphalt for shadow; `service.detect.shadow_model` learns the
scene's one shadow ratio and hands the other candidates touching a blob back to it, except those at the
frame's own brightness change, which are lighting, or, in a frame whose brightness has not changed,
specks and rims thinner than three pixels; in a dark scene, with no sun and so no cast shadow, all of
them), clean the mask
with an opening (noise) and a small closing (holes, windows), and take each external contour as one
vehicle; ragged, hollow blobs (solidity under `min_solidity`: edge flicker of a shaking camera, foliage)
are dropped, unless an opening cuts them into compact parts (vehicles joined by thin strips of shadow or
noise, `compact_parts`).  Those parts are reported with the low score `part_score`: the tracker's second
pass lets them carry a track on, but no track starts from one.  Each outline is smoothed along its length
(`smooth_px`) and scaled back to full resolution.
The smoothing matters to the 3D box: its tangents touch an outline's most extreme points, and on a raw
pixel outline those are the outermost of its staircase and noise.  Against the hull of the true box corners
in two synthetic-world scenes, for vehicles under 40 px tall at 1080p, the raw outlines' top lies 1.1-1.2 px
above the vehicle and their bottom 0.9-1.0 px below it, the smoothed ones' 0.8 and 0.6-0.7 px; far away a
pixel is a metre of road.  What remains is the edge's blur: pixels just outside a blurred edge (optics,
compression, anti-aliasing) still differ from the background by more than MOG2's threshold, the more so
the higher the contrast, so a blob reaches beyond its vehicle; each outline is therefore moved inwards
by `inset_px` full-resolution pixels along its normal (`inset_outline`).  On the lone vehicles of two
development-suite scenes the smoothed outlines' top lay 0.6-1.5 px above the hull of the true box corners
and their bottom 0.5-1.8 px below it (medians by distance; `tests/test_detect_motion.py` measures 1.5 px on
its scene).  0.5 px is about half of that: the reach varies with contrast and blur, 1 px lost wrecks'
stopped-vehicle reports on a held-out camera, and 1.5 px cuts small blobs apart (README, the suite).  Those
renders drew every silhouette about 0.6 px too large themselves (OpenCV's anti-aliased fill); on the exact
ones 0.5 px still gave the development suite its best position (README, "Exact silhouettes").

Optionally (`refine=True`) each outline is redrawn at full resolution inside its box: the frame is compared
with the model's background image (upsampled) and shadow-coloured pixels (darker than the background by a
similar ratio in every channel) are dropped.  It helps on hard-edged renderings but on the synthetic world's
compressed video it widens boxes (the soft edge passes the threshold: on the exact renders' lone cars of
`steady_pole` 40-120 m away, their sides by 1.3-2.8 px), so it is off by default; see bench/detectors.py for both.

Warm-up: the first `warmup_s` seconds are collected and the background is seeded with their per-pixel
median, or where vehicles covered a pixel most of the time (dense traffic; the far end of a lane, where
perspective packs vehicles together) with the largest cluster of like colours, which is the road's (no
detections meanwhile); the sensor noise is measured from them to set MOG2's variances.
Then the learning rate follows the timestamps, not frame counts (dropped frames change nothing): an object
that stands still for `absorb_s` seconds becomes background, slow lighting changes are followed at that
pace, and for `settle_s` seconds after the seeding the absorption is faster so that ghosts of vehicles the
seed caught fade quickly.  A sudden global lighting change (most of the frame foreground at once) re-seeds
the model instead of reporting one huge blob.  Vehicles touching in the image merge into one blob; that is
the method's known limit (the tracker and the filters live with it).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from service.detect.base import DetectorError, check_frame
from service.detect.shadow_model import ShadowModel
from service.types import VEHICLE_CLASSES, Detection

SizeToClass = Callable[[np.ndarray, float], str]
SETTLE_ABSORB_S = 1.5  # absorption time (s) right after the seeding
# A pixel whose value changed by more than this between warm-up samples had a vehicle cross it (noise of
# sigma 6, very dark or grainy video, reaches it in under one pixel in a thousand over 25 samples) ...
MOVED_DIFF = 30
MIN_STILL_FRACTION = 0.2  # ... and the noise is measured on the others, unless fewer than this are left
SEED_CHUNK_VALUES = 1 << 25  # int16 sample differences held at once by the seed's clustering (64 MiB)
SEED_TOL_SIGMAS = 4.0  # a seed cluster spans this many noise sigmas (plus 2 grey levels of compression shimmer)
SHADOW_SAMPLES = 4000  # candidate pixels a frame that feed the shadow histogram while it shows no band
LIGHTING_TOLERANCE = 0.06  # candidates within this of the whole frame's brightness ratio are lighting
# A background whose median grey (0-255) is under this is a scene no sun lights (night): it has no cast
# shadows.  Day scenes, overcast ones too, are several times brighter; a camera whose gain lifts its night
# above this keeps MOG2's shadow call, as every scene without a learnt band did before.
DARK_SCENE_LEVEL = 40.0


def _shrink(frame: np.ndarray, ww: int, wh: int) -> np.ndarray:
    """Downscale to (ww, wh): exact halvings by pixel averaging (OpenCV's fast path), then bilinear.

    INTER_AREA straight from 1920 to 640 costs several times more than halving once and interpolating the
    rest, for the same anti-aliasing where it matters (the noise and texture averaged by the halving).
    """
    img = frame
    while img.shape[1] >= 2 * ww and img.shape[1] % 2 == 0 and img.shape[0] % 2 == 0:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if img.shape[1] != ww or img.shape[0] != wh:
        img = cv2.resize(img, (ww, wh), interpolation=cv2.INTER_LINEAR)
    return img


def _kth_u8(stack: np.ndarray, k: int) -> np.ndarray:
    """The k-th smallest (0-based) of a uint8 stack (n, ...) along its first axis.

    Bit by bit from the top, the largest value with at most k samples below it: eight counting passes
    over the stack, several times faster than np.median's partition along a strided axis.
    """
    v = np.zeros(stack.shape[1:], np.uint8)
    count = np.empty(stack.shape[1:], np.uint8 if len(stack) < 256 else np.uint32)
    below = np.empty(stack.shape[1:], bool)
    for bit in (128, 64, 32, 16, 8, 4, 2, 1):
        cand = v | np.uint8(bit)
        count.fill(0)
        for sample in stack:
            np.less(sample, cand, out=below)
            count += below
        np.copyto(v, cand, where=count <= k)
    return v


def _median_u8(stack: np.ndarray) -> np.ndarray:
    """``np.median(stack, axis=0).astype(np.uint8)`` of a uint8 stack, exactly (the mean of the two middle
    values, truncated, for an even count)."""
    n = len(stack)
    if n % 2:
        return _kth_u8(stack, n // 2)
    lo, hi = _kth_u8(stack, n // 2 - 1), _kth_u8(stack, n // 2)
    return ((lo.astype(np.uint16) + hi) // 2).astype(np.uint8)


def _seed_u8(stack: np.ndarray, tol: float) -> np.ndarray:
    """The empty road from a uint8 stack of frames (N, H, W, 3): per pixel the median, or where fewer than
    half the samples lie near the median (vehicles cover the pixel most of the time: dense traffic, the far
    end of a lane where perspective packs vehicles together), the mean colour of the largest cluster of
    samples within ``tol`` grey levels of one another in every channel.

    The road shows there longer than any one vehicle does, so its cluster is the largest even where the
    median is a mixture of vehicles' colours (a ghost the detector would merge passing vehicles with)."""
    med = _median_u8(stack)
    n = len(stack)
    near = np.zeros(med.shape[:2], dtype=np.int32)  # (H, W) samples within tol of the median, every channel
    for sample in stack:  # (one frame at a time in uint8: a whole-stack int16 difference costs 5x as long)
        d = cv2.absdiff(sample, med)
        near += np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2]) <= tol
    ys, xs = np.nonzero(near * 2 < n)
    if len(ys) == 0:
        return med
    seed = med.copy()
    step = max(1, SEED_CHUNK_VALUES // (n * n * 3))  # pixels a pass: all pairs of samples of each at once
    for a in range(0, len(ys), step):
        y, x = ys[a : a + step], xs[a : a + step]
        px = stack[:, y, x].astype(np.int16)  # (N, K, 3)
        close = np.abs(px[:, None] - px[None]).max(axis=-1) <= tol  # (N, N, K)
        best = np.argmax(close.sum(axis=1), axis=0)  # (K,) the sample with the most neighbours
        members = close[best, :, np.arange(len(best))].T  # (N, K)
        count = members.sum(axis=0)
        mean = (px * members[..., None]).sum(axis=0) / count[:, None]
        ok = count > near[y, x]  # a cluster larger than the median's, else the median stays
        seed[y[ok], x[ok]] = np.round(mean[ok]).astype(np.uint8)
    return seed


def smooth_closed(points: np.ndarray, sigma: float) -> np.ndarray:
    """A closed outline (K, 2) of evenly spaced points, each coordinate convolved along the outline (wrapping
    round) with a Gaussian of ``sigma`` points; outlines too short for the kernel come back as they are."""
    return smooth_outlines([points], sigma)[0]


def smooth_outlines(outlines: list[np.ndarray], sigma: float) -> list[np.ndarray]:
    """`smooth_closed` of many outlines in one convolution: each is wrapped round by the kernel's reach and
    the wrapped copies laid end to end, so the kernel never spans two outlines at a kept point."""
    pts = [np.asarray(o, dtype=np.float64).reshape(-1, 2) for o in outlines]
    r = int(math.ceil(3.0 * sigma))
    todo = [i for i, q in enumerate(pts) if sigma > 0 and len(q) >= 2 * r + 1]
    if not todo:
        return pts
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    ext = np.concatenate([np.concatenate([pts[i][-r:], pts[i], pts[i][:r]]) for i in todo])
    sm = np.stack([np.convolve(ext[:, 0], k, mode="valid"), np.convolve(ext[:, 1], k, mode="valid")], axis=1)
    start = 0
    for i in todo:
        n = len(pts[i])
        pts[i] = sm[start : start + n]  # valid output m is centred on padded input m + r: point m - start
        start += n + 2 * r
    return pts


def inset_outline(pts: np.ndarray, px: float) -> np.ndarray:
    """Closed outline ``pts`` (N, 2) with every point moved ``px`` inwards along the outline's normal there
    (the perpendicular of the chord between its two neighbours; either winding), never beyond the outline's
    bounding box.  Fewer than three points, a degenerate (zero-area) outline or ``px`` 0: returned as it is."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if px == 0.0 or len(p) < 3:
        return p
    x, y = p[:, 0], p[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))  # twice the signed area
    if area2 == 0.0:
        return p
    chord = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
    normal = np.stack([chord[:, 1], -chord[:, 0]], axis=1)  # inwards for a positive signed area (y down)
    length = np.hypot(normal[:, 0], normal[:, 1])[:, None]
    unit = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    # (Within the outline's own bounds: where it runs along the frame's edge, a corner's normal is oblique.)
    return np.clip(p - math.copysign(px, area2) * unit, p.min(axis=0), p.max(axis=0))


def _channel_sum(pixels: np.ndarray) -> np.ndarray:
    """B + G + R + 3 of uint8 pixels (..., 3) as float32, the terms of the shadow ratio (exact: small integers)."""
    p = pixels.astype(np.float32)
    return p[..., 0] + p[..., 1] + p[..., 2] + 3.0


def _join_bodies(fg: np.ndarray, bx: np.ndarray, by: np.ndarray) -> None:
    """Body candidates (bx, by) 8-connected, through foreground and each other, to true foreground (255)
    become foreground in `fg` (in place).

    Components are labelled in the candidates' bounding box only, with one pixel of margin: a path from a
    candidate that leaves the box crosses the margin, which holds no candidate, so it leaves through true
    foreground, and the candidate's component inside the box holds foreground already.
    """
    ox, oy = max(int(bx.min()) - 1, 0), max(int(by.min()) - 1, 0)
    crop = fg[oy : int(by.max()) + 2, ox : int(bx.max()) + 2]  # a view: written back below
    grown = cv2.compare(crop, 255, cv2.CMP_EQ)
    lx, ly = bx - ox, by - oy
    grown[ly, lx] = 128
    n, labels = cv2.connectedComponents(grown, connectivity=8)
    has_fg = np.zeros(n, bool)
    has_fg[labels[grown == 255]] = True
    take = has_fg[labels[ly, lx]]
    crop[ly[take], lx[take]] = 255


def _thick(xs: np.ndarray, ys: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Which of the points (xs, ys) selected by ``sel`` lie in a region of selected points at least three
    pixels across (a 3x3 opening keeps them; one-pixel rims and specks go)."""
    # (A margin of one empty pixel: outside the grid OpenCV's erosion takes no pixel away.)
    x0, y0 = int(xs[sel].min()) - 1, int(ys[sel].min()) - 1
    grid = np.zeros((int(ys[sel].max()) - y0 + 2, int(xs[sel].max()) - x0 + 2), np.uint8)
    grid[ys[sel] - y0, xs[sel] - x0] = 1
    kept = cv2.morphologyEx(grid, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    out = np.zeros(sel.shape, dtype=bool)
    out[sel] = kept[ys[sel] - y0, xs[sel] - x0].astype(bool)
    return out


def _solid_enough(contour: np.ndarray, area: float, min_solidity: float, min_extent: float) -> bool:
    """The detector's shape test on a work-resolution contour (K, 1, 2) of ``area`` pixels."""
    hull = float(cv2.contourArea(cv2.convexHull(contour)))
    x, y, w, h = cv2.boundingRect(contour)
    return hull > 0 and area / hull >= min_solidity and area / (w * h) >= min_extent


def compact_parts(
    blob: np.ndarray,
    min_solidity: float,
    min_extent: float,
    min_area: float,
    max_radius_frac: float = 0.6,
) -> list[np.ndarray]:
    """Outlines (K, 1, 2) of the compact parts of a ragged blob (a uint8 mask, 255 inside, holding one
    8-connected blob), or [] when none is found.

    Vehicles joined by thin strips (a trail of shadow or compression noise along a lane, a tow bar) make
    one blob of low solidity, which the detector would drop with all its vehicles.  An opening by a disc
    of radius r removes every strip narrower than 2r and leaves bodies wider than that, corners rounded
    off; each remaining piece grown back by r/2 inside the blob gets its corners again (a square's corner
    lies 0.41 r from the opened shape) but only r/2 of any strip.  The radius is the smallest, from 2 px
    up to ``max_radius_frac`` of the blob's inscribed radius, at which every piece passes the detector's
    own shape tests: the least change that makes the blob look like vehicles.
    """
    dist = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
    r_max = max_radius_frac * float(dist.max())
    for r in range(2, int(r_max) + 1):
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        opened = cv2.morphologyEx(blob, cv2.MORPH_OPEN, disc)
        n, labels = cv2.connectedComponents(opened, connectivity=8)
        if n < 2:
            return []  # nothing is thicker than this: no body in the blob
        grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * (r // 2) + 1, 2 * (r // 2) + 1))
        parts = []
        for k in range(1, n):
            part = cv2.bitwise_and(blob, cv2.dilate(cv2.compare(labels, k, cv2.CMP_EQ), grow))
            cs, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            c = max(cs, key=cv2.contourArea)
            area = float(cv2.contourArea(c))
            if area >= min_area:
                parts.append((c, area))
        if parts and all(_solid_enough(c, a, min_solidity, min_extent) for c, a in parts):
            return [c for c, _ in parts]
    return []


def _extent(d: Detection) -> float:
    w, h = d.box[2] - d.box[0] + 1.0, d.box[3] - d.box[1] + 1.0
    return float(cv2.contourArea(d.contour.astype(np.float32))) / (w * h)


class MotionDetector:
    """Moving-blob detector.  Sizes are full-resolution pixels except the morphology kernels (work pixels).

    Main knobs: `work_width` (resolution the model runs at: cost vs. outline detail), `smooth_px` (the
    outline's smoothing, work pixels along it; 0: the raw pixel outline), `var_threshold`
    (MOG2's squared Mahalanobis distance for foreground), `absorb_s` (how long a stopped object stays
    foreground), `warmup_s`, `min_area` (None: max(80, 2.5e-4 x frame area)), `min_solidity`, `min_extent`, `refine`,
    `size_to_class(box, area_px) -> class` (without calibration a blob's size says little, so every blob is
    `default_class` unless a hook is given), `part_score` (the score of the compact parts of a ragged blob:
    below the tracker's `high_score`, so that a part continues a track but starts none).
    """

    def __init__(
        self,
        work_width: int = 640,
        algorithm: str = "mog2",
        absorb_s: float = 10.0,
        settle_s: float = 3.0,
        var_threshold: float = 10.0,
        detect_shadows: bool = True,
        shadow_threshold: float = 0.5,
        learn_shadows: bool = True,
        warmup_s: float = 2.0,
        max_seed_frames: int = 25,
        min_area: float | None = None,
        open_px: int = 3,
        close_px: int = 0,
        refine: bool = False,
        refine_threshold: float | None = None,
        background_every: int = 5,
        relearn_fraction: float = 0.5,
        size_to_class: SizeToClass | None = None,
        default_class: str = "car",
        min_solidity: float = 0.6,
        min_extent: float = 0.3,
        smooth_px: float = 1.0,
        part_score: float = 0.3,
        inset_px: float = 0.5,
    ) -> None:
        if algorithm not in ("mog2", "knn"):
            raise DetectorError(f"motion algorithm must be 'mog2' or 'knn', got {algorithm!r}")
        if work_width < 64:
            raise DetectorError(f"work_width must be at least 64 pixels, got {work_width}")
        if absorb_s <= 0 or warmup_s < 0 or settle_s < 0:
            raise DetectorError(
                f"absorb_s must be > 0, warmup_s and settle_s >= 0, got {absorb_s}, {warmup_s}, {settle_s}"
            )
        if not (math.isfinite(smooth_px) and smooth_px >= 0):
            raise DetectorError(f"smooth_px must be a number of work pixels >= 0, got {smooth_px}")
        if not (math.isfinite(inset_px) and 0 <= inset_px <= 3):
            raise DetectorError(f"inset_px must be a number of full-resolution pixels in [0, 3], got {inset_px}")
        if default_class not in VEHICLE_CLASSES:
            raise DetectorError(f"default_class must be one of {VEHICLE_CLASSES}, got {default_class!r}")
        self.work_width = int(work_width)
        self.algorithm = algorithm
        self.absorb_s = float(absorb_s)
        self.settle_s = float(settle_s)
        self.var_threshold = float(var_threshold)
        self.detect_shadows = bool(detect_shadows)
        self.shadow_threshold = float(shadow_threshold)
        self.learn_shadows = bool(learn_shadows)
        self.warmup_s = float(warmup_s)
        self.max_seed_frames = max(1, int(max_seed_frames))
        self.min_area = None if min_area is None else float(min_area)  # None: max(80, 2.5e-4 * frame area)
        self.open_px = int(open_px)
        self.close_px = int(close_px)
        self.refine = bool(refine)
        self.refine_threshold = None if refine_threshold is None else float(refine_threshold)  # None: from noise
        self.background_every = max(1, int(background_every))
        self.relearn_fraction = float(relearn_fraction)
        self.size_to_class = size_to_class
        self.default_class = default_class
        self.min_solidity = float(min_solidity)
        self.min_extent = float(min_extent)
        self.smooth_px = float(smooth_px)
        self.inset_px = float(inset_px)
        if not 0.0 <= part_score <= 1.0:
            raise DetectorError(f"part_score must be in [0, 1], got {part_score}")
        self.part_score = float(part_score)
        self.reset()

    def reset(self) -> None:
        """Forget the background (e.g. after the camera moved)."""
        if self.algorithm == "mog2":
            sub = cv2.createBackgroundSubtractorMOG2(
                history=500, varThreshold=self.var_threshold, detectShadows=self.detect_shadows
            )
            sub.setShadowThreshold(self.shadow_threshold)
        else:
            sub = cv2.createBackgroundSubtractorKNN(
                history=500, dist2Threshold=400.0, detectShadows=self.detect_shadows
            )
            sub.setShadowThreshold(self.shadow_threshold)
        self._sub = sub
        self.shadows = ShadowModel(min_ratio=self.shadow_threshold)
        self._t0: float | None = None
        self._t_prev: float | None = None
        self.noise_sigma = 2.0  # grey levels; measured at the end of the warm-up
        self._samples: list[np.ndarray] = []  # work-resolution frames of the warm-up, for the median seed
        self._frame_shape: tuple[int, int] | None = None
        self._bg: np.ndarray | None = None
        self._bg_age = 0
        # What is derived from the background image (`_of_background`), dropped with each new image.
        self._bg_derived: dict[tuple, object] = {}
        self.last_mask: np.ndarray | None = None  # the cleaned work-resolution mask, for debugging/annotation

    # -- per-frame -------------------------------------------------------------------------------------

    def _seed(self, small: np.ndarray, t: float) -> bool:
        """Collect warm-up frames; at the end, seed the model with the empty road (`_seed_u8`).  True while
        warming.

        A running mean would learn vehicles that pass during the warm-up into the background (ghosts that
        then linger for `history_s`); the median of frames spread over the warm-up is the empty road as
        long as no pixel is covered more than half the time, and where one is, the road's colour is still
        the one seen most often.
        """
        if self._t0 is None:
            self._t0 = t
        if t - self._t0 < self.warmup_s:
            self._samples.append(small)
            if len(self._samples) > 2 * self.max_seed_frames:  # keep them spread over the whole warm-up
                self._samples = self._samples[::2]
            return True
        if self._samples:
            pick = np.linspace(0, len(self._samples) - 1, min(len(self._samples), self.max_seed_frames)).round()
            stack = np.stack([self._samples[int(i)] for i in pick])
            self._set_noise(stack)
            seed = _seed_u8(stack, SEED_TOL_SIGMAS * self.noise_sigma + 2.0) if len(stack) > 2 else stack[-1]
            if self.algorithm == "mog2":
                self._sub.apply(seed, learningRate=1.0)
            else:  # KNN keeps a sample set (learning rate 1 leaves it empty): fill it with the seed, automatically
                for _ in range(20):
                    self._sub.apply(seed, learningRate=-1)
            self._samples = []
        return False

    def _set_noise(self, stack: np.ndarray) -> None:
        """Sensor noise from the warm-up frames; the model's variances start from it, not from a guess.

        MOG2's default initial variance (15, i.e. 3.9 grey levels) is only slowly unlearnt at a 20 s time
        constant, which hides vehicles whose colour is close to the road's.  Pixels a vehicle crossed
        during the warm-up (a difference no sensor noise makes) are left out: in dense traffic they are
        more than a tenth of the frame and would read as noise, and a floor set that high never unlearns.
        """
        if len(stack) >= 2:
            # 90th percentile of |frame difference| = 1.645 sqrt(2) sigma for Gaussian noise; the median is
            # useless on compressed video, where most static pixels repeat exactly between frames
            d = np.abs(np.diff(stack[:, ::2, ::2].astype(np.int16), axis=0))
            still = d.max(axis=(0, 3)) <= MOVED_DIFF  # (h, w): no vehicle crossed it
            if still.mean() >= MIN_STILL_FRACTION:
                d = d[:, still]
            self.noise_sigma = max(float(np.percentile(d, 90)) / (1.645 * math.sqrt(2.0)), 0.5)
        if self.algorithm == "mog2":
            var = self.noise_sigma**2
            self._sub.setVarMin(max(4.0, var))  # OpenCV's default floor: compression flicker stays background
            self._sub.setVarInit(max(6.0, 3.0 * var))

    def _learning_rate(self, t: float) -> float:
        """Per-frame rate from the time since the previous frame, such that an object standing still for
        `absorb_s` seconds becomes background (MOG2 takes a new colour for background once the old one's
        weight drops under its background ratio, 0.9).  Just after the seeding the absorption time is short
        (`SETTLE_ABSORB_S` for `settle_s` seconds), so ghosts of vehicles the seed caught fade quickly.
        """
        dt = 0.04 if self._t_prev is None else min(max(t - self._t_prev, 1e-6), 1.0)
        self._t_prev = t
        settling = self._t0 is not None and t - self._t0 < self.warmup_s + self.settle_s
        absorb = min(self.absorb_s, SETTLE_ABSORB_S) if settling else self.absorb_s
        return 1.0 - 0.9 ** (dt / absorb)

    def _work_size(self, W: int, H: int) -> tuple[int, int]:
        ww = min(self.work_width, W)
        return ww, max(8, int(round(H * ww / W)))

    def prepare(self, frame: np.ndarray) -> np.ndarray:
        """The frame at work resolution, for `detect(frame, t, prepared=...)`.

        Downscaling is the one per-frame step that needs no model state, so a caller may run it ahead, in
        another thread (OpenCV releases the GIL), while the model works on the previous frame.
        """
        frame = check_frame(frame)
        ww, wh = self._work_size(frame.shape[1], frame.shape[0])
        return _shrink(frame, ww, wh)

    def detect(self, frame: np.ndarray, t: float, prepared: np.ndarray | None = None) -> list[Detection]:
        """Vehicles in `frame` at time `t`; `prepared` is `prepare(frame)` when the caller computed it already."""
        frame = check_frame(frame)
        H, W = frame.shape[:2]
        if self._frame_shape is None:
            self._frame_shape = (H, W)
        elif self._frame_shape != (H, W):
            raise DetectorError(
                f"frame size changed from {self._frame_shape[1]}x{self._frame_shape[0]} to {W}x{H}; call reset()"
            )
        ww, wh = self._work_size(W, H)
        sx, sy = W / ww, H / wh
        if prepared is None:
            small = _shrink(frame, ww, wh)
        elif prepared.shape != (wh, ww, 3) or prepared.dtype != np.uint8:
            raise DetectorError(
                f"prepared frame must be the {ww}x{wh} BGR uint8 image prepare() returns, "
                f"got shape {prepared.shape} dtype {prepared.dtype}"
            )
        else:
            small = prepared
        rate = self._learning_rate(float(t))
        if self._seed(small, float(t)):
            return []
        fg = self._sub.apply(small, learningRate=rate)
        if self.detect_shadows and self.learn_shadows:
            self._reclassify_shadows(fg, small, float(t))
        _, mask = cv2.threshold(fg, 200, 255, cv2.THRESH_BINARY)  # 127 = shadow, 255 = foreground
        if cv2.countNonZero(mask) > self.relearn_fraction * mask.size:  # lighting jump: re-seed, report nothing
            self._t0 = float(t)
            self._samples = [small]
            self._bg = None
            return []
        mask = self._clean(mask, ww)
        self.last_mask = mask
        # Every boundary pixel (not just the corners of straight runs) when the outline is to be smoothed.
        approx = cv2.CHAIN_APPROX_NONE if self.smooth_px > 0 else cv2.CHAIN_APPROX_SIMPLE
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, approx)
        min_area = self.min_area if self.min_area is not None else max(80.0, 2.5e-4 * W * H)
        min_area_work = min_area / (sx * sy)
        contours = [c for c in contours if cv2.contourArea(c) >= min_area_work]
        if not contours:
            return []
        if self.refine:
            self._background()
        contours, is_part = self._cut_ragged(contours, min_area_work)
        out: list[Detection] = []
        smoothed = smooth_outlines([c.reshape(-1, 2) for c in contours], self.smooth_px)
        for c, pts, part in zip(contours, smoothed, is_part, strict=True):
            det = self._refined(frame, small.shape, c, sx, sy) if self.refine and self._bg is not None else None
            det = det if det is not None else self._coarse(c, pts, sx, sy)
            if part:
                det.score = self.part_score
            out.append(det)
        # a vehicle is a compact blob filling much of its box; flicker of edges and foliage makes ragged,
        # hollow ones (low solidity) and thin diagonal streaks (low extent: blob area / box area); the parts
        # cut out of a ragged blob passed those tests at work resolution already
        return [
            d
            for d, part in zip(out, is_part, strict=True)
            if (part or d.score >= self.min_solidity) and _extent(d) >= self.min_extent
        ]

    # -- helpers ----------------------------------------------------------------------------------------

    def _cut_ragged(self, contours: list[np.ndarray], min_area: float) -> tuple[list[np.ndarray], list[bool]]:
        """``contours`` with each blob that fails the shape tests on its raw work-resolution outline
        replaced by its compact parts (`compact_parts`), if it has any, and which of the outlines are such
        parts.  (The final tests run on the smoothed full-resolution outline; a blob on the edge of passing
        may pass one and not the other, and is then cut, its parts carrying tracks on but starting none.)"""
        out: list[np.ndarray] = []
        is_part: list[bool] = []
        for c in contours:
            parts = (
                []
                if _solid_enough(c, float(cv2.contourArea(c)), self.min_solidity, self.min_extent)
                else self._parts(c, min_area)
            )
            if parts:
                out.extend(parts)
                is_part.extend([True] * len(parts))
            else:
                out.append(c)
                is_part.append(False)
        return out, is_part

    def _parts(self, c: np.ndarray, min_area: float) -> list[np.ndarray]:
        """`compact_parts` of the blob with work-resolution outline ``c``, as outlines in work pixels."""
        x, y, w, h = cv2.boundingRect(c)
        # (one pixel of margin: the opening must see background round the blob, not the crop's edge)
        blob = np.zeros((h + 2, w + 2), np.uint8)
        cv2.drawContours(blob, [c], -1, 255, -1, offset=(1 - x, 1 - y))
        shift = np.array([x - 1, y - 1], dtype=c.dtype)
        return [p + shift for p in compact_parts(blob, self.min_solidity, self.min_extent, min_area)]

    def _background(self) -> np.ndarray:
        """The model's background image, refreshed every `background_every` calls (it changes slowly)."""
        if self._bg is None or self._bg_age >= self.background_every:
            self._bg = self._sub.getBackgroundImage()
            self._bg_age = 0
            self._bg_derived = {}
        self._bg_age += 1
        return self._bg

    def _of_background(self, key: tuple, make: Callable[[np.ndarray], object]) -> object:
        """``make(background image)``, computed once per background image and ``key`` (after `_background`)."""
        if key not in self._bg_derived:
            self._bg_derived[key] = make(self._bg)
        return self._bg_derived[key]

    def _dark(self) -> bool:
        """Whether the background image is a dark scene's (median grey under `DARK_SCENE_LEVEL`)."""
        return bool(
            self._of_background(("dark",), lambda bg: float(np.median(_channel_sum(bg[::4, ::4]))) / 3.0 - 1.0)
            < DARK_SCENE_LEVEL
        )

    def _reclassify_shadows(self, fg: np.ndarray, small: np.ndarray, t: float) -> None:
        """Shadow candidates (127) outside the scene's learnt cast-shadow band become foreground (in place)."""
        pts = cv2.findNonZero(cv2.compare(fg, 127, cv2.CMP_EQ))
        if pts is None:
            self.shadows.update(np.zeros(0), t)
            return
        every = pts = pts.reshape(-1, 2)
        if self.shadows.ready and self.shadows.band is None and len(pts) > SHADOW_SAMPLES:
            # No shadow band yet: the candidates only feed the histogram, and a sample of them does.
            pts = pts[:: len(pts) // SHADOW_SAMPLES]
        xs, ys = pts[:, 0], pts[:, 1]
        bg = self._background()
        # Flat indices and plain channel sums: fancy (y, x) indexing and numpy's reduction over a
        # 3-long last axis cost several times more; the float32 sums of integers are exact either way.
        flat = ys * fg.shape[1] + xs
        ratio = _channel_sum(np.take(small.reshape(-1, 3), flat, axis=0)) / _channel_sum(
            np.take(bg.reshape(-1, 3), flat, axis=0)
        )
        self.shadows.update(ratio, t)
        band = self.shadows.band
        if band is None:
            # No evidence of the scene's shadow ratio: MOG2's labels stand, unless the scene is dark.  With
            # no sun there is no cast shadow, and what MOG2 calls shadow is the vehicles' own faces, darker
            # than the lit road (a night scene lost most of each body to it).
            if self._dark():
                _join_bodies(fg, every[:, 0], every[:, 1])
            return
        shadow = self.shadows.is_shadow(ratio)
        if shadow.any():
            # The penumbra (and the anti-aliased rim) lies between the shadow and the lit road: lighter than
            # the shadow, next to it.  Without this rule it stays glued to the vehicle as a one-pixel halo.
            # (Drawn in the candidates' bounding box plus the one pixel the dilation reaches, not the frame.)
            x0, y0 = max(int(xs.min()) - 1, 0), max(int(ys.min()) - 1, 0)
            cx, cy = xs - x0, ys - y0
            core = np.zeros((int(cy.max()) + 2, int(cx.max()) + 2), np.uint8)
            core[cy[shadow], cx[shadow]] = 1
            near = cv2.dilate(core, np.ones((3, 3), np.uint8))[cy, cx].astype(bool)
            shadow |= near & (ratio >= band.lo)
        # A global lighting change (exposure, a cloud) makes the whole road a shade darker: candidates at the
        # frame's overall ratio are that, not bodies.  And a body is part of a vehicle: only candidates
        # connected to true foreground are taken in.
        step = max(1, int(math.sqrt(small.shape[0] * small.shape[1] / 2000)))
        grid = self._of_background(("grid", step), lambda bg: _channel_sum(bg[::step, ::step]))
        overall = float(np.median(_channel_sum(small[::step, ::step]) / grid))
        dev = np.abs(ratio / overall - 1.0)
        body = ~shadow & (dev > LIGHTING_TOLERANCE)
        # In a frame whose brightness has not changed, nothing is lighting: a candidate only a few per cent
        # darker than the road is a grey body's lower half (grey on grey asphalt), and cutting it off put
        # the footprint metres away.  The camera's noise and a blurred edge's rim make such candidates too,
        # as specks and one-pixel lines: only regions at least three pixels across are taken in.
        if abs(overall - 1.0) <= LIGHTING_TOLERANCE / 2:
            faint = ~shadow & ~body & (dev > LIGHTING_TOLERANCE / 2)
            if faint.any():
                body |= _thick(xs, ys, faint)
        if not body.any():
            return
        _join_bodies(fg, xs[body], ys[body])

    def _clean(self, mask: np.ndarray, ww: int) -> np.ndarray:
        k_open = self.open_px
        k_close = self.close_px if self.close_px > 0 else max(3, int(round(ww / 640 * 3)) | 1)
        if k_open > 1:
            mask = cv2.morphologyEx(
                mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_open, k_open))
            )
        return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_close, k_close)))

    def _classify(self, box: np.ndarray, area: float) -> str:
        if self.size_to_class is None:
            return self.default_class
        cls = self.size_to_class(box, area)
        if cls not in VEHICLE_CLASSES:
            raise DetectorError(f"size_to_class returned {cls!r}; expected one of {VEHICLE_CLASSES}")
        return cls

    def _make(self, contour: np.ndarray, area: float) -> Detection:
        hull_area = float(cv2.contourArea(cv2.convexHull(contour.astype(np.float32))))
        score = float(np.clip(area / hull_area, 0.0, 1.0)) if hull_area > 0 else 0.0  # solidity: blobs, not noise
        contour = inset_outline(contour, self.inset_px)  # (the blob's own shape is what the solidity judges)
        box = np.array([contour[:, 0].min(), contour[:, 1].min(), contour[:, 0].max(), contour[:, 1].max()])
        return Detection(box=box, score=score, cls=self._classify(box, area), contour=contour)

    def _coarse(self, c: np.ndarray, smoothed: np.ndarray, sx: float, sy: float) -> Detection:
        """Work-resolution contour ``c`` (``smoothed``: its smoothed points) scaled to full resolution (pixel
        centres map to pixel centres)."""
        pts = (smoothed + 0.5) * np.array([sx, sy]) - 0.5
        return self._make(pts, float(cv2.contourArea(c)) * sx * sy)

    def _refined(
        self, frame: np.ndarray, small_shape: tuple[int, ...], c: np.ndarray, sx: float, sy: float
    ) -> Detection | None:
        """Outline at full resolution inside the blob's (padded) box; None when refinement is not trustworthy."""
        H, W = frame.shape[:2]
        wh, ww = small_shape[:2]
        bx, by, bw, bh = cv2.boundingRect(c)
        pad = 2  # work pixels: the true edge lies within about one work pixel of the coarse one
        x0w, y0w = max(bx - pad, 0), max(by - pad, 0)
        x1w, y1w = min(bx + bw + pad, ww), min(by + bh + pad, wh)
        X0, Y0 = int(math.floor(x0w * sx)), int(math.floor(y0w * sy))
        X1, Y1 = min(int(math.ceil(x1w * sx)), W), min(int(math.ceil(y1w * sy)), H)
        roi_w, roi_h = X1 - X0, Y1 - Y0
        if roi_w < 4 or roi_h < 4:
            return None
        # this blob only (not a neighbour inside the padded box), dilated by one work pixel: the search zone
        blob = np.zeros((y1w - y0w, x1w - x0w), np.uint8)
        cv2.drawContours(blob, [c], -1, 255, -1, offset=(-x0w, -y0w))
        zone_w = cv2.dilate(blob, np.ones((3, 3), np.uint8))
        zone = cv2.resize(zone_w, (roi_w, roi_h), interpolation=cv2.INTER_NEAREST)
        bg = cv2.resize(self._bg[y0w:y1w, x0w:x1w], (roi_w, roi_h), interpolation=cv2.INTER_LINEAR)
        crop = frame[Y0:Y1, X0:X1]
        d = cv2.split(cv2.absdiff(crop, bg))
        thr = self.refine_threshold if self.refine_threshold is not None else max(10.0, 6.0 * self.noise_sigma)
        fine = cv2.compare(cv2.max(cv2.max(d[0], d[1]), d[2]), thr, cv2.CMP_GT)
        if self.detect_shadows:
            # shadow: darker than the background by one ratio in all channels (the road's colour is kept)
            r = cv2.split(cv2.divide(crop.astype(np.float32) + 1.0, bg.astype(np.float32) + 1.0))
            rmin, rmax = cv2.min(cv2.min(r[0], r[1]), r[2]), cv2.max(cv2.max(r[0], r[1]), r[2])
            shadow = cv2.compare(rmin, self.shadow_threshold * 0.8, cv2.CMP_GT)
            shadow &= cv2.compare(rmax, 0.92, cv2.CMP_LT)
            shadow &= cv2.compare(rmax - rmin, 0.12, cv2.CMP_LT)
            fine &= ~shadow
        fine &= zone
        fine = fine.copy()
        k = max(3, int(round(max(sx, sy))) | 1)
        fine = cv2.morphologyEx(
            fine, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        )
        fine = cv2.morphologyEx(fine, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        cs, _ = cv2.findContours(fine, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not cs:
            return None
        best = max(cs, key=cv2.contourArea)
        area = float(cv2.contourArea(best))
        coarse_area = float(cv2.contourArea(c)) * sx * sy
        if not (0.6 * coarse_area <= area <= 1.5 * coarse_area):
            return None  # low contrast or a textured background fooled the full-resolution test: keep coarse
        pts = best.reshape(-1, 2).astype(np.float64) + np.array([X0, Y0], dtype=np.float64)
        return self._make(pts, area)
