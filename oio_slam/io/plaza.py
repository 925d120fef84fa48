"""The CMU Plaza range-only SLAM datasets shipped with the gtsam wheel (Plaza1, Plaza2).

Files: PlazaN_.mat holds DR (time [s], distance [m], heading change [rad]), TD (time,
sender, beacon id, range [m]), GT (time, x, y, heading) and TL (beacon id, x, y); PlazaN_DR.txt
and PlazaN_TD.txt hold DR and TD as text. 2-D: Pose2 robot poses and Point2 beacons.
GT has one row per pose: row 0 before the first DR step, row k at DR row k - 1. Only its
positions check an estimate: Plaza1's GT heading is the integrated DR heading itself (the
per-step differences are 1e-16 rad) and Plaza2's points opposite to the direction of travel.
This module loads them; the range-only SLAM on them is :mod:`oio_slam.app.plaza`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from oio_slam.errors import LogError


@dataclass(frozen=True, slots=True)
class PlazaData:
    """dr (M, 3), td (K, 4), gt (M + 1, 4) or None, tl (B, 3) or None; see module docstring."""

    name: str
    dr: np.ndarray
    td: np.ndarray
    gt: np.ndarray | None
    tl: np.ndarray | None


def _loadtxt(path: Path, cols: int) -> np.ndarray:
    try:
        a = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as e:
        raise LogError(f"cannot read {path}: {e}") from e
    if a.shape[1] != cols:
        raise LogError(f"{path}: expected {cols} columns, found {a.shape[1]}")
    return a


def load_plaza(name_or_path: str) -> PlazaData:
    """'Plaza1' / 'Plaza2' (from the gtsam wheel), a PlazaN_.mat path, or a PlazaN_DR.txt
    path with PlazaN_TD.txt beside it (ground truth from a PlazaN_.mat beside it, if any)."""
    import scipy.io

    p = Path(name_or_path)
    if not p.exists() and not p.suffix:
        try:
            p = Path(gtsam.findExampleDataFile(f"{name_or_path}_.mat"))
        except (RuntimeError, FileNotFoundError) as e:
            raise LogError(
                f"no Plaza dataset named {name_or_path!r}; use Plaza1, Plaza2 or a path"
            ) from e
    if not p.exists():
        raise LogError(f"{p} does not exist; give Plaza1, Plaza2, a PlazaN_.mat or a PlazaN_DR.txt")
    if p.suffix == ".mat":
        try:
            m = scipy.io.loadmat(p)
        except (OSError, ValueError) as e:
            raise LogError(f"cannot read {p}: {e}") from e
        missing = [k for k in ("DR", "TD") if k not in m]
        if missing:
            raise LogError(f"{p} lacks {missing}; is it a Plaza dataset?")
        name = p.name.removesuffix("_.mat")
        return PlazaData(
            name,
            np.asarray(m["DR"], float),
            np.asarray(m["TD"], float),
            np.asarray(m["GT"], float) if "GT" in m else None,
            np.asarray(m["TL"], float) if "TL" in m else None,
        )
    if p.name.endswith("_DR.txt"):
        stem = p.name.removesuffix("_DR.txt")
        td_path = p.with_name(f"{stem}_TD.txt")
        dr = _loadtxt(p, 3)
        td = _loadtxt(td_path, 4)
        mat = p.with_name(f"{stem}_.mat")
        gt = tl = None
        if mat.exists():
            full = load_plaza(str(mat))
            gt, tl = full.gt, full.tl
        return PlazaData(stem, dr, td, gt, tl)
    raise LogError(f"{p}: expected a PlazaN_.mat or PlazaN_DR.txt file")
