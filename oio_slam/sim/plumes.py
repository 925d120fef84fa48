"""Built-in odour plume models; each implements :class:`oio_slam.sim.plume_base.PlumeModel`.

Two models:

* :class:`SteadyPlume`: the exact steady solution of advection-diffusion from continuous point
  sources in a uniform wind, ``U . grad c = D lap c + Q delta(x - x_s)``::

      c(x) = Q / (4 pi D r) * exp(-(|U| r - U . (x - x_s)) / (2 D)),   r = |x - x_s|

  With U = 0 this is pure diffusion, Q / (4 pi D r); far downwind (x >> y, z) it tends to the
  classic Gaussian plume Q / (4 pi D x) exp(-|U| (y^2 + z^2) / (4 D x)). Used for tests and
  calibration. r is clamped to ``r_min_m`` (the vial mouth) so the source point stays finite.
* :class:`PuffPlume`: a Farrell-style (Farrell et al. 2002) puff model. Each source releases
  puffs at ``release_hz``; puffs are advected by a spatially uniform but meandering wind
  (mean wind plus Ornstein-Uhlenbeck coloured noise), each puff also has its own small OU
  velocity (relative dispersion, which makes the plume filamentous), and grows by diffusion,
  sigma^2 = sigma0^2 + 2 K age. The concentration at a point is the sum of the puffs' 3-D
  Gaussians. Intermittency comes from the meander (the plume line sweeps past a fixed point)
  and the discreteness of puffs.

Modelling assumptions, stated once here:

* Units: concentration in ppm; an emission rate Q in ppm m^3/s (the volume of pure vapour
  released per second, times 1e6). A puff carries Q / release_hz [ppm m^3].
* Several sources (vials) of different compounds share the air. ``concentrations`` gives
  each source's own concentration, one column per source (ppm of that compound). The sensor
  does not tell compounds apart: ``concentration`` is the **response-weighted sum**
  ``sum_k w_k c_k(x)`` in target-equivalent ppm, where ``w_k`` is the sensor's relative
  response to compound k (1 for the target, < 1 for distractors: cross-sensitivity), the
  ``weight`` of each :class:`PlumeSource`. ``responses`` (sensor kind -> (K,) weights),
  when set, tells the simulator each sensor kind's response to every source (it applies
  them to ``concentrations``; see :func:`oio_slam.sim.world.build_plume`).
* The table/floor at z = ``floor_z_m`` reflects odour (image sources / image puffs) when
  ``floor_reflection``; nothing else (the arm, the robot base, walls) disturbs the flow.
  Puffs leaving the room box are vented (dropped).
* Wind is spatially uniform (a meander travels with the puffs because each puff remembers the
  winds it has seen); Farrell's spatially varying wind field is not modelled.
* Purge: :meth:`PuffPlume.reset` empties the room; the source opens at plume time 0.
* Every random draw comes from the injected ``numpy.random.Generator``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from oio_slam.errors import ConfigError, PlumeError

logger = logging.getLogger(__name__)

_CHUNK_ELEMS = 1 << 18  # points x puffs per block in PuffPlume.concentration


def _finite_vec(name: str, v: tuple[float, ...], n: int = 3) -> None:
    if len(v) != n or not all(math.isfinite(float(x)) for x in v):
        raise ConfigError(f"{name} must be {n} finite numbers, got {v!r}")


def _pos(name: str, v: float, *, allow_zero: bool = False) -> None:
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ConfigError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class PlumeSource:
    """One vial as a plume model sees it.

    position_m: (3,) world frame [m]. emission_ppm_m3_s: Q [ppm m^3/s].
    weight: the sensor's relative response to this compound (1 = target) [-].
    """

    position_m: tuple[float, float, float]
    emission_ppm_m3_s: float
    weight: float = 1.0

    def __post_init__(self) -> None:
        _finite_vec("PlumeSource.position_m", tuple(self.position_m))
        _pos("PlumeSource.emission_ppm_m3_s", self.emission_ppm_m3_s)
        _pos("PlumeSource.weight", self.weight, allow_zero=True)


def _sources_arrays(
    sources: tuple[PlumeSource, ...],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (K, 3) [m], emission rates Q (K,) [ppm m^3/s], weights (K,) [-])."""
    if len(sources) == 0:
        raise ConfigError("a plume needs at least one source (the target first)")
    pos = np.array([s.position_m for s in sources], dtype=float).reshape(-1, 3)
    emission = np.array([s.emission_ppm_m3_s for s in sources], dtype=float)
    weight = np.array([s.weight for s in sources], dtype=float)
    return pos, emission, weight


