"""Gradient following (Experiment 1) on a synthetic signal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from policy_fixtures import cyl as _cyl
from policy_fixtures import radial_nose

from oio_slam.control.gradient import (
    GradientConfig,
    GradientPolicy,
    SensorFilters,
    SignalFilter,
    SweepSearch,
    cylindrical_step,
    ee_target_for_nose,
    nose_position,
    step_signal,
)
from oio_slam.control.policy_base import Command, Policy, PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.types import Observation

WS = Workspace()


class BlobPlume:
    """A steady Gaussian blob (ppm) on a small background: a PlumeModel for tests."""

    def __init__(self, source_m, *, peak_ppm=50.0, sigma_m=0.12, background_ppm=0.01):
        self.sources_m = np.asarray(source_m, dtype=float).reshape(1, 3)
        self.peak = peak_ppm
        self.sigma = sigma_m
        self.background = background_ppm

    def concentration(self, t_s, points_m):
        d2 = np.sum((np.asarray(points_m) - self.sources_m[0]) ** 2, axis=1)
        return self.background + self.peak * np.exp(-0.5 * d2 / self.sigma**2)


def _obs(t, c_ppm, rng, noise_db=0.3, sensor_id=0):
    rssi = 10 * math.log10(c_ppm) + noise_db * rng.standard_normal()
    return Observation(
        t_s=t,
        sensor_id=sensor_id,
        rssi=rssi,
        range_m=1.0,
        range_sigma_m=0.5,
        bout=False,
        value=c_ppm,
    )


def run_loop(
    policy,
    plume,
    p0,
    *,
    steps,
    seed,
    max_move_m=0.05,
    signal=True,
    sensors_of=None,
    alternate=False,
):
    """Move the fingertip toward each target by at most max_move_m a step; return the path.

    sensors_of(p) -> (S, 3) sensor positions (default: one sensor at the fingertip); the path
    returned is the nose (mean sensor position). alternate: one sensor reports per action.
    """
    rng = np.random.default_rng(seed)
    policy.reset(p0, rng)
    noise_rng = np.random.default_rng(seed + 1000)
    sensors_of = sensors_of or (lambda q: q[None, :].copy())
    p = np.asarray(p0, dtype=float).copy()
    path = [sensors_of(p).mean(axis=0)]
    for k in range(steps):
        obs = ()
        sensors = sensors_of(p)
        if signal:
            c = plume.concentration(float(k), sensors)
            ids = [k % len(sensors)] if alternate else range(len(sensors))
            obs = tuple(_obs(float(k), float(c[i]), noise_rng, sensor_id=i) for i in ids)
        cmd = policy.act(
            PolicyInput(
                k=k, t_s=float(k), world_t_ee=p.copy(), world_t_sensors=sensors, observations=obs
            )
        )
        assert isinstance(cmd, Command)
        assert cmd.world_t_target.shape == (3,)
        assert np.all(np.isfinite(cmd.world_t_target))
        d = cmd.world_t_target - p
        n = np.linalg.norm(d)
        p = p + (d if n <= max_move_m else d * (max_move_m / n))
        path.append(sensors_of(p).mean(axis=0))
    return np.array(path)


def test_policy_protocol():
    assert isinstance(GradientPolicy(), Policy)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reaches_source_behind_the_arm(seed):
    src = _cyl(0.28, 1.3, 0.12)
    plume = BlobPlume(src)
    p0 = _cyl(0.28, -1.3, 0.15)
    path = run_loop(GradientPolicy(), plume, p0, steps=90, seed=seed)
    dist = np.linalg.norm(path - src, axis=1)
    assert dist[0] > 0.4
    assert dist.min() < 0.06, f"closest approach {dist.min():.3f} m"
    # It stays near the source once there (it hovers: the signal is flat and noisy at the peak).
    assert np.median(dist[-20:]) < 0.12 and dist[-20:].max() < 0.2, dist[-20:]


@pytest.mark.parametrize("src_cyl", [(0.18, 0.8, 0.05), (0.35, -0.5, 0.35)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_climbs_to_source_off_the_search_ring(src_cyl, seed):
    # the climb alone (declaration off): near the workspace edges the follower's lagged
    # probing can hold a false local maximum long enough to declare it (tested in
    # test_declarations.py)
    src = _cyl(*src_cyl)
    policy = GradientPolicy(GradientConfig(declare_hold_steps=10_000))
    path = run_loop(policy, BlobPlume(src), _cyl(0.28, -1.3, 0.15), steps=90, seed=seed)
    dist = np.linalg.norm(path - src, axis=1)
    assert dist.min() < 0.10, f"closest approach {dist.min():.3f} m"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offset_alternating_nose_reaches_source(seed):
    """Sensors offset from the fingertip and read in turn (as in the simulator)."""
    src = _cyl(0.30, 0.9, 0.10)
    path = run_loop(
        GradientPolicy(),
        BlobPlume(src),
        _cyl(0.25, -1.3, 0.2),
        steps=90,
        seed=seed,
        sensors_of=radial_nose,
        alternate=True,
    )
    dist = np.linalg.norm(path - src, axis=1)
    assert dist.min() < 0.08, f"closest nose approach {dist.min():.3f} m"


def test_no_signal_searches_within_workspace():
    plume = BlobPlume(_cyl(0.3, 0.0, 0.1), peak_ppm=0.0)  # flat background: no plume
    p0 = _cyl(0.25, 0.0, 0.15)
    path = run_loop(GradientPolicy(), plume, p0, steps=120, seed=3)
    az = np.arctan2(path[:, 1], path[:, 0])
    r = np.hypot(path[:, 0], path[:, 1])
    # Sweeps across most of the azimuth range (both sides of the start).
    assert az.max() > WS.azimuth_max_rad - 0.1 and az.min() < WS.azimuth_min_rad + 0.1
    tol = 1e-9
    assert np.all((r >= WS.r_min_m - tol) & (r <= WS.r_max_m + tol))
    assert np.all((path[:, 2] >= WS.z_min_m - tol) & (path[:, 2] <= WS.z_max_m + tol))


def test_empty_observations_hold_then_search():
    policy = GradientPolicy()
    p0 = _cyl(0.25, 0.0, 0.15)
    path = run_loop(policy, BlobPlume(p0), p0, steps=30, seed=4, signal=False)
    cfg = policy.config
    # Holds for the baseline window, then moves (search), never leaving the workspace.
    assert np.allclose(path[: cfg.n_baseline], p0)
    assert np.linalg.norm(path[-1] - p0) > 0.1
    assert policy.mode == "search"


def test_unusable_observations_are_counted():
    policy = GradientPolicy()
    p0 = _cyl(0.25, 0.0, 0.15)
    policy.reset(p0, np.random.default_rng(0))
    bad = (
        Observation(
            t_s=0.0,
            sensor_id=0,
            rssi=math.nan,
            range_m=1.0,
            range_sigma_m=1.0,
            bout=False,
            value=0.0,
        ),
        Observation(
            t_s=0.0,
            sensor_id=1,
            rssi=-3.0,
            range_m=1.0,
            range_sigma_m=1.0,
            bout=False,
            value=0.0,
            warm=False,
        ),
    )
    cmd = policy.act(
        PolicyInput(k=0, t_s=0.0, world_t_ee=p0, world_t_sensors=p0[None], observations=bad)
    )
    assert policy.n_dropped == 2
    assert np.allclose(cmd.world_t_target, WS.clip(p0))


def test_signal_filter_matches_paper_rule():
    f = SignalFilter(window=5, n_baseline=5, detect_margin_db=0.0)
    ys = [0.0, 0.1, -0.1, 0.0, 0.0]  # baseline mean 0
    for y in ys:
        f.update(y)
    assert f.baseline == pytest.approx(0.0)
    # Moving average over the last five raw samples; delta against the previous average.
    st1 = f.update(1.0)
    assert st1.y_ma == pytest.approx(np.mean([0.1, -0.1, 0.0, 0.0, 1.0]))
    st2 = f.update(3.0)
    assert st2.delta == pytest.approx(np.mean([-0.1, 0, 0, 1, 3]) - st1.y_ma)
    assert st2.bout and st2.rising and st2.detected  # delta grew, above baseline
    st3 = f.update(1.0)  # average still rises, but by less: no bout, still rising
    assert not st3.bout and st3.rising
    f2 = SignalFilter(window=5, n_baseline=5, detect_margin_db=0.0)
    for y in [0.0] * 5:
        f2.update(y)
    st = f2.update(-1.0)
    assert not st.detected and not st.rising and not st.bout


def test_bout_rule_alone_does_not_keep_direction():
    """A decay that slows down (a MOX recovery) fires the paper's bout rule, never "rising"."""
    f = SignalFilter(window=5, n_baseline=5, detect_margin_db=0.0)
    for y in [-20.0] * 5:
        f.update(y)
    states = [f.update(-20 + 15 * math.exp(-k / 3)) for k in range(8)]  # jump, then decay
    decay = states[5:]
    assert any(st.bout for st in decay)
    assert not any(st.rising for st in decay)


