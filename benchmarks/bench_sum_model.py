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

The batch solver (oio_slam.estimation.batch_solver) under its two measurements,
BatchSolverConfig.measurement "one" and "sum", in two more sections; per source: found or not
(a landmark within --found-radius, matched one to one, nearest first), its position error
and NEES (3 dof: e^T P^-1 e with the landmark's marginal covariance):

* ``solver``: the synthetic trials (--trial five: the bench above; three: three sources
  0.28 m apart), full poses (a prior at every forward-kinematics pose, no odometry: the
  synthetic odometry is those poses' differences), one landmark per source started 3 cm
  and 2 dB off the truth, each reading on its nearest true source for "one";
* ``estimator``: BatchEstimator on the same trials with its own association (the landmark
  set it built), re-solved under each measurement ([estimator.batch] measurement);
* ``--logs LOG.mcap ...``: recorded trials (e.g. ``oio-slam run --scenario pair --task map
  --log ...``) replayed with the batch estimator under each measurement, scored against the
  log's true sources.

    .venv/bin/python benchmarks/bench_sum_model.py --sections solver,estimator \
        [--trial three] [--seeds 20] --logs pair_map_1.mcap distractors_map_1.mcap

The online EKF under each measurement (``[estimator.ekf] measurement``, "one": one filter per
landmark; "sum": the joint EKF of oio_slam.estimation.ekf_sum), no seeding:

* ``online``: the synthetic trial of each seed (--trial; arc5: arc_sources(5, 1.0), five
  sources 0.18 m apart at 1 dB) fed step by step to make_estimator("ekf") and, beside it,
  make_estimator("isam2") under ``[estimator.isam2] measurement`` "one" and "sum" (rows
  isam2/one, isam2/sum; --online picks the estimators), with the trial's estimator
  settings; each final bank scored per source as in ``solver`` (--found-radius), plus the
  landmarks it holds and the median and 99th percentile of its step time (the medians over
  the seeds in the summary); --scan-every 0 runs the summed EKF and iSAM2 without their scan
  for one more source (ekf.sum_scan_every = 0).

    .venv/bin/python benchmarks/bench_sum_model.py --sections online --trial arc5 \
        --seeds 5 --found-radius 0.05

The count (oio_slam.estimation.batch_count.select_count, ``[estimator.batch] count``):

* ``count``: summed synthetic problems with J = 1, 2, 3 sources (--counts; arc_sources at
  0.8 rad, the problem of ``solver``) started from the first source's landmark alone, and
  for J = 1 also from two landmarks 2 cm either side of the source (a split to undo); per
  problem the chosen count, OSPA (cut-off 0.2 m, order 2) and the solves it took;
* ``--logs`` (with ``--count``): each log replayed once with the batch estimator, its
  recording re-solved under "one" / fixed, "sum" / fixed and "sum" / bic, each bank scored
  like the mapping task (OSPA, cardinality error against every true source).

    .venv/bin/python benchmarks/bench_sum_model.py --sections count --seeds 10 --steps 150
    .venv/bin/python benchmarks/bench_sum_model.py --sections none --count \
        --logs pair_mox_*.mcap trio_mox_*.mcap

Writes out/bench/sum_model.json.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from _common import write

from oio_slam.estimation.summed import fit_sources
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    arc_sources,
    estimator_config_kwargs,
    make_trial,
    rssi_model,
    summed_batch_problem,
)

MEASUREMENTS = ("one", "sum")


def five_sources(n_steps: int) -> SyntheticTrialConfig:
    phis = np.linspace(-1.0, 1.0, 5)
    return SyntheticTrialConfig(
        n_steps=n_steps,
        rssi_sigma_db=2.0,
        sources_m=tuple((0.36 * math.cos(p), 0.36 * math.sin(p), 0.12) for p in phis),
        strengths_db=tuple(-10.0 - j for j in range(5)),
    )


def three_sources(n_steps: int) -> SyntheticTrialConfig:
    """Three sources 0.28 m apart (:func:`oio_slam.estimation.synthetic.arc_sources`): a
    problem whose summed fit is near-Gaussian (tests/estimation/test_batch_sum.py checks its
    NEES)."""
    return arc_sources(3, 0.8, n_steps=n_steps)


def arc_five_sources(n_steps: int) -> SyntheticTrialConfig:
    """Five sources 0.18 m apart inside the sweep, 1 dB readings
    (:func:`oio_slam.estimation.synthetic.arc_sources`)."""
    return arc_sources(5, 1.0, n_steps=n_steps)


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


def score(
    sources_m: np.ndarray, positions_m: np.ndarray, covariances_m2: np.ndarray, radius_m: float
) -> dict:
    """Per true source (K, 3) [m]: the landmark (positions (J, 3), covariances (J, 3, 3))
    matched to it one to one, nearest pairs first, if within radius_m [m]; its error [m] and
    NEES (3 dof). Also the landmarks left unmatched."""
    k, j = len(sources_m), len(positions_m)
    d = (
        np.linalg.norm(sources_m[:, None, :] - positions_m[None, :, :], axis=2)
        if j
        else np.zeros((k, 0))
    )
    match: dict[int, int] = {}
    for flat in np.argsort(d, axis=None):
        s, q = np.unravel_index(int(flat), d.shape)
        if d[s, q] > radius_m:
            break
        if s not in match and q not in match.values():
            match[int(s)] = int(q)
    rows = []
    for s in range(k):
        q = match.get(s)
        if q is None:
            rows.append({"found": False, "error_m": None, "nees": None})
            continue
        e = positions_m[q] - sources_m[s]
        cov = covariances_m2[q]
        nees = float(e @ np.linalg.solve(cov, e)) if np.all(np.isfinite(cov)) else None
        rows.append({"found": True, "error_m": float(np.linalg.norm(e)), "nees": nees})
    return {"sources": rows, "n_landmarks": j, "n_unmatched": j - len(match)}


def run_solver(tc: SyntheticTrialConfig, seed: int, radius_m: float) -> dict:
    from oio_slam.estimation.batch_solver import BatchSolverConfig, solve

    prob, src = summed_batch_problem(tc, seed)
    out: dict = {"seed": seed}
    for m in MEASUREMENTS:
        sol = solve(prob, BatchSolverConfig(measurement=m))
        out[m] = score(src, sol.landmarks_m, sol.landmark_covariances_m2, radius_m)
    return out


def _bank_score(bank, sources_m: np.ndarray, radius_m: float) -> dict:
    pos = np.array([lm.position_m for lm in bank.landmarks]).reshape(-1, 3)
    cov = np.array([lm.covariance_m2 for lm in bank.landmarks]).reshape(-1, 3, 3)
    return score(sources_m, pos, cov, radius_m)


def run_estimator(tc: SyntheticTrialConfig, seed: int, radius_m: float) -> dict:
    import dataclasses

    from oio_slam.estimation import BatchEstimator, EstimatorConfig

    trial = make_trial(tc, np.random.default_rng(seed))
    cfg = EstimatorConfig(**estimator_config_kwargs(tc))
    est = BatchEstimator(cfg)
    for s in trial.steps:
        est.add_step(s)
    out: dict = {"seed": seed}
    for m in MEASUREMENTS:
        b = BatchEstimator.from_recording(
            est.recording, dataclasses.replace(cfg.batch, measurement=m)
        )
        out[m] = _bank_score(b.bank(), trial.sources_m, radius_m)
    return out


#: the online section's estimators and measurements (the EKF's keep their old names)
ONLINE = {"one": ("ekf", "one"), "sum": ("ekf", "sum")}
ONLINE.update({f"isam2/{m}": ("isam2", m) for m in MEASUREMENTS})


def run_online(
    tc: SyntheticTrialConfig,
    seed: int,
    radius_m: float,
    keys: tuple[str, ...] = tuple(ONLINE),
    scan_every: int | None = None,
) -> dict:
    """The online estimators of keys (ONLINE: the EKF and the iSAM2, each under each
    measurement) on the trial of seed, scored at the end, with the median and 99th
    percentile of their step times; scan_every: ekf.sum_scan_every of the summed EKF and the
    summed iSAM2 (None: the config's)."""
    import dataclasses
    import time

    from oio_slam.estimation import EstimatorConfig, Isam2Config, make_estimator

    trial = make_trial(tc, np.random.default_rng(seed))
    out: dict = {"seed": seed}
    for key in keys:
        name, m = ONLINE[key]
        kw = estimator_config_kwargs(tc)
        cfg = EstimatorConfig(**kw)
        scan = cfg.ekf.sum_scan_every if scan_every is None else scan_every
        cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, sum_scan_every=scan))
        if name == "ekf":
            cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, measurement=m))
        else:
            isam2 = kw.get("isam2", Isam2Config())
            cfg = dataclasses.replace(cfg, isam2=dataclasses.replace(isam2, measurement=m))
        est = make_estimator(name, cfg)
        step_s = []
        for s in trial.steps:
            t0 = time.perf_counter()
            est.add_step(s)
            step_s.append(time.perf_counter() - t0)
        out[key] = _bank_score(est.bank(), trial.sources_m, radius_m)
        out[key]["step_ms_median"] = 1e3 * float(np.median(step_s))
        out[key]["step_ms_p99"] = 1e3 * float(np.percentile(step_s, 99))
    return out


