"""The ideal-posterior check on trial logs: how much the readings tell about the source,
whatever the estimator (see oio_slam.app.ideal_posterior and docs/results/ideal-posterior.md).

    python scripts/ideal_posterior.py LOG.mcap... [--sigma honest|independent]
        [--lag-steps D] [--resolution M] [--observations logged|frontend] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", type=Path, help="trial logs (.mcap) with ground truth")
    p.add_argument(
        "--sigma",
        choices=("honest", "independent"),
        default="honest",
        help="honest: the model's effective sigma (correlated readings counted "
        "once); independent: the single-reading sigma",
    )
    p.add_argument(
        "--lag-steps",
        type=int,
        default=0,
        metavar="D",
        help="attach the observations of each action to the pose D actions earlier",
    )
    p.add_argument(
        "--resolution",
        type=float,
        default=0.02,
        metavar="M",
        help="grid spacing [m] (default 0.02)",
    )
    p.add_argument(
        "--observations",
        choices=("logged", "frontend"),
        default="logged",
        help="logged: the frontend observations in the log; frontend: re-run "
        "today's frontend on the logged raw samples",
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="write per-log results, per-action scores and the summary as JSON",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from oio_slam.app.ideal_posterior import (
        IdealPosteriorConfig,
        check_logs,
        format_results,
        results_json,
    )
    from oio_slam.errors import OioSlamError

    try:
        config = IdealPosteriorConfig(
            sigma=args.sigma, lag_steps=args.lag_steps, resolution_m=args.resolution
        )
        results = check_logs(args.logs, config, observations=args.observations)
    except OioSlamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_results(results, config))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results_json(results, config), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
