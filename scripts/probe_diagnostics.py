#!/usr/bin/env python
"""Diagnostics of the active seeker's probe phase (docs/results/probes.md).

record: one simulated trial whose probe pattern is centred on the true source (or on a point
``--offset`` metres from it in a horizontal direction drawn from the seed), not on the
estimator's landmark: the seeker is handed a stand-in best landmark there (sigma 5 cm, never
declarable), so the probe phase runs for the whole trial, while the estimator runs as usual and
its own bank is logged and scored. It tells what settled readings at known distances from the
source do to the ideal posterior (scripts/ideal_posterior.py) and to the estimators, apart
from how well the seeker finds the landmark. The trial TOML must turn the probe on
([policy] probe = true).

    python scripts/probe_diagnostics.py record --config TRIAL.toml --scenario stillair \\
        --seed 0 --offset 0.05 --log OUT/s0.mcap --json OUT/s0.json

score: for each log, the readings whose sensor had settled (still_s >= 4 s, lag 2 actions)
in all and within 6 cm of the true source, then the log replayed through the EKF with
re-weighting off and on (EkfConfig.reweight_settled): the final best landmark's error, sigma
and NEES, and the first time it would have been declarable (95 % ellipsoid within 10 cm) and
whether it then lay within 10 cm of the source.

    python scripts/probe_diagnostics.py score --range-calibration CAL.toml LOGS/*.mcap

geometry: one markdown table of probe patterns from ``scripts/two_sensor.py check --json``
files of record logs, one line per log group and posterior variant. A log's group is its file
stem without the trailing ``_sN`` (seed), so name the logs GROUP_sN.mcap. Per line: the median
peak error, the median mass within 10 cm of the peak, how many logs hold the truth in the 90 %
region, the median 90 % region's volume, how often the declaration rule (mass within 10 cm of
the peak >= 0.95) fired and was right, all at --time; and from the logs themselves (--logs) the
pattern's timing (:func:`probe_timing`): the median hold after the first, when the first hold
(which holds the move from the start pose too) ended, the median number of holds and of
distinct points held, and the range of the latter. --pooled adds one line per posterior
variant over all the groups (group "all").

    python scripts/probe_diagnostics.py geometry CHECK.json... --logs LOGS/*.mcap --time 60 \\
        [--pooled]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

#: the stand-in landmark's sigma [m]: inside the probe's start sigma, never declarable
STAND_IN_SIGMA_M = 0.05
LAG_STEPS = 2
NEAR_M = 0.06


def record(args: argparse.Namespace) -> None:
    from oio_slam.app.pipeline import build_arm_model, load_trial_config
    from oio_slam.app.recorder import TrialRecorder
    from oio_slam.app.trial import sim_trial
    from oio_slam.types import Landmark, LandmarkBank

    overrides = {"algo": args.algo, "scenario": args.scenario, "seed": args.seed, "sensor": "mox"}
    config = load_trial_config(args.config, **overrides)
    if not dict(config.policy).get("probe", False):
        raise SystemExit(f"{args.config}: set [policy] probe = true")
    spec = config.trial
    arm_model = build_arm_model(config)
    recorder = TrialRecorder(
        log_path=Path(args.log),
        spec=spec,
        arm_model=arm_model,
        arm_table=config.arm,
        metadata={"range_calibration": spec.range_calibration},
    )
    az = np.random.default_rng(args.seed + 1000).uniform(0.0, 2.0 * np.pi)
    offset = args.offset * np.array([np.cos(az), np.sin(az), 0.0])
    centre: dict[str, np.ndarray] = {}

    def on_world(world) -> None:
        recorder.on_world(world)
        centre["m"] = np.asarray(world.truth.target_m, float) + offset

    def on_pipeline(pipe) -> None:
        policy_act = pipe.policy.act

        def act(inp):
            lm = Landmark(
                j=10**6,
                position_m=centre["m"].copy(),
                covariance_m2=np.eye(3) * STAND_IN_SIGMA_M**2,
                source_strength=float(pipe.range_model.a_db),
                n_observations=1,
            )
            return policy_act(replace(inp, bank=LandmarkBank(inp.t_s, (lm,))))

        pipe.policy.act = act

    summary = sim_trial(
        config,
        on_step=recorder.on_step,
        on_world=on_world,
        on_pipeline=on_pipeline,
        arm_model=arm_model,
    ).to_dict()
    recorder.finish(summary)
    Path(args.json).write_text(json.dumps(summary, indent=1))
    print(
        f"seed {args.seed}: landmark error {summary['landmark_error_m']}, "
        f"sigma {summary['landmark_sigma_m']}, final distance {summary['final_distance_m']:.3f}"
    )


def _settled_counts(path: str) -> tuple[int, int]:
    from oio_slam.app.ideal_posterior import read_trial, still_times

    tr = read_trial(path)
    st = still_times(tr)
    k = tr.obs_action
    pos = tr.sensors_m[np.maximum(k - LAG_STEPS, 0), tr.obs_sensor]
    near = np.linalg.norm(pos - tr.source_m, axis=1) < NEAR_M
    settled = st[k, tr.obs_sensor] >= 4.0
    return int(settled.sum()), int((settled & near).sum())


def _replay_scores(path: str, calibration: str | None, stages) -> dict:
    from oio_slam.app.replay import replay
    from oio_slam.control.active import ellipsoid_radius_m
    from oio_slam.io.log.reader import TrialLogReader

    with TrialLogReader(path) as r:
        src = np.asarray(r.truth.sources_m, float)[0]
        res = replay(r, "ekf", range_calibration=calibration, stages=stages)
    out: dict = {"declarable_s": None, "declarable_right": None}
    for b in res.banks:
        lm = b.best()
        if lm is not None and ellipsoid_radius_m(lm.covariance_m2) <= 0.10:
            out["declarable_s"] = float(b.t_s)
            out["declarable_right"] = bool(np.linalg.norm(lm.position_m - src) <= 0.10)
            break
    lm = res.banks[-1].best() if res.banks else None
    if lm is None:
        return {**out, "error_m": None, "sigma_m": None, "nees": None}
    e = lm.position_m - src
    nees = float(e @ np.linalg.solve(lm.covariance_m2, e))
    return {**out, "error_m": float(np.linalg.norm(e)), "sigma_m": float(lm.sigma_m), "nees": nees}


def score(args: argparse.Namespace) -> None:
    from oio_slam.config import TrialConfig

    stages = {
        "off": None,
        "on": TrialConfig(estimator={"ekf": {"reweight_settled": True}}),
    }
    rows = []
    for path in args.logs:
        n_settled, n_near = _settled_counts(path)
        row = {"log": path, "settled": n_settled, "settled_near": n_near}
        for name, st in stages.items():
            row[name] = _replay_scores(path, args.range_calibration, st)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(
        f"{'reweight':8} {'n':>3} {'settled':>8} {'near':>5} {'err m':>6} {'sigma m':>7} "
        f"{'NEES':>6} {'decl':>4} {'right':>5}"
    )
    for name in stages:
        ok = [r[name] for r in rows if r[name]["error_m"] is not None]
        decl = [r[name] for r in rows if r[name]["declarable_s"] is not None]
        print(
            f"{name:8} {len(rows):3d} {sum(r['settled'] for r in rows):8d} "
            f"{sum(r['settled_near'] for r in rows):5d} "
            f"{np.median([o['error_m'] for o in ok]):6.3f} "
            f"{np.median([o['sigma_m'] for o in ok]):7.3f} {np.mean([o['nees'] for o in ok]):6.2f} "
            f"{len(decl):4d} {sum(d['declarable_right'] for d in decl):5d}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def _group(stem: str) -> str:
    """A log's group: its file stem without the trailing _sN (seed)."""
    head, _, tail = stem.rpartition("_s")
    return head if head and tail.isdigit() else stem


