"""Levenberg-Marquardt driven from Python over a gtsam.NonlinearFactorGraph.

Why not gtsam.LevenbergMarquardtOptimizer: GTSAM's own optimisers hand each Python
CustomFactor a fresh copy of their internal Values on every call (O(N) per factor, O(N^2) per
iteration). Linearising from Python with a Python-owned Values passes the same
object to every factor (no copy), so here each iteration is graph.linearize + damped sparse
elimination in C++ + retract, all O(N).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from oio_slam.errors import EstimationError

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class LmResult:
    """values: the optimum; error_initial/error_final: graph error (0.5 chi^2 with kernels)."""

    values: gtsam.Values
    iterations: int
    error_initial: float
    error_final: float
    converged: bool


def _damping_factors(values: gtsam.Values, lam: float) -> gtsam.GaussianFactorGraph:
    g = gtsam.GaussianFactorGraph()
    s = math.sqrt(lam)
    unit: dict[int, gtsam.noiseModel.Diagonal] = {}
    zero = values.zeroVectors()
    for key in values.keys():
        dim = zero.at(key).shape[0]
        if dim not in unit:
            unit[dim] = gtsam.noiseModel.Unit.Create(dim)
        g.add(gtsam.JacobianFactor(key, s * np.eye(dim), np.zeros(dim), unit[dim]))
    return g


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    max_iterations: int = 50,
    relative_tol: float = 1e-7,
    lambda_initial: float = 1e-5,
) -> LmResult:
    """Minimise graph.error from initial; EstimationError if the linear system is singular."""
    values = gtsam.Values(initial)
    err0 = err = graph.error(values)
    lam = lambda_initial
    it = 0
    converged = False
    damping_cache: tuple[float, gtsam.GaussianFactorGraph] | None = None
    for it in range(1, max_iterations + 1):  # noqa: B007 (its last value is the count)
        gfg = graph.linearize(values)
        improved = False
        for _ in range(12):
            if damping_cache is None or damping_cache[0] != lam:
                damping_cache = (lam, _damping_factors(values, lam))
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(gfg)
            damped.push_back(damping_cache[1])
            try:
                delta = damped.optimize()
            except RuntimeError as e:
                raise EstimationError(
                    f"batch LM: singular linear system ({e}); add priors on unconstrained variables"
                ) from e
            candidate = values.retract(delta)
            new_err = graph.error(candidate)
            if math.isfinite(new_err) and new_err <= err:
                improved = True
                values = candidate
                rel = (err - new_err) / max(err, 1e-300)
                err = new_err
                lam = max(lam / 10.0, 1e-12)
                if rel < relative_tol:
                    converged = True
                break
            lam *= 10.0
        if not improved:
            converged = True  # no descent direction left at any damping: at a minimum
            break
        if converged:
            break
    logger.debug("LM: %d iterations, error %.6g -> %.6g", it, err0, err)
    return LmResult(values, it, float(err0), float(err), converged)
