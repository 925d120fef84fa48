"""Moved to :mod:`oio_slam.app.loop` (the closed loop composes the stages, so it lives in
oio_slam.app); this name stays for one release."""

from __future__ import annotations

from oio_slam.app.loop import (  # noqa: F401
    Declaration,
    LoopConfig,
    StepBuilder,
    StepRecord,
    TrialOutcome,
    Truth,
    oracle_time_s,
    run_trial,
    score_declaration,
)
