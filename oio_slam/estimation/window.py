"""ChunkWindow: which factors are in iSAM2, and the move of old readings into chunk factors.

The online smoother keeps poses in a fixed-lag window. Before a pose leaves it (at half the
window's age) its RSSI factors are removed from iSAM2 and their readings re-added as one
nonlinear chunk factor per landmark on (L, A) with the sensor position fixed at the pose's
estimate (oio_slam.factors.RssiChunk, the rows of rssi_batch_factor in a compressed factor
whose size does not grow with them; under the AR(1) residual model
oio_slam.factors.rssi_ar1_batch_factor, each row keeping its reading's chain link); the pose
then leaves with its odometry factors only. This module holds that bookkeeping: each live
factor, the RSSI reading behind each per-reading factor (:class:`FactorSlot`) and each
landmark's chunk (:class:`ChunkSlot`), with their iSAM2 factor indices once the smoother has
taken them. No optimisation happens here.

Under the summed measurement (isam2.measurement = "sum") a reading's factor is on its pose and
on every landmark it is weighed against; in a finite window one factor holds every such reading
of a pose (a :class:`PoseSlot` of :class:`SumReading`'s,
oio_slam.factors.rssi.rssi_sum_pose_factor; the full smoother keeps one
oio_slam.factors.rssi_sum_factor per reading). They freeze as the others do, into one chunk per
landmark set (:class:`SumChunkSlot`, oio_slam.factors.rssi_sum_batch_factor on the (L_j, A_j) of
the set, each row keeping its fixed background): a summed row depends on the set jointly, so it
cannot be split into per-landmark chunks. A landmark the mirror pruning removed leaves the sum
of the rows that name it at the next freeze (its chunks are rebuilt on the set without it; a
row left with no landmark is dropped, as a pruned landmark's readings are under "one").

Under the inflated residual model (independent readings) in a finite window a pose's readings
are not one factor each but one factor together (:class:`PoseSlot`,
oio_slam.factors.rssi.rssi_pose_factor): the same Gaussian factor and error as the per-reading
factors, in one Python call instead of one per reading (GTSAM's dogleg evaluates every factor
at the linearisation point and at its trial point on each update, and copies the Values into
each Python call). The AR(1) model and the full smoother (no window) keep one factor per
reading.

The two sensors' simultaneous pair (config.pair.mode = "pair"): a pair factor
(oio_slam.factors.pair.rssi_pair_factor, :class:`PairSlot`) freezes like a reading, into
its landmark's pair chunk (oio_slam.factors.pair.PairChunk on (L, A[, B]), one per landmark
beside its chunk of single readings): the exact square root of the frozen pairs' rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import gtsam
import numpy as np

from oio_slam.estimation.ar1 import Ar1Link
from oio_slam.estimation.config import EstimatorConfig
from oio_slam.factors import Ar1Rows, RssiChunk, rssi_ar1_batch_factor, rssi_sum_batch_factor
from oio_slam.factors.keys import N_KEY, A, B, L, X
from oio_slam.factors.pair import PairChunk
from oio_slam.factors.rssi import (
    PoseReadings,
    SumPoseReadings,
    rssi_pose_factor,
    rssi_sum_pose_factor,
)
from oio_slam.models.pair import PairModel

_MIN_TRIM = 256  # live factors below which trim() does not filter


@dataclass(slots=True, eq=False)
class FactorSlot:
    """One RSSI reading's factor: step k, landmark j, sensor i, reading rssi [dB], the factor,
    its iSAM2 index once added (None before), its AR(1) chain link (None: a reading
    weighed as independent, the inflated model or a non-detection), and the factor sigma it
    was weighed with [dB] (None: rssi.factor_sigma_db). Compared by identity."""

    k: int
    j: int
    i: int
    rssi: float
    factor: gtsam.NonlinearFactor
    isam_index: int | None = None
    link: Ar1Link | None = None
    sigma_db: float | None = None


@dataclass(frozen=True, slots=True)
class ChunkRow:
    """One reading of a chunk: sensor position (3,) [m] (fixed), rssi [dB], its AR(1) link
    (None: weighed as independent) and its factor sigma [dB] (None: rssi.factor_sigma_db; a
    heteroscedastic model keeps the sigma the reading was given on arrival); under the summed
    measurement its fixed background [dB] (None: none)."""

    position_m: np.ndarray
    rssi: float
    link: Ar1Link | None = None
    sigma_db: float | None = None
    background_db: float | None = None


@dataclass(slots=True, eq=False)
class ChunkSlot:
    """Landmark j's chunk factor and its iSAM2 index once added. Compared by identity."""

    j: int
    factor: gtsam.NonlinearFactor
    isam_index: int | None = None


