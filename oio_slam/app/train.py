"""``oio-slam train``: train the RL baseline (Expected SARSA, and Q-learning for comparison).

This module does the I/O around :mod:`oio_slam.control.rl`: it builds the plume from a
factory, trains both tables with the same seed, writes each as a plain ``.npz``
(:func:`oio_slam.control.train.save_q_table`), draws the learning curves (PNG, matplotlib's
Agg canvas) and writes a small ``train.json`` summary. Training is the tabular grid-level
environment of :mod:`oio_slam.control.rl`, not the full arm simulator.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from oio_slam.control.policy_base import Workspace
from oio_slam.control.rl import (
    ALGOS,
    EnvConfig,
    GridPlumeEnv,
    PositionGrid,
    QTable,
    RlConfig,
    greedy_rollouts,
    train_tabular,
)
from oio_slam.control.train import DEFAULT_N_WORLDS, DEFAULT_TRAIN_SEED, save_q_table
from oio_slam.errors import ConfigError, OioSlamError, PlumeError

if TYPE_CHECKING:
    from oio_slam.types import SensorKind

logger = logging.getLogger(__name__)


def scenario_plume_factory(scenario=None) -> Callable[[int], object]:
    """factory(seed) -> the plume SimWorld(scenario, seed) builds (same placement and plume
    streams), without the arm and nose. Default scenario: the simulator's default (MOX)."""
    from oio_slam.sim.scenario import default_scenario
    from oio_slam.sim.world import build_plume

    sc = scenario or default_scenario()
    return lambda seed: build_plume(sc, int(seed))


