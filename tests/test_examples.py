"""The examples run through the public interfaces (a new policy, estimator, world, config)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_new_policy_runs_the_closed_loop_and_declares():
    out = _load("custom_policy").main(time_limit_s=60.0)
    assert out["reason"] == "policy declared the source found"
    assert out["declared_error_m"] is not None and out["declared_error_m"] >= 0.0


def test_a_new_estimator_fills_the_bank_the_loop_scores():
    out = _load("custom_estimator").main(time_limit_s=20.0)
    assert out["first_landmark_s"] is not None
    assert np.isfinite(out["landmark_error_m"]) and out["landmark_sigma_m"] > 0.0


@pytest.mark.parametrize("algo", ["sweep", "isam2"])
def test_a_new_world_runs_through_the_plume_protocol(algo):
    world = _load("custom_world")
    s = world.main(time_limit_s=8.0, algo=algo)
    assert s["algo"] == algo and s["n_steps"] >= 1
    blob = world.factory(3)
    c = blob.concentration(0.0, np.vstack([blob.sources_m, blob.sources_m + [0.5, 0.0, 0.0]]))
    assert c.shape == (2,) and c[0] > 100 * c[1] >= 0.0
