"""How many sources: the count of a summed batch problem, chosen by BIC.

A sensor reads the sum, in concentration, of every source around it
(oio_slam.models.rssi.RssiModel.residual_sum; BatchSolverConfig.measurement = "sum"). The
summed solver refines the landmarks it is given; :func:`select_count` also chooses how many
there are. From the start (the landmarks an estimator's association formed, possibly none)
it moves one landmark at a time and keeps a move while the criterion falls:

* spawn: a scan of the workspace for the one source that, added to the current fit, best
  explains what it leaves unexplained (each grid point's best strength on a grid of
  strengths, the robust cost of every reading with that source added:
  a multilateration of the positive residuals); the best few points, apart from each other
  and from the current landmarks (a point next to a landmark would split it), are solved
  in full (poses, every landmark, strengths, n) from the current solution plus the point;
* prune: each landmark removed, the rest re-solved;
* merge: each pair closer than merge_radius_m replaced by one landmark at their
  concentration-weighted mean with their summed strength, re-solved;
* relocate: each landmark moved to the scan's best point given the others as they are,
  re-solved (a landmark started between two sources stays at a local optimum of
  the fit until moved).

The criterion (the Bayesian information criterion with the noise scale profiled out and the
effective number of readings)::

    BIC(J) = N_eff ln(C(J) / R) + penalty * 4 J ln(N_eff),   N_eff = R / tau

C(J): twice the robust data cost of the J-source solution (the readings' whitened,
kernel-weighted squared residuals, at the problem's reading sigmas, priors excluded); R the
readings; tau the RSSI model's correlation_readings (N readings carry the information of
N / tau independent ones); 4 parameters per source (position, strength); penalty scales the
penalty (1: plain BIC). Profiling the scale out (C / R as the residual variance in whitened
units) keeps the criterion honest when the calibrated sigma is far from the residuals a trial
shows: a plume's readings near its sources often scatter much less, or more, than the
calibration sweep did, and a likelihood at the calibrated sigma would then accept or refuse
every extra source whatever the data say. Comparing counts needs the same weights in each:
every fit's cost is taken at the problem's reading sigmas (those fixed on arrival), even
when the solve reweighs a heteroscedastic model.

Mirror hypotheses: the start is a summed problem (oio_slam.estimation.batch_solver
.problem_from_recording with measurement "sum": each group's leading hypothesis), so a
mirror pair never enters as two sources. The count is a whole-trial decision; an online
(iSAM2) count would need the same moves on a sliding window and a way to retire a landmark
from the smoother, which this module does not attempt.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import ConfigError, EstimationError
from oio_slam.estimation.batch_solver import (
    BatchProblem,
    BatchSolution,
    BatchSolverConfig,
    LandmarkPriors,
    RssiReadings,
    linearize_rssi,
    sensor_positions,
    solve,
)
from oio_slam.factors.robust import kernel_loss

logger = logging.getLogger(__name__)

_PARAMS_PER_SOURCE = 4  # position (3) and strength
_MAX_GRID_POINTS = 20_000  # the spawn scan coarsens its grid beyond this


@dataclass(frozen=True, kw_only=True, slots=True)
class CountConfig:
    """The count selection (see the module docstring).

    max_sources: the most landmarks a fit may hold (>= 1). penalty: scale of the BIC
    penalty (1: plain BIC; larger: fewer sources). merge_radius_m [m]: landmarks closer
    than this are offered a merge, and the spawn scan keeps this far from every landmark.
    grid_m [m]: spacing of the spawn scan's grid over the sensors' bounding box widened by
    margin_m [m]; each of the best points is refined on a grid a third as fine around it.
    strength_span_db (low, high) [dB] and strength_step_db [dB]: the scan's strengths,
    relative to the model's calibrated a_db (refined to a sixth of the step). candidates:
    scan points solved in full per spawn (relocations: at most 2). position_sigma_m [m],
    strength_sigma_db [dB]: the loose priors a spawned landmark gets at its scan point and
    strength (as an association's landmark gets them at its initialisation). max_rounds:
    moves at most. min_improvement: the least fall of the criterion that makes a move (a
    move that changes nothing is not taken).
    """

    max_sources: int = 4
    penalty: float = 1.0
    merge_radius_m: float = 0.05
    grid_m: float = 0.07
    margin_m: float = 0.10
    strength_span_db: tuple[float, float] = (-24.0, 12.0)
    strength_step_db: float = 6.0
    candidates: int = 2
    position_sigma_m: float = 1.0
    strength_sigma_db: float = 10.0
    max_rounds: int = 10
    min_improvement: float = 1.0

    def __post_init__(self) -> None:
        if self.max_sources < 1:
            raise ConfigError("count selection: max_sources must be >= 1")
        if self.candidates < 1 or self.max_rounds < 1:
            raise ConfigError("count selection: candidates and max_rounds must be >= 1")
        for name in (
            "penalty",
            "merge_radius_m",
            "grid_m",
            "strength_step_db",
            "position_sigma_m",
            "strength_sigma_db",
            "min_improvement",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"count selection: {name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0.0):
            raise ConfigError(f"count selection: margin_m must be >= 0, got {self.margin_m}")
        lo, hi = self.strength_span_db
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ConfigError(
                f"count selection: strength_span_db must be (low, high), got {(lo, hi)}"
            )


@dataclass(frozen=True, slots=True)
class CountFit:
    """One count's fit. problem: the summed problem solved (its landmarks the fit's start,
    its priors theirs); solution: its optimum. origin (J,): per landmark, its row in the
    start problem, or -1 for a spawned one (a merge keeps the row of the stronger of the
    pair). data_cost: twice the robust data cost C(J) at the start problem's reading sigmas
    (priors excluded); bic: the criterion."""

    problem: BatchProblem
    solution: BatchSolution
    origin: tuple[int, ...]
    data_cost: float
    bic: float
    move: str

    @property
    def n_sources(self) -> int:
        return len(self.solution.landmarks_m)


@dataclass(frozen=True, slots=True)
class CountSelection:
    """The chosen fit, and every fit accepted on the way (start first)."""

    best: CountFit
    path: tuple[CountFit, ...]
    n_solves: int


def effective_readings(problem: BatchProblem) -> float:
    """N_eff = R / tau: the readings over the model's correlation time (>= 1)."""
    return max(len(problem.readings.z_db) / problem.model.correlation_readings, 1.0)


