"""The frontend inverts the shared physics forward models (and the simulator's sensors)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.frontend import (
    FrontendConfig,
    fit_cottrell,
    invert_mox,
    mox_ratio,
    run_frontend,
)
from oio_slam.frontend.physics import (
    EcParams,
    MoxParams,
    cottrell_concentration,
    cottrell_current,
    mox_resistance,
    mox_voltage,
)
from oio_slam.types import SensorSample

C_RANGE = np.geomspace(0.01, 100.0, 41)


@pytest.mark.parametrize("topology", ["high_side", "low_side"])
def test_mox_inverts_forward_model_across_range(topology):
    """Noiseless: relative concentration error < 1e-6 for 0.01-100 ppm at varied T/RH."""
    p = MoxParams(topology=topology)
    rng = np.random.default_rng(1)
    for c in C_RANGE:
        t_c, rh = rng.uniform(10, 40), rng.uniform(20, 80)
        v = float(mox_voltage(mox_resistance(c, t_c, rh, p), p))
        reading = invert_mox(v, t_c, rh, p)
        assert reading.c_ppm == pytest.approx(c, rel=1e-6)
        assert reading.r_s_ohm == pytest.approx(float(mox_resistance(c, t_c, rh, p)), rel=1e-9)


def test_mox_ratio_is_one_in_clean_air_at_any_temperature():
    p = MoxParams()
    for t_c, rh in [(25.0, 50.0), (10.0, 20.0), (35.0, 85.0)]:
        r = mox_resistance(0.0, t_c, rh, p)
        assert float(mox_ratio(r, t_c, rh, p)) == pytest.approx(1.0, rel=1e-12)
    # uncompensated (reference conditions) it would not be: the compensation matters
    r_hot = mox_resistance(0.0, 35.0, 85.0, p)
    assert abs(float(mox_ratio(r_hot, 25.0, 50.0, p)) - 1.0) > 0.1


def test_mox_inversion_with_quantised_adc_stays_within_stated_tolerance():
    """12-bit ADC over 5 V: relative error < 5 % from 0.05 to 100 ppm (stated tolerance)."""
    p = MoxParams()
    full = 4095
    for c in C_RANGE[C_RANGE >= 0.05]:
        v = float(mox_voltage(mox_resistance(c, 25.0, 50.0, p), p))
        vq = round(v / 5.0 * full) * 5.0 / full
        assert invert_mox(vq, 25.0, 50.0, p).c_ppm == pytest.approx(c, rel=0.05)


def test_cottrell_per_sample_inverts_forward_model():
    p = EcParams()
    t = np.array([0.05, 0.1, 0.3, 1.0])
    for c in C_RANGE:
        i = cottrell_current(c, t, 30.0, 40.0, p)
        np.testing.assert_allclose(cottrell_concentration(i, t, 30.0, 40.0, p), c, rtol=1e-6)


@pytest.mark.parametrize("fit_background", [True, False])
def test_cottrell_fit_noiseless_recovers_concentration(fit_background):
    p = EcParams()
    t = np.linspace(0.1, 0.5, 5)
    t_c = np.array([24.0, 24.1, 24.2, 24.1, 24.0])
    rh = np.full(5, 60.0)
    for c in C_RANGE:
        i = cottrell_current(c, t, t_c, rh, p)
        fit = fit_cottrell(t, i, t_c, rh, p, fit_background=fit_background)
        assert fit.c_ppm == pytest.approx(c, rel=1e-6, abs=1e-9)
        assert fit.c_se_ppm < 1e-6 * max(c, 1.0)
        assert fit.i_background_a == pytest.approx(p.i_background_a, rel=1e-4, abs=1e-13)


def test_cottrell_fit_standard_error_is_calibrated():
    """Over 400 noisy windows the z-scores (c_hat - c) / se have sd ~1 (t-dist, 3 dof: 1.73)."""
    p = EcParams()
    rng = np.random.default_rng(7)
    t = np.linspace(0.1, 0.5, 5)
    c = 2.0
    z = []
    for _ in range(400):
        i = cottrell_current(c, t, 25.0, 50.0, p) + rng.normal(0, 5e-8, t.size)
        fit = fit_cottrell(t, i, 25.0, 50.0, p)
        z.append((fit.c_ppm - c) / fit.c_se_ppm)
    z = np.asarray(z)
    assert abs(np.mean(z)) < 0.2
    # Student t with 3 dof has sd sqrt(3) = 1.73; a wrong SE by x2 would give ~0.87 or ~3.5
    assert 1.3 < np.std(z) < 2.2
    assert np.mean(np.abs(z) < 3.182) == pytest.approx(0.95, abs=0.04)  # t_{0.975, 3}


def test_cottrell_fit_rejects_degenerate_windows():
    p = EcParams()
    with pytest.raises(MeasurementError):
        fit_cottrell([0.1, 0.2], [1e-6, 1e-6], 25.0, 50.0, p)
    with pytest.raises(MeasurementError):
        fit_cottrell([0.1, 0.1, 0.1], [1e-6, 1e-6, 1e-6], 25.0, 50.0, p)
    with pytest.raises(MeasurementError):
        fit_cottrell([0.1, -0.2, 0.3], [1e-6, 1e-6, 1e-6], 25.0, 50.0, p)


def _mox_stream(c_of_t, p, n, dt=0.1, t_c=28.0, rh=35.0):
    out = []
    for k in range(1, n + 1):
        t = k * dt
        v = float(mox_voltage(mox_resistance(c_of_t(t), t_c, rh, p), p))
        out.append(
            SensorSample(
                t_s=t, sensor_id=0, kind="mox", value=v, temperature_c=t_c, humidity_pct=rh
            )
        )
    return out


@pytest.mark.parametrize("topology", ["high_side", "low_side"])
def test_frontend_mox_recovers_concentration_through_rssi(topology):
    """End to end, noiseless: the rssi equals 10 log10(c + floor) of the true c (1e-6 dB)."""
    cfg = FrontendConfig.for_simulation("mox", sensor_ids=(0,), mox=MoxParams(topology=topology))
    c_true = 3.0
    res = run_frontend(_mox_stream(lambda t: c_true, cfg.mox, 50), cfg)
    assert len(res.observations) == 5
    for o in res.observations:
        assert o.rssi == pytest.approx(10 * math.log10(c_true + cfg.rssi.floor_ppm), abs=1e-6)


def test_frontend_ec_recovers_concentration_across_range():
    cfg = FrontendConfig.for_simulation("ec", sensor_ids=(0,))
    p = cfg.ec
    samples = []
    t0 = 0.0
    for step, c in enumerate(C_RANGE):
        for k in range(1, 11):
            ts = 0.1 * k
            samples.append(
                SensorSample(
                    t_s=t0 + ts,
                    sensor_id=0,
                    kind="ec",
                    value=float(cottrell_current(c, ts, 25.0, 50.0, p)),
                    temperature_c=25.0,
                    humidity_pct=50.0,
                    t_step_s=ts,
                    step_id=step,
                )
            )
        t0 += 1.0
    res = run_frontend(samples, cfg)
    assert len(res.observations) == C_RANGE.size
    rssi = np.array([o.rssi for o in res.observations])
    np.testing.assert_allclose(rssi, 10 * np.log10(C_RANGE + cfg.rssi.floor_ppm), atol=1e-6)
