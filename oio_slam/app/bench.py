"""The paper's experiment grid: every policy x sensor x N seeded trials.

Each trial is independent (its own seed, its own purged room and 30 s of plume development),
so trials run in local worker processes or on a Dask distributed cluster. Outputs under
``--out``: results.json ({"trials": [...], "summary": {...}}, the trial summary keys of
ARCHITECTURE.md), results.csv, summary.md (mean/std of time to localise and success rate per
cell beside the paper's figures) and PNG plots.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oio_slam.errors import ConfigError

logger = logging.getLogger(__name__)

#: The paper's Table of results (real SO-style 5-DoF arm, 5 trials per cell, source 2 m from
#: the shoulder, 60 s limit, 10 cm success): mean and std of time to localise [s].
PAPER_RESULTS = {
    ("gradient", "ec"): (38.6, 4.2), ("gradient", "mox"): (24.6, 4.1),
    ("beliefmap", "ec"): (36.4, 6.4), ("beliefmap", "mox"): (24.4, 4.3),
    ("rl", "ec"): (32.8, 8.1), ("rl", "mox"): (21.0, 8.1),
}

SUMMARY_KEYS = ("algo", "sensor", "seed", "success", "time_to_localize_s", "time_limit_s", "success_radius_m",
                "final_distance_m", "landmark_error_m", "landmark_sigma_m", "n_steps", "wall_s", "oracle_time_s",
                "first_pass_s", "declared", "declared_s", "declared_error_m", "declared_sigma_m",
                "declared_source_index", "declared_success", "false_declaration", "path_length_m",
                "decision_ms_median", "decision_ms_p99", "first_landmark_s")


@dataclass(frozen=True, slots=True)
class TrialJob:
    algo: str
    sensor: str
    seed: int
    plume: str | None = None
    rl_model: str | None = None
    scenario: str | None = None
    time_limit_s: float | None = None


def run_job(job: TrialJob) -> dict:
    """Run one trial in this process; never raises (a failed trial is a row with its reason)."""
    from oio_slam.trial import TrialSpec, run_sim_trial

    try:
        return run_sim_trial(TrialSpec(algo=job.algo, sensor=job.sensor, seed=job.seed, plume=job.plume,
                                       rl_model=job.rl_model, scenario=job.scenario,
                                       time_limit_s=job.time_limit_s))
    except Exception as e:  # one broken trial must not take the grid down; it is reported
        logger.exception("trial %s failed", job)
        return {"algo": job.algo, "sensor": job.sensor, "seed": job.seed, "success": False,
                "time_to_localize_s": None, "time_limit_s": None, "success_radius_m": None,
                "final_distance_m": None, "landmark_error_m": None, "landmark_sigma_m": None,
                "n_steps": 0, "wall_s": 0.0, "oracle_time_s": None, "first_pass_s": None, "declared": False,
                "declared_s": None, "declared_position_m": None, "declared_error_m": None,
                "declared_sigma_m": None, "declared_source_index": None, "declared_success": False,
                "false_declaration": False, "path_length_m": None, "decision_ms_median": None,
                "decision_ms_p99": None, "first_landmark_s": None, "range_calibration": None, "bank": [],
                "reason": f"crashed: {type(e).__name__}: {e}"}


def make_jobs(algos: Iterable[str], sensors: Iterable[str], trials: int, seed0: int = 0,
              plume: str | None = None, rl_model: str | None = None,
              scenario: str | None = None) -> list[TrialJob]:
    if trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {trials}")
    # the same seeds in every cell: cells differ by policy and sensor, not by luck of the draw
    return [TrialJob(a, s, seed0 + i, plume, rl_model, scenario) for a in algos for s in sensors for i in range(trials)]


def run_jobs(jobs: list[TrialJob], *, workers: int | None = None, scheduler: str | None = None,
             progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Run jobs locally (processes) or on a Dask cluster at ``scheduler``; keeps job order."""
    results: list[dict | None] = [None] * len(jobs)
    done = 0
    if scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError as e:  # pragma: no cover - dask is a core dependency
            raise ConfigError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from e
        try:
            client = Client(scheduler, timeout="5s")
        except OSError as e:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
        try:
            futures = {client.submit(run_job, j, pure=False): i for i, j in enumerate(jobs)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                done += 1
                if progress:
                    progress(done, len(jobs))
        finally:
            client.close()
        return results  # type: ignore[return-value]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    if workers <= 1:
        for i, j in enumerate(jobs):
            results[i] = run_job(j)
            if progress:
                progress(i + 1, len(jobs))
        return results  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(run_job, j): i for i, j in enumerate(jobs)}
        from concurrent.futures import as_completed as cf_completed

        for fut in cf_completed(futs):
            results[futs[fut]] = fut.result()
            done += 1
            if progress:
                progress(done, len(jobs))
    return results  # type: ignore[return-value]


