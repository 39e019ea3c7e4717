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


def test_a_blob_the_frame_cuts_is_left_whole() -> None:
    # The queue of the first test at the frame's left edge: the blob's left side is the frame's, and how
    # far the cut car goes on beyond it is unknown.  It is known to hold both, and told apart by neither.
    a = np.array([-20.0, 200.0, 60.0, 260.0])
    b = np.array([50.0, 205.0, 140.0, 262.0])
    blob = np.array([[0.0, 199.0, 142.0, 263.0]])
    open_sides = np.array([[True, False, False, False]])
    (s,) = split_merged(blob, np.stack([a + [3, 2, 3, 2], b - [2, 1, 2, 1]]), open_sides=open_sides)
    assert s.members.tolist() == [0, 1] and not s.owned.any()
    assert split_merged(blob, np.stack([a, b]))[0].owned.any()  # uncut, it is told apart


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
    inner = np.array([[0.0, 0.0, 45.0, 16.0], [50.0, 4.0, 95.0, 20.0]])
    owner = side_owners(outer, inner, side_tolerance(inner, 0.35, 3.0))
    assert owner.tolist() == [0, 0, -1, 1]


def test_a_side_two_members_reach_alike_is_nobodys() -> None:
    # A car passing a stopped one: both reach the blob's right side about as far.  Giving it to
    # the stopped car would drag that car along with the passing one.
    outer = np.array([0.0, 0.0, 200.0, 100.0])
    inner = np.array([[0.0, 0.0, 196.0, 60.0], [60.0, 40.0, 198.0, 100.0]])
    tol = side_tolerance(inner, 0.35, 3.0)
    assert side_owners(outer, inner, tol, std=1.0)[2] == 1
    assert side_owners(outer, inner, tol, std=4.0)[2] == -1


def test_a_vague_prediction_yields_the_side_to_a_sure_one() -> None:
    # The stopped car (sure, 1 px) is predicted 2 px inside the blob's right side; the passing car
    # (vague, 8 px, as a car whose speed is uncertain) 5 px inside.  Either could make the side as
    # likely as the other, so it is nobody's; were the passing car's prediction as sure, its 5 px
    # miss would rule it out and the side would be the stopped car's.
    outer = np.array([0.0, 0.0, 200.0, 100.0])
    inner = np.array([[0.0, 0.0, 198.0, 60.0], [60.0, 40.0, 195.0, 100.0]])
    tol = side_tolerance(inner, 0.35, 3.0)
    std = np.array([[1.0] * 4, [8.0] * 4])
    assert side_owners(outer, inner, tol, std)[2] == -1
    std_sure = np.array([[1.0] * 4, [1.0] * 4])
    assert side_owners(outer, inner, tol, std_sure)[2] == 0


def test_the_owner_of_a_contested_side_is_the_likeliest() -> None:
    # Two wrecks in one blob, the far one's track predicted too low: its top is 14 px inside the blob's,
    # the near one's 23 px.  A fixed margin in pixels refused the side; the near wreck's prediction is
    # sure (its own bottom makes the blob's), so the far one's 14 px miss is far likelier than the near
    # one's 23 px, and the far wreck owns the top.
    outer = np.array([889.0, 242.0, 1103.0, 387.0])
    inner = np.array([[888.0, 256.0, 1022.0, 360.0], [948.0, 265.0, 1105.0, 387.0]])
    tol = side_tolerance(inner, 0.35, 3.0)
    std = np.array([[3.0, 8.0, 3.0, 8.0], [2.5, 2.5, 2.5, 2.5]])
    assert side_owners(outer, inner, tol, std).tolist() == [0, 0, 1, 1]


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="min_cover"):
        MergeConfig(min_cover=0.0)
    with pytest.raises(ValueError, match="owner_share"):
        MergeConfig(owner_share=0.4)
    with pytest.raises(ValueError, match="side_size_std"):
        MergeConfig(side_size_std=-0.1)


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


def _braking(t: np.ndarray | float, x0: float, v0: float, t_brake: float, decel: float) -> np.ndarray:
    """Position at ``t`` of a car from ``x0`` at ``v0`` m/s that brakes at ``decel`` m/s² from ``t_brake`` to a stop."""
    dt = np.clip(np.asarray(t, dtype=float) - t_brake, 0.0, v0 / decel)
    return x0 + v0 * np.minimum(t, t_brake) + v0 * dt - 0.5 * decel * dt**2


