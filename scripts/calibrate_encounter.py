"""Calibrate the infotaxis encounter-rate model on the simulator: a known source, the nose sent
through random points around it (0.03-0.6 m away, held a few seconds each, at the trial's
joint speeds), every sensing action's hit or miss (bout onsets of ``Observation.bout``, as
``infotaxis.EncounterDetector`` makes them, from the trial's frontend with the bout detector
infotaxis trials use, ``infotaxis.BOUT_METHOD``) paired with the true sensor position
relative to the source, and a maximum-likelihood fit of the Poisson hit model of
oio_slam.control.infotaxis (strength R a, diffusivity D and
background rate; the wind V is the scenario's mean wind and the lifetime tau its puff age
limit, see :func:`fit`) to those flags. Writes
oio_slam/data/calibration/encounter_<sensor>.toml.

    python scripts/calibrate_encounter.py --sensor mox --seeds 6

Calibration seeds start at 700000, away from the trial seeds of `oio-slam bench`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

from oio_slam.control.infotaxis import BOUT_METHOD, EncounterDetector, EncounterModel
from oio_slam.frontend import Frontend
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld
from oio_slam.trial import frontend_config

OUT = Path(__file__).resolve().parent.parent / "oio_slam" / "data" / "calibration"
NEAR_M = 0.02
MAX_DISTANCE_M = 0.6


def collect(
    sensor: str, scenario: str, seed: int, n_points: int, hold_s: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) sensor-minus-source positions [m] and (N,) bout flags of one calibration run."""
    sc = load_scenario(scenario).with_sensor(sensor)
    arm = ArmModel.default()
    world = SimWorld(sc, seed, arm_model=arm)
    fe = Frontend(dataclasses.replace(frontend_config(sensor, scenario), bout_method=BOUT_METHOD))
    src = world.truth.target_m
    rel, hits = [], []
    encounters = EncounterDetector()
    t = 0.0
    q = world.arm.read().q_rad
    try:
        for _ in range(n_points):
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            d = float(np.exp(rng.uniform(math.log(0.03), math.log(MAX_DISTANCE_M))))
            target = src + d * u
            target[2] = np.clip(target[2], 0.03, 0.45)
            world.arm.command(arm.ik(target, q, frame="nose").q_rad)
            held = 0.0
            for _ in range(30):
                t += sc.nose.sensing_period_s
                world.clock.sleep_until(t)
                pos = world.true_positions()[1:]
                for o in fe.feed_many(world.nose.read()) + fe.flush():
                    hit = encounters.update(o.sensor_id, bool(o.bout)) if o.warm else None
                    if hit is not None:
                        rel.append(pos[o.sensor_id] - src)
                        hits.append(hit)
                if world.arm.at_target:
                    held += sc.nose.sensing_period_s
                    if held >= hold_s:
                        break
            q = world.arm.read().q_rad
    finally:
        world.close()
    return np.array(rel).reshape(-1, 3), np.array(hits, dtype=bool)


def model_of(theta: np.ndarray, dt_s: float, lifetime_s: float, wind: np.ndarray) -> EncounterModel:
    """theta: log R a, log D, log background."""
    return EncounterModel(
        strength_m_hz=math.exp(theta[0]),
        diffusivity_m2_s=math.exp(theta[1]),
        lifetime_s=lifetime_s,
        wind_mps=tuple(float(x) for x in wind),
        near_m=NEAR_M,
        background_hz=math.exp(theta[2]),
        dt_s=dt_s,
    )


def neg_log_likelihood(
    theta: np.ndarray,
    rel: np.ndarray,
    hits: np.ndarray,
    dt_s: float,
    lifetime_s: float,
    wind: np.ndarray,
) -> float:
    if not np.all(np.isfinite(theta)) or np.any(np.abs(theta) > 30):
        return 1e12
    m = model_of(theta, dt_s, lifetime_s, wind)
    rate = m.rate_hz(rel, np.zeros((1, 3)))[:, 0] * dt_s
    if not np.all(np.isfinite(rate)):
        return 1e12
    ll = np.where(hits, np.log(np.maximum(-np.expm1(-rate), 1e-300)), -rate)
    return float(-ll.sum())


