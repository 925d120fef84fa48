from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.control.seeker import LandmarkSeeker, SeekerConfig, information_gain
from oio_slam.models.rssi import RssiModel
from oio_slam.types import Landmark, LandmarkBank


def _inp(k, nose, bank=None):
    nose = np.asarray(nose, float)
    return PolicyInput(
        k,
        float(k),
        nose - [0.1, 0, 0],
        np.vstack([nose + [0, 0.015, 0], nose - [0, 0.015, 0]]),
        (),
        bank,
    )


def test_information_gain_prefers_close_readings_across_the_long_axis():
    lm = np.array([0.3, 0.0, 0.1])
    cov = np.diag([0.04, 0.0004, 0.0004])  # long axis along x
    kw = dict(model=RssiModel(n=1.5, sigma_db=3.0))
    along = information_gain(lm - [0.1, 0, 0], lm, cov, **kw)
    across = information_gain(lm - [0, 0.1, 0], lm, cov, **kw)
    assert along > across  # a range reading along the long axis constrains it
    near = information_gain(lm - [0.05, 0, 0], lm, cov, **kw)
    far = information_gain(lm - [0.3, 0, 0], lm, cov, **kw)
    assert near > far > 0
    assert math.isfinite(information_gain(lm, lm, cov, **kw))  # epsilon at the source itself


def test_information_gain_uses_the_sigma_of_a_reading_at_the_candidate():
    lm = np.array([0.3, 0.0, 0.1])
    cov = np.eye(3) * 0.03**2
    hetero = RssiModel(n=1.5, sigma_db=7.0, sigma_near_db=1.2, sigma_length_m=0.12)
    constant = RssiModel(n=1.5, sigma_db=7.0)
    near, far = lm - [0.04, 0, 0], lm - [0.3, 0, 0]
    gh = [information_gain(p, lm, cov, model=hetero) for p in (near, far)]
    gc = [information_gain(p, lm, cov, model=constant) for p in (near, far)]
    assert gh[0] > 2.0 * gc[0]  # near: the few-dB sigma of a reading there
    assert gh[1] == pytest.approx(gc[1], rel=0.1)  # far: about the far-field sigma
    s = hetero.sigma_at(math.sqrt(0.04**2 + 3 * 0.03**2))
    g = hetero.slope(0.04)
    assert gh[0] == pytest.approx(0.5 * math.log1p(g * g * 0.03**2 / s**2), rel=1e-12)


def test_explores_toward_the_far_pan_limit_then_back():
    ws = Workspace()
    pol = LandmarkSeeker(workspace=ws)
    start = np.array([-0.1, 0.35, 0.2])
    pol.reset(start, np.random.default_rng(0))
    cmd = pol.act(_inp(0, start))
    assert cmd.frame == "nose" and not cmd.done and pol.phase == "explore"
    az0, az1 = (
        math.atan2(start[1], start[0]),
        math.atan2(cmd.world_t_target[1], cmd.world_t_target[0]),
    )
    assert az1 < az0  # from the +azimuth limit toward the other one
    at_end = np.array(
        [0.3 * math.cos(ws.azimuth_min_rad), 0.3 * math.sin(ws.azimuth_min_rad), 0.14]
    )
    cmd = pol.act(_inp(30, at_end))
    assert math.atan2(cmd.world_t_target[1], cmd.world_t_target[0]) > ws.azimuth_min_rad + 0.1


def test_approaches_a_credible_landmark_and_declares_it_found():
    pol = LandmarkSeeker(config=SeekerConfig())
    pol.reset(np.array([-0.1, 0.35, 0.2]), np.random.default_rng(0))
    lm = Landmark(0, np.array([0.2, -0.2, 0.15]), np.eye(3) * 0.05**2, -20.0, 10)
    bank = LandmarkBank(1.0, (lm,))
    nose = np.array([0.3, 0.1, 0.15])
    cmd = pol.act(_inp(5, nose, bank))
    assert pol.phase == "approach" and not cmd.done
    step = np.linalg.norm(cmd.world_t_target - nose)
    assert step <= SeekerConfig().step_m + 1e-9
    assert np.linalg.norm(cmd.world_t_target - lm.position_m) < np.linalg.norm(nose - lm.position_m)
    tight = Landmark(0, lm.position_m, np.eye(3) * 0.02**2, -20.0, 30)
    cmd = pol.act(_inp(9, lm.position_m + [0.01, 0, 0], LandmarkBank(2.0, (tight,))))
    assert cmd.done and pol.phase == "found"
    # hysteresis: once engaged, a swing of the same landmark's sigma up to the exit level
    # keeps the approach; above it, exploring resumes, and re-engaging needs approach_sigma_m
    swing = Landmark(0, lm.position_m, np.eye(3) * 0.35**2, -20.0, 30)
    pol.act(_inp(10, nose, LandmarkBank(3.0, (swing,))))
    assert pol.phase == "approach"
    loose = Landmark(0, lm.position_m, np.eye(3) * 0.6**2, -20.0, 30)
    pol.act(_inp(11, nose, LandmarkBank(4.0, (loose,))))
    assert pol.phase == "explore"  # an uncertain bank sends it back to exploring
    pol.act(_inp(12, nose, LandmarkBank(5.0, (swing,))))
    assert pol.phase == "explore"


