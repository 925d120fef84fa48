"""The response inversion (oio_slam.frontend.dynamics and [frontend.dynamics]).

Stated tolerances:

- Noiseless, through the simulator's own lag (oio_slam.sim.sensors._lag) at 10 Hz, one
  1 s window per point: after the first window past a step or the start of a ramp, the
  inverted concentration is within 2 % of the step height (ramp: 1 % of the concentration
  reached, plus the half-step the simulator's zero-order hold adds) of the window's mean air
  concentration, for the MOX (2 s / 8 s) and EC (4 s /
  12 s) time constants; the uncorrected reading is off by 10-60 %.
- Through the simulated nose with its noise (MOX, both sensors alternating): over the 6 s
  after a step up or down, the mean absolute error of the inverted readings is at most
  0.15 of the lagged readings' error (measured 0.06: 0.026 against 0.43 ppm for a 1 ppm
  step); EC (one estimate per step, every 2 s per sensor): at most 0.35 (measured 0.18).
- Noise: at a constant concentration the inverted readings' scatter is at most the
  predicted amplification (noise_gain) of the lagged readings' scatter, and the reported
  standard error agrees with the scatter within a factor 1.5.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.frontend import FrontendConfig, MoxBaselineConfig, run_frontend
from oio_slam.frontend.config import DynamicsConfig, ResponseConfig
from oio_slam.frontend.dynamics import invert_lag, lag_time_constant, noise_gain
from oio_slam.frontend.physics import MoxParams, mox_resistance, mox_voltage
from oio_slam.types import SensorSample

sensors = pytest.importorskip("oio_slam.sim.sensors")

DT = 0.1
RESPONSES = {"mox": (2.0, 8.0), "ec": (4.0, 12.0)}


# --- config --------------------------------------------------------------------------------


def test_defaults_are_off_with_the_sensor_time_constants():
    d = FrontendConfig().dynamics
    assert d.enabled is False
    assert (d.mox.tau_rise_s, d.mox.tau_decay_s) == RESPONSES["mox"]
    assert (d.ec.tau_rise_s, d.ec.tau_decay_s) == RESPONSES["ec"]
    assert d.response("ec") is d.ec


def test_toml_table_overrides_one_key_and_round_trips():
    cfg = FrontendConfig.from_toml(
        "[frontend.dynamics]\nenabled = true\n[frontend.dynamics.ec]\ntau_rise_s = 3\n"
    )
    assert cfg.dynamics.enabled is True
    assert cfg.dynamics.ec.tau_rise_s == 3.0 and isinstance(cfg.dynamics.ec.tau_rise_s, float)
    # the keys left out keep the EC defaults, not the MOX ones
    assert cfg.dynamics.ec.tau_decay_s == 12.0 and cfg.dynamics.ec.window_s == 4.5
    assert cfg.dynamics.mox == DynamicsConfig().mox
    assert FrontendConfig.from_toml(cfg.to_toml()) == cfg


@pytest.mark.parametrize(
    "table",
    [
        "[dynamics.mox]\ntau_rise_s = 0.0",
        "[dynamics.mox]\ntau_decay_s = -1.0",
        "[dynamics.ec]\nwindow_s = nan",
        "[dynamics.ec]\nmin_points = 1",
        "[dynamics]\nenabled = 1",
        "[dynamics]\nlag = 2",
    ],
)
def test_bad_dynamics_config_is_a_config_error(table):
    with pytest.raises(ConfigError):
        FrontendConfig.from_toml(table)


def test_response_config_validates_directly():
    with pytest.raises(ConfigError, match="min_points"):
        ResponseConfig(tau_rise_s=1.0, tau_decay_s=2.0, window_s=1.0, min_points=1.5)


# --- the inverse on the simulator's own lag ------------------------------------------------


def _lagged(c: np.ndarray, tau_rise: float, tau_decay: float) -> np.ndarray:
    """The simulator's first-order lag of c (one value per DT step), starting at c[0]."""
    y = np.empty_like(c)
    y[0] = c[0]
    for k in range(1, c.size):
        y[k] = sensors._lag(y[k - 1], c[k], DT, tau_rise, tau_decay)
    return y


def _windows(c: np.ndarray, y: np.ndarray, tau_rise: float, tau_decay: float, start: int):
    """(mean air, inverted, mean reading) per 10-sample window from index start."""
    out = []
    a = np.full(10, 0.1)
    t = np.arange(c.size) * DT
    for k in range(start, c.size - 9, 10):
        sl = slice(k, k + 10)
        inv = invert_lag(t[sl], y[sl], a, tau_rise_s=tau_rise, tau_decay_s=tau_decay)
        out.append((float(np.mean(c[sl])), inv.c_ppm, float(np.mean(y[sl]))))
    return np.array(out)


