"""Decision time per action: estimator + policy wall time in simulated trials.

For each scenario and seed, one trial per policy (``isam2``, ``ekf``: the active seeker on its
estimator; ``sweep``: the baseline without an estimator), interleaved so that machine load hits
every policy alike. Per policy: the median and the 99th percentile over all actions of the
loop's decision time (TrialOutcome.decision_ms: the estimator's step and bank plus the policy's
act), split into the estimator part (and within it the landmark initialisation,
LandmarkManager.try_spawn) and the policy part, and the ratio of each policy's median
and p99 to the sweep's in the same run. Target: p99 <= 50 ms.

Wall time on a shared machine is mostly other processes' load: the same figures are also given
in the thread's CPU time (``time.thread_time``), which load changes far less, and the load
average before and after the run is written with them.

Usage: python benchmarks/bench_decision.py [--trials N] [--scenario NAME[,NAME...]|all]
       [--sensor mox|ec]
Figures are printed and written to out/bench/decision.json. No wall time is asserted anywhere.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from oio_slam.app.trial import sim_trial  # noqa: E402
from oio_slam.kinematics import ArmModel  # noqa: E402
from oio_slam.trial import TrialSpec  # noqa: E402

ALGOS = ("isam2", "ekf", "sweep")
CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


class ActionTimer:
    """Time [ms] per action of the estimator (add_step, bank, propose: summed until the policy
    acts), of its landmark initialisation inside it (LandmarkManager.try_spawn) and of the
    policy's act, on the wall clock and in the thread's CPU time; attach() wraps a pipeline's
    stages."""

    def __init__(self) -> None:
        self.estimator_ms: dict[str, list[float]] = {c: [] for c in CLOCKS}
        self.spawn_ms: dict[str, list[float]] = {c: [] for c in CLOCKS}
        self.policy_ms: dict[str, list[float]] = {c: [] for c in CLOCKS}
        self._est = dict.fromkeys(CLOCKS, 0.0)
        self._spawn = dict.fromkeys(CLOCKS, 0.0)

    def attach(self, pipe) -> None:
        if pipe.estimator is not None:
            for name in ("add_step", "bank", "propose"):
                if hasattr(pipe.estimator, name):
                    self._wrap(pipe.estimator, name, "estimator")
            manager = getattr(pipe.estimator, "manager", None)
            if manager is not None:
                self._wrap(manager, "try_spawn", "spawn")
        self._wrap(pipe.policy, "act", "policy")

    def _wrap(self, obj, name: str, kind: str) -> None:
        fn = getattr(obj, name)

        def wrapper(*args, **kwargs):
            t0 = {c: clock() for c, clock in CLOCKS.items()}
            try:
                return fn(*args, **kwargs)
            finally:
                for c, clock in CLOCKS.items():
                    ms = 1e3 * (clock() - t0[c])
                    if kind == "policy":
                        self.policy_ms[c].append(ms)
                        self.estimator_ms[c].append(self._est[c])
                        self.spawn_ms[c].append(self._spawn[c])
                        self._est[c] = self._spawn[c] = 0.0
                    elif kind == "spawn":
                        self._spawn[c] += ms
                    else:
                        self._est[c] += ms

        setattr(obj, name, wrapper)


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def _scenarios(arg: str) -> list[str]:
    if arg == "all":
        from oio_slam.sim.scenario import builtin_scenarios

        return list(builtin_scenarios())
    return [s for s in arg.split(",") if s]


def bench_scenario(scenario: str, trials: int, sensor: str, arm: ArmModel) -> dict:
    """The figures of one scenario (module docstring)."""
    timers = {a: ActionTimer() for a in ALGOS}
    for seed in range(trials):
        for algo in ALGOS:
            spec = TrialSpec(algo=algo, sensor=sensor, seed=seed, scenario=scenario)
            sim_trial(spec, on_pipeline=timers[algo].attach, arm_model=arm)
    figures: dict = {}
    for algo, tm in timers.items():
        figures[algo] = {}
        for c in CLOCKS:
            est, pol = tm.estimator_ms[c], tm.policy_ms[c]
            total = [e + p for e, p in zip(est, pol, strict=True)]
            figures[algo][c] = {
                "decision": _stats(total),
                "estimator": _stats(est),
                "landmark_init": _stats(tm.spawn_ms[c]),
                "policy": _stats(pol),
            }
    for c in CLOCKS:
        base = figures["sweep"][c]["decision"]
        for algo in ALGOS:
            d = figures[algo][c]["decision"]
            d["median_over_sweep"] = d["median_ms"] / max(base["median_ms"], 1e-9)
            d["p99_over_sweep"] = d["p99_ms"] / max(base["p99_ms"], 1e-9)
    return figures


def _print(scenario: str, figures: dict) -> None:
    for algo in ALGOS:
        w, c = figures[algo]["wall"], figures[algo]["cpu"]
        d = w["decision"]
        print(
            f"{scenario:11s} {algo:6s} wall: median {d['median_ms']:7.2f} ms  p99 "
            f"{d['p99_ms']:7.2f} ms  max {d['max_ms']:7.2f} ms  (x{d['median_over_sweep']:.0f} / "
            f"x{d['p99_over_sweep']:.0f} the sweep's) | estimator p99 "
            f"{w['estimator']['p99_ms']:6.2f} ms (initialisation "
            f"{w['landmark_init']['p99_ms']:6.2f}), policy p99 {w['policy']['p99_ms']:6.2f} ms"
            f" || cpu: median {c['decision']['median_ms']:6.2f} p99 "
            f"{c['decision']['p99_ms']:6.2f} (estimator p99 {c['estimator']['p99_ms']:6.2f}, "
            f"initialisation p99 {c['landmark_init']['p99_ms']:6.2f}, "
            f"policy median {c['policy']['median_ms']:5.2f} p99 {c['policy']['p99_ms']:5.2f}) ms",
            flush=True,
        )


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="seeds per policy (default 3)")
    ap.add_argument(
        "--scenario", default="default", help="a scenario, a comma-separated list, or all"
    )
    ap.add_argument("--sensor", default="mox", choices=("mox", "ec"))
    args = ap.parse_args(argv)
    arm = ArmModel.default()
    figures: dict = {
        "trials": args.trials,
        "sensor": args.sensor,
        "load_average_before": list(os.getloadavg()),
        "scenarios": {},
    }
    for scenario in _scenarios(args.scenario):
        figures["scenarios"][scenario] = bench_scenario(scenario, args.trials, args.sensor, arm)
        _print(scenario, figures["scenarios"][scenario])
    figures["load_average_after"] = list(os.getloadavg())
    print(
        "load average before "
        + " ".join(f"{v:.2f}" for v in figures["load_average_before"])
        + ", after "
        + " ".join(f"{v:.2f}" for v in figures["load_average_after"])
    )
    write("decision", figures)
    return figures


if __name__ == "__main__":
    main()
