"""benchmarks/bench_estimation.py reports the first-ranked landmark's error against the nearest
true source (with several sources, the one it found), not against the first one."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_estimation.py"


def test_best_error_is_measured_to_the_nearest_source():
    spec = importlib.util.spec_from_file_location("bench_estimation", BENCH)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    sources = np.array([[0.36, 0.0, 0.12], [0.0, 0.36, 0.12], [-0.36, 0.0, 0.12]])
    found = np.array([0.0, 0.35, 0.12])  # next to the second source
    assert bench.nearest_source_error_m(found, sources) == pytest.approx(0.01, abs=1e-12)
    assert bench.nearest_source_error_m(found, sources[:1]) == np.linalg.norm(found - sources[0])