@pytest.mark.parametrize("kind", ["mox", "ec"])
@pytest.mark.parametrize("up", [True, False])
def test_inversion_recovers_a_step_through_the_sim_lag(kind, up):
    tau_rise, tau_decay = RESPONSES[kind]
    n = 300
    c = np.zeros(n)
    if up:
        c[101:] = 1.0  # the step lands inside a window: the next window starts at 110
    else:
        c[:101] = 1.0
    y = _lagged(c, tau_rise, tau_decay)
    w = _windows(c, y, tau_rise, tau_decay, start=110)
    assert np.max(np.abs(w[:, 1] - w[:, 0])) <= 0.02
    lag_error = np.abs(w[0, 2] - w[0, 0])
    assert lag_error >= 0.10  # what the inversion removes


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_inversion_recovers_a_ramp_through_the_sim_lag(kind):
    tau_rise, _ = RESPONSES[kind]
    n = 400
    t = np.arange(n) * DT
    c = np.where(t >= 5.0, 0.2 * (t - 5.0), 0.0)  # 0.2 ppm/s from t = 5 s
    y = _lagged(c, tau_rise, 99.0)
    w = _windows(c, y, tau_rise, 99.0, start=60)
    # the simulator holds each step's target over dt: its output lags a further dt / 2
    assert np.all(np.abs(w[:, 1] - w[:, 0]) <= 0.01 * w[:, 0] + 0.2 * DT / 2 + 1e-3)
    assert np.all(w[-5:, 0] - w[-5:, 2] >= 0.9 * 0.2 * tau_rise)  # the lag: tau * rate


def test_time_constant_follows_the_sign_of_the_slope():
    assert lag_time_constant(0.3, 2.0, 8.0) == 2.0
    assert lag_time_constant(-0.3, 2.0, 8.0) == 8.0
    inv = invert_lag([0.0, 1.0, 2.0], [3.0, 2.0, 1.0], [0, 0, 1], tau_rise_s=2.0, tau_decay_s=8.0)
    assert inv.tau_s == 8.0 and inv.slope_ppm_s == pytest.approx(-1.0)
    assert inv.c_ppm == 0.0  # 1 - 8: clipped


def test_standard_errors_propagate_exactly_for_two_points():
    inv = invert_lag(
        [0.0, 2.0], [1.0, 2.0], [0.0, 1.0], tau_rise_s=4.0, tau_decay_s=12.0, se_ppm=[0.1, 0.2]
    )
    # c = y1 + 4 (y1 - y0) / 2 = 3 y1 - 2 y0
    assert inv.c_ppm == pytest.approx(2.0 + 4.0 * 0.5)
    assert inv.c_se_ppm == pytest.approx(math.hypot(3 * 0.2, 2 * 0.1))


@pytest.mark.parametrize(
    "t,y,a,se",
    [
        ([0.0, 1.0], [1.0, 2.0], [0.5, 0.5], None),  # two points need their se
        ([0.0], [1.0], [1.0], [0.1]),
        ([1.0, 1.0, 1.0], [1.0, 2.0, 3.0], [0, 0, 1], None),  # one time: no slope
        ([0.0, 1.0, 2.0], [1.0, math.nan, 3.0], [0, 0, 1], None),
        ([0.0, 1.0, 2.0], [1.0, 2.0], [0, 0, 1], None),
        ([0.0, 1.0], [1.0, 2.0], [0, 1], [0.1, -0.1]),
    ],
)
def test_invert_lag_rejects_what_gives_no_slope(t, y, a, se):
    with pytest.raises(MeasurementError):
        invert_lag(t, y, a, tau_rise_s=2.0, tau_decay_s=8.0, se_ppm=se)


def test_noise_gain_of_one_action_is_bounded():
    t = np.arange(10) * DT
    a = np.full(10, 0.1)
    sxx = float(np.sum((t - t.mean()) ** 2))
    for tau in (2.0, 8.0):
        g = noise_gain(t, a, tau)
        # a uniform mean and a slope are orthogonal: sqrt(1/n + tau^2/Sxx) / sqrt(1/n)
        assert g == pytest.approx(math.sqrt(0.1 + tau * tau / sxx) / math.sqrt(0.1))
    assert noise_gain(t, a, 2.0) < 7.5 and noise_gain(t, a, 8.0) < 28.5


# --- through the frontend, on the simulated nose -------------------------------------------


def _nose_run(kind: str, c_of_t, t_end_s: float, seed: int, enabled: bool):
    rng = np.random.default_rng(seed)
    nose = sensors.SimNose(sensors.NoseConfig(kind=kind), 2, DT, rng, np.zeros(2))
    samples: list[SensorSample] = []
    for k in range(int(round(t_end_s / DT))):
        nose.advance(np.full(2, c_of_t((k + 1) * DT)))
        samples += nose.read()
    cfg = FrontendConfig.for_simulation(
        kind,
        mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10),
        dynamics=DynamicsConfig(enabled=enabled),
    )
    res = run_frontend(samples, cfg)
    t = np.array([o.t_s for o in res.observations])
    c = np.array([10 ** (o.rssi / 10) - cfg.rssi.floor_ppm for o in res.observations])
    return t, c, res


def _step(t: float) -> float:
    return 1.0 if 10.0 <= t < 30.0 else 0.0


