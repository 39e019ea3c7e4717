"""Surrogate safety measures and the danger map against answers known exactly from the kinematics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import ndtr

from service.danger import DangerAnalyzer
from service.danger_config import DangerConfig
from service.danger_map import combine_danger, danger_map, occupancy_windows
from service.safety import (
    CONFLICT_TYPES,
    PetTracker,
    VehicleBatch,
    box_footprint,
    conflict_type,
    pair_measures,
)

L, W = 4.5, 1.8


def batch(pos, vel, heading=None, length=L, width=W, **kw) -> VehicleBatch:
    pos = np.asarray(pos, dtype=float)
    vel = np.asarray(vel, dtype=float)
    hd = np.zeros(len(pos)) if heading is None else np.asarray(heading, dtype=float)
    fp = np.stack([box_footprint(p, length, width, h) for p, h in zip(pos, hd, strict=True)])
    return VehicleBatch.from_kinematics(np.arange(1, len(pos) + 1), pos, vel, fp, **kw)


def rotate(b: VehicleBatch, angle: float, centre=(7.0, -3.0)) -> VehicleBatch:
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, -s], [s, c]])
    o = np.asarray(centre)
    return VehicleBatch.from_kinematics(
        b.ids, (b.pos - o) @ r.T + o, b.vel @ r.T, (b.footprint - o) @ r.T + o, horizons=b.horizons
    )


# --------------------------------------------------------------------------- TTC / DRAC


def test_rear_end_ttc_and_drac_are_exact():
    # follower at 20 m/s, leader 20 m ahead (centres) at 10 m/s: gap 15.5 m, closing 10 m/s
    b = batch([[0, 0], [20, 0]], [[20, 0], [10, 0]])
    m = pair_measures(b)
    assert m.gap[0, 1] == pytest.approx(15.5)
    assert m.ttc[0, 1] == pytest.approx(1.55)
    assert m.ttc[1, 0] == pytest.approx(1.55)
    assert m.drac[0, 1] == pytest.approx(10.0**2 / (2 * 15.5))
    assert m.closing[0, 1] == pytest.approx(10.0)
    assert m.delta_v[0, 1] == pytest.approx(10.0)
    assert CONFLICT_TYPES[int(conflict_type(m.angle[0, 1]))] == "rear_end"


def test_ttc_does_not_depend_on_the_road_frame_orientation():
    b = batch([[0, 0], [20, 0.4]], [[20, 0], [10, 0]])
    for angle in (0.3, 1.1, 2.5):
        m = pair_measures(rotate(b, angle))
        assert m.ttc[0, 1] == pytest.approx(1.55)
        assert m.drac[0, 1] == pytest.approx(100 / 31)


@pytest.mark.parametrize(
    "vel",
    [
        [[10, 0], [20, 0]],  # leader faster: diverging
        [[15, 0], [15, 0]],  # same speed: never closing
        [[-5, 0], [10, 0]],  # opposite ways, apart
        [[0, 0], [0, 0]],  # both standing
    ],
)
def test_ttc_is_undefined_not_zero_when_not_closing(vel):
    m = pair_measures(batch([[0, 0], [20, 0]], vel))
    assert np.isinf(m.ttc[0, 1]) and m.ttc[0, 1] > 0
    assert np.isnan(m.drac[0, 1])


def test_ttc_undefined_when_paths_miss_in_adjacent_lanes():
    # closing longitudinally, but one lane apart (3.5 m): they pass, they never touch
    m = pair_measures(batch([[0, 0], [20, 3.5]], [[25, 0], [10, 0]]))
    assert np.isinf(m.ttc[0, 1])


def test_crossing_ttc_is_the_first_contact_of_the_boxes():
    # A along +x at 10 m/s; B along +y at 10 m/s from (10, -12).  B's front (y = -9.75) reaches
    # A's side (y = -0.9) after 0.885 s, when B spans x in [0.25, 2.05], inside A's [-2.25, 2.25].
    # (B's side reaching A's front at 0.685 s misses: B is then still at y <= -2.9.)
    b = batch([[0, 0], [10, -12]], [[10, 0], [0, 10]], heading=[0, np.pi / 2])
    m = pair_measures(b)
    assert m.ttc[0, 1] == pytest.approx(0.885)
    assert m.angle[0, 1] == pytest.approx(90.0)
    assert CONFLICT_TYPES[int(conflict_type(m.angle[0, 1]))] == "crossing"


def test_conflict_type_by_angle():
    assert [CONFLICT_TYPES[int(k)] for k in conflict_type(np.array([0, 29.9, 30, 60, 85, 85.1, 180]))] == [
        "rear_end",
        "rear_end",
        "lane_change",
        "lane_change",
        "lane_change",
        "crossing",
        "crossing",
    ]


def test_ttc_zero_in_contact_only_while_approaching():
    approaching = pair_measures(batch([[0, 0], [4.4, 0]], [[20, 0], [10, 0]]))
    separating = pair_measures(batch([[0, 0], [4.4, 0]], [[10, 0], [20, 0]]))
    assert approaching.gap[0, 1] == 0 and approaching.ttc[0, 1] == 0
    assert np.isinf(separating.ttc[0, 1])


def test_ttc_beyond_horizon_is_undefined():
    cfg = DangerConfig(ttc_horizon_s=2.0)
    m = pair_measures(batch([[0, 0], [40, 0]], [[20, 0], [10, 0]]), cfg)  # true TTC 3.55 s
    assert np.isinf(m.ttc[0, 1])
    assert pair_measures(batch([[0, 0], [40, 0]], [[20, 0], [10, 0]])).ttc[0, 1] == pytest.approx(3.55)


# --------------------------------------------------------------------------- headway


def test_time_headway_follower_to_leader_rear_in_the_same_lane():
    # follower 25 m/s, leader 19.5 m ahead (gap 15 m) slightly offset in its lane; another car in
    # the next lane nearer; a slow car far ahead.
    b = batch([[0, 0], [19.5, 0.4], [8, 3.5], [60, 0]], [[25, 0], [25, 0], [25, 0], [5, 0]])
    m = pair_measures(b)
    assert m.headway[0, 1] == pytest.approx(15.0 / 25.0)
    assert m.leader[0] == 1
    assert np.isinf(m.headway[0, 2])  # adjacent lane
    assert m.headway[1, 3] == pytest.approx((60 - 19.5 - 4.5) / 25.0)
    assert np.isinf(m.headway[1, 0])  # the leader does not follow its follower
    assert m.leader[3] == -1  # too slow for headway to count (5 m/s < 30 km/h)


# --------------------------------------------------------------------------- PET


def test_post_encroachment_time_of_a_crossing():
    # A drives +y through the crossing at 10 m/s, B drives +x 1.0 s after A has left it.
    # Continuous PET at point (x, y) of the conflict area: (x - y + 11.8) / 10, least at the
    # corner (-0.9, 0.9): 1.0 s.  The grid samples cell centres and frames, so allow a cell and
    # two frames of slack (both only lengthen it).
    cfg = DangerConfig()
    pet = PetTracker(cfg)
    dt = 0.02
    events = []
    for k in range(200):
        t = k * dt
        b = batch([[0, -10 + 10 * t], [-26.3 + 10 * t, 0]], [[0, 10], [10, 0]], heading=[np.pi / 2, 0])
        events += pet.update(t, b)
    assert events, "a PET should be measured"
    best = min(events, key=lambda e: e.pet_s)
    assert (best.first, best.second) == (1, 2)
    slack = cfg.pet_cell_m * np.sqrt(2) / 10 + 2 * dt
    assert 1.0 <= best.pet_s <= 1.0 + slack
    assert best.angle_deg == pytest.approx(90.0)
    assert abs(best.location[0]) < 1.0 and abs(best.location[1]) < 1.0


# --------------------------------------------------------------------------- danger map


def _brute_force(p: np.ndarray) -> np.ndarray:
    """P(>= 2 occupied) by enumerating every occupancy pattern."""
    out = np.zeros(p.shape[1:])
    for pattern in itertools.product((0, 1), repeat=len(p)):
        if sum(pattern) >= 2:
            out += np.prod([pk if z else 1 - pk for pk, z in zip(p, pattern, strict=True)], axis=0)
    return out


def test_combine_danger_equals_the_formula():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1, size=(5, 7))
    p[:, 0] = [1.0, 0.3, 0, 0, 0]  # one certain: danger = P(another) = 0.3
    p[:, 1] = [1.0, 1.0, 0.2, 0, 0]  # two certain: 1
    p[:, 2] = [1.0, 0, 0, 0, 0]  # a single vehicle, certain: 0
    p[:, 3] = [0.5, 0.5, 0.5, 0, 0]  # 1 - 1/8 - 3/8
    p[:, 4] = [1e-9, 1e-9, 0, 0, 0]  # tiny: 1e-18, not round-off noise
    d = combine_danger(p)
    np.testing.assert_allclose(d, _brute_force(p), rtol=1e-9, atol=1e-15)
    assert d[0] == pytest.approx(0.3) and d[1] == 1.0 and d[2] == 0.0 and d[3] == pytest.approx(0.5)
    assert d[4] == pytest.approx(1e-18, rel=1e-6)


def test_sharp_footprints_overlap_gives_certain_danger_on_the_overlap_only():
    # 4 x 2 m boxes on cell edges, predictions with zero spread that overlap by 1 m at 1 s.
    cfg = DangerConfig(cell_m=0.25)
    fp = np.stack([box_footprint([2.0, 1.0], 4, 2), box_footprint([12.0, 1.0], 4, 2)])
    b = VehicleBatch.from_kinematics([1, 2], [[2, 1], [12, 1]], [[10, 0], [3, 0]], fp, horizons=[1.0], sigma0_m=0.0)
    b.pred_cov[:] = 0.0
    res = danger_map(b, cfg, keep_grid=True)
    g = res.grid
    assert res.peak[0] == 1.0
    # overlap: follower spans [10, 14] and leader [13, 17] at 1 s: x in [13, 14], y in [0, 2]
    assert g.danger.sum() * cfg.cell_m**2 == pytest.approx(1.0 * 2.0)
    rows, cols = np.nonzero(g.danger)
    xs = g.origin[0] + (cols + 0.5) * g.cell
    ys = g.origin[1] + (rows + 0.5) * g.cell
    assert xs.min() > 13 and xs.max() < 14 and ys.min() > 0 and ys.max() < 2
    assert set(np.unique(g.danger)) <= {0.0, 1.0}
    [pred] = res.predictions
    assert pred.pair == (1, 2) and pred.horizon_s == 1.0 and pred.danger == 1.0
    # the mean footprints first touch when 4 + 10 t = 10 + 3 t (t = 6/7 s), found on a 1/32 s grid;
    # the location is then midway between the centres
    t_c = 6 / 7
    assert t_c <= pred.contact_s <= t_c + 1 / 32
    tc = pred.contact_s
    assert pred.location[0] == pytest.approx(((2 + 10 * tc) + (12 + 3 * tc)) / 2)
    assert pred.location[1] == pytest.approx(1.0)


def test_three_vehicles_on_one_cell_follow_the_formula():
    # Three 0.25 m squares (one cell each) on the same cell, each blurred so its peak is known.
    cfg = DangerConfig(cell_m=0.25)
    sq = np.stack([box_footprint([0.125, 0.125], 0.25, 0.25)] * 3)
    covs = np.stack([np.eye(2) * s**2 for s in (0.0, 0.3, 0.6)])
    p, i0 = occupancy_windows(sq, covs, cfg)
    # the window of each vehicle is centred on the same cell: read every p at it
    peaks = np.array([pk[0 - i[1], 0 - i[0]] for pk, i in zip(p, i0, strict=True)])
    assert peaks[0] == pytest.approx(1.0)
    b = VehicleBatch.from_kinematics([1, 2, 3], np.full((3, 2), 0.125), np.zeros((3, 2)), sq, horizons=[0.5])
    b.pred_cov[:, 0] = covs
    res = danger_map(b, cfg)
    # a certain occupant plus two uncertain ones: P(at least one of the others) = 1 - (1-p2)(1-p3)
    assert res.peak[0] == pytest.approx(1 - (1 - peaks[1]) * (1 - peaks[2]), rel=1e-9)


@pytest.mark.parametrize("sigma", [0.0, 0.3, 0.6, 1.2])
def test_occupancy_integrates_to_the_footprint_area_and_matches_the_gaussian(sigma):
    cfg = DangerConfig(cell_m=0.25)
    fp = box_footprint([10.0, 1.0], 4.0, 2.0)[None]
    p, i0 = occupancy_windows(fp, np.eye(2)[None] * sigma**2, cfg)
    assert p.sum() * cfg.cell_m**2 == pytest.approx(8.0, rel=1e-4)
    if sigma > 0:
        # axis-aligned box x isotropic Gaussian: product of normal-CDF differences
        x = (i0[0, 0] + np.arange(p.shape[2]) + 0.5) * cfg.cell_m
        y = (i0[0, 1] + np.arange(p.shape[1]) + 0.5) * cfg.cell_m
        px = ndtr((x - 8.0) / sigma) - ndtr((x - 12.0) / sigma)
        py = ndtr((y - 0.0) / sigma) - ndtr((y - 2.0) / sigma)
        np.testing.assert_allclose(p[0], py[:, None] * px[None, :], atol=0.02)


def test_correlated_covariance_adds_to_the_footprint_spread():
    # Convolution adds covariances: the map's second moments are the raster's plus pred_cov.
    cfg = DangerConfig(cell_m=0.25)
    fp = box_footprint([0.0, 0.0], 4.0, 2.0, heading=0.4)[None]
    cov = np.array([[[1.0, 0.6], [0.6, 0.8]]])
    p0, i00 = occupancy_windows(fp, np.zeros((1, 2, 2)), cfg)
    p1, i01 = occupancy_windows(fp, cov, cfg)

    def moments(p, i0):
        y, x = np.mgrid[: p.shape[1], : p.shape[2]]
        pts = np.stack([(x + i0[0, 0] + 0.5) * cfg.cell_m, (y + i0[0, 1] + 0.5) * cfg.cell_m], -1)
        w = p[0] / p[0].sum()
        mu = np.einsum("ij,ijk->k", w, pts)
        d = pts - mu
        return mu, np.einsum("ij,ijk,ijl->kl", w, d, d)

    mu0, c0 = moments(p0, i00)
    mu1, c1 = moments(p1, i01)
    np.testing.assert_allclose(mu1, mu0, atol=1e-3)
    np.testing.assert_allclose(c1, c0 + cov[0], atol=0.03)


def test_danger_map_predicts_a_rear_end_contact_ahead_of_time():
    # follower 20 m/s, leader 10 m/s, gap 9.5 m: contact in 0.95 s
    b = batch([[0, 0], [14, 0]], [[20, 0], [10, 0]])
    res = danger_map(b, DangerConfig())
    [pred] = res.predictions
    assert pred.pair == (1, 2)
    assert pred.horizon_s == 1.0  # the first horizon after the contact
    assert list(res.horizons) == [0.12, 0.24, 0.5, 1.0, 1.5]  # up to map_max_horizon_s
    assert res.peak[res.horizons <= 0.5].max() < 0.05  # nothing yet at 0.5 s


def test_the_pipeline_horizons_catch_a_fast_closing_contact_between_half_and_one_second():
    """Follower at 30 m/s, leader at 5 m/s, 14 m apart: contact at 0.56 s, and by 1.0 s the constant-velocity
    predictions have passed through each other.  Snapshots at 0.5 s and 1.0 s alone see no danger at all;
    the pipeline's 0.75 s horizon catches the contact."""
    from service.pipeline import DANGER_HORIZONS

    coarse = batch([[0, 0], [18.5, 0]], [[30, 0], [5, 0]], horizons=(0.12, 0.24, 0.5, 1.0, 1.5, 2.0))
    assert danger_map(coarse, DangerConfig()).predictions == []
    b = batch([[0, 0], [18.5, 0]], [[30, 0], [5, 0]], horizons=DANGER_HORIZONS)
    [pred] = danger_map(b, DangerConfig()).predictions
    assert pred.pair == (1, 2)
    assert pred.horizon_s == 0.75
    assert pred.contact_s == pytest.approx(14.0 / 25.0, abs=0.03)


