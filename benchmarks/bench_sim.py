"""Simulator speed: a whole 60 s trial (puff plume + 10 Hz sensing + arm), and one plume query.

Figures (printed and written to out/bench/sim.json):
- trial: wall time of SimWorld construction (30 s plume pre-roll included) plus a 60 s trial at
  10 Hz sensing (sample_period 0.1 s) with the arm sweeping toward the source, for MOX and EC;
  simulated seconds per wall second (60 s / wall, and 90 s incl. pre-roll / wall).
- the same trial's plume alone (advance + the same queries) as the baseline of the ratio.
- concentration query cost on a developed plume (t fixed, no advancing) for 1 and 1000 points,
  puff and steady models, with the puff count.
No wall time is asserted anywhere.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import time_per_call, write  # noqa: E402

from oio_slam.kinematics import ArmModel  # noqa: E402
from oio_slam.sim.plumes import PuffPlume, SteadyPlume  # noqa: E402
from oio_slam.sim.scenario import default_scenario, load_scenario  # noqa: E402
from oio_slam.sim.world import SimWorld  # noqa: E402


def trial(
    model: ArmModel, kind: str, seed: int, scenario_name: str = "default"
) -> tuple[float, int, float]:
    """(wall s, samples, process CPU s) of world construction + pre-roll + a 60 s trial."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    world = SimWorld(load_scenario(scenario_name).with_sensor(kind), seed, arm_model=model)
    q = world.arm.read().q_rad.copy()
    q[0] = 1.4
    world.arm.command(q)
    n = 0
    for k in range(1, 601):
        world.clock.sleep_until(0.1 * k)
        n += len(world.nose.read())
        world.arm.read()
    return time.perf_counter() - t0, n, time.process_time() - c0


def plume_only(seed: int) -> float:
    sc = default_scenario()
    rng = np.random.default_rng(seed)
    src = sc.plume_sources(sc.draw_sources(rng))
    t0 = time.perf_counter()
    pl = PuffPlume(src, sc.puff, rng)
    pts = np.array([[0.2, -0.2, 0.2], [0.25, -0.25, 0.2]])
    pl.concentration(30.0, pts)
    for k in range(1, 1201):  # the world queries at every 0.05 s grid step
        pl.concentration(30.0 + 0.05 * k, pts)
    return time.perf_counter() - t0


def main() -> None:
    model = ArmModel.default()
    fig: dict = {}
    for kind in ("mox", "ec"):
        walls, cpus, n = [], [], 0
        for seed in range(5):
            w, n, cpu = trial(model, kind, seed)
            walls.append(w)
            cpus.append(cpu)
        med = float(np.median(walls))
        fig[f"trial_{kind}_wall_s"] = med
        fig[f"trial_{kind}_cpu_s"] = float(np.median(cpus))
        fig[f"trial_{kind}_samples"] = n
        fig[f"trial_{kind}_sim_s_per_wall_s"] = 60.0 / med
        fig[f"trial_{kind}_sim_s_per_wall_s_incl_preroll"] = 90.0 / med
        print(
            f"60 s trial ({kind}, puff, 10 Hz, {n} samples): {med * 1e3:.0f} ms wall "
            f"({np.median(cpus) * 1e3:.0f} ms CPU) "
            f"-> {60.0 / med:.0f} sim s / wall s ({90.0 / med:.0f} incl. 30 s pre-roll)"
        )
    walls = [trial(model, "mox", s, "distractors")[0] for s in range(3)]
    fig["trial_distractors_mox_wall_s"] = float(np.median(walls))
    print(f"60 s trial (mox, 3 sources): {np.median(walls) * 1e3:.0f} ms wall")
    base = float(np.median([plume_only(s) for s in range(5)]))
    fig["plume_only_90s_wall_s"] = base
    fig["trial_over_plume_only"] = fig["trial_mox_wall_s"] / base
    print(
        f"plume alone for the same 90 s: {base * 1e3:.0f} ms (trial / plume = "
        f"{fig['trial_over_plume_only']:.2f})"
    )

    sc = default_scenario()
    rng = np.random.default_rng(0)
    src = sc.plume_sources(sc.draw_sources(rng))
    puff = PuffPlume(src, sc.puff, rng)
    puff.advance_to(60.0)
    steady = SteadyPlume(src, sc.steady)
    fig["puff_n_puffs"] = puff.n_puffs
    for n in (1, 1000):
        pts = np.random.default_rng(1).uniform([-0.4, -0.5, 0.0], [0.5, 0.5, 0.4], (n, 3))
        # the lambdas are called within this iteration: binding `pts` late is what is meant
        tp = time_per_call(lambda: puff.concentration(60.0, pts), 200 if n == 1 else 10)  # noqa: B023
        ts = time_per_call(lambda: steady.concentration(0.0, pts), 200 if n == 1 else 50)  # noqa: B023
        fig[f"puff_query_{n}_pts_s"] = tp
        fig[f"steady_query_{n}_pts_s"] = ts
        print(
            f"query {n:4d} pts: puff ({puff.n_puffs} puffs) {tp * 1e6:8.1f} us, "
            f"steady {ts * 1e6:7.1f} us"
        )
    fig["puff_query_ratio_1000_over_1"] = fig["puff_query_1000_pts_s"] / fig["puff_query_1_pts_s"]
    write("sim", fig)


if __name__ == "__main__":
    main()
