"""Both fingertip sensors at once: calibrate the pair noise, then score the ideal posterior of
each way of using the two simultaneous readings (docs/results/two-sensor.md).

    python scripts/two_sensor.py calibrate CAL_LOG.mcap... --out NOISE.json [--lag-steps D]
    python scripts/two_sensor.py check LOG.mcap... --noise NOISE.json [--lag-steps D]
        [--resolution M] [--times S...] [--variants NAME...] [--json PATH]
    python scripts/two_sensor.py table CHECK.json...
    python scripts/two_sensor.py closed TRIAL.json...

calibrate: the logs of trials recorded with ``[nose] read_mode = "all"`` (and ground truth);
per scenario and sensor, the residuals of the two simultaneous readings about the range
model's prediction at the true distance: the common-mode and difference noise
(oio_slam.app.ideal_posterior.calibrate_pair_noise) and a table by distance to the source.

check: logs of either nose. On an alternating nose's logs the posterior of today's model
("alternating nose"); on logs with both sensors in every action: the alternating nose's share
of the same readings ("alternate readings"), (a) both readings independent under today's model
("independent"), (b) their mean and difference ("pair"), (c) the difference alone
("difference"), each also with a per-trial offset of the difference marginalised
("offset"). Per scenario, sensor and policy: the median peak error, the median mass within
10 cm of the peak and how many logs hold the truth in the 90 % region, at each of --times.

closed: trial summaries (``oio-slam run --json``) of closed-loop runs, grouped by their file
name without the trailing ``_s<seed>``: per group the trials' first pass, declarations (and
how many succeeded or were false), the best landmark's final error and sigma (medians), and
its NEES e' P^-1 e against the source at the end of the trial (median, mean, and how many
trials lie within the chi-square(3) 95 % level 7.81).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

#: (variant name, IdealPosteriorConfig fields, which logs: "alternate" or "all" nose, which
#: pair noise: "noise" or "noise_offset" (a per-trial difference offset marginalised))
VARIANTS = (
    ("alternating nose", {}, "alternate", "noise"),
    ("alternate readings", {"readings": "alternate"}, "all", "noise"),
    ("(a) independent", {}, "all", "noise"),
    ("(b) pair", {"pair": "pair"}, "all", "noise"),
    ("(b) pair, offset", {"pair": "pair"}, "all", "noise_offset"),
    ("(c) difference", {"pair": "difference"}, "all", "noise"),
    ("(c) difference, offset", {"pair": "difference"}, "all", "noise_offset"),
)
DISTANCE_EDGES_M = (0.0, 0.05, 0.10, 0.15, 0.20, 0.30, 0.50, 2.0)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    cal = sub.add_parser("calibrate", help="the pair noise from logs with both sensors")
    cal.add_argument("logs", nargs="+", type=Path)
    cal.add_argument("--out", type=Path, required=True, metavar="NOISE.json")
    cal.add_argument(
        "--toml-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write DIR/pair_SCENARIO_SENSOR.toml per group: a trial file with both "
        "sensors read and the estimator's pair observation on, its noise the calibration's "
        "with the per-log offset",
    )
    chk = sub.add_parser("check", help="the ideal posterior of each way of using the pair")
    chk.add_argument("logs", nargs="+", type=Path)
    chk.add_argument("--noise", type=Path, required=True, metavar="NOISE.json")
    chk.add_argument("--resolution", type=float, default=0.03, metavar="M")
    chk.add_argument("--times", type=float, nargs="+", default=[30.0, 60.0], metavar="S")
    chk.add_argument("--json", type=Path, default=None, metavar="PATH")
    chk.add_argument(
        "--variants",
        nargs="+",
        choices=[v[0] for v in VARIANTS],
        default=None,
        metavar="NAME",
        help="score only these variants (default: all of them)",
    )
    tab = sub.add_parser("table", help="one markdown table of several check --json files")
    tab.add_argument("results", nargs="+", type=Path)
    clo = sub.add_parser("closed", help="one markdown table of closed-loop trial summaries")
    clo.add_argument("results", nargs="+", type=Path)
    for q in (cal, chk):
        q.add_argument(
            "--lag-steps",
            type=int,
            default=2,
            metavar="D",
            help="readings of action k at the sensor positions of action k - D (default 2)",
        )
    return p.parse_args(argv)


def _groups(readings):
    out: dict[tuple[str, str], list] = {}
    for r in readings:
        out.setdefault((r.scenario, r.sensor), []).append(r)
    return out


def calibrate(args: argparse.Namespace) -> int:
    from oio_slam.app.ideal_posterior import (
        calibrate_pair_noise,
        pair_residual_table,
        pair_residuals,
        read_trial,
    )
    from oio_slam.trial import load_range_model

    readings = [read_trial(p) for p in args.logs]
    out = {
        "lag_steps": args.lag_steps,
        "logs": [str(p) for p in args.logs],
        "noise": [],
        "noise_offset": [],
    }
    for (scenario, sensor), rs in sorted(_groups(readings).items()):
        model = load_range_model(sensor, scenario)
        res = pair_residuals(rs, model, args.lag_steps)
        noise = calibrate_pair_noise(res)
        with_offset = calibrate_pair_noise(res, offset=True)
        table = pair_residual_table(res, DISTANCE_EDGES_M)
        for key, n in (("noise", noise), ("noise_offset", with_offset)):
            out[key].append(
                {"scenario": scenario, "sensor": sensor, "n_logs": len(rs), **n.to_dict()}
            )
        out.setdefault("tables", []).append({"scenario": scenario, "sensor": sensor, "rows": table})
        print(
            f"{scenario} {sensor}: {len(rs)} logs, {res.run.size} actions with both readings, "
            f"{noise.n_pairs} both detected; model sigma {model.sigma_db:.2f} dB x "
            f"sqrt({model.correlation_readings:.1f}) = {model.factor_sigma_db:.1f} dB; common "
            f"{noise.common_sigma_db:.2f} dB x sqrt({noise.common_correlation_readings:.1f}) = "
            f"{noise.common_factor_sigma_db:.1f} dB; difference {noise.difference_sigma_db:.2f}"
            f" dB x sqrt({noise.difference_correlation_readings:.1f}) = "
            f"{noise.difference_factor_sigma_db:.1f} dB (mean {noise.difference_mean_db:+.2f});"
            f" with a per-log offset: offset sigma {with_offset.difference_offset_sigma_db:.2f}"
            f" dB, about it {with_offset.difference_sigma_db:.2f} dB x "
            f"sqrt({with_offset.difference_correlation_readings:.1f}) = "
            f"{with_offset.difference_factor_sigma_db:.1f} dB"
        )
        print(
            "| distance m | pairs | sigma 0 / 1 dB | correlation | common RMS dB | "
            "difference RMS dB | difference mean dB | predicted difference RMS dB |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for row in table:
            head = f"| {row['lo_m']:.2f}-{row['hi_m']:.2f} | {row['n']} |"
            if "correlation" not in row:
                print(head + " - | - | - | - | - | - |")
                continue
            print(
                f"{head} {row['sigma0_db']:.1f} / {row['sigma1_db']:.1f} | "
                f"{row['correlation']:.2f} | {row['common_rms_db']:.1f} | "
                f"{row['difference_rms_db']:.2f} | {row['difference_mean_db']:+.2f} | "
                f"{row['signal_rms_db']:.2f} |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    if args.toml_dir is not None:
        _write_trial_tomls(args.toml_dir, out["noise_offset"], args.lag_steps)
    return 0


def _write_trial_tomls(directory: Path, noises: list[dict], lag_steps: int) -> None:
    """One trial file per calibrated group: [nose] read_mode = "all" and [estimator.pair]
    mode = "pair" with the group's noise."""
    import tomli_w

    from oio_slam.models.pair import PairNoise

    directory.mkdir(parents=True, exist_ok=True)
    for n in noises:
        noise = PairNoise.from_dict(
            {k: v for k, v in n.items() if k not in ("scenario", "sensor", "n_logs")}
        )
        path = directory / f"pair_{n['scenario']}_{n['sensor']}.toml"
        head = (
            f"# the pair observation, noise calibrated by scripts/two_sensor.py calibrate on "
            f"{n['n_logs']} {n['scenario']} {n['sensor']} logs (lag {lag_steps} actions)\n"
        )
        table = {
            "nose": {"read_mode": "all"},
            "estimator": {"pair": {"mode": "pair", "noise": noise.to_dict()}},
        }
        path.write_text(head + tomli_w.dumps(table))
        print(f"wrote {path}")