@dataclass(frozen=True, slots=True)
class WindowReading:
    """One reading in a pose factor: step k, landmark j, sensor i, reading rssi [dB] and the
    factor sigma it was weighed with [dB] (None: rssi.factor_sigma_db)."""

    k: int
    j: int
    i: int
    rssi: float
    sigma_db: float | None = None


@dataclass(slots=True, eq=False)
class PoseSlot:
    """The factor of independent readings of step k added in one update (one pose's
    rssi_pose_factor, or under the summed measurement rssi_sum_pose_factor), those readings,
    and its iSAM2 index once added. Compared by identity."""

    k: int
    factor: gtsam.NonlinearFactor
    readings: tuple[WindowReading, ...] | tuple[SumReading, ...]
    isam_index: int | None = None


@dataclass(frozen=True, slots=True)
class SumReading:
    """One reading under the summed measurement: step k, the landmarks js it is weighed
    against, sensor i, reading rssi [dB], its fixed background [dB] (None: none) and the
    factor sigma it was weighed with [dB] (None: rssi.factor_sigma_db)."""

    k: int
    js: tuple[int, ...]
    i: int
    rssi: float
    background_db: float | None = None
    sigma_db: float | None = None


@dataclass(slots=True, eq=False)
class SumChunkSlot:
    """The summed chunk factor of landmark set js and its iSAM2 index once added. Compared by
    identity."""

    js: tuple[int, ...]
    factor: gtsam.NonlinearFactor
    isam_index: int | None = None


@dataclass(slots=True, eq=False)
class PairSlot:
    """One pair factor: step k, landmark j, the paired sensors i0, i1 and their readings z0,
    z1 [dB] (in pair.sensors order), the factor, its iSAM2 index once added. Compared by
    identity."""

    k: int
    j: int
    i0: int
    i1: int
    z0: float
    z1: float
    factor: gtsam.NonlinearFactor
    isam_index: int | None = None


@dataclass(slots=True, eq=False)
class PairChunkSlot:
    """Landmark j's pair chunk factor and its iSAM2 index once added. Compared by
    identity."""

    j: int
    factor: gtsam.NonlinearFactor
    isam_index: int | None = None


@dataclass(slots=True, eq=False)
class LiveFactor:
    """A factor given to iSAM2 and not removed since; slot: the reading or chunk it carries."""

    factor: gtsam.NonlinearFactor
    slot: FactorSlot | ChunkSlot | PoseSlot | SumChunkSlot | PairSlot | PairChunkSlot | None = None


Slot = FactorSlot | ChunkSlot | PoseSlot | SumChunkSlot | PairSlot | PairChunkSlot


_Slot = TypeVar("_Slot", FactorSlot, PoseSlot, PairSlot)


def _retire(slots: list[_Slot], remove: list[int], removed: set) -> list[_Slot]:
    """The slots leave the window: their iSAM2 indices go into remove, the slots into removed;
    returns the slots."""
    for slot in slots:
        assert slot.isam_index is not None  # registered when its factor was added
        remove.append(slot.isam_index)
        removed.add(slot)
    return slots


