"""Named scene presets: camera, road, light, traffic and the scripted event of each.

``steady`` (free flow), ``following`` (dense traffic at short headways), ``rear_end``
(a follower that reacts too late hits a braking leader), ``sideswipe`` (a lane change
into a vehicle in the blind spot), ``stopped`` (a breakdown in a live lane; the others
change lanes around it) and ``lowlight`` (steady flow at night: dark, noisy, lights).

Scripted events are placed by position triggers, so a short pre-simulation of the
scripted vehicles alone tells where the contact happens; the trigger is then shifted so
that it happens at the chosen spot in view, and the vehicles' entry time is chosen so
that it happens at the chosen time.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from service.synth.camera import SynthCamera
from service.synth.motion import Agent, SimRange, TrafficSpec, Trigger, World
from service.synth.road import Lighting, RoadSpec, default_road_offset, visible_x_range
from service.synth.vehicles import sample_body

SCENES = ("steady", "following", "rear_end", "sideswipe", "stopped", "lowlight")


class SceneError(ValueError):
    """A scene request that cannot be built (unknown preset, impossible parameters)."""


@dataclass(frozen=True)
class SceneSpec:
    name: str
    camera: SynthCamera
    road: RoadSpec
    lighting: Lighting = field(default_factory=Lighting)
    traffic: TrafficSpec | None = field(default_factory=TrafficSpec)
    duration: float = 30.0
    fps: float = 25.0
    seed: int = 0
    speed_limit_kmh: float = 110.0
    event_heading: Literal["going", "coming"] = "going"  # travel of the scripted vehicles w.r.t. the camera
    event_place: float = 0.3  # where along the visible road (0 near, 1 far, within 110 m) the event happens
    event_time: float = 0.5  # when (fraction of the duration)
    noise_sigma: float = 0.0  # sensor noise, grey levels (the codec adds its own artefacts)

    @property
    def n_frames(self) -> int:
        return int(round(self.duration * self.fps))

    @property
    def substeps(self) -> int:
        return max(1, math.ceil(100.0 / self.fps))


DEFAULT_CAMERA = {"height_m": 10.0, "pitch_deg": 14.0, "yaw_deg": 22.0, "roll_deg": 0.0, "fov_deg": 60.0}


def make_scene(
    name: str,
    seed: int = 0,
    duration: float | None = None,
    fps: float = 25.0,
    width: int = 1920,
    height: int = 1080,
    camera: dict | None = None,
    road_offset: float | None = None,
    **overrides,
) -> SceneSpec:
    """The preset ``name`` with any camera parameters and spec fields overridden."""
    if name not in SCENES:
        raise SceneError(f"unknown scene {name!r}; expected one of {', '.join(SCENES)}")
    if not (math.isfinite(fps) and 1 <= fps <= 120):
        raise SceneError(f"fps must be between 1 and 120, got {fps}")
    dur = 30.0 if duration is None else float(duration)
    if not (math.isfinite(dur) and 1.0 <= dur <= 3600.0):
        raise SceneError(f"duration must be between 1 and 3600 seconds, got {duration}")
    cam_kw = dict(DEFAULT_CAMERA)
    cam_kw.update({k: v for k, v in (camera or {}).items() if v is not None})
    cam = SynthCamera(width=width, height=height, **cam_kw)
    offset = default_road_offset(cam) if road_offset is None else float(road_offset)
    road = RoadSpec(offset_y=offset, dash_phase_m=float(np.random.default_rng(seed).uniform(0, 9)))
    traffic = TrafficSpec()
    lighting = Lighting()
    extra: dict = {}
    if name == "following":
        traffic = TrafficSpec(flow_per_lane=2200, headway_s=0.6, idm_headway=0.6, speed_kmh=88, lane_change_rate=0.01)
    elif name == "rear_end":
        traffic = TrafficSpec(flow_per_lane=800)
        extra = {"event_heading": "going"}
    elif name == "sideswipe":
        traffic = TrafficSpec(flow_per_lane=700)
        extra = {"event_heading": "coming"}
    elif name == "stopped":
        traffic = TrafficSpec(flow_per_lane=800)
        extra = {"event_heading": "going", "event_time": 0.3}
    elif name == "lowlight":
        lighting = Lighting(night=True)
        extra = {"noise_sigma": 5.0}
    spec = SceneSpec(name, cam, road, lighting, traffic, dur, float(fps), int(seed), **extra)
    try:
        spec = replace(spec, **overrides)
    except TypeError as err:
        raise SceneError(f"bad scene override: {err}") from None
    if spec.event_heading not in ("going", "coming"):
        raise SceneError(f"event_heading must be 'going' or 'coming', got {spec.event_heading!r}")
    for name_, val in (("event_place", spec.event_place), ("event_time", spec.event_time)):
        if not (math.isfinite(val) and 0.0 <= val <= 1.0):
            raise SceneError(f"{name_} must be a fraction in [0, 1], got {val}")
    if not (math.isfinite(spec.noise_sigma) and 0.0 <= spec.noise_sigma <= 50.0):
        raise SceneError(f"noise_sigma must be between 0 and 50 grey levels, got {spec.noise_sigma}")
    return spec


def sim_range(spec: SceneSpec) -> SimRange:
    lo, hi = visible_x_range(spec.camera, spec.road)
    return SimRange(lo - 45.0, hi + 45.0)


def _event_x(spec: SceneSpec, direction: int) -> float:
    """World X of the scripted event: ``event_place`` of the way along the visible road."""
    cam = spec.camera
    lo, hi = visible_x_range(cam, spec.road, max_dist=110.0)
    sx = cam.road_signs[0]
    near, far = sorted((sx * lo, sx * hi))
    near = max(near, 0.0)
    rx = near + spec.event_place * (far - near)
    del direction
    return float(sx * rx)


def _event_direction(spec: SceneSpec) -> int:
    going = int(spec.camera.road_signs[0])
    return going if spec.event_heading == "going" else -going


def _lanes(world: World, direction: int) -> list:
    lanes = [ln for ln in world.lanes if ln.direction == direction]
    if not lanes:
        raise SceneError(f"the road has no lane for travel direction {direction:+d}")
    return sorted(lanes, key=lambda ln: ln.index)


def _presim(spec: SceneSpec, agents: list[Agent], rng_seed: int) -> tuple[float, float, float]:
    """Run the scripted agents alone; (time, world X, world Y) of their first contact."""
    w = World(spec.road, np.random.default_rng(rng_seed), SimRange(-1e6, 1e6), None)
    for a in agents:
        w.add(copy.deepcopy(a))
    dt = 1.0 / (spec.fps * spec.substeps)
    t = 0.0
    while t < 120.0 and not w.collisions:
        w.t = t
        w.advance(dt)
        t += dt
    if not w.collisions:
        raise SceneError("the scripted event produced no contact; the preset's parameters are inconsistent")
    c = w.collisions[0]
    return c.t, c.location[0], c.location[1]


def build_world(spec: SceneSpec) -> World:
    """The world of ``spec`` at t = 0: scripted vehicles placed, traffic pre-filled."""
    rng = np.random.default_rng(spec.seed)
    rng_script = np.random.default_rng(spec.seed + 1_000_003)
    rng_range = sim_range(spec)
    world = World(spec.road, rng, rng_range, spec.traffic)
    if spec.name in ("rear_end", "sideswipe"):
        _script_crash(spec, world, rng_script)
    elif spec.name == "stopped":
        _script_stop(spec, world, rng_script)
    world.prefill()
    return world


def _place(agents: list[Agent], world: World, t_spawn: float, shift: float) -> None:
    for a in agents:
        a.X += shift
        world.add(a, at_t=t_spawn)


def _script_crash(spec: SceneSpec, world: World, rng: np.random.Generator) -> None:
    d = _event_direction(spec)
    lanes = _lanes(world, d)
    x_start = world.range.spawn_x(d)
    t_event = float(np.clip(spec.event_time * spec.duration, 2.0, max(2.0, spec.duration - 4.0)))
    x_target = _event_x(spec, d)
    v = float(rng.uniform(78, 90)) / 3.6
    if spec.name == "rear_end":
        lane = lanes[0]
        lead = Agent(0, sample_body(rng, str(rng.choice(["car", "van"]))), d, lane.id, 0.0, lane.centre_y, v, v)
        foll = Agent(0, sample_body(rng, "car"), d, lane.id, 0.0, lane.centre_y, v, v)
        gap = float(rng.uniform(0.55, 0.7)) * v  # close following: ~0.6 s
        foll.X = x_start - d * 25.0
        lead.X = foll.X + d * (gap + (lead.body.length + foll.body.length) / 2)
        agents = [lead, foll]
        reserved_lanes = [lane.id]

        def set_triggers(xb: float) -> None:
            lead.triggers = [Trigger("brake", at_x=xb, params={"decel": 6.5, "v_target": 7.0})]
            # the follower reacts late (about 1.4 s) and brakes too weakly
            foll.triggers = [Trigger("react", at_x=xb + d * v * 0.6, params={"max_decel": 4.0})]
    else:
        if len(lanes) < 2:
            raise SceneError("a side-swipe needs at least two lanes in the event's direction")
        inner, outer = lanes[1], lanes[0]
        changer = Agent(0, sample_body(rng, "car"), d, outer.id, 0.0, outer.centre_y, v, v)
        other = Agent(0, sample_body(rng, str(rng.choice(["car", "van"]))), d, inner.id, 0.0, inner.centre_y, v, v)
        changer.X = x_start
        other.X = x_start - d * float(rng.uniform(2.0, 3.5))  # alongside, a little behind: the blind spot
        agents = [changer, other]
        reserved_lanes = [inner.id, outer.id]

        def set_triggers(xb: float) -> None:
            changer.triggers = [Trigger("lane_change", at_x=xb, params={"lane": inner.id, "duration": 4.0})]
            other.triggers = []

    for i, a in enumerate(agents):
        a.mode, a.scripted = "cruise", True
        a.id = world.new_id()
        del i
    xb0 = x_start + d * 60.0
    set_triggers(xb0)
    tc, xc, _ = _presim(spec, agents, spec.seed)
    delta = x_target - xc
    set_triggers(xb0 + delta)
    tc += d * delta / v
    t_spawn = t_event - tc
    shift = 0.0
    if t_spawn < 0:  # not enough time to come from outside the view: start nearer (at t = 0)
        shift = d * v * -t_spawn
        if d * (agents[-1].X + shift - (xb0 + delta)) > -5.0:
            raise SceneError(
                f"scene too short ({spec.duration:g} s) for the scripted event at t={t_event:.1f} s; "
                "expected a longer duration or a later event_time"
            )
        t_spawn = 0.0
    _place(agents, world, t_spawn, shift)
    for lid in reserved_lanes:
        world.reserved[lid] = (t_event + 1.0, v * 1.08)


def _script_stop(spec: SceneSpec, world: World, rng: np.random.Generator) -> None:
    d = _event_direction(spec)
    lanes = _lanes(world, d)
    if len(lanes) < 2:
        raise SceneError("a stopped-vehicle scene needs at least two lanes so that traffic can pass")
    lane = lanes[0]
    t_event = float(np.clip(spec.event_time * spec.duration, 2.0, max(2.0, spec.duration - 3.0)))
    x_stop = _event_x(spec, d)
    v = float(rng.uniform(75, 85)) / 3.6
    brake_dist = v * v / (2 * 3.0)  # a 3 m/s^2 stop
    a = Agent(world.new_id(), sample_body(rng, "car"), d, lane.id, world.range.spawn_x(d), lane.centre_y, v, v)
    a.mode, a.scripted = "cruise", True
    a.triggers = [Trigger("stop_at", at_x=x_stop - d * brake_dist, params={"x": x_stop})]
    travel = abs(x_stop - a.X) - brake_dist
    t_stop = travel / v + 2 * brake_dist / v
    t_spawn = t_event - t_stop
    shift = 0.0
    if t_spawn < 0:
        shift = d * min(v * -t_spawn, max(0.0, travel - 5.0))
        t_spawn = 0.0
    _place([a], world, t_spawn, shift)
    world.reserved[lane.id] = (t_spawn + 1.0, v * 1.08)
