"""Load an external plume model for ``--plume pkg.module:factory`` and guard its outputs.

The factory is called as ``factory(seed)`` (seed: int) and must return an object satisfying
:class:`oio_slam.sim.plume_base.PlumeModel` (docs/contracts.md, the world protocol).
:func:`validate_plume` checks it once (``sources_m`` shape, a probe query at t = 0 near each
source); :class:`CheckedPlume` re-checks every answer at run time, so a misbehaving external
model fails with a :class:`~oio_slam.errors.PlumeError` naming the problem instead of
poisoning the sensors with NaN.
"""

from __future__ import annotations

import importlib
import logging
import math
from typing import Any

import numpy as np

from oio_slam.errors import PlumeError
from oio_slam.sim.plume_base import PlumeModel

logger = logging.getLogger(__name__)


def _check_output(c: object, n: int, who: str) -> np.ndarray:
    try:
        arr = np.asarray(c, dtype=float)
    except (TypeError, ValueError) as e:
        raise PlumeError(
            f"{who}.concentration returned {type(c).__name__}, not numbers: {e}"
        ) from e
    if arr.shape != (n,):
        raise PlumeError(
            f"{who}.concentration returned shape {arr.shape} for {n} points; it must "
            f"return ({n},) concentrations [ppm]"
        )
    if not np.all(np.isfinite(arr)):
        raise PlumeError(f"{who}.concentration returned NaN/inf; it must return finite ppm values")
    if np.any(arr < 0):
        raise PlumeError(
            f"{who}.concentration returned negative values (min {arr.min():g}); "
            "concentrations must be >= 0 ppm"
        )
    return arr


def validate_plume(plume: Any, *, name: str = "plume") -> np.ndarray:
    """Check ``plume`` against the PlumeModel contract; return its sources_m as (K, 3) float.

    Probes concentration at t = 0 at each source offset by 5 cm and at the origin, so call it
    before the trial's first query (t must not decrease afterwards).
    """
    if not hasattr(plume, "sources_m") or not callable(getattr(plume, "concentration", None)):
        raise PlumeError(
            f"{name} must have a 'sources_m' (K, 3) array and a "
            "'concentration(t_s, points_m)' method (see docs/contracts.md)"
        )
    try:
        src = np.asarray(plume.sources_m, dtype=float)
    except (TypeError, ValueError) as e:
        raise PlumeError(f"{name}.sources_m is not numeric: {e}") from e
    if src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 1:
        raise PlumeError(f"{name}.sources_m must have shape (K, 3) with K >= 1, got {src.shape}")
    if not np.all(np.isfinite(src)):
        raise PlumeError(f"{name}.sources_m contains NaN/inf")
    probe = np.vstack([src + np.array([0.05, 0.0, 0.0]), np.zeros((1, 3))])
    try:
        out = plume.concentration(0.0, probe)
    except PlumeError:
        raise
    except Exception as e:  # an external model may raise anything; name it and stop
        raise PlumeError(f"{name}.concentration(0.0, (N, 3)) raised {type(e).__name__}: {e}") from e
    _check_output(out, probe.shape[0], name)
    return src


class CheckedPlume:
    """Wraps any PlumeModel: validates once at construction and on every query.

    Also enforces non-decreasing t_s (the contract), so a caller bug shows up here.
    check_outputs=False skips the per-query output check (for the trusted built-in models;
    the one-off validation still runs).
    """

    def __init__(
        self, inner: PlumeModel, *, name: str = "plume", check_outputs: bool = True
    ) -> None:
        self.inner = inner
        self.name = name
        self.check_outputs = check_outputs
        self.sources_m = validate_plume(inner, name=name)
        self._t_last = 0.0

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        if not math.isfinite(t_s) or t_s < self._t_last:
            raise PlumeError(
                f"{self.name}: query time {t_s} is not finite or went backwards "
                f"(last {self._t_last})"
            )
        self._t_last = t_s
        p = np.asarray(points_m, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise PlumeError(f"points_m must have shape (N, 3), got {p.shape}")
        try:
            out = self.inner.concentration(t_s, p)
        except PlumeError:
            raise
        except Exception as e:
            raise PlumeError(f"{self.name}.concentration raised {type(e).__name__}: {e}") from e
        if not self.check_outputs:
            return out
        return _check_output(out, p.shape[0], self.name)


def load_plume_factory(spec: str, seed: int) -> CheckedPlume:
    """Import ``pkg.module:factory``, call ``factory(seed)``, validate and wrap the result."""
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise PlumeError(f"--plume must look like 'pkg.module:factory', got {spec!r}")
    mod_name, attr = spec.split(":")
    if not mod_name or not attr:
        raise PlumeError(f"--plume must look like 'pkg.module:factory', got {spec!r}")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as e:
        raise PlumeError(
            f"cannot import plume module {mod_name!r} ({e}); is it on PYTHONPATH?"
        ) from e
    factory = getattr(module, attr, None)
    if factory is None or not callable(factory):
        raise PlumeError(f"module {mod_name!r} has no callable {attr!r}")
    try:
        plume = factory(int(seed))
    except PlumeError:
        raise
    except Exception as e:
        raise PlumeError(f"plume factory {spec}({seed}) raised {type(e).__name__}: {e}") from e
    logger.info("loaded external plume %s (seed %d)", spec, seed)
    return CheckedPlume(plume, name=spec)