def data_cost(
    problem: BatchProblem,
    world_T_ee: np.ndarray,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    n: float | None = None,
) -> float:
    """Twice the robust data cost of the summed measurement at these variables (poses
    (N, 4, 4), landmarks (J, 3) [m], strengths (J,) [dB]), at problem's reading sigmas;
    J = 0: every reading against no source (the model's floor)."""
    if len(landmarks_m) == 0:
        sensors = sensor_positions(problem, world_T_ee)
        return float(2.0 * _scan_losses(problem, np.zeros(len(sensors)), None)[0])
    lin = linearize_rssi(
        problem, world_T_ee, landmarks_m, strengths_db, jacobians=False, n=n, measurement="sum"
    )
    return float(2.0 * lin.loss.sum())


def bic(problem: BatchProblem, cost: float, n_sources: int, penalty: float = 1.0) -> float:
    """The criterion of a fit with n_sources and data cost C = cost (see the module
    docstring)."""
    r = len(problem.readings.z_db)
    n_eff = effective_readings(problem)
    return n_eff * math.log(max(cost, 1e-300) / r) + penalty * _PARAMS_PER_SOURCE * (
        n_sources
    ) * math.log(n_eff)


# -- building the problem of a landmark set ------------------------------------------------
def with_landmarks(
    problem: BatchProblem,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    priors: LandmarkPriors,
    solution: BatchSolution | None = None,
) -> BatchProblem:
    """problem with this landmark set (J, 3) [m], (J,) [dB] and its priors, started from
    solution's poses and n when given; each reading names its nearest landmark (the summed
    measurement reads them all; the name only keeps the problem well-formed). J >= 1."""
    lms = np.asarray(landmarks_m, dtype=np.float64).reshape(-1, 3)
    poses = problem.world_T_ee if solution is None else solution.world_T_ee
    sensors = sensor_positions(problem, poses)
    off = sensors[:, None, :] - lms[None, :, :]
    j = np.argmin(np.einsum("rjk,rjk->rj", off, off), axis=1)
    rd = problem.readings
    pl = problem.path_loss
    if pl is not None and solution is not None and solution.path_loss_n is not None:
        pl = dataclasses.replace(pl, initial=solution.path_loss_n)
    ids = np.arange(len(lms))
    return dataclasses.replace(
        problem,
        world_T_ee=poses,
        readings=RssiReadings(rd.k, j, rd.i, rd.z_db, rd.still_s),
        landmarks_m=lms,
        strengths_db=np.asarray(strengths_db, dtype=np.float64).reshape(-1),
        landmark_priors=priors,
        landmark_ids=ids,
        path_loss=pl,
    )


