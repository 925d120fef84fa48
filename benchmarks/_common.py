"""Small helpers shared by the benchmarks: median timing and JSON output under out/bench/."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "out" / "bench"


def time_per_call(fn, n: int, repeats: int = 7) -> float:
    """Median over `repeats` of the mean seconds per call of fn() over n calls."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n)
    return float(np.median(samples))


def write(name: str, figures: dict) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.json"
    figures = {"machine": platform.platform(), "python": platform.python_version(), **figures}
    path.write_text(json.dumps(figures, indent=2))
    print(f"wrote {path}")
    return path
