"""Many logged trials re-optimised at once: `oio-slam replay LOG... --estimator batch --out DIR`.

    nice -n 10 .venv/bin/python benchmarks/bench_replay.py [--trials 100] [--workers 2]
        [--log-dir out/bench/replay_logs] [--estimator batch]

Records --trials default simulated trials (`oio-slam run --seed K --log ...`, seeds 0..N-1,
in --workers processes) into --log-dir unless their logs are there already, then replays all
of them with the chosen estimator through oio_slam.app.replay.replay_many in --workers
processes and once in one process (the same run), and writes out/bench/replay.json: wall
time, per-log wall time (median, max), the speed-up of the workers, the skipped logs.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _common import OUT, write

from oio_slam.app.replay import ReplayOptions, replay_many


def record(args: tuple[int, Path]) -> Path:
    from oio_slam.cli import main

    seed, path = args
    if not path.exists():
        tmp = path.with_suffix(".part.mcap")
        if main(["run", "--seed", str(seed), "--log", str(tmp)]) != 0:
            raise SystemExit(f"trial seed {seed} failed")
        tmp.rename(path)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--log-dir", type=Path, default=OUT / "replay_logs")
    ap.add_argument("--estimator", default="batch", choices=("batch", "isam2", "ekf"))
    ap.add_argument(
        "--no-sequential", action="store_true", help="skip the one-process replay (the ratio)"
    )
    args = ap.parse_args()
    args.log_dir.mkdir(parents=True, exist_ok=True)
    paths = [args.log_dir / f"trial_default_seed{k:03d}.mcap" for k in range(args.trials)]
    t0 = time.perf_counter()
    todo = [(k, p) for k, p in enumerate(paths) if not p.exists()]
    if todo:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            list(pool.map(record, todo))
    record_s = time.perf_counter() - t0
    opts = ReplayOptions(estimator=args.estimator)
    runs = {}
    for workers in (args.workers,) if args.no_sequential else (args.workers, 1):
        out = OUT / f"replay_{args.estimator}_w{workers}"
        t0 = time.perf_counter()
        results, problems = replay_many(paths, opts, out, workers=workers)
        wall = time.perf_counter() - t0
        per = np.array([r["wall_s"] for r in results])
        runs[workers] = {
            "wall_s": wall,
            "per_log_wall_s_median": float(np.median(per)) if len(per) else None,
            "per_log_wall_s_max": float(np.max(per)) if len(per) else None,
            "n_replayed": len(results),
            "skipped": problems,
            "n_poses_total": int(sum(r["n_poses"] for r in results)),
        }
        print(
            f"{len(results)} logs replayed with {args.estimator} in {workers} process(es): "
            f"{wall:.1f} s wall (per log median {runs[workers]['per_log_wall_s_median']:.2f} s), "
            f"{len(problems)} skipped",
            flush=True,
        )
    fig = {
        "trials": args.trials,
        "estimator": args.estimator,
        "workers": args.workers,
        "record_s": record_s,
        "n_recorded_now": len(todo),
        "runs": {str(k): v for k, v in runs.items()},
    }
    if 1 in runs and args.workers in runs and args.workers != 1:
        fig["speedup"] = runs[1]["wall_s"] / runs[args.workers]["wall_s"]
    write("replay", fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
