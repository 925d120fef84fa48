"""The ``oio-slam`` command.

Parsers only: each subcommand has an ``add_<command>_parser``; :func:`dispatch` turns the
parsed arguments into typed ones and calls one function of :mod:`oio_slam.app`. Domain errors
(OioSlamError) become one line on stderr and exit 1; bad usage exits 2 (argparse); success
exits 0. Logging is configured here and only here.

Building the parser imports no stage (no gtsam, rerun, scipy or pinocchio), so ``--help``,
``--version`` and usage errors answer at once; each command imports what it needs.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from oio_slam import __version__
from oio_slam.config import ALGOS, SENSORS, TASKS
from oio_slam.errors import OioSlamError

if TYPE_CHECKING:
    from oio_slam.viz.trial_viz import LiveMode

logger = logging.getLogger("oio_slam.cli")

ESTIMATORS = ("isam2", "batch", "ekf")

#: `oio-slam train` trains on worlds seed, seed + 1, ... (away from the benchmark's seeds).
DEFAULT_TRAIN_SEED = 100_000
DEFAULT_N_WORLDS = 4


# ---- argument types --------------------------------------------------------------------------
def seed_type(text: str) -> int:
    """A seed: an integer >= 0."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def point_type(text: str) -> tuple[float, float, float]:
    """X,Y,Z [m] (world frame: the robot base)."""
    import math

    try:
        xyz = tuple(float(s) for s in text.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise argparse.ArgumentTypeError(f"give three numbers X,Y,Z in metres, got {text!r}")
    return xyz


# ---- parsers ---------------------------------------------------------------------------------
def _verbose_parent() -> argparse.ArgumentParser:
    """-v / --verbose, accepted after the subcommand too."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=argparse.SUPPRESS,
        help="more log output (-vv for debug)",
    )
    return p


def add_rerun_args(p: argparse.ArgumentParser, *, live: bool = True) -> None:
    """--rrd PATH (alias --save) and, with live, the viewer flags."""
    g = p.add_argument_group("visualisation (rerun)")
    g.add_argument(
        "--rrd",
        "--save",
        dest="rrd",
        type=Path,
        metavar="PATH",
        default=None,
        help="write a rerun recording (.rrd)",
    )
    if not live:
        return
    m = g.add_mutually_exclusive_group()
    m.add_argument(
        "--spawn", action="store_true", help="open a local rerun viewer and stream to it"
    )
    m.add_argument(
        "--connect", action="store_true", help="stream to a running rerun viewer (see --url)"
    )
    m.add_argument("--serve", action="store_true", help="host a gRPC server and a web viewer")
    m.add_argument("--headless", action="store_true", help="no viewer (the default)")
    g.add_argument(
        "--url", default=None, help="rerun viewer URL for --connect (default: rerun's local one)"
    )


def _add_trial_args(p: argparse.ArgumentParser) -> None:
    """Flags a trial file also sets ([trial] table); given, they win over the file."""
    p.add_argument(
        "--config",
        type=Path,
        metavar="TRIAL.toml",
        help="trial configuration (see examples/trial.toml); flags override it",
    )
    p.add_argument(
        "--scenario",
        help="built-in scenario name or scenario TOML path (default: the "
        "paper's protocol on the SO-101)",
    )
    p.add_argument(
        "--range-calibration",
        type=Path,
        metavar="FILE",
        help="range-model calibration TOML (default: the packaged one of the scenario)",
    )


def add_run_parser(sub, parents) -> None:
    r = sub.add_parser(
        "run", parents=parents, help="one source-seeking trial (simulator by default)"
    )
    r.add_argument("--algo", choices=ALGOS, default=None, help="policy (default isam2)")
    r.add_argument("--sensor", choices=SENSORS, default=None, help="sensor kind (default mox)")
    r.add_argument("--seed", type=seed_type, default=None, help="trial seed, >= 0 (default 0)")
    _add_trial_args(r)
    r.add_argument(
        "--plume",
        metavar="MODULE:FACTORY",
        help="external plume model: factory(seed) -> PlumeModel",
    )
    r.add_argument("--log", type=Path, metavar="PATH.mcap", help="write the trial log (MCAP)")
    add_rerun_args(r)
    r.add_argument(
        "--collision-meshes",
        action="store_true",
        help="with --rrd or a viewer: also draw the URDF's collision meshes, which the safety "
        "checks use",
    )
    r.add_argument(
        "--json", type=Path, metavar="PATH", help="write the trial summary JSON ('-' for stdout)"
    )
    r.add_argument("--arm", metavar="URL", help="real arm, e.g. serial:///dev/ttyACM0")
    r.add_argument("--nose", metavar="URL", help="real sensor board, e.g. serial:///dev/ttyUSB0")
    r.add_argument(
        "--calibration", type=Path, help="LeRobot SO-101 arm calibration JSON (with --arm)"
    )
    r.add_argument(
        "--dry-run",
        action="store_true",
        help="with --arm: torque stays off, goals are not sent; reads and logs only",
    )
    r.add_argument(
        "--estop",
        choices=("auto", "stdin", "off"),
        default="auto",
        help="software emergency stop: auto (default) watches the terminal for q or space; "
        "stdin also a pipe (a line stops the run); off. A stop switches torque off, closes the "
        "log and exits with status 1",
    )
    r.add_argument(
        "--source-at",
        type=point_type,
        metavar="X,Y,Z",
        help="true source position [m], to score a hardware trial",
    )
    r.add_argument(
        "--urdf",
        type=Path,
        metavar="PATH",
        help="another arm (default: the SO-101); its fingertip frame and sensor mounts go in the "
        "[arm] table of --config",
    )
    r.add_argument("--rl-model", type=Path, help="trained RL table (.npz) for --algo rl")
    r.add_argument("--time-limit", type=float, help="override the scenario's time limit [s]")
    r.add_argument(
        "--success-radius",
        type=float,
        metavar="M",
        help="override the scenario's success radius [m] (the paper: 0.10)",
    )
    r.add_argument(
        "--task",
        choices=TASKS,
        default=None,
        help="seek: find the target and declare it (default); map: explore the whole time "
        "limit and score the landmark bank against every source (OSPA)",
    )
    r.add_argument(
        "--target-strength",
        type=float,
        metavar="DB",
        help="the target's source strength (the range model's A) [dB], if known: the bank's "
        "p_target favours landmarks of that strength (default: the strongest is the target)",
    )
    r.add_argument(
        "--sensor-lag-steps",
        type=int,
        default=None,
        metavar="D",
        help="attach each action's readings to the pose D actions earlier (sensor response lag)",
    )


def add_replay_parser(sub, parents) -> None:
    rp = sub.add_parser(
        "replay", parents=parents, help="re-run the frontend and an estimator on logged trials"
    )
    rp.add_argument("logs", type=Path, nargs="+", metavar="LOG.mcap")
    rp.add_argument("--estimator", choices=ESTIMATORS, default="isam2")
    rp.add_argument(
        "--json", type=Path, metavar="PATH", help="the replay JSON (one log; '-' for stdout)"
    )
    rp.add_argument(
        "--out", type=Path, metavar="DIR", help="one JSON per log and a table (replay.md)"
    )
    rp.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="with --out: replay in N local processes (default: one per core)",
    )
    rp.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="with --out: replay on this Dask scheduler (workers must see the logs)",
    )
    rp.add_argument(
        "--config",
        type=Path,
        metavar="TRIAL.toml",
        help="trial configuration: its [frontend] / [estimator] tables replace the log's",
    )
    rp.add_argument(
        "--range-calibration",
        type=Path,
        metavar="FILE",
        help="range-model calibration TOML (default: the one the log's trial used)",
    )
    add_rerun_args(rp, live=False)
    rp.add_argument(
        "--tum",
        type=Path,
        metavar="PATH",
        help="write the estimator's fingertip trajectory (TUM); the truth beside it "
        "(PATH.truth.tum) where the log has it",
    )
    rp.add_argument(
        "--landmarks",
        type=Path,
        metavar="PATH.csv",
        help="write the estimator's landmarks over time as CSV (t_s,j,x,y,z,sigma_m,rank)",
    )


def _bench_names(kind: str):
    """--algos / --sensors of bench: the names a trial accepts (imported only when given)."""

    def parse(text: str) -> tuple[str, ...]:
        from oio_slam.app.bench import parse_names

        try:
            return parse_names(kind, text)
        except OioSlamError as e:
            raise argparse.ArgumentTypeError(str(e)) from e

    return parse


def add_bench_parser(sub, parents) -> None:
    from importlib import resources

    b = sub.add_parser(
        "bench", parents=parents, help="the paper's experiment grid: algorithms x sensors x trials"
    )
    b.add_argument("--trials", type=int, default=20, help="trials per cell (default 20)")
    b.add_argument(
        "--algos",
        type=_bench_names("algos"),
        metavar="A,B",
        help="policies (default: every one a trial accepts)",
    )
    b.add_argument(
        "--sensors",
        type=_bench_names("sensors"),
        metavar="S,T",
        help="sensor kinds (default: every one a trial accepts)",
    )
    b.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: CPU count)"
    )
    b.add_argument(
        "--scheduler", metavar="ADDRESS", help="run the trials on a Dask distributed cluster"
    )
    b.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        default=Path("out/bench-grid"),
        help="where the results, summary.md and plots go (default out/bench-grid)",
    )
    b.add_argument(
        "--resume",
        action="store_true",
        help="continue the grid in --out: run only trials without a row (crashed ones again)",
    )
    b.add_argument("--seed", type=int, default=0, help="first trial seed (>= 0)")
    b.add_argument(
        "--plume",
        metavar="MODULE:FACTORY",
        help="external plume model: factory(seed) -> PlumeModel",
    )
    scenarios = resources.files("oio_slam") / "data" / "scenarios"
    names = ", ".join(sorted(p.name[:-5] for p in scenarios.iterdir() if p.name.endswith(".toml")))
    b.add_argument(
        "--scenario", metavar="NAME|PATH", help=f"packaged scenario ({names}) or a TOML path"
    )
    b.add_argument(
        "--time-limit", type=float, metavar="S", help="override the scenario's time limit [s]"
    )
    b.add_argument(
        "--task",
        choices=TASKS,
        default="seek",
        help="seek: find the target and declare it; map: explore the whole time limit and "
        "score the landmark bank against every source (OSPA)",
    )
    b.add_argument("--rl-model", type=Path, help="trained RL table (.npz) for the rl policy")
    b.add_argument(
        "--config",
        type=Path,
        metavar="TRIAL.toml",
        help="trial configuration applied to every trial (as for run); the grid's flags win",
    )
    b.add_argument(
        "--range-calibration",
        type=Path,
        action="append",
        metavar="FILE",
        help="range-model calibration TOML, one per sensor kind of the grid (repeat the flag; "
        "default: the packaged ones of the scenario)",
    )
    b.add_argument(
        "--shuffle-readings",
        action="store_true",
        help="ablation: shuffle each trial's readings in time (each from a random earlier moment)",
    )


def add_dataset_parser(sub, parents) -> None:
    d = sub.add_parser("dataset", parents=parents, help="range-only SLAM on a public dataset")
    dsub = d.add_subparsers(dest="dataset", required=True, metavar="DATASET")
    pl = dsub.add_parser(
        "plaza", parents=parents, help="CMU Plaza range-only SLAM (Plaza1, or a path)"
    )
    pl.add_argument(
        "path",
        nargs="?",
        default="Plaza1",
        help="Plaza1 / Plaza2, or PlazaN_.mat, or PlazaN_DR.txt",
    )
    pl.add_argument("--json", type=Path, metavar="PATH")
    pl.add_argument(
        "--robust",
        choices=("none", "huber", "cauchy", "dcs"),
        default="none",
        help="robust kernel on the ranges (default none: the Plaza ranges have no outliers)",
    )
    pl.add_argument(
        "--previous",
        action="store_true",
        help="the previous pipeline (Python RSSI factors, ranges on the pose before them)",
    )


def add_train_parser(sub, parents) -> None:
    p = sub.add_parser(
        "train",
        parents=parents,
        help="train the RL baseline (Expected SARSA and Q-learning) and save it as .npz",
        description="Train tabular Expected SARSA and Q-learning on a fingertip grid in a plume "
        "(grid-level environment, not the full arm simulator); writes expected_sarsa.npz, "
        "q_learning.npz, learning_curves.png and train.json.",
    )
    p.add_argument(
        "--out", type=Path, default=Path("out/rl"), help="output directory (default out/rl)"
    )
    p.add_argument(
        "--seed",
        type=seed_type,
        default=DEFAULT_TRAIN_SEED,
        help=f"worlds are seed, seed+1, ... (default {DEFAULT_TRAIN_SEED}, away from "
        "the benchmark's trial seeds)",
    )
    p.add_argument(
        "--worlds",
        type=_positive_int,
        default=DEFAULT_N_WORLDS,
        help=f"plume realisations to train on (default {DEFAULT_N_WORLDS})",
    )
    p.add_argument("--episodes", type=_positive_int, default=1000)
    p.add_argument("--steps", type=_positive_int, default=100)
    p.add_argument(
        "--plume",
        default=None,
        metavar="MODULE:FACTORY",
        help="plume factory(seed) to train in (default: the simulator's scenario)",
    )
    p.add_argument(
        "--scenario",
        default="default",
        help="built-in scenario name or .toml path, when --plume is not given",
    )
    p.add_argument(
        "--sensor",
        choices=SENSORS,
        default="mox",
        help="sensor kind whose cross-sensitivities weight the plume (default mox)",
    )
    p.add_argument(
        "--cell-m",
        type=float,
        default=None,
        help="grid cell size [m] (default: the environment's, 0.04)",
    )
    p.add_argument(
        "--threshold-ppm",
        type=float,
        default=None,
        help="in-plume threshold [ppm] (default: 10%% of the peak mean)",
    )
    p.add_argument(
        "--threshold-fraction",
        type=float,
        default=None,
        help="in-plume threshold as a fraction of the peak mean concentration, when "
        "--threshold-ppm is not given (default 0.1)",
    )


def _servo_ids(text: str) -> tuple[int, ...]:
    from oio_slam.errors import ConfigError
    from oio_slam.hardware.cli import parse_ids

    try:
        return parse_ids(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--ids {text!r}: ")) from e


def add_hw_parser(sub, parents) -> None:
    """`hw scan`, `hw health`, `hw sim` (work in oio_slam.app.hw)."""
    hw = sub.add_parser(
        "hw", parents=parents, help="hardware tools: Feetech servo bus, simulated devices"
    )
    hsub = hw.add_subparsers(dest="hw_command", required=True, metavar="HWCOMMAND")
    port_help = "port URL, e.g. serial:///dev/ttyACM0, /dev/serial/by-id/..., /dev/pts/5"
    scan = hsub.add_parser(
        "scan", parents=parents, help="list servos on a Feetech bus (id, model, position)"
    )
    scan.add_argument("--port", required=True, help=port_help)
    scan.add_argument("--baud", type=int, default=1_000_000, help="bus speed (default 1000000)")
    scan.add_argument(
        "--ids", type=_servo_ids, default="0-252", help="ids to ping, e.g. 1-6 (default 0-252)"
    )
    scan.add_argument("--timeout-s", type=float, default=0.01, help="wait per absent id [s]")
    health = hsub.add_parser(
        "health",
        parents=parents,
        help="per servo: model, firmware, position, voltage, temperature, "
        "load, current, errors; exit 1 when one is out of range",
    )
    health.add_argument("--port", required=True, help=port_help)
    health.add_argument("--baud", type=int, default=1_000_000)
    health.add_argument("--ids", type=_servo_ids, help="servo ids, e.g. 1-6 (default: scan 0-252)")
    health.add_argument("--timeout-s", type=float, default=0.02, help="reply timeout [s]")
    health.add_argument("--watch", type=float, metavar="S", help="refresh every S seconds")
    health.add_argument("--count", type=int, metavar="N", help="with --watch: stop after N tables")
    health.add_argument(
        "--model",
        type=int,
        default=777,
        help="expected model number (default 777, STS3215; 0 accepts any)",
    )
    sim = hsub.add_parser(
        "sim",
        parents=parents,
        help="serve a simulated servo bus and sensor board on ptys "
        "(prints their ports) until Ctrl-C",
    )
    sim.add_argument("--seed", type=seed_type, default=0, help="seed of the simulated world")
    sim.add_argument("--calibration", type=Path, help="LeRobot calibration JSON for the servos")


def add_calibrate_parser(sub, parents) -> None:
    """`calibrate` (work in oio_slam.app.calibrate)."""
    c = sub.add_parser(
        "calibrate",
        parents=parents,
        help="fit the range model on a rig with a source at a known position; "
        "write a calibration TOML",
    )
    c.add_argument("--arm", required=True, metavar="URL", help="e.g. serial:///dev/ttyACM0")
    c.add_argument("--nose", required=True, metavar="URL", help="e.g. serial:///dev/ttyUSB0")
    c.add_argument(
        "--source-at",
        required=True,
        metavar="X,Y,Z",
        help="source position in the arm's base frame [m]",
    )
    c.add_argument("--sensor", choices=SENSORS, default="mox")
    c.add_argument("--calibration", type=Path, help="LeRobot SO-101 calibration JSON")
    c.add_argument("--points", type=int, default=12, help="points visited around the source")
    c.add_argument("--hold-s", type=float, default=5.0, help="dwell at each point [s]")
    c.add_argument("--max-speed-deg-s", type=float, help="joint speed limit (default 10)")
    c.add_argument("--seed", type=seed_type, default=0, help="seed of the point draw")
    c.add_argument("--out", type=Path, help="TOML to write (default calibration-SENSOR.toml)")


def add_view_parser(sub, parents) -> None:
    p = sub.add_parser(
        "view",
        parents=parents,
        help="turn a trial log (.mcap) into a rerun recording (--rrd) or show it (--spawn)",
        description="Read a trial log and draw it in rerun: the arm from its URDF, tool-point "
        "trajectories, signals, landmark ellipsoids and the true source.",
    )
    p.add_argument("log", type=Path, help="trial log (.mcap)")
    p.add_argument(
        "--no-meshes", action="store_true", help="draw the arm's frames only (smaller .rrd)"
    )
    p.add_argument(
        "--collision-meshes",
        action="store_true",
        help="also draw the URDF's collision meshes, which the safety checks use (larger .rrd)",
    )
    add_rerun_args(p)


def add_log_parser(sub, parents) -> None:
    lg = sub.add_parser("log", parents=parents, help="trial log utilities")
    lsub = lg.add_subparsers(dest="log_command", required=True, metavar="LOGCOMMAND")
    rc = lsub.add_parser(
        "recover", parents=parents, help="rewrite a truncated or damaged MCAP log, indexed"
    )
    rc.add_argument("src", type=Path)
    rc.add_argument("dst", type=Path)
    info = lsub.add_parser("info", parents=parents, help="summarise a trial log")
    info.add_argument("log", type=Path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="oio-slam",
        description="Olfactory inertial odometry: find an odour source with a robot arm.",
    )
    p.add_argument("--version", action="version", version=f"oio-slam {__version__}")
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parents = [_verbose_parent()]
    for add in (
        add_run_parser,
        add_replay_parser,
        add_bench_parser,
        add_dataset_parser,
        add_train_parser,
        add_hw_parser,
        add_calibrate_parser,
        add_view_parser,
        add_log_parser,
    ):
        add(sub, parents)
    return p


# ---- dispatch: typed arguments to oio_slam.app -------------------------------------------------
def _str(v: object) -> str | None:
    return None if v is None else str(v)


def _live(args: argparse.Namespace) -> LiveMode:
    return (
        "serve" if args.serve else "connect" if args.connect else "spawn" if args.spawn else "none"
    )


def _run(args: argparse.Namespace) -> int:
    from oio_slam.app.pipeline import load_trial_config
    from oio_slam.app.run import Hardware, Outputs, run

    config = load_trial_config(
        args.config,
        algo=args.algo,
        sensor=args.sensor,
        seed=args.seed,
        scenario=args.scenario,
        plume=args.plume,
        rl_model=_str(args.rl_model),
        time_limit_s=args.time_limit,
        success_radius_m=args.success_radius,
        sensor_lag_steps=args.sensor_lag_steps,
        range_calibration=_str(args.range_calibration),
        source_at=args.source_at,
        urdf=_str(args.urdf),
        task=args.task,
        target_strength_db=args.target_strength,
    )
    hardware = None
    if args.arm or args.nose:
        hardware = Hardware(
            arm=args.arm, nose=args.nose, calibration=args.calibration, dry_run=args.dry_run
        )
    outputs = Outputs(
        json=args.json,
        log=args.log,
        rrd=args.rrd,
        live=_live(args),
        url=args.url,
        collision_meshes=args.collision_meshes,
    )
    run(config, outputs, hardware, estop=args.estop)
    return 0


def _replay(args: argparse.Namespace) -> int:
    from oio_slam.app.replay import ReplayOptions, replay_command

    options = ReplayOptions(
        estimator=args.estimator,
        range_calibration=_str(args.range_calibration),
        tum=args.tum,
        rrd=args.rrd,
        landmarks_csv=args.landmarks,
    )
    return replay_command(
        args.logs,
        options,
        json_path=args.json,
        out_dir=args.out,
        config=args.config,
        workers=args.workers,
        scheduler=args.scheduler,
    )


def _bench(args: argparse.Namespace) -> int:
    from oio_slam.app.bench import bench_command

    bench_command(args)
    return 0


def _dataset(args: argparse.Namespace) -> int:
    from oio_slam.app.plaza import PlazaConfig, plaza_command
    from oio_slam.errors import ConfigError

    if args.previous:
        if args.robust != "none":
            raise ConfigError("dataset plaza: --previous has its own kernel; drop --robust")
        config = PlazaConfig.previous_setting()
    else:
        config = PlazaConfig(robust=args.robust)
    plaza_command(args.path, json_path=args.json, config=config)
    return 0


def _train(args: argparse.Namespace) -> int:
    from oio_slam.app.train import TrainOptions, train_command

    return train_command(
        TrainOptions(
            out=args.out,
            seed=args.seed,
            worlds=args.worlds,
            episodes=args.episodes,
            steps=args.steps,
            plume=args.plume,
            scenario=args.scenario,
            sensor=args.sensor,
            cell_m=args.cell_m,
            threshold_ppm=args.threshold_ppm,
            threshold_fraction=args.threshold_fraction,
        )
    )


def _hw(args: argparse.Namespace) -> int:
    from oio_slam.app import hw

    if args.hw_command == "scan":
        return hw.scan(
            args.port,
            ids=args.ids,
            baud=args.baud,
            timeout_s=args.timeout_s,
            out=sys.stdout,
            err=sys.stderr,
        )
    if args.hw_command == "health":
        return hw.health(
            args.port,
            ids=args.ids,
            baud=args.baud,
            timeout_s=args.timeout_s,
            watch_s=args.watch,
            count=args.count,
            expected_model=args.model or None,
            out=sys.stdout,
            err=sys.stderr,
        )
    return hw.sim(seed=args.seed, calibration=args.calibration, out=sys.stdout)


def _calibrate(args: argparse.Namespace) -> int:
    from oio_slam.app import calibrate as cal

    plan = cal.CalibrationPlan(
        source_m=cal.parse_point(args.source_at),
        sensor=args.sensor,
        n_points=args.points,
        hold_s=args.hold_s,
        seed=args.seed,
    )
    return cal.calibrate(
        args.arm,
        args.nose,
        plan,
        out_path=args.out or Path(f"calibration-{args.sensor}.toml"),
        calibration=args.calibration,
        max_speed_deg_s=args.max_speed_deg_s,
        out=sys.stdout,
    )


def _view(args: argparse.Namespace) -> int:
    from oio_slam.app.view import view

    return view(
        args.log,
        rrd=args.rrd,
        live=_live(args),
        url=args.url,
        meshes=not args.no_meshes,
        collision_meshes=args.collision_meshes,
    )


def _log(args: argparse.Namespace) -> int:
    from oio_slam.app.logs import log_info, recover_log

    if args.log_command == "recover":
        return recover_log(args.src, args.dst)
    return log_info(args.log)


_COMMANDS = {
    "run": _run,
    "replay": _replay,
    "bench": _bench,
    "dataset": _dataset,
    "train": _train,
    "hw": _hw,
    "calibrate": _calibrate,
    "view": _view,
    "log": _log,
}


def dispatch(args: argparse.Namespace) -> int:
    return _COMMANDS[args.command](args)


def _setup_logging(verbosity: int) -> None:
    level = logging.WARNING if verbosity == 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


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
    except BrokenPipeError:
        # the reader of stdout went away (`oio-slam log info LOG | head`): stop quietly, as a
        # command killed by SIGPIPE would; what is still buffered goes nowhere
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
