"""oio_slam.app: the application layer, the only package that composes the stages, opens
files and spawns processes.

    pipeline   load_calibration, build_pipeline -> Pipeline(frontend, estimator, policy)
    loop       the closed loop (run_trial, StepBuilder, LoopConfig, Truth, Declaration)
    trial      simulated trials, TrialSummary (the trial summary JSON)
    run        `oio-slam run` (simulator or hardware), outputs, WallClock
    replay     `oio-slam replay`          recorder   TrialRecorder (MCAP log, rerun)
    nees       the NEES protocol          plaza      `oio-slam dataset plaza`
    train      `oio-slam train`           view/logs  `oio-slam view`, `oio-slam log`

The command-line parser (oio_slam.cli) hands typed arguments to these modules.
"""

from __future__ import annotations
