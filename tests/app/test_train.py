"""`oio-slam train` and its I/O: tables and curves written, reproducible, the scenario's plumes."""

from __future__ import annotations

import numpy as np
import pytest
from loop_plumes import FlickerPlume

from oio_slam.app.train import scenario_plume_factory, smooth, train
from oio_slam.control.policy_base import Policy
from oio_slam.control.rl import ALGOS, EnvConfig
from oio_slam.control.train import load_q_table, train_policy
from oio_slam.errors import ConfigError, PlumeError


def test_train_writes_files_and_reproduces(tmp_path):
    kw = dict(
        plume_factory=FlickerPlume,
        seed=3,
        episodes=60,
        steps=40,
        env_config=EnvConfig(cell_m=0.06, n_samples=10),
    )
    rep = train(tmp_path / "a", **kw)
    rep2 = train(tmp_path / "b", **kw)
    for algo in ALGOS:
        assert rep.paths[algo].exists()
        assert rep.returns[algo].shape == (60,)
        a, b = load_q_table(rep.paths[algo]), load_q_table(rep2.paths[algo])
        assert np.array_equal(a.q, b.q)
    assert rep.curves_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert rep.summary_json.exists()


def test_train_reports_factory_failure(tmp_path):
    def bad(seed):
        raise RuntimeError("no world")

    with pytest.raises(PlumeError):
        train(tmp_path, plume_factory=bad, seed=0, episodes=1, steps=1)


def test_smooth():
    assert np.allclose(smooth(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])


# --- several worlds, the scenario factory, the command line ------------------------------


def test_scenario_factory_matches_the_simulated_world():
    from oio_slam.sim.world import SimWorld

    factory = scenario_plume_factory()
    for seed in (0, 3):
        world = SimWorld(seed=seed)
        plume = factory(seed)
        assert np.array_equal(plume.sources_m, world.truth.sources_m)
        pts = world.arm.true_positions()[1:]
        # The same plume stream: same concentrations at the same (later) time.
        t = world.preroll_s + 1.0
        assert np.array_equal(plume.concentration(t, pts), world.plume.concentration(t, pts))


def test_cli_train_runs(tmp_path, capsys):
    from oio_slam.cli import main

    assert (
        main(
            [
                "train",
                "--out",
                str(tmp_path),
                "--episodes",
                "5",
                "--steps",
                "5",
                "--worlds",
                "1",
                "--seed",
                "7",
            ]
        )
        == 0
    )
    assert (tmp_path / "expected_sarsa.npz").exists()
    assert (tmp_path / "learning_curves.png").exists()
    capsys.readouterr()
    assert main(["train", "--out", str(tmp_path), "--plume", "no_such_module:f"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_module" in err[0]


def test_train_defaults_in_the_parser_match_the_trainer():
    """cli.py restates two constants (it must not import the trainer to build its parser)."""
    from oio_slam import cli
    from oio_slam.control import train as ctrl_train

    assert cli.DEFAULT_TRAIN_SEED == ctrl_train.DEFAULT_TRAIN_SEED
    assert cli.DEFAULT_N_WORLDS == ctrl_train.DEFAULT_N_WORLDS


def test_train_policy_in_memory_matches_saved(tmp_path):
    env_config = EnvConfig(cell_m=0.06, n_samples=10)
    pol = train_policy(
        plume_factory=FlickerPlume, seed=5, n_worlds=2, episodes=40, steps=30, env_config=env_config
    )
    assert isinstance(pol, Policy)
    rep = train(
        tmp_path,
        plume_factory=FlickerPlume,
        seed=5,
        n_worlds=2,
        episodes=40,
        steps=30,
        env_config=env_config,
    )
    assert np.array_equal(pol.q, load_q_table(rep.paths["expected_sarsa"]).q)
    with pytest.raises(ConfigError):
        train_policy(plume_factory=FlickerPlume, algo="sarsa")
