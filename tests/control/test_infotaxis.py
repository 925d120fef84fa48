"""Infotaxis: the posterior against brute force, the published grid-world behaviour, the
encounter model and the policy's declaration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.control.infotaxis import (
    EncounterDetector,
    EncounterModel,
    InfotaxisConfig,
    InfotaxisPolicy,
    bayes_update,
    entropy,
    expected_entropy_drop,
    load_encounter_model,
    workspace_cells,
)
from oio_slam.control.policy_base import PolicyInput, Workspace
from oio_slam.errors import ConfigError
from oio_slam.types import Observation

# a lattice world in cell units: wind along +x, lambda ~ 2 cells (Vergassola et al.'s regime)
GRID_MODEL = EncounterModel(
    strength_m_hz=2.0,
    diffusivity_m2_s=1.0,
    lifetime_s=150.0,
    wind_mps=(1.0, 0.0, 0.0),
    near_m=0.5,
    background_hz=0.0,
    dt_s=1.0,
)


def _rate_by_hand(m: EncounterModel, r, r0) -> float:
    rel = np.asarray(r, float) - np.asarray(r0, float)
    d = max(math.sqrt(float(rel @ rel)), m.near_m)
    v2 = float(np.dot(m.wind_mps, m.wind_mps))
    d_, tau = m.diffusivity_m2_s, m.lifetime_s
    lam = math.sqrt(d_ * tau / (1 + v2 * tau / (4 * d_)))
    adv = float(rel @ np.asarray(m.wind_mps)) / (2 * m.diffusivity_m2_s)
    return m.strength_m_hz / d * math.exp(adv - d / lam) + m.background_hz


def test_rate_matches_the_published_formula():
    m = EncounterModel(
        strength_m_hz=0.05,
        diffusivity_m2_s=2e-3,
        lifetime_s=30.0,
        wind_mps=(0.05, 0.01, 0.0),
        near_m=0.02,
        background_hz=0.01,
    )
    rng = np.random.default_rng(0)
    pts, srcs = rng.uniform(-0.3, 0.3, (5, 3)), rng.uniform(-0.3, 0.3, (4, 3))
    got = m.rate_hz(pts, srcs)
    want = np.array([[_rate_by_hand(m, p, s) for s in srcs] for p in pts])
    assert np.allclose(got, want, rtol=1e-12)
    # downwind of a source the rate is higher than upwind at the same distance
    up, down = m.rate_hz(np.array([[-0.1, 0, 0], [0.1, 0, 0]]), np.zeros((1, 3)))[:, 0]
    assert down > up


def test_posterior_matches_brute_force_on_a_tiny_grid():
    cells = np.array([[x, y, 0.0] for x in range(3) for y in range(2)], dtype=float)
    m = GRID_MODEL
    rng = np.random.default_rng(3)
    history = [
        (cells[rng.integers(len(cells))] + [0.3, 0.2, 0.0], bool(rng.random() < 0.4))
        for _ in range(8)
    ]
    post = np.full(len(cells), 1.0 / len(cells))
    for pos, hit in history:
        post = bayes_update(post, m.hit_probability(pos[None, :], cells)[0], hit)
    brute = []
    for c in cells:
        like = 1.0
        for pos, hit in history:
            p = 1.0 - math.exp(-_rate_by_hand(m, pos, c) * m.dt_s)
            like *= p if hit else 1.0 - p
        brute.append(like)
    brute = np.array(brute) / sum(brute)
    assert np.allclose(post, brute, rtol=1e-10, atol=1e-15)


def test_expected_entropy_drop_matches_enumeration():
    rng = np.random.default_rng(1)
    post = rng.dirichlet(np.ones(6))
    p_hit = rng.uniform(0.01, 0.9, (3, 6))
    found = np.array([0.0, 0.2, 0.05])
    got = expected_entropy_drop(post, p_hit, found)
    s0 = entropy(post)
    for c in range(3):
        after = 0.0
        for hit in (True, False):
            like = p_hit[c] if hit else 1 - p_hit[c]
            z = float(post @ like)
            after += z * entropy(post * like / z)
        want = found[c] * s0 + (1 - found[c]) * (s0 - after)
        assert got[c] == pytest.approx(want, rel=1e-10)


def _grid_search(seed: int, n: int = 15, max_steps: int = 150) -> tuple[int | None, int]:
    """Vergassola's lattice search: the source in a random cell, the searcher a few cells
    downwind, hits Poisson from the model, moves to the 4 neighbours, found on arrival.
    (steps to find it or None, the start's Manhattan distance to it)."""
    rng = np.random.default_rng(seed)
    cells = np.array([[x, y, 0.0] for x in range(n) for y in range(n)], dtype=float)
    src = np.array([rng.integers(2, 6), rng.integers(3, n - 3), 0.0], dtype=float)
    pos = np.array([n - 2, rng.integers(2, n - 2), 0.0], dtype=float)
    policy = InfotaxisPolicy(
        GRID_MODEL, InfotaxisConfig(cell_m=1.0, found_term=True), cells_m=cells
    )
    policy.reset(pos, rng)
    moves = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
    manhattan = int(np.abs(pos - src).sum())
    for step in range(max_steps):
        if np.array_equal(pos, src):
            return step, manhattan
        rate = _rate_by_hand(GRID_MODEL, pos, src)
        hit = bool(rng.random() < 1.0 - math.exp(-rate))
        policy.observe(pos, hit)
        here = np.all(cells == pos, axis=1)
        policy.posterior[here] = 0.0  # not found here: the source is elsewhere
        policy.posterior /= policy.posterior.sum()
        cand = [pos + m for m in moves if np.all((pos + m >= 0) & (pos + m < n))]
        i, _ = policy.choose(np.array(cand))
        pos = cand[i]
    return None, manhattan


def test_grid_world_finds_the_source_in_few_steps_over_seeds():
    runs = [_grid_search(seed) for seed in range(30)]
    found = [s / d for s, d in runs if s is not None]
    assert len(found) >= 29, runs  # almost never fails
    # a few steps: a small multiple of the Manhattan distance (a raster scan of the 225
    # cells would need ~10x), the paths' published shape
    assert np.median(found) < 3.5, runs


def test_encounter_detector_counts_bout_onsets():
    det = EncounterDetector()
    flags = [False, True, True, False, True, False]
    assert [det.update(0, f) for f in flags] == [False, True, None, False, True, False]
    assert det.update(1, True) is True  # per sensor


def test_packaged_calibrations_load():
    for sensor in ("mox", "ec"):
        m = load_encounter_model(sensor)
        assert 0.0 < m.correlation_length_m < 0.5
        assert EncounterModel.from_toml(m.to_toml()) == m
    with pytest.raises(ConfigError):
        load_encounter_model("nose")
    with pytest.raises(ConfigError):
        EncounterModel.from_toml("[encounter]\nspeed = 1\n")
    with pytest.raises(ConfigError):
        EncounterModel(diffusivity_m2_s=0.0)


def _obs(k, sid, bout):
    return (Observation(float(k), sid, -10.0, 0.2, 0.05, bout, 1.0),)


def _policy():
    ws = Workspace()
    return InfotaxisPolicy(load_encounter_model("mox"), workspace=ws), ws


def test_policy_declares_after_hits_at_the_nose_and_not_on_a_flat_field():
    policy, ws = _policy()
    sensors = np.array([[0.3, -0.1, 0.15], [0.3, -0.07, 0.15]])
    ee = np.array([0.21, -0.085, 0.19])
    policy.reset(ee, np.random.default_rng(0))
    declared = None
    for k in range(40):  # the nose held where every other action starts a new bout
        cmd = policy.act(PolicyInput(k, float(k), ee, sensors, _obs(k, k % 2, k % 4 < 2)))
        if cmd.done:
            declared = cmd
            break
        assert ws.clip(cmd.world_t_target) == pytest.approx(cmd.world_t_target)
    assert declared is not None
    assert np.linalg.norm(declared.declared_position_m - sensors.mean(axis=0)) < 0.10
    assert declared.declared_covariance_m2.shape == (3, 3)

    policy.reset(ee, np.random.default_rng(0))
    for k in range(60):  # clean air, the same place: never a declaration
        assert not policy.act(PolicyInput(k, float(k), ee, sensors, _obs(k, k % 2, False))).done


def test_cells_cover_the_reach():
    ws = Workspace()
    cells = workspace_cells(ws, 0.04)
    r = np.hypot(cells[:, 0], cells[:, 1])
    assert r.min() >= ws.r_min_m - 0.08 - 1e-9 and r.max() <= ws.r_max_m + 0.08 + 1e-9
    assert cells[:, 2].min() > 0.0
