"""Record a plume world to the gridded NPZ format of oio_slam.sim.recorded, from the built-in
plume of a scenario (the packaged sample: the default scenario's puff plume, seed 0):

    python scripts/record_plume.py --out oio_slam/data/plumes/puff_default.npz

The grid covers the source and the plume's downwind side at --cell-m spacing, frames every
--dt-s of plume time from the pre-roll's end to the end of a trial (30-90 s for the paper's
protocol), stored as float16 (savez_compressed; 3 significant digits, values below 1e-4 ppm,
far under any sensor's detection level, stored as 0) to keep the sample small.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from oio_slam.sim.scenario import load_scenario
from oio_slam.sim.world import build_plume

OUT = Path(__file__).resolve().parent.parent / "oio_slam" / "data" / "plumes" / "puff_default.npz"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cell-m", type=float, default=0.05)
    ap.add_argument("--dt-s", type=float, default=1.0)
    ap.add_argument("--upwind-m", type=float, default=0.15, help="grid extent upwind of the source")
    ap.add_argument("--downwind-m", type=float, default=0.55, help="grid extent downwind")
    ap.add_argument("--side-m", type=float, default=0.30, help="grid half-width across the wind")
    ap.add_argument("--top-m", type=float, default=0.40, help="grid top (z) [m]")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    plume = build_plume(sc, args.seed)
    src = np.asarray(plume.sources_m, dtype=float)
    h = args.cell_m
    x = np.arange(src[0, 0] - args.upwind_m, src[0, 0] + args.downwind_m + 1e-9, h)
    y = np.arange(src[0, 1] - args.side_m, src[0, 1] + args.side_m + 1e-9, h)
    z = np.arange(0.0, args.top_m + 1e-9, h)
    gx, gy, gz = np.meshgrid(x, y, z, indexing="ij")
    pts = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    t0 = sc.protocol.preroll_s
    t = np.arange(t0, t0 + sc.protocol.time_limit_s + args.dt_s + 1e-9, args.dt_s)
    c = np.empty((t.size, x.size, y.size, z.size), dtype=np.float64)
    for k, tk in enumerate(t):
        c[k] = np.asarray(plume.concentration(float(tk), pts)).reshape(x.size, y.size, z.size)
    c[c < 1e-4] = 0.0
    c = np.minimum(c, float(np.finfo(np.float16).max)).astype(np.float16)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, t_s=t, x_m=x, y_m=y, z_m=z, c_ppm=c, sources_m=src)
    print(
        f"wrote {args.out}: {t.size} frames of {x.size}x{y.size}x{z.size} cells, "
        f"{args.out.stat().st_size / 1024:.0f} KB, peak {c.max():.3g} ppm"
    )


if __name__ == "__main__":
    main()
