"""CLI pieces of oio_slam.viz for the lead to wire into oio_slam/cli.py.

    from oio_slam.viz import commands as viz_commands
    viz_commands.add_view_parser(subparsers)     # `oio-slam view LOG.mcap [--rrd OUT] [--spawn ...]`
    return viz_commands.run_view(args)

add_rerun_args(parser) (oio_slam.viz) adds --rrd/--save, --spawn, --connect/--url, --serve,
--headless to `run` and `replay`; VizConfig.from_args(args) turns them into a config.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oio_slam.errors import ConfigError
from oio_slam.io.log import TrialLogReader
from oio_slam.viz.from_log import log_trial
from oio_slam.viz.trial_viz import TrialViz, VizConfig, add_rerun_args


def add_view_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add `view LOG.mcap`: show or save a recorded trial in rerun."""
    p = subparsers.add_parser(
        "view",
        help="turn a trial log (.mcap) into a rerun recording (--rrd) or show it (--spawn)",
        description="Read a trial log and draw it in rerun: the arm from its URDF, tool-point "
        "trajectories, signals, landmark ellipsoids and the true source.",
    )
    p.add_argument("log", type=Path, help="trial log (.mcap)")
    p.add_argument("--no-meshes", action="store_true", help="draw the arm's frames only (smaller .rrd)")
    add_rerun_args(p)
    return p


def run_view(args: argparse.Namespace) -> int:
    cfg = VizConfig.from_args(args, urdf_meshes=not args.no_meshes, app_id="oio_slam_replay")
    if not cfg.enabled:
        raise ConfigError("nothing to do: give --rrd PATH, --spawn, --connect or --serve")
    reader = TrialLogReader(args.log)
    with TrialViz(cfg) as viz:
        n = log_trial(reader, viz)
    print(f"{args.log}: drew {n} joint states" + (f" -> {cfg.rrd_path}" if cfg.rrd_path else ""), file=sys.stdout)
    return 0
