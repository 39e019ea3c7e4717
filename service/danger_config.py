"""Danger and event thresholds (DESIGN.md steps 6 and 7), part of a camera's config (``thresholds``).

Defaults follow the surrogate-safety literature (FHWA SSAM: TTC 1.5 s, PET 1.5 s, DRAC 3.4 m/s²)
and work on the synthetic world.  Every knob is here so that a camera can be tuned without code;
unknown names are refused so that a typo does not silently leave a default in force.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Prob = Annotated[float, Field(gt=0, le=1)]


class DangerConfig(BaseModel):
    """All thresholds of the danger measures, the danger map and the alert logic (SI units unless named)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- surrogate safety measures -------------------------------------------------------------
    ttc_s: Pos = Field(1.5, description="conflict when time to collision is at or below this")
    pet_s: Pos = Field(1.5, description="conflict when post-encroachment time is at or below this (angle >= 30 deg)")
    drac_mps2: Pos = Field(3.4, description="conflict when the deceleration rate to avoid the crash reaches this")
    ttc_horizon_s: Pos = Field(10.0, description="TTC is computed exactly up to this; longer counts as undefined")
    min_closing_mps: NonNeg = Field(0.05, description="relative speed below which two vehicles are not closing")
    headway_s: Pos = Field(1.0, description="close following when the time gap to the leader is below this")
    headway_min_speed_kmh: NonNeg = Field(30.0, description="close following only counts above this speed")
    follow_lateral_overlap_m: NonNeg = Field(0.5, description="leader/follower need this much lateral overlap")
    close_following_sustain_s: NonNeg = Field(2.0, description="headway must stay low this long")
    min_conflict_speed_kmh: NonNeg = Field(10.0, description="pairs whose faster vehicle is slower raise nothing")
    conflict_sustain_s: NonNeg = Field(0.2, description="TTC/DRAC must stay beyond threshold this long")
    min_obs: Annotated[int, Field(ge=1)] = Field(
        6,
        description="tracks with fewer observations raise nothing: a young track's velocity is mostly its prior"
        " (as for predict_min_obs), and TTC, PET, DRAC, headway and speed all rest on it",
    )
    grace_s: NonNeg = Field(0.3, description="a condition may lapse this long without resetting its timer")
    # conflict type by angle between headings (SSAM): rear-end below the first, crossing above the second
    rear_end_max_deg: Annotated[float, Field(gt=0, lt=180)] = 30.0
    crossing_min_deg: Annotated[float, Field(gt=0, lt=180)] = 85.0
    max_decel_mps2: Pos = Field(8.0, description="hardest braking; DRAC at this is severity 1")

    # --- post-encroachment time grid ------------------------------------------------------------
    pet_cell_m: Pos = Field(0.5, description="cell size of the encroachment grid")
    pet_window_s: Pos = Field(5.0, description="encroachments older than this are forgotten")

    # --- danger map -----------------------------------------------------------------------------
    cell_m: Pos = Field(0.25, description="danger-map cell size")
    extent_m: tuple[float, float, float, float] | None = Field(
        None, description="(x_min, x_max, y_min, y_max) of the road grid; None follows the vehicles"
    )
    map_max_horizon_s: Pos = Field(
        1.5,
        description="danger map at every prediction horizon up to this (the kinematics should predict at "
        "1.5 s or so); on the synthetic world 1.5 s gives crash warnings 0.6-1.4 s ahead and no false ones, "
        "while longer horizons mostly predict ordinary approaches that end in braking",
    )
    crash_measure: Literal["cell", "collision"] = Field(
        "cell",
        description="what crash_danger is compared with: 'cell', the danger map's highest cell between the pair"
        " (DESIGN.md step 6); 'collision', the probability that their predicted footprints overlap"
        " (service.collision), which a sliver of overlap (a sideswipe, a glancing rear-end) reaches while no"
        " cell does. 'collision' warns sooner but also of approaches that end in braking: on the synthetic"
        " suites, at crash_danger 0.7, one crash more warned of (late) on three suites of four, and one false"
        " warning more on three (README, danger section)",
    )
    crash_danger: Prob = Field(0.5, description="crash_predicted when the danger (crash_measure) reaches this")
    crash_predicted_sustain_s: NonNeg = Field(0.16, description="danger must stay high this long")
    predict_min_obs: Annotated[int, Field(ge=1)] = Field(
        6, description="crash_predicted only for tracks with this many fixes (a young track's velocity is a guess)"
    )
    predict_min_lead_s: NonNeg = Field(
        0.25,
        description="a crash is predicted only this far ahead or more: nearer, box noise decides and a warning"
        " is too late to act on (crash_detected takes over)",
    )
    predict_max_coast_s: NonNeg = Field(
        0.1, description="crash_predicted only between vehicles both measured within this (not coasting)"
    )
    predict_min_closing_mps: NonNeg = Field(0.3, description="crash_predicted only between vehicles closing this fast")
    predict_max_width_m: Pos = Field(
        3.0,
        description="crash_predicted only between vehicles whose footprints are at most this wide across their"
        " heading: no road vehicle is wider than 2.6 m, so a wider footprint is a blob of several or a box fitted"
        " to part of a vehicle (a body missing its lower half puts the box metres across the road), and a crash"
        " predicted from it is a phantom's",
    )
    conflict_max_width_m: Pos = Field(
        3.0,
        description="conflicts only between vehicles whose footprints are at most this wide across their heading"
        " (as for predict_max_width_m): far away, a box fitted to a merged blob or to part of a vehicle stands"
        " across two lanes, and the TTC and DRAC of the cars passing it in the next lane are a phantom's",
    )
    opposite_min_deg: Annotated[float, Field(gt=90, le=180)] = Field(
        150.0, description="vehicles heading apart by more than this pass in opposite lanes ..."
    )
    opposite_lateral_margin_m: NonNeg = Field(
        0.5, description="... and only count once their paths are laterally closer than half their widths plus this"
    )
    blur_sigmas: Pos = Field(3.5, description="occupancy window reaches this many sigmas beyond the footprint")
    candidate_sigmas: Pos = Field(
        2.0,
        description="two vehicles are mapped only while their footprints are nearer than this many sigmas of"
        " their relative position (per axis): farther apart they overlap with under 2.3 % probability (at 2)",
    )
    max_window_m: Pos = Field(40.0, description="largest occupancy window side (bounds the cost)")

    # --- crash detected -------------------------------------------------------------------------
    contact_gap_m: NonNeg = Field(0.05, description="footprints closer than this touch")
    contact_min_s: NonNeg = Field(0.04, description="contact must last this long (one frame at 25 fps)")
    impact_decel_mps2: Pos = Field(4.5, description="reported: the steepest speed drop after the contact")
    decel_window_s: Pos = Field(0.3, description="speed drop measured over this window")
    impact_window_s: Pos = Field(5.0, description="the impact signature must come within this of the first contact")
    impact_onset_s: Pos = Field(
        1.5,
        description="... and begin within this of the pair's last touch: an impact slows a vehicle at once, a"
        " vehicle braking for a queue seconds after brushing past another's outline is no impact",
    )
    impact_drop_frac: Annotated[float, Field(gt=0, le=1)] = Field(
        0.5, description="impact signature: a vehicle of the pair loses this fraction of its speed at contact ..."
    )
    impact_min_drop_kmh: NonNeg = Field(20.0, description="... and at least this much ...")
    impact_sustain_s: NonNeg = Field(0.8, description="... and stays that slow this long (box noise does not)")
    impact_rest_kmh: NonNeg = Field(
        5.0,
        description="or, after a contact at least impact_min_drop_kmh hard whose other vehicle is gone from view"
        " (merged into the wreck's blob), the one left comes to rest, under this, within impact_window_s and"
        " stays there impact_sustain_s, not queued behind another slow vehicle",
    )
    impact_mean_decel_mps2: Pos = Field(
        3.5, description="... having lost it at this mean rate since the contact (not gently, as into a queue)"
    )
    contact_min_obs: Annotated[int, Field(ge=1)] = Field(
        5,
        description="a contact counts between tracks with at least this many fixes each (a new track's velocity"
        " is still its prior, and a blob splitting in two makes a 'contact' at once)",
    )
    impact_rel_speed_frac: Annotated[float, Field(gt=0, le=1)] = Field(
        0.35,
        description="a pair whose relative speed after contact stays above this fraction of the one at contact"
        " (and, unless head-on, above the speed either lost) went past each other (an image overlap): no crash",
    )
    crash_site_m: NonNeg = Field(20.0, description="crashes this close to an open crash incident update it")
    min_impact_dv_kmh: NonNeg = Field(3.0, description="relative speed at contact below this is no impact")
    contact_max_pos_std_m: Pos = Field(
        1.0,
        description="a contact or a conflict counts between vehicles whose positions are known to this (std, at"
        " the first prediction horizon) or better: a fifth of a car; far away or coasting, footprints touch by"
        " chance, and a PET over 0.5 m cells or a TTC is the noise's",
    )
    max_contact_overlap: Annotated[float, Field(gt=0, le=1)] = Field(
        0.6,
        description="footprints that came to overlap by more than this fraction of the smaller one were one"
        " outline inside another (a blob of a bus, an occluded car): colliding bodies do not interpenetrate",
    )

    # --- stopped vehicle ------------------------------------------------------------------------
    stopped_speed_kmh: NonNeg = Field(2.0, description="a vehicle this slow is stopped")
    stopped_min_s: NonNeg = Field(2.0, description="stopped this long (reported within 5 s)")
    live_speed_kmh: NonNeg = Field(20.0, description="a lane is live when vehicles pass at least this fast")
    live_radius_m: Pos = Field(60.0, description="... within this distance of the stopped vehicle")
    live_window_s: Pos = Field(5.0, description="... within this time")
    queue_gap_m: NonNeg = Field(12.0, description="a stopped vehicle this close behind another is queued, not broken")

    # --- speeding -------------------------------------------------------------------------------
    speed_limit_kmh: Pos | None = Field(None, description="per-camera limit; None disables speeding alerts")
    speeding_tolerance_kmh: NonNeg = Field(5.0)
    speeding_sustain_s: NonNeg = Field(1.0)

    # --- incidents ------------------------------------------------------------------------------
    incident_close_s: Pos = Field(5.0, description="an incident not seen for this long is closed")
    severity_step: Annotated[float, Field(gt=0, le=1)] = Field(0.1, description="re-alert when severity rises this")
    update_period_s: Pos | None = Field(5.0, description="re-alert an open incident at least this often")
    hotspot_cell_m: Pos = Field(2.0, description="hot-spot grid cell size")

    @classmethod
    def for_camera(cls, thresholds: dict | None = None, speed_limit_kmh: float | None = None) -> DangerConfig:
        """The config of a camera: its ``thresholds`` (CameraConfig.thresholds) over the defaults, and its limit.

        A limit given in ``thresholds`` wins over the camera's ``speed_limit_kmh`` field.
        """
        data = dict(thresholds or {})
        if speed_limit_kmh is not None:
            data.setdefault("speed_limit_kmh", speed_limit_kmh)
        return cls.model_validate(data)

    @model_validator(mode="after")
    def _consistent(self) -> DangerConfig:
        if self.crossing_min_deg <= self.rear_end_max_deg:
            raise ValueError(
                f"crossing_min_deg ({self.crossing_min_deg}) must exceed rear_end_max_deg ({self.rear_end_max_deg})"
            )
        if self.extent_m is not None:
            x0, x1, y0, y1 = self.extent_m
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"extent_m must be (x_min, x_max, y_min, y_max) with max > min, got {self.extent_m}")
        if self.max_window_m < 4 * self.cell_m:
            raise ValueError(f"max_window_m ({self.max_window_m}) must be at least 4 cells of cell_m ({self.cell_m})")
        return self
