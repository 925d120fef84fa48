"""The active seeker's decisions in a saved .rrd, read back with rerun's own reader: the belief
grid, the scored candidates, the chosen target, the expected gain and the decision log, one
row per action on the trial timeline; and the recorder draws them from the policy."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from oio_slam.control.active import Decision
from oio_slam.viz import TrialViz, VizConfig
from oio_slam.viz.geometry import EXCLUDED_COLOR, mass_colors, score_colors

chunk = pytest.importorskip("rerun.chunk")


def _decision(k: int, rng: np.random.Generator, n_candidates: int = 12) -> Decision:
    pts = rng.uniform(-0.3, 0.3, (n_candidates, 3))
    scores = rng.uniform(0.0, 1.0, n_candidates)
    if n_candidates:
        scores[-1] = -np.inf  # excluded
    i = int(np.argmax(scores)) if n_candidates else None
    mass = np.sort(rng.dirichlet(np.ones(30)))[::-1][:20]
    return Decision(
        k=k,
        t_s=float(k),
        phase="localise" if n_candidates else "approach",
        expected_gain=float(scores[i]) if i is not None else 0.25,
        target_m=pts[i] if i is not None else np.array([0.3, 0.0, 0.1]),
        candidates_m=pts,
        scores=scores,
        chosen_index=i,
        belief_cells_m=rng.uniform(-0.3, 0.3, (len(mass), 3)),
        belief_mass=mass,
    )


def _rows(path) -> dict[str, list]:
    """Per entity path: the chunks' record batches (decision entities only)."""
    out: dict[str, list] = {}
    for c in chunk.RrdReader(path).stream():
        if "decision" in c.entity_path or c.entity_path == "/world/belief/grid":
            out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def _column(batches, suffix: str) -> list:
    vals: list = []
    for rb in batches:
        names = [n for n in rb.schema.names if n.endswith(suffix)]
        if names:
            vals += rb.column(names[0]).to_pylist()
    return vals


def test_decisions_are_recorded_per_action(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "d.rrd"
    decisions = [_decision(k, rng, 0 if k == 4 else 12) for k in range(7)]
    with TrialViz(VizConfig(rrd_path=str(path), urdf_meshes=False, batch_steps=3)) as v:
        for d in decisions:
            v.log_decision(d)
    rows = _rows(path)
    assert {
        "/world/belief/grid",
        "/world/decision/candidates",
        "/world/decision/chosen",
        "/decision/gain",
        "/decision/log",
    } <= set(rows)
    # one row per action, on trial_time and step; the candidates' row of the approach empty
    steps = _column(rows["/world/decision/candidates"], "step")
    assert sorted(steps) == list(range(7))
    pos = _column(rows["/world/decision/candidates"], "Points3D:positions")
    by_step = dict(zip(steps, pos, strict=True))
    assert [len(by_step[k] or []) for k in range(7)] == [12, 12, 12, 12, 0, 12, 12]
    np.testing.assert_allclose(np.array(by_step[2]), decisions[2].candidates_m, atol=1e-6)
    grid = dict(
        zip(
            _column(rows["/world/belief/grid"], "step"),
            _column(rows["/world/belief/grid"], "Points3D:positions"),
            strict=True,
        )
    )
    assert all(len(grid[k]) == 20 for k in range(7))
    chosen = dict(
        zip(
            _column(rows["/world/decision/chosen"], "step"),
            _column(rows["/world/decision/chosen"], "Points3D:labels"),
            strict=True,
        )
    )
    assert chosen[4] == ["approach 0.2500 nats/s"] and chosen[0][0].startswith("localise ")
    text = _column(rows["/decision/log"], "TextLog:text")
    assert len(text) == 7 and any("chose #" in t[0] for t in text)
    assert len(_column(rows["/decision/gain"], "Scalars:scalars")) == 7


def test_score_and_mass_colours():
    c = score_colors(np.array([0.0, 1.0, -np.inf, 0.5]))
    assert np.array_equal(c[2], EXCLUDED_COLOR)
    assert c[1, :3].astype(int).sum() > c[0, :3].astype(int).sum()  # the best is brightest
    assert score_colors(np.zeros(0)).shape == (0, 4)
    m = mass_colors(np.array([0.5, 0.1, 0.0]))
    assert m[0, 3] > m[1, 3] > m[2, 3]  # heavier cells more opaque
    assert mass_colors(np.zeros(0)).shape == (0, 4)


def test_the_recorder_draws_the_policy_decision(tmp_path):
    from oio_slam.app.loop import StepRecord
    from oio_slam.app.recorder import TrialRecorder
    from oio_slam.control.policy_base import Command
    from oio_slam.kinematics import ArmModel
    from oio_slam.types import JointState

    arm = ArmModel.default()
    path = tmp_path / "r.rrd"
    rng = np.random.default_rng(8)
    policy = SimpleNamespace(last_decision=None)
    rec = TrialRecorder(
        log_path=None, viz_config=VizConfig(rrd_path=str(path), urdf_meshes=False), arm_model=arm
    )
    rec.on_pipeline(SimpleNamespace(policy=policy))
    q = arm.home_q_rad
    for k in range(4):
        # action 2's decision is stale (an action that did not go through the scoring)
        policy.last_decision = _decision(k if k != 2 else 1, rng)
        cmd = Command(policy.last_decision.target_m, frame="nose")
        js = JointState(float(k), q)
        rec.on_step(StepRecord(k, float(k), js, (), (), None, cmd, q, True))
    rec.finish({})
    rows = _rows(path)
    assert sorted(_column(rows["/world/decision/chosen"], "step")) == [0, 1, 3]
