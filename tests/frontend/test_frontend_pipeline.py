"""The online Frontend: bad input, warm-up, EC windows, MOX actions, stereo windows, config."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.frontend import (
    DROP_REASONS,
    ActionConfig,
    EcFitConfig,
    Frontend,
    FrontendConfig,
    MoxBaselineConfig,
    RangeWindow,
    ValidationConfig,
    WarmupConfig,
    range_window,
    run_frontend,
)
from oio_slam.frontend.physics import MoxParams, cottrell_current, mox_resistance, mox_voltage
from oio_slam.types import Observation, SensorSample

P = MoxParams()


def mox(t, sid=0, c=1.0, t_c=25.0, rh=50.0, value=None):
    v = float(
        mox_voltage(
            mox_resistance(c, 25.0 if math.isnan(t_c) else t_c, 50.0 if math.isnan(rh) else rh, P),
            P,
        )
    )
    return SensorSample(
        t_s=t,
        sensor_id=sid,
        kind="mox",
        value=v if value is None else value,
        temperature_c=t_c,
        humidity_pct=rh,
    )


def ec(t0, step, ts, sid=0, c=1.0, value=None, t_c=25.0, rh=50.0, p=None):
    p = p or FrontendConfig().ec
    i = float(cottrell_current(c, ts, t_c, rh, p)) if value is None else value
    return SensorSample(
        t_s=t0 + ts,
        sensor_id=sid,
        kind="ec",
        value=i,
        temperature_c=t_c,
        humidity_pct=rh,
        t_step_s=ts,
        step_id=step,
    )


def sim_cfg(kind="mox", **kw):
    kw.setdefault("sensor_ids", (0,))
    kw.setdefault("action", ActionConfig(mox_action_s=0.0))
    return FrontendConfig.for_simulation(kind, **kw)


def all_finite(obs: list[Observation]) -> bool:
    return all(
        math.isfinite(x) for o in obs for x in (o.t_s, o.rssi, o.range_m, o.range_sigma_m, o.value)
    )


# --- bad input --------------------------------------------------------------------------------

BAD_MOX = [
    ("nan_value", dict(value=math.nan)),
    ("nan_value", dict(value=math.inf)),
    ("zero_voltage", dict(value=0.0)),
    ("negative_value", dict(value=-0.3)),
    ("saturated", dict(value=5.0)),
    ("saturated", dict(value=4.999)),
    ("saturated", dict(value=1e-4)),
]


@pytest.mark.parametrize("reason,kw", BAD_MOX)
def test_bad_mox_sample_is_dropped_counted_and_logged(reason, kw, caplog):
    fe = Frontend(sim_cfg())
    with caplog.at_level(logging.WARNING, logger="oio_slam.frontend.pipeline"):
        assert fe.feed(mox(1.0, **kw)) == []
    assert fe.stats[reason] == 1 and fe.stats.dropped == 1
    assert reason in caplog.text
    good = fe.feed(mox(2.0))
    assert len(good) == 1 and all_finite(good)


@pytest.mark.parametrize("reason,kw", BAD_MOX)
def test_bad_mox_sample_raises_in_strict_mode(reason, kw):
    fe = Frontend(sim_cfg(strict=True))
    with pytest.raises(MeasurementError, match=reason):
        fe.feed(mox(1.0, **kw))


def test_time_going_backwards_is_dropped():
    fe = Frontend(sim_cfg())
    assert len(fe.feed(mox(2.0))) == 1
    assert fe.feed(mox(1.5)) == []
    assert fe.stats["time_backwards"] == 1
    assert len(fe.feed(mox(2.0))) == 1  # equal time is allowed
    assert fe.feed(mox(math.nan)) == [] and fe.stats["bad_time"] == 1
    with pytest.raises(MeasurementError, match="time_backwards"):
        f2 = Frontend(sim_cfg(strict=True))
        f2.feed(mox(2.0))
        f2.feed(mox(1.0))


def test_unknown_sensor_and_wrong_kind_are_dropped(caplog):
    fe = Frontend(sim_cfg())
    with caplog.at_level(logging.WARNING, logger="oio_slam.frontend.pipeline"):
        assert fe.feed(mox(1.0, sid=7)) == [] and fe.stats["unknown_sensor"] == 1
    assert "unknown_sensor" in caplog.text
    assert fe.feed(ec(0.0, 0, 0.1)) == [] and fe.stats["wrong_kind"] == 1


def test_missing_env_policies():
    # "last": the last valid T/RH of that sensor is used (exact here), then counted
    fe = Frontend(sim_cfg())
    o1 = fe.feed(mox(1.0, c=2.0, t_c=35.0, rh=70.0))[0]
    v = mox(2.0, c=2.0, t_c=35.0, rh=70.0).value
    o2 = fe.feed(mox(2.0, value=v, t_c=math.nan, rh=math.nan))[0]
    assert o2.rssi == pytest.approx(o1.rssi, abs=1e-9) and fe.stats["env_substituted"] == 1
    # "reference": 25 C / 50 % used, counted; the value is biased but finite
    fe = Frontend(sim_cfg(validation=ValidationConfig(env_policy="reference")))
    o = fe.feed(mox(1.0, value=v, t_c=math.nan, rh=50.0))[0]
    assert math.isfinite(o.rssi) and fe.stats["env_substituted"] == 1
    # an implausible RH counts as missing
    fe.feed(mox(2.0, rh=140.0))
    assert fe.stats["env_substituted"] == 2
    # "drop"
    fe = Frontend(sim_cfg(validation=ValidationConfig(env_policy="drop")))
    assert fe.feed(mox(1.0, t_c=math.nan)) == [] and fe.stats["env_missing"] == 1


@pytest.mark.parametrize(
    "reason,kw",
    [
        ("nan_value", dict(value=math.nan)),
        ("negative_value", dict(value=-1e-9)),
        ("saturated", dict(value=2e-3)),
    ],
)
def test_bad_ec_current_is_dropped(reason, kw):
    fe = Frontend(sim_cfg("ec"))
    assert fe.feed(ec(0.0, 0, 0.1, **kw)) == []
    assert fe.stats[reason] == 1


def test_bad_ec_step_fields_are_dropped():
    fe = Frontend(sim_cfg("ec"))
    s = SensorSample(
        t_s=1.0, sensor_id=0, kind="ec", value=1e-6, temperature_c=25.0, humidity_pct=50.0
    )
    assert fe.feed(s) == [] and fe.stats["bad_step_time"] == 1
    s = SensorSample(
        t_s=1.0,
        sensor_id=0,
        kind="ec",
        value=1e-6,
        temperature_c=25.0,
        humidity_pct=50.0,
        t_step_s=0.1,
        step_id=-1,
    )
    assert fe.feed(s) == [] and fe.stats["bad_step_id"] == 1


def test_random_garbage_never_yields_nan():
    rng = np.random.default_rng(4)
    samples = []
    t = 0.0
    for _ in range(3000):
        t += rng.choice([0.1, 0.1, 0.1, -0.5])
        value = rng.choice(
            [rng.uniform(0.01, 4.99), math.nan, 0.0, -1.0, 5.0, rng.uniform(-10, 10)]
        )
        samples.append(
            SensorSample(
                t_s=t,
                sensor_id=int(rng.integers(0, 3)),
                kind="mox",
                value=float(value),
                temperature_c=float(rng.choice([25.0, math.nan, 300.0])),
                humidity_pct=float(rng.choice([50.0, math.nan])),
            )
        )
    res = run_frontend(samples, FrontendConfig.for_simulation("mox"))
    assert res.observations and all_finite(list(res.observations))
    assert sum(res.stats.get(r, 0) for r in DROP_REASONS) > 500
    assert res.stats["samples_in"] == 3000


# --- warm-up ------------------------------------------------------------------------------------


def test_warmup_flags_observations_and_keeps_them_out_of_the_bout_baseline():
    cfg = FrontendConfig(
        kind="mox",
        sensor_ids=(0,),
        warmup=WarmupConfig(mox_s=10.0),
        action=ActionConfig(mox_action_s=0.0),
    )
    fe = Frontend(cfg)
    obs = fe.feed_many([mox(100.0 + k, c=50.0) for k in range(10)])
    assert not any(o.warm for o in obs) and not any(o.bout for o in obs)
    obs = fe.feed_many([mox(110.0 + k, c=0.01 * 1.5**k) for k in range(15)])
    assert all(o.warm for o in obs)
    # bouts fire on the accelerating rise measured against the warm baseline (not the hot
    # pre-warm-up readings at 50 ppm, which would have suppressed every bout)
    assert any(o.bout for o in obs)


def test_default_warmups_follow_the_paper():
    assert FrontendConfig().warmup.mox_s == 3600.0
    assert 60.0 <= FrontendConfig().warmup.ec_s <= 120.0
    assert FrontendConfig.for_simulation().warmup == WarmupConfig(mox_s=0.0, ec_s=0.0)


# --- EC windows -----------------------------------------------------------------------------------


def test_ec_one_observation_per_step_when_window_completes():
    cfg = sim_cfg("ec")
    fe = Frontend(cfg)
    out = []
    for k in range(1, 11):
        got = fe.feed(ec(0.0, 0, 0.1 * k, c=5.0))
        out.append(len(got))
    # window [0.05, 0.5]: complete when the 0.6 s sample arrives
    assert out == [0, 0, 0, 0, 0, 1, 0, 0, 0, 0]
    assert fe.stats["ec_outside_window"] == 5
    # a new step with a short window: closed when the next step starts, then too few samples
    fe.feed(ec(1.0, 1, 0.1))
    fe.feed(ec(1.0, 1, 0.2))
    assert fe.feed(ec(2.0, 2, 0.1)) == [] and fe.stats["ec_window_too_few"] == 1
    for k in range(2, 6):
        fe.feed(ec(2.0, 2, 0.1 * k))
    assert len(fe.flush()) == 1 and fe.flush() == []


def test_ec_fit_uses_the_transient_before_it_settles():
    """With noise the regression on 5 early samples is unbiased and its sigma is reported."""
    cfg = sim_cfg("ec")
    p = cfg.ec
    rng = np.random.default_rng(9)
    samples = []
    for step in range(200):
        for k in range(1, 11):
            ts = 0.1 * k
            i = float(cottrell_current(2.0, ts, 25.0, 50.0, p)) * (1 + 0.02 * rng.normal())
            samples.append(ec(float(step), step, ts, value=i))
    res = run_frontend(samples, cfg)
    rssi = np.array([o.rssi for o in res.observations])
    assert len(rssi) == 200
    assert np.mean(rssi) == pytest.approx(10 * math.log10(2.0 + cfg.rssi.floor_ppm), abs=0.05)
    sig = np.array([o.range_sigma_m for o in res.observations])
    assert np.all(sig > 0)


def test_ec_per_sample_estimator():
    cfg = sim_cfg("ec", ec_fit=EcFitConfig(estimator="per_sample"))
    res = run_frontend([ec(0.0, 0, 0.1 * k, c=1.0) for k in range(1, 11)], cfg)
    assert len(res.observations) == 1
    assert res.observations[0].rssi == pytest.approx(10 * math.log10(1.01), abs=1e-6)


# --- MOX actions and the stereo window ------------------------------------------------------------


def alternating_mox(c0, c1, n_actions=6, dt=0.1, per_action=10):
    """The simulator's pattern: sensor a % 2 sampled at t = (a + k/10) s, k = 1..10."""
    out = []
    for a in range(n_actions):
        sid = a % 2
        for k in range(1, per_action + 1):
            out.append(mox(round(a + k * dt, 9), sid=sid, c=c0 if sid == 0 else c1))
    return out


