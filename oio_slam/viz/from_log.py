"""Turn a recorded trial log (MCAP) into a rerun recording.

rerun cannot decode our JSON channels itself, so this reads the log with TrialLogReader and
feeds TrialViz: the arm moving (joint states -> URDF joint transforms, tool points from
kinematics), raw / filtered / bout signals, landmark banks, commands and the true source.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from oio_slam.errors import KinematicsError
from oio_slam.io.log import (
    TOPIC_BANK,
    TOPIC_COMMAND,
    TOPIC_JOINT_STATE,
    TOPIC_OBSERVATION,
    TOPIC_SENSOR_SAMPLE,
    TrialLogReader,
)
from oio_slam.kinematics import ArmModel
from oio_slam.viz.trial_viz import TrialViz, VizConfig

logger = logging.getLogger(__name__)


def log_trial(reader: TrialLogReader, viz: TrialViz, arm: ArmModel | None = None) -> int:
    """Feed every record of `reader` to `viz` in log order; returns the number of joint
    states drawn. `arm` (default: ArmModel.default()) gives the fingertip/sensor points."""
    arm = arm or ArmModel.default()
    viz.log_arm(joint_names=arm.joint_names)
    if reader.has_truth:
        viz.log_truth(reader.truth.sources_m)
    k = 0
    n_bad = 0
    for e in reader.records(
        [TOPIC_JOINT_STATE, TOPIC_SENSOR_SAMPLE, TOPIC_OBSERVATION, TOPIC_BANK, TOPIC_COMMAND]
    ):
        v = e.value
        if e.topic == TOPIC_JOINT_STATE:
            try:
                viz.log_step(k, v.t_s, v.q_rad, arm.positions(v.q_rad))
            except KinematicsError as err:  # a NaN reading: counted, logged, skipped
                n_bad += 1
                logger.debug("joint state at t=%.3f s not drawn: %s", v.t_s, err)
                continue
            k += 1
        elif e.topic == TOPIC_SENSOR_SAMPLE:
            viz.log_sample(v)
        elif e.topic == TOPIC_OBSERVATION:
            viz.log_observation(v)
        elif e.topic == TOPIC_BANK:
            viz.log_bank(v, max(k - 1, 0))
        elif e.topic == TOPIC_COMMAND and v.world_t_target is not None:
            viz.log_command(v.t_s, v.world_t_target, max(k - 1, 0))
    if n_bad:
        logger.warning("%d joint states could not be drawn (NaN or wrong length)", n_bad)
    viz.flush()
    return k


def log_trial_to_rrd(
    log_path: str | os.PathLike[str],
    rrd_path: str | os.PathLike[str],
    *,
    urdf_meshes: bool = True,
    arm: ArmModel | None = None,
) -> int:
    """Write a .rrd of the trial in `log_path`; returns the number of joint states drawn."""
    reader = TrialLogReader(log_path)
    with TrialViz(
        VizConfig(rrd_path=str(Path(rrd_path)), urdf_meshes=urdf_meshes, app_id="oio_slam_replay")
    ) as viz:
        return log_trial(reader, viz, arm)
