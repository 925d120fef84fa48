"""oio_slam.viz: rerun recordings of trials (the only package that imports rerun).

from oio_slam.viz import TrialViz, VizConfig, add_rerun_args
"""

from __future__ import annotations

from oio_slam.viz.from_log import log_trial, log_trial_to_rrd
from oio_slam.viz.geometry import (
    DEFAULT_ELLIPSOID_PROB,
    VizError,
    chi2_scale,
    concentration_colors,
    covariance_to_ellipsoid,
    ellipsoids_from_covariances,
    plane_grid,
    rank_colors,
)
from oio_slam.viz.trial_viz import (
    TrialViz,
    VizConfig,
    add_rerun_args,
    default_blueprint,
    so101_urdf_path,
)

__all__ = [
    "DEFAULT_ELLIPSOID_PROB",
    "TrialViz",
    "VizConfig",
    "VizError",
    "add_rerun_args",
    "chi2_scale",
    "concentration_colors",
    "covariance_to_ellipsoid",
    "default_blueprint",
    "ellipsoids_from_covariances",
    "log_trial",
    "log_trial_to_rrd",
    "plane_grid",
    "rank_colors",
    "so101_urdf_path",
]
