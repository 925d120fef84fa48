"""``oio-slam view LOG.mcap``: draw a recorded trial in rerun (save a .rrd, or show it)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

from oio_slam.errors import ConfigError

if TYPE_CHECKING:
    from oio_slam.viz.trial_viz import LiveMode


def view(
    log: Path,
    *,
    rrd: Path | None = None,
    live: LiveMode = "none",
    url: str | None = None,
    meshes: bool = True,
    collision_meshes: bool = False,
) -> int:
    """Draw the trial in log: to rrd and/or a live viewer (live: spawn, connect, serve).
    collision_meshes: the URDF's collision meshes too (the ones the safety checks use)."""
    from oio_slam.io.log import TrialLogReader
    from oio_slam.viz.from_log import log_trial
    from oio_slam.viz.trial_viz import TrialViz, VizConfig

    cfg = VizConfig(
        rrd_path=None if rrd is None else str(rrd),
        live=live,
        url=url,
        urdf_meshes=meshes,
        collision_meshes=collision_meshes,
        app_id="oio_slam_replay",
    )
    if collision_meshes and not meshes:
        raise ConfigError("--collision-meshes draws meshes: drop --no-meshes")
    if not cfg.enabled:
        raise ConfigError("nothing to do: give --rrd PATH, --spawn, --connect or --serve")
    if rrd is not None:
        from oio_slam.app.run import prepare_outputs

        prepare_outputs([rrd])
    reader = TrialLogReader(log)
    with TrialViz(cfg) as viz:
        n = log_trial(reader, viz)
    print(
        f"{log}: drew {n} joint states" + (f" -> {cfg.rrd_path}" if cfg.rrd_path else ""),
        file=sys.stdout,
    )
    return 0
