"""Plug a new plume world in, through the world protocol (docs/contracts.md).

A world is any object with ``sources_m`` (K, 3) and ``concentration(t_s, points_m) -> (N,)``
[ppm]; ``--plume module:factory`` loads ``factory(seed)``. This one is a steady Gaussian
blob drifting slowly along +x, written without importing oio_slam. Run it with any
algorithm, e.g. ``PYTHONPATH=examples oio-slam run --plume custom_world:factory --algo sweep``,
or ``python examples/custom_world.py``.
"""

from __future__ import annotations

import numpy as np


class DriftingBlob:
    """c(x, t) = peak * exp(-|x - s(t)|^2 / (2 w^2)), s(t) = s0 + v t, with the source row
    fixed at s0 (the vial does not move; its plume centre does, a little)."""

    def __init__(
        self,
        source_m: np.ndarray,
        peak_ppm: float = 5.0,
        width_m: float = 0.08,
        drift_mps: float = 0.001,
    ) -> None:
        self.sources_m = np.asarray(source_m, dtype=float).reshape(1, 3)
        self.peak_ppm = peak_ppm
        self.width_m = width_m
        self.drift_mps = drift_mps

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        centre = self.sources_m[0] + np.array([self.drift_mps * t_s, 0.0, 0.0])
        d2 = np.sum((np.asarray(points_m, dtype=float) - centre) ** 2, axis=1)
        return self.peak_ppm * np.exp(-0.5 * d2 / self.width_m**2)


def factory(seed: int) -> DriftingBlob:
    """A source somewhere on the far side of the workspace, drawn from the seed."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0.4, 1.4)
    r = rng.uniform(0.22, 0.34)
    return DriftingBlob(np.array([r * np.cos(az), r * np.sin(az), rng.uniform(0.08, 0.18)]))


def main(time_limit_s: float = 60.0, seed: int = 0, algo: str = "sweep") -> dict:
    """One trial of ``algo`` in this world through the public trial API."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from oio_slam.app.trial import run_sim_trial
    from oio_slam.config import TrialSpec

    spec = TrialSpec(algo=algo, seed=seed, plume="custom_world:factory", time_limit_s=time_limit_s)
    return run_sim_trial(spec)


if __name__ == "__main__":
    s = main()
    print({k: s[k] for k in ("algo", "first_pass_s", "declared", "declared_error_m", "reason")})
