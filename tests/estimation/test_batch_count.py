"""The count of a summed batch problem (oio_slam.estimation.batch_count): the criterion, the
spawn scan, the choice on synthetic problems with a known number of sources, a single source
never split, the config switch and the BatchEstimator path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from oio_slam.errors import ConfigError, EstimationError
from oio_slam.estimation import BatchConfig, BatchEstimator, EstimatorConfig
from oio_slam.estimation.batch_count import (
    CountConfig,
    bic,
    data_cost,
    effective_readings,
    keep_landmarks,
    select_count,
    spawn_candidates,
    with_landmarks,
)
from oio_slam.estimation.batch_solver import BatchSolverConfig, problem_from_recording, solve
from oio_slam.estimation.synthetic import (
    arc_sources,
    estimator_config_kwargs,
    make_trial,
    summed_batch_problem,
)

STEPS = 150  # 300 readings: enough to tell 1, 2 and 3 sources 0.28-0.56 m apart


def _problem(n_sources: int, seed: int, n_steps: int = STEPS):
    return summed_batch_problem(arc_sources(n_sources, 0.8, n_steps=n_steps), seed)


def test_criterion_is_bic_with_the_scale_profiled_and_effective_readings():
    prob, _ = _problem(1, 0)
    r = len(prob.readings.z_db)
    assert effective_readings(prob) == r
    tau = 4.0
    slow = dataclasses.replace(
        prob, model=dataclasses.replace(prob.model, correlation_readings=tau)
    )
    assert effective_readings(slow) == pytest.approx(r / tau)
    cost = 1.3 * r
    want = (r / tau) * math.log(1.3) + 2.0 * 4 * 2 * math.log(r / tau)
    assert bic(slow, cost, 2, penalty=2.0) == pytest.approx(want, rel=1e-12)
    sol = solve(prob, BatchSolverConfig(measurement="sum"))
    # the data cost is the solver's error without the priors' share: never above the total
    c = data_cost(prob, sol.world_T_ee, sol.landmarks_m, sol.strengths_db)
    assert 0.0 < c <= 2.0 * sol.error_final


def test_spawn_scan_finds_the_source_the_fit_leaves_out():
    """Two sources, the first one given (at the truth): the scan's best point lies near the
    second, and none near the first (that would split it)."""
    tc = arc_sources(2, 0.8, n_steps=STEPS)
    prob, src = summed_batch_problem(tc, 1)
    cfg = CountConfig()
    first = src[:1]
    found = spawn_candidates(prob, prob.world_T_ee, first, np.array(tc.strengths_db[:1]), None, cfg)
    assert 1 <= len(found) <= cfg.candidates
    gains = [g for _, _, g in found]
    assert gains == sorted(gains, reverse=True) and gains[0] > 0.0
    assert np.linalg.norm(found[0][0] - src[1]) < 0.08
    for p, _, _ in found:
        assert np.linalg.norm(p - first[0]) > cfg.merge_radius_m


# the rate over more seeds (benchmarks/bench_sum_model.py --sections count --steps 150) is
# in docs/results/count-selection.md; here seeds 0-2 for one source, 0-1 for two and three
@pytest.mark.parametrize(("n_sources", "seeds", "need"), [(1, 3, 3), (2, 2, 2), (3, 1, 1)])
def test_bic_chooses_the_number_of_sources(n_sources, seeds, need):
    """Started from the first source's landmark alone (as an association that formed one
    landmark leaves it): the count is right in at least `need` of the seeds (one source:
    every seed, never split), and then every source has its landmark within 5 cm."""
    right, worst = 0, []
    for seed in range(seeds):
        prob, src = _problem(n_sources, seed, 100 if n_sources == 1 else STEPS)
        sel = select_count(keep_landmarks(prob, [0]))
        lm = sel.best.solution.landmarks_m
        assert 1 <= len(lm) <= CountConfig().max_sources
        assert sel.path[0].move == "start"
        assert all(b.bic < a.bic for a, b in zip(sel.path, sel.path[1:], strict=False))
        if len(lm) == n_sources:
            right += 1
            d = np.linalg.norm(lm[:, None, :] - src[None, :, :], axis=2)
            worst.append(float(np.max(np.min(d, axis=0))))
    assert right >= need, right
    assert max(worst) < 0.05


def test_a_single_source_is_never_split():
    """Started from two landmarks 2 cm either side of the one source (half its strength
    each: together they explain it exactly), the count merges or prunes them to one."""
    for seed in range(2):
        prob, src = _problem(1, seed, 100)
        pri = prob.landmark_priors
        off = np.array([[0.0, 0.02, 0.0], [0.0, -0.02, 0.0]])
        a = np.repeat(prob.strengths_db, 2) - 10.0 * math.log10(2.0)
        two = dataclasses.replace(
            pri,
            position_m=src[0] + off,
            position_sigma_m=np.repeat(pri.position_sigma_m, 2),
            strength_db=a,
            strength_sigma_db=np.repeat(pri.strength_sigma_db, 2),
        )
        sel = select_count(with_landmarks(prob, src[0] + off, a, two))
        lm = sel.best.solution.landmarks_m
        assert len(lm) == 1, [f.move for f in sel.path]
        assert np.linalg.norm(lm[0] - src[0]) < 0.03


def test_the_penalty_decides():
    """A penalty 30 times BIC's refuses the second of two sources 0.56 m apart that plain
    BIC takes (seed 0 of test_bic_chooses_the_number_of_sources): the threshold is what the
    choice rests on."""
    prob, _ = _problem(2, 0)
    strict = select_count(keep_landmarks(prob, [0]), config=CountConfig(penalty=30.0))
    assert all(f.n_sources == 1 for f in strict.path)


def test_count_config_is_validated_and_loads_from_toml():
    cfg = EstimatorConfig.from_toml(
        '[estimator.batch]\nmeasurement = "sum"\ncount = "bic"\ncount_max_sources = 3\n'
        "count_penalty = 2.0\n"
    )
    assert (cfg.batch.count, cfg.batch.count_max_sources, cfg.batch.count_penalty) == (
        "bic",
        3,
        2.0,
    )
    assert BatchConfig().count == "fixed"
    with pytest.raises(ConfigError, match="count"):
        BatchConfig(measurement="sum", count="aic")
    with pytest.raises(ConfigError, match="measurement = 'sum'"):
        BatchConfig(count="bic")
    with pytest.raises(ConfigError, match="count_max_sources"):
        BatchConfig(measurement="sum", count="bic", count_max_sources=0)
    with pytest.raises(ConfigError, match="count_penalty"):
        BatchConfig(measurement="sum", count="bic", count_penalty=0.0)
    with pytest.raises(ConfigError, match="max_sources"):
        CountConfig(max_sources=0)
    with pytest.raises(ConfigError, match="strength_span_db"):
        CountConfig(strength_span_db=(3.0, -3.0))
    prob, _ = _problem(1, 0)
    with pytest.raises(EstimationError, match="no landmark"):
        select_count(
            dataclasses.replace(
                prob,
                readings=dataclasses.replace(
                    prob.readings,
                    k=prob.readings.k[:0],
                    j=prob.readings.j[:0],
                    i=prob.readings.i[:0],
                    z_db=prob.readings.z_db[:0],
                    still_s=prob.readings.still_s[:0],
                ),
                landmarks_m=np.zeros((0, 3)),
                strengths_db=np.zeros(0),
                landmark_priors=dataclasses.replace(
                    prob.landmark_priors,
                    position_m=np.zeros((0, 3)),
                    position_sigma_m=np.zeros(0),
                    strength_db=np.zeros(0),
                    strength_sigma_db=np.zeros(0),
                ),
                landmark_ids=None,
            )
        )


def test_batch_estimator_count_bic_on_a_recording():
    """A recorded two-source trial re-solved with count = "bic": the bank is the chosen
    fit's, every landmark finite and leading its group; kept landmarks keep their index,
    spawned ones get indices past every recorded one."""
    tc = dataclasses.replace(arc_sources(2, 1.0), n_steps=200)
    trial = make_trial(tc, np.random.default_rng(1))
    cfg = EstimatorConfig(**estimator_config_kwargs(tc))
    est = BatchEstimator(cfg)
    for s in trial.steps:
        est.add_step(s)
    b = est.with_batch(BatchConfig(measurement="sum", count="bic"))
    bank = b.bank()
    sel = b.count_selection
    assert sel is not None and len(bank.landmarks) == sel.best.n_sources
    # the count explains every usable reading, not only those a landmark took
    n_read = sum(len(s.observations) for s in trial.steps)
    assert len(sel.best.problem.readings.z_db) == n_read
    found = np.array([lm.position_m for lm in bank.landmarks])
    for src in trial.sources_m:
        assert np.min(np.linalg.norm(found - src, axis=1)) < 0.05
    recorded = set(est.manager.live_landmarks()) | set(est.recording.pruned)
    assert all(np.all(np.isfinite(lm.covariance_m2)) for lm in bank.landmarks)
    assert sum(lm.n_observations for lm in bank.landmarks) == len(sel.best.problem.readings.z_db)
    spawned = {lm.j for lm in bank.landmarks} - est.manager.leaders()
    assert all(j > max(recorded) for j in spawned)
    fixed = BatchEstimator.from_recording(est.recording, BatchConfig(measurement="sum"))
    assert fixed.count_selection is None
    recorded = BatchEstimator.from_recording(
        est.recording, BatchConfig(measurement="sum", count="bic")
    )  # a re-solved recording alone: its recorded readings
    recorded.bank()
    assert recorded.count_selection is not None
    assert len(recorded.count_selection.best.problem.readings.z_db) == len(
        problem_from_recording(est.recording, "sum").readings.z_db
    )
    assert {lm.j for lm in fixed.bank().landmarks} == est.manager.leaders()
