"""The active seeker's probe phase: settled holds about a landmark close to declarable."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oio_slam.control.active import ActiveConfig, ActiveSeeker
from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.control.probe import ProbePattern, pattern_points
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import GridBeliefConfig
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.types import Landmark, LandmarkBank, Observation

MODEL = LogDistanceModel(
    a_db=-20.0,
    n=2.0,
    sigma_db=4.0,
    correlation_readings=4.0,
    near_field_m=0.05,
    detect_ppm=0.01,
    sigma_near_db=1.0,
    sigma_length_m=0.05,
    settle_s=4.0,
)
SOURCE = np.array([0.30, -0.10, 0.15])
START = np.array([0.25, 0.05, 0.25])
ABLATIONS = Path(__file__).resolve().parents[2] / "examples" / "ablations"


def _seeker(**kw) -> ActiveSeeker:
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04), **kw)
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg)
    pol.reset(START, np.random.default_rng(0))
    return pol


def _sensors(nose) -> np.ndarray:
    nose = np.asarray(nose, float)
    return np.vstack([nose + [0, 0.015, 0], nose - [0, 0.015, 0]])


def _landmark(p, cov, j=0) -> Landmark:
    return Landmark(
        j=j,
        position_m=np.asarray(p, float),
        covariance_m2=np.asarray(cov, float),
        source_strength=MODEL.a_db,
        n_observations=20,
    )


COV = np.diag([0.05, 0.02, 0.03]) ** 2  # sigma 5 cm along x: probed, not declarable


def _inp(k, nose, bank, rng, refused=None) -> PolicyInput:
    """Action k's input: the nose at nose, one reading of the enabled sensor (k mod 2)."""
    s = _sensors(nose)
    i = k % 2
    z = float(MODEL.predict(np.linalg.norm(s[i] - SOURCE)) + rng.normal(0, 1.0))
    obs = (Observation(float(k), i, z, 0.0, 1.0, False, 0.0),)
    return PolicyInput(k, float(k), s.mean(axis=0) - [0.1, 0, 0], s, obs, bank, None, refused)


def _fly(pol, lm, n, nose=START, jitter_m=0.0, rng_seed=0):
    """n actions of an arm that reaches each nose target within one action (plus jitter_m
    of creep per action); the commands."""
    rng = np.random.default_rng(rng_seed)
    bank = LandmarkBank(1.0, (lm,))
    out = []
    for k in range(n):
        cmd = pol.act(_inp(k, nose, bank, rng))
        out.append(cmd)
        nose = np.asarray(cmd.world_t_target, float) + (jitter_m * (-1) ** k) * np.array([1, 0, 0])
    return out


def test_off_by_default_and_validated():
    assert ActiveConfig().probe is False
    for bad in ({"probe": "yes"}, {"probe": 1}):
        with pytest.raises(ConfigError, match="probe"):
            ActiveConfig(**bad)
    for bad in (
        {"start_sigma_m": 0.0},
        {"offsets_m": (0.03, -0.01)},
        {"settled_readings": 0},
        {"settled_readings": True},
        {"max_hold_s": float("nan")},
        {"clip_tolerance_m": -1.0},
        {"layout": "cube"},
        {"ring_points": 1},
        {"ring_points": 6.0},
        {"vertical": 1},
        {"include_estimate": "no"},
        {"include_estimate": False, "offsets_m": ()},
    ):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ProbePattern(**bad)


def test_the_pattern_is_the_estimate_then_the_covariance_axes_largest_first():
    lm = _landmark(SOURCE, COV)
    pts = pattern_points(ProbePattern(offsets_m=(0.03, 0.06)), lm)
    assert pts.shape == (13, 3) and np.array_equal(pts[0], SOURCE)
    axes = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]], float)  # sigma 5, 3, 2 cm
    for m, r in enumerate((0.03, 0.06)):
        for a, v in enumerate(axes):
            plus, minus = pts[1 + 6 * m + 2 * a], pts[2 + 6 * m + 2 * a]
            assert np.allclose(np.abs(plus - SOURCE), r * v)
            assert np.allclose(plus + minus, 2 * SOURCE)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x axis -> y axis
    turned = pattern_points(ProbePattern(), _landmark(SOURCE, rot @ COV @ rot.T))
    assert np.allclose(np.abs(turned[1] - SOURCE), [0.0, 0.03, 0.0])


