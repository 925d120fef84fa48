"""The plume's mean and spread at fixed points around the source, by direction and distance:
the true concentration of a world (no sensor, no frontend) and the same through a first-order
MOX-like lag (rise 2 s, decay 8 s), as rssi = 10 log10(c + 0.01 ppm).

    python scripts/plume_anisotropy.py --scenario default --seeds 4

Shows how far an isotropic mean model is from a plume in a cross-flow (upwind against downwind
of the vial) and how the spread grows with distance. Seeds are plume seeds of the scenario.
"""

from __future__ import annotations

import argparse

import numpy as np

from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import build_plume

DIRECTIONS = {"upwind": (-1, 0, 0), "downwind": (1, 0, 0), "cross": (0, 1, 0), "above": (0, 0, 1)}
DISTANCES_M = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3)


def lagged(c: np.ndarray, dt_s: float, rise_s: float = 2.0, decay_s: float = 8.0) -> np.ndarray:
    """A first-order response with separate rise and decay time constants, (T, P) in and out."""
    x = np.zeros(c.shape[1])
    out = np.empty_like(c)
    for i, ci in enumerate(c):
        tau = np.where(ci > x, rise_s, decay_s)
        x = x + (ci - x) * (1.0 - np.exp(-dt_s / tau))
        out[i] = x
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--duration", type=float, default=120.0, help="seconds sampled per seed")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    dt = 0.1
    times = np.arange(30.0, 30.0 + args.duration, dt)
    labels = [(name, d) for name in DIRECTIONS for d in DISTANCES_M]
    raw: list[list[np.ndarray]] = [[] for _ in labels]
    lag: list[list[np.ndarray]] = [[] for _ in labels]
    for seed in range(args.seeds):
        plume = build_plume(sc, seed)
        src = np.asarray(plume.sources_m, float)[0]
        pts = np.array([src + d * np.asarray(DIRECTIONS[n], float) for n, d in labels])
        c = np.array([plume.concentration(float(t), pts) for t in times])
        x = lagged(c, dt)
        for k in range(len(labels)):
            raw[k].append(c[:, k])
            lag[k].append(x[:, k])
    print(f"`{args.scenario}`, {args.seeds} seeds x {args.duration:.0f} s, rssi [dB re 1 ppm]\n")
    print("| direction | distance | rssi of mean c | std of rssi | lagged: mean | lagged: std |")
    print("|---|---|---|---|---|---|")
    for k, (name, d) in enumerate(labels):
        c = np.concatenate(raw[k])
        x = np.concatenate(lag[k])
        db, dbx = 10 * np.log10(c + 0.01), 10 * np.log10(x + 0.01)
        print(
            f"| {name} | {100 * d:.0f} cm | {10 * np.log10(c.mean() + 0.01):.1f} | "
            f"{db.std():.1f} | {dbx.mean():.1f} | {dbx.std():.1f} |"
        )


if __name__ == "__main__":
    main()
