"""Trial-log (MCAP) overhead per loop step, as a ratio to a bare loop doing the same work.

Each step does fixed kinematics work (ArmModel.positions + odometry with covariance) and,
in the logged variant, writes what the closed loop writes per step: 2 raw device lines,
1 joint state, 2 sensor samples, 2 observations, 1 estimator Step, 1 landmark bank of 3, 1
command. Also measures what a kill -9 costs with the default flush policy, the file size per
step, and read-back speed. Writes out/bench/log.json.

    .venv/bin/python benchmarks/bench_log.py
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from oio_slam.io import TrialLogReader, TrialLogWriter  # noqa: E402
from oio_slam.kinematics import ArmModel  # noqa: E402
from oio_slam.types import (  # noqa: E402
    JointState,
    Landmark,
    LandmarkBank,
    Observation,
    SensorSample,
    Step,
)

N_STEPS = 2000


def make_inputs(arm: ArmModel, n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    qs = rng.uniform(arm.lower_rad, arm.upper_rad, size=(n, arm.n_joints)) * 0.5
    covs = []
    for _ in range(3):
        A = rng.normal(size=(3, 3)) * 0.01
        covs.append(A @ A.T)
    return {"q": qs, "covs": covs, "dt": 0.01}


def step_work(arm: ArmModel, inp: dict, k: int):
    """The fixed per-step work: tool-point positions and odometry with covariance."""
    q = inp["q"][k]
    q0 = inp["q"][k - 1] if k else q
    t = k * inp["dt"]
    P = arm.positions(q)
    odo = arm.odometry(q0, q, t - inp["dt"], t) if k else None
    return t, q, P, odo


def step_records(k: int, t: float, q: np.ndarray, P: np.ndarray, odo, inp: dict, arm: ArmModel):
    obs = tuple(Observation(t, i, -3.0 + 0.001 * k, 0.2, 0.03, k % 50 == 0, 1.5) for i in range(2))
    bank = LandmarkBank(
        t,
        tuple(Landmark(j, P[0] + 0.1 * j, inp["covs"][j], 1.0, k, rank=j) for j in range(3)),
    )
    step = Step(k, t, arm.world_T_ee(q), odo, obs)
    return obs, bank, step


def run_bare(arm, inp, n):
    t0 = time.perf_counter()
    for k in range(n):
        t, q, P, odo = step_work(arm, inp, k)
        step_records(k, t, q, P, odo, inp, arm)
    return (time.perf_counter() - t0) / n


def run_logged(arm, inp, n, path, **kw):
    t0 = time.perf_counter()
    with TrialLogWriter(path, metadata={"bench": True}, **kw) as w:
        for k in range(n):
            t, q, P, odo = step_work(arm, inp, k)
            obs, bank, step = step_records(k, t, q, P, odo, inp, arm)
            w.write_raw("arm", b"\xff\xff\x01\x0b\x00\x38\x00\x08\x00\x00\x00\x00\xb3", t_s=t)
            w.write_raw("nose", f"M,{k},1.234,1.456,22.5,41.0\n".encode(), t_s=t)
            w.write_joint_state(JointState(t, q, (q * 651.9).astype(np.int64)))
            for i in range(2):
                w.write_sensor_sample(SensorSample(t, i, "mox", 1.234 + i, 22.5, 41.0))
                w.write_observation(obs[i])
            w.write_step(step)
            w.write_bank(bank)
            w.write_command(t, world_t_target=P[0], joint_target_rad=q, note="seek")
    return (time.perf_counter() - t0) / n


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from oio_slam.io import TrialLogWriter
    from oio_slam.types import JointState
    w = TrialLogWriter(
        sys.argv[1], metadata={}, chunk_size=int(sys.argv[2]), flush_interval_s=float(sys.argv[3])
    )
    k = 0; t0 = time.monotonic()
    while True:
        w.write_joint_state(JointState(k * 0.001, np.full(5, float(k))))
        k += 1
        if k % 100 == 0:
            sys.stdout.write(f"{k} {time.monotonic() - t0:.4f}\\n"); sys.stdout.flush()
            time.sleep(0.01)
    """
)


def crash_loss(tmp: Path, chunk_size: int, flush_interval_s: float, run_s: float = 3.0) -> dict:
    """kill -9 a writer after run_s; how many messages (and seconds of them) were lost."""
    p = tmp / f"kill_{chunk_size}_{flush_interval_s}.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(p), str(chunk_size), str(flush_interval_s)],
        stdout=subprocess.PIPE,
        text=True,
    )
    last = (0, 0.0)
    while True:
        line = proc.stdout.readline()
        if not line:
            break
        k, t = line.split()
        last = (int(k), float(t))
        if last[1] >= run_s:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n = len(TrialLogReader(p).joint_states())
    rate = last[0] / last[1]
    return {
        "chunk_size": chunk_size,
        "flush_interval_s": flush_interval_s,
        "written_at_least": last[0],
        "recovered": n,
        "lost": last[0] - n,
        "lost_s": (last[0] - n) / rate,
        "rate_msgs_per_s": rate,
    }


def main() -> None:
    arm = ArmModel.default()
    inp = make_inputs(arm, N_STEPS)
    tmp = Path(tempfile.mkdtemp(prefix="bench_log_"))
    bare, logged_zstd, logged_lz4 = [], [], []
    for r in range(3):
        bare.append(run_bare(arm, inp, N_STEPS))
        logged_zstd.append(run_logged(arm, inp, N_STEPS, tmp / f"z{r}.mcap"))
        logged_lz4.append(run_logged(arm, inp, N_STEPS, tmp / f"l{r}.mcap", compression="lz4"))
    b, z, l4 = (float(np.median(x)) for x in (bare, logged_zstd, logged_lz4))
    size = os.path.getsize(tmp / "z0.mcap")
    t0 = time.perf_counter()
    rd = TrialLogReader(tmp / "z0.mcap")
    n_read = rd.status.n_messages
    read_s = time.perf_counter() - t0
    crash = [crash_loss(tmp, 32 * 1024, 0.5), crash_loss(tmp, 32 * 1024, 0.25)]
    figures = {
        "n_steps": N_STEPS,
        "messages_per_step": 10,
        "bare_step_us": b * 1e6,
        "logged_step_zstd_us": z * 1e6,
        "logged_step_lz4_us": l4 * 1e6,
        "log_overhead_zstd_us_per_step": (z - b) * 1e6,
        "log_overhead_lz4_us_per_step": (l4 - b) * 1e6,
        "ratio_logged_zstd_to_bare": z / b,
        "ratio_logged_lz4_to_bare": l4 / b,
        "file_bytes_per_step_zstd": size / N_STEPS,
        "read_back_messages": n_read,
        "read_back_us_per_message": read_s / n_read * 1e6,
        "kill9": crash,
    }
    for k, v in figures.items():
        print(f"{k}: {v}")
    write("log", figures)


if __name__ == "__main__":
    main()