def test_young_tracks_stay_out_of_the_danger_map():
    """A track with fewer than `predict_min_obs` fixes has a velocity that is still mostly its prior: the same
    rear-end course predicts nothing until both tracks are mature."""
    cfg = DangerConfig()
    young = batch([[0, 0], [14, 0]], [[20, 0], [10, 0]], n_obs=np.array([cfg.predict_min_obs - 1, 50]))
    res = danger_map(young, cfg)
    assert res.predictions == [] and res.max_danger == 0.0
    mature = batch([[0, 0], [14, 0]], [[20, 0], [10, 0]], n_obs=np.array([cfg.predict_min_obs, 50]))
    assert [p.pair for p in danger_map(mature, cfg).predictions] == [(1, 2)]


def test_steady_flow_has_no_danger():
    # three lanes, 1.5 s headway at 90 km/h, uncertainty growing with the horizon
    pos = [[x, y] for y in (0.0, 3.5, 7.0) for x in (0.0, 37.5, 75.0)]
    vel = [[25.0, 0.0]] * len(pos)
    res = danger_map(batch(pos, vel), DangerConfig())
    assert res.predictions == []
    assert res.max_danger < 0.05


def test_analyzer_bundles_the_frame_and_refuses_time_going_back():
    an = DangerAnalyzer()
    b = batch([[0, 0], [20, 0]], [[20, 0], [10, 0]])
    fm = an.update(0, 0.0, b)
    assert fm.pairs.ttc[0, 1] == pytest.approx(1.55)
    with pytest.raises(ValueError, match="backwards"):
        an.update(1, -0.1, b)


