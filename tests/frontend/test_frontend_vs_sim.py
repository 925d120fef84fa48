"""The frontend against the simulator's sensor models (oio_slam.sim.sensors), with their noise.

Stated tolerances, per sensing action, both fingertip sensors alternating, after 40 s at a
constant concentration c (the sensors' lags settle), MOX with the "initial" clean-air
baseline (the sim's units differ from the nominal R0 by 5 %):

- MOX: |mean error| <= 1 % c + 0.002 ppm and RMS error <= 3 % c + 0.01 ppm (measured: bias
  <= 0.1 % at >= 0.3 ppm, RMS 0.6-1.5 % at >= 0.3 ppm, about 0.003 ppm at 0.01 ppm).
- EC (5-sample Cottrell fit, 4 % current noise): |mean error| <= 3 % c + 0.005 ppm and RMS
  error <= 12 % c + 0.02 ppm (measured: RMS about 7.5 % at >= 1 ppm).
"""

from __future__ import annotations

import numpy as np
import pytest

sensors = pytest.importorskip("oio_slam.sim.sensors")

from oio_slam.frontend import FrontendConfig, MoxBaselineConfig, run_frontend  # noqa: E402

DT = 0.1
N_CLEAN = 40
SETTLE_S = 40.0
MEAS_S = 20.0


def _estimates(kind: str, c: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    nose = sensors.SimNose(sensors.NoseConfig(kind=kind), 2, DT, rng, np.zeros(2))
    samples = []
    for _ in range(N_CLEAN):
        nose.advance(np.zeros(2))
        samples += nose.read()
    for _ in range(int(round((SETTLE_S + MEAS_S) / DT))):
        nose.advance(np.full(2, c))
        samples += nose.read()
    cfg = FrontendConfig.for_simulation(
        kind, mox_baseline=MoxBaselineConfig(mode="initial", n_samples=10)
    )
    res = run_frontend(samples, cfg)
    assert res.stats.get("nonfinite_output", 0) == 0
    obs = [o for o in res.observations if o.t_s > N_CLEAN * DT + SETTLE_S]
    assert len(obs) >= 15
    return np.array([10 ** (o.rssi / 10) - cfg.rssi.floor_ppm for o in obs])


@pytest.mark.parametrize(
    "kind,bias_rel,bias_abs,rms_rel,rms_abs",
    [("mox", 0.01, 0.002, 0.03, 0.01), ("ec", 0.03, 0.005, 0.12, 0.02)],
)
@pytest.mark.parametrize("c", [0.01, 0.1, 1.0, 10.0, 100.0])
def test_frontend_inverts_simulated_sensors(kind, c, bias_rel, bias_abs, rms_rel, rms_abs):
    err = np.concatenate([_estimates(kind, c, seed) - c for seed in range(3)])
    assert abs(np.mean(err)) <= bias_rel * c + bias_abs
    assert np.sqrt(np.mean(err**2)) <= rms_rel * c + rms_abs
