from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.control.active import ActiveConfig, ActiveSeeker, ellipsoid_radius_m
from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import GridBelief, GridBeliefConfig, RssiLikelihood
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.types import Landmark, LandmarkBank

MODEL = LogDistanceModel(
    a_db=-20.0, n=2.0, sigma_db=4.0, correlation_readings=4.0, near_field_m=0.05, detect_ppm=0.01
)


class _Zero:
    """A world with a source but no odour anywhere (every reading a non-detection)."""

    sources_m = np.array([[0.10, -0.30, 0.15]])

    def concentration(self, t_s, points_m):
        return np.zeros(len(points_m))


def zero_plume(seed: int) -> _Zero:
    return _Zero()


class _Blob(_Zero):
    """A smooth odour blob about a source near the arm's start."""

    sources_m = np.array([[0.05, 0.28, 0.15]])

    def concentration(self, t_s, points_m):
        d2 = ((np.asarray(points_m) - self.sources_m[0]) ** 2).sum(axis=1)
        return 2.0 * np.exp(-0.5 * d2 / 0.08**2)


def near_blob(seed: int) -> _Blob:
    return _Blob()


def _inp(k, nose, bank=None, obs=()):
    nose = np.asarray(nose, float)
    sensors = np.vstack([nose + [0, 0.015, 0], nose - [0, 0.015, 0]])
    return PolicyInput(k, float(k), nose - [0.1, 0, 0], sensors, tuple(obs), bank)


def _landmark(p, sigma_m, j=0):
    return Landmark(
        j=j,
        position_m=np.asarray(p, float),
        covariance_m2=np.eye(3) * sigma_m**2,
        source_strength=MODEL.a_db,
        n_observations=20,
    )


def _seeker(**kw):
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04), **kw)
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg)
    pol.reset(np.zeros(3), np.random.default_rng(0))
    return pol


def test_the_chosen_move_separates_two_mirror_hypotheses():
    # the source is one of two points mirrored in the plane z = 0.2; the nose is on that plane,
    # where a reading cannot tell them apart: the best action leaves the plane
    h = np.array([[0.30, 0.0, 0.30], [0.30, 0.0, 0.10]])
    belief = GridBelief(
        h, RssiLikelihood.from_model(MODEL), GridBeliefConfig(strength_offsets_db=(0.0,))
    )
    pol = ActiveSeeker("isam2", MODEL, Workspace(), ActiveConfig(lookahead_actions=(1,)), belief)
    pol.reset(np.zeros(3), np.random.default_rng(1))
    nose = np.array([0.20, 0.0, 0.20])
    cmd = pol.act(_inp(0, nose))
    assert not cmd.done and cmd.frame == "nose" and cmd.phase == "localise"
    d = np.linalg.norm(h - cmd.world_t_target, axis=1)
    assert abs(d[0] - d[1]) > 0.03  # the reading there tells the mirrors apart
    assert cmd.expected_gain is not None and cmd.expected_gain > 0
    on_plane = np.abs(pol.last_candidates[:, 2] - 0.2) < 1e-9
    assert pol.last_scores[on_plane].max() < 0.5 * pol.last_scores.max()


def test_declares_when_the_ellipsoid_fits_and_the_nose_is_at_the_landmark():
    lm = _landmark([0.30, -0.10, 0.15], sigma_m=0.01)
    assert ellipsoid_radius_m(lm.covariance_m2) < 0.10
    pol = _seeker()
    cmd = pol.act(_inp(0, lm.position_m + [0.01, 0, 0], LandmarkBank(0.0, (lm,))))
    assert cmd.done and cmd.phase == "declare"
    np.testing.assert_allclose(cmd.declared_position_m, lm.position_m)
    np.testing.assert_allclose(cmd.declared_covariance_m2, lm.covariance_m2)


def test_approaches_a_declarable_landmark_before_declaring():
    lm = _landmark([0.30, -0.10, 0.15], sigma_m=0.01)
    pol = _seeker()
    cmd = pol.act(_inp(0, [0.30, 0.10, 0.15], LandmarkBank(0.0, (lm,))))
    assert not cmd.done and cmd.phase == "approach"
    np.testing.assert_allclose(cmd.world_t_target, lm.position_m)