def test_the_default_pattern_is_the_axes_layout_point_for_point():
    """Today's pattern, written out: the estimate, then +-3 cm along x, z, y (sigma 5, 3, 2 cm)."""
    assert ProbePattern().layout == "axes" and ProbePattern().n_points == 7
    lm = _landmark(SOURCE, COV)
    steps = [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1], [0, 1, 0], [0, -1, 0]]
    expected = SOURCE + 0.03 * np.array(steps, float)
    pts = pattern_points(ProbePattern(), lm)
    assert np.allclose(pts, expected, atol=1e-15)
    # the eigenvector signs are numpy's: compare the explicit layout bit for bit as well
    explicit = ProbePattern(layout="axes", ring_points=4, vertical=False, include_estimate=True)
    assert np.array_equal(pattern_points(explicit, lm), pts)
    # a covariance that is not finite: the world axes
    nan = _landmark(SOURCE, np.full((3, 3), np.nan))
    assert np.allclose(np.abs(pattern_points(ProbePattern(), nan)[1::2] - SOURCE), np.eye(3) * 0.03)


def test_the_ring_layout_circles_then_goes_above_and_below():
    lm = _landmark(SOURCE, COV)  # most uncertain along x: the ring starts along +-x
    pat = ProbePattern(layout="ring", offsets_m=(0.06, 0.09), ring_points=6)
    pts = pattern_points(pat, lm)
    assert pts.shape == (pat.n_points, 3) == (1 + 2 * 8, 3)
    assert np.array_equal(pts[0], SOURCE)
    for m, r in enumerate((0.06, 0.09)):
        block = pts[1 + 8 * m : 9 + 8 * m] - SOURCE
        ring, above, below = block[:6], block[6], block[7]
        assert np.allclose(ring[:, 2], 0.0) and np.allclose(np.linalg.norm(ring, axis=1), r)
        assert np.allclose(np.abs(ring[0]), [r, 0, 0])  # the first along the x axis
        az = np.unwrap(np.arctan2(ring[:, 1], ring[:, 0]))
        assert np.allclose(np.abs(np.diff(az)), np.pi / 3)  # in order around the circle
        assert np.allclose(np.diff(az), np.diff(az)[0])
        assert np.allclose(above, [0, 0, r]) and np.allclose(below, [0, 0, -r])
    # turned so that the most uncertain axis is y: the ring starts along y
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = pattern_points(pat, _landmark(SOURCE, rot @ COV @ rot.T))
    assert np.allclose(np.abs(turned[1] - SOURCE), [0.0, 0.06, 0.0])
    # most uncertain along z (no horizontal part): the next axis's azimuth
    tall = pattern_points(pat, _landmark(SOURCE, np.diag([0.02, 0.03, 0.05]) ** 2))
    assert np.allclose(np.abs(tall[1] - SOURCE), [0.0, 0.06, 0.0])
    flat = ProbePattern(layout="ring", offsets_m=(0.05,), ring_points=4, vertical=False)
    assert flat.n_points == 5 and pattern_points(flat, lm).shape == (5, 3)
    bare = ProbePattern(offsets_m=(0.05,), include_estimate=False)
    assert bare.n_points == 6
    assert np.allclose(
        pattern_points(bare, lm), pattern_points(ProbePattern(offsets_m=(0.05,)), lm)[1:]
    )


def test_a_ring_point_below_the_workspace_is_skipped_and_the_round_goes_on():
    ws = Workspace()
    low = np.array([0.30, -0.10, ws.z_min_m + 0.03])
    pat = ProbePattern(layout="ring", offsets_m=(0.06,), ring_points=4, max_hold_s=1.0)
    lm = _landmark(low, COV)
    pts = pattern_points(pat, lm)
    assert pts[-1][2] < ws.z_min_m - pat.clip_tolerance_m  # the point below is clipped away
    pol = _seeker(probe=True, probe_pattern=pat)
    targets = np.array([c.world_t_target for c in _fly(pol, lm, pat.n_points + 1)])
    assert np.allclose(targets[: pat.n_points - 1], pts[:-1])  # in order, the last skipped
    assert np.allclose(targets[pat.n_points - 1], pts[0])  # and a new round
    assert pol._probe.n_skipped == 1