@pytest.mark.parametrize("kind,ratio", [("mox", 0.15), ("ec", 0.35)])
def test_inversion_removes_most_of_the_lag_after_steps(kind, ratio):
    err = {}
    for enabled in (False, True):
        errs = []
        for seed in range(3):
            t, c, _ = _nose_run(kind, _step, 45.0, seed, enabled)
            # EC estimates report the air at the potential step, the action's start
            t_air = t - 1.0 if kind == "ec" else t - 0.5
            near = ((t_air > 10.5) & (t_air < 16.5)) | ((t_air > 30.5) & (t_air < 36.5))
            truth = np.array([_step(x) for x in t_air[near]])
            errs.append(np.abs(c[near] - truth))
        err[enabled] = float(np.mean(np.concatenate(errs)))
    assert err[True] <= ratio * err[False]


def _clean_then_one(t: float) -> float:
    return 0.0 if t < 4.0 else 1.0  # clean air first: the MOX baseline is estimated there


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_noise_amplification_is_bounded(kind):
    scat = {}
    for enabled in (False, True):
        t, c, _ = _nose_run(kind, _clean_then_one, 80.0, 7, enabled)
        scat[enabled] = float(np.std(c[t > 20.0]))
    if kind == "mox":  # one action of 10 samples at 10 Hz, the decay's tau at most
        gain = noise_gain(np.arange(10) * DT, np.full(10, 0.1), RESPONSES["mox"][1])
    else:  # two steps 2 s apart, the latest carries the value
        gain = noise_gain([0.0, 2.0], [0.0, 1.0], RESPONSES["ec"][1])
    assert scat[False] < scat[True] <= gain * scat[False]


def test_reported_standard_error_matches_the_scatter():
    """MOX at a constant 1 ppm: c_se of each inverted action against the scatter."""
    from oio_slam.frontend.pipeline import Frontend

    rng = np.random.default_rng(3)
    nose = sensors.SimNose(sensors.NoseConfig(kind="mox"), 2, DT, rng, np.zeros(2))
    cfg = FrontendConfig.for_simulation(
        "mox",
        mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10),
        dynamics=DynamicsConfig(enabled=True),
    )
    fe = Frontend(cfg)
    est = []
    for k in range(1600):
        nose.advance(np.full(2, 0.0 if k < 40 else 1.0))
        for s in nose.read():
            est.extend(fe._process(s))
    est = [e for e in est if e.t_s > 30.0]
    c = np.array([e.c_ppm for e in est])
    se = np.array([e.c_se_ppm for e in est])
    rms_se = float(np.sqrt(np.mean(se**2)))
    assert len(est) > 100
    assert 1 / 1.5 <= float(np.std(c)) / rms_se <= 1.5


def _mox_sample(t: float, c: float, sid: int = 0, value: float | None = None) -> SensorSample:
    p = MoxParams()
    v = float(mox_voltage(mox_resistance(c, p.t_ref_c, p.rh_ref_pct, p), p))
    return SensorSample(
        t_s=t,
        sensor_id=sid,
        kind="mox",
        value=v if value is None else value,
        temperature_c=p.t_ref_c,
        humidity_pct=p.rh_ref_pct,
    )


def test_nan_samples_are_counted_drops_and_leave_the_window():
    cfg = FrontendConfig.for_simulation("mox", dynamics=DynamicsConfig(enabled=True))
    ramp = [_mox_sample(0.1 * (k + 1), 0.5 + 0.1 * k) for k in range(10)]
    ramp[4] = _mox_sample(0.5, 0.0, value=math.nan)
    res = run_frontend(ramp, cfg)
    assert res.stats["nan_value"] == 1
    assert res.stats["samples_used"] == 9
    assert len(res.observations) == 1
    # a steady ramp of 1 ppm/s read without lag is corrected by +tau_rise * 1 ppm/s
    c = 10 ** (res.observations[0].rssi / 10) - cfg.rssi.floor_ppm
    mean_y = np.mean([0.5 + 0.1 * k for k in range(10) if k != 4])
    assert c == pytest.approx(mean_y + 2.0 * 1.0, rel=1e-3)


def test_too_few_samples_is_a_counted_drop_and_strict_raises():
    cfg = FrontendConfig.for_simulation("mox", dynamics=DynamicsConfig(enabled=True))
    two = [_mox_sample(0.1, 0.5), _mox_sample(0.2, 0.6)]
    res = run_frontend(two, cfg)
    assert res.stats["dynamics_too_few"] == 1 and not res.observations
    strict = FrontendConfig.for_simulation(
        "mox", strict=True, dynamics=DynamicsConfig(enabled=True)
    )
    with pytest.raises(MeasurementError, match="dynamics_too_few"):
        run_frontend(two, strict)


def test_ec_first_step_warms_the_window_up():
    t, c, res = _nose_run("ec", lambda _t: 0.5, 12.0, 0, True)
    # each sensor's first step only starts its window
    assert res.stats["dynamics_warmup"] == 2
    assert res.stats.get("dynamics_too_few", 0) == 0
    _, c_off, res_off = _nose_run("ec", lambda _t: 0.5, 12.0, 0, False)
    assert len(c) == len(c_off) - 2