def _o(sid, rssi):
    return Observation(
        t_s=0.0, sensor_id=sid, rssi=rssi, range_m=1.0, range_sigma_m=1.0, bout=False, value=0.0
    )


def test_sensor_filters_remove_the_offset_of_alternating_sensors():
    rng = np.random.default_rng(0)
    sf = SensorFilters(window=5, n_baseline=5, detect_margin_db=0.5)
    # Clean air: sensor 0 reads -20 dB, sensor 1 -15 dB (calibration/odour offset), in turn.
    states = [
        sf.update((_o(k % 2, (-20.0 if k % 2 == 0 else -15.0) + 0.1 * rng.standard_normal()),))[0]
        for k in range(40)
    ]
    assert sf.calibrated
    assert sf.baselines[0] == pytest.approx(-20, abs=0.2)
    assert sf.baselines[1] == pytest.approx(-15, abs=0.2)
    assert not any(st.detected or st.rising for st in states)
    # A single interleaved average would see the 5 dB offset as a rise or fall each action.
    naive = SignalFilter(window=5, n_baseline=5, detect_margin_db=0.5)
    deltas = [naive.update(-20.0 if k % 2 == 0 else -15.0).delta for k in range(20)]
    assert max(abs(d) for d in deltas[6:]) > 0.5
    # A real rise on both sensors is seen.
    st = None
    for k in range(5):
        st, _ = sf.update((_o(k % 2, (-20.0 if k % 2 == 0 else -15.0) + 4.0 * (k + 1)),))
    assert st.detected and st.rising


