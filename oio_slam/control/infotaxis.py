"""Infotaxis (Vergassola, Villermaux & Shraiman, Nature 445, 2007): ``--algo infotaxis``.

The searcher keeps a Bayesian posterior P(r0) over the source position r0 on a grid of cells,
and moves where it expects to learn most.

**Encounter model** (the published 3-D mean rate of odour hits at r from a source at r0, for
an emission rate R, particle diffusivity D, lifetime tau, mean wind V, searcher size a):

    R(r | r0) = (R a / |r - r0|) exp(V . (r - r0) / (2 D)) exp(-|r - r0| / lambda)
    lambda = sqrt(D tau / (1 + |V|^2 tau / (4 D)))

(the paper writes the wind as -V along y: the same exponent, rate larger downwind). Distances
are floored at ``near_m`` (a). Here a "hit" is the **onset** of a bout: a sensing action whose
observation has the frontend's bout flag set (``Observation.bout``; trials run the frontend
with the Schmuker detector, :data:`BOUT_METHOD`) when that sensor's previous one had not
(:class:`EncounterDetector`). Actions inside a bout carry no new update: a bout lasts several
actions (the sensor's response time and the puff's width), and counting each of its actions
as an independent Poisson hit made the posterior collapse onto wherever the nose first met a
plume (measured: false declarations 0.3-0.5 m downwind of the source). And ``background_hz``
adds a constant rate for bouts off the plume (sensor noise). Hits are Poisson in an action of
``dt_s``:
P(hit | r, r0) = 1 - exp(-(R(r | r0) + b) dt). The parameters are calibrated on the simulator
(``scripts/calibrate_encounter.py``, written to ``oio_slam/data/calibration/encounter_<sensor>.
toml``): a maximum-likelihood fit of this model to the bout flags of sensors moved around a
known source.

**Posterior**: uniform prior over the cells; each observation at sensor position r multiplies
it by P(hit | r, r0) or by 1 - P(hit | r, r0) and renormalises (:func:`bayes_update`).

**Action** (infotaxis): among the reachable next nose positions r' (steps of a few sizes along
+-x, +-y, +-z, clipped to the workspace), the one with the largest expected entropy drop

    -dS(r') = P_0(r') S + (1 - P_0(r')) [p_hit(r') (S - S_hit) + (1 - p_hit(r')) (S - S_miss)]

with S the posterior entropy, P_0(r') the posterior mass of the cell at r' (finding the source
there ends the search: S -> 0), p_hit(r') = sum_r0 P(r0) P(hit | r', r0), and S_hit / S_miss
the entropies after each outcome (:func:`expected_entropy_drop`). On the arm the P_0 term is
left out (``InfotaxisConfig.found_term``): reaching the source is not observed there, only
declared. Space-aware infotaxis (Loisy
& Eloy 2022) is not implemented.

**Declaration**: when the posterior mass within ``declare_radius_m`` of the nose exceeds
``declare_mass`` (0.9), the policy declares the posterior mean of that mass (covariance: its
spread). A flat field gives no hits and the posterior only spreads away from where the nose
has been, never concentrating at the nose, so it does not declare there.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from oio_slam.frontend.config import BoutMethod

import numpy as np

from oio_slam.control.gradient import ee_target_for_nose, nose_position
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.errors import ConfigError

_TINY = 1e-300

#: The frontend bout detector whose flags are the hits: Schmuker's (a rise of the filtered
#: signal above an amplitude threshold). Measured on the default scenario (MOX, sensors held
#: and moved around the source): it fires on 58 % of actions within 5 cm, 16 % at 0.1-0.2 m
#: and 0 % beyond 0.2 m, while the paper's rule fires on 38-72 % of actions at every distance
#: up to 0.3 m (any rise of the moving average above the first samples), which carries little
#: information about where the source is.
BOUT_METHOD: BoutMethod = "schmuker"


@dataclass(frozen=True, slots=True, kw_only=True)
class EncounterModel:
    """The encounter-rate model (module docstring). strength_m_hz: R a [m/s] (hits per second
    at 1 m without wind and decay); diffusivity_m2_s: D [m^2/s]; lifetime_s: tau [s]; wind_mps:
    V (3,) [m/s]; near_m: a, the distance floor [m]; background_hz: hits per second off the
    plume; dt_s: one sensing action [s]."""

    strength_m_hz: float = 0.05
    diffusivity_m2_s: float = 1.0e-3
    lifetime_s: float = 20.0
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    near_m: float = 0.02
    background_hz: float = 0.01
    dt_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("strength_m_hz", "diffusivity_m2_s", "lifetime_s", "near_m", "dt_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"EncounterModel.{name} must be positive, got {v!r}")
        if not (math.isfinite(self.background_hz) and self.background_hz >= 0):
            raise ConfigError("EncounterModel.background_hz must be finite and >= 0")
        w = tuple(float(x) for x in self.wind_mps)
        if len(w) != 3 or not all(math.isfinite(x) for x in w):
            raise ConfigError(f"EncounterModel.wind_mps must be 3 finite numbers, got {w!r}")
        object.__setattr__(self, "wind_mps", w)

    @property
    def correlation_length_m(self) -> float:
        """lambda = sqrt(D tau / (1 + |V|^2 tau / (4 D))) [m]."""
        v2 = float(np.dot(self.wind_mps, self.wind_mps))
        d, tau = self.diffusivity_m2_s, self.lifetime_s
        return math.sqrt(d * tau / (1.0 + v2 * tau / (4.0 * d)))

    def rate_hz(self, points_m: np.ndarray, sources_m: np.ndarray) -> np.ndarray:
        """(N, M) mean hit rate [1/s] at points_m (N, 3) from each source in sources_m (M, 3),
        background included."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        s = np.asarray(sources_m, dtype=float).reshape(-1, 3)
        rel = p[:, None, :] - s[None, :, :]
        d = np.maximum(np.sqrt(np.einsum("nmk,nmk->nm", rel, rel)), self.near_m)
        adv = rel @ np.asarray(self.wind_mps) / (2.0 * self.diffusivity_m2_s)
        return (
            self.strength_m_hz / d * np.exp(adv - d / self.correlation_length_m)
            + self.background_hz
        )

    def hit_probability(self, points_m: np.ndarray, sources_m: np.ndarray) -> np.ndarray:
        """(N, M) P(hit in one action of dt_s) = 1 - exp(-rate dt)."""
        return -np.expm1(-self.rate_hz(points_m, sources_m) * self.dt_s)

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>") -> EncounterModel:
        """From the ``[encounter]`` table of a calibration TOML (unknown keys are an error)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{source} is not valid TOML: {e}") from e
        table = data.get("encounter")
        if not isinstance(table, dict):
            raise ConfigError(
                f"{source} has no [encounter] table; write one with scripts/calibrate_encounter.py"
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - names)
        if unknown:
            raise ConfigError(
                f"{source}: unknown [encounter] keys {unknown}; valid: {sorted(names)}"
            )
        kw = dict(table)
        if "wind_mps" in kw:
            kw["wind_mps"] = tuple(float(x) for x in kw["wind_mps"])
        return cls(**kw)

    def to_toml(self) -> str:
        """The ``[encounter]`` table, readable by :meth:`from_toml`."""
        w = ", ".join(f"{x:.6g}" for x in self.wind_mps)
        return (
            "[encounter]\n"
            f"strength_m_hz = {self.strength_m_hz:.6g}\n"
            f"diffusivity_m2_s = {self.diffusivity_m2_s:.6g}\n"
            f"lifetime_s = {self.lifetime_s:.6g}\n"
            f"wind_mps = [{w}]\n"
            f"near_m = {self.near_m:.6g}\n"
            f"background_hz = {self.background_hz:.6g}\n"
            f"dt_s = {self.dt_s:.6g}\n"
        )


def load_encounter_model(sensor: str) -> EncounterModel:
    """The packaged calibration oio_slam/data/calibration/encounter_<sensor>.toml."""
    from importlib import resources

    ref = resources.files("oio_slam") / "data" / "calibration" / f"encounter_{sensor}.toml"
    if not ref.is_file():
        raise ConfigError(
            f"no encounter calibration for sensor {sensor!r}; run "
            f"scripts/calibrate_encounter.py --sensor {sensor}"
        )
    return EncounterModel.from_toml(ref.read_text(encoding="utf-8"), source=str(ref))


class EncounterDetector:
    """Hits from bout flags, per sensor: ``update(o)`` is True at a bout's onset, False for an
    action without a bout, None inside a bout (no update; see the module docstring)."""

    def __init__(self) -> None:
        self._in_bout: dict[int, bool] = {}

    def reset(self) -> None:
        self._in_bout = {}

    def update(self, sensor_id: int, bout: bool) -> bool | None:
        was = self._in_bout.get(sensor_id, False)
        self._in_bout[sensor_id] = bool(bout)
        if bout:
            return None if was else True
        return False


def entropy(p: np.ndarray) -> float:
    """Shannon entropy [nats] of a normalised distribution p (M,)."""
    p = np.asarray(p, dtype=float)
    nz = p[p > 0]
    return float(-(nz * np.log(nz)).sum())


def bayes_update(posterior: np.ndarray, p_hit: np.ndarray, hit: bool) -> np.ndarray:
    """Posterior (M,) after one hit / no-hit with P(hit | r0) = p_hit (M,); normalised.

    A posterior that the evidence zeroes everywhere (impossible under the model) is returned
    unchanged."""
    like = p_hit if hit else 1.0 - p_hit
    post = posterior * like
    z = float(post.sum())
    if not (z > _TINY and math.isfinite(z)):
        return np.asarray(posterior, dtype=float).copy()
    return post / z


def _entropies(post: np.ndarray, like: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of like (C, M): (evidence (C,), entropy of post * like normalised (C,))."""
    w = post[None, :] * like
    z = w.sum(axis=1)
    safe = np.maximum(z, _TINY)
    q = w / safe[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(q > 0, q * np.log(q), 0.0).sum(axis=1)
    return z, h


def expected_entropy_drop(
    posterior: np.ndarray, p_hit: np.ndarray, found_mass: np.ndarray
) -> np.ndarray:
    """(C,) expected entropy drop [nats] of moving to each of C candidates (module docstring).

    posterior: (M,); p_hit: (C, M) P(hit at candidate c | source in cell m); found_mass: (C,)
    posterior mass of the cell at each candidate (the source found there: entropy 0)."""
    post = np.asarray(posterior, dtype=float)
    s = entropy(post)
    ph, s_hit = _entropies(post, p_hit)
    pm, s_miss = _entropies(post, 1.0 - p_hit)
    expected_after = ph * s_hit + pm * s_miss
    f = np.clip(np.asarray(found_mass, dtype=float), 0.0, 1.0)
    return f * s + (1.0 - f) * (s - expected_after)


def workspace_cells(
    workspace: Workspace, cell_m: float, *, margin_m: float = 0.08, z_floor_m: float = 0.0
) -> np.ndarray:
    """(M, 3) cell centres [m] on a cubic lattice of cell_m over the sensors' reach: the
    workspace shell widened by margin_m radially, in azimuth (margin_m at r_max) and upward,
    down to z_floor_m (the table)."""
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ConfigError(f"cell_m must be positive, got {cell_m!r}")
    w = workspace
    r_lo, r_hi = max(w.r_min_m - margin_m, 0.0), w.r_max_m + margin_m
    daz = margin_m / max(w.r_max_m, 1e-6)
    az_lo, az_hi = w.azimuth_min_rad - daz, w.azimuth_max_rad + daz
    z_lo, z_hi = z_floor_m + 0.5 * cell_m, w.z_max_m + margin_m
    axis = np.arange(-r_hi, r_hi + 1e-9, cell_m)
    zs = np.arange(z_lo, z_hi + 1e-9, cell_m)
    gx, gy, gz = np.meshgrid(axis, axis, zs, indexing="ij")
    r = np.hypot(gx, gy)
    az = np.arctan2(gy, gx)
    ok = (r >= r_lo) & (r <= r_hi) & (az >= az_lo) & (az <= az_hi)
    return np.column_stack([gx[ok], gy[ok], gz[ok]])


@dataclass(frozen=True, slots=True, kw_only=True)
class InfotaxisConfig:
    """cell_m: posterior grid spacing [m]; step_m / step_factors: the candidate nose moves are
    step_m x each factor along +-x, +-y, +-z [m] (default 8 and 16 cm: measured on 6 default
    MOX trials, the nose came within 0.09-0.34 m of the source, 2 first passes; 8 cm alone
    0.24-0.45 m, none; 8/16/24 cm 0.17-0.41 m, none); declare_radius_m /
    declare_mass: declare when this much posterior mass is within this distance of the nose;
    margin_m: how far beyond the fingertip workspace the grid reaches (the sensors sit ahead
    of the fingertip) [m]. found_term: include the published P_0 term (finding the source at
    r' ends the search); off on the arm, where arriving at the source is not an observable
    event (only the declaration ends the search), on in a grid world that reports it."""

    cell_m: float = 0.04
    step_m: float = 0.08
    step_factors: tuple[float, ...] = (1.0, 2.0)
    declare_radius_m: float = 0.10
    declare_mass: float = 0.9
    margin_m: float = 0.08
    found_term: bool = False

    def __post_init__(self) -> None:
        for name in ("cell_m", "step_m", "declare_radius_m", "margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"InfotaxisConfig.{name} must be positive, got {v!r}")
        f = tuple(float(x) for x in self.step_factors)
        if not f or not all(math.isfinite(x) and x > 0 for x in f):
            raise ConfigError("InfotaxisConfig.step_factors must be positive numbers")
        object.__setattr__(self, "step_factors", f)
        if not (0.0 < self.declare_mass < 1.0):
            raise ConfigError("InfotaxisConfig.declare_mass must be in (0, 1)")


_MOVES = np.vstack([np.eye(3), -np.eye(3)])


class InfotaxisPolicy:
    """Infotaxis over the workspace (module docstring)."""

    name = "infotaxis"

    def __init__(
        self,
        model: EncounterModel | None = None,
        config: InfotaxisConfig | None = None,
        workspace: Workspace | None = None,
        *,
        cells_m: np.ndarray | None = None,
    ) -> None:
        self.model = model or EncounterModel()
        self.config = config or InfotaxisConfig()
        self.workspace = workspace or Workspace()
        c = self.config
        self.cells_m = (
            workspace_cells(self.workspace, c.cell_m, margin_m=c.margin_m)
            if cells_m is None
            else np.asarray(cells_m, dtype=float).reshape(-1, 3)
        )
        if self.cells_m.shape[0] < 2:
            raise ConfigError("infotaxis needs at least two posterior cells")
        self.reset(np.array([0.25, 0.0, 0.2]), np.random.default_rng(0))

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self._rng = rng
        self.posterior = np.full(self.cells_m.shape[0], 1.0 / self.cells_m.shape[0])
        self.n_hits = 0
        self.n_observations = 0
        self._encounters = EncounterDetector()
        self.declared: tuple[np.ndarray, np.ndarray] | None = None

    def observe(self, position_m: np.ndarray, hit: bool) -> None:
        """Bayes update for one sensing action at position_m (3,) [m]."""
        p_hit = self.model.hit_probability(np.asarray(position_m, float)[None, :], self.cells_m)[0]
        self.posterior = bayes_update(self.posterior, p_hit, hit)
        self.n_hits += int(hit)
        self.n_observations += 1

    def mass_near(self, point_m: np.ndarray, radius_m: float) -> tuple[float, np.ndarray]:
        """(posterior mass within radius_m of point_m, boolean mask of those cells)."""
        near = np.linalg.norm(self.cells_m - np.asarray(point_m, float), axis=1) <= radius_m
        return float(self.posterior[near].sum()), near

    def choose(self, candidates_m: np.ndarray) -> tuple[int, np.ndarray]:
        """Index of the candidate (C, 3) with the largest expected entropy drop, and the drops."""
        cand = np.asarray(candidates_m, dtype=float).reshape(-1, 3)
        p_hit = self.model.hit_probability(cand, self.cells_m)
        found = np.zeros(len(cand))
        if self.config.found_term:
            # P_0: the mass of the cell each candidate lies in (nearest centre within half a cell)
            d = np.linalg.norm(cand[:, None, :] - self.cells_m[None, :, :], axis=2)
            j = np.argmin(d, axis=1)
            half = 0.5 * math.sqrt(3.0) * self.config.cell_m
            found = np.where(d[np.arange(len(cand)), j] <= half, self.posterior[j], 0.0)
        drops = expected_entropy_drop(self.posterior, p_hit, found)
        best = np.flatnonzero(drops >= drops.max() - 1e-12)
        i = int(best[0]) if best.size == 1 else int(best[self._rng.integers(best.size)])
        return i, drops

    def act(self, inp: PolicyInput) -> Command:
        c = self.config
        if self.declared is not None:
            return self._declare(inp)
        sensors = np.asarray(inp.world_t_sensors, dtype=float).reshape(-1, 3)
        for o in inp.observations:
            ok = 0 <= o.sensor_id < len(sensors) and np.all(np.isfinite(sensors[o.sensor_id]))
            if o.warm and ok:
                hit = self._encounters.update(o.sensor_id, bool(o.bout))
                if hit is not None:
                    self.observe(sensors[o.sensor_id], hit)
        nose = nose_position(inp)
        mass, near = self.mass_near(nose, c.declare_radius_m)
        if mass >= c.declare_mass:
            w = self.posterior[near] / mass
            mean = w @ self.cells_m[near]
            rel = self.cells_m[near] - mean
            cov = (w[:, None] * rel).T @ rel + (c.cell_m**2 / 12.0) * np.eye(3)
            self.declared = (mean, cov)
            return self._declare(inp)
        ee = np.asarray(inp.world_t_ee, dtype=float).reshape(3)
        ee_targets = np.array(
            [
                ee_target_for_nose(inp, nose + f * c.step_m * m, self.workspace)
                for f in c.step_factors
                for m in _MOVES
            ]
        )
        noses = ee_targets + (nose - ee)  # where the nose ends up after the clipped move
        i, drops = self.choose(noses)
        return Command(
            ee_targets[i],
            note=f"infotaxis: move {i}, mass near {mass:.2f}",
            phase="search",
            expected_gain=float(drops[i]),
        )

    def _declare(self, inp: PolicyInput) -> Command:
        assert self.declared is not None  # _declare runs once a declaration is made
        mean, cov = self.declared
        ee = self.workspace.clip(np.asarray(inp.world_t_ee, dtype=float).reshape(3))
        return Command(
            ee,
            done=True,
            declared_position_m=mean,
            declared_covariance_m2=cov,
            phase="declare",
            note="infotaxis: posterior mass at the nose",
        )
