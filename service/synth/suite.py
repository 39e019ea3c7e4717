"""The evaluation suite: named scenes over several cameras, all six scene types, 1080p 25 fps.

Cameras span heights 6-15 m, pitches 8-24 degrees, yaws to the left and to the right,
some roll and fields of view from 45 to 80 degrees; the scripted events happen in traffic
that is coming towards the camera and going away from it.  Durations are sized so that
the whole suite renders in a few minutes.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from service.output_folder import output_folder
from service.synth.render import render_scene
from service.synth.scenes import SceneSpec, make_scene

CAMERAS: dict[str, dict] = {
    "gantry_left": {"height_m": 10.0, "pitch_deg": 14.0, "yaw_deg": 22.0, "roll_deg": 0.0, "fov_deg": 60.0},
    "pole_right": {"height_m": 7.0, "pitch_deg": 10.0, "yaw_deg": -30.0, "roll_deg": 2.0, "fov_deg": 70.0},
    "mast_high": {"height_m": 15.0, "pitch_deg": 24.0, "yaw_deg": 12.0, "roll_deg": -1.5, "fov_deg": 50.0},
    "low_wide": {"height_m": 6.0, "pitch_deg": 8.0, "yaw_deg": -15.0, "roll_deg": -3.0, "fov_deg": 80.0},
    "bridge_tele": {"height_m": 12.0, "pitch_deg": 18.0, "yaw_deg": 160.0, "roll_deg": 1.0, "fov_deg": 45.0},
}


@dataclass(frozen=True)
class SuiteEntry:
    name: str
    scene: str
    camera: str
    seed: int
    duration: float
    overrides: tuple[tuple[str, object], ...] = ()

    @property
    def camera_params(self) -> dict:
        return _ALL_CAMERAS[self.camera]

    def spec(self, width: int = 1920, height: int = 1080, fps: float = 25.0) -> SceneSpec:
        return make_scene(
            self.scene,
            seed=self.seed,
            duration=self.duration,
            fps=fps,
            width=width,
            height=height,
            camera=self.camera_params,
            **dict(self.overrides),
        )


SUITE: tuple[SuiteEntry, ...] = (
    SuiteEntry("steady_gantry", "steady", "gantry_left", 11, 20.0),
    SuiteEntry("steady_pole", "steady", "pole_right", 12, 20.0),
    SuiteEntry("following_mast", "following", "mast_high", 13, 20.0),
    SuiteEntry("rear_end_gantry_going", "rear_end", "gantry_left", 14, 20.0),
    SuiteEntry("rear_end_pole_coming", "rear_end", "pole_right", 15, 20.0, (("event_heading", "coming"),)),
    SuiteEntry("rear_end_bridge_going", "rear_end", "bridge_tele", 16, 20.0),
    SuiteEntry("sideswipe_mast_coming", "sideswipe", "mast_high", 17, 20.0),
    SuiteEntry("sideswipe_lowwide_going", "sideswipe", "low_wide", 18, 20.0, (("event_heading", "going"),)),
    SuiteEntry("stopped_pole_going", "stopped", "pole_right", 19, 25.0),
    SuiteEntry("stopped_bridge_coming", "stopped", "bridge_tele", 20, 25.0, (("event_heading", "coming"),)),
    SuiteEntry("lowlight_gantry", "lowlight", "gantry_left", 21, 20.0),
    SuiteEntry("lowlight_lowwide", "lowlight", "low_wide", 22, 15.0),
)


# The held-out suite: the same six scene types on cameras and seeds that no development decision has
# seen (crashcast's defaults were chosen on SUITE).  Its figures say how the method carries over to
# cameras it was not tuned on; run it rarely and never tune against it, or it stops saying that.
# This is the ninth one (2026-12-18).  The first (seeds 101-112, on an overpass 6 degrees off the road's
# axis, a 5.5 m pole, an 18 m tower with a 38 degree lens and an oblique 11 m mast) was used to choose the
# motion detector's `inset_px`; the second (seeds 201-212, on a 12.5 m gantry at -20 degrees, an 8 m pole at
# 28 degrees with a 76 degree lens, a 10.5 m bridge looking back and a 16.5 m mast at -38 degrees) showed
# faults that were mended and was used to bound the turned 3D boxes' lateral speed; the third (seeds
# 301-312, on a 14 m overpass 8 degrees off the road, a 6.5 m pole at -24 degrees with a 72 degree lens, a
# 9 m bridge looking back with a 64 degree lens and a 13.5 m mast at 33 degrees) was looked at for the
# conflicts against boxes wider than any vehicle and for the tracks that turned round; the fourth (seeds
# 401-412, on an 11.5 m gantry at 27 degrees, an 8.5 m pole at -19 degrees, a 10.5 m bridge looking back
# with a 48 degree lens and a 7.5 m mast at -36 degrees) was looked at for a crash warning lost to a
# side-by-side merge (README); the fifth (seeds 501-512, on a 13 m overpass at -11 degrees with a 52 degree
# lens, a 5.8 m pole at 24 degrees with a 72 degree lens, a 9.5 m bridge looking back with a 56 degree lens
# and a 17 m tower at 8 degrees with a 44 degree lens) was looked at for its false crash warning behind a
# breakdown and for a rear-end crash warned of but not detected; the sixth (seeds 601-612, on an 11 m
# gantry at -26 degrees with a 58 degree lens, a 7.8 m pole at 32 degrees with a 66 degree lens, an 11.5 m
# bridge looking back with a 42 degree lens and a 14.5 m mast at -18 degrees with a 54 degree lens) was
# looked at for what the merged-blob side owners changed on it; the seventh (seeds 701-712, on a 9.5 m
# overpass at 17 degrees with a 62 degree lens, a 10 m pole at -35 degrees, a 10.8 m bridge looking back with
# a 50 degree lens and a 16 m tower at 6 degrees with a 46 degree lens) measured the side owners and was then
# looked at for the id switches they added; the eighth (seeds 801-812, on a 13.5 m gantry at 21 degrees with a
# 56 degree lens, a 6.2 m pole at -28 degrees with a 74 degree lens, a 9.8 m bridge looking back with a 60
# degree lens and a 12.8 m mast at 28 degrees with a 50 degree lens) measured the per-car settled speeds and
# then the appearance shift, whose aggregate figures (two stopped vehicles fewer) decided a gate for it.
# None of them holds anything out any more; their seeds are retired.
HOLDOUT_CAMERAS: dict[str, dict] = {
    "gantry_mid_right": {"height_m": 12.0, "pitch_deg": 17.0, "yaw_deg": -23.0, "roll_deg": 0.8, "fov_deg": 54.0},
    "pole_left": {"height_m": 6.8, "pitch_deg": 10.5, "yaw_deg": 30.0, "roll_deg": -1.4, "fov_deg": 70.0},
    "bridge_back_tele": {"height_m": 10.2, "pitch_deg": 14.0, "yaw_deg": -161.0, "roll_deg": -0.7, "fov_deg": 46.0},
    "mast_tall_right": {"height_m": 15.5, "pitch_deg": 24.0, "yaw_deg": -20.0, "roll_deg": 1.2, "fov_deg": 52.0},
}
RETIRED_HOLDOUT_SEEDS: tuple[int, ...] = (
    *range(101, 113),
    *range(201, 213),
    *range(301, 313),
    *range(401, 413),
    *range(501, 513),
    *range(601, 613),
    *range(701, 713),
    *range(801, 813),
)

_ALL_CAMERAS = {**CAMERAS, **HOLDOUT_CAMERAS}

HOLDOUT: tuple[SuiteEntry, ...] = (
    SuiteEntry("steady_gantrymid", "steady", "gantry_mid_right", 901, 20.0),
    SuiteEntry("steady_poleleft", "steady", "pole_left", 902, 20.0),
    SuiteEntry("following_masttall", "following", "mast_tall_right", 903, 20.0),
    SuiteEntry("rear_end_gantrymid_going", "rear_end", "gantry_mid_right", 904, 20.0),
    SuiteEntry("rear_end_poleleft_coming", "rear_end", "pole_left", 905, 20.0, (("event_heading", "coming"),)),
    SuiteEntry("rear_end_bridgetele_going", "rear_end", "bridge_back_tele", 906, 20.0),
    SuiteEntry("sideswipe_masttall_coming", "sideswipe", "mast_tall_right", 907, 20.0, (("event_heading", "coming"),)),
    SuiteEntry("sideswipe_poleleft_going", "sideswipe", "pole_left", 908, 20.0, (("event_heading", "going"),)),
    SuiteEntry("stopped_bridgetele_coming", "stopped", "bridge_back_tele", 909, 25.0, (("event_heading", "coming"),)),
    SuiteEntry("stopped_gantrymid_going", "stopped", "gantry_mid_right", 910, 25.0),
    SuiteEntry("lowlight_poleleft", "lowlight", "pole_left", 911, 20.0),
    SuiteEntry("lowlight_bridgetele", "lowlight", "bridge_back_tele", 912, 15.0),
)


def render_suite(
    out_dir: str | Path,
    only: list[str] | None = None,
    width: int = 1920,
    height: int = 1080,
    fps: float = 25.0,
    progress: bool = True,
    holdout: bool = False,
) -> list[dict]:
    """Render every suite scene (``holdout``: every held-out scene) into ``out_dir/<name>/``; write
    ``out_dir/suite.json``."""
    out = output_folder(out_dir, "the suite")
    entries = HOLDOUT if holdout else SUITE
    names = {e.name for e in entries}
    if only:
        unknown = sorted(set(only) - names)
        if unknown:
            raise ValueError(f"unknown suite scene(s) {unknown}; expected some of {sorted(names)}")
    rows = []
    t0 = time.perf_counter()
    for e in entries:
        if only and e.name not in only:
            continue
        r = render_scene(e.spec(width, height, fps), out / e.name, progress=progress)
        rows.append(
            {
                "name": e.name,
                "scene": e.scene,
                "camera": e.camera,
                "camera_params": e.camera_params,
                "seed": e.seed,
                "duration_s": e.duration,
                "frames": r.n_frames,
                "vehicles": len(r.truth.vehicles),
                "collisions": len(r.truth.collisions),
                "stopped": len(r.truth.stopped),
                "render_s": round(r.seconds, 2),
            }
        )
    (out / "suite.json").write_text(
        json.dumps({"scenes": rows, "total_s": round(time.perf_counter() - t0, 2)}, indent=1)
    )
    return rows