def test_bad_batch_shapes_are_refused_with_the_expected_shape():
    with pytest.raises(ValueError, match=r"footprint: expected shape \(2, 4, 2\)"):
        VehicleBatch.from_kinematics([1, 2], np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="unique"):
        batch([[0, 0], [20, 0]], [[1, 0], [1, 0]]).__class__.from_kinematics(
            [1, 1], np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 4, 2))
        )


def test_danger_config_refuses_unknown_names_and_inconsistent_angles():
    with pytest.raises(ValueError, match="ttc_sec"):
        DangerConfig.model_validate({"ttc_sec": 2.0})
    with pytest.raises(ValueError, match="crossing_min_deg"):
        DangerConfig(rear_end_max_deg=60, crossing_min_deg=50)


def test_camera_thresholds_override_the_defaults():
    cfg = DangerConfig.for_camera({"ttc_s": 2.0}, speed_limit_kmh=80)
    assert cfg.ttc_s == 2.0 and cfg.speed_limit_kmh == 80 and cfg.pet_s == DangerConfig().pet_s
    assert DangerConfig.for_camera({"speed_limit_kmh": 60}, speed_limit_kmh=80).speed_limit_kmh == 60
    with pytest.raises(ValueError, match="greater than 0"):
        DangerConfig.for_camera({"ttc_s": -1})


