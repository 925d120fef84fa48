"""``oio-slam log recover`` and ``oio-slam log info``: trial log utilities.

Exit status: 0 on success; a LogError propagates for the CLI to report (exit 1, one line).
"""

from __future__ import annotations

import sys
from pathlib import Path

from oio_slam.io.log import recover


def recover_log(src: str | Path, dst: str | Path) -> int:
    """Recover src into dst (an intact, indexed MCAP) and print what was kept."""
    report = recover(src, dst)
    print(report.describe(), file=sys.stdout)
    return 0


#: the name of the function this module held before `log recover` became a subcommand
cmd_recover = recover_log


def log_info(path: str | Path) -> int:
    """Print a trial log's description (state, time span, topics, metadata, damage)."""
    from oio_slam.io import describe_log

    print(describe_log(path))
    return 0
