"""Rerun logging overhead per loop step, as a ratio to a bare loop doing the same work.

Same fixed per-step work as bench_log.py (positions + odometry). The logged variant feeds
TrialViz what the loop would: joint angles + tool points (buffered, send_columns), 2 raw
samples, 2 observations (filtered, RSSI, bout), a bank of 3 landmark ellipsoids and the target.
It also times the naive alternative (one rr.log per scalar) to show what batching saves.
The recording goes to a .rrd in a temp folder, arm frames only (meshes are a one-off cost,
timed separately). Writes out/bench/viz.json.

    .venv/bin/python benchmarks/bench_viz.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402
from bench_log import make_inputs, run_bare, step_records, step_work  # noqa: E402

from oio_slam.kinematics import ArmModel  # noqa: E402
from oio_slam.types import SensorSample  # noqa: E402
from oio_slam.viz import TrialViz, VizConfig  # noqa: E402

N_STEPS = 2000


def run_viz(arm, inp, n, path: Path, *, bank_every: int = 1, batch_steps: int = 50) -> float:
    v = TrialViz(VizConfig(rrd_path=str(path), urdf_meshes=False, batch_steps=batch_steps))
    v.log_arm(joint_names=arm.joint_names)
    t0 = time.perf_counter()
    for k in range(n):
        t, q, P, odo = step_work(arm, inp, k)
        obs, bank, _step = step_records(k, t, q, P, odo, inp, arm)
        v.log_step(k, t, q, P)
        for i in range(2):
            v.log_sample(SensorSample(t, i, "mox", 1.234 + i))
            v.log_observation(obs[i])
        if k % bank_every == 0:
            v.log_bank(bank, k)
            v.log_command(t, P[0], k)
    v.close()
    return (time.perf_counter() - t0) / n


def run_naive_scalars(arm, inp, n, path: Path) -> float:
    """Per-sample rr.log of the 8 scalars a step has, for comparison with the buffered path."""
    rec = rr.RecordingStream("bench_naive")
    rec.save(str(path))
    t0 = time.perf_counter()
    for k in range(n):
        t, q, P, odo = step_work(arm, inp, k)
        obs, bank, _ = step_records(k, t, q, P, odo, inp, arm)
        rec.set_time("trial_time", duration=t)
        for i in range(2):
            rec.log(f"signals/raw/s{i}", rr.Scalars(1.234 + i))
            rec.log(f"signals/filtered/s{i}", rr.Scalars(obs[i].value))
            rec.log(f"signals/rssi/s{i}", rr.Scalars(obs[i].rssi))
            rec.log(f"signals/bout/s{i}", rr.Scalars(float(obs[i].bout)))
    rec.flush()
    rec.disconnect()
    return (time.perf_counter() - t0) / n


def main() -> None:
    arm = ArmModel.default()
    inp = make_inputs(arm, N_STEPS)
    tmp = Path(tempfile.mkdtemp(prefix="bench_viz_"))
    bare, full, bank10, naive = [], [], [], []
    for r in range(3):
        bare.append(run_bare(arm, inp, N_STEPS))
        full.append(run_viz(arm, inp, N_STEPS, tmp / f"f{r}.rrd"))
        bank10.append(run_viz(arm, inp, N_STEPS, tmp / f"b{r}.rrd", bank_every=10))
        naive.append(run_naive_scalars(arm, inp, N_STEPS, tmp / f"n{r}.rrd"))
    b, f, b10, nv = (float(np.median(x)) for x in (bare, full, bank10, naive))
    t0 = time.perf_counter()
    with TrialViz(VizConfig(rrd_path=str(tmp / "mesh.rrd"))) as v:
        v.log_arm()
    mesh_s = time.perf_counter() - t0
    figures = {
        "n_steps": N_STEPS,
        "bare_step_us": b * 1e6,
        "viz_step_us": f * 1e6,
        "viz_overhead_us_per_step": (f - b) * 1e6,
        "ratio_viz_to_bare": f / b,
        "viz_bank_every_10_step_us": b10 * 1e6,
        "viz_bank_every_10_overhead_us_per_step": (b10 - b) * 1e6,
        "ratio_viz_bank_every_10_to_bare": b10 / b,
        "naive_scalars_only_step_us": nv * 1e6,
        "naive_scalars_overhead_us_per_step": (nv - b) * 1e6,
        "rrd_bytes_per_step": (tmp / "f0.rrd").stat().st_size / N_STEPS,
        "urdf_with_meshes_once_s": mesh_s,
        "urdf_with_meshes_rrd_bytes": (tmp / "mesh.rrd").stat().st_size,
    }
    for k, val in figures.items():
        print(f"{k}: {val}")
    write("viz", figures)


if __name__ == "__main__":
    main()