def test_a_hold_lasts_until_both_sensors_have_a_settled_reading():
    pol = _seeker(probe=True)
    lm = _landmark(SOURCE, COV)
    assert not pol.declarable(lm)
    cmds = _fly(pol, lm, 16)
    assert all(c.phase == "probe" for c in cmds) and pol.phase == "probe"
    targets = np.array([c.world_t_target for c in cmds])
    pts = pattern_points(pol.config.probe_pattern, lm)
    # the arm is at the estimate from action 1 on; a reading of action k-1 (arriving at k) is
    # settled once the sensor has held still settle_s = 4 s when that action began: k >= 6.
    # The sensors alternate (sensor k mod 2), so sensor 0 settles at k = 6, sensor 1 at 7, and
    # the probe moves on at action 7; the next hold (arrival at 8) ends at 14
    assert np.allclose(targets[:7], pts[0])
    assert np.allclose(targets[7:14], pts[1])
    assert np.allclose(targets[14:], pts[2])
    assert pol._probe.n_holds == pol._probe.n_settled_holds == 2
    # twice the settled readings per sensor: twice as long a hold
    two = _seeker(probe=True, probe_pattern=ProbePattern(settled_readings=2))
    t2 = np.array([c.world_t_target for c in _fly(two, lm, 12)])
    assert np.allclose(t2[:9], pts[0]) and np.allclose(t2[9:], pts[1])


def test_a_creeping_arm_is_left_after_max_hold():
    pol = _seeker(probe=True, probe_pattern=ProbePattern(max_hold_s=5.0))
    lm = _landmark(SOURCE, COV)
    cmds = _fly(pol, lm, 12, jitter_m=0.006)  # 6 mm of creep each action: never settled
    targets = np.array([c.world_t_target for c in cmds])
    pts = pattern_points(pol.config.probe_pattern, lm)
    assert np.allclose(targets[:5], pts[0]) and np.allclose(targets[5:10], pts[1])
    assert pol._probe.n_holds == 2 and pol._probe.n_settled_holds == 0


def test_points_out_of_the_workspace_or_refused_are_skipped():
    ws = Workspace()
    # the landmark 1.5 cm above the workspace floor, most uncertain in z: centre - 3 cm z is
    # clipped by 1.5 cm (more than the 1 cm tolerance)
    low = np.array([0.30, -0.10, ws.z_min_m + 0.015])
    lm = _landmark(low, np.diag([0.02, 0.03, 0.05]) ** 2)
    pol = _seeker(probe=True, probe_pattern=ProbePattern(max_hold_s=1.0))
    pts = pattern_points(pol.config.probe_pattern, lm)
    assert pts[2][2] < ws.z_min_m
    targets = np.array([c.world_t_target for c in _fly(pol, lm, 8)])
    assert np.allclose(targets[0], pts[0]) and np.allclose(targets[1], pts[1])
    assert np.allclose(targets[2], pts[3])  # pts[2] skipped
    assert not np.any(np.all(np.isclose(targets, pts[2]), axis=1))
    assert pol._probe.n_skipped >= 1
    # a refused point is not chosen while the refusal is remembered
    ref = _seeker(probe=True, probe_pattern=ProbePattern(max_hold_s=1.0), refusal_radius_m=0.02)
    rng = np.random.default_rng(0)
    bank = LandmarkBank(1.0, (_landmark(SOURCE, COV),))
    centre = pattern_points(ref.config.probe_pattern, bank.landmarks[0])
    first = ref.act(_inp(0, START, bank, rng, refused=centre[1]))
    assert np.allclose(first.world_t_target, centre[0])
    second = ref.act(_inp(1, first.world_t_target, bank, rng))
    assert np.allclose(second.world_t_target, centre[2])  # centre[1] was refused


