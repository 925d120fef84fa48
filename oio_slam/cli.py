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
from importlib import resources
from pathlib import Path

from oio_slam import __version__
from oio_slam.errors import OioSlamError

logger = logging.getLogger("oio_slam.cli")

ALGOS = ("isam2", "ekf", "gradient", "beliefmap", "rl")
SENSORS = ("mox", "ec")


def _bench_names(kind: str):
    """--algos / --sensors of bench: the names a trial accepts (imported only when given)."""
    def parse(text: str) -> tuple[str, ...]:
        from oio_slam.app.bench import parse_names

        try:
            return parse_names(kind, text)
        except OioSlamError as e:
            raise argparse.ArgumentTypeError(str(e)) from e
    return parse


def build_parser() -> argparse.ArgumentParser:
    from oio_slam.control import train as train_mod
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
    r.add_argument("--dry-run", action="store_true",
                   help="with --arm: torque stays off, goals are not sent; reads and logs only")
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
    b.add_argument("--trials", type=int, default=20, help="trials per cell (default 20)")
    b.add_argument("--algos", type=_bench_names("algos"), metavar="A,B",
                   help="policies (default: every one a trial accepts)")
    b.add_argument("--sensors", type=_bench_names("sensors"), metavar="S,T",
                   help="sensor kinds (default: every one a trial accepts)")
    b.add_argument("--workers", type=int, default=None, help="local worker processes (default: CPU count)")
    b.add_argument("--scheduler", metavar="ADDRESS", help="run the trials on a Dask distributed cluster")
    b.add_argument("--out", type=Path, default=Path("out/bench-grid"))
    b.add_argument("--resume", action="store_true",
                   help="continue the grid in --out: run only trials without a row (crashed ones again)")
    b.add_argument("--seed", type=int, default=0, help="first trial seed (>= 0)")
    b.add_argument("--plume", metavar="MODULE:FACTORY", help="external plume model: factory(seed) -> PlumeModel")
    scenarios = resources.files("oio_slam") / "data" / "scenarios"
    names = ", ".join(sorted(p.name[:-5] for p in scenarios.iterdir() if p.name.endswith(".toml")))
    b.add_argument("--scenario", metavar="NAME|PATH", help=f"packaged scenario ({names}) or a TOML path")
    b.add_argument("--time-limit", type=float, metavar="S", help="override the scenario's time limit [s]")
    b.add_argument("--task", choices=("seek", "map"), default="seek",
                   help="seek the target (map: not implemented yet)")
    b.add_argument("--rl-model", type=Path)

    d = sub.add_parser("dataset", help="range-only SLAM on a public dataset")
    dsub = d.add_subparsers(dest="dataset", required=True, metavar="DATASET")
    pl = dsub.add_parser("plaza", help="CMU Plaza range-only SLAM (Plaza1, or a path)")
    pl.add_argument("path", nargs="?", default="Plaza1", help="Plaza1 / Plaza2, or PlazaN_.mat, or PlazaN_DR.txt")
    pl.add_argument("--json", type=Path, metavar="PATH")

    train_mod.add_parser(sub)
    _add_hw_parser(sub)
    _add_calibrate_parser(sub)

    view_commands.add_view_parser(sub)

    lg = sub.add_parser("log", help="trial log utilities")
    lsub = lg.add_subparsers(dest="log_command", required=True, metavar="LOGCOMMAND")
    rc = lsub.add_parser("recover", help="rewrite a truncated or damaged MCAP log, indexed")
    rc.add_argument("src", type=Path)
    rc.add_argument("dst", type=Path)
    info = lsub.add_parser("info", help="summarise a trial log")
    info.add_argument("log", type=Path)
    return p


