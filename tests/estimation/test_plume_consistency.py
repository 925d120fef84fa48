"""The landmark covariance is honest on the simulated plume, not only on synthetic ranges.

Ten full-length `stillair` trials (seeds 0-9, deterministic, ~20 s). With the model of
the consistency fixes (correlated readings counted once, near field, censored non-detections,
dogleg) the final NEES mean is 2.3 here (6 of 10 trials with a landmark) and 3.1 over 40
trials (docs/results/nees-sim.md); with readings taken as independent, no near field, no
censoring and Gauss-Newton it is 38.7 on these seeds. The bound below is the upper end of the
two-sided 95 % chi-square band for the trials that have a landmark: an overconfident estimator
fails it.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from oio_slam.nees import nees_trial, summarise


def test_final_landmark_nees_is_not_overconfident_on_stillair_plume_trials():
    rows = [nees_trial(("stillair", "isam2", "mox", seed, 0)) for seed in range(10)]
    s = summarise(rows)
    assert s["with_landmark"] >= 5  # enough samples for the test to mean something
    m = s["with_landmark"]
    assert s["final"]["nees_mean"] <= chi2.ppf(0.975, 3 * m) / m
    assert s["final"]["error_median_m"] < 0.3
    # each sample is a real NEES: finite, positive
    every = np.array([x["nees"] for r in rows for x in r["samples"]])
    assert np.all(np.isfinite(every)) and np.all(every > 0)