def test_mox_actions_average_alternating_bursts_and_pair_into_windows():
    cfg = FrontendConfig.for_simulation("mox")
    res = run_frontend(alternating_mox(1.0, 4.0), cfg)
    obs = res.observations
    assert [o.sensor_id for o in obs] == [0, 1, 0, 1, 0, 1]
    assert [o.t_s for o in obs] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert res.stats["observations"] == 6
    w = res.windows
    assert len(w) == 5 and isinstance(w[0], RangeWindow)
    r0 = obs[0].range_m
    r1 = obs[1].range_m
    assert w[0].lower_m == min(r0, r1) and w[0].upper_m == max(r0, r1)
    assert w[0].mid_m == pytest.approx(0.5 * (r0 + r1)) and w[0].half_width_m > 0
    assert r1 < r0  # more odour at sensor 1: it is closer


def test_mox_continuous_stream_groups_by_action_length():
    cfg = sim_cfg(action=ActionConfig(mox_action_s=1.0))
    fe = Frontend(cfg)
    emitted_at = []
    for k in range(1, 31):
        if fe.feed(mox(round(0.1 * k, 9))):
            emitted_at.append(k)
    assert emitted_at == [10, 20, 30]  # on the action's last sample, no waiting
    assert fe.flush() == []
    # a gap closes the open action too; flush closes the last one
    fe.feed(mox(3.1))
    fe.feed(mox(3.2))
    assert len(fe.feed(mox(9.0))) == 1
    assert len(fe.flush()) == 1 and fe.flush() == []