def test_points_the_reach_map_rules_out_are_skipped():
    from oio_slam.control.reach import ReachMap
    from oio_slam.kinematics import ArmModel

    arm = ArmModel.default()
    reach = ReachMap(arm)
    cfg = ActiveConfig(
        belief=GridBeliefConfig(resolution_m=0.04),
        probe=True,
        probe_pattern=ProbePattern(max_hold_s=1.0, offsets_m=(0.03,)),
    )
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg, reach=reach)
    pol.reset(START, np.random.default_rng(0))
    # a landmark whose probe point 3 cm toward the base the arm cannot reach (the workspace
    # allows it: the SO-101 does not fold in that close at this height); search a line
    # inward for the first unreachable point
    line = np.column_stack([np.linspace(0.30, 0.12, 181), np.zeros(181), np.full(181, 0.2)])
    ok, _ = reach.solve(line)
    assert ok[0] and not ok.all()
    out = line[np.argmin(ok)]
    lm = _landmark(out + [0.03, 0, 0], np.diag([0.05, 0.02, 0.03]) ** 2)
    pts = pattern_points(cfg.probe_pattern, lm)
    ok_pts, _ = reach.solve(pts)
    assert ok_pts[0] and ok_pts[1:3].sum() == 1  # +-x: one of the two is out of reach
    bad = 1 if not ok_pts[1] else 2
    bank = LandmarkBank(1.0, (lm,))
    q = arm.home_q_rad
    nose, targets = START, []
    for k in range(pts.shape[0]):
        s = _sensors(nose)
        cmd = pol.act(PolicyInput(k, float(k), s.mean(axis=0), s, (), bank, q, None))
        assert cmd.phase == "probe"
        nose = cmd.world_t_target
        targets.append(nose)
    targets = np.array(targets)
    visited = [i for i in range(len(pts)) if np.any(np.all(np.isclose(targets, pts[i]), axis=1))]
    assert bad not in visited and visited == [i for i in range(len(pts)) if ok_pts[i]]
    assert pol._probe.n_skipped >= 1


def test_the_next_point_is_taken_about_the_new_estimate():
    pol = _seeker(probe=True)
    lm = _landmark(SOURCE, COV)
    rng = np.random.default_rng(0)
    nose = START
    for k in range(8):
        cmd = pol.act(_inp(k, nose, LandmarkBank(1.0, (lm,)), rng))
        nose = cmd.world_t_target
        if k == 3:  # the estimate moves during the hold: the held target does not
            lm = replace(lm, position_m=SOURCE + [0.0, 0.02, 0.01])
        if k < 7:
            assert np.allclose(nose, SOURCE)
    assert np.allclose(nose, SOURCE + [0.0, 0.02, 0.01] + [0.03, 0.0, 0.0]) or np.allclose(
        nose, SOURCE + [0.0, 0.02, 0.01] - [0.03, 0.0, 0.0]
    )


def test_without_a_probed_landmark_the_seeker_moves_as_with_the_probe_off():
    """A landmark too uncertain to probe, or none: the same commands and belief, bit for bit."""
    on, off = _seeker(probe=True), _seeker()
    wide = _landmark(SOURCE, np.eye(3) * 0.15**2)
    for bank_lm in (None, wide):
        rng_on, rng_off = np.random.default_rng(3), np.random.default_rng(3)
        nose = START
        for k in range(6):
            bank = None if bank_lm is None else LandmarkBank(1.0, (bank_lm,))
            a = on.act(_inp(k, nose, bank, rng_on))
            b = off.act(_inp(k, nose, bank, rng_off))
            assert a.phase == b.phase != "probe"
            assert np.array_equal(a.world_t_target, b.world_t_target)
            assert a.expected_gain == b.expected_gain
            nose = 0.5 * (nose + a.world_t_target)
    assert np.array_equal(on.belief.joint(), off.belief.joint())


def test_a_declarable_landmark_is_approached_not_probed():
    pol = _seeker(probe=True)
    tight = _landmark(SOURCE, np.eye(3) * 0.01**2)
    cmds = _fly(pol, tight, 3)
    assert [c.phase for c in cmds] == ["approach", "declare", "declare"]
    assert cmds[1].done


def test_a_new_best_landmark_restarts_the_pattern():
    pol = _seeker(probe=True, probe_pattern=ProbePattern(max_hold_s=1.0))
    a = _landmark(SOURCE, COV, j=0)
    b = _landmark(SOURCE + [0.05, 0.0, 0.0], COV, j=1)
    rng = np.random.default_rng(0)
    first = pol.act(_inp(0, START, LandmarkBank(1.0, (a,)), rng))
    second = pol.act(_inp(1, first.world_t_target, LandmarkBank(1.0, (a,)), rng))
    assert np.allclose(second.world_t_target, pattern_points(pol.config.probe_pattern, a)[1])
    third = pol.act(_inp(2, second.world_t_target, LandmarkBank(1.0, (b,)), rng))
    assert np.allclose(third.world_t_target, b.position_m)  # the new landmark's estimate first


