"""Traffic in continuous time: car following (IDM), lane changes, scripted events, crashes.

The simulation runs in world coordinates (metres, seconds) with a fixed sub-step that
divides the frame interval, so every frame time is a simulation time.  Longitudinal
motion is integrated exactly for the piecewise-constant acceleration of each sub-step;
lateral motion during a lane change follows a quintic (smooth position, speed and
acceleration), and the heading follows the path (the direction of the velocity).

Contacts between footprints are found at the exact instant (bisection on the sub-step)
and turned into a crash: an inelastic momentum exchange along the road, a small lateral
rebound for a side-swipe, then hard braking (6-9 m/s^2) to a standstill.

All randomness is drawn in `World.decide`, once per sub-step and never while a step is
re-run for the bisection, so a seed fixes the whole history.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.gaps import quad_distance
from service.synth.road import Lane, RoadSpec
from service.synth.vehicles import VehicleBody, footprints, sample_body


@dataclass
class Trigger:
    """Fires once when the agent reaches ``at_x`` (world X, in its travel direction) or
    ``after_s`` seconds after the previous trigger fired; then applies ``action``."""

    action: str  # "brake" | "react" | "lane_change" | "stop_at" | "cruise" | "idm"
    at_x: float | None = None
    after_s: float | None = None
    params: dict = field(default_factory=dict)


@dataclass
class Agent:
    id: int
    body: VehicleBody
    direction: int
    lane: int
    X: float
    Y: float
    v: float
    v_des: float
    mode: str = "idm"  # idm | cruise | brake | stopping | stopped | crashed
    scripted: bool = False
    idm_headway: float = 1.3
    idm_a: float = 1.4
    idm_b: float = 2.2
    idm_s0: float = 2.5
    max_decel: float = 8.0
    brake_decel: float = 0.0
    brake_target: float = 0.0
    stop_x: float = 0.0
    crash_decel: float = 0.0
    lc: tuple[float, float, float, float, int] | None = None  # (t0, y0, y1, duration, target lane)
    bounce: tuple[float, float, float, float] | None = None  # (t0, y0, v0, tau)
    heading: float = 0.0
    heading_fixed: bool = False
    vy: float = 0.0
    triggers: list[Trigger] = field(default_factory=list)
    trig_i: int = 0
    trig_t: float = 0.0
    active: bool = True
    next_decision_t: float = 0.0
    next_speed_change_t: float = 0.0
    base_v_des: float = 0.0
    t_stop: float | None = None
    stop_reason: str | None = None

    def __post_init__(self) -> None:
        self.heading = 0.0 if self.direction > 0 else math.pi
        if self.base_v_des == 0.0:
            self.base_v_des = self.v_des

    @property
    def speed(self) -> float:
        return math.hypot(self.v, self.vy)

    def state(self) -> dict:
        return dict(self.__dict__)

    def restore(self, st: dict) -> None:
        self.__dict__.update(st)


def _quintic(tau: float) -> tuple[float, float]:
    tau = min(max(tau, 0.0), 1.0)
    q = tau**3 * (10 - 15 * tau + 6 * tau * tau)
    dq = 30 * tau * tau * (1 - tau) ** 2
    return q, dq


@dataclass
class Collision:
    t: float
    a: int
    b: int
    kind: str
    location: tuple[float, float]  # world X, Y
    footprints: np.ndarray  # (2,4,2) world, at the contact instant
    speeds: tuple[float, float]  # m/s just before the contact


@dataclass
class TrafficSpec:
    """Background traffic: flow per lane (veh/h), desired speeds, driver behaviour."""

    flow_per_lane: float = 900.0
    speed_kmh: float = 95.0
    speed_sd_kmh: float = 9.0
    lane_speed_step_kmh: float = 7.0  # faster towards the median
    headway_s: float = 1.4
    lane_change_rate: float = 0.02  # discretionary changes per vehicle per second
    idm_headway: float = 1.3  # desired time headway of the car-following model
    speed_change_every_s: float = 8.0
    truck_share: float | None = None


@dataclass
class SimRange:
    x_lo: float
    x_hi: float

    def spawn_x(self, direction: int) -> float:
        return self.x_lo if direction > 0 else self.x_hi

    def end_x(self, direction: int) -> float:
        return self.x_hi if direction > 0 else self.x_lo


class World:
    """Agents on a road, stepped by `run`; frames recorded at every ``substeps`` steps."""

    def __init__(
        self,
        road: RoadSpec,
        rng: np.random.Generator,
        sim_range: SimRange,
        traffic: TrafficSpec | None,
        reserved: dict[int, tuple[float, float]] | None = None,
    ) -> None:
        self.road = road
        self.lanes: list[Lane] = road.lanes()
        self.rng = rng
        self.range = sim_range
        self.traffic = traffic
        self.agents: list[Agent] = []
        self.retired: list[Agent] = []  # agents that left the simulated stretch
        self.t = 0.0
        self.collisions: list[Collision] = []
        self.collided: set[tuple[int, int]] = set()
        self.pending: list[tuple[float, Agent]] = []  # scripted agents waiting for their spawn time
        # lane id -> (t_from, t_to): no discretionary lane changes into it, traffic in it
        # spawned no later than t_to... (kept clear ahead of scripted vehicles)
        self.reserved = reserved or {}
        self.next_spawn: dict[int, float] = {}
        self.lane_speed: dict[int, float] = {}
        self._next_id = 1

    # -- population -------------------------------------------------------------------
    def new_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    def lane_v_des(self, lane: Lane, body: VehicleBody) -> float:
        tr = self.traffic
        assert tr is not None
        v = (tr.speed_kmh + lane.index * tr.lane_speed_step_kmh + self.rng.normal(0, tr.speed_sd_kmh)) / 3.6
        if body.kind == "truck":
            v = min(v, self.rng.uniform(80, 90) / 3.6)
        return float(max(v, 30 / 3.6))

    def _body(self) -> VehicleBody:
        tr = self.traffic
        if tr is not None and tr.truck_share is not None:
            kind = "truck" if self.rng.random() < tr.truck_share else ("van" if self.rng.random() < 0.18 else "car")
            return sample_body(self.rng, kind)
        return sample_body(self.rng)

    def add(self, agent: Agent, at_t: float = 0.0) -> Agent:
        if at_t <= self.t + 1e-9:
            self.agents.append(agent)
        else:
            self.pending.append((at_t, agent))
        return agent

    def prefill(self) -> None:
        """Vehicles already on the road at t = 0, spaced by the traffic's headways."""
        if self.traffic is None:
            return
        tr = self.traffic
        for lane in self.lanes:
            start, end = self.range.spawn_x(lane.direction), self.range.end_x(lane.direction)
            d = lane.direction
            pos = end - d * self.rng.uniform(0, 20)
            while d * (pos - start) > 0:
                body = self._body()
                v_des = self.lane_v_des(lane, body)
                res = self.reserved.get(lane.id)
                if res is not None:
                    v_des = max(v_des, res[1])
                gap = v_des * max(tr.headway_s, self.rng.exponential(3600.0 / tr.flow_per_lane)) + body.length
                a = Agent(self.new_id(), body, d, lane.id, pos, lane.centre_y, v_des, v_des, idm_headway=tr.idm_headway)
                a.next_speed_change_t = self.rng.uniform(0, tr.speed_change_every_s)
                a.next_decision_t = self.rng.uniform(0, 1.0)
                if self._clear_of_scripted(a):
                    self.agents.append(a)
                pos -= d * gap
            self.next_spawn[lane.id] = 0.0

    def _clear_of_scripted(self, a: Agent) -> bool:
        """A pre-filled vehicle may share a lane with scripted ones only well ahead of them."""
        scripted = [s for _, s in self.pending] + [s for s in self.agents if s.scripted]
        return all(not (s.lane == a.lane and a.direction * (a.X - s.X) < 40.0) for s in scripted)

    def spawn(self) -> None:
        still = []
        for at_t, a in self.pending:
            if at_t <= self.t + 1e-9 and (
                a.scripted or self._lane_gap_ahead(self.lanes[a.lane], a.X, a.body.length)[0] > 5.0
            ):
                self.agents.append(a)
            else:
                still.append((at_t, a))
        self.pending = still
        if self.traffic is None:
            return
        tr = self.traffic
        for lane in self.lanes:
            if self.t < self.next_spawn.get(lane.id, 0.0):
                continue
            res = self.reserved.get(lane.id)
            # A reserved lane gets no new traffic just before its scripted vehicles arrive.
            if res is not None and any(at - self.t < 6.0 for at, s in self.pending if s.lane == lane.id):
                continue
            x0 = self.range.spawn_x(lane.direction)
            body = self._body()
            v_des = self.lane_v_des(lane, body)
            if res is not None and self.t < res[0]:
                v_des = max(v_des, res[1])
            # Free space ahead of the spawn point?
            lead_gap, lead_v = self._lane_gap_ahead(lane, x0, body.length)
            need = body.length + 4.0 + v_des * max(tr.headway_s, 0.5) + 2.5 * max(0.0, v_des - lead_v)
            if lead_gap < need:
                self.next_spawn[lane.id] = self.t + 0.2
                continue
            v0 = min(v_des, lead_v + max(0.0, (lead_gap - need) / 4.0)) if lead_v < v_des else v_des
            a = Agent(
                self.new_id(), body, lane.direction, lane.id, x0, lane.centre_y, v0, v_des, idm_headway=tr.idm_headway
            )
            a.next_speed_change_t = self.t + self.rng.uniform(0, tr.speed_change_every_s)
            a.next_decision_t = self.t + self.rng.uniform(0, 1.0)
            self.agents.append(a)
            self.next_spawn[lane.id] = self.t + max(tr.headway_s, self.rng.exponential(3600.0 / tr.flow_per_lane))

    def _lane_gap_ahead(self, lane: Lane, x0: float, length: float) -> tuple[float, float]:
        best, best_v = math.inf, math.inf
        for b in self.agents:
            if not b.active or b.direction != lane.direction:
                continue
            joining = b.lc is not None and b.lc[4] == lane.id
            if abs(b.Y - lane.centre_y) > (lane.width / 2 + b.body.width / 2) and not joining:
                continue
            d = lane.direction * (b.X - x0) - (length + b.body.length) / 2
            if d > -b.body.length - length and d < best:
                best, best_v = d, b.v
        return best, best_v

    def despawn(self) -> None:
        for a in self.agents:
            if a.active and a.direction * (a.X - self.range.end_x(a.direction)) > 0:
                a.active = False
        self.retired.extend(a for a in self.agents if not a.active)
        self.agents = [a for a in self.agents if a.active]

    # -- decisions (all randomness lives here) ------------------------------------------
    def decide(self) -> None:
        tr = self.traffic
        for a in self.agents:
            if a.scripted or a.mode not in ("idm",):
                continue
            if tr is not None and self.t >= a.next_speed_change_t:
                a.v_des = float(np.clip(a.v_des * self.rng.uniform(0.92, 1.08), 0.8 * a.base_v_des, 1.2 * a.base_v_des))
                a.next_speed_change_t = self.t + self.rng.uniform(0.5, 1.5) * (tr.speed_change_every_s if tr else 8.0)
            if a.lc is not None or self.t < a.next_decision_t:
                continue
            a.next_decision_t = self.t + 0.5
            gap, lead = self._leader_of(a)
            lane = self.lanes[a.lane]
            same = [ln for ln in self.lanes if ln.direction == a.direction]
            blocked = (
                lead is not None and gap < 80.0 and (lead.mode in ("stopped", "crashed", "stopping") or lead.v < 2.5)
            )
            choices: list[Lane] = []
            if blocked:
                choices = sorted(
                    (ln for ln in same if abs(ln.index - lane.index) == 1), key=lambda ln: -ln.index
                )  # prefer the faster lane
                if not choices:
                    continue
            elif tr is not None:
                r_overtake, r_random = self.rng.random(), self.rng.random()
                if lead is not None and gap < 45.0 and lead.v < a.v_des - 3.0 and r_overtake < 0.5:
                    choices = [ln for ln in same if ln.index == lane.index + 1]
                elif r_random < tr.lane_change_rate * 0.5:  # one decision every 0.5 s
                    choices = [ln for ln in same if abs(ln.index - lane.index) == 1]
                    if choices:
                        choices = [choices[int(self.rng.integers(len(choices)))]]
            for target in choices:
                if self._reserved_now(target.id) and not blocked:
                    continue
                if self._gap_ok(a, target):
                    dur = float(self.rng.uniform(3.5, 5.0)) if not blocked else float(self.rng.uniform(2.8, 3.6))
                    a.lc = (self.t, a.Y, target.centre_y, dur, target.id)
                    break

    def _reserved_now(self, lane_id: int) -> bool:
        r = self.reserved.get(lane_id)
        return r is not None and self.t < r[0]

    def _gap_ok(self, a: Agent, target: Lane) -> bool:
        for b in self.agents:
            if b is a or not b.active or b.direction != a.direction:
                continue
            in_target = abs(b.Y - target.centre_y) < (a.body.width + b.body.width) / 2 + 0.6
            if b.lc is not None and b.lc[4] == target.id:
                in_target = True
            if not in_target:
                continue
            d = a.direction * (b.X - a.X)
            if b.scripted and b.mode not in ("stopped", "crashed") and abs(d) < 120.0:
                return False
            g = abs(d) - (a.body.length + b.body.length) / 2
            if d >= 0:
                if b.v < 2.5 and g < 90:
                    return False
                if g < 6.0 + 0.7 * a.v + 2.0 * max(0.0, a.v - b.v):
                    return False
            elif g < 6.0 + 1.0 * b.v + 2.5 * max(0.0, b.v - a.v):
                return False
        return True

    def _leader_of(self, a: Agent) -> tuple[float, Agent | None]:
        best, who = math.inf, None
        for b in self.agents:
            if b is a or not b.active or b.direction != a.direction:
                continue
            d = a.direction * (b.X - a.X)
            if d <= 0:
                continue
            lat = (a.body.width + b.body.width) / 2 + 0.4
            if abs(b.Y - a.Y) > lat and not (a.lc is not None and abs(b.Y - a.lc[2]) < lat):
                continue
            g = d - (a.body.length + b.body.length) / 2
            if g < best:
                best, who = g, b
        return best, who

    # -- physics ---------------------------------------------------------------------
    def _fire_triggers(self, a: Agent, t: float) -> None:
        while a.trig_i < len(a.triggers):
            tr = a.triggers[a.trig_i]
            if tr.at_x is not None:
                if a.direction * (a.X - tr.at_x) < 0:
                    return
            elif tr.after_s is not None and t - a.trig_t < tr.after_s:
                return
            a.trig_i += 1
            a.trig_t = t
            p = tr.params
            if a.mode in ("crashed", "stopped"):
                continue
            if tr.action == "brake":
                a.mode, a.brake_decel, a.brake_target = "brake", p["decel"], p.get("v_target", 0.0)
            elif tr.action == "react":
                a.mode, a.max_decel = "idm", p.get("max_decel", a.max_decel)
            elif tr.action == "cruise":
                a.mode = "cruise"
            elif tr.action == "idm":
                a.mode = "idm"
            elif tr.action == "stop_at":
                a.mode, a.stop_x = "stopping", p["x"]
            elif tr.action == "lane_change":
                lane = self.lanes[p["lane"]]
                a.lc = (t, a.Y, lane.centre_y, p.get("duration", 3.5), lane.id)
            else:
                raise ValueError(f"unknown trigger action {tr.action!r}")

    def _leaders(self, act: list[Agent]) -> tuple[np.ndarray, np.ndarray]:
        n = len(act)
        X = np.array([a.X for a in act])
        Y = np.array([a.Y for a in act])
        D = np.array([a.direction for a in act], dtype=np.float64)
        L = np.array([a.body.length for a in act])
        W = np.array([a.body.width for a in act])
        Yt = np.array([a.lc[2] if a.lc is not None else a.Y for a in act])
        V = np.array([a.v for a in act])
        dX = D[:, None] * (X[None, :] - X[:, None])
        lat = (W[:, None] + W[None, :]) / 2 + 0.4
        corridor = (np.abs(Y[None, :] - Y[:, None]) < lat) | (np.abs(Y[None, :] - Yt[:, None]) < lat)
        cand = (D[:, None] == D[None, :]) & corridor & (dX > 0) & ~np.eye(n, dtype=bool)
        gap = np.where(cand, dX - (L[:, None] + L[None, :]) / 2, np.inf)
        j = np.argmin(gap, axis=1) if n else np.zeros(0, int)
        s = gap[np.arange(n), j] if n else np.zeros(0)
        vl = np.where(np.isfinite(s), V[j] if n else 0.0, 0.0)
        return s, vl

    def step(self, dt: float) -> None:
        act = [a for a in self.agents if a.active]
        t0 = self.t
        for a in act:
            self._fire_triggers(a, t0)
        s, vl = self._leaders(act) if act else (np.zeros(0), np.zeros(0))
        for i, a in enumerate(act):
            acc = 0.0
            if a.mode == "idm":
                gap = float(s[i])
                v = a.v
                if math.isfinite(gap):
                    s_star = a.idm_s0 + max(
                        0.0, v * a.idm_headway + v * (v - vl[i]) / (2 * math.sqrt(a.idm_a * a.idm_b))
                    )
                    inter = (s_star / max(gap, 0.1)) ** 2
                else:
                    inter = 0.0
                acc = a.idm_a * (1 - (v / max(a.v_des, 0.1)) ** 4 - inter)
                acc = min(max(acc, -a.max_decel), a.idm_a)
            elif a.mode == "brake":
                if a.v <= a.brake_target + 1e-9:
                    a.mode, a.v = "cruise", a.brake_target
                else:
                    acc = -min(a.brake_decel, (a.v - a.brake_target) / dt)
            elif a.mode == "stopping":
                d = a.direction * (a.stop_x - a.X)
                # the constant deceleration that ends exactly at the stop point
                acc = -a.v / dt if d <= 1e-3 or a.v < 0.05 else -(a.v * a.v) / (2 * d)
            elif a.mode == "crashed":
                acc = -a.crash_decel
            elif a.mode == "stopped":
                acc = 0.0
            # integrate the longitudinal motion exactly for constant acceleration
            v0 = a.v
            v1 = v0 + acc * dt
            if v1 <= 0.0:
                dist = (v0 * v0 / (2 * -acc)) if acc < 0 else 0.0
                v1 = 0.0
                if a.mode in ("crashed", "stopping") or (a.mode == "brake" and a.brake_target <= 0):
                    a.mode = "stopped"
                    if a.t_stop is None:
                        a.t_stop = t0 + (v0 / -acc if acc < 0 else 0.0)
                        a.stop_reason = a.stop_reason or "breakdown"
            else:
                dist = (v0 + v1) / 2 * dt
            a.X += a.direction * dist
            a.v = v1
            # lateral motion
            t1 = t0 + dt
            if a.lc is not None and a.mode != "crashed" and a.mode != "stopped":
                lt0, y0, y1, dur, target = a.lc
                q, dq = _quintic((t1 - lt0) / dur)
                a.Y = y0 + (y1 - y0) * q
                a.vy = (y1 - y0) * dq / dur
                if t1 - lt0 >= dur:
                    a.Y, a.vy, a.lane, a.lc = y1, 0.0, target, None
            elif a.mode == "stopped":
                a.vy, a.bounce = 0.0, None  # standing still: no more sideways drift either
            elif a.bounce is not None:
                bt0, by0, bv0, tau = a.bounce
                e = math.exp(-(t1 - bt0) / tau)
                a.Y = by0 + bv0 * tau * (1 - e)
                a.vy = bv0 * e
            else:
                a.vy = 0.0
            if not a.heading_fixed and math.hypot(a.v, a.vy) > 0.05:
                a.heading = math.atan2(a.vy, a.direction * a.v)
        self.t = t1 if act else t0 + dt

    # -- contacts --------------------------------------------------------------------
    def _contacts(self) -> list[tuple[int, int]]:
        act = [a for a in self.agents if a.active]
        if len(act) < 2:
            return []
        X = np.array([a.X for a in act])
        Y = np.array([a.Y for a in act])
        L = np.array([a.body.length for a in act])
        W = np.array([a.body.width for a in act])
        i, j = np.triu_indices(len(act), 1)
        r = 0.5 * np.hypot(L, W)  # bounding circles: only pairs whose circles meet can touch
        near = np.hypot(X[i] - X[j], Y[i] - Y[j]) <= r[i] + r[j]
        i, j = i[near], j[near]
        if len(i) == 0:
            return []
        fp = self._footprints(act)
        d = quad_distance(fp[i], fp[j])
        out = []
        for k in np.nonzero(d <= 0.0)[0]:
            a, b = act[i[k]], act[j[k]]
            key = (min(a.id, b.id), max(a.id, b.id))
            if key not in self.collided:
                out.append(key)
        return out

    @staticmethod
    def _footprints(act: list[Agent]) -> np.ndarray:
        return footprints(
            np.array([a.X for a in act]),
            np.array([a.Y for a in act]),
            np.array([a.heading for a in act]),
            np.array([a.body.length for a in act]),
            np.array([a.body.width for a in act]),
        )

    def advance(self, dt: float) -> None:
        """One sub-step with contact handling: stop at the first contact, crash, go on."""
        snap = [(a, a.state()) for a in self.agents]
        t_start = self.t
        self.step(dt)
        hits = self._contacts()
        if not hits:
            return
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = (lo + hi) / 2
            self._restore(snap, t_start)
            self.step(dt * mid)
            if self._contacts():
                hi = mid
            else:
                lo = mid
        self._restore(snap, t_start)
        self.step(dt * hi)
        for key in self._contacts():
            self._crash(key)
        self.advance(dt * (1 - hi)) if hi < 1 - 1e-12 else None
        # the remaining part of the sub-step ends exactly on the original time grid
        self.t = t_start + dt

    def _restore(self, snap: list[tuple[Agent, dict]], t: float) -> None:
        for a, st in snap:
            a.restore(dict(st))
        self.t = t

    def _crash(self, key: tuple[int, int]) -> None:
        by_id = {a.id: a for a in self.agents}
        a, b = by_id[key[0]], by_id[key[1]]
        self.collided.add(key)
        fp = self._footprints([a, b])
        loc = _contact_point(fp[0], fp[1])
        dx = abs(a.X - b.X)
        lateral_event = (a.lc is not None or b.lc is not None) and dx < (a.body.length + b.body.length) / 2 - 0.3
        kind = "sideswipe" if lateral_event else "rear_end"
        self.collisions.append(Collision(self.t, a.id, b.id, kind, loc, fp.copy(), (a.speed, b.speed)))
        ma, mb = a.body.mass, b.body.mass
        front, rear = (a, b) if a.direction * (a.X - b.X) > 0 else (b, a)
        if kind == "rear_end":
            vc = (ma * a.v + mb * b.v) / (ma + mb)
            a.v = b.v = vc
        else:
            # a glancing blow: both lose a little speed, and push apart sideways
            a.v *= 0.92
            b.v *= 0.92
        front.crash_decel, rear.crash_decel = 6.2, 7.8  # the rear one brakes harder: they separate
        for v, other in ((a, b), (b, a)):
            v.mode = "crashed"
            v.scripted = True
            v.stop_reason = "crash"
            v.lc = None
            v.heading_fixed = True
            sign = 1.0 if v.Y >= other.Y else -1.0
            if kind == "sideswipe":  # pushed apart sideways, the push dying out in ~0.5 s
                v.bounce = (self.t, v.Y, sign * 0.5, 0.5)
                v.vy = v.bounce[2]
            else:
                v.bounce, v.vy = None, 0.0

    # -- running ---------------------------------------------------------------------
    def run(self, duration: float, fps: float, substeps: int, record) -> None:
        """Simulate ``duration`` seconds; call ``record(frame, t, agents)`` at every frame."""
        n_frames = int(round(duration * fps))
        dt = 1.0 / (fps * substeps)
        for f in range(n_frames):
            tf = f / fps
            self.t = tf  # stay exactly on the frame grid
            self.spawn()
            record(f, tf, [a for a in self.agents if a.active])
            for k in range(substeps):
                self.t = tf + k * dt
                self.decide()
                self.advance(dt)
            self.despawn()


def _contact_point(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """The vertex of either quadrangle nearest to the other one (world X, Y)."""
    dp = quad_distance(np.repeat(q[None], 4, 0), _degenerate(p))
    dq = quad_distance(np.repeat(p[None], 4, 0), _degenerate(q))
    v = p[int(np.argmin(dp))] if dp.min() <= dq.min() else q[int(np.argmin(dq))]
    return float(v[0]), float(v[1])


def _degenerate(poly: np.ndarray) -> np.ndarray:
    """Each vertex as a zero-size quadrangle (4,4,2), so quad_distance measures it."""
    return np.repeat(poly[:, None, :], 4, axis=1)