def test_range_window_pairs_only_close_observations():
    def o(t, sid, r):
        return Observation(
            t_s=t, sensor_id=sid, rssi=-r, range_m=r, range_sigma_m=0.1, bout=False, value=1.0
        )

    w = range_window(o(1.0, 0, 0.4), o(2.0, 1, 0.2))
    assert (w.lower_m, w.mid_m, w.upper_m, w.t_s) == (0.2, pytest.approx(0.3), 0.4, 2.0)
    with pytest.raises(MeasurementError):
        range_window(o(1.0, 0, 0.4), o(2.0, 0, 0.2))
    cfg = FrontendConfig.for_simulation(
        "mox", action=ActionConfig(mox_action_s=0.0, pair_max_dt_s=0.5)
    )
    fe = Frontend(cfg)
    fe.feed(mox(1.0, sid=0))
    fe.feed(mox(3.0, sid=1))
    assert fe.pop_windows() == []
    fe.feed(mox(3.2, sid=0))
    assert len(fe.pop_windows()) == 1


def test_initial_baseline_removes_a_unit_r0_error():
    """A unit whose R0 is 8 % below the nominal: with mode "initial" clean air reads ~0 ppm."""
    unit = MoxParams(r0_ohm=P.r0_ohm * 0.92)

    def sample(t, c):
        v = float(mox_voltage(mox_resistance(c, 25.0, 50.0, unit), unit))
        return SensorSample(
            t_s=t, sensor_id=0, kind="mox", value=v, temperature_c=25.0, humidity_pct=50.0
        )

    clean = [sample(0.1 * k, 0.0) for k in range(1, 21)]
    gas = [sample(2.0 + 0.1 * k, 1.0) for k in range(1, 11)]
    naive = run_frontend(clean + gas, sim_cfg())
    fixed = run_frontend(
        clean + gas, sim_cfg(mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10))
    )
    assert fixed.stats["baseline_samples"] == 10
    assert len(fixed.observations) == len(naive.observations) - 10
    floor = FrontendConfig().rssi.floor_ppm
    assert fixed.observations[0].rssi == pytest.approx(10 * math.log10(floor), abs=1e-6)
    assert naive.observations[0].rssi > 10 * math.log10(floor) + 3  # the unit error reads as gas
    assert fixed.observations[-1].rssi == pytest.approx(10 * math.log10(1.0 + floor), abs=1e-6)