def test_no_declaration_when_the_ellipsoid_is_larger_than_the_success_radius():
    # sigma 4 cm: the 95 % ellipsoid's semi-axis is 11 cm, beyond the 10 cm radius
    lm = _landmark([0.30, -0.10, 0.15], sigma_m=0.04)
    assert ellipsoid_radius_m(lm.covariance_m2) > 0.10
    pol = _seeker()
    cmd = pol.act(_inp(0, lm.position_m, LandmarkBank(0.0, (lm,))))
    assert not cmd.done and cmd.phase in ("localise", "dwell", "refine")
    # the same landmark is declarable with a larger success radius
    pol = _seeker(success_radius_m=0.2)
    assert pol.act(_inp(0, lm.position_m, LandmarkBank(0.0, (lm,)))).done


def test_a_landmark_the_belief_ruled_out_is_not_declared():
    lm = _landmark([0.30, -0.10, 0.15], sigma_m=0.01)
    pol = _seeker()
    # many non-detections on the landmark's spot: the grid says the source is not there
    pol.belief.update(np.full(40, MODEL.censor_db - 3.0), np.tile(lm.position_m, (40, 1)))
    assert pol.belief.density_ratio(lm.position_m) < pol.config.min_belief_ratio
    cmd = pol.act(_inp(0, lm.position_m, LandmarkBank(0.0, (lm,))))
    assert not cmd.done


def test_config_is_validated():
    with pytest.raises(ConfigError):
        ActiveConfig(success_radius_m=0.0)
    with pytest.raises(ConfigError):
        ActiveConfig(declare_probability=1.0)
    with pytest.raises(ConfigError):
        ActiveConfig(lookahead_actions=(0,))
    assert ActiveConfig().for_model(MODEL).correlation_time_s == pytest.approx(4.0)
    assert math.isinf(ellipsoid_radius_m(np.full((3, 3), np.nan)))


@pytest.fixture(scope="module")
def short_trials():
    from oio_slam.trial import TrialSpec, run_sim_trial

    out = {}
    for plume in ("test_active:near_blob", "test_active:zero_plume"):
        records = []
        spec = TrialSpec(algo="isam2", sensor="mox", seed=3, plume=plume, time_limit_s=14.0)
        summary = run_sim_trial(spec, on_step=records.append)
        out[plume] = (summary, np.array([r.command.world_t_target for r in records]))
    return out


def test_closed_loop_path_depends_on_the_readings(short_trials):
    (s_plume, t_plume) = short_trials["test_active:near_blob"]
    (s_zero, t_zero) = short_trials["test_active:zero_plume"]
    n = min(len(t_plume), len(t_zero))
    assert n >= 10
    # the first commands agree (no reading yet); after that the readings steer the arm
    assert np.max(np.linalg.norm(t_plume[:n] - t_zero[:n], axis=1)) > 0.05
    for s in (s_plume, s_zero):
        assert s["decision_ms_p99"] is not None


def test_no_declaration_in_a_world_without_odour(short_trials):
    s, _ = short_trials["test_active:zero_plume"]
    assert not s["declared"] and s["n_landmarks"] == 0


def test_a_landmark_adds_a_near_field_shell_of_candidates():
    pol = _seeker()
    lm = _landmark([0.30, -0.10, 0.15], sigma_m=0.05)
    nose = np.array([0.30, 0.05, 0.15])
    pts, shell = pol.candidates(nose, [], lm.position_m)
    d = np.linalg.norm(pts[shell] - lm.position_m, axis=1)
    assert shell.sum() >= 30 and np.all(d <= max(pol.config.shell_radii_m) + 1e-9)
    assert not shell[0] and np.allclose(pts[0], nose)  # the dwell spot comes first
    # a reading on the shell tells the landmark more than one from the nose's spot (the RSSI
    # slope grows toward the source)
    info = pol.landmark_information(pts, lm)
    assert info[shell].max() > 2.0 * info[0]
    _, none = pol.candidates(nose, [], None)
    assert not none.any()


