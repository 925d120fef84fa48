"""Calibrate the log-distance range model on the simulator, as a user would on the bench:
a known source, the fingertip held at many known distances, a fit of
rssi = A - 10 n log10(sqrt(d^2 + d0^2)) with non-detections fitted as censored, and the
correlation time of its residuals (readings of a moving nose in a plume are far from
independent), measured along the seeker's exploration sweeps, the motion the estimator sees
(held points give 2-3x longer correlation). Writes oio_slam/data/calibration/<sensor>.toml.

    python scripts/calibrate_sim.py --sensor mox --seeds 8

Calibration seeds start at 500000, away from the trial seeds of `oio-slam bench`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from oio_slam.app.pipeline import Pipeline, build_pipeline
from oio_slam.config import TrialConfig, TrialSpec
from oio_slam.frontend import detected_residuals, fit_log_distance, residual_correlation_time
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.kinematics import ArmModel
from oio_slam.models.rssi import STILL_RADIUS_M, still_time_s
from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import SimWorld

SCENARIO = "default"
SETTLE_S = 4.0  # readings after this long still take the distance-dependent sigma [s]
OUT = Path(__file__).resolve().parent.parent / "oio_slam" / "data" / "calibration"


def pipeline(sensor: str, arm: ArmModel) -> Pipeline:
    """The trials' frontend and seeker (no estimator) with the uncalibrated range model: the
    rssi it reports is what the fit models."""
    config = TrialConfig(trial=TrialSpec(algo="isam2", sensor=sensor, scenario=SCENARIO))
    return build_pipeline(
        config, arm, estimator=None, with_policy=True, range_model=LogDistanceModel()
    )


def sweep(
    sensor: str,
    seed: int,
    n_points: int,
    hold_s: float,
    rng: np.random.Generator,
    min_distance_m: float = 0.04,
):
    """One calibration run: the nose is sent through random points around the known source
    (min_distance_m to 0.6 m away, log-uniform) at the trial's joint speeds, and every reading
    is paired with the true sensor-source distance at its time and the time the sensor had
    held still. Moving readings are kept on purpose: a seeking arm reads while moving, and the
    MOX rise/decay lag biases moving readings low; a still-arm calibration would not see that
    bias. Held readings (hold_s [s] at each point) are what the near-source sigma is learnt
    from."""
    sc = load_scenario(SCENARIO).with_sensor(sensor)
    arm = ArmModel.default()
    world = SimWorld(sc, seed, arm_model=arm)
    pipe = pipeline(sensor, arm)
    src = world.truth.target_m
    d_out, r_out, still_out = [], [], []
    hist_t: list[float] = []
    hist_p: list[np.ndarray] = []
    t = 0.0
    q = world.arm.read().q_rad
    # a few actions off-plume first, for the clean-air baseline
    for _ in range(3):
        t += 1.0
        world.clock.sleep_until(t)
        pipe.observe(world.nose.read())
    for _ in range(n_points):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        d = float(np.exp(rng.uniform(np.log(min_distance_m), np.log(0.6))))
        target = src + d * u
        target[2] = np.clip(target[2], 0.03, 0.45)
        ik = arm.ik(target, q, frame="nose")
        world.arm.command(ik.q_rad)
        held = 0.0
        for _ in range(40):
            t += 1.0
            world.clock.sleep_until(t)
            pos = world.true_positions()[1:]
            hist_t.append(t)
            hist_p.append(pos.copy())
            for o in pipe.observe(world.nose.read()):
                d_out.append(float(np.linalg.norm(pos[o.sensor_id] - src)))
                r_out.append(o.rssi)
                still_out.append(
                    still_time_s(hist_t, [h[o.sensor_id] for h in hist_p], STILL_RADIUS_M)
                )
            if world.arm.at_target:
                held += 1.0
                if held >= hold_s:
                    break
        q = world.arm.read().q_rad
    return np.array(d_out), np.array(r_out), np.array(still_out)


def sweep_like_a_trial(sensor: str, seed: int):
    """One calibration run with the trial's own motion: the seeker's exploration sweep (no
    estimator, so it never leaves the sweep) for the scenario's full time limit past a known
    source, every reading paired with its true sensor-source distance. The residuals'
    correlation time depends on how the nose moves through the plume: readings at a held
    point stay correlated while the plume meanders there (default MOX: 22.9 readings with held
    points, 5.7 along sweeps), so --tau-sweeps measures it on this motion."""
    from oio_slam.app.loop import Truth, run_trial
    from oio_slam.app.trial import loop_config

    sc = load_scenario(SCENARIO).with_sensor(sensor)
    arm = ArmModel.default()
    world = SimWorld(sc, seed, arm_model=arm)
    pipe = pipeline(sensor, arm)
    src = world.truth.target_m
    d_out, r_out, still_out = [], [], []
    hist_t: list[float] = []
    hist_p: list[np.ndarray] = []

    def observe(samples):
        obs = pipe.observe(samples)
        pos = world.true_positions()[1:]
        hist_t.append(world.t_s)
        hist_p.append(pos.copy())
        for o in obs:
            d_out.append(float(np.linalg.norm(pos[o.sensor_id] - src)))
            r_out.append(o.rssi)
            still_out.append(still_time_s(hist_t, [h[o.sensor_id] for h in hist_p], STILL_RADIUS_M))
        return obs

    cfg = loop_config(sc, success_radius_m=1e-3)
    try:
        run_trial(
            arm=world.arm,
            nose=world.nose,
            clock=world.clock,
            arm_model=arm,
            observe=observe,
            policy=pipe.policy,
            estimator=None,
            config=cfg,
            rng=np.random.default_rng(seed),
            truth=Truth(src, lambda: world.true_positions()[1:]),
        )
    finally:
        world.close()
    return np.array(d_out), np.array(r_out), np.array(still_out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--hold", type=float, default=2.0, help="seconds held at each point once there")
    ap.add_argument("--scenario", default="default", help="scenario name or TOML path")
    ap.add_argument(
        "--near-field",
        type=float,
        default=0.05,
        metavar="M",
        help="near-field radius d0 of the model, d -> sqrt(d^2 + d0^2) [m] (0: plain log-distance)",
    )
    ap.add_argument(
        "--min-distance",
        type=float,
        default=0.04,
        metavar="M",
        help="closest calibration point to the source [m] (with --near-sigma, 0.01: the "
        "residual sigma near the source is learnt from readings there)",
    )
    ap.add_argument(
        "--near-sigma",
        action="store_true",
        help="also fit the settled readings' sigma growth with distance (RssiModel.sigma_at) "
        "and the near-field radius, starting from --near-field; use with --hold 8 "
        "--min-distance 0.01. Measured overconfident in closed loop "
        "(docs/results/near-source-sigma.md): the packaged files fit one sigma",
    )
    ap.add_argument(
        "--detect-ppm",
        type=float,
        default=0.01,
        metavar="PPM",
        help="detection level above the floor: readings at or below it are fitted as "
        "non-detections (0: off)",
    )
    ap.add_argument(
        "--motion",
        choices=("points", "sweep", "both"),
        default="points",
        help="points (default): random held points around the source; "
        "sweep: the seeker's exploration sweep for a full trial; "
        "both: the two, each run its own sequence",
    )
    ap.add_argument(
        "--tau-sweeps",
        type=int,
        default=20,
        metavar="N",
        help="measure the residual correlation time on N exploration sweeps (the trials' motion) "
        "against the fitted model, instead of on the fit's own runs (0: keep the fit's)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where to write the fit (default: the package's calibration)",
    )
    args = ap.parse_args()
    global SCENARIO
    SCENARIO = args.scenario
    rng = np.random.default_rng(12345)
    ds, rs, runs, stills = [], [], [], []
    label = 0
    for s in range(args.seeds):
        if args.motion in ("points", "both"):
            d, r, st = sweep(
                args.sensor, 500_000 + s, args.points, args.hold, rng, args.min_distance
            )
            ds.append(d)
            rs.append(r)
            stills.append(st)
            runs.append(np.full(d.size, label))
            label += 1
        if args.motion in ("sweep", "both"):
            d, r, st = sweep_like_a_trial(args.sensor, 600_000 + s)
            ds.append(d)
            rs.append(r)
            stills.append(st)
            runs.append(np.full(d.size, label))
            label += 1
    d = np.concatenate(ds)
    r = np.concatenate(rs)
    fit = fit_log_distance(
        d,
        r,
        runs=np.concatenate(runs),
        near_field_m=args.near_field,
        detect_ppm=args.detect_ppm,
        heteroscedastic=args.near_sigma,
        fit_near_field=args.near_sigma,
        still_s=np.concatenate(stills),
        settle_s=SETTLE_S,
        still_radius_m=STILL_RADIUS_M,
    )
    if args.tau_sweeps > 0:
        model = fit.to_model()
        res, lab = [], []
        for k in range(args.tau_sweeps):
            dd, rr, st = sweep_like_a_trial(args.sensor, 600_000 + k)
            mask, r_k = detected_residuals(model, dd, rr, st)
            if model.heteroscedastic:
                r_k = r_k / np.asarray(model.sigma_at(dd[mask], st[mask]))
            res.append(r_k)
            lab.append(np.full(r_k.size, k))
        tau_sweep = residual_correlation_time(np.concatenate(res), np.concatenate(lab))
        print(
            f"  correlation time: {fit.correlation_readings:.1f} readings on the calibration runs, "
            f"{tau_sweep:.1f} on {args.tau_sweeps} exploration sweeps (kept)"
        )
        fit = dataclasses.replace(fit, correlation_readings=tau_sweep)
    print(
        f"{args.sensor}: {len(d)} readings, A = {fit.a_db:.2f} dB, n = {fit.n:.3f}, "
        f"sigma = {fit.sigma_db:.2f} dB (near the source {fit.sigma_near_db:.2f} dB, "
        f"length {fit.sigma_length_m:.3f} m; near field {fit.near_field_m:.3f} m), "
        f"{fit.n_censored} non-detections, "
        f"residual correlation time {fit.correlation_readings:.1f} readings "
        f"(effective sigma {fit.to_model().effective_sigma_db:.2f} dB)"
    )
    print(f"  cov(A, n) = {fit.cov.tolist()}")
    model = fit.to_model()
    still = np.concatenate(stills)
    censor = model.censor_db if fit.detect_ppm > 0 else -np.inf
    for lo, hi in ((0.0, 0.03), (0.03, 0.06), (0.06, 0.1), (0.1, 0.2), (0.2, 0.35), (0.35, 1.0)):
        m = (d >= lo) & (d < hi)
        if not m.any():
            continue
        det = m & (r > censor)
        parts = []
        for name, cls in (("moving", still < SETTLE_S), ("settled", still >= SETTLE_S)):
            k = det & cls
            if k.sum() > 1:
                res = r[k] - model.predict_rssi(d[k])
                s_model = float(np.mean(model.sigma_at(d[k], still[k])))
                parts.append(
                    f"{name} {k.sum()}: mean {res.mean():+.2f}, std {res.std():.2f} "
                    f"(model {s_model:.2f})"
                )
        print(
            f"  d in [{lo:.2f}, {hi:.2f}) m: {m.sum():4d} readings "
            f"({m.sum() - det.sum()} non-detections); detected residuals [dB] " + "; ".join(parts)
        )
    path = args.out or OUT / f"{args.sensor}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    scen = "" if args.scenario == "default" else f" --scenario {args.scenario}"
    scen += (
        f" --near-field {args.near_field} --detect-ppm {args.detect_ppm} --motion {args.motion}"
        f" --tau-sweeps {args.tau_sweeps} --min-distance {args.min_distance}"
        + (f" --hold {args.hold} --near-sigma" if args.near_sigma else "")
    )
    path.write_text(
        f"# written by scripts/calibrate_sim.py --sensor {args.sensor} --seeds {args.seeds}{scen}\n"
        + fit.to_toml()
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
