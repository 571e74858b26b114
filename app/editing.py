"""The editing model: per-point part labels over superpoints, edit commands, undo/redo, autosave.

Plain Python over numpy, no viser: the UI, the tests and the simulated annotator run this same
code. Every command takes the session lock (viser runs callbacks in a thread pool, and two tabs
on one scan share one session), records a reversible change and schedules an autosave.

LOGODDS_MAX (a cap on a detector's per-point log-odds) is measured in docs/region.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from app.autosave import Autosaver, restore
from app.history import MAX_UNDO, Change, History  # noqa: F401 (re-exported)
from app.session_lock import SessionLock
from app.tally import InstanceTally
from app.labels import _components, _members, global_instances, majority_labels  # noqa: F401 (re-exported)
from pipeline.errors import ScanError
from pipeline.scan import Scan
from pipeline.segmentation import Segmentation
from pipeline.region import RegionCache, compute_levels, negative_region, part_logodds, positive_region
from pipeline.region import region as region_of
from pipeline.repeats import find_copies, finish_copies
import pipeline.click_rules as click_rules
import pipeline.region as region_mod
from pipeline.superpoints import Superpoints

Recut = Callable[[Scan, float], Superpoints]  # (scan, reg) -> superpoints
REPEAT_OVER_PROPOSED = True  # "Label copies" may take points of proposals not yet confirmed
REPEAT_SOLVE = False  # ... and finishes each copy on the region graph: a solve seeded at its core, the copy as its base
REPEAT_AGREE = 0.6  # ... keeping the solved region only where it agrees with the copy this much (IoU)
REPEAT_DROP = False  # ... and dropping a copy it disagrees with (the region graph sees no part there)
LOGODDS_MAX = 2.0  # a detector's per-point log-odds count in region clicks up to this (above 1 / region.PROB a point is free at any size price)


@dataclass(frozen=True)
class Seeds:
    """One instance's region clicks: positive and negative point indices, and the points it held
    before its first region click (a proposal), which the re-solve keeps unless told otherwise."""

    positive: tuple[int, ...] = ()
    negative: tuple[int, ...] = ()
    base: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    price: float | None = None  # the size price the first click chose (pipeline.region)
    removed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # negative clicks' regions
    added: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # further clicks' own regions (region.ADD)


def default_recut(scan: Scan, reg: float) -> Superpoints:
    from pipeline.superpoints import compute_superpoints

    return compute_superpoints(scan, reg=reg)


class EditSession(History):
    """The working labels of one scan. Thread-safe; every mutating method is one undo step."""

    def __init__(
        self,
        scan: Scan,
        superpoints: Superpoints,
        parts: Sequence[str] = (),
        reg: float = 0.05,
        autosave_path: str | Path | None = None,
        recut: Recut = default_recut,
        labels: tuple[np.ndarray | None, np.ndarray | None] | None = None,
    ) -> None:
        """`labels` (sem, ins) are the starting labels (a labeled file); an autosave overrides them."""
        if superpoints.labels.shape != (scan.n,):
            raise ScanError(f"{scan.source}: {superpoints.labels.shape[0]} superpoint labels for {scan.n} points")
        self.scan = scan
        self.superpoints = superpoints
        self.reg = float(reg)
        self.recut = recut
        self.lock = SessionLock()  # change listeners run after its release (app/session_lock.py)
        self.parts: tuple[str, ...] = tuple(parts) or scan.parts
        self.sem = np.full(scan.n, -1, np.int32)
        self.ins = np.full(scan.n, -1, np.int32)
        self.confirmed = np.zeros(scan.n, bool)  # labels the user set or confirmed by an edit
        self.seeds: dict[int, Seeds] = {}  # region-click seeds per instance
        self.levels: list[Superpoints] = []  # superpoint levels for region clicks, coarse to fine
        self.probabilities: np.ndarray | None = None  # (N, parts) detector part probabilities
        self._regions = RegionCache()
        self.sizes: dict[int, np.ndarray] = {}  # per part, the shares of a scan its stored instances hold (region.SIZE_TOL)
        if labels is not None and labels[0] is not None:
            self.sem, self.ins = global_instances(labels[0], labels[1])
        self._tally = InstanceTally(self.sem, self.ins)  # points and part per instance (app/tally.py)
        self.version = 0  # bumps on every change, so views know when to recolor
        self.last_change: Change | None = None  # what the newest version changed (incremental recolor)
        self._undo: list[Change] = []
        self._redo: list[Change] = []
        self._listeners: list[Callable[[EditSession], None]] = []
        self._autosave = Autosaver(Path(autosave_path)) if autosave_path else None
        self._sp_index = _members(superpoints.labels)
        if self._autosave is not None and self._autosave.path.exists():
            restore(self, self._autosave.path)
            self._tally.reset(self.sem, self.ins)

    # ----- reading -----
    def snapshot(self) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], np.ndarray, int]:
        """Consistent copies of (sem, ins, parts, superpoint labels, version)."""
        with self.lock:
            return self.sem.copy(), self.ins.copy(), self.parts, self.superpoints.labels.copy(), self.version

    def points_of(self, superpoint_ids: Sequence[int] | np.ndarray) -> np.ndarray:
        ids = np.unique(np.asarray(superpoint_ids, dtype=np.int64))
        ids = ids[(ids >= 0) & (ids < len(self._sp_index))]
        if not len(ids):
            return np.zeros(0, np.int64)
        return np.concatenate([self._sp_index[i] for i in ids])

    def superpoint_at(self, point: int) -> int:
        return int(self.superpoints.labels[point])

    def instance_at(self, point: int) -> int:
        return int(self.ins[point])

    def next_instance(self, active: int | None = None) -> int:
        """The instance the next click adds to: `active` while it has points, else the id a new
        instance gets (so "next click: instance N" stays true after an undo)."""
        with self.lock:
            if active is not None and active >= 0 and self._tally.has(active):
                return int(active)
            return self._new_instance()

    def confirmed_mask(self) -> np.ndarray:
        """(N,) bool: labels the user set or confirmed by an edit, not left as proposed."""
        with self.lock:
            return self.confirmed.copy()

    def instances(self) -> dict[int, int]:
        """instance id -> part index, for every instance with points."""
        with self.lock:
            return self._tally.instances()

    def segmentation(self) -> Segmentation:
        """Labels with instance ids compacted to 0..I-1 (what the store and exports take)."""
        with self.lock:
            sem, ins = self.sem.copy(), self.ins.copy()
        ids, inverse = np.unique(ins, return_inverse=True)
        labeled = ids >= 0
        remap = np.cumsum(labeled) - 1
        new_ins = np.where(ins >= 0, remap[inverse], -1).astype(np.int32)
        count = int(labeled.sum())
        part = np.full(count, -1, np.int32)
        part[new_ins[new_ins >= 0]] = sem[new_ins >= 0]
        return Segmentation(sem, new_ins, part, np.ones(count, np.float32), self.parts)

    def labeled_scan(self) -> Scan:
        seg = self.segmentation()
        return self.scan.with_labels(seg.sem, seg.ins, self.parts)

    def on_change(self, listener: Callable[[EditSession], None]) -> None:
        """Call `listener(session)` after every change, once the session lock is released."""
        self._listeners.append(listener)

    # ----- commands -----
    def assign(self, superpoint_ids: Sequence[int] | np.ndarray, part: int, instance: int | None = None) -> int:
        """Give the superpoints to `part` as `instance` (a new instance when None); returns the instance id."""
        self._check_part(part)
        with self.lock:
            idx = self.points_of(superpoint_ids)
            instance = self.next_instance(instance)
            if self._tally.has(instance) and self._tally.part[instance] != part:
                instance = self._new_instance()  # it belongs to another part
            self._apply("assign", idx, np.full(len(idx), part, np.int32), np.full(len(idx), instance, np.int32))
            return int(instance)

    def region_click(self, point: int, part: int, instance: int | None = None, negative: bool = False) -> int:
        """Select the whole region of a part instance around a click (one undo step).

        A click adds a positive seed to `instance` (a new instance of `part` when None or gone), a
        Ctrl-click (`negative`) a negative one; the instance alone is re-solved from all its
        seeds (pipeline.region). Returns the instance id, -1 when a negative click had none."""
        self._check_part(part)
        with self.lock:
            instance = self.next_instance(instance)
            held = self.ins == instance
            if held.any() and self.sem[held][0] != part:
                instance, held = self._new_instance(), np.zeros(self.scan.n, bool)
            if negative and not held.any():
                return -1
            old = self.seeds.get(instance) or Seeds(base=np.flatnonzero(held))
            pos = old.positive + (() if negative else (int(point),))
            neg = old.negative + ((int(point),) if negative else ())
            base = np.zeros(self.scan.n, bool)
            base[old.base] = True
            other = ((self.ins >= 0) & ~held) * np.where(self.confirmed, 1.0, region_mod.PROPOSED)
            logodds = self._logodds(part)
            graph, levels = self._regions.get(self.scan, self.levels or [self.superpoints])
            removed = np.zeros(self.scan.n)  # +1: a Ctrl-click's region, kept out; -1: a click's, kept in
            removed[old.removed], removed[old.added] = 1.0, -1.0
            if click_rules.UNREMOVE and not negative and len(neg):  # a click where a Ctrl-click took too much: it is the instance's again
                removed[click_rules.nearer(self.scan.xyz, int(point), np.array(neg, np.int64), removed > 0)] = 0.0
            add = region_mod.ADD and not negative and old.price is not None
            ball = beyond = None
            keep = np.array(pos, np.int64)  # what a Ctrl-click's region must leave in
            if negative and not len(keep) and click_rules.ANCHOR:  # a proposal never clicked: its far end stays
                keep = np.array([click_rules.farthest_point(self.scan.xyz, np.flatnonzero(held), point)])
            if negative:
                taken = negative_region(graph, levels, np.array([point]), keep)
                removed[click_rules.nearer(self.scan.xyz, point, keep, taken)] = 1.0
            elif add:
                limit = int(click_rules.ADD_LIMIT * held.sum()) if click_rules.ADD_LIMIT else None
                got = positive_region(
                    graph, levels, np.array([point]), np.array(neg, np.int64), other, logodds, removed > 0, old.price, limit,
                )
                if limit is not None and got.sum() > limit:  # even the click's finest atom is too big: what lies near it
                    ball = click_rules.near_click(self.scan.xyz, int(point), held)
                    got &= ball
                if click_rules.BAND:  # a click in the middle of a missed strip: the strip is about twice as thick
                    near = click_rules.near_instance(self.scan.xyz, int(point), held, got)
                    beyond, got = got & ~near & ~held, near
                removed[click_rules.nearer(self.scan.xyz, point, np.array(neg, np.int64), got)] = -1.0
            solve_removed = removed if beyond is None else np.where(beyond & (removed == 0), 1.0, removed)  # this solve keeps it out too
            args = (keep, np.array(neg, np.int64), base, other, logodds, old.price, solve_removed, not negative and not add)
            mask, price = region_of(graph, levels, *args, sizes=None if negative else self.sizes.get(part))
            if negative and click_rules.ONLY_REMOVES:
                mask &= held  # a Ctrl-click only takes away: its re-solve never grows the instance
            if ball is not None:
                mask = held | (mask & ball)
            if add and click_rules.ADD_REACH:  # the re-solve beyond the click's piece reaches only near the click (a missed strip's click ran on over the cabinet)
                beyond_piece = mask & ~held & ~got
                if beyond_piece.any():
                    mask = held | (mask & got) | click_rules.near_click(self.scan.xyz, int(point), held, click_rules.ADD_REACH, beyond_piece)
            if beyond is not None:  # ... nor what lies past the band, even where the seed's atom runs on
                mask &= ~beyond
            if not negative and click_rules.ONLY_ADDS:
                mask |= held  # a click only adds: it says nothing against what the instance holds
            if not negative and click_rules.LIP:  # a planar region takes its raised frame (a door panel's)
                free = ((self.ins < 0) | held | ~self.confirmed) & (removed <= 0)
                mask |= click_rules.lip(self.scan.xyz, self.scan.normal, graph, mask, free)
            idx = np.flatnonzero(mask | held)
            sem_new = np.where(mask[idx], part, -1).astype(np.int32)
            ins_new = np.where(mask[idx], instance, -1).astype(np.int32)
            seeds = dict(self.seeds)
            seeds[instance] = Seeds(pos, neg, old.base, price, np.flatnonzero(removed > 0), np.flatnonzero(removed < 0))
            self._apply("region", idx, sem_new, ins_new, seeds=seeds)
            return int(instance)

    def repeat(self, instance: int) -> list[int]:
        """"Label copies": the places where the instance's geometry repeats (pipeline.repeats)
        become new instances of its part, in one undo step; returns their ids ([] for none).
        Copies take free points only: unlabeled ones and those of proposals not yet confirmed.
        Each copy keeps its points as a proposal's base, so region clicks on it continue it."""
        with self.lock:
            held = self.ins == instance if instance is not None and instance >= 0 else np.zeros(self.scan.n, bool)
            if not held.any():
                return []
            part = int(self.sem[held][0])
            free = ((self.ins < 0) | (~self.confirmed & REPEAT_OVER_PROPOSED)) & ~held
            copies = find_copies(self.scan.xyz, self.scan.normal, held, free, rgb=self.scan.rgb)
            if copies and REPEAT_SOLVE:  # each copy as a click at its core would select it (pipeline.repeats)
                graph, levels = self._regions.get(self.scan, self.levels or [self.superpoints])
                other = np.where((self.ins >= 0) & ~free, np.where(self.confirmed, 1.0, region_mod.PROPOSED), 0.0)
                logodds = self._logodds(part)
                price = self.seeds[instance].price if instance in self.seeds else None
                copies = finish_copies(graph, levels, self.scan.xyz, copies, held, free, other, logodds, price, REPEAT_AGREE, REPEAT_DROP)
            if not copies:
                return []
            first = self._new_instance()
            ids = list(range(first, first + len(copies)))
            idx = np.flatnonzero(np.any(copies, axis=0))
            ins_new = np.full(len(idx), -1, np.int32)
            seeds = dict(self.seeds)
            for i, copy in zip(ids, copies):
                ins_new[copy[idx]] = i
                seeds[i] = Seeds(base=np.flatnonzero(copy))
            self._apply("repeat", idx, np.full(len(idx), part, np.int32), ins_new, seeds=seeds)
            return ids

    def erase(self, superpoint_ids: Sequence[int] | np.ndarray) -> None:
        with self.lock:
            idx = self.points_of(superpoint_ids)
            self._apply("erase", idx, np.full(len(idx), -1, np.int32), np.full(len(idx), -1, np.int32))

    def remove(self, instance: int) -> None:
        """Unlabel every point of one instance (one undo step): a wrong proposal gone in one click."""
        with self.lock:
            idx = np.flatnonzero(self.ins == instance) if instance >= 0 else np.zeros(0, np.int64)
            self._apply("remove", idx, np.full(len(idx), -1, np.int32), np.full(len(idx), -1, np.int32))

    def merge(self, keep: int, other: int) -> None:
        """Fold instance `other` into `keep` (its part wins)."""
        with self.lock:
            keep_pts = np.flatnonzero(self.ins == keep)
            idx = np.flatnonzero(self.ins == other)
            if not len(keep_pts) or not len(idx) or keep == other:
                return
            part = self.sem[keep_pts[0]]
            self._apply("merge", idx, np.full(len(idx), part, np.int32), np.full(len(idx), keep, np.int32))

    def split(self, instance: int) -> list[int]:
        """Split an instance into its superpoint-connected pieces; a connected one is cut in two
        across its longest axis. Returns the instance ids that now cover it."""
        with self.lock:
            idx = np.flatnonzero(self.ins == instance)
            if not len(idx):
                return []
            sps = np.unique(self.superpoints.labels[idx])
            pieces = _components(sps, self.superpoints.edges)
            if pieces.max() == 0:
                if len(sps) < 2:
                    return [instance]
                centers = np.stack([self.scan.xyz[self._sp_index[s]].mean(axis=0) for s in sps])
                centered = centers - centers.mean(axis=0)
                axis = np.linalg.svd(centered, full_matrices=False)[2][0]
                pieces = (centered @ axis > 0).astype(np.int64)
            new_ids = [instance] + [self._new_instance() + k for k in range(int(pieces.max()))]
            piece_of_sp = dict(zip(sps.tolist(), pieces.tolist()))
            ins_new = np.array([new_ids[piece_of_sp[s]] for s in self.superpoints.labels[idx]], np.int32)
            self._apply("split", idx, self.sem[idx].copy(), ins_new)
            return new_ids

    def set_parts(self, parts: Sequence[str]) -> None:
        """Change the part list; labels follow their part by name, removed parts become unlabeled."""
        parts = tuple(p.strip() for p in parts if p.strip())
        with self.lock:
            if parts == self.parts:
                return
            remap = np.array([parts.index(p) if p in parts else -1 for p in self.parts] + [-1], np.int32)
            idx = np.flatnonzero(self.sem >= 0)
            sem_new = remap[self.sem[idx]]
            ins_new = np.where(sem_new >= 0, self.ins[idx], -1).astype(np.int32)
            self._apply("parts", idx, sem_new, ins_new, parts=(self.parts, parts))

    def set_segmentation(self, seg: Segmentation, name: str = "propose") -> None:
        """Replace every label with a proposal (one undo step). Its part list becomes the session's."""
        if seg.sem.shape != (self.scan.n,):
            raise ScanError(f"{self.scan.source}: a segmentation of {seg.sem.shape[0]} points for {self.scan.n}")
        with self.lock:
            idx = np.arange(self.scan.n)
            parts = (self.parts, tuple(seg.parts)) if tuple(seg.parts) != self.parts else None
            self._apply(name, idx, seg.sem.astype(np.int32), seg.ins.astype(np.int32), parts=parts)

    def set_granularity(self, reg: float) -> None:
        """Re-cut the superpoints with another regularization. Labels are per point: this only
        regroups what one plain click selects and never changes a label (a small part that a
        coarse cut would swallow keeps its points). The cut runs outside the session lock (seconds
        on a large scan): clicks go on meanwhile, and the new superpoints come in as one step."""
        if abs(reg - self.reg) < 1e-12:
            return
        new = self.recut(self.scan, float(reg))
        if new.labels.shape != (self.scan.n,):
            raise ScanError(f"{self.scan.source}: re-cut gave {new.labels.shape[0]} labels for {self.scan.n} points")
        with self.lock:
            if abs(reg - self.reg) < 1e-12:
                return
            empty = np.zeros(0, np.int32)
            self._apply("granularity", empty, empty, empty, superpoints=(self.superpoints, new), reg=(self.reg, float(reg)))

    def set_levels(self, levels: Sequence[Superpoints]) -> None:
        """Superpoints at a few granularities, coarse to fine, for region clicks (computed once
        per scan in the background; until then region clicks use the current superpoints)."""
        with self.lock:
            self.levels = [lv for lv in levels if lv.labels.shape == (self.scan.n,)]

    def prepare_regions(self) -> None:
        """Compute the region levels and graphs (seconds on a large scan): run in a background
        thread once the scan is on screen; region clicks before it ends use the current cut."""
        levels = compute_levels(self.scan, known={round(self.reg, 6): self.superpoints}, cut=self.recut)
        self._regions.get(self.scan, levels)
        self.set_levels(levels)

    def set_borders(self, model: str | None, warm: bool = False) -> None:
        """The category's learned border model (pipeline.borders; None: the hand-made affinity).
        The region graph is rebuilt with it on the next region click (about 1.5 s CPU at 50k
        points), or now in a background thread (`warm`: the app, after Propose)."""
        self._regions.set_borders(model, (self.scan, list(self.levels)) if warm else None)

    def set_sizes(self, sizes: dict[int, np.ndarray] | None) -> None:
        """Per part index, the shares of a scan that the store's instances of the part hold: a
        first click picks the stable region of such a size (pipeline.region.SIZE_TOL)."""
        with self.lock:
            self.sizes = dict(sizes or {})

    def set_probabilities(self, probabilities: np.ndarray | None) -> None:
        """(N, parts) per-point part probabilities of the detector (None: geometry only)."""
        with self.lock:
            ok = probabilities is not None and probabilities.shape == (self.scan.n, len(self.parts))
            self.probabilities = np.asarray(probabilities, np.float32) if ok else None

    def _logodds(self, part: int) -> np.ndarray | None:
        """(N,) the detector's log-odds of `part` as region solves take them (None: no detector),
        capped at LOGODDS_MAX: sure is cheap, never free, since it sees the part, not the instance."""
        if self.probabilities is None:
            return None
        logodds = part_logodds(self.probabilities, part)
        return logodds if LOGODDS_MAX is None else np.minimum(logodds, LOGODDS_MAX)

    def flush(self) -> None:
        """Wait until the newest state is on disk (tests, shutdown)."""
        if self._autosave is not None:
            self._autosave.flush()

    # ----- internals -----
    def _check_part(self, part: int) -> None:
        if not 0 <= part < len(self.parts):
            raise ValueError(f"part index {part} outside the {len(self.parts)} parts {self.parts}")

    def _new_instance(self) -> int:
        return self._tally.next_id()


from app.registry import SessionRegistry  # noqa: E402,F401 (re-exported: the app and tests import it from here)
