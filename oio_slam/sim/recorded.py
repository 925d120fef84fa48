"""A recorded plume world: a gridded concentration time series played back as a PlumeModel.

File format (NumPy ``.npz``, loaded with ``allow_pickle=False``):

    t_s       (T,)          frame times [s] of the plume's own clock, strictly increasing
    x_m, y_m, z_m (X,), (Y,), (Z,)  grid axes, world frame (robot base, z up) [m], strictly
                            increasing, each at least 2 long
    c_ppm     (T, X, Y, Z)  concentration [ppm], finite and >= 0
    sources_m (K, 3)        true source positions [m]; row 0 is the target

Playback: trilinear in space; in time linear between frames (``time_interp="linear"``) or the
nearest frame (``"nearest"``). Outside the grid the air is clean (0 ppm). Before the first
frame the first frame holds; after the last frame the recording loops (``after_end="loop"``:
time wraps modulo the recording's span), holds its last frame (``"hold"``) or raises a
:class:`~oio_slam.errors.PlumeError` (``"error"``). The simulator queries plume time
``preroll_s + t`` (the scenario's pre-roll), so a recording meant for the 30 s pre-roll and
60 s trials spans plume times 30-90 s.

Command line: ``--plume oio_slam.sim.recorded:factory`` plays the file named by the
environment variable ``OIO_SLAM_PLUME_FILE`` (default: the packaged sample
``oio_slam/data/plumes/puff_default.npz``, recorded from the built-in puff model on the
default scenario by ``scripts/record_plume.py``). With ``after_end="loop"`` (the default) the
seed shifts where in the recording a trial starts, so different seeds see different plume
histories of the same world.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np

from oio_slam.errors import PlumeError

ENV_VAR = "OIO_SLAM_PLUME_FILE"
_KEYS = ("t_s", "x_m", "y_m", "z_m", "c_ppm", "sources_m")


def _axis(name: str, a: np.ndarray, where: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1 or a.size < 2 or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
        raise PlumeError(
            f"{where}: {name} must be a finite, strictly increasing 1-D array of at "
            f"least 2 values, got shape {a.shape}"
        )
    return a


class RecordedPlume:
    """Plays a gridded concentration time series (module docstring) through the PlumeModel
    protocol. t_offset_s is added to every query time (where in the recording to start)."""

    def __init__(
        self,
        *,
        t_s: np.ndarray,
        x_m: np.ndarray,
        y_m: np.ndarray,
        z_m: np.ndarray,
        c_ppm: np.ndarray,
        sources_m: np.ndarray,
        time_interp: str = "linear",
        after_end: str = "loop",
        t_offset_s: float = 0.0,
        name: str = "recording",
    ) -> None:
        if time_interp not in ("linear", "nearest"):
            raise PlumeError(f"time_interp must be 'linear' or 'nearest', got {time_interp!r}")
        if after_end not in ("loop", "hold", "error"):
            raise PlumeError(f"after_end must be 'loop', 'hold' or 'error', got {after_end!r}")
        if not math.isfinite(t_offset_s):
            raise PlumeError("t_offset_s must be finite")
        t = np.asarray(t_s, dtype=np.float64)
        if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise PlumeError(
                f"{name}: t_s must be a finite, strictly increasing 1-D array, got shape {t.shape}"
            )
        self.t_s = t
        self.axes = tuple(_axis(k, a, name) for k, a in (("x_m", x_m), ("y_m", y_m), ("z_m", z_m)))
        c = np.asarray(c_ppm)
        shape = (t.size,) + tuple(a.size for a in self.axes)
        if c.shape != shape:
            raise PlumeError(
                f"{name}: c_ppm has shape {c.shape}; with these axes it must be "
                f"(T, X, Y, Z) = {shape}"
            )
        c = c.astype(np.float64)
        if not np.all(np.isfinite(c)) or np.any(c < 0):
            raise PlumeError(f"{name}: c_ppm must be finite and >= 0 ppm")
        self.c_ppm = c
        src = np.asarray(sources_m, dtype=np.float64)
        if src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 1 or not np.all(np.isfinite(src)):
            raise PlumeError(
                f"{name}: sources_m must be a finite (K, 3) array with K >= 1, "
                f"got shape {src.shape}"
            )
        self.sources_m = src
        self.time_interp = time_interp
        self.after_end = after_end
        self.t_offset_s = float(t_offset_s)
        self.name = name

    @classmethod
    def from_npz(cls, path: str | Path, **kw) -> RecordedPlume:
        """Load a recording (module docstring); kw: time_interp, after_end, t_offset_s."""
        p = Path(path)
        if not p.is_file():
            raise PlumeError(
                f"recorded plume file {p} does not exist; set {ENV_VAR} to an .npz "
                "with t_s, x_m, y_m, z_m, c_ppm, sources_m"
            )
        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in _KEYS if k not in data.files]
                if missing:
                    raise PlumeError(
                        f"recorded plume {p} lacks {missing}; it needs the arrays {list(_KEYS)}"
                    )
                arrays = {k: data[k] for k in _KEYS}
        except PlumeError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise PlumeError(
                f"cannot read recorded plume {p} ({e}); it must be a NumPy .npz file"
            ) from e
        return cls(**arrays, name=str(p), **kw)

    @property
    def span_s(self) -> float:
        """Recording length t_s[-1] - t_s[0] [s]."""
        return float(self.t_s[-1] - self.t_s[0])

    def _frame_time(self, t_s: float) -> float:
        t = t_s + self.t_offset_s
        t0, t1 = float(self.t_s[0]), float(self.t_s[-1])
        if t <= t1:
            return max(t, t0)
        if self.after_end == "hold":
            return t1
        if self.after_end == "loop" and self.span_s > 0:
            return t0 + (t - t0) % self.span_s
        if self.after_end == "loop":
            return t0
        raise PlumeError(
            f"{self.name}: query time {t:.3f} s is past the recording's end "
            f"({t1:.3f} s); record longer or use after_end='loop' or 'hold'"
        )

    def _spatial(self, frame: int, points: np.ndarray) -> np.ndarray:
        """Trilinear interpolation of frame at points (N, 3); 0 outside the grid."""
        idx, frac = [], []
        inside = np.ones(points.shape[0], dtype=bool)
        for d, a in enumerate(self.axes):
            v = points[:, d]
            inside &= (v >= a[0]) & (v <= a[-1])
            i = np.clip(np.searchsorted(a, v, side="right") - 1, 0, a.size - 2)
            f = np.clip((v - a[i]) / (a[i + 1] - a[i]), 0.0, 1.0)
            idx.append(i)
            frac.append(f)
        c = self.c_ppm[frame]
        out = np.zeros(points.shape[0])
        for dx in (0, 1):
            wx = frac[0] if dx else 1.0 - frac[0]
            for dy in (0, 1):
                wy = frac[1] if dy else 1.0 - frac[1]
                for dz in (0, 1):
                    wz = frac[2] if dz else 1.0 - frac[2]
                    out += wx * wy * wz * c[idx[0] + dx, idx[1] + dy, idx[2] + dz]
        return np.where(inside, out, 0.0)

    def concentration(self, t_s: float, points_m: np.ndarray) -> np.ndarray:
        """(N,) concentration [ppm] at points_m (N, 3) [m] at plume time t_s [s]."""
        p = np.asarray(points_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise PlumeError(f"points_m must have shape (N, 3), got {p.shape}")
        t = self._frame_time(float(t_s))
        j = int(np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, self.t_s.size - 1))
        if j == self.t_s.size - 1:
            return self._spatial(j, p)
        w = (t - self.t_s[j]) / (self.t_s[j + 1] - self.t_s[j])
        if self.time_interp == "nearest":
            return self._spatial(j + 1 if w >= 0.5 else j, p)
        c0 = self._spatial(j, p)
        return c0 if w <= 0 else (1.0 - w) * c0 + w * self._spatial(j + 1, p)


def default_file() -> Path:
    """The file ``factory`` plays: $OIO_SLAM_PLUME_FILE, else the packaged sample."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    from importlib import resources

    return Path(str(resources.files("oio_slam") / "data" / "plumes" / "puff_default.npz"))


def factory(seed: int) -> RecordedPlume:
    """``--plume oio_slam.sim.recorded:factory``: the recording of :func:`default_file`,
    looped, starting at a seed-drawn offset within it (seed 0: at its start)."""
    plume = RecordedPlume.from_npz(default_file())
    if seed:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 11]))
        plume.t_offset_s = float(rng.uniform(0.0, plume.span_s))
    return plume
