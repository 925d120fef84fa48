"""Seeding a landmark from a :class:`~oio_slam.types.LandmarkProposal` (see
:meth:`oio_slam.estimation.landmarks.LandmarkManager.propose`): the prior each estimator
starts the accepted hypothesis with.

iSAM2: new variables L(j) and A(j) with a Gaussian prior on each (the proposal's full 3x3
covariance and its strength sigma), and no readings: the proposer's posterior already holds
them. EKF: the state [position, A] with the block-diagonal covariance of the same priors.
"""

from __future__ import annotations

import gtsam
import numpy as np

from oio_slam.estimation.graph import OlfactoryGraph
from oio_slam.estimation.landmarks import Hypothesis
from oio_slam.estimation.window import ChunkWindow
from oio_slam.factors.keys import N_KEY, A, L
from oio_slam.types import LandmarkProposal


def proposal_state(h: Hypothesis, proposal: LandmarkProposal) -> tuple[np.ndarray, np.ndarray]:
    """(x (4,) [m, m, m, dB], P (4, 4)) of an EKF landmark seeded by the proposal."""
    P = np.zeros((4, 4))
    cov = np.asarray(proposal.covariance_m2, dtype=np.float64)
    P[:3, :3] = 0.5 * (cov + cov.T)
    P[3, 3] = float(proposal.strength_sigma_db) ** 2
    return np.concatenate([h.position_m, [h.source_strength]]), P


def seed_update(
    og: OlfactoryGraph,
    window: ChunkWindow,
    estimate: gtsam.Values,
    h: Hypothesis,
    proposal: LandmarkProposal,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[int, float]]:
    """The (factors, values, stamps) that add hypothesis h with the proposal's priors to an
    iSAM2 estimator whose graph construction is og, window window and estimate estimate (the
    shared path-loss variable too when it is estimated and not yet there)."""
    cfg = og.config
    t = og.last_t or 0.0
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    stamps = {L(h.j): t, A(h.j): t}
    cov = np.asarray(proposal.covariance_m2, dtype=np.float64)
    a0 = np.array([h.source_strength])
    new: list[tuple[int, np.ndarray]] = [(L(h.j), h.position_m), (A(h.j), a0)]
    factors: list[tuple[gtsam.NonlinearFactor, int | None]] = [
        (
            gtsam.PriorFactorPoint3(
                L(h.j), h.position_m, gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
            ),
            h.j,
        ),
        (
            gtsam.PriorFactorVector(
                A(h.j), a0, gtsam.noiseModel.Isotropic.Sigma(1, proposal.strength_sigma_db)
            ),
            h.j,
        ),
    ]
    if cfg.isam2.estimate_n and not estimate.exists(N_KEY):
        n0 = np.array([cfg.rssi.n])
        new.append((N_KEY, n0))
        stamps[N_KEY] = t
        noise = gtsam.noiseModel.Isotropic.Sigma(1, cfg.priors.n_sigma)
        factors.append((gtsam.PriorFactorVector(N_KEY, n0, noise), None))
    for key, v in new:
        values.insert(key, v)
        if og.record:
            og.recorded_initial.insert(key, v)
    for f, j in factors:
        window.add(graph, f, None)
        if og.record:
            og.recorded_factors.append((f, j))
    return graph, values, stamps
