"""The synthetic world's camera: an explicit pinhole ``K [R | t]`` over the road plane.

World frame: the road surface is the plane ``z = 0`` (z up, metres), the road runs along
world ``X``, world ``Y`` is across it (to the left when looking along +X); the camera
stands at ``(0, 0, height_m)``.  Camera frame (OpenCV): x right, y down, z forward.

This module deliberately does not use `service.geometry`: the accuracy tests compare
crashcast's projection against this one, so the two must be written independently.

*crashcast's road frame.*  crashcast (`service.geometry.image_to_road`) measures road
points in metres with the origin on the road below the camera, ``x`` along the road
direction whose camera-frame z component is positive (``Calibration.e_u``) and ``y`` along
the horizontal perpendicular with positive camera-frame z (``Calibration.e_v``).  In world
terms that is ``x = sx * X``, ``y = sy * Y`` with ``sx = sign(forward_X)``,
``sy = sign(forward_Y)`` (`road_signs`); the map may be a mirror (``sx * sy = -1``).  All
ground truth is written in this frame so that it compares directly to crashcast's output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.calibration import Calibration

# Forward components below this make a vanishing point practically infinite (a camera
# looking exactly along or exactly across the road), which no two-VP calibration allows.
MIN_AXIS_COMPONENT = 0.02


class CameraError(ValueError):
    """Camera parameters that do not describe a usable traffic camera."""


@dataclass(frozen=True, eq=False)
class SynthCamera:
    """Pinhole camera at height ``height_m`` above the road plane.

    ``pitch_deg`` is the downward tilt of the optical axis (> 0), ``yaw_deg`` its heading
    measured from world +X towards +Y (0 = looking along the road, 90 = across it; both
    extremes are refused because a vanishing point would be at infinity), ``roll_deg`` a
    rotation of the image about the optical axis, ``fov_deg`` the horizontal field of view.
    """

    height_m: float = 10.0
    pitch_deg: float = 15.0
    yaw_deg: float = 20.0
    roll_deg: float = 0.0
    fov_deg: float = 60.0
    width: int = 1920
    height: int = 1080
    pp: tuple[float, float] | None = None
    K: np.ndarray = field(init=False, repr=False)
    R: np.ndarray = field(init=False, repr=False)
    t: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        vals = {
            "height_m": self.height_m,
            "pitch_deg": self.pitch_deg,
            "yaw_deg": self.yaw_deg,
            "roll_deg": self.roll_deg,
            "fov_deg": self.fov_deg,
        }
        for name, v in vals.items():
            if not math.isfinite(float(v)):
                raise CameraError(f"{name} must be a finite number, got {v}")
        if not self.height_m > 0:
            raise CameraError(f"height_m must be positive (metres above the road), got {self.height_m}")
        if not 0.5 <= self.pitch_deg <= 85:
            raise CameraError(
                f"pitch_deg must be in [0.5, 85] degrees (looking down at the road), got {self.pitch_deg}"
            )
        if not 5 <= self.fov_deg <= 150:
            raise CameraError(f"fov_deg must be in [5, 150] degrees (horizontal field of view), got {self.fov_deg}")
        if not -60 <= self.roll_deg <= 60:
            raise CameraError(f"roll_deg must be in [-60, 60] degrees, got {self.roll_deg}")
        if int(self.width) < 16 or int(self.height) < 16:
            raise CameraError(f"image size must be at least 16x16 pixels, got {self.width}x{self.height}")
        yaw = math.radians(self.yaw_deg)
        if abs(math.cos(yaw)) < MIN_AXIS_COMPONENT:
            raise CameraError(
                f"yaw_deg={self.yaw_deg} looks (almost) exactly across the road: the road's vanishing point "
                "would be at infinity; expected a yaw at least ~1 degree away from +-90"
            )
        if abs(math.sin(yaw)) < MIN_AXIS_COMPONENT:
            raise CameraError(
                f"yaw_deg={self.yaw_deg} looks (almost) exactly along the road: the cross-road vanishing point "
                "would be at infinity; expected a yaw at least ~1.2 degrees away from 0 and 180"
            )
        put = object.__setattr__
        put(self, "width", int(self.width))
        put(self, "height", int(self.height))
        cx, cy = (self.width / 2.0, self.height / 2.0) if self.pp is None else (float(self.pp[0]), float(self.pp[1]))
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise CameraError(f"pp must be finite pixel coordinates, got {self.pp}")
        put(self, "pp", (cx, cy))
        f = (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        put(self, "K", np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]))
        pitch, roll = math.radians(self.pitch_deg), math.radians(self.roll_deg)
        forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
        right0 = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down0 = np.cross(forward, right0)
        right = math.cos(roll) * right0 + math.sin(roll) * down0
        down = -math.sin(roll) * right0 + math.cos(roll) * down0
        R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
        put(self, "R", R)
        put(self, "t", -R @ self.centre)

    # -- basic geometry -------------------------------------------------------------
    @property
    def focal(self) -> float:
        return float(self.K[0, 0])

    @property
    def centre(self) -> np.ndarray:
        return np.array([0.0, 0.0, float(self.height_m)])

    @property
    def forward(self) -> np.ndarray:
        return self.R[2]

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.width, self.height)

    def params(self) -> dict:
        return {
            "height_m": float(self.height_m),
            "pitch_deg": float(self.pitch_deg),
            "yaw_deg": float(self.yaw_deg),
            "roll_deg": float(self.roll_deg),
            "fov_deg": float(self.fov_deg),
            "width": self.width,
            "height": self.height,
            "pp": [float(self.pp[0]), float(self.pp[1])],
        }

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """Camera-frame coordinates (N,3) of world points (N,3)."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        return p @ self.R.T + self.t

    def project_camera(self, pc: np.ndarray) -> np.ndarray:
        """Pixels of camera-frame points; NaN for points on or behind the camera plane."""
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(z > 1e-9, 1.0 / z, np.nan)
        f = self.K[0, 0]
        u = f * pc[..., 0] * inv + self.K[0, 2]
        v = f * pc[..., 1] * inv + self.K[1, 2]
        return np.stack([u, v], axis=-1)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N,2) of world points (N,3) (OpenCV convention: the centre of
        the top-left pixel is (0, 0)); NaN where a point is behind the camera."""
        p = np.asarray(points_world, dtype=np.float64)
        lead = p.shape[:-1]
        return self.project_camera(self.to_camera(p.reshape(-1, 3))).reshape(*lead, 2)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """World-frame ray directions (N,3) through pixels (N,2)."""
        q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        f = self.K[0, 0]
        d_cam = np.column_stack([(q[:, 0] - self.K[0, 2]) / f, (q[:, 1] - self.K[1, 2]) / f, np.ones(len(q))])
        return d_cam @ self.R  # R^T d for each row

    def image_to_ground(self, uv: np.ndarray) -> np.ndarray:
        """World ``(X, Y)`` (N,2) where pixel rays meet the road plane; NaN above the horizon."""
        d = self.pixel_rays(uv)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(d[:, 2] < -1e-12, -self.height_m / d[:, 2], np.nan)
        return np.column_stack([d[:, 0] * s, d[:, 1] * s])

    # -- crashcast's view of this camera --------------------------------------------
    def vanishing_point_h(self, direction_world: np.ndarray) -> np.ndarray:
        """Homogeneous image (3,) of a world direction: ``K R d``."""
        return self.K @ (self.R @ np.asarray(direction_world, dtype=np.float64))

    @property
    def road_signs(self) -> tuple[float, float]:
        """``(sx, sy)``: crashcast's road frame is ``x = sx*X``, ``y = sy*Y`` (see module doc)."""
        return (float(np.sign(self.forward[0])), float(np.sign(self.forward[1])))

    def world_to_road(self, xy: np.ndarray) -> np.ndarray:
        """World ``(X, Y)`` (..., 2) -> crashcast road frame ``(x, y)`` metres."""
        sx, sy = self.road_signs
        return np.asarray(xy, dtype=np.float64)[..., :2] * np.array([sx, sy])

    def road_to_world(self, xy: np.ndarray) -> np.ndarray:
        """crashcast road frame ``(x, y)`` -> world ``(X, Y)`` (the map is its own inverse)."""
        return self.world_to_road(xy)

    def heading_to_road(self, heading_world_rad: np.ndarray) -> np.ndarray:
        """A world heading (angle from +X towards +Y) as an angle in crashcast's road frame."""
        sx, sy = self.road_signs
        h = np.asarray(heading_world_rad, dtype=np.float64)
        return np.arctan2(sy * np.sin(h), sx * np.cos(h))

    def calibration(self) -> Calibration:
        """The exact crashcast calibration of this camera.

        vp1 is the image of the road direction, vp2 of the horizontal perpendicular; the
        scale makes crashcast's metres world metres (its camera height ``|offset|*scale``
        equals ``height_m``).
        """
        vp1 = self.vanishing_point_h(np.array([1.0, 0.0, 0.0]))
        vp2 = self.vanishing_point_h(np.array([0.0, 1.0, 0.0]))
        cal = Calibration(vp1, vp2, np.array(self.pp, dtype=np.float64))
        return cal.with_scale(float(self.height_m) / abs(cal.offset))