def probe_timing(path: str) -> dict:
    """The probe pattern's timing in one log, from its commands' notes ("probe landmark J
    point I: ..."): the holds, as runs of commands at one point; n_holds; hold_s, the median
    length of a hold after the first [s] (last - first command time + one sensing period; the
    first hold also holds the move from the start pose); first_hold_end_s, when the first hold
    ended [s]; n_points, the distinct points held (the others were out of reach or clipped by
    the workspace)."""
    import re

    from oio_slam.io.log.reader import TrialLogReader

    with TrialLogReader(path) as r:
        cmds = [c for c in r.commands() if c.phase == "probe"]
    holds: list[list[float]] = []
    for c in cmds:
        m = re.search(r"point (\d+):", c.note)
        if m is None:
            continue
        i = int(m.group(1))
        if holds and holds[-1][0] == i and c.t_s - holds[-1][2] < 1.5:
            holds[-1][2] = c.t_s
        else:
            holds.append([i, c.t_s, c.t_s])
    period = float(np.median(np.diff([c.t_s for c in cmds]))) if len(cmds) > 1 else 1.0
    later = [h[2] - h[1] + period for h in holds[1:]]
    return {
        "n_probe_actions": len(cmds),
        "n_holds": len(holds),
        "hold_s": float(np.median(later)) if later else None,
        "first_hold_end_s": holds[0][2] + period if holds else None,
        "n_points": len({h[0] for h in holds}),
    }