def keep_landmarks(problem: BatchProblem, rows: list[int]) -> BatchProblem:
    """problem with only the landmarks of these rows (their initial values and priors)."""
    idx = [int(q) for q in rows]
    return with_landmarks(
        problem,
        problem.landmarks_m[idx],
        problem.strengths_db[idx],
        _take(problem.landmark_priors, idx),
    )


def _take(priors: LandmarkPriors, rows: list[int]) -> LandmarkPriors:
    idx = np.asarray(rows, dtype=np.int64)
    return LandmarkPriors(
        priors.position_m[idx].reshape(-1, 3),
        priors.position_sigma_m[idx],
        priors.strength_db[idx],
        priors.strength_sigma_db[idx],
    )


def _append(priors: LandmarkPriors, p: np.ndarray, a: float, cfg: CountConfig) -> LandmarkPriors:
    return LandmarkPriors(
        np.vstack([priors.position_m, p[None, :]]),
        np.append(priors.position_sigma_m, cfg.position_sigma_m),
        np.append(priors.strength_db, a),
        np.append(priors.strength_sigma_db, cfg.strength_sigma_db),
    )


# -- the spawn scan ------------------------------------------------------------------------
def _scan_losses(
    problem: BatchProblem, base_lin: np.ndarray, add_lin: np.ndarray | None
) -> np.ndarray:
    """Robust data cost (sum of losses) of the readings with each added source: base_lin (R,)
    the current summed prediction in concentration (10^(pred / 10); 0: no source, the
    model's floor), add_lin (..., R) the added source's. Returns the summed loss (...,);
    add_lin None: (1,), the current one."""
    model = problem.model
    z = problem.readings.z_db
    sigma = (
        float(model.factor_sigma_db)
        if problem.reading_sigma_db is None
        else problem.reading_sigma_db
    )
    if add_lin is None:
        floor = 10.0 * math.log10(model.floor_ppm)
        with np.errstate(divide="ignore"):
            base = np.where(base_lin > 0.0, 10.0 * np.log10(base_lin), floor)
        r, _ = model.residual(base, z)
        e = np.asarray(r, dtype=np.float64) / sigma
        return np.atleast_1d(kernel_loss(e, problem.robust_kernel, problem.robust_k).sum())
    total = 10.0 * np.log10(add_lin + base_lin)
    r, _ = model.residual(total, z)
    e = np.asarray(r, dtype=np.float64) / sigma
    return kernel_loss(e, problem.robust_kernel, problem.robust_k).sum(axis=-1)


