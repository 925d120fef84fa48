"""Sensor models: MOX step response, Cottrell decay, noise, quantisation, alternation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.devices import Nose
from oio_slam.errors import ConfigError
from oio_slam.frontend.physics import (
    EcParams,
    MoxParams,
    cottrell_concentration,
    mox_concentration,
    mox_resistance_from_voltage,
)
from oio_slam.sim.sensors import (
    Ambient,
    AmbientConfig,
    EcCell,
    EcSensorConfig,
    MoxChannel,
    MoxSensorConfig,
    NoseConfig,
    SimNose,
    ThSensor,
    ThSensorConfig,
    quantise_adc,
)

T_C, RH = 25.0, 50.0
QUIET_MOX = dict(drift_sigma_per_sqrt_s=0.0, r0_spread_frac=0.0, noise_frac=0.0, noise_v=0.0)
QUIET_EC = dict(noise_frac=0.0, noise_a=0.0, background_drift_a_per_sqrt_s=0.0, lsb_a=0.0)


def _mox_ppm(v: float, p: MoxParams) -> float:
    return float(mox_concentration(mox_resistance_from_voltage(v, p), T_C, RH, p))


def _crossing_time(t: np.ndarray, y: np.ndarray, level: float, rising: bool) -> float:
    idx = np.flatnonzero(y >= level if rising else y <= level)[0]
    t0, t1, y0, y1 = t[idx - 1], t[idx], y[idx - 1], y[idx]
    return float(t0 + (level - y0) * (t1 - t0) / (y1 - y0))


@pytest.mark.parametrize("adc_bits", [0, 12])
def test_mox_step_response_matches_time_constants(adc_bits):
    cfg = MoxSensorConfig(tau_rise_s=2.0, tau_decay_s=8.0, adc_bits=adc_bits, **QUIET_MOX)
    ch = MoxChannel(cfg, np.random.default_rng(0), c0_ppm=0.0)
    dt, c_hi = 0.01, 2.0
    ts, rise = [], []
    for k in range(1, 2001):  # 20 s at 2 ppm
        ch.step(dt, c_hi)
        ts.append(k * dt)
        rise.append(_mox_ppm(ch.read_voltage(T_C, RH), cfg.params))
    tol = 0.02 if adc_bits == 0 else 0.15
    t_rise = _crossing_time(np.array(ts), np.array(rise), (1 - math.exp(-1)) * c_hi, rising=True)
    assert t_rise == pytest.approx(2.0, abs=tol)
    ts, fall = [], []
    for k in range(1, 4001):  # 40 s of clean air
        ch.step(dt, 0.0)
        ts.append(k * dt)
        fall.append(_mox_ppm(ch.read_voltage(T_C, RH), cfg.params))
    c_start = rise[-1]
    t_decay = _crossing_time(np.array(ts), np.array(fall), math.exp(-1) * c_start, rising=False)
    assert t_decay == pytest.approx(8.0, abs=tol * 3)


def test_mox_reading_is_12_bit_quantised_and_responds_to_gas():
    cfg = MoxSensorConfig()
    ch = MoxChannel(cfg, np.random.default_rng(1))
    lsb = cfg.adc_vref_v / 4095
    clean = np.array([ch.read_voltage(T_C, RH) for _ in range(200)])
    np.testing.assert_allclose(clean / lsb, np.round(clean / lsb), atol=1e-9)
    for _ in range(200):
        ch.step(0.1, 1.0)
    gas = np.array([ch.read_voltage(T_C, RH) for _ in range(200)])
    assert gas.mean() - clean.mean() > 20 * clean.std()  # high-side: V_RL rises in gas
    assert quantise_adc(7.0, 12, 5.0) == 5.0 and quantise_adc(-1.0, 12, 5.0) == 0.0


def test_mox_temperature_and_humidity_change_the_reading_as_the_physics_says():
    cfg = MoxSensorConfig(**QUIET_MOX, adc_bits=0)
    ch = MoxChannel(cfg, np.random.default_rng(0))
    r_ref = ch.resistance_ohm(25.0, 50.0)
    r_hot = ch.resistance_ohm(30.0, 50.0)
    r_wet = ch.resistance_ohm(25.0, 70.0)
    assert r_hot / r_ref == pytest.approx(1 + cfg.params.k_t_per_c * 5.0)
    assert r_wet / r_ref == pytest.approx(1 + cfg.params.k_rh_per_pct * 20.0)


def test_mox_baseline_drifts_slowly():
    cfg = MoxSensorConfig(drift_sigma_per_sqrt_s=3e-4)
    finals = []
    for s in range(200):
        ch = MoxChannel(cfg, np.random.default_rng(s))
        for _ in range(600):
            ch.step(0.1, 0.0)
        finals.append(ch.log_drift)
    assert np.std(finals) == pytest.approx(3e-4 * math.sqrt(60.0), rel=0.15)


def test_cottrell_current_decays_as_inverse_sqrt_t():
    cfg = EcSensorConfig(**QUIET_EC)
    cell = EcCell(cfg, np.random.default_rng(0), c0_ppm=1.5)
    cell.potential_step()
    t = np.arange(1, 11) * 0.1
    i = np.array([cell.current_a(tt, T_C, RH) for tt in t]) - cfg.params.i_background_a
    slope = np.polyfit(np.log(t), np.log(i), 1)[0]
    assert slope == pytest.approx(-0.5, abs=1e-9)
    # the frontend's inverse recovers the concentration from any one sample
    c_back = cottrell_concentration(i + cfg.params.i_background_a, t, T_C, RH, cfg.params)
    np.testing.assert_allclose(c_back, 1.5, rtol=1e-12)


def test_cottrell_decay_survives_noise_on_average():
    cfg = EcSensorConfig()
    cell = EcCell(cfg, np.random.default_rng(5), c0_ppm=1.0)
    t = np.arange(1, 11) * 0.1
    rows = []
    for _ in range(300):
        cell.potential_step()
        rows.append([cell.read_current(tt, T_C, RH) for tt in t])
    i = np.mean(rows, axis=0) - cfg.params.i_background_a
    assert np.polyfit(np.log(t), np.log(i), 1)[0] == pytest.approx(-0.5, abs=0.05)
    np.testing.assert_allclose(np.array(rows) / 1e-9, np.round(np.array(rows) / 1e-9), atol=1e-6)


def test_ec_is_slower_and_noisier_than_mox():
    mox_cfg = MoxSensorConfig(**QUIET_MOX, adc_bits=0)
    ec_cfg = EcSensorConfig(**QUIET_EC)
    mox = MoxChannel(mox_cfg, np.random.default_rng(0))
    ec = EcCell(ec_cfg, np.random.default_rng(0))
    t63 = {}
    for name, ch, get in (("mox", mox, lambda: mox.c_eff_ppm), ("ec", ec, lambda: ec.c_cell_ppm)):
        for k in range(1, 2001):
            ch.step(0.01, 1.0)
            if get() >= 1 - math.exp(-1):
                t63[name] = k * 0.01
                break
    assert t63["ec"] > 1.5 * t63["mox"]

    # relative noise: 1-sigma of repeated readings over the signal change from 0 to 1 ppm
    def snr(read_at):
        lo = np.array([read_at(0.0) for _ in range(300)])
        hi = np.array([read_at(1.0) for _ in range(300)])
        return (hi.mean() - lo.mean()) / hi.std()

    mox_rng = np.random.default_rng(2)
    m_lo = MoxChannel(MoxSensorConfig(r0_spread_frac=0.0), mox_rng, 0.0)
    m_hi = MoxChannel(MoxSensorConfig(r0_spread_frac=0.0), mox_rng, 1.0)
    ec_rng = np.random.default_rng(3)
    e_lo = EcCell(EcSensorConfig(), ec_rng, 0.0)
    e_hi = EcCell(EcSensorConfig(), ec_rng, 1.0)
    e_lo.potential_step()
    e_hi.potential_step()
    snr_mox = snr(lambda c: (m_hi if c else m_lo).read_voltage(T_C, RH))
    snr_ec = snr(lambda c: (e_hi if c else e_lo).read_current(1.0, T_C, RH))
    assert snr_ec < 0.5 * snr_mox


def test_ambient_drifts_slowly_and_th_sensor_reports_at_resolution():
    cfg = AmbientConfig()
    changes = []
    for seed in range(200):
        amb = Ambient(cfg, np.random.default_rng(seed))
        t0 = amb.t_c
        for _ in range(60):
            amb.step(1.0)
        changes.append(amb.t_c - t0)
    expect = cfg.t_sigma_c * math.sqrt(2 * (1 - math.exp(-60.0 / cfg.tau_s)))
    assert np.std(changes) == pytest.approx(expect, rel=0.15)
    assert expect < 0.15  # slow: well under 0.15 C per minute
    th = ThSensor(ThSensorConfig(), np.random.default_rng(1))
    t, rh = th.read(amb)
    assert t == round(t, 2) and rh == round(rh, 2)
    assert abs(t - amb.t_c) < 1.5 and abs(rh - amb.rh_pct) < 8


def _nose(kind, rng_seed=0, **kw):
    cfg = NoseConfig(kind=kind, **kw)
    return SimNose(cfg, 2, 0.05, np.random.default_rng(rng_seed), np.zeros(2))


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_nose_alternates_sensors_per_action(kind):
    nose = _nose(kind)
    assert isinstance(nose, Nose)
    for _ in range(80):  # 4 s
        nose.advance(np.array([0.5, 0.5]))
    samples = nose.read()
    assert nose.read() == []
    assert len(samples) == 40
    t = np.array([s.t_s for s in samples])
    np.testing.assert_allclose(t, np.arange(1, 41) * 0.1, atol=1e-9)
    for s in samples:
        action = int(math.floor((s.t_s - 1e-9) / 1.0))
        assert s.sensor_id == action % 2
        assert s.kind == kind
        assert math.isfinite(s.temperature_c) and math.isfinite(s.humidity_pct)
        if kind == "ec":
            assert s.step_id == action
            assert s.t_step_s == pytest.approx(s.t_s - action * 1.0)
        else:
            assert s.step_id == -1 and math.isnan(s.t_step_s)


@pytest.mark.parametrize("kind", ["mox", "ec"])
def test_nose_reads_every_sensor_in_every_action_with_read_mode_all(kind):
    nose = _nose(kind, read_mode="all")
    for _ in range(80):  # 4 s
        nose.advance(np.array([0.5, 0.5]))
    samples = nose.read()
    assert len(samples) == 80
    assert nose.enabled_sensors() == (0, 1)
    for sid in (0, 1):
        mine = [s for s in samples if s.sensor_id == sid]
        t = np.array([s.t_s for s in mine])
        np.testing.assert_allclose(t, np.arange(1, 41) * 0.1, atol=1e-9)  # same instants
        if kind == "ec":
            for s in mine:  # every cell steps at the start of every action
                action = int(math.floor((s.t_s - 1e-9) / 1.0))
                assert s.step_id == action
                assert s.t_step_s == pytest.approx(s.t_s - action * 1.0)


def test_nose_read_mode_all_sees_what_each_sensor_sits_in():
    nose = _nose("mox", read_mode="all", mox=MoxSensorConfig(**QUIET_MOX))
    for _ in range(200):  # 10 s: sensor 1 in gas, sensor 0 in clean air
        nose.advance(np.array([0.0, 2.0]))
    last = {s.sensor_id: s.value for s in nose.read()[-2:]}
    p = MoxParams()
    assert _mox_ppm(last[1], p) > 1.5
    assert _mox_ppm(last[0], p) < 0.05


def test_resting_sensor_still_sees_the_air():
    nose = _nose("mox")
    for _ in range(20):  # action 0: sensor 0 enabled, sensor 1 rests in gas
        nose.advance(np.array([0.0, 2.0]))
    assert nose.channels[1].c_eff_ppm > 0.5
    assert all(s.sensor_id == 0 for s in nose.read())


def test_nose_config_validation():
    with pytest.raises(ConfigError):
        NoseConfig(kind="pid")
    with pytest.raises(ConfigError):
        NoseConfig(sensing_period_s=1.0, sample_period_s=0.3)
    with pytest.raises(ConfigError, match="read_mode"):
        NoseConfig(read_mode="both")
    with pytest.raises(ConfigError):
        MoxSensorConfig(tau_rise_s=0.0)
    with pytest.raises(ConfigError):
        MoxSensorConfig(adc_bits=40)
    with pytest.raises(ConfigError):
        EcSensorConfig(noise_a=-1.0)
    with pytest.raises(ConfigError):
        SimNose(NoseConfig(sample_period_s=0.1), 2, 0.03, np.random.default_rng(0), np.zeros(2))
    assert EcSensorConfig().params == EcParams()


from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(v=st.floats(-1.0, 6.0), bits=st.integers(1, 16))
def test_adc_error_is_at_most_half_an_lsb_inside_the_range(v, bits):
    q = quantise_adc(v, bits, 5.0)
    lsb = 5.0 / ((1 << bits) - 1)
    assert 0.0 <= q <= 5.0
    if 0.0 <= v <= 5.0:
        assert abs(q - v) <= lsb / 2 + 1e-12
