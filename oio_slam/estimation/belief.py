"""A grid belief over the odour source position, updated from the first reading.

The source position x lives on a regular grid of cells over the reachable workspace (plus a
margin); the source strength A is marginalised over a small grid of values around the
calibrated one (with a Gaussian prior). Each reading z at sensor position p adds, to every
(x, A) pair, the log-likelihood of z under the calibrated censored RSSI model at range
|x - p|:

- a detection (z above the model's detection level c): log N(z; pred(|x - p|, A), s^2);
- a non-detection (z <= c): log Phi((c - pred) / s), "the RSSI here is below the level",
  which is what makes "nothing here" push the belief away from the places it visited.

s may depend on the distance: with a heteroscedastic model (``sigma_near_db`` > 0, see
:meth:`oio_slam.models.rssi.RssiModel.sigma_at`) each cell's s is the sigma of a reading at
that cell's distance |x - p| from the sensor (the hypothesised true distance), so a reading
next to a hypothesised source is weighed as the few-dB reading it would be there, and a far
one as the many-dB one. The detection term keeps its -log s normalisation: the likelihood is
compared across cells whose s differ, and dropping it would favour the cells where s is large.

Two residual models (:attr:`GridBeliefConfig.residuals`), each a stated likelihood:

- ``"inflated"`` (default): the readings independent, s the model's effective sigma (the
  single-reading sigma inflated by sqrt of the readings' correlation time tau, so that N
  correlated readings count as N / tau independent ones; heteroscedastic:
  ``factor_sigma_at(|x - p|)``);
- ``"ar1"``: the residuals r_k = z_k - pred(|x - p_k|, A) of one chain of readings (one per
  sensor, or one for the whole nose: :attr:`GridBeliefConfig.ar1_chain`) are a stationary
  first-order Gauss-Markov sequence of marginal sigma s (the single-reading sigma) and
  correlation phi^g between readings g steps apart, phi = (tau - 1) / (tau + 1) (the AR(1)
  sequence whose integrated autocorrelation time is the model's tau). The exact likelihood
  prewhitens: the first detection of a chain adds log N(r_k; 0, s^2), each later one
  log N(r_k - phi^g r_prev; 0, s^2 (1 - phi^(2 g))), per cell and strength. A non-detection
  breaks the chain (the next detection starts it again) and keeps its one-sided term
  log Phi((c - pred) / s_eff) at the effective sigma (a run of non-detections at one place
  repeats much of one reading: the inflated model's discount). With a heteroscedastic model
  the chain runs on the standardised residuals e_k = r_k / s(d_k), s(d) = ``sigma_at(d)``: a
  unit-variance AR(1) sequence, so z_k has the model's marginal N(pred, s(d_k)^2) and two
  readings the correlation phi^g whatever their sigmas (covariance s_i s_j phi^g). Each later
  detection adds log N(e_k - phi^g e_prev; 0, 1 - phi^(2 g)) - log s(d_k).

:attr:`GridBelief.log_evidence` keeps the log marginal likelihood of every reading so far (the
prior normalised over cells and strengths), so that models or sensor lags can be compared by
their evidence on the same readings.

:meth:`GridBelief.expected_information` scores candidate sensing points by the mutual
information between the source position and the (discretised) outcome of one reading there:
a non-detection or one of a few detected RSSI levels, predicted over a sample of the belief.
The levels are fixed dB edges, the same for every cell (mutual information needs one outcome
partition for all hypotheses): above the detection level, steps of ``info_levels_db`` times a
reading's sigma. With a constant sigma that sigma is one number and the ladder stops at the
last level; with a heteroscedastic model each step is in units of the sigma of a reading whose
prediction (at the calibrated strength) is that level, i.e. at the range where that RSSI is
expected, and the ladder's last step repeats up to the largest prediction: near the source,
where readings vary by a dB or two, the bins are that fine, far out they are wide.

A model with a drift (the plume carried by a mean flow, ``RssiModel.drift_per_m``) adds to
each (cell, reading) prediction the cell's drift term at the offset sensor - cell
(``RssiModel.drift_db``): the readings' likelihood is the anisotropic one. The outcome tables
of :meth:`GridBelief.expected_information` stay tabulated by range: they use the isotropic
mean.

The RSSI model enters in exactly one place, :class:`RssiLikelihood` (``predict`` and the
sigma/censoring level); everything else works on its predictions. A caller that predicts a
reading otherwise (the sensor's rise/decay response along its path,
:mod:`oio_slam.models.response`) hands each reading's per-cell prediction at strength 0 dB to
:meth:`GridBelief.update` (``predicted_db``); the terms are then computed as for a drift.
Pure numpy, no I/O.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from oio_slam.errors import ConfigError, MeasurementError
from oio_slam.models.rssi import ar1_phi as ar1_coefficient  # the one definition of phi(tau)

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_TABLE_STEP_M = 1e-3  # range bins of the tabulated model [m] (<= 0.11 dB at the steepest slope)
_MAX_LEVELS = 48  # most outcome bin edges of a heteroscedastic model's ladder


class RangeModel(Protocol):
    """What the belief needs of an RSSI model (today's frontend.rssi.LogDistanceModel)."""

    @property
    def a_db(self) -> float: ...

    @property
    def sigma_db(self) -> float: ...

    def predict_rssi(self, range_m, a_db: float | None = None): ...

    @property
    def effective_sigma_db(self) -> float: ...

    @property
    def censor_db(self) -> float | None: ...

    @property
    def correlation_readings(self) -> float: ...

    @property
    def heteroscedastic(self) -> bool: ...

    def sigma_at(self, d_m): ...

    def factor_sigma_at(self, d_m, var_m2=0.0): ...

    def drift_db(self, offsets_m): ...


RESIDUAL_MODELS = ("inflated", "ar1")
AR1_CHAINS = ("sensor", "nose")
SIGMA_PROFILES = ("model", "constant")


@dataclass(frozen=True, slots=True)
class RssiLikelihood:
    """The one place the belief calls the RSSI model.

    model: the calibrated censored log-distance model. sigma_db: the per-reading sigma the
    posterior uses [dB] (the model's effective sigma: correlation counted once). censor_db: the
    detection level [dB] (None: every reading is a detection). reading_sigma_db: the sigma of
    one reading on its own [dB] (what one new reading can tell, before its correlation with
    earlier ones is discounted; see GridBeliefConfig.info_sigma). phi: the AR(1) coefficient
    between consecutive readings (:func:`ar1_coefficient` of the model's correlation time).
    The two sigmas are the far-field ones of a heteroscedastic model; :meth:`sigma_at` and
    :meth:`reading_sigma_at` give them at a distance.
    """

    model: RangeModel
    sigma_db: float
    censor_db: float | None
    reading_sigma_db: float
    phi: float = 0.0

    @classmethod
    def from_model(cls, model: RangeModel) -> RssiLikelihood:
        sigma = float(model.effective_sigma_db)
        one = float(model.sigma_db)
        for v in (sigma, one):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"the RSSI model's sigmas must be > 0, got {v!r}")
        c = model.censor_db
        phi = ar1_coefficient(getattr(model, "correlation_readings", 1.0))
        return cls(model, sigma, None if c is None else float(c), one, phi)

    @property
    def heteroscedastic(self) -> bool:
        """The model's residual sigma depends on the sensor-source distance."""
        return bool(getattr(self.model, "heteroscedastic", False))

    def sigma_at(self, d_m: np.ndarray, var_m2: float = 0.0) -> np.ndarray:
        """The posterior's per-reading sigma [dB] at sensor-source distances d_m [m] (shape
        of d_m), for a source known to a variance var_m2 (trace of its covariance [m^2]): the
        model's ``factor_sigma_at``; sigma_db everywhere without a near sigma."""
        d = np.asarray(d_m, dtype=np.float64)
        if not self.heteroscedastic:
            return np.full(d.shape, self.sigma_db)
        return np.asarray(self.model.factor_sigma_at(d, var_m2), dtype=np.float64)

    def reading_sigma_at(self, d_m: np.ndarray) -> np.ndarray:
        """One reading's own sigma [dB] at sensor-source distances d_m [m] (the model's
        ``sigma_at``; reading_sigma_db everywhere without a near sigma)."""
        d = np.asarray(d_m, dtype=np.float64)
        if not self.heteroscedastic:
            return np.full(d.shape, self.reading_sigma_db)
        return np.asarray(self.model.sigma_at(d), dtype=np.float64)

    def predict(self, d_m: np.ndarray, a_db: np.ndarray) -> np.ndarray:
        """Expected RSSI [dB], shape d_m.shape + (len(a_db),), for ranges d_m [m] and strengths
        a_db (nA,) [dB]."""
        d = np.asarray(d_m, dtype=np.float64)
        out = np.empty(d.shape + (len(a_db),))
        for m, a in enumerate(a_db):
            out[..., m] = self.model.predict_rssi(d, float(a))
        return out

    @property
    def has_drift(self) -> bool:
        """The model's mean carries the plume's drift (RssiModel.drift_per_m non-zero)."""
        return bool(getattr(self.model, "has_drift", False))

    def drift_db(self, offsets_m: np.ndarray) -> np.ndarray:
        """(M,) the model's drift term [dB] at offsets sensor - source (M, 3) [m]
        (RssiModel.drift_db): added to :meth:`predict` at |offset|."""
        return np.asarray(self.model.drift_db(offsets_m), dtype=np.float64)

    def slope(self, d_m: np.ndarray, a_db: float) -> np.ndarray:
        """d RSSI / d range [dB/m] at ranges d_m [m] (central difference of :meth:`predict`,
        1 mm steps; one-sided at zero range)."""
        d = np.asarray(d_m, dtype=np.float64)
        h = 1e-3
        lo = np.maximum(d - h, 0.0)
        a = np.array([a_db])
        return (self.predict(d + h, a)[..., 0] - self.predict(lo, a)[..., 0]) / (d + h - lo)