def spawn_candidates(
    problem: BatchProblem,
    world_T_ee: np.ndarray,
    landmarks_m: np.ndarray,
    strengths_db: np.ndarray,
    n: float | None,
    cfg: CountConfig,
) -> list[tuple[np.ndarray, float, float]]:
    """The scan of the module docstring: up to cfg.candidates (position (3,) [m], strength
    [dB], cost decrease) of one source added to the fit (poses (N, 4, 4), landmarks (J, 3),
    strengths (J,)), best first, each farther than cfg.merge_radius_m from the landmarks and
    from the candidates before it; empty when no point lowers the cost."""
    model = problem.model
    sensors = sensor_positions(problem, world_T_ee)
    if len(landmarks_m):
        pred, *_ = model.predict_sum(sensors, landmarks_m, strengths_db, n=n)
        base = np.power(10.0, pred / 10.0)
    else:
        base = np.zeros(len(sensors))
    current = float(_scan_losses(problem, base, None)[0])
    lo = sensors.min(axis=0) - cfg.margin_m
    hi = sensors.max(axis=0) + cfg.margin_m
    step = cfg.grid_m
    while np.prod(np.floor((hi - lo) / step) + 1) > _MAX_GRID_POINTS:
        step *= 1.25
    axes = [np.arange(lo[q], hi[q] + 0.5 * step, step) for q in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    lo_a, hi_a = cfg.strength_span_db
    a = model.a_db + np.arange(lo_a, hi_a + 0.5 * cfg.strength_step_db, cfg.strength_step_db)
    grid = _away(grid, landmarks_m, cfg)
    cost, best_a = _scan(problem, sensors, base, grid, a, n)
    out: list[tuple[np.ndarray, float, float]] = []
    for q in np.argsort(cost):
        if current - float(cost[q]) <= 0.0 or len(out) >= cfg.candidates:
            break
        if any(np.linalg.norm(grid[q] - c[0]) <= cfg.merge_radius_m for c in out):
            continue
        # refine: a grid a third as fine over the coarse cell, strengths at a sixth of the
        # coarse step within two thirds of a step of the coarse one
        off = np.arange(-2, 3) * (step / 3.0)
        local = grid[q] + np.stack(np.meshgrid(off, off, off, indexing="ij"), -1).reshape(-1, 3)
        local = _away(local, landmarks_m, cfg)
        if len(local) == 0:
            continue
        a_local = best_a[q] + np.arange(-4, 5) * (cfg.strength_step_db / 6.0)
        c_local, a_best = _scan(problem, sensors, base, local, a_local, n)
        u = int(np.argmin(c_local))
        if any(np.linalg.norm(local[u] - c[0]) <= cfg.merge_radius_m for c in out):
            continue
        out.append((local[u].copy(), float(a_best[u]), current - float(c_local[u])))
    return sorted(out, key=lambda c: -c[2])


def _away(points: np.ndarray, landmarks_m: np.ndarray, cfg: CountConfig) -> np.ndarray:
    """points (G, 3) farther than cfg.merge_radius_m from every landmark (J, 3) [m]."""
    if len(landmarks_m) == 0 or len(points) == 0:
        return points
    d = np.linalg.norm(points[:, None, :] - landmarks_m[None, :, :], axis=2)
    return points[np.min(d, axis=1) > cfg.merge_radius_m]


def _scan(
    problem: BatchProblem,
    sensors: np.ndarray,
    base_lin: np.ndarray,
    points: np.ndarray,
    a_db: np.ndarray,
    n: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per point (G, 3) [m]: the lowest robust data cost of the readings (sensors (R, 3))
    with a source there added to the prediction base_lin (R,) (in concentration, as
    10^(pred / 10)), over strengths a_db (A,) [dB], and that strength. Returns (cost (G,),
    strength (G,))."""
    model = problem.model
    cost = np.empty(len(points))
    best = np.empty(len(points))
    scale = np.power(10.0, np.asarray(a_db, dtype=np.float64) / 10.0)
    chunk = max(1, 2_000_000 // max(1, len(a_db) * len(sensors)))
    for s in range(0, len(points), chunk):
        g = points[s : s + chunk]
        off = g[:, None, :] - sensors[None, :, :]
        shape = model.predict_sq(np.einsum("grk,grk->gr", off, off), 0.0, n=n)  # (G, R), 0 dB
        lin = np.power(10.0, shape / 10.0)[:, None, :] * scale[None, :, None]
        c = _scan_losses(problem, base_lin, lin)
        q = np.argmin(c, axis=1)
        cost[s : s + chunk] = c[np.arange(len(g)), q]
        best[s : s + chunk] = a_db[q]
    return cost, best


# -- the search ------------------------------------------------------------------------------
class _Search:
    def __init__(self, start: BatchProblem, solver: BatchSolverConfig, cfg: CountConfig) -> None:
        self.start = start
        self.solver = dataclasses.replace(solver, measurement="sum")
        # the moves are compared at a looser optimum; the chosen one is polished at solver's
        self.screen = dataclasses.replace(
            self.solver,
            relative_tol=max(solver.relative_tol, 1e-5),
            max_iterations=min(solver.max_iterations, 15),
        )
        self.cfg = cfg
        self._relocate = dataclasses.replace(cfg, candidates=min(cfg.candidates, 2))
        self.n_solves = 0

    def fit(
        self,
        landmarks_m: np.ndarray,
        strengths_db: np.ndarray,
        priors: LandmarkPriors,
        origin: tuple[int, ...],
        move: str,
        from_fit: CountFit | None,
        final: bool = False,
    ) -> CountFit | None:
        """The fit of this landmark set from from_fit's poses (None: the start's), at the
        screening tolerance (final: at the solver's); None when the solve fails (a singular
        system: that move is not offered)."""
        prob = with_landmarks(
            self.start,
            landmarks_m,
            strengths_db,
            priors,
            None if from_fit is None else from_fit.solution,
        )
        self.n_solves += 1
        try:
            sol = solve(prob, self.solver if final else self.screen)
        except EstimationError as e:
            logger.debug("count selection: %s failed: %s", move, e)
            return None
        cost = data_cost(
            self.start, sol.world_T_ee, sol.landmarks_m, sol.strengths_db, sol.path_loss_n
        )
        b = bic(self.start, cost, len(sol.landmarks_m), self.cfg.penalty)
        logger.debug("count selection: %s -> J %d, C %.4g, BIC %.4g", move, len(origin), cost, b)
        return CountFit(prob, sol, origin, cost, b, move)

    def moves(self, cur: CountFit) -> list[CountFit]:
        sol, pri = cur.solution, cur.problem.landmark_priors
        lm, a = sol.landmarks_m, sol.strengths_db
        n_lm = len(lm)
        out: list[CountFit | None] = []
        if n_lm > 1:
            for q in range(n_lm):
                keep = [x for x in range(n_lm) if x != q]
                out.append(
                    self.fit(
                        lm[keep],
                        a[keep],
                        _take(pri, keep),
                        tuple(cur.origin[x] for x in keep),
                        f"prune {q}",
                        cur,
                    )
                )
            for q in range(n_lm):
                for u in range(q + 1, n_lm):
                    if np.linalg.norm(lm[q] - lm[u]) > self.cfg.merge_radius_m:
                        continue
                    w = 10.0 ** (a[[q, u]] / 10.0)
                    strong = q if a[q] >= a[u] else u
                    keep = [x for x in range(n_lm) if x not in (q, u)] + [strong]
                    lms = np.vstack([lm[keep[:-1]], (w @ lm[[q, u]]) / w.sum()])
                    strengths = np.append(a[keep[:-1]], 10.0 * math.log10(w.sum()))
                    out.append(
                        self.fit(
                            lms,
                            strengths,
                            _take(pri, keep),
                            tuple(cur.origin[x] for x in keep),
                            f"merge {q} {u}",
                            cur,
                        )
                    )
        # relocate each landmark to where the others, as they are, leave the most unexplained
        for q in range(n_lm):
            keep = [x for x in range(n_lm) if x != q]
            found = spawn_candidates(
                self.start, sol.world_T_ee, lm[keep], a[keep], sol.path_loss_n, self._relocate
            )
            for p, s, _ in found:
                out.append(
                    self.fit(
                        np.vstack([lm[keep], p[None, :]]),
                        np.append(a[keep], s),
                        _append(_take(pri, keep), p, s, self.cfg),
                        (*(cur.origin[x] for x in keep), -1),
                        f"relocate {q} to {np.round(p, 3).tolist()}",
                        cur,
                    )
                )
        if n_lm < self.cfg.max_sources:
            for p, s, _ in spawn_candidates(
                self.start, sol.world_T_ee, lm, a, sol.path_loss_n, self.cfg
            ):
                out.append(
                    self.fit(
                        np.vstack([lm, p[None, :]]),
                        np.append(a, s),
                        _append(pri, p, s, self.cfg),
                        (*cur.origin, -1),
                        f"spawn at {np.round(p, 3).tolist()}",
                        cur,
                    )
                )
        return [f for f in out if f is not None]


def select_count(
    problem: BatchProblem,
    solver: BatchSolverConfig | None = None,
    config: CountConfig | None = None,
) -> CountSelection:
    """Choose the number of sources of a summed batch problem by BIC (see the module
    docstring), starting from its landmarks (at least one). solver: the solves' settings
    (its measurement taken as "sum"; the moves are compared at a looser tolerance, the
    chosen fit re-solved at this one). Raises EstimationError when the problem has no
    landmark or its start cannot be solved."""
    cfg = config if config is not None else CountConfig()
    search = _Search(problem, solver if solver is not None else BatchSolverConfig(), cfg)
    n0 = len(problem.landmarks_m)
    if n0 == 0:
        raise EstimationError(
            "count selection: the problem has no landmark (and so no reading); start from "
            "the landmarks an association formed"
        )
    cur = search.fit(
        problem.landmarks_m,
        problem.strengths_db,
        problem.landmark_priors,
        tuple(range(n0)),
        "start",
        None,
    )
    if cur is None:
        raise EstimationError("count selection: the start problem cannot be solved")
    path = [cur]
    for _ in range(cfg.max_rounds):
        options = search.moves(cur)
        if not options:
            break
        best = min(options, key=lambda f: f.bic)
        if best.bic > cur.bic - cfg.min_improvement:
            break
        cur = best
        path.append(cur)
    sol = cur.solution
    polished = search.fit(
        sol.landmarks_m,
        sol.strengths_db,
        cur.problem.landmark_priors,
        cur.origin,
        cur.move,
        cur,
        final=True,
    )
    if polished is not None:  # else keep the screened fit
        cur = polished
        path[-1] = cur
    logger.info(
        "count selection: %d -> %d sources (%s), %d solves",
        n0,
        cur.n_sources,
        ", ".join(f.move for f in path),
        search.n_solves,
    )
    return CountSelection(cur, tuple(path), search.n_solves)