def check_responses(responses: object, n_sources: int, who: str = "plume") -> dict:
    """A world's ``responses`` as {sensor kind: (K,) float array}; PlumeError unless it maps
    kind names to K finite values >= 0 (one per row of sources_m)."""
    if not isinstance(responses, Mapping):
        raise PlumeError(
            f"{who}.responses must map a sensor kind ('mox', 'ec') to one relative response "
            f"per source, got {type(responses).__name__}"
        )
    out = {}
    for kind, values in responses.items():
        try:
            w = np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError) as e:
            raise PlumeError(f"{who}.responses[{kind!r}] is not numeric: {e}") from e
        if w.shape != (n_sources,):
            raise PlumeError(
                f"{who}.responses[{kind!r}] has {w.size} values for {n_sources} sources; give "
                "one relative response per row of sources_m"
            )
        if not (np.all(np.isfinite(w)) and np.all(w >= 0)):
            raise PlumeError(f"{who}.responses[{kind!r}] must be finite and >= 0, got {w}")
        out[str(kind)] = w
    return out


def _check_points(points_m: np.ndarray) -> np.ndarray:
    p = np.asarray(points_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PlumeError(f"points_m must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise PlumeError("points_m contains NaN/inf; pass finite world-frame positions [m]")
    return p


# --- steady analytic model -------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class SteadyPlumeConfig:
    """Steady advection-diffusion plume.

    diffusivity_m2_s: effective (turbulent) diffusivity D [m^2/s]; indoor still air is about
    1e-3..1e-2 (molecular benzene is 8.8e-6). wind_mps: (3,) uniform wind U [m/s].
    r_min_m: distance below which r is clamped [m]. floor_z_m: reflecting floor height [m].
    """

    diffusivity_m2_s: float = 5.0e-3
    wind_mps: tuple[float, float, float] = (0.07, 0.0, 0.0)
    r_min_m: float = 0.005
    floor_reflection: bool = True
    floor_z_m: float = 0.0

    def __post_init__(self) -> None:
        _pos("SteadyPlumeConfig.diffusivity_m2_s", self.diffusivity_m2_s)
        _finite_vec("SteadyPlumeConfig.wind_mps", tuple(self.wind_mps))
        _pos("SteadyPlumeConfig.r_min_m", self.r_min_m)
        if not math.isfinite(self.floor_z_m):
            raise ConfigError("SteadyPlumeConfig.floor_z_m must be finite")


def steady_point_source(
    points_m: np.ndarray,
    source_m: np.ndarray,
    q: float,
    d: float,
    wind_mps: np.ndarray,
    r_min_m: float = 0.0,
) -> np.ndarray:
    """Exact steady advection-diffusion concentration of one point source (no floor).

    points_m (N, 3) [m], source_m (3,) [m], q [ppm m^3/s], d [m^2/s], wind_mps (3,) [m/s]
    -> (N,) [ppm].
    """
    rel = points_m - source_m
    r = np.maximum(np.sqrt(np.einsum("ij,ij->i", rel, rel)), r_min_m)
    u = float(np.linalg.norm(wind_mps))
    return q / (4.0 * math.pi * d * r) * np.exp(-(u * r - rel @ wind_mps) / (2.0 * d))


class SteadyPlume:
    """Time-invariant plume (see module docstring). ``sources_m[0]`` is the target."""

    def __init__(
        self, sources: tuple[PlumeSource, ...], config: SteadyPlumeConfig | None = None
    ) -> None:
        self.config = config or SteadyPlumeConfig()
        self.sources_m, self._emission, self.weights = _sources_arrays(tuple(sources))
        self.responses: dict[str, np.ndarray] | None = None
        self._wind = np.asarray(self.config.wind_mps, dtype=float)
        if self.config.floor_reflection and self.config.wind_mps[2] != 0.0:
            raise ConfigError("a reflecting floor needs a horizontal wind (wind_mps[2] == 0)")

    def concentrations(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) world points [m] -> (N, K) concentration of each source's compound [ppm]."""
        p = _check_points(points_m)
        c = self.config
        out = np.zeros((p.shape[0], self.sources_m.shape[0]))
        for k in range(self.sources_m.shape[0]):
            src = self.sources_m[k]
            q = self._emission[k]
            out[:, k] = steady_point_source(p, src, q, c.diffusivity_m2_s, self._wind, c.r_min_m)
            if c.floor_reflection:
                img = src.copy()
                img[2] = 2.0 * c.floor_z_m - src[2]
                out[:, k] += steady_point_source(
                    p, img, q, c.diffusivity_m2_s, self._wind, c.r_min_m
                )
        return out

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) world points [m] -> (N,) target-equivalent concentration [ppm] >= 0."""
        return self.concentrations(t_s, points_m) @ self.weights


# --- puff / filament model -------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class PuffPlumeConfig:
    """Farrell-style puff model at indoor lab scale.

    wind_mps: (3,) mean wind [m/s] (weak indoor air flow, ~0.05-0.1 m/s).
    meander_sigma_mps / meander_tau_s: stationary 1-sigma and correlation time of the OU
    wind perturbation (horizontal components; vertical uses meander_sigma_z_mps).
    puff_sigma_mps / puff_tau_s: each puff's own OU velocity (relative dispersion), 3-D.
    release_hz: puffs per second per source. sigma0_m: puff size at release [m].
    puff_diffusivity_m2_s: K in sigma^2 = sigma0^2 + 2 K age [m^2/s].
    max_age_s: puffs older than this are dropped [s]. dt_s: internal time step [s]; between
    steps the puffs stand still (a query at any t sees the last step at or before t).
    room_min_m / room_max_m: the room box; puffs outside are vented [m].
    floor_reflection / floor_z_m: reflecting floor (image puffs) at this height [m].
    """

    wind_mps: tuple[float, float, float] = (0.07, 0.0, 0.0)
    meander_sigma_mps: float = 0.035
    meander_sigma_z_mps: float = 0.004
    meander_tau_s: float = 6.0
    puff_sigma_mps: float = 0.008
    puff_tau_s: float = 1.0
    release_hz: float = 10.0
    sigma0_m: float = 0.01
    puff_diffusivity_m2_s: float = 1.0e-4
    max_age_s: float = 40.0
    dt_s: float = 0.1
    room_min_m: tuple[float, float, float] = (-2.0, -2.0, 0.0)
    room_max_m: tuple[float, float, float] = (2.0, 2.0, 2.5)
    floor_reflection: bool = True
    floor_z_m: float = 0.0

    def __post_init__(self) -> None:
        _finite_vec("PuffPlumeConfig.wind_mps", tuple(self.wind_mps))
        for name in (
            "meander_sigma_mps",
            "meander_sigma_z_mps",
            "puff_sigma_mps",
            "puff_diffusivity_m2_s",
        ):
            _pos(f"PuffPlumeConfig.{name}", getattr(self, name), allow_zero=True)
        for name in ("meander_tau_s", "puff_tau_s", "release_hz", "sigma0_m", "max_age_s", "dt_s"):
            _pos(f"PuffPlumeConfig.{name}", getattr(self, name))
        _finite_vec("PuffPlumeConfig.room_min_m", tuple(self.room_min_m))
        _finite_vec("PuffPlumeConfig.room_max_m", tuple(self.room_max_m))
        if not all(a < b for a, b in zip(self.room_min_m, self.room_max_m, strict=True)):
            raise ConfigError("PuffPlumeConfig.room_min_m must be below room_max_m on every axis")
        if self.dt_s > 0.5 * self.puff_tau_s:
            raise ConfigError("PuffPlumeConfig.dt_s must be at most half of puff_tau_s")
        if not math.isfinite(self.floor_z_m):
            raise ConfigError("PuffPlumeConfig.floor_z_m must be finite")


@dataclass(slots=True)
class _PuffState:
    """Ring buffers, one slot per puff (slot order = release order per source)."""

    pos: np.ndarray  # (P, 3) [m]
    vel: np.ndarray  # (P, 3) own OU velocity [m/s]
    t_rel: np.ndarray  # (P,) release time [s]
    mass: np.ndarray  # (P,) mass of its source's compound [ppm m^3]; 0 = empty slot
    head: np.ndarray  # (K,) next slot per source (int)
    wind_dev: np.ndarray = field(default_factory=lambda: np.zeros(3))  # OU wind deviation [m/s]
    release_acc: float = 0.0
    t_s: float = 0.0


class PuffPlume:
    """Puff/filament plume with state; advances in ``config.dt_s`` steps to each queried t_s.

    ``sources_m[0]`` is the target. The source opens at t = 0; call :meth:`reset` to purge
    the room (empty it and restart the clock and the wind). ``n_puffs`` counts live puffs.
    """

    def __init__(
        self,
        sources: tuple[PlumeSource, ...],
        config: PuffPlumeConfig | None,
        rng: np.random.Generator,
    ) -> None:
        self.config = config or PuffPlumeConfig()
        self.sources_m, self._strength, self.weights = _sources_arrays(tuple(sources))
        self.responses: dict[str, np.ndarray] | None = None
        self._rng = rng
        c = self.config
        self._k = self.sources_m.shape[0]
        self._per_source = int(math.ceil(c.release_hz * c.max_age_s)) + 2
        self._wind = np.asarray(c.wind_mps, dtype=float)
        self._room_lo = np.asarray(c.room_min_m, dtype=float)
        self._room_hi = np.asarray(c.room_max_m, dtype=float)
        self._meander_sigma = np.array(
            [c.meander_sigma_mps, c.meander_sigma_mps, c.meander_sigma_z_mps]
        )
        self._a_w = math.exp(-c.dt_s / c.meander_tau_s)
        self._a_p = math.exp(-c.dt_s / c.puff_tau_s)
        self._b_w = self._meander_sigma * math.sqrt(1.0 - self._a_w**2)
        self._b_p = c.puff_sigma_mps * math.sqrt(1.0 - self._a_p**2)
        # venting and ageing are checked every ~0.5 s (a puff may linger that long past a wall)
        self._prune_every = max(1, int(round(0.5 / c.dt_s)))
        self._n_steps = 0
        self.reset()

    # ---- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Room purge: no puffs, wind deviation redrawn from its stationary law, t = 0."""
        p = self._k * self._per_source
        wind_dev = self._rng.normal(0.0, 1.0, 3) * self._meander_sigma
        self._s = _PuffState(
            pos=np.zeros((p, 3)),
            vel=np.zeros((p, 3)),
            t_rel=np.zeros(p),
            mass=np.zeros(p),
            head=np.zeros(self._k, dtype=np.int64),
            wind_dev=wind_dev,
        )
        self._n_steps = 0

    @property
    def t_s(self) -> float:
        return self._s.t_s

    @property
    def n_puffs(self) -> int:
        return int(np.count_nonzero(self._s.mass))

    @property
    def wind_now_mps(self) -> np.ndarray:
        """(3,) current wind (mean + meander) [m/s]."""
        return self._wind + self._s.wind_dev

    def _release(self, n: int) -> None:
        """n new puffs from every source (all sources in one vectorised write)."""
        s, c = self._s, self.config
        idx = (
            (s.head[:, None] + np.arange(n)[None, :]) % self._per_source
            + (np.arange(self._k) * self._per_source)[:, None]
        ).ravel()
        pos = np.repeat(self.sources_m, n, axis=0) + self._rng.normal(
            0.0, c.sigma0_m, (self._k * n, 3)
        )
        if c.floor_reflection:
            pos[:, 2] = np.abs(pos[:, 2] - c.floor_z_m) + c.floor_z_m
        s.pos[idx] = pos
        s.vel[idx] = self._rng.normal(0.0, c.puff_sigma_mps, (self._k * n, 3))
        s.t_rel[idx] = s.t_s
        s.mass[idx] = np.repeat(self._strength, n) / c.release_hz
        s.head = (s.head + n) % self._per_source

    def _step(self) -> None:
        s, c = self._s, self.config
        dt = c.dt_s
        s.release_acc += c.release_hz * dt
        n = int(math.floor(s.release_acc + 1e-9))
        if n > 0:
            s.release_acc -= n
            self._release(n)
        # OU wind meander (exact discretisation) and per-puff OU velocities
        s.wind_dev = s.wind_dev * self._a_w + self._rng.normal(0.0, 1.0, 3) * self._b_w
        s.vel *= self._a_p
        s.vel += self._rng.normal(0.0, self._b_p, s.vel.shape)
        s.pos += s.vel * dt
        s.pos += (self._wind + s.wind_dev) * dt
        if c.floor_reflection:
            z = s.pos[:, 2]
            below = z < c.floor_z_m
            if below.any():
                z[below] = 2.0 * c.floor_z_m - z[below]
                s.vel[below, 2] = -s.vel[below, 2]
        s.t_s += dt
        self._n_steps += 1
        if self._n_steps % self._prune_every == 0:
            out = np.any((s.pos < self._room_lo) | (s.pos > self._room_hi), axis=1)
            out |= (s.t_s - s.t_rel) > c.max_age_s
            s.mass[out] = 0.0

    def advance_to(self, t_s: float) -> None:
        """Advance the puffs to the last internal step at or before t_s."""
        if not math.isfinite(t_s):
            raise PlumeError(f"plume time must be finite, got {t_s!r}")
        if t_s < self._s.t_s - self.config.dt_s:
            raise PlumeError(
                f"plume time went backwards ({t_s} < {self._s.t_s}); call reset() to purge"
            )
        n = int(math.floor((t_s - self._s.t_s) / self.config.dt_s + 1e-9))
        for _ in range(n):
            self._step()

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) world points [m] -> (N,) target-equivalent concentration [ppm] >= 0."""
        p = _check_points(points_m)
        self.advance_to(t_s)
        live = np.flatnonzero(self._s.mass)
        out = np.zeros(p.shape[0])
        if p.shape[0] == 0 or live.size == 0:
            return out
        amp = self._amplitudes(live)
        if self._k > 1 or self.weights[0] != 1.0:
            amp = amp * self.weights[live // self._per_source]
        for rows, e in self._kernel(p, live):
            out[rows] = e @ amp
        return out

    def concentrations(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N, 3) world points [m] -> (N, K) concentration of each source's compound [ppm]."""
        p = _check_points(points_m)
        self.advance_to(t_s)
        live = np.flatnonzero(self._s.mass)
        out = np.zeros((p.shape[0], self._k))
        if p.shape[0] == 0 or live.size == 0:
            return out
        amp = self._amplitudes(live)
        # live slots are in slot order, and each source owns one block of slots
        bounds = np.searchsorted(live, np.arange(self._k + 1) * self._per_source)
        for rows, e in self._kernel(p, live):
            for k in range(self._k):
                i0, i1 = bounds[k], bounds[k + 1]
                if i1 > i0:
                    out[rows, k] = e[:, i0:i1] @ amp[i0:i1]
        return out

    def _amplitudes(self, live: np.ndarray) -> np.ndarray:
        """(L,) peak density of each live puff's Gaussian [ppm]."""
        s, c = self._s, self.config
        var = c.sigma0_m**2 + 2.0 * c.puff_diffusivity_m2_s * (s.t_s - s.t_rel[live])
        return s.mass[live] / (2.0 * math.pi * var) ** 1.5

    def _kernel(self, p: np.ndarray, live: np.ndarray) -> Iterator[tuple[slice, np.ndarray]]:
        """(rows, (n, L) unit-peak Gaussians of the live puffs and their floor images at
        p[rows]), in blocks that bound the temporaries."""
        s, c = self._s, self.config
        pos = s.pos[live]
        var = c.sigma0_m**2 + 2.0 * c.puff_diffusivity_m2_s * (s.t_s - s.t_rel[live])
        inv = -0.5 / var
        f = c.floor_z_m
        if p.shape[0] <= 16:  # the sensors' case: direct differences, fewest numpy calls
            diff = p[:, None, :] - pos[None, :, :]
            d2 = np.einsum("npk,npk->np", diff, diff)
            e = np.exp(d2 * inv)
            if c.floor_reflection:
                e += np.exp((d2 + 4.0 * np.outer(p[:, 2] - f, pos[:, 2] - f)) * inv)
            yield slice(0, p.shape[0]), e
            return
        pos_sq = np.einsum("pk,pk->p", pos, pos)
        step = max(1, _CHUNK_ELEMS // live.size)  # bound the (n, P) temporaries
        for i0 in range(0, p.shape[0], step):
            q = p[i0 : i0 + step]
            # |q - x|^2 = |q|^2 + |x|^2 - 2 q.x (one GEMM); clamp round-off below zero
            d2 = np.einsum("nk,nk->n", q, q)[:, None] + pos_sq[None, :] - 2.0 * (q @ pos.T)
            np.maximum(d2, 0.0, out=d2)
            e = np.exp(d2 * inv)
            if c.floor_reflection:
                # image puff below the floor: |q - x_img|^2 = d2 + 4 (z_q - f)(z_x - f)
                e += np.exp((d2 + 4.0 * np.outer(q[:, 2] - f, pos[:, 2] - f)) * inv)
            yield slice(i0, i0 + q.shape[0]), e