def test_unusable_predictions_are_left_out_not_fatal():
    # a fresh track whose filter has no prediction yet (nan), and one with a round-off indefinite covariance
    b = batch([[0, 0], [14, 0], [40, 0]], [[20, 0], [10, 0], [10, 0]])
    b.pred_mean[2] = np.nan
    b.pred_cov[1, :, 0, 1] = b.pred_cov[1, :, 1, 0] = 1e-3 + np.sqrt(b.pred_cov[1, :, 0, 0] * b.pred_cov[1, :, 1, 1])
    res = danger_map(b, DangerConfig())
    assert [p.pair for p in res.predictions] == [(1, 2)]
    assert np.all((res.peak >= 0) & (res.peak <= 1))


# --------------------------------------------------------------------------- fast paths = the definition


def test_footprint_raster_on_its_bounding_box_equals_the_whole_window_test():
    # The occupancy raster tests only each footprint's (padded) bounding box; the cells must be
    # exactly those the point-in-quadrangle test finds over the whole window, edge cases included.
    from service.danger_map import _raster_windows
    from service.safety import inside_convex

    rng = np.random.default_rng(3)
    c, rows, cols = 0.25, 60, 90
    for trial in range(300):
        m = int(rng.integers(1, 5))
        fp = np.stack(
            [
                box_footprint(rng.uniform(-150, 150, 2), rng.uniform(0.3, 10), rng.uniform(0.3, 3), rng.uniform(-4, 4))
                for _ in range(m)
            ]
        )
        if trial % 2:  # corners on cell edges: centres exactly on the footprint's edges
            fp = np.round(fp / c) * c
        i0 = np.floor(fp.min(axis=1) / c).astype(np.int64) - rng.integers(0, 25, (m, 2))
        cx = ((i0[:, 0:1] + np.arange(cols)[None, :] + 0.5) * c)[:, None, :]
        cy = ((i0[:, 1:2] + np.arange(rows)[None, :] + 0.5) * c)[:, :, None]
        np.testing.assert_array_equal(_raster_windows(fp, i0, rows, cols, c), inside_convex(fp, cx, cy))


