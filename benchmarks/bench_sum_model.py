"""The summed measurement model against one landmark per reading, on the 5-source synthetic
bench (sources on an arc 0.36 m from the base, strengths -10..-14 dB, readings summed in
concentration as a sensor reads them).

    .venv/bin/python benchmarks/bench_sum_model.py [--seeds 5] [--steps 300]

Per seed: one synthetic trial (oio_slam.estimation.synthetic), its forward-kinematics sensor
positions taken as known, the five sources started 5 cm and 3 dB off the truth, then the
batch fit of oio_slam.estimation.summed under each model. Reports the position RMSE over the
sources [m], the strength RMSE and mean bias [dB] and the whitened cost per reading (1 when
the model explains the readings to their noise), per model and seed, and their medians.
Mind the bound: at 300 steps the Cramer-Rao bound of the summed model itself puts the
inner sources' position 1-sigma at 0.10-0.14 m (the arc sweep hardly tells apart position
and strength of sources 0.18 m apart), so the position RMSE of either model is near it.
Writes out/bench/sum_model.json.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from _common import write

from oio_slam.estimation.summed import fit_sources
from oio_slam.estimation.synthetic import SyntheticTrialConfig, make_trial, rssi_model


def five_sources(n_steps: int) -> SyntheticTrialConfig:
    phis = np.linspace(-1.0, 1.0, 5)
    return SyntheticTrialConfig(
        n_steps=n_steps,
        rssi_sigma_db=2.0,
        sources_m=tuple((0.36 * math.cos(p), 0.36 * math.sin(p), 0.12) for p in phis),
        strengths_db=tuple(-10.0 - j for j in range(5)),
    )


def run_seed(tc: SyntheticTrialConfig, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    trial = make_trial(tc, rng)
    model = rssi_model(tc)
    sensors, z = [], []
    for s in trial.steps:
        for o in s.observations:
            mount = np.array(tc.ee_T_sensor[o.sensor_id])
            sensors.append(s.world_T_ee.transformFrom(mount))
            z.append(o.rssi)
    truth_a = np.array(tc.strengths_db)
    p0 = trial.sources_m + rng.normal(0.0, 0.05 / math.sqrt(3.0), trial.sources_m.shape)
    a0 = truth_a + rng.normal(0.0, 3.0, truth_a.size)
    out = {"seed": seed, "n_readings": len(z)}
    for assoc in ("sum", "one"):
        fit = fit_sources(model, np.array(sensors), np.array(z), p0, a0, association=assoc)
        err = np.linalg.norm(fit.positions_m - trial.sources_m, axis=1)
        out[assoc] = {
            "position_rmse_m": float(np.sqrt(np.mean(err**2))),
            "position_max_m": float(err.max()),
            "strength_rmse_db": float(np.sqrt(np.mean((fit.strengths_db - truth_a) ** 2))),
            "strength_bias_db": float(np.mean(fit.strengths_db - truth_a)),
            "cost_per_reading": 2.0 * fit.cost / len(z),
            "rounds": fit.rounds,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    tc = five_sources(args.steps)
    rows = [run_seed(tc, seed) for seed in range(args.seeds)]
    for r in rows:
        print(
            f"seed {r['seed']}: position RMSE sum {r['sum']['position_rmse_m']:.4f} m, "
            f"one {r['one']['position_rmse_m']:.4f} m; strength RMSE sum "
            f"{r['sum']['strength_rmse_db']:.2f} dB, one {r['one']['strength_rmse_db']:.2f} dB"
        )
    med = {
        m: {
            k: float(np.median([r[m][k] for r in rows]))
            for k in ("position_rmse_m", "strength_rmse_db", "strength_bias_db", "cost_per_reading")
        }
        for m in ("sum", "one")
    }
    print(f"median: {med}")
    write("sum_model", {"steps": args.steps, "trials": rows, "median": med})


if __name__ == "__main__":
    main()
