"""Each baseline's declaration rule fires on a case made for it and never on a flat field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from policy_fixtures import cyl

from oio_slam.control.beliefmap import BeliefMapPolicy
from oio_slam.control.gradient import GradientPolicy
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.control.rl import N_ACTIONS, PositionGrid, RlPolicy
from oio_slam.types import Observation

WS = Workspace()
OFFSET = np.array([0.0, 0.015, 0.0])


def blob_obs(source, peak_ppm=50.0, sigma_m=0.12, background_ppm=0.01):
    """Observations of a steady Gaussian blob: rssi = 10 log10(c), range from the distance."""

    def observe(t, sensors, rng):
        out = []
        for i, s in enumerate(sensors):
            d = float(np.linalg.norm(s - source))
            c = background_ppm + peak_ppm * math.exp(-0.5 * d * d / sigma_m**2)
            r = d * math.exp(0.05 * rng.standard_normal())
            out.append(
                Observation(
                    t,
                    i,
                    10 * math.log10(c) + 0.3 * rng.standard_normal(),
                    r,
                    0.05 * r + 0.01,
                    False,
                    c,
                )
            )
        return tuple(out)

    return observe


def flat_obs(t, sensors, rng):
    """Clean air: a constant floor with sensor noise; ranges beyond any workspace."""
    return tuple(
        Observation(t, i, -20.0 + 0.3 * rng.standard_normal(), 50.0, 5.0, False, 0.01)
        for i in range(len(sensors))
    )


def pair(p):
    return np.array([p - OFFSET, p + OFFSET])


def loop(policy, observe, p0, *, steps=120, seed=0, max_move_m=0.05, sensors_of=pair):
    """Point-arm loop (default: two sensors beside the fingertip); the first declaration and
    the nose there, or (None, None)."""
    rng = np.random.default_rng(seed)
    noise = np.random.default_rng(seed + 1)
    policy.reset(p0, rng)
    p = np.asarray(p0, float).copy()
    for k in range(steps):
        sensors = sensors_of(p)
        obs = observe(float(k), sensors, noise)
        cmd = policy.act(PolicyInput(k, float(k), p.copy(), sensors, obs))
        assert isinstance(cmd, Command)
        if cmd.done:
            return cmd, sensors.mean(axis=0)
        d = cmd.world_t_target - p
        n = float(np.linalg.norm(d))
        p = p + (d if n <= max_move_m else d * (max_move_m / n))
    return None, None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradient_declares_at_the_maximum(seed):
    src = cyl(0.28, 0.6, 0.15)
    cmd, nose = loop(
        GradientPolicy(workspace=WS),
        blob_obs(src),
        cyl(0.28, -0.6, 0.15),
        seed=seed,
        sensors_of=lambda p: p[None, :].copy(),
    )
    assert cmd is not None, "never declared"
    assert np.linalg.norm(cmd.declared_position_m - src) < 0.10
    assert np.linalg.norm(nose - src) < 0.10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_beliefmap_declares_where_the_spheres_meet(seed):
    src = cyl(0.30, 0.3, 0.12)
    cmd, nose = loop(BeliefMapPolicy(workspace=WS), blob_obs(src), cyl(0.25, -0.5, 0.2), seed=seed)
    assert cmd is not None, "never declared"
    assert np.linalg.norm(cmd.declared_position_m - src) < 0.10
    assert np.linalg.norm(nose - cmd.declared_position_m) <= 0.03 + 1e-9
    assert cmd.declared_covariance_m2.shape == (3, 3)


def _stay_everywhere_table():
    g = PositionGrid.from_workspace(WS, 0.06)
    q = np.full((g.n_states, N_ACTIONS), -10.0)
    q[:, 0] = -1.0  # stay
    return g, q


def test_rl_declares_when_it_holds_a_strong_signal():
    # the table climbs (+z) to z >= 0.2 m and stays there, in a plume it left clean air for
    g, q = _stay_everywhere_table()
    low = g.centres_m[:, 2] < 0.2
    q[low, 0], q[low, 5] = -10.0, -1.0
    p0 = cyl(0.28, 0.2, 0.05)
    src = cyl(0.28, 0.2, 0.30)  # the first (baseline) actions are in clean air
    cmd, nose = loop(RlPolicy(q, g, hold_steps=5), blob_obs(src, sigma_m=0.04), p0)
    assert cmd is not None
    assert np.linalg.norm(cmd.declared_position_m - nose) < 0.06
    assert np.linalg.norm(cmd.declared_position_m - src) < 0.10


def test_rl_does_not_declare_while_moving_through_the_plume():
    g, q = _stay_everywhere_table()
    q[:, 0] = -10.0
    q[:, 5] = -1.0  # always +z: passes the plume without holding
    p0 = cyl(0.28, 0.2, 0.05)
    src = cyl(0.28, 0.2, 0.20)
    cmd, _ = loop(RlPolicy(q, g, hold_steps=5), blob_obs(src, sigma_m=0.06), p0, steps=40)
    assert cmd is None


@pytest.mark.parametrize(
    "make",
    [
        lambda: GradientPolicy(workspace=WS),
        lambda: BeliefMapPolicy(workspace=WS),
        lambda: RlPolicy(_stay_everywhere_table()[1], _stay_everywhere_table()[0]),
    ],
    ids=["gradient", "beliefmap", "rl"],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_no_declaration_on_a_flat_field(make, seed):
    cmd, _ = loop(make(), flat_obs, cyl(0.28, -0.6, 0.15), steps=120, seed=seed)
    assert cmd is None
