"""Load an external plume model for ``--plume pkg.module:factory`` and guard its outputs.

The factory is called as ``factory(seed)`` (seed: int) and must return an object satisfying
:class:`oio_slam.sim.plume_base.PlumeModel` (docs/contracts.md, the world protocol).
:func:`validate_plume` checks it once (``sources_m`` shape, a probe query at t = 0 near each
source); :class:`CheckedPlume` re-checks every answer at run time, so a misbehaving external
model fails with a :class:`~oio_slam.errors.PlumeError` naming the problem instead of
poisoning the sensors with NaN.

A world of several compounds also offers ``concentrations(t_s, points_m) -> (N, K)`` (one
column per row of ``sources_m``) and ``responses`` (sensor kind -> K relative responses);
:meth:`CheckedPlume.sensed` is what a sensor of a given kind reads: the response-weighted sum
of the columns (unit responses where the world gives none), or ``concentration`` for a world
of one compound.
"""

from __future__ import annotations

import importlib
import logging
import math
from typing import Any

import numpy as np

from oio_slam.errors import PlumeError
from oio_slam.sim.plume_base import PlumeModel
from oio_slam.sim.plumes import check_responses

logger = logging.getLogger(__name__)


def _check_output(
    c: object, shape: int | tuple[int, int], who: str, method: str = "concentration"
) -> np.ndarray:
    """The answer c of who.method as a float array of ``shape`` ((n,): n points); PlumeError
    naming the problem unless it is finite and >= 0."""
    want = (shape,) if isinstance(shape, int) else tuple(shape)
    try:
        arr = np.asarray(c, dtype=float)
    except (TypeError, ValueError) as e:
        raise PlumeError(f"{who}.{method} returned {type(c).__name__}, not numbers: {e}") from e
    if arr.shape != want:
        what = f"{want[0]} points" + ("" if len(want) == 1 else f" and {want[1]} sources")
        raise PlumeError(
            f"{who}.{method} returned shape {arr.shape} for {what}; it must return "
            f"{want} concentrations [ppm]"
        )
    if not np.all(np.isfinite(arr)):
        raise PlumeError(f"{who}.{method} returned NaN/inf; it must return finite ppm values")
    if np.any(arr < 0):
        raise PlumeError(
            f"{who}.{method} returned negative values (min {arr.min():g}); "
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
    if _has_concentrations(plume):
        try:
            cols = plume.concentrations(0.0, probe)
        except PlumeError:
            raise
        except Exception as e:
            raise PlumeError(
                f"{name}.concentrations(0.0, (N, 3)) raised {type(e).__name__}: {e}"
            ) from e
        _check_output(cols, (probe.shape[0], src.shape[0]), name, "concentrations")
    if getattr(plume, "responses", None) is not None:
        check_responses(plume.responses, src.shape[0], name)
    return src


def _has_concentrations(plume: Any) -> bool:
    return callable(getattr(plume, "concentrations", None))


class CheckedPlume:
    """Wraps any PlumeModel: validates once at construction and on every query.

    Also enforces non-decreasing t_s (the contract), so a caller bug shows up here.
    check_outputs=False skips the per-query output check (for the trusted built-in models;
    the one-off validation still runs). responses: each sensor kind's (K,) relative response
    to the sources (the world's own ``responses``; None: a world of one compound, unit
    responses).
    """

    def __init__(
        self, inner: PlumeModel, *, name: str = "plume", check_outputs: bool = True
    ) -> None:
        self.inner = inner
        self.name = name
        self.check_outputs = check_outputs
        self.sources_m = validate_plume(inner, name=name)
        given = getattr(inner, "responses", None)
        self.responses: dict[str, np.ndarray] | None = (
            None if given is None else check_responses(given, self.sources_m.shape[0], name)
        )
        self.multi_compound = _has_concentrations(inner)
        self._t_last = 0.0

    def _points(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        if not math.isfinite(t_s) or t_s < self._t_last:
            raise PlumeError(
                f"{self.name}: query time {t_s} is not finite or went backwards "
                f"(last {self._t_last})"
            )
        self._t_last = t_s
        p = np.asarray(points_m, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise PlumeError(f"points_m must have shape (N, 3), got {p.shape}")
        return p

    def _ask(self, method: str, t_s: float, p: np.ndarray) -> object:
        try:
            return getattr(self.inner, method)(t_s, p)
        except PlumeError:
            raise
        except Exception as e:
            raise PlumeError(f"{self.name}.{method} raised {type(e).__name__}: {e}") from e

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        p = self._points(t_s, points_m)
        out = self._ask("concentration", t_s, p)
        if not self.check_outputs:
            return np.asarray(out)
        return _check_output(out, p.shape[0], self.name)

    def concentrations(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N, K) concentration of each source's compound [ppm]; a world of one compound
        (only ``concentration``) answers with one column per source only when K = 1."""
        if not self.multi_compound:
            if self.sources_m.shape[0] != 1:
                raise PlumeError(
                    f"{self.name} has {self.sources_m.shape[0]} sources but no "
                    "concentrations(t_s, points_m) method: its air is one mixed compound"
                )
            return self.concentration(t_s, points_m)[:, None]
        p = self._points(t_s, points_m)
        out = self._ask("concentrations", t_s, p)
        if not self.check_outputs:
            return np.asarray(out)
        shape = (p.shape[0], self.sources_m.shape[0])
        return _check_output(out, shape, self.name, "concentrations")

    def response(self, kind: str) -> np.ndarray:
        """(K,) relative response of a sensor of ``kind`` to each source [-]: the world's
        ``responses[kind]``, or ones when the world gives none. PlumeError when the world
        gives responses but not for this kind."""
        k = self.sources_m.shape[0]
        if self.responses is None:
            return np.ones(k)
        if kind not in self.responses:
            raise PlumeError(
                f"{self.name}.responses has no entry for sensor kind {kind!r} (it has "
                f"{', '.join(sorted(self.responses))}); add one response per source for it"
            )
        return self.responses[kind]

    def sensed(self, t_s: float, points_m: np.ndarray, kind: str) -> np.ndarray:
        """(N,) what a sensor of ``kind`` reads at points_m (N, 3) [m]: the response-weighted
        sum of ``concentrations`` for a world of several compounds, else ``concentration``
        [target-equivalent ppm]."""
        if not self.multi_compound:
            return self.concentration(t_s, points_m)
        return self.concentrations(t_s, points_m) @ self.response(kind)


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