def fit(
    rel: np.ndarray, hits: np.ndarray, dt_s: float, wind0: np.ndarray, lifetime_s: float
) -> tuple[EncounterModel, float]:
    """Maximum likelihood from a few starts (Nelder-Mead); (model, negative log-likelihood).
    Hits identify only V / (2 D) and lambda (the likelihood is flat along D, |V| -> infinity at
    a fixed ratio, and runs off to tau -> infinity), so the wind is the scenario's mean wind
    (a user measures it) and the lifetime the puffs' age limit; R a, D and the background
    are fitted."""
    from scipy.optimize import minimize

    base = max(hits.mean(), 1e-3)
    best = None
    for d0 in (1e-3, 1e-2, 1e-4):
        x0 = np.array([math.log(0.05), math.log(d0), math.log(0.2 * base)])
        res = minimize(
            neg_log_likelihood,
            x0,
            args=(rel, hits, dt_s, lifetime_s, wind0),
            method="Nelder-Mead",
            options={"maxiter": 6000, "maxfev": 6000, "xatol": 1e-4, "fatol": 1e-4},
        )
        if best is None or res.fun < best.fun:
            best = res
    return model_of(best.x, dt_s, lifetime_s, wind0), float(best.fun)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    ap.add_argument("--scenario", default="default", help="scenario name or TOML path")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--points", type=int, default=25)
    ap.add_argument("--hold", type=float, default=3.0, help="dwell at each point [s]")
    ap.add_argument("--out", type=Path, default=None, help="where to write the fit")
    args = ap.parse_args()
    rng = np.random.default_rng(2007)
    rels, hits = [], []
    for s in range(args.seeds):
        r, h = collect(args.sensor, args.scenario, 700_000 + s, args.points, args.hold, rng)
        rels.append(r)
        hits.append(h)
    rel = np.concatenate(rels)
    hit = np.concatenate(hits)
    sc = load_scenario(args.scenario)
    wind0 = np.asarray(sc.puff.wind_mps if sc.plume_model == "puff" else sc.steady.wind_mps, float)
    model, nll = fit(rel, hit, sc.nose.sensing_period_s, wind0, sc.puff.max_age_s)
    d = np.linalg.norm(rel, axis=1)
    print(f"{args.sensor}: {hit.size} actions, {int(hit.sum())} hits; fit -log L = {nll:.1f}")
    print(
        f"  R a = {model.strength_m_hz:.4g} m/s, D = {model.diffusivity_m2_s:.4g} m^2/s, "
        f"tau = {model.lifetime_s:.4g} s, V = {model.wind_mps}, background "
        f"{model.background_hz:.4g} /s, lambda = {model.correlation_length_m:.3f} m"
    )
    pred = model.hit_probability(rel, np.zeros((1, 3)))[:, 0]
    for lo, hi in ((0.0, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, 1.0)):
        m = (d >= lo) & (d < hi)
        if m.any():
            print(
                f"  d in [{lo:.2f}, {hi:.2f}) m: {m.sum():4d} actions, "
                f"hit rate {hit[m].mean():.3f}, "
                f"model {pred[m].mean():.3f}"
            )
    path = args.out or OUT / f"encounter_{args.sensor}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    scen = "" if args.scenario == "default" else f" --scenario {args.scenario}"
    path.write_text(
        f"# written by scripts/calibrate_encounter.py --sensor {args.sensor} --seeds "
        f"{args.seeds} --points {args.points} --hold {args.hold}{scen}\n"
        f"# {hit.size} sensing actions, {int(hit.sum())} bouts\n" + model.to_toml()
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