def test_the_example_probe_config_reaches_the_seeker():
    from oio_slam.app.pipeline import load_trial_config, make_policy
    from oio_slam.kinematics import ArmModel

    config = load_trial_config(ABLATIONS / "probe.toml", algo="isam2")
    assert set(config.policy) == {"probe", "probe_pattern"}
    pol = make_policy(config.trial, ArmModel.default(), MODEL, overrides=config.policy)
    assert isinstance(pol, ActiveSeeker) and pol.config.probe is True
    default = make_policy(config.trial, ArmModel.default(), MODEL)
    assert pol.config.probe_pattern == default.config.probe_pattern  # the file states defaults
    assert replace(pol.config, probe=False) == default.config


def test_a_recorded_ring_probe_holds_at_its_points_and_is_timed(tmp_path, capsys):
    """scripts/probe_diagnostics.py record with a ring pattern about a point 10 cm from the
    source (the grid's veto off, min_belief_ratio 0): every command is a probe command, at the
    centre or a ring point about it, and probe_timing finds the holds in the log's
    command notes."""
    import json
    import runpy

    toml = tmp_path / "ring.toml"
    toml.write_text(
        "[trial]\ntime_limit_s = 36.0\n[policy]\nprobe = true\nmin_belief_ratio = 0.0\n"
        "[policy.probe_pattern]\n"
        'layout = "ring"\noffsets_m = [0.09]\n[nose]\nread_mode = "all"\n'
    )
    script = runpy.run_path(str(ABLATIONS.parents[1] / "scripts" / "probe_diagnostics.py"))
    log, out = tmp_path / "ring_s0.mcap", tmp_path / "ring_s0.json"
    argv = ["record", "--config", str(toml), "--seed", "0", "--offset", "0.10"]
    script["main"]([*argv, "--algo", "ekf", "--log", str(log), "--json", str(out)])
    assert json.loads(out.read_text())["n_steps"] >= 30
    from oio_slam.io.log.reader import TrialLogReader

    with TrialLogReader(log) as r:
        cmds = r.commands()
        src = np.asarray(r.truth.sources_m, float)[0]
    assert cmds and all(c.phase == "probe" for c in cmds)
    targets = np.array([c.world_t_target for c in cmds])
    centre = (
        targets[0]
        - pattern_points(
            ProbePattern(layout="ring", offsets_m=(0.09,)),
            _landmark(np.zeros(3), np.eye(3)),
        )[int(cmds[0].note.split("point ")[1].split(":")[0])]
    )
    assert np.isclose(np.linalg.norm((centre - src)[:2]), 0.10) and np.isclose(centre[2], src[2])
    d = np.linalg.norm(targets - centre, axis=1)
    assert np.all(np.isclose(d, 0.0) | np.isclose(d, 0.09))  # the estimate or a ring point
    timing = script["probe_timing"](str(log))
    assert timing["n_probe_actions"] == len(cmds)
    assert timing["n_holds"] >= 2 and timing["hold_s"] > 4.0  # settle_s and the travel
    assert timing["first_hold_end_s"] > 10.0  # the move from the start pose
    assert 2 <= timing["n_points"] <= timing["n_holds"]
    assert script["_group"]("ring9_all_off0.1_s12") == "ring9_all_off0.1"
    assert script["_group"]("nosuffix") == "nosuffix"


def test_the_ring_example_config_reaches_the_seeker():
    from oio_slam.app.pipeline import load_trial_config, make_policy
    from oio_slam.kinematics import ArmModel

    config = load_trial_config(ABLATIONS / "probe-ring.toml", algo="isam2")
    assert set(config.policy) == {"probe", "probe_pattern"}
    assert dict(config.nose) == {"read_mode": "all"}
    pol = make_policy(config.trial, ArmModel.default(), MODEL, overrides=config.policy)
    pat = pol.config.probe_pattern
    assert pol.config.probe is True and pat.layout == "ring" and pat.offsets_m == (0.06,)
    assert pat.n_points == 9
    default = make_policy(config.trial, ArmModel.default(), MODEL).config.probe_pattern
    assert replace(pat, layout="axes", offsets_m=(0.03,)) == default  # the rest as default
