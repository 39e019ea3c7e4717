"""A per-camera cast-shadow model learnt online from MOG2's shadow candidates.

MOG2 calls a pixel shadow when it is darker than the background by any ratio in [tau, 1] with the
background's chromaticity.  On a grey road that also takes in grey and dark vehicle bodies, whose
sides are darker than the asphalt by a ratio in that band: their lower halves vanish from the mask
and the 3D box sits on a cut silhouette.  A cast shadow, though, darkens one surface by one ratio
(skylight over sun plus skylight), the same for every vehicle of the scene, while bodies darken it by
ratios that differ from vehicle to vehicle and face to face.  So the luminance ratios of all shadow
candidates, accumulated over time, show a sharp peak at the scene's shadow ratio on top of a broad
spread from bodies.  Only candidates inside that peak are shadow; the others are foreground.  With no
sharp peak the model has nothing to say and MOG2's labels stand.  The histogram forgets with a time
constant of minutes, so it follows the sun.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BINS = 100  # ratio resolution 0.01
# A sunlit cast shadow receives skylight only: darker than ~0.85 of the lit surface.  Candidates above
# that are not a sunlit scene's cast shadow whatever the histogram says.
MAX_SHADOW_RATIO = 0.85


def _median(values: list[float]) -> float:
    """np.median of a short list (0.0 for none): the middle value, or the mean of the two middle ones."""
    if not values:
        return 0.0
    v = sorted(values)
    k = len(v) // 2
    return v[k] if len(v) % 2 else (v[k - 1] + v[k]) / 2.0


@dataclass
class ShadowBand:
    lo: float
    hi: float
    peak: float
    sharpness: float  # peak height over the local background of the histogram


class ShadowModel:
    """Histogram of shadow-candidate luminance ratios -> the band of true cast shadows (or none).

    `min_mass`: candidate pixels needed before the model decides (until then MOG2's labels stand);
    `memory_s`: time constant of the forgetting; `min_sharpness`: how much the peak must stand out
    of the histogram around it to be taken for a cast shadow.
    """

    def __init__(
        self, min_ratio: float, min_mass: float = 20000.0, memory_s: float = 120.0, min_sharpness: float = 3.0
    ) -> None:
        self.min_ratio = float(min_ratio)
        self.min_mass = float(min_mass)
        self.memory_s = float(memory_s)
        self.min_sharpness = float(min_sharpness)
        self.hist = np.zeros(BINS)
        self._t: float | None = None
        self.band: ShadowBand | None = None
        self.ready = False

    def update(self, ratio: np.ndarray, t: float) -> None:
        """Add this frame's candidate ratios (1-D array) observed at time `t`."""
        if self._t is not None and t > self._t:
            self.hist *= math.exp(-(t - self._t) / self.memory_s)
        self._t = t if self._t is None else max(t, self._t)
        if ratio.size:
            idx = np.clip((ratio * BINS).astype(np.int64), 0, BINS - 1)
            self.hist += np.bincount(idx, minlength=BINS)
        self.ready = float(self.hist.sum()) >= self.min_mass
        self.band = self._band() if self.ready else None

    def _band(self) -> ShadowBand | None:
        # Runs every frame on 100 bins: plain Python floats (the same doubles) cost a fraction of numpy's
        # per-call overhead on scalars and tiny arrays.
        h = self.hist.tolist()
        lo_bin = max(int(self.min_ratio * BINS), 0)
        hi_bin = int(MAX_SHADOW_RATIO * BINS)
        if hi_bin <= lo_bin:
            return None
        seg = h[lo_bin:hi_bin]
        p = lo_bin + seg.index(max(seg))  # the first maximum, as argmax
        top = h[p]
        if top <= 0:
            return None
        a = b = p
        while a - 1 >= 0 and h[a - 1] >= 0.3 * top and p - a < 4:
            a -= 1
        while b + 1 < BINS and h[b + 1] >= 0.3 * top and b - p < 4:
            b += 1
        # The histogram around the peak (outside it): a broad spread of bodies, or nothing.
        floor = _median(h[max(a - 12, 0) : a] + h[b + 1 : b + 13])
        sharp = top / max(floor, 1e-9 * top, 1e-12)
        if sharp < self.min_sharpness:
            return None
        # one bin of slack each side for the pixels' own noise
        return ShadowBand(lo=(a - 1) / BINS, hi=(b + 2) / BINS, peak=(p + 0.5) / BINS, sharpness=float(sharp))

    def is_shadow(self, ratio: np.ndarray) -> np.ndarray:
        """Which candidates (by ratio) are cast shadow.

        Before the model is ready, or with no sharp peak: all of them, MOG2's call.  Real scenes with
        soft or patchy shadows (overcast, shadows on textured ground) show no single ratio, and taking
        every candidate for a body then glues real shadows to the vehicles.
        """
        if not self.ready or self.band is None:
            return np.ones(ratio.shape, dtype=bool)
        return (ratio >= self.band.lo) & (ratio < self.band.hi)
