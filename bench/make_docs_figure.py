"""Make docs/grid_frame.png: a rendered frame with the metre grid measured from noisy lines.

The scene is rendered with `crashcast synth`'s renderer, calibrated from its `lines.json`
(lane markings and joints with 0.5 px noise, one dash-count reference length), and the
grid of that calibration is drawn back into the frame.  Run:

    python bench/make_docs_figure.py [--out docs/grid_frame.png] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

# Run as a script, bench/ is first on sys.path and a bench/service.py would shadow the
# `service` package: import from the repository root instead.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from service.calibration_file import load_calibration  # noqa: E402
from service.overlay import draw_road_grid  # noqa: E402
from service.synth import load_truth, make_scene, render_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "grid_frame.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frame", type=int, default=60)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec = make_scene("steady", seed=args.seed, duration=max(3.0, (args.frame + 2) / 25.0))
        render_scene(spec, tmp, progress=False)
        cap = cv2.VideoCapture(str(Path(tmp) / "video.mp4"))
        img = None
        for _ in range(args.frame + 1):
            ok, img = cap.read()
            if not ok:
                raise SystemExit(f"could not decode frame {args.frame} of the rendered video")
        cap.release()
        exact = load_calibration(Path(tmp) / "calibration.json")
        cal = load_calibration(Path(tmp) / "lines.json")
        truth = load_truth(tmp)
        n_u = len(json.loads((Path(tmp) / "lines.json").read_text())["lines_u"])
    ys = [ln.centre_y_m - ln.width_m / 2 for ln in truth.lanes] + [ln.centre_y_m + ln.width_m / 2 for ln in truth.lanes]
    (x_lo, _), _ = _extent_x(exact, spec.camera.width, spec.camera.height)
    extent = ((max(0.0, np.floor(x_lo)), 60.0), (float(np.floor(min(ys))), float(np.ceil(max(ys)))))
    out = draw_road_grid(img, cal, step_m=1.0, major_m=5.0, extent=extent)
    label = (
        f"grid from noisy lines ({n_u} along, 0.5 px noise): focal {cal.focal:.0f} px (exact {exact.focal:.0f}), "
        f"camera height {cal.camera_height_m:.2f} m (exact {exact.camera_height_m:.2f})"
    )
    (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.8, 2)
    cv2.rectangle(out, (10, 12), (30 + tw, 28 + th), (30, 30, 30), -1)
    cv2.putText(out, label, (20, 20 + th), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), out)
    print(label)
    print(f"wrote {args.out}")


def _extent_x(cal, w: int, h: int) -> tuple[tuple[float, float], tuple[float, float]]:
    from service.overlay import visible_extent

    return visible_extent(cal, (w, h))


if __name__ == "__main__":
    main()