class ChunkWindow:
    """The live factors of the online smoother and the freeze-to-chunk rule.

    lag_s: the smoother's lag [s]; freezing is active only with a finite config.isam2.window_s.
    """

    def __init__(self, config: EstimatorConfig, lag_s: float) -> None:
        self.config = config
        self.lag_s = lag_s
        self.active = math.isfinite(config.isam2.window_s)
        self.live: list[LiveFactor] = []
        self.t_of_k: dict[int, float] = {}
        self.n_frozen_poses = 0
        self._pending: list[tuple[int, Slot]] = []  # (graph position, slot)
        self._by_k: dict[int, list[FactorSlot]] = {}  # registered readings per pose
        self._unfrozen: list[int] = []  # poses k with RSSI factors still in iSAM2
        self._chunk_rows: dict[int, list[ChunkRow]] = {}  # j -> every row of its AR(1) chunk
        # j -> its chunk's rows under the inflated model, extended at every freeze; its
        # successive factors share their evaluations (oio_slam.factors.RssiChunk)
        self._chunks: dict[int, RssiChunk] = {}
        self._chunk: dict[int, ChunkSlot] = {}  # j -> its registered chunk
        self._trim_at = _MIN_TRIM  # trim() filters the live factors once they are this many
        # the inflated model in a finite window: one factor per pose for its readings (see
        # the module docstring)
        self.per_pose = self.active and not config.rssi.ar1
        # k -> readings of step k not yet in a factor (the next flush() makes it)
        self._new: dict[int, tuple[PoseReadings, list[WindowReading]]] = {}
        self._pose_slots: dict[int, list[PoseSlot]] = {}  # registered pose factors per k
        # the summed measurement: readings of step k not yet in a factor, each landmark set's
        # chunk rows and its registered chunk
        self._sum_new: dict[int, tuple[SumPoseReadings, list[SumReading]]] = {}
        self._sum_rows: dict[tuple[int, ...], list[ChunkRow]] = {}
        self._sum_chunk: dict[tuple[int, ...], SumChunkSlot] = {}
        # the pair observation: its model, the registered pair factors per k, each landmark's
        # pair chunk and its registered factor
        self.pair = (
            PairModel(config.rssi, config.pair.noise)
            if config.pair.on and config.pair.noise is not None
            else None
        )
        self._pair_by_k: dict[int, list[PairSlot]] = {}
        self._pair_chunks: dict[int, PairChunk] = {}
        self._pair_chunk: dict[int, PairChunkSlot] = {}

    # -- adding ------------------------------------------------------------------------------
    def add(
        self,
        graph: gtsam.NonlinearFactorGraph,
        f: gtsam.NonlinearFactor,
        slot: Slot | None = None,
    ) -> None:
        """Add f to this update's graph and to the live factors (slot: what it carries)."""
        if slot is not None:
            self._pending.append((graph.size(), slot))
        graph.add(f)
        self.live.append(LiveFactor(f, slot))

    def note_pose(self, k: int, t_s: float) -> None:
        self.t_of_k[k] = t_s

    def add_reading(self, k: int, j: int, i: int, rssi: float, sigma_db: float | None) -> None:
        """Queue an independent reading (sensor i at step k on landmark j, rssi [dB], factor
        sigma sigma_db [dB] or None for rssi.factor_sigma_db) for step k's pose factor (per_pose
        windows only), which the next :meth:`flush` adds."""
        cfg = self.config
        new = self._new.get(k)
        if new is None:
            new = (PoseReadings(X(k), cfg.rssi, cfg.robust.kernel, cfg.robust_factor_k), [])
            self._new[k] = new
        het = cfg.rssi.heteroscedastic
        sigma = cfg.rssi.factor_sigma_db if sigma_db is None or not het else sigma_db
        new[0].add(L(j), A(j), cfg.mounts[i], rssi, sigma)
        new[1].append(WindowReading(k, j, i, rssi, sigma_db))

    def add_sum_reading(self, rd: SumReading) -> None:
        """Queue a summed reading for its pose's factor (per_pose windows only), which the next
        :meth:`flush` adds."""
        cfg = self.config
        new = self._sum_new.get(rd.k)
        if new is None:
            pr = SumPoseReadings(X(rd.k), cfg.rssi, cfg.robust.kernel, cfg.robust_factor_k)
            new = (pr, [])
            self._sum_new[rd.k] = new
        het = cfg.rssi.heteroscedastic
        sigma = cfg.rssi.factor_sigma_db if rd.sigma_db is None or not het else rd.sigma_db
        pairs = [(L(j), A(j)) for j in rd.js]
        new[0].add(pairs, cfg.mounts[rd.i], rd.rssi, sigma, rd.background_db)
        new[1].append(rd)

    def pose_readings(self, k: int) -> list[WindowReading]:
        """The independent readings of step k in pose factors (none once frozen)."""
        out = [
            r
            for slot in self._pose_slots.get(k, [])
            for r in slot.readings
            if isinstance(r, WindowReading)
        ]
        return out + (list(self._new[k][1]) if k in self._new else [])

    def flush(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """Add the queued readings' pose factors to this update's graph."""
        n_key = N_KEY if self.config.isam2.estimate_n else None
        for k, (pr, readings) in sorted(self._new.items()):
            f = rssi_pose_factor(pr, n_key)
            self.add(graph, f, PoseSlot(k, f, tuple(readings)))
        self._new.clear()
        for k, (spr, sum_readings) in sorted(self._sum_new.items()):
            f = rssi_sum_pose_factor(spr)
            self.add(graph, f, PoseSlot(k, f, tuple(sum_readings)))
        self._sum_new.clear()

    # -- freezing ----------------------------------------------------------------------------
    def freeze(
        self,
        graph: gtsam.NonlinearFactorGraph,
        t_s: float,
        estimate: gtsam.Values,
        pruned: set[int],
    ) -> list[int]:
        """Move the RSSI readings of poses older than half the window into chunk factors on
        (L, A); returns the iSAM2 factor indices to remove. Runs once a quarter window of
        poses is due, so chunks hold many readings."""
        if not self.active:
            return []
        age = 0.5 * self.lag_s
        due = [k for k in self._unfrozen if t_s - self.t_of_k[k] >= age]
        if not due or t_s - self.t_of_k[due[0]] < age + 0.25 * self.lag_s:
            return []
        mounts = self.config.mounts
        rows: dict[int, list[ChunkRow]] = {}
        sum_rows: dict[tuple[int, ...], list[ChunkRow]] = {}
        remove: list[int] = []
        removed: set[FactorSlot | PoseSlot | PairSlot] = set()
        pair_rows: dict[int, list[tuple[np.ndarray, tuple[float, float]]]] = {}
        for k in due:
            pose = estimate.atPose3(X(k))
            for pslot in _retire(self._pair_by_k.pop(k, []), remove, removed):
                if pslot.j in pruned:
                    continue
                sensors = np.array(
                    [pose.compose(mounts[i]).translation() for i in (pslot.i0, pslot.i1)]
                )
                pair_rows.setdefault(pslot.j, []).append((sensors, (pslot.z0, pslot.z1)))
            for slot in _retire(self._by_k.pop(k, []), remove, removed):
                if slot.j in pruned:
                    continue
                p = pose.compose(mounts[slot.i]).translation()
                rows.setdefault(slot.j, []).append(ChunkRow(p, slot.rssi, slot.link, slot.sigma_db))
            for ps in _retire(self._pose_slots.pop(k, []), remove, removed):
                for rd in ps.readings:
                    if isinstance(rd, SumReading):  # the summed measurement's rows
                        js = tuple(j for j in rd.js if j not in pruned)
                        if js:
                            p = pose.compose(mounts[rd.i]).translation()
                            row = ChunkRow(p, rd.rssi, None, rd.sigma_db, rd.background_db)
                            sum_rows.setdefault(js, []).append(row)
                        continue
                    if rd.j in pruned:
                        continue
                    p = pose.compose(mounts[rd.i]).translation()
                    rows.setdefault(rd.j, []).append(ChunkRow(p, rd.rssi, None, rd.sigma_db))
        due_set = set(due)
        self._unfrozen = [k for k in self._unfrozen if k not in due_set]
        self.n_frozen_poses += len(due)
        self.live = [lf for lf in self.live if lf.slot not in removed]
        for j, new_rows in rows.items():
            remove += self.extend_chunk(graph, j, new_rows)
        for j, pairs in pair_rows.items():
            remove += self.extend_pair_chunk(graph, j, pairs)
        remove += self._rekey_sum_chunks(graph, pruned, sum_rows)
        for js, new_sum_rows in sum_rows.items():
            remove += self.extend_sum_chunk(graph, js, new_sum_rows)
        return remove

    def _take_out(self, old: ChunkSlot | SumChunkSlot | PairChunkSlot | None) -> list[int]:
        """A registered chunk leaves the live factors: its iSAM2 index to remove (none for
        None)."""
        if old is None:
            return []
        assert old.isam_index is not None  # registered when its factor was added
        self.live = [lf for lf in self.live if lf.factor is not old.factor]
        return [old.isam_index]

    def _rekey_sum_chunks(
        self,
        graph: gtsam.NonlinearFactorGraph,
        pruned: set[int],
        sum_rows: dict[tuple[int, ...], list[ChunkRow]],
    ) -> list[int]:
        """Take the summed chunks that name a pruned landmark out (returns their iSAM2
        indices); their rows join sum_rows under the set without it (none left: dropped)."""
        remove: list[int] = []
        for js in [js for js in self._sum_rows if pruned.intersection(js)]:
            old_rows = self._sum_rows.pop(js)
            remove += self._take_out(self._sum_chunk.pop(js, None))
            keep = tuple(j for j in js if j not in pruned)
            if keep:
                sum_rows.setdefault(keep, []).extend(old_rows)
        return remove

    def extend_sum_chunk(
        self, graph: gtsam.NonlinearFactorGraph, js: tuple[int, ...], rows: list[ChunkRow]
    ) -> list[int]:
        """Append summed readings to the chunk of landmark set js (one per set, replaced by a
        longer one); returns the iSAM2 index of the factor it replaces, if any."""
        cfg = self.config
        all_rows = self._sum_rows.setdefault(js, [])
        all_rows.extend(rows)
        remove = self._take_out(self._sum_chunk.pop(js, None))
        far = cfg.rssi.factor_sigma_db
        het = cfg.rssi.heteroscedastic
        f = rssi_sum_batch_factor(
            tuple(key for j in js for key in (L(j), A(j))),
            np.array([r.position_m for r in all_rows], dtype=np.float64).reshape(-1, 3),
            np.array([r.rssi for r in all_rows], dtype=np.float64),
            cfg.rssi,
            cfg.robust.kernel,
            cfg.robust_factor_k,
            np.array([far if r.sigma_db is None or not het else r.sigma_db for r in all_rows]),
            np.array([-math.inf if r.background_db is None else r.background_db for r in all_rows]),
        )
        self.add(graph, f, SumChunkSlot(js, f))
        return remove

    def extend_pair_chunk(
        self,
        graph: gtsam.NonlinearFactorGraph,
        j: int,
        pairs: list[tuple[np.ndarray, tuple[float, float]]],
    ) -> list[int]:
        """Append frozen pairs ((2, 3) sensor positions [m], (z0, z1) [dB]) to landmark j's
        pair chunk, replacing its factor by the longer one; returns the iSAM2 index of the
        factor it replaces, if any."""
        assert self.pair is not None  # pair slots exist only with the pair on
        chunk = self._pair_chunks.get(j)
        if chunk is None:
            with_b = self.pair.noise.difference_offset_sigma_db > 0.0
            chunk = PairChunk((L(j), A(j)) + ((B(j),) if with_b else ()), self.pair)
            self._pair_chunks[j] = chunk
        chunk.extend(np.array([p for p, _ in pairs]), np.array([z for _, z in pairs]))
        remove = self._take_out(self._pair_chunk.pop(j, None))
        f = chunk.factor()
        self.add(graph, f, PairChunkSlot(j, f))
        return remove

    def extend_chunk(
        self, graph: gtsam.NonlinearFactorGraph, j: int, rows: list[ChunkRow]
    ) -> list[int]:
        """Append readings to landmark j's chunk factor (one per landmark, replaced by a longer
        one); returns the iSAM2 index of the factor it replaces, if any."""
        if self.config.rssi.ar1:
            all_rows = self._chunk_rows.setdefault(j, [])
            all_rows.extend(rows)
        else:
            all_rows = rows
            self._extend_chunk_rows(j, rows)
        remove = self._take_out(self._chunk.pop(j, None))
        f = self._chunk_factor(j, all_rows)
        self.add(graph, f, ChunkSlot(j, f))
        return remove

    def _chunk_factor(self, j: int, rows: list[ChunkRow]) -> gtsam.CustomFactor:
        """Landmark j's chunk factor over all its rows: under the inflated model its
        RssiChunk's compressed factor (the rows of rssi_batch_factor, each whitened by the
        sigma it was given on arrival), under the AR(1) model rssi_ar1_batch_factor over rows
        (chain links with their innovation sigma and a kernel of robust.k of them;
        independent rows as in the inflated model)."""
        cfg = self.config
        keys = (L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
        if not cfg.rssi.ar1:
            return self._chunks[j].factor()
        pos = np.array([r.position_m for r in rows])
        z = np.array([r.rssi for r in rows])
        links = [r.link for r in rows]
        ends = [None if lk is None else lk.prev for lk in links]
        ar1_rows = Ar1Rows(
            positions_m=pos,
            rssi_db=z,
            prev_positions_m=np.array(
                [
                    r.position_m if e is None else e.position_m
                    for r, e in zip(rows, ends, strict=True)
                ]
            ),
            prev_rssi_db=np.array(
                [r.rssi if e is None else e.rssi for r, e in zip(rows, ends, strict=True)]
            ),
            coefficient=np.array([0.0 if lk is None else lk.coefficient for lk in links]),
            sigma_db=np.array(
                [cfg.rssi.factor_sigma_db if lk is None else lk.sigma_db for lk in links]
            ),
            kernel_k=np.array(
                [cfg.robust_factor_k if lk is None else cfg.robust.k for lk in links]
            ),
        )
        return rssi_ar1_batch_factor(keys, ar1_rows, cfg.rssi, cfg.robust.kernel)

    def _extend_chunk_rows(self, j: int, rows: list[ChunkRow]) -> None:
        """Append rows to landmark j's RssiChunk (a row without a sigma of its own, or any row
        of a constant model, gets rssi.factor_sigma_db)."""
        cfg = self.config
        chunk = self._chunks.get(j)
        if chunk is None:
            keys = (L(j), A(j)) + ((N_KEY,) if cfg.isam2.estimate_n else ())
            chunk = RssiChunk(keys, cfg.rssi, cfg.robust.kernel, cfg.robust_factor_k)
            self._chunks[j] = chunk
        far = cfg.rssi.factor_sigma_db
        het = cfg.rssi.heteroscedastic
        chunk.extend(
            np.array([r.position_m for r in rows], dtype=np.float64).reshape(-1, 3),
            np.array([r.rssi for r in rows], dtype=np.float64),
            np.array(
                [far if r.sigma_db is None or not het else r.sigma_db for r in rows],
                dtype=np.float64,
            ),
        )

    # -- registration ------------------------------------------------------------------------
    def take_pending(self) -> list[tuple[int, Slot]]:
        """The slots added since the last update, with their positions in its graph."""
        pending, self._pending = self._pending, []
        return pending

    def register(self, new_indices, pending: list[tuple[int, Slot]]) -> None:
        """Record the iSAM2 indices (new_indices[graph position]) of the slots just added."""
        if not self.active:
            return
        ks = set()
        for pos, slot in pending:
            slot.isam_index = int(new_indices[pos])
            if isinstance(slot, FactorSlot):
                self._by_k.setdefault(slot.k, []).append(slot)
                ks.add(slot.k)
            elif isinstance(slot, PoseSlot):
                self._pose_slots.setdefault(slot.k, []).append(slot)
                ks.add(slot.k)
            elif isinstance(slot, ChunkSlot):
                self._chunk[slot.j] = slot
            elif isinstance(slot, SumChunkSlot):
                self._sum_chunk[slot.js] = slot
            elif isinstance(slot, PairSlot):
                self._pair_by_k.setdefault(slot.k, []).append(slot)
                ks.add(slot.k)
            elif isinstance(slot, PairChunkSlot):
                self._pair_chunk[slot.j] = slot
        self._unfrozen = sorted(set(self._unfrozen) | ks)

    def forget_indices(self) -> None:
        """A new smoother: every registered index is void (the caller re-registers)."""
        self._by_k.clear()
        self._chunk.clear()
        self._unfrozen.clear()
        self._pose_slots.clear()
        self._sum_chunk.clear()
        self._pair_by_k.clear()
        self._pair_chunk.clear()

    def trim(self, estimate: gtsam.Values) -> None:
        """Drop live factors on marginalised variables once the list has doubled since the
        last trim (the freeze scans it: kept near the window's size, amortised O(1))."""
        if len(self.live) > self._trim_at and self.active:
            self.live = [
                lf for lf in self.live if all(estimate.exists(key) for key in lf.factor.keys())
            ]
            self._trim_at = max(_MIN_TRIM, 2 * len(self.live))