@pytest.mark.parametrize("sigma_rate", [0.6, 0.0])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_danger_map_on_the_overlaps_equals_the_map_over_whole_windows(seed, sigma_rate):
    # Danger is evaluated only where two or more windows overlap unless the grid is kept; the
    # peaks, their places and the predicted crashes must not depend on it.  Dense traffic on three
    # lanes: groups of three and more vehicles with crashes to predict among them; sharp predictions
    # (no spread) make plateaus of certain danger, where the peak found depends on tie-breaking.
    rng = np.random.default_rng(seed)
    n = 14
    pos = np.column_stack([rng.uniform(0, 40, n), rng.choice([1.75, 5.25, 8.75], n) + rng.normal(0, 0.3, n)])
    vel = np.column_stack([rng.uniform(5, 25, n), rng.normal(0, 1.0, n)])
    b = batch(pos, vel, heading=np.arctan2(vel[:, 1], vel[:, 0]), sigma0_m=sigma_rate / 6, sigma_rate_mps=sigma_rate)
    fast, full = danger_map(b), danger_map(b, keep_grid=True)
    assert len(full.predictions) >= 3 and full.max_danger > 0.5
    np.testing.assert_array_equal(fast.peak, full.peak)
    np.testing.assert_array_equal(fast.peak_xy, full.peak_xy)
    assert fast.predictions == full.predictions


