"""oio_slam.frontend: raw odour-sensor signals to bouts, RSSI and range evidence.

Public API (see each module's docstring):

- MoxParams, EcParams (from oio_slam.models.sensors, the sensor physics).
- mox: invert_mox, mox_ratio, mox_baseline_resistance, MoxReading.
- ec: fit_cottrell, CottrellFit, ec_ratio.
- bouts: paper_bouts / PaperBoutDetector, schmuker_bouts / SchmukerBoutDetector, BoutEvent.
- rssi (from oio_slam.models.rssi): paper_rssi, RssiModel (= LogDistanceModel),
  RangeEstimate, fit_log_distance, LogDistanceFit, residual_correlation_time.
- stereo: RangeWindow, range_window, StereoPairer.
- dynamics: invert_lag, LagInversion, noise_gain (the response inversion).
- config: FrontendConfig (+ WarmupConfig, ValidationConfig, ActionConfig, EcFitConfig,
  DynamicsConfig, ResponseConfig).
- pipeline: Frontend (online), run_frontend (batch), FrontendStats, FrontendResult.
"""

from __future__ import annotations

from oio_slam.frontend.bouts import (
    BoutEvent,
    PaperBoutConfig,
    PaperBoutDetector,
    SchmukerBoutDetector,
    SchmukerConfig,
    SchmukerResult,
    paper_bouts,
    paper_moving_average,
    schmuker_bouts,
    schmuker_filter,
)
from oio_slam.frontend.config import (
    ActionConfig,
    DynamicsConfig,
    EcFitConfig,
    FrontendConfig,
    MoxBaselineConfig,
    ResponseConfig,
    ValidationConfig,
    WarmupConfig,
)
from oio_slam.frontend.dynamics import LagInversion, invert_lag, noise_gain
from oio_slam.frontend.ec import CottrellFit, ec_ratio, fit_cottrell
from oio_slam.frontend.mox import MoxReading, invert_mox, mox_baseline_resistance, mox_ratio
from oio_slam.frontend.pipeline import (
    DROP_REASONS,
    Frontend,
    FrontendResult,
    FrontendStats,
    run_frontend,
)
from oio_slam.frontend.stereo import RangeWindow, StereoPairer, range_window
from oio_slam.models.rssi import (
    LogDistanceFit,
    LogDistanceModel,
    RangeEstimate,
    RssiModel,
    detected_residuals,
    fit_log_distance,
    paper_rssi,
    residual_correlation_time,
)
from oio_slam.models.sensors import EcParams, MoxParams

__all__ = [
    "DROP_REASONS",
    "ActionConfig",
    "BoutEvent",
    "CottrellFit",
    "DynamicsConfig",
    "EcFitConfig",
    "EcParams",
    "Frontend",
    "FrontendConfig",
    "FrontendResult",
    "FrontendStats",
    "LagInversion",
    "LogDistanceFit",
    "LogDistanceModel",
    "MoxBaselineConfig",
    "MoxParams",
    "MoxReading",
    "PaperBoutConfig",
    "PaperBoutDetector",
    "RangeEstimate",
    "RangeWindow",
    "ResponseConfig",
    "RssiModel",
    "SchmukerBoutDetector",
    "SchmukerConfig",
    "SchmukerResult",
    "StereoPairer",
    "ValidationConfig",
    "WarmupConfig",
    "ec_ratio",
    "fit_cottrell",
    "fit_log_distance",
    "invert_lag",
    "invert_mox",
    "mox_baseline_resistance",
    "mox_ratio",
    "noise_gain",
    "paper_bouts",
    "detected_residuals",
    "paper_moving_average",
    "paper_rssi",
    "range_window",
    "residual_correlation_time",
    "run_frontend",
    "schmuker_bouts",
    "schmuker_filter",
]
