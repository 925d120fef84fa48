"""How the reading's spread depends on the distance to the source and on whether the sensor
held still: the evidence behind RssiModel.sigma_at.

The nose is sent to random points 1-40 cm from a known source (log-uniform, the trial's joint
speeds) and held there for --hold actions; every reading is binned by its true sensor-source
distance and by how long its sensor had held still (scripts/calibrate_sim.py's motion, with
longer holds). Prints a markdown table of the rssi's mean and standard deviation per bin for
moving, settling (< 4 s still) and settled (>= 4 s) readings.

    python scripts/residual_vs_distance.py --scenario stillair --sensor mox --seeds 4

Seeds start at 700000, away from trial and calibration seeds.
"""

from __future__ import annotations

import argparse

import numpy as np

from oio_slam.app.pipeline import build_pipeline
from oio_slam.config import TrialConfig, TrialSpec
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.kinematics import ArmModel
from oio_slam.models.rssi import STILL_RADIUS_M, still_time_s
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld

BINS_M = ((0.0, 0.03), (0.03, 0.06), (0.06, 0.1), (0.1, 0.2), (0.2, 0.4))


def run(scenario: str, sensor: str, seed: int, points: int, hold: int, rng) -> np.ndarray:
    """(N, 3) rows of (true distance [m], rssi [dB], still time [s]) of one run."""
    sc = load_scenario(scenario).with_sensor(sensor)
    arm = ArmModel.default()
    world = SimWorld(sc, seed, arm_model=arm)
    config = TrialConfig(trial=TrialSpec(algo="isam2", sensor=sensor, scenario=scenario))
    pipe = build_pipeline(
        config, arm, estimator=None, with_policy=False, range_model=LogDistanceModel()
    )
    src = world.truth.target_m
    rows, hist_t, hist_p = [], [], []
    t = 0.0
    q = world.arm.read().q_rad
    try:
        for _ in range(points):
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            target = src + float(np.exp(rng.uniform(np.log(0.01), np.log(0.4)))) * u
            target[2] = np.clip(target[2], 0.03, 0.45)
            world.arm.command(arm.ik(target, q, frame="nose").q_rad)
            held = 0
            for _ in range(hold + 20):
                t += 1.0
                world.clock.sleep_until(t)
                pos = world.true_positions()[1:]
                hist_t.append(t)
                hist_p.append(pos.copy())
                for o in pipe.observe(world.nose.read()):
                    still = still_time_s(hist_t, [h[o.sensor_id] for h in hist_p], STILL_RADIUS_M)
                    rows.append((float(np.linalg.norm(pos[o.sensor_id] - src)), o.rssi, still))
                if world.arm.at_target:
                    held += 1
                    if held >= hold:
                        break
            q = world.arm.read().q_rad
    finally:
        world.close()
    return np.asarray(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="stillair")
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--points", type=int, default=14)
    ap.add_argument("--hold", type=int, default=12, help="actions held at each point")
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    rows = np.vstack(
        [
            run(args.scenario, args.sensor, 700_000 + s, args.points, args.hold, rng)
            for s in range(args.seeds)
        ]
    )
    floor = LogDistanceModel().rssi_from_concentration(0.0) + 0.1
    classes = (
        ("moving", rows[:, 2] <= 0.0),
        ("settling (0-4 s still)", (rows[:, 2] > 0.0) & (rows[:, 2] < 4.0)),
        ("settled (>= 4 s still)", rows[:, 2] >= 4.0),
    )
    print(
        f"`{args.scenario}` {args.sensor.upper()}, {args.seeds} seeds x {args.points} points, "
        f"{args.hold} actions held; detected readings only (rssi above the floor)\n"
    )
    print("| distance | " + " | ".join(f"{name}: n, mean, std [dB]" for name, _ in classes) + " |")
    print("|---|" + "---|" * len(classes))
    for lo, hi in BINS_M:
        cells = []
        for _, cls in classes:
            m = cls & (rows[:, 0] >= lo) & (rows[:, 0] < hi) & (rows[:, 1] > floor)
            cells.append(
                f"{m.sum()}, {rows[m, 1].mean():.1f}, {rows[m, 1].std():.2f}"
                if m.sum() > 3
                else "-"
            )
        print(f"| {100 * lo:.0f}-{100 * hi:.0f} cm | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