def test_batch_from_state_places_coasting_vehicles_where_the_filter_expects_them():
    from service.kinematics import RoadKinematics
    from service.safety import batch_from_state

    kin = RoadKinematics()
    v = np.array([[20.0, 0.0], [15.0, 0.5], [-10.0, 0.0]])
    p0 = np.array([[0.0, 1.75], [30.0, 5.25], [80.0, 8.75]])
    for f in range(10):
        t = f * 0.04
        ids = [1, 2, 3] if f < 9 else [1, 3]  # vehicle 2 misses the last frame
        kin.update(ids, t, (p0 + v * t)[np.array(ids) - 1])
    rel = np.stack([box_footprint([0.0, 0.0], 4.0 + k, 1.8) for k in range(3)])
    hz = np.array([0.5, 1.0])
    b = batch_from_state(kin, [2, 1, 3], rel[[1, 0, 2]], ["truck", "car", "bus"], hz)
    # vehicle 2 was last seen at 0.32 s; now (0.36 s) it is one step further on
    np.testing.assert_allclose(b.pos[0], p0[1] + v[1] * 0.36, atol=1e-6)
    mean, cov = kin.predict(hz, [2, 1, 3])
    np.testing.assert_allclose(b.pred_mean, mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.pred_cov, cov, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.footprint, rel[[1, 0, 2]] + b.pos[:, None, :])
    assert b.ids.tolist() == [2, 1, 3] and b.cls.tolist() == ["truck", "car", "bus"]
    assert b.n_obs.tolist() == [9, 10, 10]
    np.testing.assert_allclose(b.vel, kin.state([2, 1, 3]).vel)
    empty = batch_from_state(kin, [], np.zeros((0, 4, 2)), [], hz)
    assert len(empty) == 0 and empty.pred_cov.shape == (0, 2, 2, 2)
    with pytest.raises(ValueError, match=r"footprint_rel must have shape \(3, 4, 2\)"):
        batch_from_state(kin, [1, 2, 3], rel[:2], ["car"] * 3, hz)