def test_a_landmark_whose_predicted_signal_is_absent_on_arrival_is_refuted():
    from oio_slam.types import Observation

    cfg = SeekerConfig()
    pol = LandmarkSeeker(config=cfg)
    pol.reset(np.array([-0.1, 0.35, 0.2]), np.random.default_rng(0))
    lm = Landmark(0, np.array([0.2, -0.2, 0.15]), np.eye(3) * 0.03**2, -10.0, 30)
    bank = LandmarkBank(1.0, (lm,))
    at = lm.position_m + [0.01, 0.0, 0.0]
    quiet = (Observation(0.0, 0, -40.0, 1.0, 0.5, False, 0.0),)  # 20+ dB below the prediction
    for k in range(cfg.refute_after_steps):
        inp = _inp(10 + k, at, bank)
        inp = PolicyInput(inp.k, inp.t_s, inp.world_t_ee, inp.world_t_sensors, quiet, bank)
        cmd = pol.act(inp)
    assert pol.phase == "explore" and not cmd.done
    # a loud reading at the estimate would have kept it
    pol2 = LandmarkSeeker(config=cfg)
    pol2.reset(np.array([-0.1, 0.35, 0.2]), np.random.default_rng(0))
    loud = (Observation(0.0, 0, 5.0, 0.02, 0.01, True, 10.0),)
    for k in range(cfg.refute_after_steps):
        inp = _inp(10 + k, at, bank)
        cmd = pol2.act(PolicyInput(inp.k, inp.t_s, inp.world_t_ee, inp.world_t_sensors, loud, bank))
    assert pol2.phase == "found" and cmd.done


def test_refine_probes_around_the_landmark_instead_of_dwelling_on_it():
    """At a landmark that is not yet tight, readings from one spot cannot separate range from
    source strength: the nose is sent to probe points around it, a new one once it arrives."""
    cfg = SeekerConfig()
    pol = LandmarkSeeker(config=cfg)
    pol.reset(np.array([-0.1, 0.35, 0.2]), np.random.default_rng(0))
    lm = Landmark(0, np.array([0.25, 0.0, 0.15]), np.diag([0.08**2, 0.03**2, 0.03**2]), -20.0, 30)
    bank = LandmarkBank(1.0, (lm,))
    nose = lm.position_m + [0.01, 0, 0]
    probes = []
    for k in range(6):
        cmd = pol.act(_inp(k, nose, bank))
        assert pol.phase == "refine" and not cmd.done
        r = np.linalg.norm(cmd.world_t_target - lm.position_m)
        assert cfg.probe_min_m - 1e-9 <= r <= cfg.probe_max_m + 1e-9
        # until the nose gets there, the probe stays the same
        assert np.allclose(pol.act(_inp(k, nose, bank)).world_t_target, cmd.world_t_target)
        probes.append(cmd.world_t_target)
        nose = cmd.world_t_target.copy()  # arrived
    assert all(
        np.linalg.norm(a - b) > 0.02 for a, b in zip(probes, probes[1:], strict=False)
    )  # never the same spot twice running
    # the first probe goes along the landmark's long axis (x), where a reading informs most
    first = probes[0] - lm.position_m
    assert abs(first[0]) > max(abs(first[1]), abs(first[2]))


def test_an_unreachable_probe_is_replaced():
    """If the arm cannot get to a probe (IK limit, workspace edge), the seeker picks another
    after probe_max_steps actions instead of commanding it until the loop's stall timeout."""
    cfg = SeekerConfig(probe_max_steps=3)
    pol = LandmarkSeeker(config=cfg)
    pol.reset(np.array([-0.1, 0.35, 0.2]), np.random.default_rng(0))
    lm = Landmark(0, np.array([0.25, 0.0, 0.15]), np.eye(3) * 0.06**2, -20.0, 30)
    bank = LandmarkBank(1.0, (lm,))
    nose = lm.position_m + [0.01, 0, 0]  # the arm never moves
    first = pol.act(_inp(0, nose, bank)).world_t_target
    same = [np.allclose(pol.act(_inp(k, nose, bank)).world_t_target, first) for k in range(1, 4)]
    assert all(same)
    nxt = pol.act(_inp(4, nose, bank)).world_t_target
    assert pol.phase == "refine" and np.linalg.norm(nxt - first) > 0.02
