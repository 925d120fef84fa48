"""Plaza range-only SLAM: landmark RMSE, ATE and solve time per dataset and setting, one run.

    .venv/bin/python benchmarks/bench_plaza.py [--datasets Plaza1 Plaza2] [--settings ...]

Settings (oio_slam.app.plaza.PlazaConfig): previous (the pipeline the current one replaced:
Python RSSI factors, Python-driven LM, ranges on the pose before them), default, and one
change from default each: no_interpolation (ranges on the pose before them), sigma_fixed
(range sigma 0.5 m, not estimated), huber / cauchy (robust kernel), beacon_bias (a bias per
beacon), previous_odometry (the previous constant odometry sigmas 0.05 m, 0.01 m, 0.02 rad).
Time = the solve (graph build + optimisation, not loading), wall and process CPU (on a shared
machine the CPU figure is the steadier one); ratios are previous / setting in this run.
Writes out/bench/plaza.json and prints a table.
"""

from __future__ import annotations

import argparse
import time

from _common import write

from oio_slam.app.plaza import PlazaConfig, solve_plaza
from oio_slam.io.plaza import load_plaza

SETTINGS = {
    "previous": PlazaConfig.previous_setting(),
    "default": PlazaConfig(),
    "no_interpolation": PlazaConfig(interpolate=False),
    "sigma_fixed": PlazaConfig(range_sigma_m=0.5),
    "huber": PlazaConfig(robust="huber"),
    "cauchy": PlazaConfig(robust="cauchy"),
    "beacon_bias": PlazaConfig(beacon_bias=True),
    "previous_odometry": PlazaConfig(odo_sigmas=(0.05, 0.01, 0.02)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", nargs="+", default=["Plaza1", "Plaza2"])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    args = ap.parse_args()
    rows = []
    for name in args.datasets:
        data = load_plaza(name)
        for setting in args.settings:
            c0, t0 = time.process_time(), time.perf_counter()
            res = solve_plaza(data, SETTINGS[setting])
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            rows.append(
                {
                    "dataset": name,
                    "setting": setting,
                    "landmark_rmse_m": res["landmark_rmse_m"],
                    "ate_m": res["ate_m"],
                    "range_scale": res["range_scale"],
                    "range_sigma_m": res.get(
                        "range_sigma_m", SETTINGS[setting].range_sigma_start_m
                    ),
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "solves": res["solves"],
                    "lm_iterations": res["lm_iterations"],
                }
            )
            print(
                f"{name} {setting}: RMSE {res['landmark_rmse_m']:.3f} m, {wall:.1f} s", flush=True
            )
    for row in rows:
        prev = next(
            (r for r in rows if r["dataset"] == row["dataset"] and r["setting"] == "previous"),
            None,
        )
        if prev is not None:
            row["wall_ratio_previous"] = prev["wall_s"] / row["wall_s"]
            row["cpu_ratio_previous"] = prev["cpu_s"] / row["cpu_s"]
    print(
        f"\n{'dataset':8} {'setting':18} {'RMSE m':>7} {'ATE m':>6} {'scale':>7} {'sigma':>6}"
        f" {'wall s':>7} {'cpu s':>6} {'prev/cpu':>8}"
    )
    for r in rows:
        print(
            f"{r['dataset']:8} {r['setting']:18} {r['landmark_rmse_m']:7.3f} {r['ate_m']:6.3f}"
            f" {r['range_scale']:7.4f} {r['range_sigma_m']:6.3f} {r['wall_s']:7.2f}"
            f" {r['cpu_s']:6.2f} {r.get('cpu_ratio_previous', float('nan')):8.2f}"
        )
    write("plaza", {"rows": rows})


if __name__ == "__main__":
    main()
