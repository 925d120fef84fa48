"""Markdown table of ideal-posterior runs: one row per model and log group, from the JSON files
``scripts/ideal_posterior.py --json`` wrote (see docs/results/ideal-posterior.md).

    python scripts/ideal_posterior_table.py RUN.json... [--group-by name|policy|scenario]

A log's group is (policy, scenario, sensor) with ``--group-by name`` (default), the policy
alone with ``policy``, (scenario, sensor) with ``scenario``. The policy is the first
``_``-separated word of the log's file name (the recording command in
docs/results/ideal-posterior.md names logs ALGO_SCENARIO_SENSOR_seedN). A last row per model
pools every log.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="JSON files of scripts/ideal_posterior.py")
    p.add_argument("--group-by", choices=("name", "policy", "scenario"), default="name")
    return p.parse_args(argv)


def label(cfg: dict) -> str:
    """The model and lag (or forward response) of a run's config, as the check's table titles
    them."""
    m = cfg["model"]
    if m == "ar1":
        phi = cfg.get("ar1_phi")
        m = f"ar1/{cfg['ar1_chain']}" + ("" if phi is None else f" phi {phi:g}")
    lag = f"fit <= {cfg['max_lag_steps']}" if cfg.get("fit_lag") else str(cfg["lag_steps"])
    drift = cfg.get("drift", "none")
    extra = ""
    if drift == "oracle":
        extra = f", drift oracle D {cfg['drift_diffusivity_m2_s']:g}"
    elif drift == "fixed":
        extra = ", drift fixed ({:.1f}, {:.1f}, {:.1f})".format(*cfg["drift_fixed_per_m"])
    elif drift == "marginal":
        mags = "/".join(f"{v:g}" for v in cfg["drift_magnitudes_per_m"])
        extra = f", drift marginal, magnitudes 0/{mags} /m x {cfg['drift_directions']} directions"
    if cfg.get("response", "none") == "forward":
        scale = cfg.get("response_tau_scale", 1.0)
        tau = "" if scale == 1.0 else f" tau x{scale:g}"
        return f"{m}, response forward{tau}{extra}"
    return f"{m}, lag {lag}{extra}"


def row(name: str, group: str, logs: list[dict]) -> str:
    """One markdown row: n, peak error [m] and mass near the peak (medians), truth in the
    90 % region (count), that region [L] (median), the declaration rule (fired, right,
    median time [s]), the final lag (median)."""
    n = len(logs)
    err = np.median([g["peak_error_m"] for g in logs])
    mass = np.median([g["mass_near_peak"] for g in logs])
    inside = sum(bool(g["truth_in_hdr"]) for g in logs)
    vol = np.median([g["hdr_volume_m3"] for g in logs]) * 1e3
    fired = [g for g in logs if g["declared_s"] is not None]
    right = sum(bool(g["declared_right"]) for g in fired)
    t = f"{np.median([g['declared_s'] for g in fired]):.0f}" if fired else "-"
    lag = np.median([g.get("lag_steps", 0) for g in logs])
    return (
        f"| {name} | {group} | {n} | {err:.3f} | {mass:.2f} | {inside}/{n} | {vol:.1f} | "
        f"{len(fired)} | {right} | {t} | {lag:.0f} |"
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    print(
        "| model | logs | n | peak error m (median) | mass within 10 cm of peak (median) | "
        "truth in 90 % region | 90 % region L (median) | rule fired | rule right | "
        "rule time s (median) | lag (median) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for path in args.runs:
        data = json.loads(path.read_text())
        name = label(data["config"])
        groups: dict[str, list[dict]] = {}
        for g in data["logs"]:
            policy = g["name"].split("_")[0]
            key = {
                "name": f"{policy} {g['scenario']} {g['sensor']}",
                "policy": policy,
                "scenario": f"{g['scenario']} {g['sensor']}",
            }[args.group_by]
            groups.setdefault(key, []).append(g)
        for key in sorted(groups):
            print(row(name, key, groups[key]))
        print(row(name, "**all**", data["logs"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