def test_windows_batched_by_size_give_the_single_batch_results(monkeypatch):
    # Ten follower/leader pairs closing at 12 m/s (each a crash prediction) on lanes far apart, and two
    # young tracks whose 30 m spreads cover a lane of their own: padding every window to the young
    # tracks' would cost far more cells than another call, so the windows are blurred by size class.
    # The map must not notice: the same predictions, peaks and contacts as one padded batch.
    import service.danger_map as dmod

    k = 10
    lanes = 6.0 * np.arange(k)
    pos = np.concatenate([np.stack([np.full(k, 0.0), lanes], 1), np.stack([np.full(k, 12.0), lanes], 1)])
    vel = np.concatenate([np.tile([[20.0, 0.0]], (k, 1)), np.tile([[8.0, 0.0]], (k, 1))])
    pos = np.concatenate([pos, [[0.0, 100.0], [5.0, 100.0]]])
    vel = np.concatenate([vel, [[10.0, 0.0], [10.0, 0.0]]])
    fp = np.stack([box_footprint(p, 4.5, 1.8) for p in pos])
    b = VehicleBatch.from_kinematics(np.arange(1, 2 * k + 3), pos, vel, fp, horizons=[0.5, 1.0, 1.5])
    b.pred_cov[-2:] = np.eye(2) * 30.0**2
    batches = []
    occupancy = dmod._occupancy

    def spy(*args):
        win = occupancy(*args)
        batches.append(len(np.unique(win.rows * 100_000 + win.cols)))
        return win

    monkeypatch.setattr(dmod, "_occupancy", spy)
    split = danger_map(b)
    monkeypatch.setattr(dmod, "_CALL_CELLS", 1 << 40)
    single = danger_map(b)
    assert batches[0] >= 2 and batches[1] == 1  # by size class, then all padded to the largest
    assert len(split.predictions) == k
    assert [(p.pair, p.horizon_s, p.contact_s) for p in split.predictions] == [
        (p.pair, p.horizon_s, p.contact_s) for p in single.predictions
    ]
    np.testing.assert_allclose([p.danger for p in split.predictions], [p.danger for p in single.predictions], rtol=1e-9)
    # tail values (danger ~1e-5, a spread of one cell) move with the window's periodic wrap, as they
    # always did with the frame's largest window: equal to 1e-4 absolute, the rest to round-off
    np.testing.assert_allclose(split.peak, single.peak, rtol=1e-6, atol=1e-4)


