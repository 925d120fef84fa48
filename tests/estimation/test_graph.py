"""OlfactoryGraph (one step of graph construction) and ChunkWindow (freeze-to-chunk), checked
through their public results while an iSAM2 estimator drives them."""

from __future__ import annotations

import math

import gtsam
import pytest

from oio_slam.estimation import Isam2Estimator
from oio_slam.estimation.graph import GraphUpdate, OlfactoryGraph
from oio_slam.estimation.window import ChunkSlot, ChunkWindow, PoseSlot
from oio_slam.factors.keys import A, L, X, key_char


def _driven(est_cfg, trial, record=False):
    """Run an iSAM2 estimator over the trial, keeping each step's GraphUpdate and the window's
    live slots after it."""
    est = Isam2Estimator(est_cfg, record=record)
    updates: list[GraphUpdate] = []
    step_fn = est.graph.step

    def capture(step, estimate, window):
        up = step_fn(step, estimate, window)
        updates.append(up)
        return up

    est.graph.step = capture  # type: ignore[method-assign]
    live = []
    for s in trial.steps:
        est.add_step(s)
        live.append([lf.slot for lf in est.window.live if lf.slot is not None])
    return est, updates, live


def test_first_step_is_a_pose_prior_and_its_value(est_cfg, trial):
    g = OlfactoryGraph(est_cfg)
    w = ChunkWindow(est_cfg, est_cfg.isam2.window_s)
    up = g.step(trial.steps[0], gtsam.Values(), w)
    assert up.factors.size() == 1 and up.values.exists(X(0)) and up.stamps == {X(0): 0.0}
    assert up.spawned is None and up.remove == []
    assert len(w.live) == 1 and w.live[0].slot is None
    # the step is only done once the caller has updated its smoother and calls finish
    assert g.counters.n_steps == 0 and g.last_k is None


def test_spawn_adds_each_hypothesis_with_priors_and_readings(est_cfg, trial):
    est, updates, _ = _driven(est_cfg, trial)
    spawns = [(k, up) for k, up in enumerate(updates) if up.spawned is not None]
    assert spawns, "the synthetic trial must start a landmark"
    k, up = spawns[0]
    for h in up.spawned.hypotheses:
        assert up.values.exists(L(h.j)) and up.values.exists(A(h.j))
        assert up.stamps[L(h.j)] == up.stamps[A(h.j)] == trial.steps[k].t_s
    # from then on every live landmark is re-stamped each step
    later = updates[k + 1]
    for j in est.manager.live_landmarks():
        assert L(j) in later.stamps and A(j) in later.stamps


def test_window_freezes_old_readings_into_one_chunk_per_landmark(est_cfg, trial):
    est, updates, live = _driven(est_cfg, trial)
    lag = est_cfg.isam2.window_s
    assert math.isfinite(lag) and est.n_frozen_poses > 0
    freezing = [k for k, up in enumerate(updates) if up.remove]
    assert freezing
    k = freezing[-1]
    before, after = live[k - 1], live[k]
    removed = set(updates[k].remove)
    frozen = [s for s in before if isinstance(s, PoseSlot) and s.isam_index in removed]
    assert frozen and all(s not in after for s in frozen)  # out of iSAM2 and of the live list
    assert all(trial.steps[k].t_s - trial.steps[s.k].t_s >= 0.5 * lag for s in frozen)
    # at most one chunk per landmark is live, each registered with an iSAM2 index
    chunks = [s for s in after if isinstance(s, ChunkSlot)]
    assert chunks and len({c.j for c in chunks}) == len(chunks)
    assert all(c.isam_index is not None for c in chunks)
    # readings still on poses in the window are registered under their iSAM2 indices, one
    # factor per pose and update
    young = [s for s in after if isinstance(s, PoseSlot) and s.k < len(trial.steps) - 1]
    assert young and all(s.isam_index is not None for s in young)
    assert all(r.k == s.k for s in young for r in s.readings)


def test_recording_keeps_every_reading_on_its_pose(est_cfg, trial):
    est, updates, live = _driven(est_cfg, trial, record=True)
    recorded = est.graph.recorded_factors
    on_poses = [f for f, j in recorded if j is not None and key_char(f.keys()[0]) == "x"]
    pose_slots = [s for slots in live for s in slots if isinstance(s, PoseSlot)]
    frozen_or_live = {(r.k, r.j, r.i) for s in pose_slots for r in s.readings}
    assert len(on_poses) >= len(frozen_or_live) > 0
    # chunks are the window's business: none is recorded (the batch graph keeps poses)
    assert not any([key_char(k) for k in f.keys()] == ["l", "a"] for f, _ in recorded)
    assert est.graph.recorded_initial.exists(X(len(trial.steps) - 1))


def test_a_step_out_of_order_is_refused(est_cfg, trial):
    from oio_slam.errors import MeasurementError

    est = Isam2Estimator(est_cfg)
    est.add_step(trial.steps[0])
    est.add_step(trial.steps[1])
    with pytest.raises(MeasurementError):
        est.add_step(trial.steps[1])
