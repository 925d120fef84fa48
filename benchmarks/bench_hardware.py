"""Hardware-layer speed: SerialArm.read() (one 5-servo SYNC_READ) and a full read+command
cycle, through real pyserial to SimServoBus over a pty and in-process (oiosim://), and the
pure codec (encode SYNC_READ + parse 5 replies) as the baseline of the ratios.

Prints figures and writes out/bench/hardware.json. No wall time is asserted anywhere.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from oio_slam.hardware import feetech as ft
from oio_slam.hardware.arm import SerialArm
from oio_slam.hardware.sim_servo import SimServoBus
from oio_slam.testing import protocol_oiosim
from oio_slam.testing.pty import PtyDevice


def per_call_us(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def codec_cycle() -> None:
    ft.sync_read(56, 2, [1, 2, 3, 4, 5])
    p = ft.PacketParser()
    p.feed(_REPLIES)


_REPLIES = b"".join(ft.status(i, 0, b"\x00\x08") for i in range(1, 6))


def main() -> int:
    n = 2000
    res: dict[str, float] = {"codec_us": per_call_us(codec_cycle, n)}
    for transport in ("oiosim", "pty"):
        sim = SimServoBus()
        pty = None
        if transport == "pty":
            pty = PtyDevice(sim).start()
            url = pty.path
        else:
            url = protocol_oiosim.register("bench", sim)
        arm = SerialArm(url)
        q = np.zeros(5)
        res[f"{transport}_read_us"] = per_call_us(arm.read, n)
        res[f"{transport}_read_command_us"] = per_call_us(
            lambda: (arm.read(), arm.command(q)),  # noqa: B023 (called in this iteration)
            n // 2,
        )
        arm.close()
        if pty:
            pty.stop()
        else:
            protocol_oiosim.unregister("bench")
    for k in list(res):
        if k != "codec_us":
            res[k.replace("_us", "_x_codec")] = res[k] / res["codec_us"]
    for k, v in res.items():
        print(f"{k:32s} {v:10.2f}")
    out = Path("out/bench")
    out.mkdir(parents=True, exist_ok=True)
    (out / "hardware.json").write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