COUNT_CONFIGS = (("one", "fixed"), ("sum", "fixed"), ("sum", "bic"))


def _ospa(sources_m: np.ndarray, positions_m: np.ndarray) -> dict:
    from oio_slam.eval.ospa import ospa

    r = ospa(np.asarray(positions_m, dtype=float).reshape(-1, 3), sources_m)
    return {
        "ospa_m": r.distance_m,
        "cardinality_error": r.cardinality_error,
        "n_landmarks": len(positions_m),
    }


def run_count(n_sources: int, seed: int, n_steps: int, split: bool) -> dict:
    """One summed synthetic problem with n_sources, the count chosen from the first source's
    landmark (split: two landmarks 2 cm either side of it, n_sources = 1 only)."""
    import dataclasses

    from oio_slam.estimation.batch_count import keep_landmarks, select_count, with_landmarks

    prob, src = summed_batch_problem(arc_sources(n_sources, 0.8, n_steps=n_steps), seed)
    start = keep_landmarks(prob, [0])
    if split:
        off = np.array([[0.0, 0.02, 0.0], [0.0, -0.02, 0.0]])
        pri = start.landmark_priors
        two = dataclasses.replace(
            pri,
            position_m=src[0] + off,
            position_sigma_m=np.repeat(pri.position_sigma_m, 2),
            strength_db=np.repeat(pri.strength_db, 2) - 3.0,
            strength_sigma_db=np.repeat(pri.strength_sigma_db, 2),
        )
        start = with_landmarks(start, src[0] + off, two.strength_db, two)
    sel = select_count(start)
    sol = sel.best.solution
    return {
        "sources": n_sources,
        "seed": seed,
        "start": "split" if split else "first",
        "chosen": len(sol.landmarks_m),
        "moves": [f.move for f in sel.path],
        "n_solves": sel.n_solves,
        **_ospa(src, sol.landmarks_m),
    }


