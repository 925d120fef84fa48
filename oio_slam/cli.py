"""The ``oio-slam`` command [contract: ARCHITECTURE.md section 3].

The parser is kept apart from the work: each subcommand parses its arguments here and calls
one function elsewhere. Domain errors (OioSlamError) become one line on stderr and exit 1;
bad usage exits 2 (argparse); success exits 0. Logging is configured here and only here.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from oio_slam import __version__
from oio_slam.errors import OioSlamError

logger = logging.getLogger("oio_slam.cli")

ALGOS = ("isam2", "ekf", "sweep", "gradient", "beliefmap", "rl", "infotaxis")
SENSORS = ("mox", "ec")


def _csv_choice(choices: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(s.strip() for s in text.split(",") if s.strip())
        bad = [s for s in items if s not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {','.join(choices)} (comma-separated), got {text!r}")
        return items
    return parse


def build_parser() -> argparse.ArgumentParser:
    from oio_slam.control import train as train_mod
    from oio_slam.hardware import cli as hw_cli
    from oio_slam.viz import add_rerun_args
    from oio_slam.viz import commands as view_commands

    p = argparse.ArgumentParser(prog="oio-slam", description="Olfactory inertial odometry: find an odour source with a robot arm.")
    p.add_argument("--version", action="version", version=f"oio-slam {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="one source-seeking trial (simulator by default)")
    r.add_argument("--algo", choices=ALGOS, default="isam2")
    r.add_argument("--sensor", choices=SENSORS, default="mox")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--scenario", type=Path, help="scenario TOML (default: the paper's protocol on the SO-101)")
    r.add_argument("--plume", metavar="MODULE:FACTORY", help="external plume model: factory(seed) -> PlumeModel")
    r.add_argument("--log", type=Path, metavar="PATH.mcap", help="write the trial log (MCAP)")
    add_rerun_args(r)
    r.add_argument("--json", type=Path, metavar="PATH", help="write the trial summary JSON ('-' for stdout)")
    r.add_argument("--arm", metavar="URL", help="real arm, e.g. serial:///dev/ttyACM0")
    r.add_argument("--nose", metavar="URL", help="real sensor board, e.g. serial:///dev/ttyUSB0")
    r.add_argument("--calibration", type=Path, help="LeRobot SO-101 calibration JSON (with --arm)")
    r.add_argument("--rl-model", type=Path, help="trained RL table (.npz) for --algo rl")
    r.add_argument("--time-limit", type=float, help="override the scenario's time limit [s]")
    r.add_argument("--success-radius", type=float, metavar="M",
                   help="override the scenario's success radius [m] (the paper: 0.10)")
    r.add_argument("--sensor-lag-steps", type=int, default=0, metavar="D",
                   help="attach each action's readings to the pose D actions earlier (sensor response lag)")

    rp = sub.add_parser("replay", help="re-run the frontend and an estimator on a logged trial")
    rp.add_argument("log", type=Path, metavar="LOG.mcap")
    rp.add_argument("--estimator", choices=("isam2", "batch", "ekf"), default="isam2")
    rp.add_argument("--json", type=Path, metavar="PATH")
    add_rerun_args(rp)
    rp.add_argument("--tum", type=Path, metavar="PATH", help="write the fingertip trajectory (TUM format)")

    b = sub.add_parser("bench", help="the paper's experiment grid: algorithms x sensors x trials")
    b.add_argument("--trials", type=int, default=5)
    b.add_argument("--algos", type=_csv_choice(ALGOS), default=ALGOS)
    b.add_argument("--sensors", type=_csv_choice(SENSORS), default=SENSORS)
    b.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count)")
    b.add_argument("--scheduler", metavar="ADDRESS", help="run the trials on a Dask distributed cluster")
    b.add_argument("--out", type=Path, default=Path("out/bench-grid"))
    b.add_argument("--seed", type=int, default=0, help="first trial seed")
    b.add_argument("--plume", metavar="MODULE:FACTORY")
    b.add_argument("--scenario", help="built-in scenario name (default, wide, distractors, steady) or TOML path")
    b.add_argument("--rl-model", type=Path)

    d = sub.add_parser("dataset", help="range-only SLAM on a public dataset")
    dsub = d.add_subparsers(dest="dataset", required=True, metavar="DATASET")
    pl = dsub.add_parser("plaza", help="CMU Plaza range-only SLAM (Plaza1, or a path)")
    pl.add_argument("path", nargs="?", default="Plaza1", help="Plaza1 / Plaza2, or PlazaN_.mat, or PlazaN_DR.txt")
    pl.add_argument("--json", type=Path, metavar="PATH")

    train_mod.add_parser(sub)
    hw_cli.add_parser(sub)

    view_commands.add_view_parser(sub)

    lg = sub.add_parser("log", help="trial log utilities")
    lsub = lg.add_subparsers(dest="log_command", required=True, metavar="LOGCOMMAND")
    rc = lsub.add_parser("recover", help="rewrite a truncated or damaged MCAP log, indexed")
    rc.add_argument("src", type=Path)
    rc.add_argument("dst", type=Path)
    info = lsub.add_parser("info", help="summarise a trial log")
    info.add_argument("log", type=Path)
    return p


def _write_json(obj: dict, dest: Path | None) -> None:
    if dest is None:
        return
    text = json.dumps(obj, indent=2, allow_nan=False)
    if str(dest) == "-":
        sys.stdout.write(text + "\n")
    else:
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text + "\n")


def _setup_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity == 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def dispatch(args: argparse.Namespace) -> int:
    if args.command == "run":
        from oio_slam.app import run_command
        summary = run_command(args)
        _write_json(summary, args.json)
        return 0
    if args.command == "replay":
        from oio_slam.app import replay_command
        _write_json(replay_command(args), args.json)
        return 0
    if args.command == "bench":
        from oio_slam.control.bench import bench_command
        bench_command(args)
        return 0
    if args.command == "dataset":
        from oio_slam.io.plaza import run_plaza
        result = run_plaza(args.path)
        print(f"{result['dataset']}: {result['n_poses']} poses, {result['n_ranges']} ranges, "
              f"landmark RMSE {result['landmark_rmse_m']:.3f} m, ATE {result['ate_m']:.3f} m, {result['wall_s']:.1f} s")
        _write_json(result, args.json)
        return 0
    if args.command == "train":
        from oio_slam.app import train_command
        return train_command(args)
    if args.command == "hw":
        from oio_slam.app import hw_scan_command
        return hw_scan_command(args)
    if args.command == "view":
        from oio_slam.viz.commands import run_view
        return run_view(args)
    if args.command == "log":
        from oio_slam.app import log_command
        return log_command(args)
    raise AssertionError(args.command)  # argparse guarantees a known command


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return dispatch(args)
    except OioSlamError as e:
        print(f"oio-slam: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("oio-slam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
