"""Road-plane kinematics: exact on exact data, bounded on noisy data, calibrated uncertainty."""

from __future__ import annotations

import numpy as np
import pytest

from service.kinematics import KinematicsConfig, RoadKinematics, road_noise_std, smooth_track

MODELS = ("smooth", "cv", "ca", "imm")
CHI2_95_2D = 5.991


def constant_velocity(n: int, T: int, dt: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(T) * dt
    v = np.stack([rng.uniform(8, 36, n) * rng.choice([-1, 1], n), rng.uniform(-0.5, 0.5, n)], -1)
    p0 = rng.uniform(-50, 50, (n, 2))
    pos = p0[:, None, :] + v[:, None, :] * t[None, :, None]
    return t, pos, v


@pytest.mark.parametrize("model", MODELS)
def test_exact_on_noiseless_constant_velocity(model: str) -> None:
    t, pos, v = constant_velocity(6, 60, 0.04)
    kin = RoadKinematics(KinematicsConfig(model=model))
    ids = np.arange(6) + 100
    for k in range(t.size):
        st = kin.update(ids, t[k], pos[:, k])
    np.testing.assert_array_equal(st.ids, ids)
    tol = 1e-9 if model == "smooth" else 1e-3
    np.testing.assert_allclose(st.vel, v, atol=tol)
    np.testing.assert_allclose(st.speed, np.linalg.norm(v, axis=1), atol=tol)
    np.testing.assert_allclose(st.pos, pos[:, -1], atol=tol)
    np.testing.assert_allclose(st.acc, 0.0, atol=tol)
    assert np.all(st.n_obs == t.size)
    mean, cov = kin.predict([0.12, 0.24, 2.0])
    assert mean.shape == (6, 3, 2) and cov.shape == (6, 3, 2, 2)
    for j, h in enumerate((0.12, 0.24, 2.0)):
        np.testing.assert_allclose(mean[:, j], pos[:, -1] + v * h, atol=tol * (1 + 2 * h) * 10)


def test_constant_acceleration_model_recovers_acceleration() -> None:
    t = np.arange(100) * 0.04
    a = np.array([-7.0, 0.3])
    v0 = np.array([30.0, 0.0])
    pos = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    kin = RoadKinematics(KinematicsConfig(model="ca"))
    for k in range(t.size):
        st = kin.update([1], t[k], pos[k : k + 1])
    np.testing.assert_allclose(st.acc[0], a, atol=1e-2)
    np.testing.assert_allclose(st.vel[0], v0 + a * t[-1], atol=1e-2)
    mean, _ = kin.predict([0.2, 0.5, 1.0])
    np.testing.assert_allclose(mean[0, 0], v0 * (t[-1] + 0.2) + 0.5 * a * (t[-1] + 0.2) ** 2, atol=5e-3)
    # 2.3 m/s left at 7 m/s^2: it stops about 0.4 s later and stays there; the parabola would
    # take it back 0.3 m by +0.5 s and 4 m by +1 s.
    np.testing.assert_array_equal(mean[0, 1], mean[0, 2])
    assert mean[0, 0, 0] < mean[0, 1, 0] < mean[0, 0, 0] + 0.5


@pytest.mark.parametrize("model", ["imm", "ca"])
def test_a_braking_vehicle_that_coasts_unseen_stops_instead_of_backing_up(model: str) -> None:
    # Vehicle 1 brakes from 12 m/s at 6 m/s^2 (x = 12 t - 3 t^2: at rest at x = 12 m from t = 2 s) and
    # is lost from view at t = 1.48 s with 3.1 m/s left; vehicle 2 cruises and keeps the clock going.
    # The parabola would take vehicle 1 back to x = 0 by t = 4 s.
    from service.safety import batch_from_state

    kin = RoadKinematics(KinematicsConfig(model=model))
    rel = np.zeros((2, 4, 2))
    hz = np.array([0.5, 1.0, 2.0])
    x_last = 0.0
    for k in range(88):
        t = k * 0.04
        ids, xy = [2], [[10.0 + 20.0 * t, 5.0]]
        if k <= 37:
            ids, xy = [1, 2], [[12.0 * t - 3.0 * t * t, 0.0], *xy]
        kin.update(ids, t, np.array(xy))
        b = batch_from_state(kin, [1, 2], rel, ["car", "car"], hz)
        x_now, x_pred = b.pos[0, 0], b.pred_mean[0, :, 0]
        # never backing up: not now, nor at any horizon
        assert x_now >= x_last - 1e-9 and np.all(np.diff(np.r_[x_now, x_pred]) >= -1e-9)
        if model == "ca" and k > 37:  # the CA model alone: at rest, where it stopped
            assert np.all(x_pred <= 12.3)
            if t > 2.2:
                assert abs(x_now - 12.0) < 0.3
        x_last = x_now
    if model == "imm":  # the mixture's steady mode, that it may go on at 3 m/s, is held: it creeps on
        assert 12.0 - 0.3 < x_now < 12.0 + 2 * 3.1


@pytest.mark.parametrize(("model", "bound"), [("smooth", 0.7), ("cv", 0.4), ("ca", 0.4), ("imm", 0.4)])
def test_speed_error_bounded_on_noisy_data(model: str, bound: float) -> None:
    # Footprint-centre noise 0.2 m along, 0.1 m across, 25 fps.  The paper's smoother has a
    # closed-form speed noise of (1-δ)σ/dt·sqrt(2/(1+δ)) = 0.73 m/s here (mean |e| 0.58 m/s).
    rng = np.random.default_rng(7)
    t, pos, v = constant_velocity(150, 100, 0.04, seed=7)
    z = pos + rng.normal(0, 1, pos.shape) * [0.2, 0.1]
    kin = RoadKinematics(KinematicsConfig(model=model))
    errs = []
    for k in range(t.size):
        st = kin.update(np.arange(150), t[k], z[:, k])
        if k >= 25:
            errs.append(np.abs(st.speed - np.linalg.norm(v, axis=1)))
    e = float(np.mean(errs))
    assert e < bound
    if model == "smooth":
        assert e == pytest.approx(0.73 * np.sqrt(2 / np.pi), rel=0.1)


@pytest.mark.parametrize("model", MODELS)
def test_dropped_frames_give_the_right_speed(model: str) -> None:
    rng = np.random.default_rng(3)
    t_all = np.arange(150) * 0.02  # 50 fps
    keep = rng.random(t_all.size) > 0.4
    keep[:3] = True
    t = t_all[keep]
    v = np.array([27.0, -0.4])
    pos = v * t[:, None]
    kin = RoadKinematics(KinematicsConfig(model=model))
    for k in range(t.size):
        st = kin.update([5], t[k], pos[k : k + 1])
    np.testing.assert_allclose(st.vel[0], v, atol=1e-9 if model == "smooth" else 1e-3)


def test_paper_smoothing_uses_delta_per_reference_step() -> None:
    # Speed jumps from 20 to 30 m/s: after one 0.04 s step the smoothed speed moves by (1-δ)·10.
    cfg = KinematicsConfig(model="smooth", delta=0.86)
    kin = RoadKinematics(cfg)
    x = 0.0
    for k in range(10):
        kin.update([1], k * 0.04, [[x, 0.0]])
        x += 20 * 0.04
    x += 30 * 0.04 - 20 * 0.04
    st = kin.update([1], 10 * 0.04, [[x, 0.0]])
    assert st.speed[0] == pytest.approx(0.86 * 20 + 0.14 * 30)
    # Two 0.02 s steps make the same smoothing as one 0.04 s step would on the same data.
    kin2 = RoadKinematics(cfg)
    for k in range(10):
        kin2.update([1], k * 0.04, [[20 * 0.04 * k, 0.0]])
    x0 = 20 * 0.04 * 9
    kin2.update([1], 9 * 0.04 + 0.02, [[x0 + 30 * 0.02, 0.0]])
    st2 = kin2.update([1], 10 * 0.04, [[x0 + 30 * 0.04, 0.0]])
    assert st2.speed[0] == pytest.approx(0.86 * 20 + 0.14 * 30)


@pytest.mark.parametrize("model", MODELS)
def test_prediction_covariance_grows_with_horizon(model: str) -> None:
    rng = np.random.default_rng(1)
    t, pos, _ = constant_velocity(4, 40, 0.04)
    z = pos + rng.normal(0, 0.15, pos.shape)
    kin = RoadKinematics(KinematicsConfig(model=model))
    for k in range(t.size):
        kin.update(np.arange(4), t[k], z[:, k])
    h = [0.0, 0.12, 0.24, 0.5, 1.0, 2.0]
    _, cov = kin.predict(h)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    tr = np.trace(cov, axis1=2, axis2=3)
    assert np.all(np.diff(tr, axis=1) > 0)
    det = np.linalg.det(cov)
    assert np.all(np.diff(det, axis=1) > 0)


def _white_accel_truth(n: int, T: int, dt: float, q: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of continuous white-noise acceleration with densities q (along, across)."""
    rng = np.random.default_rng(seed)
    Q1 = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    L = np.linalg.cholesky(Q1)
    x = np.zeros((n, T, 2, 2))  # (vehicle, time, axis, [pos, vel])
    x[:, 0, 0, 1] = rng.uniform(10, 35, n)
    for k in range(1, T):
        w = np.einsum("ij,naj->nai", L, rng.normal(0, 1, (n, 2, 2))) * np.sqrt(q)[None, :, None]
        p, v = x[:, k - 1, :, 0], x[:, k - 1, :, 1]
        x[:, k, :, 0] = p + v * dt + w[..., 0]
        x[:, k, :, 1] = v + w[..., 1]
    return x[..., 0], x[..., 1]  # pos (n,T,2), vel (n,T,2)


@pytest.mark.parametrize("model", ["cv", "smooth", "imm"])
def test_prediction_covariance_is_calibrated(model: str) -> None:
    # Truth drawn from the motion the model assumes (white acceleration of the configured density;
    # for the IMM its steady mode), measurements with the configured noise: ~95 % of the truths at
    # t+h must fall inside the 95 % ellipse.  The smoother's covariance is derived in closed form
    # and the IMM's is a mixture that keeps a manoeuvre mode, so those may only err on the wide side.
    cfg = KinematicsConfig(model=model)
    dt, T, n = 0.04, 80, 300
    q = cfg.imm_densities()[0] if model == "imm" else cfg.accel_density()
    pos, _ = _white_accel_truth(n, T, dt, q, seed=11)
    rng = np.random.default_rng(12)
    z = pos + rng.normal(0, 1, pos.shape) * np.sqrt(cfg.measurement_var())
    kin = RoadKinematics(cfg)
    hs = (0.12, 0.24, 1.0)
    steps = (3, 6, 25)
    inside = {h: [] for h in hs}
    for k in range(T):
        kin.update(np.arange(n), k * dt, z[:, k])
        if k < 10:
            continue
        mean, cov = kin.predict(hs)
        for j, (h, s) in enumerate(zip(hs, steps, strict=True)):
            if k + s < T:
                e = pos[:, k + s] - mean[:, j]
                inside[h].append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov[:, j]), e) <= CHI2_95_2D)
    for h in hs:
        frac = float(np.mean(np.concatenate(inside[h])))
        if model == "cv":
            assert 0.93 <= frac <= 0.97, (h, frac)
        else:
            assert 0.93 <= frac <= (0.999 if model == "imm" else 0.995), (h, frac)


@pytest.mark.parametrize("model", MODELS)
def test_vectorised_update_equals_per_vehicle_updates(model: str) -> None:
    rng = np.random.default_rng(5)
    n, T = 7, 40
    t, pos, _ = constant_velocity(n, T, 0.04, seed=5)
    z = pos + rng.normal(0, 0.2, pos.shape)
    seen = rng.random((n, T)) > 0.25
    seen[:, 0] = True
    cfg = KinematicsConfig(model=model)
    joint = RoadKinematics(cfg)
    single = [RoadKinematics(cfg) for _ in range(n)]
    ids = np.arange(n) * 3 + 1
    for k in range(T):
        sel = np.flatnonzero(seen[:, k])[::-1]  # any order
        st = joint.update(ids[sel], t[k], z[sel, k])
        np.testing.assert_array_equal(st.ids, ids[sel])
        for j, i in enumerate(sel):
            s1 = single[i].update(ids[i : i + 1], t[k], z[i : i + 1, k])
            np.testing.assert_allclose(st.pos[j], s1.pos[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(st.vel[j], s1.vel[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(st.pos_cov[j], s1.pos_cov[0], rtol=0, atol=1e-12)
    m, c = joint.predict([0.12, 1.0], ids)
    for i in range(n):
        # A vehicle not seen in the last frame is predicted from its own last time to t_now + h.
        lag = t[-1] - single[i].state([ids[i]]).t[0]
        m1, c1 = single[i].predict([0.12 + lag, 1.0 + lag], [ids[i]])
        np.testing.assert_allclose(m[i], m1[0], atol=1e-10)
        np.testing.assert_allclose(c[i], c1[0], atol=1e-10)


def test_forget_and_idle_expiry() -> None:
    kin = RoadKinematics(KinematicsConfig(max_idle_s=1.0))
    kin.update([1, 2], 0.0, [[0, 0], [5, 0]])
    kin.update([1, 2], 0.04, [[1, 0], [6, 0]])
    kin.forget([2])
    with pytest.raises(KeyError, match="unknown vehicle id 2"):
        kin.predict([0.1], [2])
    st = kin.update([2], 0.08, [[7, 0]])
    assert st.n_obs[0] == 1  # starts afresh
    kin.update([3], 2.0, [[0, 3]])  # vehicles 1 and 2 idle for > 1 s
    assert kin.ids.tolist() == [3]


@pytest.mark.parametrize("model", MODELS)
def test_advance_moves_the_clock_without_fixes(model: str) -> None:
    # A frame in which no vehicle is measured: each vehicle is predicted from its last fix to the new time,
    # exactly as an update of another vehicle at that time would leave it.
    cfg = KinematicsConfig(model=model, max_idle_s=1.0)
    a, b = RoadKinematics(cfg), RoadKinematics(cfg)
    for kin in (a, b):
        for k in range(5):
            kin.update([1, 2], k * 0.04, [[20.0 * k * 0.04, 0.0], [5.0 - 10.0 * k * 0.04, 3.5]])
    assert a.clock == pytest.approx(0.16) and 1 in a and 9 not in a and "1" not in a
    np.testing.assert_allclose(a.last_seen([2, 1]), [0.16, 0.16])
    a.advance(0.4)
    b.update([9], 0.4, [[80.0, 0.0]])  # another vehicle moves b's clock on
    assert a.clock == b.clock == 0.4
    np.testing.assert_allclose(a.last_seen([1]), [0.16])  # (no fix: the clock moved, the vehicle's fix did not)
    assert a.fix_counts([2, 1]).tolist() == a.state([2, 1]).n_obs.tolist() == [5, 5]
    assert b.fix_counts([9, 1]).tolist() == [1, 5]
    (ma, ca), (mb, cb) = a.predict([0.0, 0.5], [1, 2]), b.predict([0.0, 0.5], [1, 2])
    np.testing.assert_allclose(ma, mb)
    np.testing.assert_allclose(ca, cb)
    assert ma[0, 0, 0] == pytest.approx(8.0, abs=0.05)  # 20 m/s x 0.4 s, where it stands now
    with pytest.raises(ValueError, match="before the clock"):
        a.advance(0.3)
    with pytest.raises(ValueError, match="finite"):
        a.advance(float("nan"))
    a.advance(1.5)  # idle for over max_idle_s: forgotten
    assert a.ids.tolist() == []


def test_gross_outlier_is_down_weighted() -> None:
    t = np.arange(50) * 0.04
    pos = np.stack([20 * t, np.zeros_like(t)], -1)
    pos_bad = pos.copy()
    pos_bad[30, 0] += 3.0  # a merged box
    out = {}
    for gate in (16.0, float("inf")):
        kin = RoadKinematics(KinematicsConfig(model="cv", gate_chi2=gate))
        for k in range(31):
            st = kin.update([1], t[k], pos_bad[k : k + 1])
        out[gate] = abs(st.speed[0] - 20.0)
    assert out[16.0] < 0.5 * out[float("inf")]


def test_per_measurement_noise_changes_the_weight() -> None:
    t = np.arange(30) * 0.04
    xs = 15 * t
    res = {}
    for std in (0.1, 3.0):
        kin = RoadKinematics(KinematicsConfig(model="cv", gate_chi2=float("inf")))
        for k in range(29):
            kin.update([1], t[k], [[xs[k], 0.0]])
        st = kin.update([1], t[29], [[xs[29] + 1.0, 0.0]], meas_std=np.array([std]))
        res[std] = st.pos[0, 0] - xs[29]
    assert 0 < res[3.0] < 0.1 < res[0.1]  # a far (noisy) measurement moves the state far less


@pytest.mark.parametrize("model", ["cv", "ca", "imm"])
def test_smooth_track_beats_the_forward_filter(model: str) -> None:
    rng = np.random.default_rng(9)
    t_all = np.arange(120) * 0.04
    t = t_all[rng.random(t_all.size) > 0.1]
    v = 22.0
    pos = np.stack([v * t, 0.2 * t], -1)
    z = pos + rng.normal(0, 1, pos.shape) * [0.25, 0.1]
    cfg = KinematicsConfig(model=model)
    est = smooth_track(t, z, cfg)
    fwd = smooth_track(t, z, cfg, rts=False)
    assert est.pos.shape == (t.size, 2) and est.pos_cov.shape == (t.size, 2, 2)
    e_rts = np.mean(np.abs(est.speed[10:] - np.hypot(v, 0.2)))
    e_fwd = np.mean(np.abs(fwd.speed[10:] - np.hypot(v, 0.2)))
    assert e_rts < 0.6 * e_fwd
    assert abs(np.mean(est.speed) - np.hypot(v, 0.2)) < 0.1  # ~0.36 km/h on the track mean
    exact = smooth_track(t, pos, cfg)
    # Exact data: exact speeds, up to the priors' last traces at the track ends (< 0.01 km/h).
    np.testing.assert_allclose(exact.vel, np.broadcast_to([v, 0.2], exact.vel.shape), atol=2e-3)


def test_smooth_track_paper_model_is_the_online_smoother() -> None:
    rng = np.random.default_rng(2)
    t = np.arange(40) * 0.04
    z = np.stack([18 * t, np.zeros_like(t)], -1) + rng.normal(0, 0.1, (40, 2))
    cfg = KinematicsConfig(model="smooth")
    est = smooth_track(t, z, cfg)
    kin = RoadKinematics(cfg)
    for k in range(40):
        st = kin.update([0], t[k], z[k : k + 1])
        np.testing.assert_allclose(est.vel[k], st.vel[0])


def test_bad_input_errors() -> None:
    kin = RoadKinematics()
    with pytest.raises(ValueError, match=r"shape \(N, 2\) = \(2, 2\)"):
        kin.update([1, 2], 0.0, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        kin.update([1], 0.0, [[np.nan, 0.0]])
    with pytest.raises(ValueError, match="unique"):
        kin.update([1, 1], 0.0, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="integers"):
        kin.update([1.5], 0.0, np.zeros((1, 2)))
    kin.update([1], 1.0, [[0.0, 0.0]])
    with pytest.raises(ValueError, match="increasing timestamps"):
        kin.update([1], 1.0, [[1.0, 0.0]])
    with pytest.raises(ValueError, match="horizons"):
        kin.predict([-0.1])
    with pytest.raises(ValueError, match="meas_std"):
        kin.update([1], 2.0, [[1.0, 0.0]], meas_std=np.array([-1.0]))
    with pytest.raises(ValueError, match="model must be one of"):
        KinematicsConfig(model="kalman")
    with pytest.raises(ValueError, match="delta"):
        KinematicsConfig(delta=1.0)
    with pytest.raises(ValueError, match="measurement_std_m"):
        KinematicsConfig(measurement_std_m=0.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        smooth_track(np.array([0.0, 0.0]), np.zeros((2, 2)))


def test_road_noise_std_matches_propagated_pixel_noise() -> None:
    from service.calibration import Calibration
    from service.geometry import image_to_road, road_to_image

    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5], 0.0182)  # BrnoCompSpeed-like
    img = road_to_image(cal, np.array([[20.0, 2.0], [60.0, 2.0], [120.0, 2.0]]))
    std = road_noise_std(cal, img, pixel_std=1.5, floor_m=0.0)
    rng = np.random.default_rng(0)
    for i in range(3):
        pts = img[i] + rng.normal(0, 1.5, (20000, 2))
        mc = image_to_road(cal, pts).std(axis=0)
        np.testing.assert_allclose(std[i], mc, rtol=0.05)
    d = np.linalg.norm(image_to_road(cal, img), axis=1)
    assert np.all(np.diff(std[np.argsort(d), 0]) > 0)  # farther from the camera: noisier along the road
    with pytest.raises(ValueError, match="pixel_std"):
        road_noise_std(cal, img, pixel_std=0.0)


@pytest.mark.parametrize("model", ["cv", "ca", "imm"])
def test_persistent_jump_is_re_anchored_not_dragged(model: str) -> None:
    # The measured point steps 4 m forward for good (a box that grew onto a neighbour, a
    # re-detection): after re-anchoring the speed stays right instead of being pulled for seconds.
    t = np.arange(80) * 0.04
    pos = np.stack([25 * t, np.full_like(t, 1.0)], -1)
    pos[40:, 0] += 4.0
    errs = {}
    for jf in (2, 0):
        kin = RoadKinematics(KinematicsConfig(model=model, jump_frames=jf))
        e = []
        for k in range(t.size):
            st = kin.update([7], t[k], pos[k : k + 1])
            if k >= 42:
                e.append(abs(st.speed[0] - 25.0))
        errs[jf] = float(np.max(e))
    assert errs[2] < 1.0  # at most the two gated frames' pull
    assert errs[2] < 0.25 * errs[0]
    # Offline, the smoother does not smear the jump into the speeds on either side.
    est = smooth_track(t, pos, KinematicsConfig(model=model))
    ok = np.r_[np.arange(2, 38), np.arange(44, 78)]
    assert np.max(np.abs(est.speed[ok] - 25.0)) < 1.0


@pytest.mark.parametrize("model", ["cv", "ca", "imm"])
def test_a_jump_restarts_the_steady_count_but_not_the_observation_count(model: str) -> None:
    """A track that takes over another blob (its position jumps 4 m sideways and stays) is re-anchored; the
    safety measures must then treat its motion as new (`n_steady`), though the vehicle is not new (`n_obs`)."""
    kin = RoadKinematics(KinematicsConfig(model=model))
    t = 0.0
    for k in range(30):
        t = k * 0.04
        kin.update(np.array([7]), t, np.array([[20.0 + 25.0 * t, 3.5]]))
    st = kin.state([7])
    assert st.n_obs[0] == 30 and st.n_steady[0] == 30
    for k in range(30, 40):
        t = k * 0.04
        kin.update(np.array([7]), t, np.array([[20.0 + 25.0 * t, 7.5]]))
    st = kin.state([7])
    assert st.n_obs[0] == 40
    assert 1 <= st.n_steady[0] <= 10 - kin.config.jump_frames + 1
    assert abs(st.pos[0, 1] - 7.5) < 0.5  # re-anchored on the new blob