def geometry(args: argparse.Namespace) -> None:
    t = f"{args.time:g}"
    rows = []
    for p in args.results:
        rows += json.loads(Path(p).read_text())["rows"]
    timing: dict[str, list[dict]] = {}
    for p in args.logs or []:
        timing.setdefault(_group(Path(p).stem), []).append(probe_timing(p))
    keys = sorted({(_group(r["log"]), r["variant"]) for r in rows})
    if args.pooled:
        keys += [("all", v) for v in sorted({r["variant"] for r in rows})]
    print(
        "| logs | posterior | n | peak error m (median) | mass within 10 cm (median) | "
        "truth in 90 % | 90 % region L (median) | rule fired / right | hold s | "
        "first hold ends s | holds / points held (range of points) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for group, variant in keys:
        sel = [r for r in rows if group in ("all", _group(r["log"])) and r["variant"] == variant]
        at = [r[t] for r in sel]
        fired = [r for r in sel if r.get("declared_s") is not None and r["declared_s"] <= args.time]
        tim = timing.get(group, []) if group != "all" else sum(timing.values(), [])
        hold = [x["hold_s"] for x in tim if x["hold_s"] is not None]
        first = [x["first_hold_end_s"] for x in tim if x["first_hold_end_s"] is not None]
        n_holds = [x["n_holds"] for x in tim]
        pts = [x["n_points"] for x in tim]
        print(
            f"| {group} | {variant} | {len(sel)} | "
            f"{np.median([a['peak_error_m'] for a in at]):.3f} | "
            f"{np.median([a['mass_near_peak'] for a in at]):.2f} | "
            f"{sum(bool(a['truth_in_hdr']) for a in at)}/{len(at)} | "
            f"{1000 * np.median([a['hdr_volume_m3'] for a in at]):.1f} | "
            f"{len(fired)} / {sum(bool(r['declared_right']) for r in fired)} | "
            + (f"{np.median(hold):.1f}" if hold else "-")
            + " | "
            + (f"{np.median(first):.0f}" if first else "-")
            + " | "
            + (
                f"{np.median(n_holds):.0f} / {np.median(pts):.0f} ({min(pts)}-{max(pts)})"
                if pts
                else "-"
            )
            + " |"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="a trial probing about the true source (+ an offset)")
    rec.add_argument("--config", required=True, help="trial TOML with [policy] probe = true")
    rec.add_argument("--scenario", default="stillair")
    rec.add_argument(
        "--algo",
        choices=("isam2", "ekf"),
        default="isam2",
        help="the estimator that runs beside the probe (the seeker's path does not depend on it)",
    )
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--offset", type=float, default=0.0, help="probe centre from the source [m]")
    rec.add_argument("--log", required=True)
    rec.add_argument("--json", required=True)
    sc = sub.add_parser("score", help="settled readings and EKF replays (re-weighting off/on)")
    sc.add_argument("logs", nargs="+")
    sc.add_argument("--range-calibration", default=None)
    sc.add_argument("--json", default=None)
    geo = sub.add_parser("geometry", help="a table of probe patterns' ideal posteriors")
    geo.add_argument("results", nargs="+", help="scripts/two_sensor.py check --json files")
    geo.add_argument("--logs", nargs="*", default=None, help="the logs, for the timing")
    geo.add_argument("--time", type=float, default=60.0, help="score at this time [s]")
    geo.add_argument(
        "--pooled", action="store_true", help="also one line per posterior over every group"
    )
    args = parser.parse_args(argv)
    {"record": record, "score": score, "geometry": geometry}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