def summarise(trials: list[dict]) -> dict:
    """Per (algo, sensor) cell: n, success rate, mean/std/median time to localise (successful
    trials), mean landmark error, mean oracle time, and the paper's figures."""
    cells: dict[str, dict] = {}
    keys = sorted({(t["algo"], t["sensor"]) for t in trials})
    for algo, sensor in keys:
        rows = [t for t in trials if t["algo"] == algo and t["sensor"] == sensor]
        times = np.array([t["time_to_localize_s"] for t in rows if t["success"]], dtype=float)
        lm = np.array([t["landmark_error_m"] for t in rows if t.get("landmark_error_m") is not None], dtype=float)
        oracle = np.array([t["oracle_time_s"] for t in rows if t.get("oracle_time_s") is not None], dtype=float)
        paper = PAPER_RESULTS.get((algo, sensor))
        cells[f"{algo}/{sensor}"] = {
            "algo": algo, "sensor": sensor, "n": len(rows),
            "success_rate": float(np.mean([t["success"] for t in rows])),
            "time_mean_s": float(times.mean()) if times.size else None,
            "time_std_s": float(times.std(ddof=1)) if times.size > 1 else None,
            "time_median_s": float(np.median(times)) if times.size else None,
            "landmark_error_mean_m": float(lm.mean()) if lm.size else None,
            "oracle_time_mean_s": float(oracle.mean()) if oracle.size else None,
            "paper_time_mean_s": paper[0] if paper else None,
            "paper_time_std_s": paper[1] if paper else None,
        }
    return {"cells": cells}


def _fmt(v, spec=".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def write_outputs(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    p = out / "results.json"
    p.write_text(json.dumps({"trials": trials, "summary": summary}, indent=2, allow_nan=False))
    paths.append(p)
    p = out / "results.csv"
    cols = list(SUMMARY_KEYS) + ["reason"]
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for t in trials:
            w.writerow({k: t.get(k) for k in cols})
    paths.append(p)
    lines = [
        "# oio_slam experiment grid", "",
        "Setup: simulated SO-101 (example-robot-data URDF), puff plume, source where the arm must turn at "
        "least 180 deg about the base (scaled to the SO-101's ~0.5 m reach: the paper's source stood 2 m "
        "from a larger arm's shoulder), 60 s limit, success when a sensor is within 10 cm, 1.0 s per "
        "sensing action, joints at 10 deg/s. The paper's figures are from 5 trials per cell on a real "
        "arm in a real room; ours are from the simulator, so compare trends, not seconds.", "",
        "| algo | sensor | n | success | time mean (s) | time std (s) | median (s) | oracle (s) | landmark err (m) | paper mean +- std (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in summary["cells"].values():
        paper = "-" if c["paper_time_mean_s"] is None else f"{c['paper_time_mean_s']:.1f} +- {c['paper_time_std_s']:.1f}"
        lines.append(f"| {c['algo']} | {c['sensor']} | {c['n']} | {c['success_rate'] * 100:.0f}% | {_fmt(c['time_mean_s'])} | "
                     f"{_fmt(c['time_std_s'])} | {_fmt(c['time_median_s'])} | {_fmt(c['oracle_time_mean_s'])} | "
                     f"{_fmt(c['landmark_error_mean_m'], '.3f')} | {paper} |")
    failures = [t for t in trials if not t["success"]]
    if failures:
        lines += ["", "## Unsuccessful trials", ""]
        lines += [f"- {t['algo']}/{t['sensor']} seed {t['seed']}: {t.get('reason', '')}" for t in failures]
    p = out / "summary.md"
    p.write_text("\n".join(lines) + "\n")
    paths.append(p)
    paths += _plots(out, trials, summary)
    return paths


def _plots(out: Path, trials: list[dict], summary: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(summary["cells"].values())
    labels = [f"{c['algo']}\n{c['sensor']}" for c in cells]
    data = [[t["time_to_localize_s"] for t in trials if t["algo"] == c["algo"] and t["sensor"] == c["sensor"]
             and t["success"]] for c in cells]
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(cells)), 4))
    ax.boxplot([d if d else [math.nan] for d in data], tick_labels=labels)
    for i, c in enumerate(cells, start=1):
        if c["paper_time_mean_s"] is not None:
            ax.errorbar(i + 0.25, c["paper_time_mean_s"], yerr=c["paper_time_std_s"], fmt="rs", ms=4,
                        label="paper (real arm)" if i == 1 else None)
        if c["oracle_time_mean_s"] is not None:
            ax.plot(i, c["oracle_time_mean_s"], "g_", ms=18, label="oracle" if i == 1 else None)
    ax.set_ylabel("time to localise [s] (successful trials)")
    ax.set_title("time to bring a sensor within 10 cm of the source")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    p1 = out / "time_to_localize.png"
    fig.savefig(p1, dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(cells)), 3.5))
    ax.bar(range(len(cells)), [c["success_rate"] * 100 for c in cells])
    ax.set_xticks(range(len(cells)), labels)
    ax.set_ylabel("success rate [%]")
    ax.set_ylim(0, 105)
    fig.tight_layout()
    p2 = out / "success_rate.png"
    fig.savefig(p2, dpi=120)
    plt.close(fig)
    return [p1, p2]


def bench_command(args) -> dict:
    from tqdm import tqdm

    jobs = make_jobs(args.algos, args.sensors, args.trials, args.seed, args.plume,
                     None if args.rl_model is None else str(args.rl_model),
                     None if args.scenario is None else str(args.scenario))
    bar = tqdm(total=len(jobs), desc="trials", unit="trial", disable=None)

    def progress(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    try:
        trials = run_jobs(jobs, workers=args.workers, scheduler=args.scheduler, progress=progress)
    finally:
        bar.close()
    summary = summarise(trials)
    paths = write_outputs(args.out, trials, summary)
    print((args.out / "summary.md").read_text())
    print("wrote " + ", ".join(str(p) for p in paths))
    return summary


__all__ = ["PAPER_RESULTS", "TrialJob", "bench_command", "make_jobs", "run_jobs", "summarise", "write_outputs"]
