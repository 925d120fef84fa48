"""CLI pieces of oio_slam.io for the lead to wire into oio_slam/cli.py.

    from oio_slam.io import commands as io_commands
    io_commands.add_recover_parser(subparsers)   # adds `oio-slam recover SRC DST`
    ...
    return io_commands.run_recover(args)          # when args.command == "recover"

or call cmd_recover(src, dst) directly. Exit status: 0 recovered, 1 clean error (one line
on stderr, via the CLI's OioSlamError handling: LogError propagates).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oio_slam.io.log import recover


def add_recover_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `recover` subcommand: rewrite a truncated/damaged trial log indexed."""
    p = subparsers.add_parser(
        "recover",
        help="repair a truncated or damaged trial log (.mcap) into a new, indexed file",
        description="Read every record that can be read from SRC (a trial log cut short by a "
        "crash or partly corrupt) and write them, in order, to DST as an intact, indexed MCAP.",
    )
    p.add_argument("src", type=Path, help="damaged trial log")
    p.add_argument("dst", type=Path, help="repaired log to write (must differ from SRC)")
    return p


def cmd_recover(src: str | Path, dst: str | Path) -> int:
    """Recover src into dst and print what was kept. Raises LogError on failure."""
    report = recover(src, dst)
    print(report.describe(), file=sys.stdout)
    return 0


def run_recover(args: argparse.Namespace) -> int:
    return cmd_recover(args.src, args.dst)
