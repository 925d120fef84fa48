"""Training the RL baseline in memory, and the Q-table file format.

:func:`train_policy` trains one table (Expected SARSA by default) on plume models and returns
the deployable policy; :func:`save_q_table` / :func:`load_q_table` write and read a table as a
plain ``.npz`` (``np.savez``; read back with ``allow_pickle=False``). The ``oio-slam train``
command (both learners, learning curves, summary) is :mod:`oio_slam.app.train`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from oio_slam.control.policy_base import Workspace
from oio_slam.control.rl import (
    ALGOS,
    EnvConfig,
    GridPlumeEnv,
    PositionGrid,
    QTable,
    RlConfig,
    RlPolicy,
    train_tabular,
)
from oio_slam.errors import ConfigError, OioSlamError, PlumeError

logger = logging.getLogger(__name__)

# Training worlds are seed, seed + 1, ...: the default seed keeps them apart from the small
# seeds `oio-slam bench` runs (training on a benchmark trial's world would be a leak).
DEFAULT_TRAIN_SEED = 100_000
DEFAULT_N_WORLDS = 4


def save_q_table(path: str | Path, table: QTable) -> Path:
    """Write table as a plain .npz (no pickled objects)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        # numpy's stub types **kwds like the allow_pickle flag
        np.savez(f, **table.to_arrays())  # type: ignore[arg-type]
    return path


def load_q_table(path: str | Path) -> QTable:
    """Read a table written by :func:`save_q_table` (allow_pickle=False)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return QTable.from_arrays(data)
    except FileNotFoundError as e:
        raise ConfigError(f"RL table {path} not found; create it with `oio-slam train`") from e
    except (ValueError, OSError, KeyError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"RL table {path} is not a valid .npz table ({e}); retrain it") from e


def load_rl_policy(path: str | Path, *, workspace: Workspace | None = None) -> RlPolicy:
    """The deployable policy stored at path."""
    return RlPolicy(load_q_table(path), workspace=workspace)


def train_policy(
    *,
    plume_factory: Callable[[int], object],
    seed: int = DEFAULT_TRAIN_SEED,
    n_worlds: int = DEFAULT_N_WORLDS,
    algo: str = "expected_sarsa",
    episodes: int = 1000,
    steps: int = 100,
    rl_config: RlConfig | None = None,
    env_config: EnvConfig | None = None,
    workspace: Workspace | None = None,
) -> RlPolicy:
    """Train one table in memory (no files) and return the deployable policy.

    For `--algo rl` without a saved table: a few seconds on the default scenario. Worlds are
    plume_factory(seed + i).
    """
    if algo not in ALGOS:
        raise ConfigError(f"algo must be one of {ALGOS}, got {algo!r}")
    if n_worlds < 1:
        raise ConfigError("n_worlds must be >= 1")
    factory = plume_factory
    env_config = env_config or EnvConfig()
    workspace = workspace or Workspace()
    plumes = []
    for i in range(n_worlds):
        try:
            plumes.append(factory(int(seed) + i))
        except OioSlamError:
            raise
        except Exception as e:
            raise PlumeError(f"plume factory raised {type(e).__name__}: {e}") from e
    grid = PositionGrid.from_workspace(workspace, env_config.cell_m)
    env, _ = GridPlumeEnv.from_plumes(plumes, grid, env_config)
    ss = np.random.SeedSequence(int(seed)).spawn(len(ALGOS) * 2)
    res = train_tabular(
        env,
        algo=algo,
        config=rl_config or RlConfig(),
        episodes=episodes,
        steps=steps,
        rng=np.random.default_rng(ss[0]),
    )
    return RlPolicy(res.q, grid, workspace=workspace)