def _at(result, t_s: float):
    """The step score nearest t_s [s]."""
    ts = np.array([s.t_s for s in result.steps])
    return result.steps[int(np.argmin(np.abs(ts - t_s)))]


def check(args: argparse.Namespace) -> int:
    from oio_slam.app.ideal_posterior import (
        IdealPosteriorConfig,
        drift_hypotheses,
        make_beliefs,
        read_trial,
        run_check,
    )
    from oio_slam.models.pair import PairNoise
    from oio_slam.trial import load_range_model

    table = json.loads(args.noise.read_text())
    noises = {
        which: {
            (n["scenario"], n["sensor"]): PairNoise.from_dict(
                {k: v for k, v in n.items() if k not in ("scenario", "sensor", "n_logs")}
            )
            for n in table.get(which, [])
        }
        for which in ("noise", "noise_offset")
    }
    readings = [read_trial(p) for p in args.logs]
    rows = []
    for name, fields, nose, which in VARIANTS:
        if args.variants is not None and name not in args.variants:
            continue
        noise = noises[which]
        if fields.get("pair") and not noise:
            continue
        cfg = IdealPosteriorConfig(resolution_m=args.resolution, lag_steps=args.lag_steps, **fields)
        for key, rs in sorted(_groups(readings).items()):
            rs = [r for r in rs if r.simultaneous == (nose == "all")]
            if not rs:
                continue
            model = load_range_model(key[1], key[0])
            templates = make_beliefs(model, cfg, drift_hypotheses(cfg), pair_noise=noise.get(key))
            for r in rs:
                res = run_check(r, model, cfg, belief=templates)
                row = {
                    "variant": name,
                    "scenario": r.scenario,
                    "sensor": r.sensor,
                    "algo": r.algo,
                    "seed": r.seed,
                    "log": r.name,
                    "declared_s": res.declared_s,
                    "declared_right": res.declared_right,
                }
                for t in args.times:
                    s = _at(res, t)
                    row[f"{t:g}"] = {
                        "t_s": s.t_s,
                        "peak_error_m": s.peak_error_m,
                        "mass_near_peak": s.mass_near_peak,
                        "truth_in_hdr": s.truth_in_hdr,
                        "hdr_volume_m3": s.hdr_volume_m3,
                        "n_readings": s.n_readings,
                    }
                rows.append(row)
    print(format_table(rows, args.times))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"times_s": args.times, "rows": rows}, indent=1))
    return 0