def summarise_count(rows: list[dict]) -> dict:
    """Per (sources, start): problems, count right, OSPA median [m]."""
    out: dict = {}
    for r in rows:
        out.setdefault(f"{r['sources']}/{r['start']}", []).append(r)
    return {
        key: {
            "problems": len(g),
            "count_right": sum(r["chosen"] == r["sources"] for r in g),
            "chosen": [r["chosen"] for r in g],
            "ospa_median_m": float(np.median([r["ospa_m"] for r in g])),
        }
        for key, g in out.items()
    }


def critical_penalty(selection) -> float | None:
    """The smallest count penalty at which a CountSelection's best two-source fit would not
    beat its best one-source fit (None when there is no selection or it holds no fit of
    either count): N_eff
    ln(C(1) / C(2)) / (4 ln N_eff), the likelihood-ratio statistic in units of the BIC
    penalty."""
    from oio_slam.estimation.batch_count import effective_readings

    if selection is None:  # no landmark formed: nothing was counted
        return None
    cost: dict[int, float] = {}
    for f in selection.path:
        cost[f.n_sources] = min(cost.get(f.n_sources, math.inf), f.data_cost)
    if 1 not in cost or 2 not in cost:
        return None
    n_eff = effective_readings(selection.best.problem)
    return n_eff * math.log(cost[1] / cost[2]) / (4.0 * math.log(n_eff))


def run_log_counts(path: str, penalty: float) -> dict:
    """A log replayed once with the batch estimator, its recording re-solved per
    COUNT_CONFIGS (bic at count_penalty = penalty), each bank scored like the mapping task;
    and the log's critical penalty (:func:`critical_penalty` of a search that takes every
    move, penalty 0.01, at most 3 sources)."""
    from typing import cast

    from oio_slam.app.replay import replay
    from oio_slam.estimation import BatchConfig, BatchEstimator
    from oio_slam.io import TrialLogReader

    reader = TrialLogReader(path)
    if not reader.has_truth:
        raise SystemExit(f"{path} holds no ground truth; record it with oio-slam run")
    sources = np.asarray(reader.truth.sources_m, dtype=float)
    res = replay(reader, "batch")
    out: dict = {"log": path, "scenario": (reader.config or {}).get("scenario")}
    for m, c in COUNT_CONFIGS:
        est = cast("BatchEstimator", res.estimator).with_batch(
            BatchConfig(measurement=m, count=c, count_penalty=penalty)
        )
        pos = np.array([lm.position_m for lm in est.bank().landmarks]).reshape(-1, 3)
        row = _ospa(sources, pos)
        if est.count_selection is not None:
            row["moves"] = [f.move for f in est.count_selection.path]
        out[f"{m}/{c}"] = row
    loose = cast("BatchEstimator", res.estimator).with_batch(
        BatchConfig(measurement="sum", count="bic", count_penalty=0.01, count_max_sources=3)
    )
    loose.bank()
    out["critical_penalty"] = critical_penalty(loose.count_selection)
    return out