def test_noisy_baseline_raises_the_detection_level():
    rng = np.random.default_rng(1)
    sf = SensorFilters(window=5, n_baseline=5, detect_margin_db=0.5, detect_sigmas=3.0)
    noise = 2.0  # dB, like the EC regression in clean air
    false = 0
    for _ in range(200):
        st, _ = sf.update((_o(0, -18.0 + noise * rng.standard_normal()),))
        false += st.detected
    assert false <= 10, false  # a 0.5 dB margin alone would fire on a large fraction
    for _ in range(5):
        st, _ = sf.update((_o(0, -18.0 + 10.0),))
    assert st.detected


def test_sweep_reverses_when_blocked():
    sweep = SweepSearch(WS, step_m=0.04, max_azimuth_step_rad=0.17, rings=((0.5, 0.3),))
    p = _cyl(0.27, 0.0, 0.14)
    sweep.reset(p, np.random.default_rng(0))
    d0 = sweep.direction
    for _ in range(3):  # the caller's clip keeps the point where it is
        sweep.next_target(p)
    assert sweep.direction != d0


def test_nose_helpers():
    ee = np.array([0.2, 0.0, 0.2])
    sensors = np.array([[0.29, -0.01, 0.16], [0.29, 0.01, 0.16]])
    inp = PolicyInput(k=0, t_s=0.0, world_t_ee=ee, world_t_sensors=sensors)
    assert np.allclose(nose_position(inp), [0.29, 0.0, 0.16])
    tgt = ee_target_for_nose(inp, np.array([0.30, 0.0, 0.16]), WS)
    assert np.allclose(tgt, [0.21, 0.0, 0.2])
    nan_inp = PolicyInput(k=0, t_s=0.0, world_t_ee=ee, world_t_sensors=np.full((2, 3), np.nan))
    assert np.allclose(nose_position(nan_inp), ee)


def test_step_signal_means_usable():
    rng = np.random.default_rng(0)
    obs = (_obs(0, 10.0, rng, 0.0, 0), _obs(0, 1.0, rng, 0.0, 1))
    y, dropped = step_signal(obs)
    assert y == pytest.approx(5.0) and dropped == 0
    assert step_signal(()) == (None, 0)


def test_cylindrical_step_moves_and_clips():
    p = _cyl(0.3, 0.0, 0.2)
    q = cylindrical_step(p, 0, step_m=0.04, max_azimuth_step_rad=0.17, workspace=WS)
    assert np.hypot(q[0], q[1]) == pytest.approx(0.34)
    q = cylindrical_step(p, 2, step_m=0.04, max_azimuth_step_rad=0.1, workspace=WS)
    assert math.atan2(q[1], q[0]) == pytest.approx(0.1)
    edge = _cyl(WS.r_max_m, 0.0, 0.2)
    q = cylindrical_step(edge, 0, step_m=0.04, max_azimuth_step_rad=0.17, workspace=WS)
    assert np.allclose(q, edge)


def test_config_validation():
    with pytest.raises(ConfigError):
        GradientConfig(step_m=0.0)
    with pytest.raises(ConfigError):
        GradientConfig(rings=((1.5, 0.2),))
    with pytest.raises(ConfigError):
        GradientConfig.from_mapping({"stepm": 0.1})
    assert GradientConfig.from_mapping({"step_m": 0.03}).step_m == 0.03


def test_seed_reproduces_path():
    plume = BlobPlume(_cyl(0.28, 1.0, 0.12))
    p0 = _cyl(0.28, -1.0, 0.15)
    a = run_loop(GradientPolicy(), plume, p0, steps=40, seed=7)
    b = run_loop(GradientPolicy(), plume, p0, steps=40, seed=7)
    assert np.array_equal(a, b)
