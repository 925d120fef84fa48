"""The active seeker's fast scoring (component-wise distances, the sample-major outcome
gather, the belief's cached marginals) against the plain formulas in scoring_reference.py:
the same numbers bit for bit, and the same actions in a seeded closed loop; and
ActiveSeeker.last_decision, what the recording draws of each action."""

from __future__ import annotations

import numpy as np
import pytest
import scoring_reference

from oio_slam.control.active import (
    DECISION_BELIEF_CELLS,
    DECISION_BELIEF_MASS,
    ActiveConfig,
    ActiveSeeker,
)
from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import GridBelief, GridBeliefConfig, pairwise_distances
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.types import Landmark, LandmarkBank, Observation

MODEL = LogDistanceModel(
    a_db=-20.0, n=2.0, sigma_db=4.0, correlation_readings=4.0, near_field_m=0.05, detect_ppm=0.01
)
SOURCE = np.array([0.28, -0.12, 0.14])
START = np.array([0.20, 0.20, 0.20])
OFFSETS = np.array([[0.0, 0.015, 0.0], [0.0, -0.015, 0.0]])


def test_pairwise_distances_are_numpys_norm_bit_for_bit():
    rng = np.random.default_rng(11)
    for p, m in ((1, 4000), (97, 128), (60, 60), (3, 1)):
        a, b = rng.normal(0.0, 0.3, (p, 3)), rng.normal(0.0, 0.3, (m, 3))
        ref = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
        assert np.array_equal(pairwise_distances(a, b), ref)
        assert np.array_equal(pairwise_distances(a[0], b)[0], np.linalg.norm(b - a[0], axis=1))


def _readings(rng, sensors):
    """One reading per sensor (S, 3) [m] of a source at SOURCE, some of them non-detections."""
    d = np.linalg.norm(sensors - SOURCE, axis=1)
    return np.asarray(MODEL.predict(d), float) + rng.normal(0.0, 4.0, len(d))


@pytest.mark.parametrize("residuals", ["inflated", "ar1"])
def test_belief_queries_match_the_plain_formulas(residuals):
    cfg = GridBeliefConfig(resolution_m=0.04, residuals=residuals, ar1_chain="nose")
    fast = GridBelief.for_workspace(Workspace(), MODEL, cfg)
    rng = np.random.default_rng(4)
    sensors = SOURCE + rng.normal(0.0, 0.12, (30, 3)) * rng.choice([1.0, 4.0], (30, 1))
    z = _readings(rng, sensors)
    assert np.any(z <= MODEL.censor_db) and np.any(z > MODEL.censor_db)
    # the independent readings' log-likelihood, the fast and the plain way
    ll = fast.log_likelihood(z, sensors)
    assert np.array_equal(ll, scoring_reference.log_likelihood(fast, z, sensors))
    fast.update(z, sensors)
    plain = fast.fresh()
    plain._log_post = fast._log_post.copy()
    pts = SOURCE + rng.normal(0.0, 0.1, (80, 3))
    ci = fast.sample(np.random.default_rng(2))
    info, here = fast.sensing_value(pts, 0.1, np.random.default_rng(0), ci)
    ref_info, ref_here = scoring_reference.sensing_value(
        plain, pts, 0.1, np.random.default_rng(0), ci
    )
    assert np.array_equal(info, ref_info) and np.array_equal(here, ref_here)
    assert np.array_equal(fast.weights(), scoring_reference.weights(plain))
    assert np.array_equal(fast.peak(), scoring_reference.peak(plain))
    assert np.array_equal(fast.mean(), scoring_reference.mean(plain))
    assert np.array_equal(fast.covariance(), scoring_reference.covariance(plain))
    assert np.array_equal(fast.strength_weights(), scoring_reference.strength_weights(plain))
    assert fast.entropy() == scoring_reference.entropy(plain)
    for p in pts[:5]:
        assert fast.mass_within(p, 0.1) == scoring_reference.mass_within(plain, p, 0.1)
        assert fast.density_ratio(p) == scoring_reference.density_ratio(plain, p)
    # the caches follow the next update
    before = fast.entropy()
    fast.update(z[:3], sensors[:3])
    plain._log_post = fast._log_post.copy()
    plain._joint = None
    assert fast.entropy() != before
    assert fast.entropy() == scoring_reference.entropy(plain)
    assert np.array_equal(fast.mean(), scoring_reference.mean(plain))


def _obs(k: int, z: np.ndarray) -> tuple[Observation, ...]:
    return tuple(Observation(float(k), i, float(r), 0.1, 0.05, False, 0.0) for i, r in enumerate(z))


