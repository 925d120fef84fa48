"""Re-export of :mod:`oio_slam.models.rssi` (the RSSI model moved there); kept for one release.
``LogDistanceModel`` is :class:`oio_slam.models.rssi.RssiModel`."""

from oio_slam.models.rssi import (  # noqa: F401
    LogDistanceFit,
    LogDistanceModel,
    RangeEstimate,
    RssiModel,
    detected_residuals,
    fit_log_distance,
    paper_rssi,
    residual_correlation_time,
)