def format_table(rows: list[dict], times: list[float]) -> str:
    """Markdown: one line per scenario, sensor, policy and variant."""
    keys = sorted({(r["scenario"], r["sensor"], r["algo"] or "-") for r in rows})
    names = [v[0] for v in VARIANTS]
    ts = [f"{t:g}" for t in times]
    head = (
        "| scenario | sensor | policy | readings | n | "
        + " | ".join(f"peak error m {t} s" for t in ts)
        + " | "
        + " | ".join(f"mass within 10 cm {t} s" for t in ts)
        + " | "
        + " | ".join(f"truth in 90 % {t} s" for t in ts)
        + " |"
    )
    lines = [head, "|" + "---|" * (5 + 3 * len(ts))]
    for scenario, sensor, algo in keys:
        for name in names:
            sel = [
                r
                for r in rows
                if (r["scenario"], r["sensor"], r["algo"] or "-") == (scenario, sensor, algo)
                and r["variant"] == name
            ]
            if not sel:
                continue
            err = [f"{np.median([r[t]['peak_error_m'] for r in sel]):.3f}" for t in ts]
            mass = [f"{np.median([r[t]['mass_near_peak'] for r in sel]):.2f}" for t in ts]
            inside = [f"{sum(r[t]['truth_in_hdr'] for r in sel)}/{len(sel)}" for t in ts]
            lines.append(
                f"| {scenario} | {sensor} | {algo} | {name} | {len(sel)} | "
                + " | ".join(err + mass + inside)
                + " |"
            )
    return "\n".join(lines)


def table(args: argparse.Namespace) -> int:
    rows, times = [], None
    for p in args.results:
        data = json.loads(p.read_text())
        if times is not None and data["times_s"] != times:
            print(f"error: {p} scores other times than {args.results[0]}", file=sys.stderr)
            return 1
        times = data["times_s"]
        rows += data["rows"]
    print(format_table(rows, times))
    return 0


#: chi-square(3) at 95 %: a landmark's NEES within it is consistent at that level
CHI2_3_95 = 7.815


def _median(values: list, fmt: str = "{:.3f}") -> str:
    return fmt.format(float(np.median(values))) if values else "-"


def closed(args: argparse.Namespace) -> int:
    groups: dict[str, list[dict]] = {}
    for path in args.results:
        name = path.stem.rsplit("_s", 1)[0]
        groups.setdefault(name, []).append(json.loads(path.read_text()))
    print(
        "| trials | n | first pass s (median of those that passed) | passed | declared | "
        "declared success | false | landmark error m | landmark sigma m | NEES median | "
        "NEES mean | NEES <= 7.81 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, trials in sorted(groups.items()):
        passes = [t["first_pass_s"] for t in trials if t.get("first_pass_s") is not None]
        nees = []
        for t in trials:
            best = next((b for b in t.get("bank") or [] if b.get("rank") == 0), None)
            if best is None or t.get("source_m") is None:
                continue
            e = np.asarray(best["position_m"]) - np.asarray(t["source_m"])
            nees.append(float(e @ np.linalg.solve(np.asarray(best["covariance_m2"]), e)))
        err = [t["landmark_error_m"] for t in trials if t.get("landmark_error_m") is not None]
        sig = [t["landmark_sigma_m"] for t in trials if t.get("landmark_sigma_m") is not None]
        print(
            f"| {name} | {len(trials)} | {_median(passes, '{:.1f}')} | {len(passes)} | "
            f"{sum(bool(t.get('declared')) for t in trials)} | "
            f"{sum(bool(t.get('declared_success')) for t in trials)} | "
            f"{sum(bool(t.get('false_declaration')) for t in trials)} | {_median(err)} | "
            f"{_median(sig)} | {_median(nees, '{:.1f}')} | "
            f"{f'{np.mean(nees):.1f}' if nees else '-'} | "
            f"{sum(v <= CHI2_3_95 for v in nees)}/{len(nees)} |"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from oio_slam.errors import OioSlamError

    if args.command == "table":
        return table(args)
    if args.command == "closed":
        return closed(args)
    try:
        return calibrate(args) if args.command == "calibrate" else check(args)
    except OioSlamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