def _closed_loop(seed: int, config: ActiveConfig, n: int = 36):
    """Up to n actions of the seeker in a simulated world (the nose goes where it is sent,
    readings of a source at SOURCE): from a third of them on the bank holds a landmark from
    the grid's moments, from two thirds on a declarable one at the source; one target is
    refused. Returns the commands, the seeker's last_decision after each and the seeker."""
    rng = np.random.default_rng(seed)
    pol = ActiveSeeker("isam2", MODEL, Workspace(), config)
    pol.reset(START, np.random.default_rng(seed))
    nose, refused, out, decisions = START.copy(), None, [], []
    for k in range(n):
        sensors = nose + OFFSETS
        bank = None
        if k >= 2 * n // 3:  # a landmark at the source, declarable: approach, then declare
            lm = Landmark(1, SOURCE + 0.01, np.eye(3) * 1e-4, MODEL.a_db, k)
            bank = LandmarkBank(float(k), (lm,))
        elif k >= n // 3:  # a landmark from the grid's moments: refinement shells
            b = pol.belief
            lm = Landmark(0, b.mean(), b.covariance() + np.eye(3) * 1e-4, MODEL.a_db, k)
            bank = LandmarkBank(float(k), (lm,))
        inp = PolicyInput(
            k, float(k), nose, sensors, _obs(k, _readings(rng, sensors)), bank, None, refused
        )
        cmd = pol.act(inp)
        out.append(cmd)
        decisions.append(pol.last_decision)
        if cmd.done:
            break
        refused = cmd.world_t_target.copy() if k == n // 2 else None
        if refused is None:
            nose = np.asarray(cmd.world_t_target, float)
    return out, decisions, pol


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_fast_scoring_takes_the_same_actions(seed, monkeypatch):
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04))
    fast, _, _ = _closed_loop(seed, cfg)
    with monkeypatch.context() as m:
        scoring_reference.install(m)
        plain, _, _ = _closed_loop(seed, cfg)
    phases = {c.phase for c in fast}
    assert {"localise", "approach"} <= phases
    for a, b in zip(fast, plain, strict=True):
        assert np.array_equal(a.world_t_target, b.world_t_target)
        assert (a.phase, a.expected_gain, a.done) == (b.phase, b.expected_gain, b.done)


def test_last_decision_is_what_the_action_weighed():
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04))
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg)
    pol.reset(START, np.random.default_rng(0))
    assert pol.last_decision is None  # before the first action
    cmds, decisions, pol = _closed_loop(3, cfg, n=12)
    assert {c.phase for c in cmds} >= {"localise", "approach"}
    for k, (cmd, d) in enumerate(zip(cmds, decisions, strict=True)):
        assert d is not None and d.k == k and d.t_s == float(k)
        assert d.phase == cmd.phase and d.expected_gain == cmd.expected_gain
        assert np.array_equal(d.target_m, cmd.world_t_target)
        if cmd.phase in ("approach", "declare"):  # not chosen among candidates
            assert d.chosen_index is None and d.candidates_m.shape == (0, 3)
            continue
        assert d.candidates_m.shape == (len(d.scores), 3) and len(d.scores) > 20
        assert np.array_equal(d.candidates_m[d.chosen_index], d.target_m)
        assert d.scores[d.chosen_index] == np.max(d.scores) == cmd.expected_gain
        # the belief's heaviest cells, heaviest first, holding the stated mass (or the most
        # cells a decision carries)
        assert np.all(np.diff(d.belief_mass) <= 0) and len(d.belief_mass) <= DECISION_BELIEF_CELLS
        assert len(d.belief_mass) == DECISION_BELIEF_CELLS or (
            d.belief_mass[:-1].sum() < DECISION_BELIEF_MASS <= d.belief_mass.sum() + 1e-12
        )
    # copies: changing them does not change the seeker
    last = pol.last_decision
    assert not np.shares_memory(last.belief_mass, pol.belief.weights())
    assert last.belief_mass[0] == pol.belief.weights().max()
    pol.reset(START, np.random.default_rng(0))
    assert pol.last_decision is None


def test_heaviest_cells_checks_its_arguments():
    b = GridBelief.for_workspace(Workspace(), MODEL, GridBeliefConfig(resolution_m=0.05))
    flat = b.heaviest_cells(0.5, 10_000)  # a flat belief: half of the cells
    assert abs(len(flat) - 0.5 * len(b.cells_m)) <= 1
    assert len(b.heaviest_cells(1.0, 7)) == 7
    for bad in ({"mass": 0.0}, {"mass": 1.5}, {"max_cells": 0}):
        with pytest.raises(ConfigError):
            b.heaviest_cells(**bad)