def pairwise_distances(a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """(P, M) Euclidean distances [m] between the rows of a_m (P, 3) and b_m (M, 3) [m].

    The same numbers as ``np.linalg.norm(a[:, None] - b[None], axis=2)`` (the squares summed
    in the same order, x then y then z), a few times faster: three (P, M) differences instead
    of one (P, M, 3) array reduced along its short last axis.
    """
    a = np.asarray(a_m, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_m, dtype=np.float64).reshape(-1, 3)
    d2 = np.subtract.outer(a[:, 0], b[:, 0])
    d2 *= d2
    for k in (1, 2):
        dk = np.subtract.outer(a[:, k], b[:, k])
        dk *= dk
        d2 += dk
    return np.sqrt(d2, out=d2)


def _row_sums(a: np.ndarray) -> np.ndarray:
    """(N,) sums of the rows of a (N, K): on a short row (K < 8, which numpy sums one element
    after the other) column by column in the same order, without numpy's per-row reduction
    overhead; a longer row by numpy's own sum."""
    if a.shape[1] >= 8:
        return a.sum(axis=1)
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        out += a[:, j]
    return out


def _entropy(q: np.ndarray, axis: int) -> np.ndarray:
    q = np.clip(q, 1e-300, 1.0)
    h = np.log(q)
    h *= q
    h = _row_sums(h) if axis == 1 and h.ndim == 2 else h.sum(axis=axis)
    return np.negative(h, out=h)


def _log_ndtr(x: np.ndarray) -> np.ndarray:
    from scipy.special import log_ndtr

    return log_ndtr(x)


def _ndtr(x: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return ndtr(x)


@dataclass(frozen=True, slots=True, kw_only=True)
class GridBeliefConfig:
    """resolution_m: grid spacing [m]. margin_m: how far beyond the workspace the grid goes
    [m] (a source just outside the reach can still be approached within the success radius).
    strength_offsets_db: the source strengths A marginalised, as offsets from the calibrated
    A [dB]; strength_prior_sigma_db: their Gaussian prior's sigma [dB]. info_sigma: the
    outcome model of :meth:`GridBelief.expected_information`, "reading" (one reading's own
    sigma: the caller discounts its correlation with earlier readings) or "effective" (the
    posterior's inflated sigma, an average discount). info_samples: cells
    drawn from the belief to score a candidate reading; info_levels_db: detected-RSSI
    bin edges above the detection level, in units of the per-reading sigma (an outcome is a
    non-detection or one of these bins; with a heteroscedastic model, steps in units of the
    sigma at the range where each level is expected, the last step repeated up to the
    largest prediction: see the module docstring). residuals: the readings' likelihood, "inflated"
    (independent readings at the effective sigma) or "ar1" (Gauss-Markov residuals,
    prewhitened; see the module docstring). ar1_chain: with "ar1", "sensor" (one chain per
    sensor id: update needs sensor_ids) or "nose" (one chain over every reading in order).
    ar1_phi: the AR(1) coefficient between consecutive steps, in [0, 1) (None: from the
    model's correlation time, :func:`ar1_coefficient`). sigma_profile: "model" (each cell at
    the sigma of its distance when the model's sigma grows with distance) or "constant"
    (default: the model's far-field sigma at every distance, as for a model without a near
    sigma). "constant" is the default because on the simulator's trial readings the "model"
    posterior concentrates on the wrong place: a spot where the nose dwelt, its smooth run of
    readings explained as a weaker source right there (each reading's -log s(d) favours the
    cells next to the sensor, and the correlated run counts it once per reading); see
    docs/results/ideal-posterior.md."""

    resolution_m: float = 0.03
    margin_m: float = 0.0
    strength_offsets_db: tuple[float, ...] = (-12.0, -6.0, 0.0, 6.0, 12.0)
    strength_prior_sigma_db: float = 6.0
    info_sigma: str = "reading"
    info_samples: int = 128
    info_levels_db: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 3.0)
    residuals: str = "inflated"
    ar1_chain: str = "sensor"
    ar1_phi: float | None = None
    sigma_profile: str = "constant"

    def __post_init__(self) -> None:
        for name in ("resolution_m", "strength_prior_sigma_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"GridBeliefConfig.{name} must be positive, got {v!r}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ConfigError(f"GridBeliefConfig.margin_m must be >= 0, got {self.margin_m!r}")
        offsets = self.strength_offsets_db
        if not offsets or not all(math.isfinite(v) for v in offsets):
            raise ConfigError("GridBeliefConfig.strength_offsets_db needs finite values")
        if self.info_sigma not in ("reading", "effective"):
            raise ConfigError(
                f"GridBeliefConfig.info_sigma must be 'reading' or 'effective', "
                f"got {self.info_sigma!r}"
            )
        if not (isinstance(self.info_samples, int) and self.info_samples >= 8):
            raise ConfigError(
                f"GridBeliefConfig.info_samples must be an integer >= 8, got {self.info_samples!r}"
            )
        lv = self.info_levels_db
        if not lv or any(b <= a for a, b in itertools.pairwise(lv)) or lv[0] <= 0:
            raise ConfigError("GridBeliefConfig.info_levels_db must be positive and increasing")
        if self.residuals not in RESIDUAL_MODELS:
            raise ConfigError(
                f"GridBeliefConfig.residuals must be one of {RESIDUAL_MODELS}, "
                f"got {self.residuals!r}"
            )
        if self.ar1_chain not in AR1_CHAINS:
            raise ConfigError(
                f"GridBeliefConfig.ar1_chain must be one of {AR1_CHAINS}, got {self.ar1_chain!r}"
            )
        if self.sigma_profile not in SIGMA_PROFILES:
            raise ConfigError(
                f"GridBeliefConfig.sigma_profile must be one of {SIGMA_PROFILES}, "
                f"got {self.sigma_profile!r}"
            )
        phi = self.ar1_phi
        if phi is not None and not (math.isfinite(phi) and 0.0 <= phi < 1.0):
            raise ConfigError(f"GridBeliefConfig.ar1_phi must be in [0, 1) or None, got {phi!r}")


@dataclass(slots=True)
class _Chain:
    """The last detection of one AR(1) chain: its step and its (N, nA) residuals [dB]."""

    step: int
    residual: np.ndarray = field(repr=False)  # standardised (r / s(d)) when heteroscedastic


def workspace_cells(workspace, resolution_m: float, margin_m: float = 0.0) -> np.ndarray:
    """(N, 3) [m] centres of a regular grid inside a cylindrical-shell workspace (an object
    with r_min_m, r_max_m, z_min_m, z_max_m, azimuth_min_rad, azimuth_max_rad, e.g.
    control.policy_base.Workspace) grown by margin_m (the floor z = 0 stays the floor)."""
    ws = workspace
    r_lo, r_hi = max(ws.r_min_m - margin_m, 0.0), ws.r_max_m + margin_m
    z_lo, z_hi = max(ws.z_min_m - margin_m, 0.0), ws.z_max_m + margin_m
    h = float(resolution_m)
    xs = np.arange(-r_hi, r_hi + 0.5 * h, h)
    zs = np.arange(z_lo, z_hi + 0.5 * h, h)
    X, Y, Z = np.meshgrid(xs, xs, zs, indexing="ij")
    p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    r = np.hypot(p[:, 0], p[:, 1])
    az = np.arctan2(p[:, 1], p[:, 0])
    # the azimuth margin: margin_m of arc at the outer radius
    da = margin_m / max(ws.r_max_m, 1e-6)
    keep = (
        (r >= r_lo)
        & (r <= r_hi)
        & (az >= ws.azimuth_min_rad - da)
        & (az <= ws.azimuth_max_rad + da)
    )
    if not np.any(keep):
        raise ConfigError("the workspace holds no grid cell: lower GridBeliefConfig.resolution_m")
    return p[keep]


class GridBelief:
    """Posterior over the source position on a grid, A marginalised (see module docstring).

    cells_m: (N, 3) cell centres [m]. likelihood: the RSSI model wrapper. The prior is uniform
    over the cells and Gaussian in A about the calibrated value.
    """

    def __init__(
        self,
        cells_m: np.ndarray,
        likelihood: RssiLikelihood,
        config: GridBeliefConfig | None = None,
    ) -> None:
        cells = np.asarray(cells_m, dtype=np.float64)
        if (
            cells.ndim != 2
            or cells.shape[1] != 3
            or cells.shape[0] == 0
            or not np.all(np.isfinite(cells))
        ):
            raise ConfigError(f"GridBelief needs finite (N, 3) cells, got shape {cells.shape}")
        self.config = config or GridBeliefConfig()
        self.cells_m = cells
        self.likelihood = likelihood
        off = np.asarray(self.config.strength_offsets_db, dtype=np.float64)
        self.strengths_db = float(likelihood.model.a_db) + off
        prior_a = -0.5 * (off / self.config.strength_prior_sigma_db) ** 2
        self._log_prior = np.broadcast_to(
            prior_a - np.log(np.exp(prior_a).sum()), (cells.shape[0], off.size)
        ).copy()
        self._log_post = self._log_prior.copy()  # (N, nA), unnormalised log posterior
        self.n_readings = 0
        self.n_censored = 0
        self._log_shift = 0.0  # what has been subtracted from _log_post to keep it in range
        self._step = -1  # the step of the latest update
        self._chains: dict[int, _Chain] = {}  # AR(1) chain key -> its last detection
        phi = self.config.ar1_phi
        self.ar1_phi = likelihood.phi if phi is None else float(phi)
        # the model tabulated once on 1 mm range bins (lookups, not model calls,
        # in the per-reading and per-candidate loops): predicted RSSI, the non-detection
        # log-likelihood and the outcome probabilities per (range bin, strength)
        lo, hi = cells.min(axis=0), cells.max(axis=0)
        d_max = float(np.linalg.norm(hi - lo)) + 0.5
        self._d_step = _TABLE_STEP_M
        d_tab = np.arange(0.0, d_max + self._d_step, self._d_step)
        self._mu_tab = likelihood.predict(d_tab, self.strengths_db)  # (D, nA)
        c = likelihood.censor_db
        # each cell at the sigma of its own distance (else the far-field sigma everywhere)
        self.heteroscedastic = likelihood.heteroscedastic and self.config.sigma_profile == "model"
        if self.heteroscedastic:
            # per range bin: the posterior's sigma, its log, one reading's own sigma (D,)
            self._sig_tab = likelihood.sigma_at(d_tab)
            self._log_sig_tab = np.log(self._sig_tab)
            self._sig1_tab = likelihood.reading_sigma_at(d_tab)
            s: float | np.ndarray = self._sig_tab[:, None]
        else:
            s = likelihood.sigma_db
        self._cens_tab = None if c is None else _log_ndtr((c - self._mu_tab) / s)
        # a moving (or not yet settled) reading keeps the far sigma (RssiModel.sigma_at)
        self._cens_far_tab = (
            self._cens_tab
            if c is None or not self.heteroscedastic
            else _log_ndtr((c - self._mu_tab) / likelihood.sigma_db)
        )
        self.settle_s = float(getattr(likelihood.model, "settle_s", 0.0))
        # the model's mean carries the plume's drift: each reading adds its per-cell drift
        # term to the tabulated prediction (the censored terms are then computed, not looked up)
        self.drift = likelihood.has_drift
        base = c if c is not None else float(np.median(self._mu_tab))
        if self.heteroscedastic:
            si_tab = self._sig_tab if self.config.info_sigma == "effective" else self._sig1_tab
            edges = self._level_edges(base, d_tab, si_tab)
            si: float | np.ndarray = si_tab[:, None, None]
        else:
            si = s if self.config.info_sigma == "effective" else likelihood.reading_sigma_db
            edges = base + si * np.concatenate([[0.0], self.config.info_levels_db])
        self.outcome_edges_db = edges  # (E,) [dB] the outcome bins' edges (module docstring)
        cdf = _ndtr((edges[None, None, :] - self._mu_tab[..., None]) / si)  # (D, nA, E)
        pad = np.zeros(self._mu_tab.shape + (1,))
        self._probs_tab = np.clip(
            np.diff(np.concatenate([pad, cdf, pad + 1.0], axis=2), axis=2), 0.0, 1.0
        )  # (D, nA, B)
        self._joint: np.ndarray | None = None  # cached normalised posterior
        self._cell_w = np.empty(0)  # cached cell marginal of _joint
        self._peak_index = 0  # cached argmax of _cell_w
        self._peak_weight = 0.0  # cached max of _cell_w
        self._entropy_nats: float | None = None  # cached entropy of _cell_w
        self._strength_w: np.ndarray | None = None  # cached strength marginal of _joint
        self._mean_m: np.ndarray | None = None  # cached posterior mean
        self._log_z = 0.0  # cached log of the sum of exp(_log_post)
        self._outcome_tab: tuple[np.ndarray, np.ndarray] | None = None

    def _level_edges(self, base_db: float, d_tab: np.ndarray, si_tab: np.ndarray) -> np.ndarray:
        """(E,) outcome bin edges [dB] for a heteroscedastic model (module docstring): from
        base_db up, steps of the info_levels_db increments times the sigma si_tab (D,) of the
        range bin d_tab (D,) [m] where the calibrated strength predicts the current edge, the
        last increment repeated until an edge passes the largest prediction (at most
        _MAX_LEVELS edges)."""
        lv = np.asarray(self.config.info_levels_db, dtype=np.float64)
        steps = np.diff(np.concatenate([[0.0], lv]))
        mu0 = self.likelihood.predict(d_tab, np.array([self.likelihood.model.a_db]))[:, 0]
        top = float(self._mu_tab.max())
        edges = [float(base_db)]
        while len(edges) < _MAX_LEVELS and (len(edges) <= lv.size or edges[-1] < top):
            # mu0 does not increase with range: the first bin at or below the edge
            k = min(int(np.searchsorted(-mu0, -edges[-1])), mu0.size - 1)
            step = steps[min(len(edges) - 1, steps.size - 1)]
            edges.append(edges[-1] + step * float(si_tab[k]))
        return np.array(edges)

    def _bins(self, d_m: np.ndarray) -> np.ndarray:
        """Range bin index of distances d_m [m] (nearest bin, clipped to the table)."""
        i = np.rint(np.asarray(d_m) / self._d_step).astype(np.intp)
        return np.minimum(i, self._mu_tab.shape[0] - 1, out=i)

    def _cell_bins(self, point_m: np.ndarray) -> np.ndarray:
        """(N,) range bin of every cell's distance from point_m (3,) [m]."""
        return self._bins(self._cell_distances(point_m))

    def _cell_distances(self, point_m: np.ndarray) -> np.ndarray:
        """(N,) distance [m] of every cell from point_m (3,) [m]."""
        return pairwise_distances(np.asarray(point_m, dtype=np.float64), self.cells_m)[0]

    @classmethod
    def for_workspace(
        cls, workspace, model: RangeModel, config: GridBeliefConfig | None = None
    ) -> GridBelief:
        """A belief over the cells of ``workspace`` (see :func:`workspace_cells`)."""
        cfg = config or GridBeliefConfig()
        return cls(
            workspace_cells(workspace, cfg.resolution_m, cfg.margin_m),
            RssiLikelihood.from_model(model),
            cfg,
        )

    def fresh(self) -> GridBelief:
        """A new belief at the prior, on the same cells, likelihood, config and strengths."""
        out = GridBelief.__new__(GridBelief)
        for name, value in self.__dict__.items():
            setattr(out, name, value)
        out._log_post = self._log_prior.copy()
        out._joint = None
        out._outcome_tab = None
        out.n_readings = 0
        out.n_censored = 0
        out._log_shift = 0.0
        out._step = -1
        out._chains = {}
        return out

    # -- update ---------------------------------------------------------------------------
    def _settled(self, n: int, still_s) -> np.ndarray:
        """(n,) which readings take the distance-dependent sigma: all without a
        heteroscedastic profile or without still times (still_s None), else those whose
        sensor had held still for the model's settle_s."""
        if still_s is None or not self.heteroscedastic:
            return np.ones(n, bool)
        st = np.asarray(still_s, dtype=np.float64).reshape(-1)
        if st.size != n:
            raise MeasurementError(f"{n} readings but {st.size} still times")
        return st >= self.settle_s

    def log_likelihood(
        self, rssi: np.ndarray, sensor_positions_m: np.ndarray, still_s=None, predicted_db=None
    ) -> np.ndarray:
        """(N, nA) summed log-likelihood of readings rssi (R,) [dB] taken at sensor positions
        (R, 3) [m] under every (cell, strength) hypothesis, the readings independent (the
        "inflated" model; the "ar1" one depends on the chains' state and is applied by
        :meth:`update`). still_s (R,): how long each reading's sensor had held still [s]; with
        a heteroscedastic profile a reading not yet settled keeps the far sigma (None: every
        reading settled). predicted_db (R, N): the caller's prediction of each reading at every
        cell (:meth:`update`)."""
        z = np.asarray(rssi, dtype=np.float64).reshape(-1)
        p = np.asarray(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
        if z.shape[0] != p.shape[0]:
            raise MeasurementError(f"{z.size} readings but {p.shape[0]} sensor positions")
        settled = self._settled(z.size, still_s)
        given = self._predicted(z.size, predicted_db)
        out = np.zeros_like(self._log_post)
        lk = self.likelihood
        s = lk.sigma_db
        log_s = math.log(s)
        for r_i, (zr, pr, ok) in enumerate(zip(z, p, settled, strict=True)):
            i = self._cell_bins(pr)
            if self.drift or given is not None:
                mu = self._mu(i, pr, None if given is None else given[r_i])
                out += self._drift_log_likelihood(float(zr), mu, i, bool(ok))
                continue
            if self._cens_tab is not None and lk.censor_db is not None and zr <= lk.censor_db:
                far = self._cens_far_tab if self._cens_far_tab is not None else self._cens_tab
                out += np.take(self._cens_tab if ok else far, i, axis=0)
            elif self.heteroscedastic and ok:
                # each cell at the sigma of its own distance, with its -log s
                r = (zr - np.take(self._mu_tab, i, axis=0)) / self._sig_tab[i][:, None]
                r *= r
                r *= -0.5
                r -= (self._log_sig_tab[i] + _LOG_SQRT_2PI)[:, None]
                out += r
            else:
                # -0.5 r^2 - log s - log sqrt(2 pi), in place (the same operations in order)
                r = zr - np.take(self._mu_tab, i, axis=0)
                r /= s
                q = r * -0.5
                q *= r
                q -= log_s
                q -= _LOG_SQRT_2PI
                out += q
        return out

    def update(
        self,
        rssi,
        sensor_positions_m,
        sensor_ids=None,
        step: int | None = None,
        still_s=None,
        predicted_db=None,
    ) -> None:
        """Add readings rssi (R,) [dB] taken at sensor positions (R, 3) [m] (a detection or a
        non-detection each). sensor_ids (R,): each reading's sensor (the AR(1) chains per
        sensor need them). step: the sensing action the readings belong to (non-decreasing
        over updates; None: the one after the previous update's); the AR(1) correlation of
        two readings of a chain g steps apart is phi^g (readings of one chain within one step
        are taken one step apart). still_s (R,): how long each reading's sensor had held still
        [s] (:meth:`log_likelihood`; None: every reading settled). predicted_db (R, N): each
        reading's predicted rssi [dB] at every cell for a source of strength 0 dB, when the
        caller predicts it (e.g. the sensor's response along its path,
        oio_slam.models.response); the strengths are added to it and the terms are computed as
        for a drift (None: the model at each cell's distance from the sensor position).
        Readings that are not finite raise MeasurementError."""
        z = np.asarray(rssi, dtype=np.float64).reshape(-1)
        p = np.asarray(sensor_positions_m, dtype=np.float64).reshape(-1, 3)
        if z.size == 0:
            return
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(p))):
            raise MeasurementError(
                "belief update needs finite readings and sensor positions; drop NaN readings first"
            )
        k = self._step + 1 if step is None else int(step)
        if k < self._step:
            raise MeasurementError(
                f"belief update at step {k} after step {self._step}: steps must not decrease"
            )
        if self.config.residuals == "ar1":
            ll = self._ar1_log_likelihood(
                z,
                p,
                self._chain_keys(z.size, sensor_ids),
                k,
                self._settled(z.size, still_s),
                self._predicted(z.size, predicted_db),
            )
        elif predicted_db is None:
            ll = self.log_likelihood(z, p, still_s)
        else:
            ll = self.log_likelihood(z, p, still_s, predicted_db=predicted_db)
        self._step = k
        self._log_post += ll
        m = float(self._log_post.max())
        self._log_post -= m  # keep it in range
        self._log_shift += m
        self._joint = None
        self._outcome_tab = None
        self.n_readings += int(z.size)
        c = self.likelihood.censor_db
        if c is not None:
            self.n_censored += int(np.count_nonzero(z <= c))

    def _predicted(self, n: int, predicted_db) -> np.ndarray | None:
        """predicted_db of :meth:`update` as a finite (n, N) array (None stays None)."""
        if predicted_db is None:
            return None
        g = np.asarray(predicted_db, dtype=np.float64)
        if g.shape != (n, self.cells_m.shape[0]) or not np.all(np.isfinite(g)):
            raise MeasurementError(
                f"predicted_db must be finite ({n}, {self.cells_m.shape[0]}), got {g.shape}"
            )
        return g

    def _mu(self, i: np.ndarray, sensor_m: np.ndarray, given: np.ndarray | None = None):
        """(N, nA) predicted rssi [dB] of a reading at sensor_m (3,) [m] under every (cell,
        strength) hypothesis, the cells in range bins i (N,): the tabulated prediction plus,
        with a drift, each cell's drift term (RssiLikelihood.drift_db); given (N,): the
        caller's prediction at strength 0 dB instead (the strengths added)."""
        if given is not None:
            return given[:, None] + self.strengths_db[None, :]
        mu = self._mu_tab[i]
        if self.drift:
            mu += self.likelihood.drift_db(sensor_m - self.cells_m)[:, None]
        return mu

    def _drift_log_likelihood(
        self, z_db: float, mu: np.ndarray, i: np.ndarray, settled: bool
    ) -> np.ndarray:
        """(N, nA) log-likelihood of one reading z_db [dB] whose predictions mu (N, nA) carry
        the drift (cells in range bins i (N,)), the readings independent: as
        :meth:`log_likelihood`, the censored term computed instead of looked up."""
        lk = self.likelihood
        if self.heteroscedastic and settled:
            s: float | np.ndarray = self._sig_tab[i][:, None]
            log_s: float | np.ndarray = self._log_sig_tab[i][:, None]
        else:
            s = lk.sigma_db
            log_s = math.log(s)
        c = lk.censor_db
        if c is not None and z_db <= c:
            return _log_ndtr((c - mu) / s)
        r = (z_db - mu) / s
        return -0.5 * r * r - log_s - _LOG_SQRT_2PI

    def _chain_keys(self, n: int, sensor_ids) -> np.ndarray:
        """(n,) the AR(1) chain of each reading: its sensor id, or 0 for the nose chain."""
        if self.config.ar1_chain == "nose":
            return np.zeros(n, dtype=np.intp)
        if sensor_ids is None:
            raise MeasurementError(
                "AR(1) chains per sensor need sensor_ids in GridBelief.update "
                '(or GridBeliefConfig.ar1_chain="nose")'
            )
        ids = np.asarray(sensor_ids).reshape(-1)
        if ids.size != n:
            raise MeasurementError(f"{n} readings but {ids.size} sensor ids")
        return ids.astype(np.intp)

    def _ar1_log_likelihood(
        self,
        z: np.ndarray,
        p: np.ndarray,
        chains: np.ndarray,
        step: int,
        settled: np.ndarray | None = None,
        given: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, nA) log-likelihood of readings z (R,) [dB] at sensor positions p (R, 3) [m]
        under the AR(1) residual model (module docstring), updating the chains' states.
        given (R, N): the caller's predictions at strength 0 dB (:meth:`update`)."""
        out = np.zeros_like(self._log_post)
        lk = self.likelihood
        s, c = lk.reading_sigma_db, lk.censor_db
        ok_all = np.ones(z.size, bool) if settled is None else settled
        for r_i, (zr, pr, key, ok) in enumerate(zip(z, p, chains, ok_all, strict=True)):
            i = self._cell_bins(pr)
            mu = self._mu(i, pr, None if given is None else given[r_i])
            if self._cens_tab is not None and c is not None and zr <= c:
                if self.drift or given is not None:
                    out += self._drift_log_likelihood(float(zr), mu, i, bool(ok))
                else:
                    far = self._cens_far_tab if self._cens_far_tab is not None else self._cens_tab
                    out += (self._cens_tab if ok else far)[i]
                self._chains.pop(int(key), None)  # a non-detection breaks the chain
                continue
            if self.heteroscedastic:
                out += self._ar1_standardised(zr, i, int(key), step, bool(ok), mu)
                continue
            r = zr - mu  # (N, nA) residual under each hypothesis
            prev = self._chains.get(int(key))
            if prev is None or self.ar1_phi == 0.0:
                e, se = r.copy(), s
            else:
                rho = self.ar1_phi ** max(step - prev.step, 1)
                e, se = r - rho * prev.residual, s * math.sqrt(1.0 - rho * rho)
            e *= 1.0 / se
            np.square(e, out=e)
            e *= -0.5
            out += e
            out -= math.log(se) + _LOG_SQRT_2PI
            self._chains[int(key)] = _Chain(step, r)
        return out

    def _ar1_standardised(
        self,
        z_db: float,
        i: np.ndarray,
        key: int,
        step: int,
        settled: bool = True,
        mu: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, nA) log-likelihood of one detection z_db [dB] whose cells lie in range bins i
        (N,), the chain on standardised residuals (heteroscedastic model, module docstring;
        a reading not settled at the far sigma); updates the chain. mu: the (N, nA)
        predictions (None: the tabulated ones of bins i)."""
        s = (
            self._sig1_tab[i]  # (N,) one reading's sigma at each cell's distance
            if settled
            else np.full(i.shape, self.likelihood.reading_sigma_db)
        )
        mu = self._mu_tab[i] if mu is None else mu
        e = (z_db - mu) / s[:, None]  # (N, nA) standardised residuals
        prev = self._chains.get(key)
        log_s = np.log(s) + _LOG_SQRT_2PI
        if prev is None or self.ar1_phi == 0.0:
            u, su = e.copy(), 1.0
        else:
            rho = self.ar1_phi ** max(step - prev.step, 1)
            u, su = e - rho * prev.residual, math.sqrt(1.0 - rho * rho)
            log_s += math.log(su)
        u *= 1.0 / su
        np.square(u, out=u)
        u *= -0.5
        u -= log_s[:, None]
        self._chains[key] = _Chain(step, e)
        return u

    @property
    def log_evidence(self) -> float:
        """The log marginal likelihood of every reading so far [nats]: log of the sum over
        cells and strengths of prior times likelihood (0 before the first reading)."""
        self.joint()
        return self._log_shift + self._log_z - math.log(self._log_post.shape[0])

    # -- queries --------------------------------------------------------------------------
    def joint(self) -> np.ndarray:
        """(N, nA) normalised posterior over (cell, strength)."""
        if self._joint is None:
            # floored at e^-700: below it exp returns subnormals, which are slow and weigh nothing
            m = float(self._log_post.max())
            w = self._log_post - m
            np.maximum(w, -700.0, out=w)
            np.exp(w, out=w)
            total = float(w.sum())
            self._log_z = m + math.log(total)  # log of the sum of exp(_log_post)
            w /= total
            self._joint = w
            self._cell_w = _row_sums(w)
            self._strength_w = None
            self._mean_m = None
            self._peak_index = int(np.argmax(self._cell_w))
            self._peak_weight = float(self._cell_w[self._peak_index])
            self._entropy_nats = None
        return self._joint

    def weights(self) -> np.ndarray:
        """(N,) posterior mass of each cell (A marginalised), summing to 1."""
        self.joint()
        return self._cell_w

    def peak(self) -> np.ndarray:
        """(3,) the cell of largest posterior mass [m]."""
        self.joint()
        return self.cells_m[self._peak_index].copy()

    def strength_weights(self) -> np.ndarray:
        """(nA,) posterior mass of each strength of ``strengths_db`` (the cells marginalised;
        sums to 1 up to rounding), cached until the next update."""
        joint = self.joint()
        if self._strength_w is None:
            self._strength_w = joint.sum(axis=0)
        return self._strength_w

    def mean(self) -> np.ndarray:
        """(3,) posterior mean [m]."""
        w = self.weights()
        if self._mean_m is None:
            self._mean_m = w @ self.cells_m
        return self._mean_m.copy()

    def covariance(self) -> np.ndarray:
        """(3, 3) posterior covariance [m^2] (grid-quantised)."""
        w = self.weights()
        dx = self.cells_m - self.mean()
        return (dx * w[:, None]).T @ dx

    def mass_within(self, point_m: np.ndarray, radius_m: float) -> float:
        """Posterior mass within radius_m [m] of point_m (3,) [m]."""
        d = self._cell_distances(point_m)
        return float(self.weights()[d <= radius_m].sum())

    def density_ratio(self, point_m: np.ndarray) -> float:
        """Posterior mass of the cell nearest point_m over that of the peak cell (1 at the
        peak, near 0 where the readings ruled the source out)."""
        w = self.weights()
        j = int(np.argmin(self._cell_distances(point_m)))
        return float(w[j] / self._peak_weight)

    def heaviest_cells(self, mass: float = 0.95, max_cells: int = 400) -> np.ndarray:
        """(C,) indices into cells_m of the fewest cells that hold at least ``mass`` of the
        posterior (in (0, 1]), at most max_cells of them (>= 1), heaviest first."""
        if not (0.0 < mass <= 1.0):
            raise ConfigError(f"heaviest_cells needs a mass in (0, 1], got {mass!r}")
        if max_cells < 1:
            raise ConfigError(f"heaviest_cells needs max_cells >= 1, got {max_cells!r}")
        w = self.weights()
        n = min(int(max_cells), w.size)
        idx = np.argpartition(-w, n - 1)[:n] if n < w.size else np.arange(w.size)
        idx = idx[np.argsort(-w[idx], kind="stable")]
        k = int(np.searchsorted(np.cumsum(w[idx]), mass)) + 1
        return idx[: min(k, n)]

    def entropy(self) -> float:
        """Entropy of the cell distribution [nats] (log N for a flat belief), cached until the
        next update."""
        w = self.weights()
        if self._entropy_nats is None:
            w = w[w > 0]
            self._entropy_nats = float(-(w * np.log(w)).sum())
        return self._entropy_nats

    # -- active sensing -------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, m: int | None = None) -> np.ndarray:
        """(m,) cell indices drawn from the posterior over cells (systematic resampling with
        one uniform draw from rng)."""
        m = self.config.info_samples if m is None else int(m)
        u = (rng.uniform() + np.arange(m)) / m
        return np.minimum(np.searchsorted(np.cumsum(self.weights()), u), self.cells_m.shape[0] - 1)

    def outcome_probabilities(self, points_m: np.ndarray, cell_idx: np.ndarray) -> np.ndarray:
        """(P, m, B) probability of each discretised outcome of one reading at each of the
        points (P, 3) [m] if the source were in cell cell_idx (m,), the strength marginalised
        over its posterior: outcome 0 a non-detection (or, without a detection
        level, an RSSI below the lowest bin edge), then one per detected bin
        (GridBeliefConfig.info_levels_db)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        ci = np.asarray(cell_idx)
        d = pairwise_distances(pts, self.cells_m[ci])  # (P, m)
        return self._outcomes(d, ci)

    def _outcomes(self, d: np.ndarray, ci: np.ndarray) -> np.ndarray:
        """(P, m, B) outcome probabilities from sensor-to-cell distances d (P, m) [m]; the
        strength is marginalised over its posterior (taken as independent of the position:
        one (range bin, outcome) table per update instead of one per cell)."""
        return self._outcome_table()[0][self._bins(d)]

    def _outcome_table(self) -> tuple[np.ndarray, np.ndarray]:
        """((D, B) outcome probabilities per range bin, strength marginalised; (D,) their
        entropies), cached until the next update."""
        if self._outcome_tab is None:
            pa = self.strength_weights()  # (nA,)
            tab = np.einsum("dab,a->db", self._probs_tab, pa / pa.sum())
            self._outcome_tab = (tab, _entropy(tab, 1))
        return self._outcome_tab

    def expected_information(
        self, points_m: np.ndarray, rng: np.random.Generator, samples: np.ndarray | None = None
    ) -> np.ndarray:
        """(P,) expected information [nats] about the source from one reading at each point
        (P, 3) [m]: the mutual information between the sampled source hypotheses and the
        discretised outcome, H(mean_x p(o | x)) - mean_x H(p(o | x)), the strength
        marginalised (information about A alone does not count). samples: cell
        indices from :meth:`sample` (drawn with rng when None)."""
        return self.sensing_value(points_m, 0.0, rng, samples)[0]

    def sensing_value(
        self,
        points_m: np.ndarray,
        radius_m: float,
        rng: np.random.Generator,
        samples: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """((P,) expected information [nats], (P,) probability that the source lies within
        radius_m [m]) of a reading at each point (P, 3) [m], on one sample of the belief (see
        :meth:`expected_information`)."""
        ci = self.sample(rng) if samples is None else np.asarray(samples)
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        d = pairwise_distances(pts, self.cells_m[ci])  # (P, m)
        tab, ent = self._outcome_table()
        b = self._bins(d)
        # the outcome distribution averaged over the samples: gathered sample-major, (m, P, B),
        # and summed over the samples in their order (the sum a mean over axis 1 of the
        # (P, m, B) gather takes, without its strided reduction)
        p_o = np.take(tab, b.T, axis=0).sum(axis=0)
        p_o /= b.shape[1]
        info = np.maximum(_entropy(p_o, 1) - ent[b].mean(axis=1), 0.0)
        return info, (d <= radius_m).mean(axis=1)
