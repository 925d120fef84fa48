"""The active seeker's ablation switches (late initialisation, sweep exploration) and the
refused-target feedback from the loop."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from oio_slam.control.active import ActiveConfig, ActiveSeeker
from oio_slam.control.policy_base import Command, PolicyInput, Workspace
from oio_slam.control.sweep import ExplorationSweep
from oio_slam.errors import ConfigError
from oio_slam.estimation.belief import GridBeliefConfig
from oio_slam.frontend.rssi import LogDistanceModel
from oio_slam.types import Landmark, LandmarkBank, Observation

MODEL = LogDistanceModel(
    a_db=-20.0, n=2.0, sigma_db=4.0, correlation_readings=4.0, near_field_m=0.05, detect_ppm=0.01
)
SOURCE = np.array([0.30, -0.10, 0.15])
ABLATIONS = Path(__file__).resolve().parents[2] / "examples" / "ablations"


def _seeker(**kw) -> ActiveSeeker:
    cfg = ActiveConfig(belief=GridBeliefConfig(resolution_m=0.04), **kw)
    pol = ActiveSeeker("isam2", MODEL, Workspace(), cfg)
    pol.reset(np.array([0.25, 0.0, 0.2]), np.random.default_rng(0))
    return pol


def _sensors(nose) -> np.ndarray:
    nose = np.asarray(nose, float)
    return np.vstack([nose + [0, 0.015, 0], nose - [0, 0.015, 0]])


def _reading(k: int, sensors: np.ndarray, rng: np.random.Generator) -> tuple[Observation, ...]:
    """One noisy range-model reading per sensor of a source at SOURCE."""
    z = MODEL.predict(np.linalg.norm(sensors - SOURCE, axis=1)) + rng.normal(0, 1.0, len(sensors))
    return tuple(Observation(float(k), i, float(v), 0.0, 1.0, False, 0.0) for i, v in enumerate(z))


def _inp(k, nose, *, bank=None, obs=(), refused=None) -> PolicyInput:
    s = _sensors(nose)
    return PolicyInput(k, float(k), s.mean(axis=0) - [0.1, 0, 0], s, obs, bank, None, refused)


def _landmark(p, sigma_m, j=0) -> Landmark:
    return Landmark(
        j=j,
        position_m=np.asarray(p, float),
        covariance_m2=np.eye(3) * sigma_m**2,
        source_strength=MODEL.a_db,
        n_observations=20,
    )


def _seed_belief(pol: ActiveSeeker) -> None:
    """Readings around SOURCE: the grid gets a clear mode (a proposal)."""
    rng = np.random.default_rng(5)
    sensors = SOURCE + rng.normal(0.0, 0.10, (120, 3))
    z = MODEL.predict(np.linalg.norm(sensors - SOURCE, axis=1)) + rng.normal(0, 1.0, 120)
    pol.belief.update(z, sensors)


def test_new_fields_are_validated():
    for bad in (
        {"exploration": "spiral"},
        {"propose_landmarks": "no"},
        {"refusal_radius_m": 0.0},
        {"refusal_memory_actions": 0},
    ):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            ActiveConfig(**bad)


@pytest.mark.parametrize(
    ("name", "field", "value"),
    [
        ("late-init", "propose_landmarks", False),
        ("sweep-exploration", "exploration", "sweep"),
        ("horizon-exploration", "horizon", True),
    ],
)
def test_the_example_ablation_configs_reach_the_seeker(name, field, value):
    from oio_slam.app.pipeline import load_trial_config, make_policy
    from oio_slam.frontend.rssi import LogDistanceModel
    from oio_slam.kinematics import ArmModel

    config = load_trial_config(ABLATIONS / f"{name}.toml", algo="isam2")
    assert dict(config.policy) == {field: value}  # the [policy] change and nothing else
    pol = make_policy(config.trial, ArmModel.default(), LogDistanceModel(), overrides=config.policy)
    assert isinstance(pol, ActiveSeeker) and getattr(pol.config, field) == value
    # every other field is the default seeker's
    default = make_policy(config.trial, ArmModel.default(), LogDistanceModel())
    assert replace(pol.config, **{field: getattr(default.config, field)}) == default.config


def test_late_initialisation_never_proposes_a_landmark():
    on, off = _seeker(), _seeker(propose_landmarks=False)
    for pol in (on, off):
        _seed_belief(pol)
    nose = SOURCE + [0.0, 0.12, 0.0]
    assert on.act(_inp(0, nose)).propose is not None
    cmd = off.act(_inp(0, nose))
    assert cmd.propose is None and off.proposal() is not None  # the grid has a mode all the same
    assert cmd.phase in ("localise", "dwell", "refine")


def test_sweep_exploration_moves_as_the_sweep_and_keeps_the_belief():
    info, sweep = _seeker(), _seeker(exploration="sweep")
    pattern = ExplorationSweep(sweep.config.sweep_pattern, sweep.workspace)
    start = np.array([0.25, 0.0, 0.2])
    pattern.reset(start)
    rng = np.random.default_rng(1)
    nose = np.array([0.30, 0.10, 0.18])
    for k in range(12):
        s = _sensors(nose)
        obs = _reading(k, s, rng)
        c_info = info.act(_inp(k, nose, obs=obs))
        c_sweep = sweep.act(_inp(k, nose, obs=obs))
        assert c_sweep.phase == "sweep" and c_info.phase != "sweep"
        assert np.allclose(c_sweep.world_t_target, pattern.next_target(k, s.mean(axis=0)))
        # the belief and its proposals are the information seeker's
        assert np.array_equal(sweep.belief.joint(), info.belief.joint())
        assert (c_sweep.propose is None) == (c_info.propose is None)
        nose = 0.5 * (nose + c_sweep.world_t_target)  # the arm gets half way in one action
    # a declarable landmark is approached and declared exactly as with the information criterion
    lm = _landmark(SOURCE, sigma_m=0.01)
    bank = LandmarkBank(1.0, (lm,))
    far, at = SOURCE + [0.0, 0.10, 0.0], SOURCE + [0.0, 0.01, 0.0]
    for where, phase in ((far, "approach"), (at, "declare")):
        a, b = info.act(_inp(12, where, bank=bank)), sweep.act(_inp(12, where, bank=bank))
        assert a.phase == b.phase == phase and np.allclose(a.world_t_target, b.world_t_target)


def test_a_refused_target_is_not_chosen_again_right_away():
    pol, twin = _seeker(), _seeker()  # same state, same random stream
    nose = np.array([0.30, 0.05, 0.15])
    for p in (pol, twin):
        p.act(_inp(0, nose))
    # what the seeker chooses at action 1 without a refusal (the twin), it is told is refused
    best = twin.act(_inp(1, nose)).world_t_target
    assert np.linalg.norm(best - nose) > 0.01  # a move, not a dwell
    r = pol.config.refusal_radius_m
    for k in range(1, pol.config.refusal_memory_actions):
        cmd = pol.act(_inp(k, nose, refused=best if k == 1 else None))
        assert np.linalg.norm(cmd.world_t_target - best) > r, k
    assert pol.n_refused == 1 and pol.excluded(best)[0]
    assert not twin.excluded(best)[0]
    pol.act(_inp(pol.config.refusal_memory_actions + 1, nose))
    assert not pol.excluded(best)[0]  # forgotten after refusal_memory_actions


def test_a_refused_approach_is_left_for_the_search():
    pol = _seeker()
    lm = _landmark(SOURCE, sigma_m=0.01)
    bank = LandmarkBank(1.0, (lm,))
    nose = SOURCE + [0.0, 0.12, 0.0]
    cmd = pol.act(_inp(0, nose, bank=bank))
    assert cmd.phase == "approach"
    cmd = pol.act(_inp(1, nose, bank=bank, refused=cmd.world_t_target))
    assert cmd.phase != "approach" and not pol.excluded(cmd.world_t_target)[0]


class _RefuseEveryOther:
    """An arm that, like GuardedArm, counts refusals and holds: every second target is refused."""

    def __init__(self, arm) -> None:
        self.arm = arm
        self.joint_names = arm.joint_names
        self.refusals = 0
        self._n = 0

    def read(self):
        return self.arm.read()

    def command(self, q):
        self._n += 1
        if self._n % 2 == 0:
            self.refusals += 1
            self.arm.command(self.arm.read().q_rad)
        else:
            self.arm.command(q)

    def close(self) -> None:
        self.arm.close()


class _Wander:
    """A new target every action; records what it was told."""

    name = "wander"

    def reset(self, world_t_ee0, rng):
        self.seen: list = []
        self.sent: list = []

    def act(self, inp: PolicyInput) -> Command:
        self.seen.append(inp.refused_target_m)
        p = np.array([0.25, 0.05 * np.sin(inp.k), 0.18])
        self.sent.append(p)
        return Command(p, frame="nose")


def test_the_loop_tells_the_policy_which_target_was_refused():
    from oio_slam.app.loop import LoopConfig, run_trial
    from oio_slam.kinematics import ArmModel
    from oio_slam.sim.scenario import load_scenario
    from oio_slam.sim.world import SimWorld

    arm_model = ArmModel.default()
    world = SimWorld(load_scenario("default"), 0, arm_model=arm_model)
    pol = _Wander()
    out = run_trial(
        arm=_RefuseEveryOther(world.arm),
        nose=world.nose,
        clock=world.clock,
        arm_model=arm_model,
        observe=lambda s: [],
        policy=pol,
        estimator=None,
        config=LoopConfig(time_limit_s=6.0),
        rng=np.random.default_rng(0),
    )
    assert out.n_steps == 6 and pol.seen[0] is None
    for k in range(1, 6):  # the targets of actions 1 and 3 were refused: 2 and 4 hear of it
        if k % 2 == 0:
            assert pol.seen[k] is not None and np.array_equal(pol.seen[k], pol.sent[k - 1])
        else:
            assert pol.seen[k] is None


def test_bench_rows_of_two_config_files_are_different_trials(tmp_path):
    from oio_slam.app import bench
    from oio_slam.app.pipeline import load_trial_config
    from oio_slam.config import TrialConfig
    from oio_slam.trial import TrialSpec

    spec = TrialSpec(algo="isam2", seed=3)
    late = load_trial_config(ABLATIONS / "late-init.toml", algo="isam2")
    sweep = load_trial_config(ABLATIONS / "sweep-exploration.toml", algo="isam2")
    jobs = [spec] + [replace(c, trial=spec) for c in (late, sweep)]
    keys = [bench.spec_key(j) for j in jobs]
    assert len(set(keys)) == 3
    # a job without tables is keyed as a plain spec; the shuffle switch keeps its own key
    shuffled = TrialConfig(trial=spec, loop={"shuffle_readings": True})
    assert bench.config_tables(TrialConfig(trial=spec)) is None
    assert bench.config_tables(shuffled) is None and bench.spec_key(shuffled) != keys[0]
    # a row says which tables it ran with, and --resume finds it by them
    for job, key in zip(jobs, keys, strict=True):
        row = bench.crash_row(job, "")
        assert bench.row_key(row) == key
    assert bench.crash_row(jobs[1], "")["config_tables"] == '{"policy":{"propose_landmarks":false}}'
    # [trial] fields that the key holds nowhere else make a different trial too
    lagged = TrialConfig(trial=replace(spec, sensor_lag_steps=2))
    assert bench.config_tables(lagged) == '{"trial":{"sensor_lag_steps":2}}'
    assert bench.spec_key(lagged) != keys[0]
    assert bench.row_key(bench.crash_row(lagged, "")) == bench.spec_key(lagged)
