"""The active seeker's receding-horizon exploration (ActiveConfig.horizon): far waypoints over
the reachable workspace, each candidate scored over the readings on its way, commitment to a
waypoint."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.control.active import ActiveConfig, ActiveSeeker
from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.control.reach import ReachMap, rest_to_rest_time_s
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import GridBeliefConfig
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.kinematics import ArmModel

MODEL = LogDistanceModel(
    a_db=-20.0, n=2.0, sigma_db=4.0, correlation_readings=4.0, near_field_m=0.05, detect_ppm=0.01
)
START_PAN_RAD = -1.91986  # the scenarios' start: shoulder_pan at its lower limit


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


@pytest.fixture(scope="module")
def reach(arm) -> ReachMap:
    return ReachMap(arm)


def _seeker(reach, seed=0, **kw) -> ActiveSeeker:
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04), **kw)
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg, reach=reach)
    pol.reset(np.zeros(3), np.random.default_rng(seed))
    return pol


def _start(arm) -> np.ndarray:
    q = arm.home_q_rad.copy()
    q[0] = START_PAN_RAD
    return q


def _inp(arm, k, q) -> PolicyInput:
    p = arm.positions(q)
    return PolicyInput(k, float(k), p[0], p[1:], (), None, q)


def _rule_out_around(pol, centre_m, radius_m, rng):
    """Non-detections all about centre_m: the grid learns the source is not near there."""
    pts = centre_m + rng.uniform(-radius_m, radius_m, (200, 3))
    pol.belief.update(np.full(len(pts), MODEL.censor_db - 3.0), pts)


def test_on_a_flat_belief_the_move_heads_for_unexplored_reachable_space(arm, reach):
    q = _start(arm)
    nose = arm.positions(q)[1:].mean(axis=0)
    pol = _seeker(reach, horizon=True)
    _rule_out_around(pol, nose, 0.12, np.random.default_rng(2))
    target = np.asarray(pol.act(_inp(arm, 0, q)).world_t_target)
    # a far waypoint, reachable, committed to, in space the readings have not ruled out
    assert np.linalg.norm(target - nose) > 3 * pol.config.step_m
    assert reach.solve(target[None, :])[0][0]
    assert np.min(np.linalg.norm(pol.waypoints - target, axis=1)) < 1e-9
    assert pol.belief.mass_within(target, 0.10) > 5.0 * pol.belief.mass_within(nose, 0.10)
    # and its path scores above every one- to three-action move of the fan
    fan = np.linalg.norm(pol.last_candidates - nose, axis=1) <= 3 * pol.config.step_m + 1e-9
    assert pol.last_scores.max() > pol.last_scores[fan].max()


def test_the_waypoints_cover_the_reachable_workspace_uniformly(reach):
    pol = _seeker(reach, horizon=True)
    w = pol.waypoints
    ok, _ = reach.solve(w)
    assert len(w) >= 30 and ok.all()
    az = np.arctan2(w[:, 1], w[:, 0])
    ws = pol.workspace
    # every azimuth slice of the lattice holds waypoints, from one pan limit to the other
    n_az = pol.config.waypoint_grid[0]
    edges = np.linspace(ws.azimuth_min_rad, ws.azimuth_max_rad, n_az + 1)
    assert np.all(np.histogram(az, edges)[0] > 0)
    assert len(_seeker(reach).waypoints) == 0  # off: no waypoints


def test_the_plan_respects_the_arms_limits(arm, reach):
    q = _start(arm)
    nose = arm.positions(q)[1:].mean(axis=0)
    pol = _seeker(reach, horizon=True)
    _rule_out_around(pol, nose, 0.12, np.random.default_rng(2))
    target = np.asarray(pol.act(_inp(arm, 0, q)).world_t_target)
    ok, q_to = reach.solve(target[None, :])
    assert ok[0]
    c = pol.config
    t = float(pol.travel_time_s(nose, np.vstack([nose, target]), q)[1])
    # timed by the jerk-limited joint move (never faster than the velocity limit alone)
    lim = reach.limits
    t_move = float(rest_to_rest_time_s(q_to[0] - q, lim))
    assert t_move <= t + c.arrival_slack_s + 1e-9
    assert t >= float(np.max(np.abs(q_to[0] - q))) / lim.v_rad_s - c.arrival_slack_s
    # one reading per sensing action on the way (thinned readings stand for their share)
    paths = pol.paths(nose, np.vstack([nose, target]), np.array([c.sensing_period_s, t]))
    n = int(round(t / c.sensing_period_s))
    assert paths.weight[1].sum() == pytest.approx(n)
    assert paths.valid[1].sum() == min(n, c.path_readings_max)
    np.testing.assert_allclose(paths.points_m[1][paths.valid[1]][-1], target)
    # the azimuth advances no faster than the base yaw can turn between readings
    pts = np.vstack([nose, paths.points_m[1][paths.valid[1]]])
    az = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
    dt = np.diff(np.concatenate([[0.0], paths.ahead_s[1][paths.valid[1]]]))
    assert np.all(np.abs(np.diff(az)) <= lim.v_rad_s * dt * 1.05 + 1e-9)


def test_the_committed_waypoint_is_kept_until_something_beats_it_by_the_margin(arm, reach):
    q = _start(arm)
    nose = arm.positions(q)[1:].mean(axis=0)
    pol = _seeker(reach, horizon=True)
    _rule_out_around(pol, nose, 0.12, np.random.default_rng(2))
    first = np.asarray(pol.act(_inp(arm, 0, q)).world_t_target)
    again = np.asarray(pol.act(_inp(arm, 1, q)).world_t_target)
    np.testing.assert_allclose(again, first)
    # with no margin the plan holds only while it is the best: the choice is the argmax
    greedy = _seeker(reach, horizon=True, switch_margin=0.0)
    _rule_out_around(greedy, nose, 0.12, np.random.default_rng(2))
    greedy.act(_inp(arm, 0, q))
    cmd = greedy.act(_inp(arm, 1, q))
    best = greedy.last_candidates[int(np.argmax(greedy.last_scores))]
    np.testing.assert_allclose(cmd.world_t_target, best)


def test_a_seed_reproduces_the_horizon_decisions(arm, reach):
    q = _start(arm)
    runs = []
    for _ in range(2):
        pol = _seeker(reach, seed=11, horizon=True)
        out = []
        target = arm.positions(q)[1:].mean(axis=0)
        for k in range(4):
            if k:  # a few readings between actions, the same in both runs
                pts = target + np.array([[0.0, 0.0, 0.0], [0.02, 0, 0]])
                pol.belief.update(np.array([MODEL.censor_db + 4.0, MODEL.censor_db - 1.0]), pts)
            target = np.asarray(pol.act(_inp(arm, k, q)).world_t_target)
            out.append((target, pol.last_scores.copy()))
        runs.append(out)
    for (ta, sa), (tb, sb) in zip(*runs, strict=True):
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(sa, sb)


@pytest.mark.parametrize(
    "field, value",
    [
        ("horizon", 1),
        ("waypoint_grid", (4, 0, 2)),
        ("waypoint_grid", (4, 2)),
        ("path_readings_max", 0),
        ("found_samples", 4),
        ("switch_margin", -0.1),
        ("switch_margin", math.nan),
        ("commit_max_actions", 0),
    ],
)
def test_horizon_config_is_validated(field, value):
    with pytest.raises(ConfigError):
        ActiveConfig(**{field: value})
