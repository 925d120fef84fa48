"""Statistics, ``summary.md``, CSV/JSON outputs and plots of an experiment grid
(``oio-slam bench``, :mod:`oio_slam.app.bench`), built from its rows
(:mod:`oio_slam.app.bench_rows`)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oio_slam.app.bench_rows import (
    PAPER_RESULTS,
    is_crash,
    row_keys,
)

if TYPE_CHECKING:
    from oio_slam.app.bench import GridSetup

_Z95 = 1.959963984540054  # standard normal quantile of 0.975


# ---- statistics ------------------------------------------------------------------------------
def wilson_interval(k: int, n: int, z: float = _Z95) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion k/n (95 % by default); None if n = 0."""
    if n <= 0:
        return None
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    lo = 0.0 if k <= 0 else max(0.0, centre - half)
    hi = 1.0 if k >= n else min(1.0, centre + half)
    return lo, hi


def _values(rows: list[dict], key: str) -> np.ndarray:
    return np.array([r[key] for r in rows if r.get(key) is not None], dtype=float)


def _stat(a: np.ndarray, fn) -> float | None:
    return float(fn(a)) if a.size else None


def _std(a: np.ndarray) -> float | None:
    return float(a.std(ddof=1)) if a.size > 1 else None


def summarise_cell(rows: list[dict], paper: tuple[float, float] | None) -> dict:
    """The report of one (algo, sensor) cell. Rates are over all its trials (a crashed trial
    counts as unsuccessful); times are over the trials that achieved them."""
    n = len(rows)
    ran = [r for r in rows if not is_crash(r)]
    declared = [r for r in ran if r.get("declared")]
    good = [r for r in declared if r.get("declared_success")]
    first = [r for r in ran if r.get("success")]
    n_false = sum(bool(r.get("false_declaration")) for r in ran)
    t_declare = _values(good, "declared_s")
    t_first = _values(first, "first_pass_s")
    ci = wilson_interval(len(good), n)
    ci_first = wilson_interval(len(first), n)
    return {
        "algo": rows[0]["algo"],
        "sensor": rows[0]["sensor"],
        "n": n,
        "n_crashed": n - len(ran),
        "declared_success_n": len(good),
        "declared_success_rate": len(good) / n if n else None,
        "declared_success_ci95": None if ci is None else list(ci),
        "declared_n": len(declared),
        "false_declarations": n_false,
        "false_declaration_rate": n_false / n if n else None,
        "declare_time_mean_s": _stat(t_declare, np.mean),
        "declare_time_std_s": _std(t_declare),
        "declare_time_median_s": _stat(t_declare, np.median),
        "declared_error_median_m": _stat(_values(declared, "declared_error_m"), np.median),
        "first_pass_success_n": len(first),
        "first_pass_success_rate": len(first) / n if n else None,
        "first_pass_success_ci95": None if ci_first is None else list(ci_first),
        "first_pass_time_mean_s": _stat(t_first, np.mean),
        "first_pass_time_std_s": _std(t_first),
        "first_pass_time_median_s": _stat(t_first, np.median),
        "path_length_median_m": _stat(_values(ran, "path_length_m"), np.median),
        "decision_ms_median": _stat(_values(ran, "decision_ms_median"), np.median),
        "decision_ms_p99_max": _stat(_values(ran, "decision_ms_p99"), np.max),
        "landmark_error_median_m": _stat(_values(ran, "landmark_error_m"), np.median),
        "ospa_median_m": _stat(_values(ran, "ospa_m"), np.median),
        "cardinality_error_mean": _stat(_values(ran, "cardinality_error"), np.mean),
        "oracle_time_mean_s": _stat(_values(ran, "oracle_time_s"), np.mean),
        "paper_time_mean_s": None if paper is None else paper[0],
        "paper_time_std_s": None if paper is None else paper[1],
    }


def summarise(trials: list[dict], setup: GridSetup) -> dict:
    """The grid's summary: its setup (scenario, plume, protocol, n per cell) and one report
    per (algo, sensor) cell, cells in grid order."""
    cells: dict[str, dict] = {}
    for algo in setup.grid.algos:
        for sensor in setup.grid.sensors:
            rows = [t for t in trials if t["algo"] == algo and t["sensor"] == sensor]
            if not rows:
                continue
            paper = PAPER_RESULTS.get((algo, sensor)) if setup.paper_applies else None
            cells[f"{algo}/{sensor}"] = summarise_cell(rows, paper)
    ns = sorted({c["n"] for c in cells.values()})
    return {
        "scenario": setup.grid.scenario,
        "scenario_label": setup.scenario_label,
        "plume": setup.grid.plume,
        "plume_label": setup.plume_label,
        "task": setup.grid.task,
        "time_limit_s": setup.time_limit_s,
        "success_radius_m": setup.success_radius_m,
        "first_seed": setup.grid.seed,
        "trials_per_cell": ns[0] if len(ns) == 1 else ns,
        "n_trials": len(trials),
        "n_crashed": sum(is_crash(t) for t in trials),
        "paper_compared": setup.paper_applies,
        "setup": setup_text(setup),
        "cells": cells,
    }