class _WreckCamera(_QueueCamera):
    """A leader brakes hard in its lane; the follower, faster and braking later, runs into it, and
    both stand there touching: two wrecks of one lane in one blob for the last 5 s, each reaching
    the blob's left and right sides alike (the same width, straight ahead)."""

    @staticmethod
    def positions(t: float) -> np.ndarray:
        lead = _braking(t, 20.0, 12.0, 2.5, 5.0)
        follower = np.minimum(_braking(t, 0.0, 16.0, 3.0, 6.0), lead - 4.7)
        return np.array([[lead, 0.0], [follower, 0.0]])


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


def test_two_wrecks_of_one_lane_keep_their_tracks_standing_where_they_stopped() -> None:
    from service.pipeline import CameraPipeline
    from service.synth.camera import SynthCamera

    cal = SynthCamera(width=1280, height=720, height_m=12.0, pitch_deg=16.0, yaw_deg=-6.0, fov_deg=45.0).calibration()
    cam = _WreckCamera(cal)
    pipe = CameraPipeline(cal, cam)
    frame = np.zeros((720, 1280, 3), np.uint8)
    states, alerts = [], []
    for k in range(10 * 25):
        res = pipe.process(frame, k / 25, k)
        states.append({v.id: (v.x_m, v.y_m, v.speed_kmh) for v in res.state.vehicles})
        alerts += [(a.type, k) for a in res.alerts]
    assert len(cam.detect(frame, 4.0)) == 1 and len(cam.detect(frame, 1.0)) == 2
    assert any(a == "crash_detected" for a, _ in alerts)
    lead, follower = sorted(states[50], key=lambda i: -states[50][i][0])
    # Standing for the last 5 s (from 4.9 s on), both are reported every frame under their ids ...
    last = states[5 * 25 :]
    assert all(set(s) == {lead, follower} for s in last)
    # ... at rest where they stand: neither drifts across the road with the other (no side of
    # the blob is either's alone, but neither box may leave it).
    true = _WreckCamera.positions(9.96)
    for s in last:
        assert np.hypot(s[lead][0] - true[0, 0], s[lead][1]) < 0.4
        assert np.hypot(s[follower][0] - true[1, 0], s[follower][1]) < 0.4
    # Still, once the filter has settled from the stop (a second).
    assert all(s[lead][2] < 2.0 and s[follower][2] < 2.0 for s in states[6 * 25 :])


def test_shift_fit_holds_a_bounded_side_inside_the_blob() -> None:
    from service.merge_split import box_extents, shift_fit
    from service.synth.camera import SynthCamera

    cal = SynthCamera(width=1280, height=720, height_m=8.0, pitch_deg=20.0, yaw_deg=-8.0, fov_deg=60.0).calibration()
    rel = np.array(np.meshgrid([-2.25, 2.25], [-0.9, 0.9], [0.0, 1.5], indexing="ij")).reshape(3, -1).T[None]
    true = np.array([[30.0, 1.0]])
    seen = box_extents(cal, rel, true)
    owned = np.array([[False, False, False, True]])  # the bottom only: the across-road position is free
    for off in (-0.6, 0.6):  # predicted beyond the blob's left side, then beyond its right
        guess = true + [[0.0, off]]
        free, _ = shift_fit(cal, rel, guess, seen, owned, side_std_px=2.0)
        held, _ = shift_fit(cal, rel, guess, seen, owned, side_std_px=2.0, bounded=~owned)
        assert abs(free[0, 1] - guess[0, 1]) < 0.05  # unbounded, nothing moves it across
        assert abs(held[0, 1] - true[0, 1]) < 0.1  # bounded, it is held at the blob's side
    # A box inside the blob on its unowned sides is left where it is.
    inside = shift_fit(cal, rel, true, seen + [[-20.0, -20.0, 20.0, 0.0]], owned, 2.0, bounded=~owned)[0]
    np.testing.assert_allclose(inside, true, atol=0.02)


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
