"""Decision time per action: estimator + policy wall time in simulated trials.

For each seed, one trial per policy (``isam2``, ``ekf``: the active seeker on its estimator;
``sweep``: the baseline without an estimator), interleaved so that machine load hits every
policy alike. Per policy: the median and the 99th percentile over all actions of the loop's
decision time (TrialOutcome.decision_ms: the estimator's step and bank plus the policy's act),
split into the estimator part and the policy part, and the ratio of each policy's median and
p99 to the sweep's in the same run. Target: p99 <= 50 ms.

Usage: python benchmarks/bench_decision.py [--trials N] [--scenario NAME] [--sensor mox|ec]
Figures are printed and written to out/bench/decision.json. No wall time is asserted anywhere.
"""

from __future__ import annotations

import argparse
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


class ActionTimer:
    """Wall time [ms] per action of the estimator (add_step, bank, propose: summed until the
    policy acts) and of the policy's act; attach() wraps a pipeline's stages."""

    def __init__(self) -> None:
        self.estimator_ms: list[float] = []
        self.policy_ms: list[float] = []
        self._est = 0.0

    def attach(self, pipe) -> None:
        if pipe.estimator is not None:
            for name in ("add_step", "bank", "propose"):
                if hasattr(pipe.estimator, name):
                    self._wrap(pipe.estimator, name, policy=False)
        self._wrap(pipe.policy, "act", policy=True)

    def _wrap(self, obj, name: str, policy: bool) -> None:
        fn = getattr(obj, name)

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                ms = 1e3 * (time.perf_counter() - t0)
                if policy:
                    self.policy_ms.append(ms)
                    self.estimator_ms.append(self._est)
                    self._est = 0.0
                else:
                    self._est += ms

        setattr(obj, name, wrapper)


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="seeds per policy (default 3)")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--sensor", default="mox", choices=("mox", "ec"))
    args = ap.parse_args(argv)
    arm = ArmModel.default()
    timers = {a: ActionTimer() for a in ALGOS}
    for seed in range(args.trials):
        for algo in ALGOS:
            spec = TrialSpec(algo=algo, sensor=args.sensor, seed=seed, scenario=args.scenario)
            sim_trial(spec, on_pipeline=timers[algo].attach, arm_model=arm)
    figures: dict = {"trials": args.trials, "scenario": args.scenario, "sensor": args.sensor}
    for algo, tm in timers.items():
        total = [e + p for e, p in zip(tm.estimator_ms, tm.policy_ms, strict=True)]
        figures[algo] = {
            "decision": _stats(total),
            "estimator": _stats(tm.estimator_ms),
            "policy": _stats(tm.policy_ms),
        }
    base = figures["sweep"]["decision"]
    for algo in ALGOS:
        d = figures[algo]["decision"]
        d["median_over_sweep"] = d["median_ms"] / max(base["median_ms"], 1e-9)
        d["p99_over_sweep"] = d["p99_ms"] / max(base["p99_ms"], 1e-9)
        print(
            f"{algo:6s} decision median {d['median_ms']:7.2f} ms  p99 {d['p99_ms']:7.2f} ms  "
            f"max {d['max_ms']:7.2f} ms  (x{d['median_over_sweep']:.0f} / "
            f"x{d['p99_over_sweep']:.0f} the sweep's) | estimator p99 "
            f"{figures[algo]['estimator']['p99_ms']:6.2f} ms, policy p99 "
            f"{figures[algo]['policy']['p99_ms']:6.2f} ms"
        )
    write("decision", figures)
    return figures


if __name__ == "__main__":
    main()
