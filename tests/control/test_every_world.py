"""Every scenario and every --plume world runs with every algorithm (a short trial each)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oio_slam.control.rl import PositionGrid, QTable
from oio_slam.control.train import save_q_table
from oio_slam.kinematics import ArmModel
from oio_slam.sim.scenario import builtin_scenarios
from oio_slam.trial import ALGOS, TrialSpec, run_sim_trial, workspace_for

TESTS = Path(__file__).resolve().parent.parent
WORLDS = [("scenario", s) for s in builtin_scenarios()] + [
    ("plume", "oio_slam.sim.recorded:factory"),
    ("plume", "sim_ext_plume:factory"),
]


@pytest.fixture(scope="module")
def rl_table(tmp_path_factory):
    """A small table (the learned values do not matter here: the trial must run)."""
    grid = PositionGrid.from_workspace(workspace_for(ArmModel.default()), 0.06)
    q = np.random.default_rng(0).normal(size=(grid.n_states, 7))
    path = tmp_path_factory.mktemp("rl") / "table.npz"
    return str(save_q_table(path, QTable(algo="expected_sarsa", q=q, grid=grid)))


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("kind,world", WORLDS, ids=[w for _, w in WORLDS])
def test_runs(kind, world, algo, rl_table, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS / "sim"))  # sim_ext_plume
    spec = TrialSpec(
        algo=algo,
        seed=1,
        time_limit_s=2.0,
        rl_model=rl_table if algo == "rl" else None,
        **{kind: world},
    )
    d = run_sim_trial(spec)
    assert d["algo"] == algo and d["n_steps"] >= 2
    assert d["reason"] in ("time limit reached", "policy declared the source found"), d["reason"]