@dataclass(frozen=True, slots=True)
class TrainReport:
    """What :func:`train` wrote and measured.

    returns: algo -> (episodes,) undiscounted return per episode.
    final_return: algo -> mean return of the last 10 % of episodes.
    greedy_success: algo -> fraction of greedy rollouts (one per off-plume start cell) that end
        within success_radius_m of sources_m[0] (ground truth, for reporting only).
    """

    paths: dict[str, Path]
    curves_png: Path
    summary_json: Path
    returns: dict[str, np.ndarray]
    final_return: dict[str, float]
    greedy_success: dict[str, float]
    threshold_ppm: float
    n_states: int
    wall_s: float


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (the first values average what is there)."""
    x = np.asarray(x, dtype=np.float64)
    c = np.cumsum(np.insert(x, 0, 0.0))
    n = np.arange(1, x.size + 1)
    lo = np.maximum(n - window, 0)
    return (c[n] - c[lo]) / (n - lo)


def plot_learning_curves(
    path: Path, returns: dict[str, np.ndarray], *, window: int = 25, title: str = ""
) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    labels = {"expected_sarsa": "Expected SARSA", "q_learning": "Q-learning"}
    for algo, r in returns.items():
        ax.plot(np.arange(1, r.size + 1), smooth(r, window), label=labels.get(algo, algo))
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return per episode (moving average of {window})")
    ax.set_title(title or "RL baseline learning curves")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def train(
    out_dir: str | Path,
    *,
    plume_factory: Callable[[int], object],
    seed: int,
    episodes: int = 1000,
    steps: int = 100,
    rl_config: RlConfig | None = None,
    env_config: EnvConfig | None = None,
    workspace: Workspace | None = None,
    n_worlds: int = 1,
    success_radius_m: float = 0.10,
    progress: Callable[[int], None] | None = None,
) -> TrainReport:
    """Train Expected SARSA and Q-learning and write them to out_dir.

    The worlds are plume_factory(seed + i) for i < n_worlds (each episode draws one; more
    worlds = a policy for a distribution of source placements rather than one plume).
    Writes expected_sarsa.npz, q_learning.npz, learning_curves.png, train.json. Both learners
    get generators from the same seed; a seed reproduces the tables bit for bit.
    progress(i) is called after each of the 2 x episodes episodes.
    """
    if n_worlds < 1:
        raise ConfigError("n_worlds must be >= 1")
    t_start = time.perf_counter()
    rl_config = rl_config or RlConfig()
    env_config = env_config or EnvConfig()
    workspace = workspace or Workspace()
    out = Path(out_dir)
    plumes, targets = [], []
    for i in range(n_worlds):
        try:
            plume = plume_factory(int(seed) + i)
        except OioSlamError:
            raise
        except Exception as e:
            raise PlumeError(f"plume factory raised {type(e).__name__}: {e}") from e
        sources = np.asarray(getattr(plume, "sources_m", np.empty((0, 3))), dtype=np.float64)
        if sources.ndim != 2 or sources.shape[1] != 3 or sources.shape[0] < 1:
            raise PlumeError("the plume's sources_m must be a (K >= 1, 3) array")
        plumes.append(plume)
        targets.append(sources[0])
    targets_m = np.array(targets)
    grid = PositionGrid.from_workspace(workspace, env_config.cell_m)
    env, thr = GridPlumeEnv.from_plumes(plumes, grid, env_config)
    logger.info(
        "training on %d cells, threshold %.4g ppm, %.0f%% cells ever in plume",
        grid.n_states,
        thr,
        100 * float(env.inside.any(axis=0).mean()),
    )
    seeds = np.random.SeedSequence(int(seed)).spawn(len(ALGOS) * 2)
    returns: dict[str, np.ndarray] = {}
    paths: dict[str, Path] = {}
    final: dict[str, float] = {}
    success: dict[str, float] = {}
    done = 0

    def _tick(_: int) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done)

    for i, algo in enumerate(ALGOS):
        # The same training seed for both learners (same starts where their choices agree).
        res = train_tabular(
            env,
            algo=algo,
            config=rl_config,
            episodes=episodes,
            steps=steps,
            rng=np.random.default_rng(seeds[0]),
            progress=_tick,
        )
        meta = {
            "gamma": rl_config.gamma,
            "alpha": rl_config.alpha,
            "epsilon": rl_config.epsilon,
            "seed": int(seed),
            "episodes": int(episodes),
            "steps": int(steps),
            "threshold_ppm": thr,
            "n_worlds": int(n_worlds),
        }
        table = QTable(algo=algo, q=res.q, grid=grid, meta=meta)
        paths[algo] = save_q_table(out / f"{algo}.npz", table)
        returns[algo] = res.returns
        tail = max(1, episodes // 10)
        final[algo] = float(res.returns[-tail:].mean())
        rollouts = greedy_rollouts(
            env, res.q, steps=steps, rng=np.random.default_rng(seeds[1 + i]), config=rl_config
        )
        end = grid.centres_m[rollouts[:, -1]]
        # Every end point against every world's target: the success rate over starts x worlds.
        d = np.linalg.norm(end[:, None, :] - targets_m[None, :, :], axis=2)
        success[algo] = float(np.mean(d <= success_radius_m))
    png = plot_learning_curves(
        out / "learning_curves.png",
        returns,
        title=f"RL baseline, {grid.n_states} cells, seed {seed}",
    )
    wall = time.perf_counter() - t_start
    summary = {
        "seed": int(seed),
        "n_worlds": int(n_worlds),
        "episodes": int(episodes),
        "steps": int(steps),
        "targets_m": targets_m.tolist(),
        "n_states": grid.n_states,
        "cell_m": grid.cell_m,
        "threshold_ppm": thr,
        "gamma": rl_config.gamma,
        "alpha": rl_config.alpha,
        "epsilon": rl_config.epsilon,
        "final_return": final,
        "greedy_success": success,
        "success_radius_m": success_radius_m,
        "wall_s": wall,
        "files": {k: str(v) for k, v in paths.items()} | {"curves_png": str(png)},
    }
    summary_path = out / "train.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return TrainReport(
        paths=paths,
        curves_png=png,
        summary_json=summary_path,
        returns=returns,
        final_return=final,
        greedy_success=success,
        threshold_ppm=thr,
        n_states=grid.n_states,
        wall_s=wall,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class TrainOptions:
    """`oio-slam train`'s arguments. cell_m / threshold_fraction None: EnvConfig's defaults."""

    out: Path = Path("out/rl")
    seed: int = DEFAULT_TRAIN_SEED
    worlds: int = DEFAULT_N_WORLDS
    episodes: int = 1000
    steps: int = 100
    plume: str | None = None
    scenario: str = "default"
    sensor: str = "mox"
    cell_m: float | None = None
    threshold_ppm: float | None = None
    threshold_fraction: float | None = None


def train_command(opts: TrainOptions) -> int:
    """Run `oio-slam train`; 0 on success. Raises OioSlamError (the CLI reports it)."""
    from oio_slam.sim.loader import load_plume_factory
    from oio_slam.sim.scenario import load_scenario

    defaults = EnvConfig()
    env_config = EnvConfig(
        cell_m=defaults.cell_m if opts.cell_m is None else opts.cell_m,
        threshold_ppm=opts.threshold_ppm,
        threshold_fraction=(
            defaults.threshold_fraction
            if opts.threshold_fraction is None
            else opts.threshold_fraction
        ),
    )
    if opts.episodes < 1 or opts.steps < 1 or opts.worlds < 1:
        raise ConfigError("--episodes, --steps and --worlds must be >= 1")
    factory: Callable[[int], object]
    if opts.plume:
        spec = opts.plume

        def from_module(seed: int) -> object:
            return load_plume_factory(spec, seed)

        factory = from_module
    else:
        scenario = load_scenario(opts.scenario).with_sensor(cast("SensorKind", opts.sensor))
        factory = scenario_plume_factory(scenario)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=2 * opts.episodes, desc="train", unit="ep", file=sys.stderr)
    try:
        report = train(
            opts.out,
            plume_factory=factory,
            n_worlds=opts.worlds,
            seed=opts.seed,
            episodes=opts.episodes,
            steps=opts.steps,
            env_config=env_config,
            progress=(lambda i: bar.update(1)) if bar is not None else None,
        )
    finally:
        if bar is not None:
            bar.close()
    for algo in ALGOS:
        print(
            f"{algo:15s} final return {report.final_return[algo]:8.1f}  greedy success "
            f"{100 * report.greedy_success[algo]:5.1f} %  -> {report.paths[algo]}"
        )
    print(f"learning curves -> {report.curves_png}  ({report.wall_s:.1f} s)")
    return 0