def summarise_log_counts(rows: list[dict]) -> dict:
    """Per scenario and configuration: logs, cardinality right, OSPA median [m]."""
    out: dict = {}
    for sc in sorted({str(r["scenario"]) for r in rows}):
        g = [r for r in rows if str(r["scenario"]) == sc]
        out[sc] = {
            f"{m}/{c}": {
                "logs": len(g),
                "cardinality_right": sum(r[f"{m}/{c}"]["cardinality_error"] == 0 for r in g),
                "ospa_median_m": float(np.median([r[f"{m}/{c}"]["ospa_m"] for r in g])),
                "landmarks": [r[f"{m}/{c}"]["n_landmarks"] for r in g],
            }
            for m, c in COUNT_CONFIGS
        }
        crit = [r["critical_penalty"] for r in g if r["critical_penalty"] is not None]
        out[sc]["critical_penalty"] = sorted(round(x, 3) for x in crit)
    return out


def run_log(path: str, radius_m: float) -> dict:
    from oio_slam.app.replay import replay
    from oio_slam.config import TrialConfig
    from oio_slam.io import TrialLogReader

    out: dict = {"log": path}
    for m in MEASUREMENTS:
        reader = TrialLogReader(path)
        if not reader.has_truth:
            raise SystemExit(f"{path} holds no ground truth; record it with oio-slam run")
        stages = TrialConfig(estimator={"batch": {"measurement": m}})
        res = replay(reader, "batch", stages=stages)
        out[m] = _bank_score(res.banks[-1], np.asarray(reader.truth.sources_m), radius_m)
    return out


def summarise(rows: list[dict], keys: tuple[str, ...] = MEASUREMENTS) -> dict:
    """Per measurement (keys): sources found / total, median and max error [m] and mean NEES
    of the found ones, landmarks left unmatched; the step times' medians over the rows when
    they have them."""
    out = {}
    for m in keys:
        src = [s for r in rows for s in r[m]["sources"]]
        found = [s for s in src if s["found"]]
        err = [s["error_m"] for s in found]
        nees = [s["nees"] for s in found if s["nees"] is not None]
        out[m] = {
            "found": len(found),
            "sources": len(src),
            "error_median_m": float(np.median(err)) if err else None,
            "error_max_m": float(np.max(err)) if err else None,
            "nees_mean": float(np.mean(nees)) if nees else None,
            "nees_median": float(np.median(nees)) if nees else None,
            "unmatched_landmarks": int(sum(r[m]["n_unmatched"] for r in rows)),
            "landmarks": [r[m]["n_landmarks"] for r in rows],
        }
        for t in ("step_ms_median", "step_ms_p99"):
            if all(t in r[m] for r in rows):
                out[m][t] = float(np.median([r[m][t] for r in rows]))
    return out


