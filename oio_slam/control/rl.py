"""Tabular Expected SARSA and Q-learning on a fingertip position grid: the paper's Experiment 3.

State: the nose's (sensors') cell in a Cartesian grid over the workspace (cell centres inside the
:class:`Workspace` shell). Actions (7): stay, or move one cell along +x, -x, +y, -y, +z, -z;
a move that would leave the grid's valid cells stays put. The paper's agent picks an
*acceleration* for one second; with a state that is position only that is not Markov, so here
an action is a one-cell move per sensing action (a velocity), which is what a position-only
table can represent. Reward for entering a cell: ``reward_inside`` (-1) when the concentration
there, at the current plume time, is above the in-plume threshold, else ``reward_outside`` (-5).

Training runs in :class:`GridPlumeEnv`, a tabular environment at grid level, **not** the full
arm simulator: no IK, no joint limits, no sensor dynamics, and the in-plume flag comes from the
plume's ground-truth concentration. To make training fast the plume is queried once per
sample time on all cell centres (a few vectorised calls), giving a (T, S) table of in-plume
flags; an episode starts at a random plume time offset and walks through these snapshots, so
the reward keeps the plume's time-correlated intermittency (the aleatoric noise Expected SARSA
is meant to cope with).

Deployed, :class:`RlPolicy` looks up the greedy action for the nose's cell (the mean sensor
position: the grid is where odour is smelled) and moves the fingertip by what brings the nose
to the neighbouring cell's centre. Like the paper's tabular agent it does not use
the observations: what it knows about the plume is what training stored in the table, so it
only transfers to worlds like the one it was trained in.

Declaration (the learned policy's own stop rule: the table has learned to stay where odour
is, so the agent stops when it holds still with a strong signal): the policy declares when,
for ``hold_steps`` actions, the nose's cell stayed within one cell of where it was (the greedy
action is "stay", or it dithers between neighbours) and the filtered signal (the gradient
follower's per-sensor baselined moving average, :class:`SensorFilters`) was above its detection
level at every one of them (its clean-air reference: the first ``baseline_steps`` actions,
read while the agent moves; trials start off the plume). The declared position is the mean
nose position over those actions. A flat field never rises above the detection level, so it
never declares.

Update rules (s, a, r, s'):

    Q-learning:        Q(s,a) += alpha * (r + gamma * max_a' Q(s',a') - Q(s,a))
    Expected SARSA:    Q(s,a) += alpha * (r + gamma * sum_a' pi(a'|s') Q(s',a') - Q(s,a))

with pi epsilon-greedy: eps / n_actions on every action plus (1 - eps) shared among the greedy
(tied-maximum) actions. The paper's equation (gamma / n) sum_i Q(s'_i, a'_i) is the uniform
special case; the expectation under the behaviour policy is the standard Expected SARSA
(van Seijen et al. 2009) and is what we use. Episodes are cut at ``steps`` (a time limit, not
a terminal state), so the last transition still bootstraps.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from oio_slam.control.gradient import (
    SensorFilters,
    config_from_mapping,
    ee_target_for_nose,
    nose_position,
)
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.errors import ConfigError, PlumeError

logger = logging.getLogger(__name__)

Algo = Literal["expected_sarsa", "q_learning"]
ALGOS: tuple[str, ...] = ("expected_sarsa", "q_learning")

# Action k moves the fingertip by ACTIONS[k] cells. Index 0 is "stay".
ACTIONS = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
    dtype=np.int64,
)
N_ACTIONS = ACTIONS.shape[0]


def _finite_pos(name: str, v: float) -> None:
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive finite number, got {v!r}")


# --- grid --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class PositionGrid:
    """Cartesian cells over the workspace; states are the valid cells in C order.

    origin_m: (3,) centre of cell (0, 0, 0) [m]. cell_m: edge length [m].
    valid: (nx, ny, nz) bool, True where the cell centre lies inside the workspace.
    Derived: centres_m (S, 3) [m], next_state (S, 7) int, flat_to_state (nx*ny*nz,) int (-1
    for invalid cells).
    """

    origin_m: np.ndarray
    cell_m: float
    valid: np.ndarray
    centres_m: np.ndarray = field(init=False, repr=False)
    next_state: np.ndarray = field(init=False, repr=False)
    flat_to_state: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        origin = np.asarray(self.origin_m, dtype=np.float64)
        valid = np.asarray(self.valid)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ConfigError(f"grid origin_m must be a finite (3,) vector, got {origin!r}")
        _finite_pos("grid cell_m", float(self.cell_m))
        if valid.ndim != 3 or valid.dtype != np.bool_ or not valid.any():
            raise ConfigError("grid valid must be a 3-D bool array with at least one True")
        origin = origin.copy()
        valid = valid.copy()
        idx = np.argwhere(valid)  # C order == np.flatnonzero order
        centres = origin + idx * float(self.cell_m)
        flat_to_state = np.full(valid.size, -1, dtype=np.int64)
        flat_to_state[np.flatnonzero(valid)] = np.arange(idx.shape[0])
        shape = np.array(valid.shape)
        nxt = np.empty((idx.shape[0], N_ACTIONS), dtype=np.int64)
        for a in range(N_ACTIONS):
            j = idx + ACTIONS[a]
            inside = np.all((j >= 0) & (j < shape), axis=1)
            target = np.full(idx.shape[0], -1, dtype=np.int64)
            flat = np.ravel_multi_index(tuple(np.clip(j, 0, shape - 1).T), valid.shape)
            target[inside] = flat_to_state[flat[inside]]
            own = np.arange(idx.shape[0])
            nxt[:, a] = np.where(target >= 0, target, own)
        for arr in (origin, valid, centres, flat_to_state, nxt):
            arr.setflags(write=False)
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "cell_m", float(self.cell_m))
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "centres_m", centres)
        object.__setattr__(self, "next_state", nxt)
        object.__setattr__(self, "flat_to_state", flat_to_state)

    @classmethod
    def from_workspace(cls, workspace: Workspace, cell_m: float) -> PositionGrid:
        """Cells of size cell_m [m] whose centres lie in the workspace shell."""
        _finite_pos("cell_m", cell_m)
        w = workspace
        az = np.linspace(w.azimuth_min_rad, w.azimuth_max_rad, 721)
        xs = np.concatenate([w.r_max_m * np.cos(az), w.r_min_m * np.cos(az)])
        ys = np.concatenate([w.r_max_m * np.sin(az), w.r_min_m * np.sin(az)])
        lo = np.array([xs.min(), ys.min(), w.z_min_m])
        hi = np.array([xs.max(), ys.max(), w.z_max_m])
        n = np.floor((hi - lo) / cell_m).astype(int) + 1
        # Centre the lattice in the bounding box.
        origin = lo + 0.5 * ((hi - lo) - (n - 1) * cell_m)
        gx, gy, gz = np.meshgrid(
            *(origin[i] + cell_m * np.arange(n[i]) for i in range(3)), indexing="ij"
        )
        r = np.hypot(gx, gy)
        a = np.arctan2(gy, gx)
        valid = (
            (r >= w.r_min_m)
            & (r <= w.r_max_m)
            & (a >= w.azimuth_min_rad)
            & (a <= w.azimuth_max_rad)
            & (gz >= w.z_min_m)
            & (gz <= w.z_max_m)
        )
        return cls(origin_m=origin, cell_m=cell_m, valid=valid)

    @property
    def n_states(self) -> int:
        return int(self.centres_m.shape[0])

    def state_of(self, p_m: np.ndarray) -> int:
        """The valid cell nearest to p_m (3,) [m]."""
        p = np.asarray(p_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ConfigError(f"position must be finite to look up a grid cell, got {p!r}")
        j = np.rint((p - self.origin_m) / self.cell_m).astype(np.int64)
        shape = np.array(self.valid.shape)
        if np.all((j >= 0) & (j < shape)):
            s = int(self.flat_to_state[np.ravel_multi_index(tuple(j), self.valid.shape)])
            if s >= 0:
                return s
        return int(np.argmin(np.sum((self.centres_m - p) ** 2, axis=1)))


# --- environment -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class EnvConfig:
    """How the tabular training environment samples the plume.

    cell_m: grid cell size [m]. One cell per 1 s sensing action; 10 deg/s joints move the
        fingertip ~5 cm/s at 0.3 m reach. 6 cm (616 cells) learns in the paper's 1000 x 100
        steps (greedy success 99 % on the default scenario); 4 cm (1960 cells) does not
        reliably (23-91 %).
    t0_s / dt_s / n_samples: plume snapshot times t0 + i dt, i < n_samples [s] (the paper lets
        the plume develop 30 s before tracking).
    threshold_ppm: in-plume threshold [ppm]; None = threshold_fraction x the largest time-mean
        concentration over the grid.
    off_plume_max: start cells are those in the plume at most this fraction of the snapshots.
    """

    cell_m: float = 0.06
    t0_s: float = 30.0
    dt_s: float = 1.0
    n_samples: int = 60
    threshold_ppm: float | None = None
    threshold_fraction: float = 0.1
    off_plume_max: float = 0.0

    def __post_init__(self) -> None:
        _finite_pos("cell_m", self.cell_m)
        _finite_pos("dt_s", self.dt_s)
        if not (math.isfinite(self.t0_s) and self.t0_s >= 0):
            raise ConfigError("t0_s must be finite and >= 0")
        if self.n_samples < 1:
            raise ConfigError("n_samples must be >= 1")
        if self.threshold_ppm is not None:
            _finite_pos("threshold_ppm", self.threshold_ppm)
        if not (0 < self.threshold_fraction < 1):
            raise ConfigError("threshold_fraction must be in (0, 1)")
        if not (0 <= self.off_plume_max < 1):
            raise ConfigError("off_plume_max must be in [0, 1)")

    @classmethod
    def from_mapping(cls, data: dict) -> EnvConfig:
        return config_from_mapping(cls, data)


@dataclass(frozen=True, slots=True, kw_only=True)
class RlConfig:
    """Learning settings (the paper's values by default).

    q_init: initial action value; None = reward_outside / (1 - gamma), the value of never
        finding the plume. The paper does not say; zero would be optimistic here (every
        reward is negative), which makes the agent try every untried action of every cell
        before exploiting, and 1000 x 100 steps are far too few for that on ~2000 cells.
    """

    gamma: float = 0.8
    alpha: float = 0.1
    epsilon: float = 0.1
    reward_inside: float = -1.0
    reward_outside: float = -5.0
    q_init: float | None = None

    def __post_init__(self) -> None:
        if self.q_init is not None and not math.isfinite(self.q_init):
            raise ConfigError("q_init must be finite or None")
        if not (0 <= self.gamma < 1):
            raise ConfigError("gamma must be in [0, 1)")
        if not (0 < self.alpha <= 1):
            raise ConfigError("alpha must be in (0, 1]")
        if not (0 <= self.epsilon <= 1):
            raise ConfigError("epsilon must be in [0, 1]")
        if not (math.isfinite(self.reward_inside) and math.isfinite(self.reward_outside)):
            raise ConfigError("rewards must be finite")

    @property
    def initial_value(self) -> float:
        if self.q_init is not None:
            return float(self.q_init)
        return self.reward_outside / (1.0 - self.gamma)

    @classmethod
    def from_mapping(cls, data: dict) -> RlConfig:
        return config_from_mapping(cls, data)


class GridPlumeEnv:
    """Tabular grid-level training environment built from plume snapshots.

    inside: (W, T, S) bool, in-plume flag of each cell at each snapshot of each world (W plume
        realisations, e.g. source placements drawn by a scenario; T snapshot times).
    p_inside: (S,) fraction of all snapshots in which a cell is in the plume.
    start_states: (n,) int, the off-plume cells episodes start from.
    """

    def __init__(self, grid: PositionGrid, inside: np.ndarray, *, off_plume_max: float = 0.0):
        inside = np.asarray(inside, dtype=bool)
        if inside.ndim == 2:
            inside = inside[None]
        if inside.ndim != 3 or inside.shape[2] != grid.n_states or inside.shape[1] < 1:
            raise ConfigError(f"inside must be (W, T, {grid.n_states}), got {inside.shape}")
        self.grid = grid
        self.inside = inside
        self.p_inside = inside.mean(axis=(0, 1))
        if not inside.any():
            raise PlumeError(
                "the plume never exceeds the in-plume threshold on the grid; lower threshold_ppm "
                "or check that the source lies in the workspace"
            )
        starts = np.flatnonzero(self.p_inside <= off_plume_max)
        if starts.size == 0:
            raise PlumeError(
                "no off-plume cell to start training episodes from; raise threshold_ppm"
            )
        self.start_states = starts

    @classmethod
    def from_plumes(
        cls,
        plumes,
        grid: PositionGrid,
        config: EnvConfig | None = None,
    ) -> tuple[GridPlumeEnv, float]:
        """Snapshot each PlumeModel in ``plumes`` on the cell centres at t0 + i dt.

        One vectorised ``concentration`` call per snapshot. Returns (env, threshold_ppm).
        """
        c = config or EnvConfig()
        plumes = list(plumes)
        if not plumes:
            raise ConfigError("from_plumes needs at least one plume")
        conc = np.empty((len(plumes), c.n_samples, grid.n_states))
        for w, plume in enumerate(plumes):
            for i in range(c.n_samples):
                t = c.t0_s + i * c.dt_s
                try:
                    out = np.asarray(plume.concentration(t, grid.centres_m), dtype=np.float64)
                except PlumeError:
                    raise
                except Exception as e:
                    raise PlumeError(
                        f"plume.concentration({t}) raised {type(e).__name__}: {e}"
                    ) from e
                if out.shape != (grid.n_states,) or not np.all(np.isfinite(out)):
                    raise PlumeError(
                        f"plume.concentration must return {grid.n_states} finite values, got "
                        f"shape {out.shape}"
                    )
                conc[w, i] = out
        thr = c.threshold_ppm
        if thr is None:
            peak = float(conc.mean(axis=(0, 1)).max())
            if peak <= 0:
                raise PlumeError("the plume is zero everywhere on the grid at every snapshot")
            thr = c.threshold_fraction * peak
        return cls(grid, conc > thr, off_plume_max=c.off_plume_max), float(thr)

    @classmethod
    def from_plume(
        cls,
        plume,
        grid: PositionGrid,
        config: EnvConfig | None = None,
    ) -> tuple[GridPlumeEnv, float]:
        """One world: :meth:`from_plumes` with a single plume."""
        return cls.from_plumes([plume], grid, config)

    def reward(self, w: int, t_index: int, s_next: int, config: RlConfig) -> float:
        """Reward for entering s_next at snapshot t_index (wrapping) of world w."""
        flag = self.inside[w, t_index % self.inside.shape[1], s_next]
        return config.reward_inside if flag else config.reward_outside


# --- update rules ------------------------------------------------------------------------------


def epsilon_greedy_probs(q_row: np.ndarray, epsilon: float) -> np.ndarray:
    """(A,) action probabilities of epsilon-greedy on q_row (A,); ties share the greedy mass."""
    q_row = np.asarray(q_row, dtype=np.float64)
    n = q_row.shape[0]
    greedy = q_row == q_row.max()
    return np.full(n, epsilon / n) + greedy * ((1.0 - epsilon) / int(greedy.sum()))


def expected_sarsa_update(
    q: np.ndarray,
    s: int,
    a: int,
    r: float,
    s_next: int,
    *,
    alpha: float,
    gamma: float,
    epsilon: float,
) -> float:
    """Apply one Expected SARSA update to q (S, A) in place; return the TD error.

    The expectation under epsilon-greedy in closed form: every greedy (tied) action has the
    row's maximum, so sum_a pi(a) Q(a) = epsilon * mean(Q) + (1 - epsilon) * max(Q).
    """
    row = q[s_next].tolist()  # same float arithmetic as train_tabular's inner loop
    v_next = epsilon * (sum(row) / len(row)) + (1.0 - epsilon) * max(row)
    td = r + gamma * v_next - q[s, a]
    q[s, a] += alpha * td
    return float(td)


def q_learning_update(
    q: np.ndarray, s: int, a: int, r: float, s_next: int, *, alpha: float, gamma: float
) -> float:
    """Apply one Q-learning update to q (S, A) in place; return the TD error."""
    td = r + gamma * max(q[s_next].tolist()) - q[s, a]
    q[s, a] += alpha * td
    return float(td)


def greedy_action(q_row: np.ndarray, rng: np.random.Generator) -> int:
    """argmax of q_row with ties broken uniformly by rng."""
    best = np.flatnonzero(q_row == q_row.max())
    return int(best[0]) if best.size == 1 else int(best[rng.integers(best.size)])


@dataclass(frozen=True, slots=True)
class TrainResult:
    """q: (S, A) learned table; returns: (episodes,) undiscounted return per episode."""

    algo: str
    q: np.ndarray
    returns: np.ndarray


def train_tabular(
    env: GridPlumeEnv,
    *,
    algo: str,
    config: RlConfig,
    episodes: int,
    steps: int,
    rng: np.random.Generator,
    progress: Callable[[int], None] | None = None,
) -> TrainResult:
    """Train a table from config.initial_value with epsilon-greedy behaviour; seeded by rng."""
    if algo not in ALGOS:
        raise ConfigError(f"algo must be one of {ALGOS}, got {algo!r}")
    if episodes < 1 or steps < 1:
        raise ConfigError("episodes and steps must be >= 1")
    # The inner loop runs on Python lists (a 7-element numpy row costs more per call than the
    # arithmetic); the update is expected_sarsa_update / q_learning_update written out, and
    # tests check the two agree. Random draws are made per episode, in this order: start cell,
    # world, plume time offset, explore flags, random actions, tie-break uniforms.
    Q = np.full((env.grid.n_states, N_ACTIONS), config.initial_value).tolist()
    nxt = env.grid.next_state.tolist()
    inside = env.inside.tolist()
    n_w = len(inside)
    n_t = len(inside[0])
    eps, alpha, gamma = config.epsilon, config.alpha, config.gamma
    r_in, r_out = config.reward_inside, config.reward_outside
    expected = algo == "expected_sarsa"
    returns = np.empty(episodes)
    for ep in range(episodes):
        s = int(env.start_states[rng.integers(env.start_states.size)])
        world = inside[int(rng.integers(n_w))]
        t0 = int(rng.integers(n_t))
        explore = (rng.random(steps) < eps).tolist()
        random_a = rng.integers(N_ACTIONS, size=steps).tolist()
        tie_u = rng.random(steps).tolist()
        total = 0.0
        for j in range(steps):
            row = Q[s]
            if explore[j]:
                a = random_a[j]
            else:
                m = max(row)
                best = [i for i in range(N_ACTIONS) if row[i] == m]
                a = best[0] if len(best) == 1 else best[int(tie_u[j] * len(best))]
            s2 = nxt[s][a]
            r = r_in if world[(t0 + j) % n_t][s2] else r_out
            row2 = Q[s2]
            v = eps * (sum(row2) / N_ACTIONS) + (1.0 - eps) * max(row2) if expected else max(row2)
            row[a] += alpha * (r + gamma * v - row[a])
            total += r
            s = s2
        returns[ep] = total
        if progress is not None:
            progress(ep)
    q = np.array(Q, dtype=np.float64)
    return TrainResult(algo=algo, q=q, returns=returns)


def greedy_rollouts(
    env: GridPlumeEnv, q: np.ndarray, *, steps: int, rng: np.random.Generator, config: RlConfig
) -> np.ndarray:
    """(n_starts, steps + 1) state paths of the greedy policy from every start state."""
    starts = env.start_states
    paths = np.empty((starts.size, steps + 1), dtype=np.int64)
    for i, s0 in enumerate(starts):
        s = int(s0)
        paths[i, 0] = s
        for j in range(steps):
            s = int(env.grid.next_state[s, greedy_action(q[s], rng)])
            paths[i, j + 1] = s
    return paths


# --- the deployable table and policy ------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class QTable:
    """A trained table with the grid it indexes and how it was trained.

    q: (S, A) action values. meta: plain scalars (gamma, alpha, epsilon, seed, threshold_ppm,
    episodes, steps) kept with the table for provenance.
    """

    algo: str
    q: np.ndarray
    grid: PositionGrid
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=np.float64)
        if q.shape != (self.grid.n_states, N_ACTIONS) or not np.all(np.isfinite(q)):
            raise ConfigError(
                f"q table must be finite with shape ({self.grid.n_states}, {N_ACTIONS}), "
                f"got {q.shape}"
            )
        if self.algo not in ALGOS:
            raise ConfigError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        q = q.copy()
        q.setflags(write=False)
        object.__setattr__(self, "q", q)

    FORMAT_VERSION = 1

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``np.savez`` (no object arrays: loads with allow_pickle=False)."""
        out = {
            "format_version": np.array(self.FORMAT_VERSION, dtype=np.int64),
            "algo": np.array(self.algo),
            "q": self.q,
            "origin_m": self.grid.origin_m,
            "cell_m": np.array(self.grid.cell_m),
            "valid": self.grid.valid,
        }
        for k, v in self.meta.items():
            out[f"meta_{k}"] = np.array(v)
        return out

    @classmethod
    def from_arrays(cls, arrays) -> QTable:
        """Inverse of :meth:`to_arrays` (a dict or an ``np.load`` NpzFile)."""
        keys = set(arrays.keys())
        need = {"format_version", "algo", "q", "origin_m", "cell_m", "valid"}
        if not need <= keys:
            raise ConfigError(
                f"RL table file lacks {sorted(need - keys)}; retrain with `oio-slam train`"
            )
        version = int(arrays["format_version"])
        if version != cls.FORMAT_VERSION:
            raise ConfigError(
                f"RL table format {version} is not supported (want "
                f"{cls.FORMAT_VERSION}); retrain with `oio-slam train`"
            )
        grid = PositionGrid(
            origin_m=np.asarray(arrays["origin_m"]),
            cell_m=float(arrays["cell_m"]),
            valid=np.asarray(arrays["valid"]),
        )
        meta = {k[5:]: np.asarray(arrays[k]).item() for k in sorted(keys) if k.startswith("meta_")}
        return cls(algo=str(arrays["algo"]), q=np.asarray(arrays["q"]), grid=grid, meta=meta)


class RlPolicy:
    """Greedy deployment of a trained table: go to the neighbouring cell the table prefers.

    Moves by the table alone (the paper's tabular agent is a function of position only); the
    observations only feed the stop rule (module docstring: ``hold_steps`` actions in one
    cell's neighbourhood with the filtered signal above ``detect_margin_db``). Ties are broken
    with the generator given to reset.
    """

    name = "rl"

    def __init__(
        self,
        q_table: np.ndarray | QTable,
        grid: PositionGrid | None = None,
        *,
        workspace: Workspace | None = None,
        hold_steps: int = 5,
        detect_margin_db: float = 2.0,
        baseline_steps: int = 3,
    ):
        if isinstance(q_table, QTable):
            grid = q_table.grid if grid is None else grid
            q_table = q_table.q
        if grid is None:
            raise ConfigError("RlPolicy needs the PositionGrid the table was trained on")
        q = np.asarray(q_table, dtype=np.float64)
        if q.shape != (grid.n_states, N_ACTIONS) or not np.all(np.isfinite(q)):
            raise ConfigError(
                f"q table must be finite, shape ({grid.n_states}, {N_ACTIONS}); got {q.shape}"
            )
        self.q = q
        self.grid = grid
        self.workspace = workspace or Workspace()
        if not (isinstance(hold_steps, int) and hold_steps >= 1):
            raise ConfigError(f"hold_steps must be an integer >= 1, got {hold_steps!r}")
        _finite_pos("detect_margin_db", detect_margin_db)
        self.hold_steps = hold_steps
        if not (isinstance(baseline_steps, int) and baseline_steps >= 1):
            raise ConfigError(f"baseline_steps must be an integer >= 1, got {baseline_steps!r}")
        self._filter = SensorFilters(n_baseline=baseline_steps, detect_margin_db=detect_margin_db)
        self.reset(np.zeros(3), np.random.default_rng(0))

    def reset(self, world_t_ee0: np.ndarray, rng: np.random.Generator) -> None:
        self._rng = rng
        self._filter.reset()
        self._held: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.hold_steps)
        self.declared: np.ndarray | None = None

    def _holds(self, nose: np.ndarray, detected: bool) -> bool:
        """Record this action; True once the nose held a strong signal for hold_steps."""
        if not detected:
            self._held.clear()
            return False
        cell = self.grid.centres_m[self.grid.state_of(nose)]
        if self._held and np.max(np.abs(cell - self._held[0][1])) > 1.5 * self.grid.cell_m:
            self._held.clear()
        self._held.append((nose.copy(), cell))
        return len(self._held) >= self.hold_steps

    def act(self, inp: PolicyInput) -> Command:
        nose = nose_position(inp)
        if self.declared is None:
            st, _ = self._filter.update(inp.observations)
            if st is not None and self._holds(nose, st.detected):
                self.declared = np.mean([n for n, _ in self._held], axis=0)
        if self.declared is not None:
            return Command(
                self.workspace.clip(np.asarray(inp.world_t_ee, dtype=float)),
                done=True,
                declared_position_m=self.declared,
                phase="declare",
                note=f"rl: held a strong signal for {self.hold_steps} actions",
            )
        # The grid is where the nose is (training scores odour at the cell), so the state is
        # the nose's cell and the fingertip moves by what brings the nose to the next cell.
        s = self.grid.state_of(nose_position(inp))
        a = greedy_action(self.q[s], self._rng)
        s2 = int(self.grid.next_state[s, a])
        target = ee_target_for_nose(inp, self.grid.centres_m[s2], self.workspace)
        return Command(target, note=f"rl: cell {s} action {a}")
