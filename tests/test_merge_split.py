"""Telling touching vehicles apart in one blob (service/merge_split.py)."""

from __future__ import annotations

import numpy as np
import pytest

from service.merge_split import MergeConfig, side_owners, side_tolerance, split_merged


def test_queue_blob_is_split_at_the_members_own_sides() -> None:
    # Two cars one behind the other in the image: the blob is their union.
    a = np.array([100.0, 200.0, 180.0, 260.0])
    b = np.array([170.0, 205.0, 260.0, 262.0])
    blob = np.array([98.0, 199.0, 262.0, 263.0])
    # Predictions a few pixels off, as a tracker's are.
    pred = np.stack([a + [3, 2, 3, 2], b - [2, 1, 2, 1]])
    (s,) = split_merged(blob[None], pred)
    assert s.det == 0 and s.members.tolist() == [0, 1]
    # a owns the blob's left side, b its right; both reach the top and bottom within tolerance.
    assert s.owned[0, 0] and not s.owned[0, 2] and s.owned[1, 2] and not s.owned[1, 0]


def test_a_single_vehicle_is_not_split() -> None:
    blob = np.array([[100.0, 100.0, 200.0, 160.0]])
    pred = np.array([[101.0, 99.0, 199.0, 161.0], [400.0, 100.0, 480.0, 150.0]])
    assert split_merged(blob, pred) == []


def test_a_hidden_member_gets_no_part() -> None:
    # A car wholly behind a truck: the truck owns every side, the car none; nothing to split.
    truck = np.array([100.0, 100.0, 300.0, 220.0])
    car = np.array([180.0, 150.0, 240.0, 200.0])
    assert split_merged(truck[None], np.stack([truck, car])) == []


def test_duplicate_tracks_on_one_vehicle_are_not_told_apart() -> None:
    blob = np.array([[100.0, 100.0, 200.0, 160.0]])
    pred = np.array([[100.0, 100.0, 190.0, 160.0], [105.0, 100.0, 200.0, 160.0]])
    assert split_merged(blob, pred) == []


def test_tracks_go_to_the_blob_covering_them_most() -> None:
    blobs = np.array([[0.0, 0.0, 100.0, 50.0], [90.0, 0.0, 300.0, 50.0]])
    pred = np.array([[0.0, 0.0, 98.0, 50.0], [100.0, 0.0, 200.0, 50.0], [200.0, 0.0, 300.0, 50.0]])
    (s,) = split_merged(blobs, pred)
    assert s.det == 1 and s.members.tolist() == [1, 2]


def test_side_owners_refuse_a_side_nobody_reaches() -> None:
    # Something unknown (a third vehicle, a shadow) makes the blob's right side.
    outer = np.array([0.0, 0.0, 200.0, 20.0])
    inner = np.array([[0.0, 0.0, 45.0, 18.0], [50.0, 1.0, 95.0, 20.0]])
    owner = side_owners(outer, inner, side_tolerance(inner, 0.35, 3.0))
    assert owner.tolist() == [0, 0, -1, 1]


def test_a_side_two_members_reach_alike_is_nobodys() -> None:
    # A car passing a stopped one: both reach the blob's right side about as far.  Giving it to
    # the stopped car would drag that car along with the passing one.
    outer = np.array([0.0, 0.0, 200.0, 100.0])
    inner = np.array([[0.0, 0.0, 190.0, 60.0], [60.0, 40.0, 198.0, 100.0]])
    tol = side_tolerance(inner, 0.35, 3.0)
    assert side_owners(outer, inner, tol)[2] == 1
    assert side_owners(outer, inner, tol, side_tolerance(inner, 0.2, 4.0))[2] == -1


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="min_cover"):
        MergeConfig(min_cover=0.0)
    with pytest.raises(ValueError, match="side_margin"):
        MergeConfig(side_margin=1.5)


# --- in the pipeline -------------------------------------------------------------------------


def _outline(cal, centre: np.ndarray) -> np.ndarray:
    """Image corners (8,2) of a 4.5 x 1.8 x 1.5 m box standing at road position ``centre``."""
    from service.geometry import road_to_image

    off = np.array(np.meshgrid([-2.25, 2.25], [-0.9, 0.9], [0.0, 1.5], indexing="ij")).reshape(3, -1).T
    pts = np.concatenate([centre, [0.0]])[None, :] + off
    return road_to_image(cal, pts)


class _QueueCamera:
    """Two cars in one lane, going away; the follower closes up to 0.2 m and stays there.  While
    their outlines overlap in the image, a motion detector sees one blob: their union."""

    def __init__(self, cal) -> None:
        self.cal = cal

    @staticmethod
    def positions(t: float) -> np.ndarray:
        lead = 30.0 + 6.0 * t
        gap = np.interp(t, [0.0, 2.0], [14.0, 4.7])  # centre distance; 4.5 m long cars
        return np.array([[lead, 0.0], [lead - gap, 0.0]])

    def detect(self, frame: np.ndarray, t: float):
        import cv2

        from service.types import Detection

        outlines = [_outline(self.cal, p) for p in self.positions(t)]
        boxes = [np.concatenate([o.min(axis=0), o.max(axis=0)]) for o in outlines]
        a, b = boxes
        touching = min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])
        groups = [np.concatenate(outlines)] if touching else outlines
        out = []
        for pts in groups:
            hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
            out.append(
                Detection(box=np.concatenate([pts.min(axis=0), pts.max(axis=0)]), score=0.9, cls="car", contour=hull)
            )
        return out