# ---- report ----------------------------------------------------------------------------------
def _range_text(r: Sequence[float], unit: str, spec: str = ".2f") -> str:
    lo, hi = float(r[0]), float(r[1])
    return f"{lo:{spec}} {unit}" if lo == hi else f"{lo:{spec}}..{hi:{spec}} {unit}"


def setup_text(setup: GridSetup) -> str:
    """One paragraph saying what every trial of the grid ran, read from the scenario."""
    sc = setup.scenario
    proto = sc.protocol
    parts = [f"scenario {setup.scenario_label}, simulated SO-101 (example-robot-data URDF)"]
    if setup.grid.plume is not None:
        parts.append(
            f"world from the external plume {setup.grid.plume} (factory(seed); its first "
            "source is the target; the scenario's source placement and plume model are "
            "not used)"
        )
    else:
        wind = sc.puff.wind_mps if sc.plume_model == "puff" else sc.steady.wind_mps
        target = sc.sources[0]
        wind_text = ", ".join(f"{w:g}" for w in wind)
        parts.append(f"built-in {sc.plume_model} plume, mean wind ({wind_text}) m/s")
        parts.append(
            f"target drawn per seed at {_range_text(target.radius_m, 'm')} from the pan "
            f"axis, azimuth {_range_text(target.azimuth_rad, 'rad')}, height "
            f"{_range_text(target.z_m, 'm')}"
        )
        if len(sc.sources) > 1:
            parts.append(f"{len(sc.sources) - 1} other source(s) (vials beside the target)")
    parts.append(f"{proto.preroll_s:g} s of plume development before tracking")
    parts.append(f"{setup.time_limit_s:g} s limit")
    parts.append(f"success radius {setup.success_radius_m * 100:g} cm")
    parts.append(f"{sc.nose.sensing_period_s:g} s per sensing action")
    if setup.grid.shuffle_readings:
        parts.append("ABLATION: every trial's readings shuffled in time (--shuffle-readings)")
    if setup.grid.config is not None:
        parts.append(f"trial configuration {setup.grid.config} applied to every trial (--config)")
    if setup.grid.range_calibrations:
        parts.append("range calibrations " + ", ".join(setup.grid.range_calibrations))
    text = "Setup: " + "; ".join(parts) + "."
    text += (
        " A trial runs until the policy declares the source or the time limit. Declared "
        "success: the declared position and a sensor both within the success radius of the "
        "target, before the limit; a declaration that misses is a false declaration. First "
        "pass (the paper's metric): a sensor within the success radius at any time."
    )
    if setup.paper_applies:
        text += (
            " The paper's first-pass figures are from 5 trials per cell on a real arm in a "
            "real room; ours are from the simulator, so compare trends, not seconds."
        )
    return text


