"""Tabular Expected SARSA / Q-learning (Experiment 3): update rules, grid, save/load, training."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loop_plumes import FlickerPlume

from oio_slam.control.policy_base import Policy, PolicyInput, Workspace
from oio_slam.control.rl import (
    ACTIONS,
    ALGOS,
    N_ACTIONS,
    EnvConfig,
    GridPlumeEnv,
    PositionGrid,
    QTable,
    RlConfig,
    RlPolicy,
    epsilon_greedy_probs,
    expected_sarsa_update,
    greedy_rollouts,
    q_learning_update,
    train_tabular,
)
from oio_slam.control.train import load_q_table, save_q_table
from oio_slam.errors import ConfigError, PlumeError

WS = Workspace()


def small_grid(cell_m=0.06):
    return PositionGrid.from_workspace(WS, cell_m)


# --- update rules --------------------------------------------------------------------------


def test_q_learning_update_by_hand():
    q = np.zeros((2, N_ACTIONS))
    q[0, 3] = -2.0
    q[1] = [-4.0, -1.0, -3.0, -9.0, -2.0, -5.0, -6.0]
    td = q_learning_update(q, 0, 3, -5.0, 1, alpha=0.1, gamma=0.8)
    # target = -5 + 0.8 * max(q[1]) = -5 - 0.8 = -5.8; td = -5.8 - (-2) = -3.8
    assert td == pytest.approx(-3.8)
    assert q[0, 3] == pytest.approx(-2.0 + 0.1 * -3.8)


def test_expected_sarsa_update_by_hand():
    q = np.zeros((2, N_ACTIONS))
    q[0, 3] = -2.0
    q[1] = [-4.0, -1.0, -3.0, -9.0, -2.0, -5.0, -6.0]
    eps = 0.1
    # pi: eps/7 everywhere, plus 0.9 on the greedy action 1.
    v = eps / 7 * q[1].sum() + 0.9 * -1.0  # = 0.1/7 * -30 - 0.9
    td = expected_sarsa_update(q, 0, 3, -1.0, 1, alpha=0.1, gamma=0.8, epsilon=eps)
    assert v == pytest.approx(-30 * 0.1 / 7 - 0.9)
    assert td == pytest.approx(-1.0 + 0.8 * v + 2.0)
    assert q[0, 3] == pytest.approx(-2.0 + 0.1 * td)


def test_expected_sarsa_is_the_mean_of_epsilon_greedy_sampling():
    rng = np.random.default_rng(5)
    q_row = np.array([-4.0, -1.0, -3.0, -1.0, -2.0, -5.0, -6.0])  # a tie between 1 and 3
    eps = 0.1
    p = epsilon_greedy_probs(q_row, eps)
    assert p.sum() == pytest.approx(1.0)
    assert p[1] == pytest.approx(p[3]) == pytest.approx(eps / 7 + 0.45)
    # Monte Carlo over the behaviour policy: explore with eps, else greedy with random ties.
    n = 200_000
    explore = rng.random(n) < eps
    greedy = np.where(rng.random(n) < 0.5, 1, 3)
    a = np.where(explore, rng.integers(7, size=n), greedy)
    mc = q_row[a].mean()
    se = q_row[a].std() / math.sqrt(n)
    assert abs(mc - p @ q_row) < 4 * se


@given(st.lists(st.floats(-100, 100), min_size=N_ACTIONS, max_size=N_ACTIONS), st.floats(0.0, 1.0))
@settings(max_examples=100, deadline=None)
def test_epsilon_greedy_probs_valid(q_list, eps):
    q_row = np.array(q_list)
    p = epsilon_greedy_probs(q_row, eps)
    assert np.all(p >= 0) and p.sum() == pytest.approx(1.0)
    # The closed form the update uses equals the expectation under these probabilities.
    q = np.stack([np.zeros(N_ACTIONS), q_row])
    td = expected_sarsa_update(q, 0, 0, 0.0, 1, alpha=1.0, gamma=1.0, epsilon=eps)
    assert td == pytest.approx(p @ q_row, abs=1e-9)
    # The expectation lies between the mean and the max of the row.
    assert q_row.mean() - 1e-9 <= p @ q_row <= q_row.max() + 1e-9
    if eps == 0.0:
        assert p @ q_row == pytest.approx(q_row.max())


# --- grid ----------------------------------------------------------------------------------


def test_grid_cells_inside_workspace_and_moves():
    g = small_grid(0.05)
    r = np.hypot(g.centres_m[:, 0], g.centres_m[:, 1])
    az = np.arctan2(g.centres_m[:, 1], g.centres_m[:, 0])
    assert np.all((r >= WS.r_min_m) & (r <= WS.r_max_m))
    assert np.all((az >= WS.azimuth_min_rad) & (az <= WS.azimuth_max_rad))
    for s in range(0, g.n_states, 37):
        assert g.state_of(g.centres_m[s]) == s
        assert g.next_state[s, 0] == s
        for a in range(1, N_ACTIONS):
            d = g.centres_m[g.next_state[s, a]] - g.centres_m[s]
            # either one cell along the action's axis, or blocked (stay)
            assert np.allclose(d, 0) or np.allclose(d, ACTIONS[a] * g.cell_m)
    # A far-away point maps to the nearest valid cell.
    s = g.state_of(np.array([5.0, 0.0, 0.2]))
    assert np.hypot(*g.centres_m[s, :2]) > WS.r_max_m - g.cell_m


def test_grid_rejects_bad_input():
    with pytest.raises(ConfigError):
        PositionGrid(origin_m=np.zeros(3), cell_m=0.05, valid=np.zeros((2, 2, 2), bool))
    with pytest.raises(ConfigError):
        small_grid().state_of(np.array([np.nan, 0, 0]))


# --- environment -------------------------------------------------------------------------


def test_env_snapshots_and_off_plume_starts():
    g = small_grid()
    env, thr = GridPlumeEnv.from_plume(FlickerPlume(0), g, EnvConfig(cell_m=0.06, n_samples=20))
    assert env.inside.shape == (1, 20, g.n_states)
    assert thr > 0
    assert np.all(env.p_inside[env.start_states] == 0)
    assert env.inside.any()


def test_env_rejects_bad_plumes():
    g = small_grid()

    class NanPlume(FlickerPlume):
        def concentration(self, t_s, points_m):
            return np.full(len(points_m), np.nan)

    class Zero(FlickerPlume):
        def concentration(self, t_s, points_m):
            return np.zeros(len(points_m))

    class Raises(FlickerPlume):
        def concentration(self, t_s, points_m):
            raise RuntimeError("boom")

    for cls in (NanPlume, Zero, Raises):
        with pytest.raises(PlumeError):
            GridPlumeEnv.from_plume(cls(0), g, EnvConfig(cell_m=0.06, n_samples=3))


# --- training ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env():
    g = small_grid()
    e, _ = GridPlumeEnv.from_plume(FlickerPlume(1), g, EnvConfig(cell_m=0.06, n_samples=30))
    return e


@pytest.mark.parametrize("algo", ALGOS)
def test_short_training_improves_return(env, algo):
    res = train_tabular(
        env, algo=algo, config=RlConfig(), episodes=300, steps=60, rng=np.random.default_rng(2)
    )
    first, last = res.returns[:50].mean(), res.returns[-50:].mean()
    assert last > first + 30, (first, last)
    # The greedy policy ends in the plume from many more off-plume starts than the untrained one.
    paths = greedy_rollouts(env, res.q, steps=60, rng=np.random.default_rng(3), config=RlConfig())
    untrained = np.full_like(res.q, RlConfig().initial_value)
    paths0 = greedy_rollouts(
        env, untrained, steps=60, rng=np.random.default_rng(3), config=RlConfig()
    )
    hit, hit0 = (np.mean(env.p_inside[p[:, -1]] > 0.5) for p in (paths, paths0))
    assert hit > 0.5 and hit > 3 * hit0, (hit, hit0)


def _reference_train(env, algo, config, episodes, steps, rng):
    """train_tabular written with the public update functions and numpy rows."""
    q = np.full((env.grid.n_states, N_ACTIONS), config.initial_value)
    returns = []
    for _ in range(episodes):
        s = int(env.start_states[rng.integers(env.start_states.size)])
        w = int(rng.integers(env.inside.shape[0]))
        t0 = int(rng.integers(env.inside.shape[1]))
        explore = rng.random(steps) < config.epsilon
        random_a = rng.integers(N_ACTIONS, size=steps)
        tie_u = rng.random(steps)
        total = 0.0
        for j in range(steps):
            if explore[j]:
                a = int(random_a[j])
            else:
                best = np.flatnonzero(q[s] == q[s].max())
                a = int(best[int(tie_u[j] * best.size)])
            s2 = int(env.grid.next_state[s, a])
            r = env.reward(w, t0 + j, s2, config)
            if algo == "expected_sarsa":
                expected_sarsa_update(
                    q, s, a, r, s2, alpha=config.alpha, gamma=config.gamma, epsilon=config.epsilon
                )
            else:
                q_learning_update(q, s, a, r, s2, alpha=config.alpha, gamma=config.gamma)
            total += r
            s = s2
        returns.append(total)
    return q, np.array(returns)


@pytest.mark.parametrize("algo", ALGOS)
def test_fast_training_loop_matches_the_update_rules(env, algo):
    cfg = RlConfig()
    res = train_tabular(
        env, algo=algo, config=cfg, episodes=30, steps=40, rng=np.random.default_rng(11)
    )
    q_ref, ret_ref = _reference_train(env, algo, cfg, 30, 40, np.random.default_rng(11))
    assert np.array_equal(res.q, q_ref)
    assert np.array_equal(res.returns, ret_ref)
    assert not np.all(res.q == cfg.initial_value)  # it did learn something


def test_training_is_seeded(env):
    a = train_tabular(
        env,
        algo="expected_sarsa",
        config=RlConfig(),
        episodes=20,
        steps=30,
        rng=np.random.default_rng(9),
    )
    b = train_tabular(
        env,
        algo="expected_sarsa",
        config=RlConfig(),
        episodes=20,
        steps=30,
        rng=np.random.default_rng(9),
    )
    assert np.array_equal(a.q, b.q) and np.array_equal(a.returns, b.returns)


def test_config_validation():
    with pytest.raises(ConfigError):
        RlConfig(gamma=1.0)
    with pytest.raises(ConfigError):
        RlConfig(alpha=0.0)
    with pytest.raises(ConfigError):
        EnvConfig(cell_m=-1.0)
    with pytest.raises(ConfigError):
        RlConfig.from_mapping({"gama": 0.5})
    assert RlConfig().initial_value == pytest.approx(-25.0)
    with pytest.raises(ConfigError):
        train_tabular(
            None, algo="sarsa", config=RlConfig(), episodes=1, steps=1, rng=np.random.default_rng(0)
        )


# --- save / load / deploy ----------------------------------------------------------------


def test_save_load_round_trip_bit_exact(tmp_path):
    g = small_grid()
    rng = np.random.default_rng(4)
    table = QTable(
        algo="expected_sarsa",
        q=rng.standard_normal((g.n_states, N_ACTIONS)),
        grid=g,
        meta={"gamma": 0.8, "seed": 4},
    )
    path = save_q_table(tmp_path / "t.npz", table)
    back = load_q_table(path)
    assert back.algo == "expected_sarsa"
    assert np.array_equal(back.q, table.q) and back.q.dtype == np.float64
    assert np.array_equal(back.grid.origin_m, g.origin_m)
    assert back.grid.cell_m == g.cell_m
    assert np.array_equal(back.grid.valid, g.valid)
    assert np.array_equal(back.grid.next_state, g.next_state)
    assert back.meta == {"gamma": 0.8, "seed": 4}
    # Plain arrays only: loads without pickle.
    with np.load(path, allow_pickle=False) as data:
        assert all(data[k].dtype != object for k in data.files)


def test_load_rejects_bad_files(tmp_path):
    with pytest.raises(ConfigError):
        load_q_table(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ConfigError):
        load_q_table(junk)
    partial = tmp_path / "partial.npz"
    np.savez(partial, q=np.zeros((2, 7)))
    with pytest.raises(ConfigError):
        load_q_table(partial)


def test_rl_policy_follows_table_and_ignores_empty_observations():
    g = small_grid()
    q = np.full((g.n_states, N_ACTIONS), -10.0)
    q[:, 5] = -1.0  # always +z
    policy = RlPolicy(q, g)
    assert isinstance(policy, Policy)
    policy.reset(g.centres_m[0], np.random.default_rng(0))
    s = g.state_of(np.array([0.0, 0.25, 0.1]))
    p = g.centres_m[s]
    cmd = policy.act(PolicyInput(k=0, t_s=0.0, world_t_ee=p, world_t_sensors=p[None]))
    expect = g.centres_m[g.next_state[s, 5]]
    assert np.allclose(cmd.world_t_target, WS.clip(expect))
    assert not cmd.done
    # The state is the nose's cell: with sensors 5 cm out from the fingertip, the fingertip
    # moves by what brings the nose to the next cell.
    ee = p - np.array([0.0, 0.05, 0.0])
    cmd = policy.act(PolicyInput(k=1, t_s=1.0, world_t_ee=ee, world_t_sensors=p[None]))
    assert np.allclose(cmd.world_t_target, WS.clip(ee + (expect - p)))
    with pytest.raises(ConfigError):
        RlPolicy(np.zeros((3, 7)), g)


@pytest.mark.parametrize("start", [0, -1])
def test_deployed_policy_reaches_plume(env, start):
    """The paper's full budget (1000 x 100); deployed greedy from the first and last start cell."""
    res = train_tabular(
        env,
        algo="expected_sarsa",
        config=RlConfig(),
        episodes=1000,
        steps=100,
        rng=np.random.default_rng(6),
    )
    policy = RlPolicy(res.q, env.grid)
    p = env.grid.centres_m[env.start_states[start]].copy()
    policy.reset(p, np.random.default_rng(0))
    for k in range(60):
        cmd = policy.act(PolicyInput(k=k, t_s=float(k), world_t_ee=p, world_t_sensors=p[None]))
        assert np.linalg.norm(cmd.world_t_target - p) <= env.grid.cell_m + 1e-12
        p = cmd.world_t_target
    assert env.p_inside[env.grid.state_of(p)] > 0.5


def test_two_worlds_env_and_fast_loop():
    g = small_grid()
    plumes = [FlickerPlume(0, source_m=(0.0, 0.28, 0.1)), FlickerPlume(1, source_m=(0.28, 0, 0.2))]
    env2, _ = GridPlumeEnv.from_plumes(plumes, g, EnvConfig(cell_m=0.06, n_samples=8))
    assert env2.inside.shape == (2, 8, g.n_states)
    # Each world's plume is where its source is.
    for w, pl in enumerate(plumes):
        s = g.state_of(pl.sources_m[0])
        assert env2.inside[w, :, s].all() and not env2.inside[1 - w, :, s].any()
    res = train_tabular(
        env2,
        algo="expected_sarsa",
        config=RlConfig(),
        episodes=20,
        steps=30,
        rng=np.random.default_rng(1),
    )
    q_ref, ret_ref = _reference_train(
        env2, "expected_sarsa", RlConfig(), 20, 30, np.random.default_rng(1)
    )
    assert np.array_equal(res.q, q_ref) and np.array_equal(res.returns, ret_ref)