def test_the_grid_proposes_a_landmark_once_it_has_a_clear_mode():
    pol = _seeker()
    src = np.array([0.30, -0.10, 0.15])
    assert pol.proposal() is None  # a flat grid has no mode
    rng = np.random.default_rng(5)
    sensors = src + rng.normal(0.0, 0.10, (120, 3))
    z = MODEL.predict(np.linalg.norm(sensors - src, axis=1)) + rng.normal(0, 1.0, 120)
    pol.belief.update(z, sensors)
    prop = pol.proposal()
    assert prop is not None and prop.sigma_m <= pol.config.seed_sigma_m
    e = prop.position_m - src
    assert float(e @ np.linalg.solve(prop.covariance_m2, e)) < 11.3  # chi2(3) 99 %
    # the command carries it while the bank has no landmark, and not once it has one
    nose = src + [0.0, 0.12, 0.0]
    assert pol.act(_inp(0, nose)).propose is not None
    lm = _landmark(prop.position_m, sigma_m=0.06)
    assert pol.act(_inp(1, nose, LandmarkBank(1.0, (lm,)))).propose is None


def test_an_unreachable_candidate_is_never_chosen():
    from oio_slam.control.reach import ReachMap
    from oio_slam.kinematics import ArmModel

    arm = ArmModel.default()
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04))
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg, reach=ReachMap(arm))
    pol.reset(np.zeros(3), np.random.default_rng(0))
    q = arm.home_q_rad.copy()
    q[1:4] = [1.2, -1.2, 0.0]  # the nose near the top of its reach: many fan points beyond
    p = arm.positions(q)
    inp = PolicyInput(0, 0.0, p[0], p[1:], (), None, q)
    cmd = pol.act(inp)
    ok, _ = pol.reach.solve(pol.last_candidates)
    t = pol.travel_time_s(p[1:].mean(axis=0), pol.last_candidates, q)
    assert not ok[1:].all() and np.all(np.isinf(t[1:][~ok[1:]]))
    assert np.all(pol.last_scores[1:][~ok[1:]] == 0.0)
    chosen = int(np.argmin(np.linalg.norm(pol.last_candidates - cmd.world_t_target, axis=1)))
    assert chosen == 0 or ok[chosen]


def test_landmark_information_weighs_a_near_reading_by_its_own_sigma():
    """With a residual sigma that grows with distance, a candidate next to the landmark scores
    0.5 log(1 + g^2 u'Pu / s^2) at s = factor_sigma_at(d, trace P): more than a far one, and
    more than under the constant model, whose one sigma treats it as far-noisy."""
    import dataclasses

    hetero = dataclasses.replace(
        MODEL, sigma_db=7.0, sigma_near_db=1.2, sigma_length_m=0.12, near_field_m=0.03
    )
    constant = dataclasses.replace(hetero, sigma_near_db=0.0)
    lm = _landmark([0.05, 0.28, 0.15], 0.03)
    pts = np.array([[0.09, 0.28, 0.15], [0.35, 0.28, 0.15]])  # 4 cm and 30 cm away
    info = {}
    for name, model in (("hetero", hetero), ("constant", constant)):
        cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.06))
        info[name] = ActiveSeeker("isam2", model, Workspace(), cfg).landmark_information(pts, lm)
    h, c = info["hetero"], info["constant"]
    assert h[0] > 5.0 * h[1] > 0
    assert h[0] > 3.0 * c[0]  # near: a 1-2 dB reading, not a 7 dB one
    assert h[1] == pytest.approx(c[1], rel=0.1)  # far: about the far-field sigma
    # the formula, at the near candidate
    d = 0.04
    g = float(RssiLikelihood.from_model(hetero).slope(np.array([d]), hetero.a_db)[0])
    s = hetero.factor_sigma_at(d, float(np.trace(lm.covariance_m2)))
    assert h[0] == pytest.approx(0.5 * math.log1p(g * g * 0.03**2 / s**2), rel=1e-9)