def _print_rows(
    name: str, rows: list[dict], key: str, keys: tuple[str, ...] = MEASUREMENTS
) -> None:
    for r in rows:
        cells = []
        for m in keys:
            parts = [
                f"{s['error_m']:.3f}/{s['nees']:.1f}"
                if s["found"] and s["nees"] is not None
                else (f"{s['error_m']:.3f}/-" if s["found"] else "miss")
                for s in r[m]["sources"]
            ]
            cells.append(f"{m}: [{', '.join(parts)}] +{r[m]['n_unmatched']}")
        print(f"{name} {r[key]}: " + "  ".join(cells))
    print(f"{name} summary: {summarise(rows, keys)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument(
        "--sections",
        default="fit",
        help="comma-separated: fit (the scipy comparison), solver, estimator, online, count, "
        "none (default fit)",
    )
    ap.add_argument(
        "--counts", default="1,2,3", help="count section: source counts (default 1,2,3)"
    )
    ap.add_argument(
        "--count",
        action="store_true",
        help="--logs: compare the count configurations (one/fixed, sum/fixed, sum/bic)",
    )
    ap.add_argument(
        "--count-penalty",
        type=float,
        default=1.0,
        help="--count: the bic configuration's count_penalty (default 1, plain BIC)",
    )
    ap.add_argument(
        "--online",
        default="ekf,isam2",
        help="online section: comma-separated estimators, ekf and/or isam2 (default both)",
    )
    ap.add_argument(
        "--scan-every",
        type=int,
        default=None,
        help="online section: ekf.sum_scan_every of the summed EKF and iSAM2 (0: no scan; "
        "default the config's, 10)",
    )
    ap.add_argument("--logs", nargs="*", default=[], help="trial logs to replay (MCAP)")
    ap.add_argument("--found-radius", type=float, default=0.10, help="[m] (default 0.10)")
    ap.add_argument(
        "--trial",
        choices=("five", "three", "arc5"),
        default="five",
        help="synthetic sources: five (the 5-source bench, default), three (0.28 m apart) or "
        "arc5 (arc_sources(5, 1.0): five 0.18 m apart at 1 dB, inside the sweep)",
    )
    args = ap.parse_args()
    sections = {x.strip() for x in args.sections.split(",") if x.strip()}
    unknown = sections - {"fit", "solver", "estimator", "online", "count", "none"}
    if unknown:
        ap.error(f"unknown sections {sorted(unknown)}")
    trials = {"five": five_sources, "three": three_sources, "arc5": arc_five_sources}
    tc = trials[args.trial](args.steps)
    figures: dict = {"trial": args.trial, "steps": args.steps, "found_radius_m": args.found_radius}
    if "fit" in sections:
        rows = [run_seed(tc, seed) for seed in range(args.seeds)]
        for r in rows:
            print(
                f"seed {r['seed']}: position RMSE sum {r['sum']['position_rmse_m']:.4f} m, "
                f"one {r['one']['position_rmse_m']:.4f} m; strength RMSE sum "
                f"{r['sum']['strength_rmse_db']:.2f} dB, one {r['one']['strength_rmse_db']:.2f} dB"
            )
        keys = ("position_rmse_m", "strength_rmse_db", "strength_bias_db", "cost_per_reading")
        med = {
            m: {k: float(np.median([r[m][k] for r in rows])) for k in keys} for m in ("sum", "one")
        }
        print(f"median: {med}")
        figures.update({"trials": rows, "median": med})
    for name, fn in (("solver", run_solver), ("estimator", run_estimator)):
        if name in sections:
            rows = [fn(tc, seed, args.found_radius) for seed in range(args.seeds)]
            _print_rows(name, rows, "seed")
            figures[name] = {"trials": rows, "summary": summarise(rows)}
    if "online" in sections:
        keys = tuple(k for k in ONLINE if ONLINE[k][0] in args.online.split(","))
        rows = [
            run_online(tc, seed, args.found_radius, keys, args.scan_every)
            for seed in range(args.seeds)
        ]
        _print_rows("online", rows, "seed", keys)
        figures["online"] = {"trials": rows, "summary": summarise(rows, keys)}
    if "count" in sections:
        rows = []
        for j in (int(x) for x in args.counts.split(",") if x.strip()):
            for seed in range(args.seeds):
                for split in (False, True) if j == 1 else (False,):
                    r = run_count(j, seed, args.steps, split)
                    print(
                        f"count J={j} seed {seed} {r['start']}: chose {r['chosen']}, OSPA "
                        f"{r['ospa_m']:.3f} m, {r['n_solves']} solves, {r['moves']}"
                    )
                    rows.append(r)
        figures["count"] = {"trials": rows, "summary": summarise_count(rows)}
        print(f"count summary: {figures['count']['summary']}")
    if args.logs and args.count:
        rows = []
        for p in args.logs:
            r = run_log_counts(p, args.count_penalty)
            print(
                f"log {p}: "
                + "  ".join(
                    f"{m}/{c} J {r[f'{m}/{c}']['n_landmarks']} OSPA {r[f'{m}/{c}']['ospa_m']:.3f}"
                    for m, c in COUNT_CONFIGS
                )
                + f"  critical penalty {r['critical_penalty']}"
            )
            rows.append(r)
        figures["log_counts"] = {"trials": rows, "summary": summarise_log_counts(rows)}
        print(f"log count summary: {figures['log_counts']['summary']}")
    elif args.logs:
        rows = [run_log(p, args.found_radius) for p in args.logs]
        _print_rows("log", rows, "log")
        figures["logs"] = {"trials": rows, "summary": summarise(rows)}
    write("sum_model", figures)


if __name__ == "__main__":
    main()