def _servo_ids(text: str) -> tuple[int, ...]:
    from oio_slam.errors import ConfigError
    from oio_slam.hardware.cli import parse_ids

    try:
        return parse_ids(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--ids {text!r}: ")) from e


def _add_hw_parser(sub) -> None:
    """`hw scan`, `hw health`, `hw sim` (work in oio_slam.app.hw)."""
    hw = sub.add_parser("hw", help="hardware tools: Feetech servo bus, simulated devices")
    hsub = hw.add_subparsers(dest="hw_command", required=True, metavar="HWCOMMAND")
    port_help = "port URL, e.g. serial:///dev/ttyACM0, /dev/serial/by-id/..., /dev/pts/5"
    scan = hsub.add_parser("scan", help="list servos on a Feetech bus (id, model, position)")
    scan.add_argument("--port", required=True, help=port_help)
    scan.add_argument("--baud", type=int, default=1_000_000, help="bus speed (default 1000000)")
    scan.add_argument("--ids", type=_servo_ids, default="0-252",
                      help="ids to ping, e.g. 1-6 (default 0-252)")
    scan.add_argument("--timeout-s", type=float, default=0.01, help="wait per absent id [s]")
    health = hsub.add_parser("health", help="per servo: model, firmware, position, voltage, "
                             "temperature, load, current, errors; exit 1 when one is out of range")
    health.add_argument("--port", required=True, help=port_help)
    health.add_argument("--baud", type=int, default=1_000_000)
    health.add_argument("--ids", type=_servo_ids, help="servo ids, e.g. 1-6 (default: scan 0-252)")
    health.add_argument("--timeout-s", type=float, default=0.02, help="reply timeout [s]")
    health.add_argument("--watch", type=float, metavar="S", help="refresh every S seconds")
    health.add_argument("--count", type=int, metavar="N", help="with --watch: stop after N tables")
    health.add_argument("--model", type=int, default=777,
                        help="expected model number (default 777, STS3215; 0 accepts any)")
    sim = hsub.add_parser("sim", help="serve a simulated servo bus and sensor board on ptys "
                          "(prints their ports) until Ctrl-C")
    sim.add_argument("--seed", type=int, default=0, help="seed of the simulated world")
    sim.add_argument("--calibration", type=Path, help="LeRobot calibration JSON for the servos")


def _add_calibrate_parser(sub) -> None:
    """`calibrate` (work in oio_slam.app.calibrate)."""
    c = sub.add_parser("calibrate", help="fit the range model on a rig with a source at a known "
                       "position; write a calibration TOML")
    c.add_argument("--arm", required=True, metavar="URL", help="e.g. serial:///dev/ttyACM0")
    c.add_argument("--nose", required=True, metavar="URL", help="e.g. serial:///dev/ttyUSB0")
    c.add_argument("--source-at", required=True, metavar="X,Y,Z",
                   help="source position in the arm's base frame [m]")
    c.add_argument("--sensor", choices=SENSORS, default="mox")
    c.add_argument("--calibration", type=Path, help="LeRobot SO-101 calibration JSON")
    c.add_argument("--points", type=int, default=12, help="points visited around the source")
    c.add_argument("--hold-s", type=float, default=5.0, help="dwell at each point [s]")
    c.add_argument("--max-speed-deg-s", type=float, help="joint speed limit (default 10)")
    c.add_argument("--seed", type=int, default=0, help="seed of the point draw")
    c.add_argument("--out", type=Path, help="TOML to write (default calibration-SENSOR.toml)")


def _dispatch_calibrate(args: argparse.Namespace) -> int:
    from oio_slam.app import calibrate as cal

    plan = cal.CalibrationPlan(source_m=cal.parse_point(args.source_at), sensor=args.sensor,
                               n_points=args.points, hold_s=args.hold_s, seed=args.seed)
    return cal.calibrate(args.arm, args.nose, plan,
                         out_path=args.out or Path(f"calibration-{args.sensor}.toml"),
                         calibration=args.calibration, max_speed_deg_s=args.max_speed_deg_s,
                         out=sys.stdout)


def _dispatch_hw(args: argparse.Namespace) -> int:
    from oio_slam.app import hw

    if args.hw_command == "scan":
        return hw.scan(args.port, ids=args.ids, baud=args.baud,
                       timeout_s=args.timeout_s, out=sys.stdout, err=sys.stderr)
    if args.hw_command == "health":
        return hw.health(args.port, ids=args.ids,
                         baud=args.baud, timeout_s=args.timeout_s, watch_s=args.watch,
                         count=args.count, expected_model=args.model or None,
                         out=sys.stdout, err=sys.stderr)
    return hw.sim(seed=args.seed, calibration=args.calibration, out=sys.stdout)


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
        from oio_slam.app.bench import bench_command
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
        return _dispatch_hw(args)
    if args.command == "calibrate":
        return _dispatch_calibrate(args)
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