def _fmt(v, spec: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _pct(rate, ci) -> str:
    if rate is None:
        return "-"
    return f"{rate * 100:.0f}% [{ci[0] * 100:.0f}, {ci[1] * 100:.0f}]"


def _mean_std(mean, std) -> str:
    if mean is None:
        return "-"
    return f"{mean:.1f}" if std is None else f"{mean:.1f} +- {std:.1f}"


def title_text(summary: dict) -> str:
    n = summary["trials_per_cell"]
    return (
        f"scenario {summary['scenario_label']}, {summary['plume_label']}, "
        f"{summary['time_limit_s']:g} s limit, n = {n} per cell"
    )


def summary_markdown(trials: list[dict], summary: dict) -> str:
    paper = summary["paper_compared"]
    head = [
        "algo",
        "sensor",
        "n",
        "declared success [95% CI]",
        "false decl. (rate)",
        "time to declare mean +- std (median) s",
        "declared err median (m)",
        "first pass success",
        "first pass mean +- std (s)",
    ]
    if paper:
        head.append("paper first pass mean +- std (s)")
    head += ["path median (m)", "decision ms median / max p99", "oracle (s)"]
    lines = [
        f"# oio_slam experiment grid: {title_text(summary)}",
        "",
        summary["setup"],
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for c in summary["cells"].values():
        n_crash = f" ({c['n_crashed']} crashed)" if c["n_crashed"] else ""
        declare = _mean_std(c["declare_time_mean_s"], c["declare_time_std_s"])
        if c["declare_time_median_s"] is not None:
            declare += f" ({c['declare_time_median_s']:.1f})"
        row = [
            c["algo"],
            c["sensor"],
            f"{c['n']}{n_crash}",
            _pct(c["declared_success_rate"], c["declared_success_ci95"]),
            f"{c['false_declarations']} ({_fmt(c['false_declaration_rate'] * 100, '.0f')}%)",
            declare,
            _fmt(c["declared_error_median_m"], ".3f"),
            _pct(c["first_pass_success_rate"], c["first_pass_success_ci95"]),
            _mean_std(c["first_pass_time_mean_s"], c["first_pass_time_std_s"]),
        ]
        if paper:
            row.append(_mean_std(c["paper_time_mean_s"], c["paper_time_std_s"]))
        row += [
            _fmt(c["path_length_median_m"], ".2f"),
            f"{_fmt(c['decision_ms_median'], '.2f')} / {_fmt(c['decision_ms_p99_max'], '.2f')}",
            _fmt(c["oracle_time_mean_s"]),
        ]
        lines.append("| " + " | ".join(row) + " |")
    if summary.get("task") == "map":
        lines += [
            "",
            "Mapping task: the final landmark bank against every source, OSPA (cut-off 0.2 m, "
            "order 2; 0.2 m = nothing mapped) and cardinality error (landmarks minus sources).",
            "",
            "| algo | sensor | n | OSPA median (m) | cardinality error mean |",
            "|---|---|---|---|---|",
        ]
        for c in summary["cells"].values():
            lines.append(
                f"| {c['algo']} | {c['sensor']} | {c['n']} | {_fmt(c['ospa_median_m'], '.3f')} "
                f"| {_fmt(c['cardinality_error_mean'], '.2f')} |"
            )
    lines += [
        "",
        (
            "Rates are over all n trials of a cell (a crashed trial counts as "
            "unsuccessful); times are over the trials that achieved them; decision time "
            "is estimator plus policy per action (median of the trials' medians, largest "
            "of their 99th percentiles), wall time on the machine that ran the grid."
        ),
    ]
    crashed = [t for t in trials if is_crash(t)]
    if crashed:
        lines += ["", "## Crashed trials", ""]
        lines += [f"- {t['algo']}/{t['sensor']} seed {t['seed']}: {t['reason']}" for t in crashed]
    missed = [t for t in trials if not t.get("declared_success") and not is_crash(t)]
    if missed:
        lines += ["", "## Trials without a declared success", ""]
        for t in missed:
            line = f"- {t['algo']}/{t['sensor']} seed {t['seed']}: {t.get('reason', '')}"
            if t.get("false_declaration") and t.get("declared_error_m") is not None:
                line += f" (false declaration, error {t['declared_error_m']:.3f} m)"
            lines.append(line)
    return "\n".join(lines) + "\n"


def _csv_value(v):
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_outputs(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    """results.json, results.csv (every row key but the landmark bank), summary.md, plots."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    p = out / "results.json"
    text = json.dumps({"trials": trials, "summary": summary}, indent=2, allow_nan=False)
    p.write_text(text + "\n")
    paths.append(p)
    p = out / "results.csv"
    cols = [k for k in row_keys() if k not in ("bank", "map")]
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for t in trials:
            w.writerow({k: _csv_value(t.get(k)) for k in cols})
    paths.append(p)
    p = out / "summary.md"
    p.write_text(summary_markdown(trials, summary))
    paths.append(p)
    paths += _plots(out, trials, summary)
    return paths


# ---- plots -----------------------------------------------------------------------------------
_SENSOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def _cell_positions(cells: list[dict]) -> tuple[list[float], list[float], list[str]]:
    """x of each cell (algos grouped, a gap between algos), algo tick positions and labels."""
    xs, ticks, labels = [], [], []
    x = 0.0
    algos = list(dict.fromkeys(c["algo"] for c in cells))
    for algo in algos:
        group = [c for c in cells if c["algo"] == algo]
        start = x
        for _ in group:
            xs.append(x)
            x += 1.0
        ticks.append((start + x - 1.0) / 2)
        labels.append(algo)
        x += 0.6
    return xs, ticks, labels


def _legend_outside(ax) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def _plots(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(summary["cells"].values())
    sensors = list(dict.fromkeys(c["sensor"] for c in cells))
    colour = {s: _SENSOR_COLOURS[i % len(_SENSOR_COLOURS)] for i, s in enumerate(sensors)}
    xs, ticks, labels = _cell_positions(cells)
    width = max(7.0, 0.8 * len(cells) + 4.5)
    title = title_text(summary)
    paths = []

    # success rates with 95 % Wilson intervals: declared success (solid), first pass (hatched)
    fig, ax = plt.subplots(figsize=(width, 4.2))
    seen: set[str] = set()
    for x, c in zip(xs, cells, strict=True):
        bars = (
            (
                -0.2,
                c["declared_success_rate"],
                c["declared_success_ci95"],
                None,
                "declared success",
            ),
            (0.2, c["first_pass_success_rate"], c["first_pass_success_ci95"], "//", "first pass"),
        )
        for dx, rate, ci, hatch, what in bars:
            label = f"{what}, {c['sensor']}"
            yerr = [[max(rate - ci[0], 0.0) * 100], [max(ci[1] - rate, 0.0) * 100]]
            ax.bar(
                x + dx,
                rate * 100,
                width=0.38,
                color=colour[c["sensor"]],
                hatch=hatch,
                alpha=1.0 if hatch is None else 0.45,
                edgecolor="black",
                linewidth=0.5,
                label=None if label in seen else label,
            )
            ax.errorbar(x + dx, rate * 100, yerr=yerr, fmt="none", ecolor="black", capsize=3, lw=1)
            seen.add(label)
    ax.set_xticks(ticks, labels)
    ax.set_ylabel("success rate [%] (95 % Wilson interval)")
    ax.set_ylim(0, 105)
    ax.set_title(f"success\n{title}", fontsize=9)
    _legend_outside(ax)
    fig.tight_layout()
    p = out / "success_rate.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)

    for key, cell_key, fname, ylabel, what, none in (
        (
            "declared_s",
            "declared_success",
            "time_to_declare.png",
            "time to declare [s] (declared successes)",
            "time to declare",
            "no declared success",
        ),
        (
            "first_pass_s",
            "success",
            "first_pass.png",
            "first pass [s] (trials with a first pass)",
            "first pass (the paper's metric)",
            "no first pass",
        ),
    ):
        fig, ax = plt.subplots(figsize=(width, 4.2))
        data = [
            [
                t[key]
                for t in trials
                if t["algo"] == c["algo"]
                and t["sensor"] == c["sensor"]
                and t.get(cell_key)
                and t.get(key) is not None
            ]
            for c in cells
        ]
        for s in sensors:
            idx = [i for i, c in enumerate(cells) if c["sensor"] == s and data[i]]
            if idx:
                bp = ax.boxplot(
                    [data[i] for i in idx],
                    positions=[xs[i] for i in idx],
                    widths=0.6,
                    patch_artist=True,
                    manage_ticks=False,
                    medianprops={"color": "black"},
                )
                for box in bp["boxes"]:
                    box.set(facecolor=colour[s], alpha=0.6)
                ax.plot([], [], "s", color=colour[s], alpha=0.6, label=s)
        for x, d in zip(xs, data, strict=True):
            ax.text(
                x,
                1.01,
                f"n={len(d)}",
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=7,
            )
        if key == "first_pass_s" and summary["paper_compared"]:
            first = True
            for x, c in zip(xs, cells, strict=True):
                if c["paper_time_mean_s"] is not None:
                    ax.errorbar(
                        x + 0.38,
                        c["paper_time_mean_s"],
                        yerr=c["paper_time_std_s"],
                        fmt="rs",
                        ms=4,
                        capsize=2,
                        label="paper (real arm, n=5)" if first else None,
                    )
                    first = False
        oracle_label = True
        for x, c in zip(xs, cells, strict=True):
            if c["oracle_time_mean_s"] is not None:
                ax.plot(
                    [x - 0.3, x + 0.3],
                    [c["oracle_time_mean_s"]] * 2,
                    "g-",
                    lw=1,
                    label="oracle (knows the source)" if oracle_label else None,
                )
                oracle_label = False
        if not any(data):
            ax.text(0.5, 0.5, none, transform=ax.transAxes, ha="center", va="center")
        ax.set_xticks(ticks, labels)
        ax.set_xlim(min(xs) - 0.8, max(xs) + 0.8)
        ax.set_ylim(0, summary["time_limit_s"] * 1.05)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{what}\n{title}", fontsize=9, pad=14)
        if ax.get_legend_handles_labels()[0]:
            _legend_outside(ax)
        fig.tight_layout()
        p = out / fname
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(p)
    return paths