# --- online == batch, config ----------------------------------------------------------------------


def test_online_in_chunks_equals_batch():
    rng = np.random.default_rng(8)
    cs = np.exp(np.cumsum(rng.normal(0, 0.2, 400)))
    samples = [mox(0.1 * (k + 1), sid=(k // 10) % 2, c=float(c)) for k, c in enumerate(cs)]
    for method in ("paper", "schmuker"):
        cfg = FrontendConfig.for_simulation("mox", bout_method=method)
        batch = run_frontend(samples, cfg)
        fe = Frontend(cfg)
        online = []
        for i in range(0, len(samples), 37):
            online += fe.feed_many(samples[i : i + 37])
        online += fe.flush()
        assert tuple(online) == batch.observations
        assert any(o.bout for o in online)


def test_config_toml_round_trip_and_errors():
    cfg = FrontendConfig.for_simulation("ec", bout_method="schmuker", strict=True)
    assert FrontendConfig.from_toml(cfg.to_toml()) == cfg
    text = '[frontend]\nkind = "mox"\n[frontend.mox]\ntopology = "low_side"\nr_load_ohm = 56000\n'
    c2 = FrontendConfig.from_toml(text)
    assert c2.mox.topology == "low_side" and c2.mox.r_load_ohm == 56000.0
    with pytest.raises(ConfigError, match="unknown"):
        FrontendConfig.from_toml("[mox]\nr_zero = 1.0\n")
    with pytest.raises(ConfigError):
        FrontendConfig.from_toml('[mox]\ntopology = "middle"\n')
    with pytest.raises(ConfigError):
        FrontendConfig.from_toml("kind = ")
    with pytest.raises(ConfigError):
        FrontendConfig(sensor_ids=(0, 0))
    with pytest.raises(ConfigError):
        FrontendConfig.from_toml("[warmup]\nmox_s = -1.0\n")


any_float = st.floats(allow_nan=True, allow_infinity=True)
garbage = st.lists(
    st.tuples(
        st.one_of(st.floats(-5, 100), any_float),  # t_s
        st.integers(-1, 2),  # sensor id
        st.one_of(st.floats(0, 5), st.floats(0, 1e-5), any_float),  # value
        st.one_of(st.just(25.0), any_float),  # T
        st.one_of(st.just(50.0), any_float),  # RH
        st.one_of(st.floats(0, 1.2), any_float),  # t_step_s
        st.integers(-2, 5),  # step id
    ),
    max_size=200,
)


@settings(max_examples=60, deadline=None)
@given(rows=garbage, kind=st.sampled_from(["mox", "ec"]))
def test_arbitrary_samples_never_crash_or_emit_nan(rows, kind):
    samples = [
        SensorSample(
            t_s=r[0],
            sensor_id=r[1],
            kind=kind,
            value=r[2],
            temperature_c=r[3],
            humidity_pct=r[4],
            t_step_s=r[5],
            step_id=r[6],
        )
        for r in rows
    ]
    cfg = FrontendConfig.for_simulation(kind, action=ActionConfig(mox_action_s=0.5))
    res = run_frontend(samples, cfg)
    assert all_finite(list(res.observations))
    assert all(o.range_sigma_m > 0 and o.range_m > 0 for o in res.observations)
    assert res.stats.get("samples_in", 0) == len(samples)


def test_temperature_beyond_the_compensation_model_is_dropped():
    # EcParams k_t = 0.02 / C: at -30 C the factor 1 + 0.02 * (-55) < 0 is unphysical
    fe = Frontend(sim_cfg("ec"))
    assert fe.feed(ec(0.0, 0, 0.1, value=1e-6, t_c=-30.0)) == []
    assert fe.stats["bad_compensation"] == 1
    p = MoxParams(k_t_per_c=-0.05)  # MOX factor 1 - 0.05 * 55 < 0 at 80 C
    fe = Frontend(sim_cfg(mox=p))
    assert fe.feed(mox(1.0, t_c=80.0, value=2.0)) == []
    assert fe.stats["bad_compensation"] == 1


def test_negative_ec_noise_is_counted_quietly_and_a_real_fault_warns(caplog):
    import logging

    fe = Frontend(sim_cfg("ec"))
    with caplog.at_level(logging.DEBUG, logger="oio_slam.frontend.pipeline"):
        fe.feed(ec(0.0, 0, 0.1, value=-5e-9))  # noise around a zero background
        fe.feed(ec(0.1, 0, 0.2, value=-5e-9))
    assert fe.stats["negative_value"] == 2
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="oio_slam.frontend.pipeline"):
        fe.feed(ec(0.2, 0, 0.3, value=-2e-6))  # far below the noise floor: a fault
    assert fe.stats["negative_value"] == 3
    assert [r for r in caplog.records if r.levelno == logging.WARNING]