def _run_queue(enabled: bool) -> tuple[list[dict[int, tuple[float, float, float]]], list[np.ndarray], list[bool]]:
    """Per frame: the reported vehicles (id -> x, y, km/h), the true positions, whether merged."""
    from service.pipeline import CameraPipeline, PipelineConfig
    from service.synth.camera import SynthCamera

    cal = SynthCamera(width=1280, height=720, height_m=8.0, pitch_deg=20.0, yaw_deg=-8.0, fov_deg=60.0).calibration()
    cam = _QueueCamera(cal)
    pipe = CameraPipeline(cal, cam, PipelineConfig(merge=MergeConfig(enabled=enabled)))
    frame = np.zeros((720, 1280, 3), np.uint8)
    states, truth, merged = [], [], []
    for k in range(int(6.0 * 25)):
        t = k / 25
        res = pipe.process(frame, t, k)
        states.append({v.id: (v.x_m, v.y_m, v.speed_kmh) for v in res.state.vehicles})
        truth.append(cam.positions(t))
        merged.append(len(cam.detect(frame, t)) == 1)
    return states, truth, merged


def test_both_cars_keep_their_tracks_and_positions_through_a_merge() -> None:
    states, truth, merged = _run_queue(enabled=True)
    assert not merged[0] and any(merged), "the scripted cars must start apart and merge in the image"
    first = merged.index(True)
    before = states[first - 1]
    assert len(before) == 2
    lead, follower = sorted(before, key=lambda i: -before[i][0])
    # Every frame of the merge still reports both vehicles, under their old ids ...
    assert all(set(s) == {lead, follower} for s in states[first:])
    # ... where they are: each measured from the blob side it owns and its own 3D box.
    err = np.array(
        [
            [np.hypot(s[i][0] - tr[n, 0], s[i][1] - tr[n, 1]) for n, i in enumerate((lead, follower))]
            for s, tr in zip(states[first:], truth[first:], strict=True)
        ]
    )
    assert np.median(err, axis=0).max() < 0.3 and err.max() < 1.0
    # Travelling together at the end: both at the leader's 21.6 km/h.
    assert abs(states[-1][lead][2] - 21.6) < 1.0 and abs(states[-1][follower][2] - 21.6) < 1.0


def test_without_splitting_the_merge_loses_a_track() -> None:
    states, _, merged = _run_queue(enabled=False)
    first = merged.index(True)
    before = set(states[first - 1])
    assert len(before) == 2
    assert not all(set(s) == before for s in states[first:])


def test_shift_fit_puts_the_box_where_its_owned_sides_are_seen() -> None:
    from service.merge_split import box_extents, shift_fit
    from service.synth.camera import SynthCamera

    cal = SynthCamera(width=1280, height=720, height_m=8.0, pitch_deg=20.0, yaw_deg=-8.0, fov_deg=60.0).calibration()
    rel = np.array(np.meshgrid([-2.25, 2.25], [-0.9, 0.9], [0.0, 1.5], indexing="ij")).reshape(3, -1).T[None]
    true = np.array([[30.0, 1.0]])
    seen = box_extents(cal, rel, true)
    guess = true + [[1.2, -0.4]]
    # All four sides: the centre comes back, and the covariance is small both ways.
    xy, cov = shift_fit(cal, rel, guess, seen, np.ones((1, 4), bool), side_std_px=2.0)
    np.testing.assert_allclose(xy, true, atol=0.02)
    assert np.sqrt(np.linalg.eigvalsh(cov[0])).max() < 0.5
    # Only the bottom side (the near end, going away): one direction is measured, the covariance
    # is long across it, and the fix moves the guess towards the truth along the road.
    xy, cov = shift_fit(cal, rel, guess, seen, np.array([[False, False, False, True]]), side_std_px=2.0)
    ev = np.sqrt(np.linalg.eigvalsh(cov[0]))
    assert ev[0] < 0.5 and ev[1] > 20.0
    assert abs(xy[0, 0] - true[0, 0]) < 0.3 * abs(guess[0, 0] - true[0, 0])
    np.testing.assert_allclose(box_extents(cal, rel, xy)[0, 3], seen[0, 3], atol=0.05)


def test_clipped_extents_are_the_extents_of_the_box_hull_cut_by_the_frame() -> None:
    import cv2

    from service.geometry import road_to_image
    from service.merge_split import box_extents, clipped_extents
    from service.synth.camera import SynthCamera

    cal = SynthCamera(width=1280, height=720, height_m=8.0, pitch_deg=20.0, yaw_deg=-8.0, fov_deg=60.0).calibration()
    rel = np.array(np.meshgrid([-2.25, 2.25], [-0.9, 0.9], [0.0, 1.5], indexing="ij")).reshape(3, -1).T[None]
    frame = np.array([[0, 0], [1279, 0], [1279, 719], [0, 719]], np.float32)
    # In view; cut by the bottom (by a third, and more); by the left edge; by the bottom-left corner.
    for x, y in [(20.0, 0.0), (10.5, 0.0), (8.0, 2.0), (20.0, -7.0), (9.0, -6.0)]:
        got = clipped_extents(cal, rel, np.array([[x, y]]), (1280, 720))[0]
        # The reference: OpenCV's clipping of the projected hull to the frame.
        hull = cv2.convexHull(road_to_image(cal, rel[0] + [x, y, 0.0]).astype(np.float32)).reshape(-1, 2)
        _, inside = cv2.intersectConvexConvex(hull, frame)
        seen = inside.reshape(-1, 2)
        assert np.allclose(got, np.concatenate([seen.min(axis=0), seen.max(axis=0)]), atol=0.05), (x, y)
    in_view = np.array([[20.0, 0.0]])
    assert np.array_equal(clipped_extents(cal, rel, in_view, (1280, 720)), box_extents(cal, rel, in_view))
    # A box wholly outside the frame has no extents.
    assert np.isnan(clipped_extents(cal, rel, np.array([[20.0, 60.0]]), (1280, 720))).all()
