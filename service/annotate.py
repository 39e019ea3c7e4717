"""Drawing a processed frame: 3D boxes, ids, speeds, gaps to neighbours and alerts."""

from __future__ import annotations

import cv2
import numpy as np

from service.box3d import EDGES_U, EDGES_V, EDGES_W
from service.calibration import Calibration
from service.geometry import road_to_image
from service.pipeline import SETTLED_FIXES
from service.schemas import Alert

COLOURS = {"u": (255, 160, 0), "v": (0, 200, 0), "w": (0, 0, 255)}  # BGR, as the paper's figure
ALERT_COLOURS = {
    "crash_detected": (0, 0, 255),
    "crash_predicted": (0, 80, 255),
    "conflict": (0, 165, 255),
    "close_following": (0, 220, 255),
    "stopped_vehicle": (255, 0, 255),
    "speeding": (255, 255, 0),
}
GAP_DRAW_M = 15.0  # gaps shorter than this are drawn


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def annotate_frame(frame: np.ndarray, cal: Calibration, result, alerts: list[Alert] | None = None) -> np.ndarray:
    """A copy of `frame` with the pipeline's view of it drawn in (`result` is a FrameResult)."""
    out = frame.copy()
    scale = max(1, int(round(out.shape[0] / 540)))
    batch = result.batch
    for k, vid in enumerate(batch.ids.tolist()):
        rec = result.records.get(vid)
        if rec is not None and rec.box3d is not None and rec.measured:
            c = rec.box3d.corners
            for name, edges in (("u", EDGES_U), ("v", EDGES_V), ("w", EDGES_W)):
                for a, b in edges:
                    if np.all(np.isfinite(c[[a, b]])):
                        cv2.line(out, _pt(c[a]), _pt(c[b]), COLOURS[name], scale, cv2.LINE_AA)
        fp = road_to_image(cal, batch.footprint[k])
        if np.all(np.isfinite(fp)):
            cv2.polylines(out, [np.round(fp).astype(np.int32)], True, (255, 255, 255), scale, cv2.LINE_AA)
        anchor = fp.min(axis=0) if np.all(np.isfinite(fp)) else None
        if anchor is not None:
            # (an unsettled speed is the filter's first guess: not drawn as if measured)
            speed = f"{batch.speed[k] * 3.6:.0f}" if batch.n_obs[k] >= SETTLED_FIXES else "--"
            label = f"#{vid} {speed} km/h"
            cv2.putText(
                out, label, _pt(anchor - [0, 6 * scale]), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0), 3 * scale
            )
            cv2.putText(
                out, label, _pt(anchor - [0, 6 * scale]), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255), scale
            )
    if len(batch) >= 2:
        from service.gaps import pairwise_gaps

        gaps = pairwise_gaps(batch.footprint)
        nearest = np.where(np.eye(len(batch), dtype=bool), np.inf, gaps).argmin(axis=1)
        for i, j in enumerate(nearest.tolist()):
            if i < j or nearest[j] != i:
                g = gaps[i, j]
                if g < GAP_DRAW_M:
                    ends = road_to_image(cal, batch.pos[[i, j]])
                    if np.all(np.isfinite(ends)):
                        cv2.line(out, _pt(ends[0]), _pt(ends[1]), (0, 255, 255), scale, cv2.LINE_AA)
                        mid = ends.mean(axis=0)
                        cv2.putText(
                            out, f"{g:.1f} m", _pt(mid), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale, (0, 255, 255), scale
                        )
    y = 24 * scale
    for a in alerts or []:
        colour = ALERT_COLOURS.get(a.type, (255, 255, 255))
        text = f"{a.type.upper()} vehicles {','.join(map(str, a.vehicles))} sev {a.severity:.2f}"
        cv2.putText(out, text, (10 * scale, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 0, 0), 3 * scale)
        cv2.putText(out, text, (10 * scale, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, colour, scale)
        y += 22 * scale
        loc = road_to_image(cal, np.asarray([a.location_m]))[0]
        if np.all(np.isfinite(loc)):
            cv2.circle(out, _pt(loc), 18 * scale, colour, 2 * scale, cv2.LINE_AA)
    return out