def test_windows_split_by_size_only_when_the_cells_saved_outweigh_the_extra_call(monkeypatch):
    # A small frame: converged vehicles close to one another and one young track whose spread is metres
    # wide.  Padding the small windows to its size would blur many times the cells they need: split.
    # Without the young track (all windows alike) nothing is split.
    import service.danger_map as dmod

    pos = np.array([[0.0, 0.0], [4.8, 0.0], [0.0, 8.0], [4.8, 8.0], [0.0, 16.0], [4.8, 16.0], [3.0, 3.5]])
    vel = np.tile([[20.0, 0.0]], (len(pos), 1))
    fp = np.stack([box_footprint(p, 4.5, 1.8) for p in pos])
    b = VehicleBatch.from_kinematics(np.arange(1, len(pos) + 1), pos, vel, fp, horizons=[1.0])
    b.pred_cov[:] = np.eye(2) * 0.3**2
    b.pred_cov[-1] = np.eye(2) * 4.0**2
    calls = []
    real = dmod.occupancy_windows
    monkeypatch.setattr(dmod, "occupancy_windows", lambda *a, **k: calls.append(len(a[0])) or real(*a, **k))
    danger_map(b)
    assert len(calls) == 2 and min(calls) == 1  # the young track's window on its own
    calls.clear()
    danger_map(b.take(np.arange(len(pos) - 1)))
    assert len(calls) == 1 and calls[0] >= 4


def test_strongly_correlated_wide_covariance_gives_finite_occupancy():
    """A young track's 2 s covariance can be large and nearly degenerate along a diagonal: the blur's
    transfer function must stay one exponential of a non-positive form, never 0 x inf."""
    from service.danger_map import occupancy_windows

    fp = box_footprint(np.array([0.0, 0.0]), L, W, 0.7)[None]
    cov = np.array([[[60.0, -59.9], [-59.9, 60.0]]])
    with np.errstate(over="raise", invalid="raise"):
        p, _ = occupancy_windows(fp, cov, DangerConfig())
    assert np.all(np.isfinite(p)) and 0.0 < p.max() <= 1.0


def test_batch_from_state_leaves_out_vehicles_with_too_few_fixes():
    from service.kinematics import RoadKinematics
    from service.safety import batch_from_state

    kin = RoadKinematics()
    for f in range(4):
        ids = [1, 2] if f < 2 else [1, 2, 3]  # vehicle 3 appears late: 2 fixes
        kin.update(ids, f * 0.04, np.array([[10.0 * k + f, 1.75] for k in ids]))
    rel = np.stack([box_footprint([0.0, 0.0], 4.5, 1.8)] * 3)
    b = batch_from_state(kin, [3, 1, 2], rel, ["bus", "car", "truck"], np.array([0.5]), min_obs=3)
    assert b.ids.tolist() == [1, 2] and b.cls.tolist() == ["car", "truck"]
    np.testing.assert_allclose(b.vel, kin.state([1, 2]).vel)
    none = batch_from_state(kin, [3], rel[:1], ["bus"], np.array([0.5]), min_obs=3)
    assert len(none) == 0


@pytest.mark.parametrize("sigma0", [0.3, 1.0, 2.5])
def test_pairs_left_out_of_the_map_make_less_danger_than_the_candidate_bound(sigma0: float) -> None:
    """Two vehicles in one lane, standing, their centres uncertain by sigma0 each: the map leaves them
    out once their gap exceeds candidate_sigmas of the relative position's sigma (sqrt 2 sigma0); mapped
    anyway (a huge candidate_sigmas), such a pair's danger is under the one-sided tail there, and a
    pair just inside the bound is mapped."""
    cfg = DangerConfig()
    everything = DangerConfig(candidate_sigmas=50.0)
    bound_gap = cfg.candidate_sigmas * np.sqrt(2.0) * sigma0
    hz = (0.12,)

    def pair(gap: float) -> VehicleBatch:
        return batch([[0, 0], [L + gap, 0]], [[0, 0], [0, 0]], horizons=hz, sigma0_m=sigma0, sigma_rate_mps=0.0)

    outside, inside = pair(1.02 * bound_gap), pair(0.98 * bound_gap)
    assert danger_map(outside, cfg).max_danger == 0.0
    assert 0.0 < danger_map(outside, everything).max_danger < float(ndtr(-cfg.candidate_sigmas))
    assert danger_map(inside, cfg).max_danger == danger_map(inside, everything).max_danger > 0.0
    # The test it replaced (each box grown by 2 of its own sigmas) mapped pairs up to 2 x 2 sigma0 apart.
    assert bound_gap < 2 * cfg.candidate_sigmas * sigma0
