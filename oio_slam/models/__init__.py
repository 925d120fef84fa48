"""oio_slam.models: the measurement models every stage shares (pure numpy, no GTSAM, no I/O).

- rssi: RssiModel (the calibrated log-distance model), LogDistanceFit, fit_log_distance,
  residual_correlation_time, detected_residuals, paper_rssi, RangeEstimate;
- sensors: the MOX and electrochemical sensor physics (forward maps for the simulator,
  inverse maps for the frontend);
- response: the sensors' rise/decay lag as a forward model of a reading along the path;
- geometry: sphere multilateration and the mirror points of range-ratio sensing.
"""
