"""The few-shot store: one SQLite database per project (store.db, WAL) plus label files beside it.

What a push writes is never lost: the label file (and a copy of the scan's points, so the store
stands alone when the original scan moves) is written atomically first, then the rows go in one
transaction. Several processes share the store (the app, the worker, the CLI): every transaction
is BEGIN IMMEDIATE with a busy timeout and a bounded retry loop, so "database is locked" is
waited out, never shown. Label files keep their own part names; `load_shape` maps them onto the
category's current part list, so categories can gain parts without rewriting old files.
"""

from __future__ import annotations

import getpass
import hashlib
import io
import json
import random
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence, TypeVar

import numpy as np
import sqlite_utils

from pipeline.atomic import atomic_save_npz, atomic_write_bytes
from pipeline.detectors import prompt_key
from pipeline.errors import PartslipError, ScanError, StoreError
from pipeline.formats import PickleRefused, read_arrays
from pipeline.orientation import check_rotation
from pipeline.project import Project, check_category, check_parts
from pipeline.scan import Scan
from pipeline.superpoints import Superpoints, compute_superpoints

T = TypeVar("T")

STORE_FILE = "store.db"
LOCK_RETRY_S = 60.0  # total time a transaction waits for other writers before giving up
BUSY_TIMEOUT_MS = 2000
MAX_ATTEMPTS = 2  # a job whose worker died is retried once, then failed
JOB_STATES = ("queued", "running", "done", "failed", "cancelled")


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class ShapeInfo:
    """One stored shape (its current revision)."""

    id: int
    category: str
    source: str | None
    points: int
    revision: int
    who: str
    created: str
    updated: str
    scan_file: str  # relative to the project folder
    label_file: str


@dataclass(frozen=True)
class Job:
    id: int
    category: str
    state: str
    progress: float
    message: str
    error: str | None
    attempts: int
    detector: str | None
    worker: str | None
    heartbeat: float | None  # unix time of the last sign of life of the worker running it
    created: str
    started: str | None
    finished: str | None
    versions: tuple[int, ...]


@dataclass(frozen=True)
class PromptVersion:
    category: str
    version: int
    detector: str
    file: str  # stem relative to the project folder: prompts/<category>/v<N>
    shapes: tuple[int, ...]
    metrics: dict
    job_id: int | None
    created: str


@dataclass(frozen=True)
class PredictionRow:
    """A scan's recorded prediction (`partslip label` or an import); files under predictions/."""

    scan: str  # the scan's file name under scans/
    category: str | None
    content_hash: str  # of the scan file (and its sidecar) the prediction was made from
    detector: str  # prompt key of the detector, or "import" for predictions made elsewhere
    prompt_version: int | None  # None: no prompt (zero-shot) or imported
    confidence: float
    status: str  # predicted | in review (pushed and stale are derived: pipeline.review_queue)
    file: str  # stem relative to the project folder: predictions/<scan stem>
    source: str  # "label" or "import"
    iou: float | None  # part mIoU against the scan's own ground truth, where it has one
    seconds: float
    created: str
    updated: str


PREDICTION_STATES = ("predicted", "in review")


@dataclass(frozen=True)
class NewVersion:
    """A prompt a worker finished writing under a temporary stem, to publish in `finish_job`."""

    detector: str
    temp_stem: Path
    shapes: tuple[int, ...]
    metrics: dict


# ---------------------------------------------------------------- schema and migrations


def _migrate_1(db: sqlite_utils.Database) -> None:
    db["categories"].create({"name": str, "parts": str, "created": str, "updated": str}, pk="name", not_null={"parts"})
    db["shapes"].create(
        {
            "id": int,
            "category": str,
            "source": str,
            "scan_file": str,
            "label_file": str,
            "points": int,
            "revision": int,
            "who": str,
            "created": str,
            "updated": str,
        },
        pk="id",
        not_null={"category", "scan_file", "label_file", "points", "revision", "created", "updated"},
        foreign_keys=[("category", "categories", "name")],
    )
    db.execute("CREATE UNIQUE INDEX shapes_source ON shapes(source) WHERE source IS NOT NULL")
    db["shapes"].create_index(["category"])
    db["shape_revisions"].create(
        {"id": int, "shape_id": int, "revision": int, "category": str, "scan_file": str, "label_file": str,
         "points": int, "who": str, "created": str},
        pk="id",
        not_null={"shape_id", "revision", "scan_file", "label_file", "created"},
    )
    db["shape_revisions"].create_index(["shape_id", "revision"], unique=True)
    db["prompt_versions"].create(
        {"id": int, "category": str, "version": int, "detector": str, "file": str, "shapes": str, "metrics": str,
         "job_id": int, "created": str},
        pk="id",
        not_null={"category", "version", "detector", "file", "created"},
    )
    db["prompt_versions"].create_index(["category", "version"], unique=True)
    db["jobs"].create(
        {"id": int, "category": str, "state": str, "progress": float, "message": str, "error": str, "attempts": int,
         "detector": str, "worker": str, "heartbeat": float, "created": str, "started": str, "finished": str,
         "versions": str},
        pk="id",
        not_null={"category", "state", "progress", "attempts", "created"},
        defaults={"progress": 0.0, "attempts": 0, "message": ""},
    )
    db["jobs"].create_index(["category", "state"])


def _migrate_2(db: sqlite_utils.Database) -> None:
    """Batch predictions (`partslip label`, imports): one row per scan, keyed by its file name."""
    db["predictions"].create(
        {"scan": str, "category": str, "content_hash": str, "detector": str, "prompt_version": int, "confidence": float,
         "status": str, "file": str, "source": str, "iou": float, "seconds": float, "created": str, "updated": str},
        pk="scan",
        not_null={"content_hash", "detector", "confidence", "status", "file", "source", "created", "updated"},
    )
    db["predictions"].create_index(["category", "confidence"])


MIGRATIONS: tuple[Callable[[sqlite_utils.Database], None], ...] = (_migrate_1, _migrate_2)
SCHEMA_VERSION = len(MIGRATIONS)


def _is_busy(exc: sqlite3.OperationalError) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text


@dataclass(frozen=True, eq=False)
class StoredScan(Scan):
    """A shape loaded from the store: a Scan plus which points' labels the user confirmed."""

    confirmed: np.ndarray | None = None  # (N,) bool, None = every label confirmed
    superpoints: Superpoints | None = None  # kept at push time (None: a store from before, or another cut)
    variants: dict[str, np.ndarray] | None = None  # the prototype's input variants' arrays, kept likewise


# The superpoints of a pushed scan are kept beside its points (labels/scans/<digest>.superpoints.npz),
# so tuning never recomputes them: cutting 16 stored shapes was 16-20 s of a 23-25 s cold tune
# (issue 11). They are a cache: a missing, damaged or stale file (another cut than SUPERPOINT_CUT)
# only means they are computed again, and `save_superpoints` keeps them for next time.
SUPERPOINTS_SUFFIX = ".superpoints.npz"


def superpoint_cut() -> str:
    """What the kept superpoints were cut with: compute_superpoints' defaults and the module's
    constants; a change to any of them makes old files stale."""
    import inspect

    from pipeline import superpoints as S

    defaults = {k: v.default for k, v in inspect.signature(S.compute_superpoints).parameters.items() if v.default is not inspect.Parameter.empty and k != "progress"}
    consts = {k: getattr(S, k) for k in ("COLOR_WEIGHT", "POSITION_WEIGHT", "THREADS", "CP_OPTIONS", "CUT_POINTS", "ASSIGN_K", "ESTIMATED_SAMPLE", "ESTIMATED_MATCH", "ESTIMATED_SHARE") if hasattr(S, k)}
    return json.dumps({"defaults": defaults, "constants": consts}, sort_keys=True, default=str)


def superpoints_file(scan_file: str) -> str:
    return scan_file.removesuffix(".npz") + SUPERPOINTS_SUFFIX


def _read_superpoints(path: Path, n: int) -> Superpoints | None:
    """The kept superpoints of a scan of n points, or None when absent, unreadable or stale."""
    if not path.is_file():
        return None
    try:
        z = read_arrays(path)
        if str(z["cut"]) != superpoint_cut():
            return None
        return _checked_superpoints(z["labels"], z["edges"], n)
    except (PartslipError, KeyError, ValueError, TypeError):
        return None


def _checked_superpoints(labels: np.ndarray, edges: np.ndarray, n: int) -> Superpoints | None:
    """Superpoints of n points from kept arrays, or None unless every id is used and every edge joins two."""
    labels, edges = np.asarray(labels).astype(np.int32), np.asarray(edges).astype(np.int32)
    count = int(labels.max()) + 1 if labels.size else 0
    if labels.shape != (n,) or labels.min(initial=0) < 0 or edges.ndim != 2 or edges.shape[1:] != (2,) or (edges.size and (edges.min() < 0 or edges.max() >= count)):
        return None
    if np.bincount(labels, minlength=count).min(initial=1) == 0:
        return None
    return Superpoints(labels=labels, edges=edges)


# The prototype's input variants of a pushed scan (`pipeline.detectors.prototype.input_variants`:
# estimated normals, a 10k-point sample) and their superpoints are kept the same way
# (labels/scans/<digest>.variants.npz, tagged with the cut and the variants' recipe): cutting them
# again was 2 of 3 cuts per stored shape at every cold tune (issue 11, `bench detect`, 16 shapes: 37.8 s
# CPU before, 9.1 s after; the push pays instead, about 1.8 s CPU more per 50k-point shape).
VARIANTS_SUFFIX = ".variants.npz"


def variants_tag() -> str:
    from pipeline.detectors.prototype import variant_recipe

    return json.dumps({"cut": superpoint_cut(), "variants": variant_recipe()}, sort_keys=True)


def variants_file(scan_file: str) -> str:
    return scan_file.removesuffix(".npz") + VARIANTS_SUFFIX


def _read_variants(path: Path, n: int) -> dict[str, np.ndarray] | None:
    """The kept variant arrays of a scan of n points (normal0, labels{i}, edges{i}; the border
    context and kNN edges when kept, pipeline.borders), or None when
    absent, unreadable, stale or inconsistent (then tuning computes them again)."""
    if not path.is_file():
        return None
    try:
        z = read_arrays(path)
        if str(z.pop("tag")) != variants_tag():
            return None
        normal = z["normal0"]
        if normal.shape != (n, 3) or normal.dtype != np.float32 or not np.isfinite(normal).all():
            return None
        out = {"normal0": normal}
        context, spacing = z.pop("border_context", None), z.pop("border_spacing", None)
        if context is not None:  # the border model's per-point context (pipeline.borders.kept_context checks it)
            if context.ndim != 2 or len(context) != n or not np.isfinite(context).all() or spacing is None or spacing.shape != (1,):
                return None
            out["border_context"], out["border_spacing"] = context, spacing
        edges = {k: z.pop(k) for k in ("border_v", "border_per_u") if k in z}  # and its kNN edges (borders.kept_edges checks them)
        if edges and (len(edges) != 2 or any(a.ndim != 1 or a.dtype != np.int32 for a in edges.values()) or len(edges["border_per_u"]) != n):
            return None
        out.update(edges)
        for i in range((len(z) - 1) // 2):  # normal0, then labels{i} and edges{i} per variant
            sp = _checked_superpoints(z[f"labels{i}"], z[f"edges{i}"], len(z[f"labels{i}"]))
            if sp is None:
                return None
            out[f"labels{i}"], out[f"edges{i}"] = sp.labels, sp.edges
        return out if len(out) == len(z) + (2 if context is not None else 0) + len(edges) else None
    except (PartslipError, KeyError, ValueError, TypeError, AttributeError):
        return None


def _read_confirmed(labels: dict, path: Path, n: int, what: str, hint: str) -> np.ndarray | None:
    """The label file's optional confirmed mask, from its arrays as read (files written before it
    have none: all confirmed)."""
    mask = labels.get("confirmed")
    if mask is None:
        return None
    if not isinstance(mask, np.ndarray) or mask.shape != (n,) or mask.dtype != bool:
        shape = f"{mask.dtype} {mask.shape}" if isinstance(mask, np.ndarray) else type(mask).__name__
        raise ScanError(f"{path}: {what} has a confirmed mask of {shape} for {n} points; {hint}")
    return mask


class Store:
    """The few-shot store of one project folder. Safe to share between threads of one process."""

    def __init__(self, project_folder: str | Path | Project) -> None:
        self.project = project_folder if isinstance(project_folder, Project) else Project.open(project_folder)
        self.folder = self.project.folder
        self.path = self.project.store_path
        self._lock = threading.RLock()
        try:
            self.conn = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None, check_same_thread=False
            )
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot be opened ({exc}); check the folder's permissions") from None
        self.db = sqlite_utils.Database(self.conn, execute_plugins=False)
        try:
            self._retry(self._open_pragmas)
            self._migrate()
        except BaseException:
            self.conn.close()
            raise

    # ------------------------------------------------------------ connection plumbing

    def close(self) -> None:
        with self._lock:
            self.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open_pragmas(self) -> None:
        self.conn.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        if self.conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute("PRAGMA synchronous=FULL")  # a push that returned survives a power cut
        self.conn.execute("PRAGMA foreign_keys=ON")

    def _retry(self, fn: Callable[[], T]) -> T:
        """Run `fn`, waiting out other writers (bounded); every other SQLite failure is a StoreError."""
        deadline = time.monotonic() + LOCK_RETRY_S
        delay = 0.005
        while True:
            try:
                with self._lock:
                    return fn()
            except sqlite3.OperationalError as exc:
                if not _is_busy(exc):
                    raise StoreError(f"{self.path}: {exc}; the store may be damaged: restore it from a backup") from None
                if time.monotonic() > deadline:
                    raise StoreError(
                        f"{self.path}: still locked by another process after {LOCK_RETRY_S:.0f} s; "
                        "stop the stuck process (worker, app or CLI) and try again"
                    ) from None
            except sqlite3.DatabaseError as exc:
                raise StoreError(f"{self.path}: is not a readable store database ({exc}); move it away to start a new store") from None
            time.sleep(delay * (0.5 + random.random()))
            delay = min(delay * 2, 0.25)

    def _tx(self, fn: Callable[[sqlite_utils.Database], T], write: bool = True) -> T:
        """One transaction around `fn(db)`, retried as a whole while the database is busy."""

        def attempt() -> T:
            self.conn.execute("BEGIN IMMEDIATE" if write else "BEGIN")
            try:
                result = fn(self.db)
                self.conn.execute("COMMIT")
                return result
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise

        return self._retry(attempt)

    def _migrate(self) -> None:
        version = self._retry(lambda: self.conn.execute("PRAGMA user_version").fetchone()[0])
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: written by a newer PartSLIP Studio (schema v{version}, this one reads up to "
                f"v{SCHEMA_VERSION}); upgrade partslip-studio to open this project"
            )
        if version == SCHEMA_VERSION:
            return

        def migrate(db: sqlite_utils.Database) -> None:
            current = db.execute("PRAGMA user_version").fetchone()[0]  # another process may have migrated
            for step in MIGRATIONS[current:]:
                step(db)
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

        self._tx(migrate)

    def schema_version(self) -> int:
        return self._retry(lambda: self.conn.execute("PRAGMA user_version").fetchone()[0])

    def integrity_check(self) -> str:
        return self._retry(lambda: self.conn.execute("PRAGMA integrity_check").fetchone()[0])

    # ------------------------------------------------------------ categories

    def categories(self) -> dict[str, tuple[str, ...]]:
        rows = self._tx(lambda db: list(db.query("SELECT name, parts FROM categories ORDER BY name")), write=False)
        return {r["name"]: tuple(json.loads(r["parts"])) for r in rows}

    def parts(self, category: str) -> tuple[str, ...] | None:
        return self.categories().get(category)

    # ------------------------------------------------------------ shapes

    def push(
        self, scan: Scan, category: str | None = None, source: str | None = None, who: str | None = None,
        confirmed: np.ndarray | None = None, superpoints: Superpoints | None = None, variants: bool = True,
    ) -> int:
        """Store a labeled scan and enqueue tuning for its category; returns the shape id.

        A push with the source of a stored shape replaces its labels (a new revision; the old
        revision's files and row stay as history). `confirmed` (N,) bool marks the points whose
        label the user set or confirmed (None: all of them); it is saved in the label file and
        handed back by `load_shape` (`StoredScan.confirmed`), so tuning can weigh them more and
        not teach the unconfirmed rest as "other". The scan's superpoints (`superpoints`, e.g. the
        app's prepared ones, else computed here) are kept beside its points for tuning, and so are
        the prototype's input variants unless `variants` is False (the app's Push: about 2 s of CPU
        per 50k points the user need not wait for; the worker's next tune backfills them).
        """
        category = check_category(category or scan.category or "")
        source = source if source is not None else (scan.source or None)
        if scan.sem is None or scan.ins is None:
            raise ScanError(f"{scan.source or 'scan'}: has no part labels; label it before pushing it to the store")
        parts = scan.parts or self.project.parts(category) or self.parts(category)
        if not parts:
            raise ScanError(f"{scan.source or 'scan'}: its labels have no part names; set the parts of {category!r} first")
        parts = check_parts(parts, f"{scan.source or 'scan'}")
        sem = np.asarray(scan.sem, np.int32)
        ins = np.asarray(scan.ins, np.int32)
        if sem.min(initial=-1) < -1 or sem.max(initial=-1) >= len(parts) or ins.min(initial=-1) < -1:
            raise ScanError(f"{scan.source or 'scan'}: semantic labels must lie in -1..{len(parts) - 1} and instance ids be >= -1")
        extra = {}
        if confirmed is not None:
            confirmed = np.asarray(confirmed)
            if confirmed.shape != (scan.n,) or confirmed.dtype != bool:
                raise ScanError(f"{scan.source or 'scan'}: the confirmed mask must be {scan.n} booleans, one per point (got {confirmed.dtype} {confirmed.shape})")
            extra["confirmed"] = confirmed
        who = who or _user()

        scan_rel = self._write_scan_files(scan, superpoints, variants)
        label_rel = f"labels/l-{uuid.uuid4().hex}.npz"
        atomic_save_npz(self.folder / label_rel, sem=sem, ins=ins, parts=np.array(parts, dtype=str), **extra)

        def insert(db: sqlite_utils.Database) -> int:
            stamp = now_iso()
            self._add_parts(db, category, parts, stamp)
            row = None
            if source is not None:
                row = db.execute("SELECT id, revision, category FROM shapes WHERE source = ?", [source]).fetchone()
            if row is None:
                cur = db.execute(
                    "INSERT INTO shapes (category, source, scan_file, label_file, points, revision, who, created, updated)"
                    " VALUES (?, ?, ?, ?, ?, 1, ?, ?, ?)",
                    [category, source, scan_rel, label_rel, scan.n, who, stamp, stamp],
                )
                shape_id, revision, old_category = cur.lastrowid, 1, category
            else:
                shape_id, revision, old_category = row[0], row[1] + 1, row[2]
                db.execute(
                    "UPDATE shapes SET category=?, scan_file=?, label_file=?, points=?, revision=?, who=?, updated=?"
                    " WHERE id=?",
                    [category, scan_rel, label_rel, scan.n, revision, who, stamp, shape_id],
                )
            db.execute(
                "INSERT INTO shape_revisions (shape_id, revision, category, scan_file, label_file, points, who, created)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [shape_id, revision, category, scan_rel, label_rel, scan.n, who, stamp],
            )
            _enqueue(db, category, stamp)
            if old_category != category:
                _enqueue(db, old_category, stamp)
            return shape_id

        try:
            shape_id = self._tx(insert)
        except BaseException:
            (self.folder / label_rel).unlink(missing_ok=True)
            raise
        if not (self.folder / scan_rel).exists():  # a concurrent remove of an identical scan took it
            self._write_scan_files(scan, superpoints, variants)
        return shape_id

    def _write_scan_files(self, scan: Scan, superpoints: Superpoints | None, variants: bool) -> str:
        """Write the scan's points, its superpoints and (unless `variants` is False) its input
        variants; returns the scan file's path relative to the store."""
        scan_rel = self._write_scan(scan)
        self._keep_superpoints(scan, scan_rel, superpoints)
        if variants:
            self._keep_variants(scan, scan_rel)
        return scan_rel

    def _keep_superpoints(self, scan: Scan, scan_rel: str, superpoints: Superpoints | None) -> None:
        path = self.folder / superpoints_file(scan_rel)
        if _read_superpoints(path, scan.n) is not None:
            return
        sp = superpoints if superpoints is not None and superpoints.labels.shape == (scan.n,) else compute_superpoints(scan)
        self._save_superpoints(path, sp)

    @staticmethod
    def _save_superpoints(path: Path, sp: Superpoints) -> None:
        atomic_save_npz(path, labels=np.asarray(sp.labels, np.int32), edges=np.asarray(sp.edges, np.int32).reshape(-1, 2), cut=np.array(superpoint_cut()))

    def _keep_variants(self, scan: Scan, scan_rel: str) -> None:
        from pipeline.detectors.prototype import variant_arrays

        path = self.folder / variants_file(scan_rel)
        if _read_variants(path, scan.n) is None:
            self._save_variants(path, variant_arrays(self._as_stored(scan)))

    @staticmethod
    def _as_stored(scan: Scan) -> Scan:
        """The scan with its arrays as the store writes them (what `load_shape` hands tuning)."""
        return replace(scan, xyz=np.ascontiguousarray(scan.xyz, np.float32), rgb=np.ascontiguousarray(scan.rgb, np.uint8),
                       normal=np.ascontiguousarray(scan.normal, np.float32))

    @staticmethod
    def _save_variants(path: Path, arrays: dict[str, np.ndarray]) -> None:
        atomic_save_npz(path, tag=np.array(variants_tag()), **arrays)

    def save_variants(self, shape_id: int, arrays: dict[str, np.ndarray]) -> None:
        """Keep the input variants' arrays computed for a stored shape that had none (a store from
        before they were kept, a stale or damaged file), so the next tuning does not cut them again."""
        info = self.shape(shape_id)
        if np.shape(arrays.get("normal0")) == (info.points, 3):
            self._save_variants(self.folder / variants_file(info.scan_file), arrays)

    def save_superpoints(self, shape_id: int, sp: Superpoints) -> None:
        """Keep superpoints computed for a stored shape that had none (a store from before they
        were kept, or a changed cut), so the next tuning does not compute them again."""
        info = self.shape(shape_id)
        if sp.labels.shape == (info.points,):
            self._save_superpoints(self.folder / superpoints_file(info.scan_file), sp)

    def _write_scan(self, scan: Scan) -> str:
        """The scan's points as an uncompressed NPZ named by their content (identical scans share it)."""
        arrays = {
            "xyz": np.ascontiguousarray(scan.xyz, np.float32),
            "rgb": np.ascontiguousarray(scan.rgb, np.uint8),
            "normal": np.ascontiguousarray(scan.normal, np.float32),
            "center": np.asarray(scan.center, np.float64).reshape(3),
            "scale": np.asarray(float(scan.scale), np.float64),
        }
        if not np.array_equal(scan.rotation, np.eye(3)):  # kept with the labels: exports go back to the file's axes
            arrays["rotation"] = np.asarray(scan.rotation, np.float64)
        digest = hashlib.sha1()
        for key in sorted(arrays):
            digest.update(arrays[key].tobytes())
        rel = f"labels/scans/{digest.hexdigest()[:20]}.npz"
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(self.folder / rel, buf.getvalue())
        return rel

    @staticmethod
    def _add_parts(db: sqlite_utils.Database, category: str, parts: Sequence[str], stamp: str) -> None:
        row = db.execute("SELECT parts FROM categories WHERE name = ?", [category]).fetchone()
        if row is None:
            db.execute("INSERT INTO categories (name, parts, created, updated) VALUES (?, ?, ?, ?)",
                       [category, json.dumps(list(parts)), stamp, stamp])
            return
        known = json.loads(row[0])
        extra = [p for p in parts if p not in known]
        if extra:
            db.execute("UPDATE categories SET parts=?, updated=? WHERE name=?", [json.dumps(known + extra), stamp, category])

    def shapes(self, category: str | None = None) -> list[ShapeInfo]:
        sql = "SELECT * FROM shapes" + (" WHERE category = ?" if category else "") + " ORDER BY id"
        rows = self._tx(lambda db: list(db.query(sql, [category] if category else [])), write=False)
        return [_shape_info(r) for r in rows]

    def shape(self, shape_id: int) -> ShapeInfo:
        rows = self._tx(lambda db: list(db.query("SELECT * FROM shapes WHERE id = ?", [int(shape_id)])), write=False)
        if not rows:
            raise StoreError(f"{self.path}: holds no shape {shape_id}; `partslip store list --project {self.folder}` lists the ids")
        return _shape_info(rows[0])

    def revisions(self, shape_id: int) -> list[dict]:
        """Every push of a shape, oldest first: its history."""
        sql = "SELECT revision, category, scan_file, label_file, points, who, created FROM shape_revisions WHERE shape_id = ? ORDER BY revision"
        return self._tx(lambda db: list(db.query(sql, [int(shape_id)])), write=False)

    def load_shape(self, shape_id: int) -> Scan:
        """The stored shape as a labeled Scan, its labels indexing the category's current part list."""
        info = self.shape(shape_id)
        parts = self.parts(info.category) or ()
        hint = f"remove it (`partslip store remove --project {self.folder} {info.id}`) and push the scan again"
        scan_path, label_path = self.folder / info.scan_file, self.folder / info.label_file
        points = _read_npz(scan_path, ("xyz", "rgb", "normal", "center", "scale"), f"points of stored shape {info.id}", hint)
        labels = _read_npz(label_path, ("sem", "ins", "parts"), f"label file of stored shape {info.id}", hint)
        n = points["xyz"].shape[0]
        shapes_ok = (
            points["xyz"].shape == (n, 3) and points["rgb"].shape == (n, 3) and points["normal"].shape == (n, 3)
            and points["center"].shape == (3,) and n == info.points
        )
        if not shapes_ok:
            raise ScanError(f"{scan_path}: points of stored shape {info.id} have inconsistent array shapes; {hint}")
        if labels["sem"].shape != (n,) or labels["ins"].shape != (n,):
            raise ScanError(f"{label_path}: label file of stored shape {info.id} has {labels['sem'].shape[0]} labels for {n} points; {hint}")
        own_parts = [str(p) for p in labels["parts"]]
        lookup = np.array([parts.index(p) if p in parts else -1 for p in own_parts] + [-1], np.int32)
        sem = labels["sem"].astype(np.int64)
        if sem.min(initial=-1) < -1 or sem.max(initial=-1) >= len(own_parts):
            raise ScanError(f"{label_path}: label file of stored shape {info.id} has labels outside its part list; {hint}")
        confirmed = _read_confirmed(labels, label_path, n, f"label file of stored shape {info.id}", hint)
        return StoredScan(
            confirmed=confirmed,
            superpoints=_read_superpoints(self.folder / superpoints_file(info.scan_file), n),
            variants=_read_variants(self.folder / variants_file(info.scan_file), n),
            xyz=points["xyz"].astype(np.float32),
            rgb=points["rgb"].astype(np.uint8),
            normal=points["normal"].astype(np.float32),
            sem=lookup[sem],  # -1 indexes the trailing -1
            ins=labels["ins"].astype(np.int32),
            parts=tuple(parts),
            category=info.category,
            center=points["center"].astype(np.float64),
            scale=float(points["scale"]),
            source=info.source or f"store:{info.id}",
            rotation=check_rotation(points.get("rotation", np.eye(3)), f"{scan_path}: rotation"),
        )

    def remove(self, shape_id: int) -> ShapeInfo:
        """Delete a shape, its history and its files; re-tunes its category when shapes remain."""
        info = self.shape(shape_id)

        def delete(db: sqlite_utils.Database) -> list[str]:
            files = [r[0] for r in db.execute("SELECT label_file FROM shape_revisions WHERE shape_id=?", [info.id])]
            scans = {r[0] for r in db.execute("SELECT scan_file FROM shape_revisions WHERE shape_id=?", [info.id])}
            db.execute("DELETE FROM shape_revisions WHERE shape_id=?", [info.id])
            db.execute("DELETE FROM shapes WHERE id=?", [info.id])
            for scan_file in scans:
                if db.execute("SELECT 1 FROM shape_revisions WHERE scan_file=? LIMIT 1", [scan_file]).fetchone() is None:
                    files.append(scan_file)
            if db.execute("SELECT 1 FROM shapes WHERE category=? LIMIT 1", [info.category]).fetchone():
                _enqueue(db, info.category, now_iso())
            for rel in files:  # inside the transaction: no push of the same scan can commit meanwhile
                (self.folder / rel).unlink(missing_ok=True)
                if rel.startswith("labels/scans/"):
                    (self.folder / superpoints_file(rel)).unlink(missing_ok=True)
                    (self.folder / variants_file(rel)).unlink(missing_ok=True)
            return files

        self._tx(delete)
        return info

    # ------------------------------------------------------------ prompt versions

    def prompt_versions(self, category: str | None = None, detector: str | None = None) -> list[PromptVersion]:
        where, args = [], []
        if category:
            where.append("category = ?")
            args.append(category)
        if detector:
            where.append("detector = ?")
            args.append(prompt_key(detector))
        sql = "SELECT * FROM prompt_versions" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY category, version"
        rows = self._tx(lambda db: list(db.query(sql, args)), write=False)
        return [
            PromptVersion(r["category"], r["version"], r["detector"], r["file"], tuple(json.loads(r["shapes"] or "[]")),
                          json.loads(r["metrics"] or "{}"), r["job_id"], r["created"])
            for r in rows
        ]

    def newest_prompt(self, category: str, detector_spec: str):
        """(version, Prompt) of the newest complete version for this category and detector, or None."""
        from pipeline.detectors.base import load_prompt

        versions = self.prompt_versions(category, detector_spec)
        if not versions:
            return None
        newest = versions[-1]
        return newest.version, load_prompt(self.folder / newest.file)

    # ------------------------------------------------------------ batch predictions

    def record_prediction(self, row: PredictionRow) -> None:
        """Insert or replace the scan's prediction row (its files are written before this)."""
        if row.status not in PREDICTION_STATES:
            raise StoreError(f"prediction status {row.status!r}: use one of {', '.join(PREDICTION_STATES)}")
        values = [row.scan, row.category, row.content_hash, row.detector, row.prompt_version, float(row.confidence),
                  row.status, row.file, row.source, row.iou, float(row.seconds), row.created, row.updated]
        self._tx(lambda db: db.execute(
            "INSERT OR REPLACE INTO predictions (scan, category, content_hash, detector, prompt_version, confidence, status,"
            " file, source, iou, seconds, created, updated) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", values))

    def predictions(self, category: str | None = None) -> list[PredictionRow]:
        sql = "SELECT * FROM predictions" + (" WHERE category = ?" if category else "") + " ORDER BY scan"
        rows = self._tx(lambda db: list(db.query(sql, [category] if category else [])), write=False)
        return [_prediction_row(r) for r in rows]

    def prediction(self, scan: str) -> PredictionRow | None:
        rows = self._tx(lambda db: list(db.query("SELECT * FROM predictions WHERE scan = ?", [scan])), write=False)
        return _prediction_row(rows[0]) if rows else None

    def set_prediction_status(self, scan: str, status: str) -> None:
        """Mark a scan's prediction `predicted` or `in review` (the app's Queue opened it)."""
        if status not in PREDICTION_STATES:
            raise StoreError(f"prediction status {status!r}: use one of {', '.join(PREDICTION_STATES)}")
        done = self._tx(lambda db: db.execute("UPDATE predictions SET status=?, updated=? WHERE scan=?",
                                              [status, now_iso(), scan]).rowcount)
        if not done:
            raise StoreError(f"{self.path}: holds no prediction of scan {scan!r}; run `partslip label --project {self.folder}`")

    # ------------------------------------------------------------ tuning jobs

    def jobs(self, category: str | None = None, states: Sequence[str] | None = None) -> list[Job]:
        """Jobs, newest first."""
        where, args = [], []
        if category:
            where.append("category = ?")
            args.append(category)
        if states:
            where.append(f"state IN ({', '.join('?' for _ in states)})")
            args.extend(states)
        sql = "SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id DESC"
        return [_job(r) for r in self._tx(lambda db: list(db.query(sql, args)), write=False)]

    def job(self, job_id: int) -> Job:
        rows = self._tx(lambda db: list(db.query("SELECT * FROM jobs WHERE id = ?", [int(job_id)])), write=False)
        if not rows:
            raise StoreError(f"{self.path}: holds no tuning job {job_id}")
        return _job(rows[0])

    def enqueue(self, category: str) -> int:
        """Queue a tuning job for `category` (superseding a queued one); returns its id."""
        check_category(category)
        if category not in self.categories():
            raise StoreError(f"{self.path}: has no shapes of category {category!r}; push a labeled shape first")
        return self._tx(lambda db: _enqueue(db, category, now_iso()))

    def claim_job(self, worker: str, job_id: int | None = None) -> Job | None:
        """Take the oldest queued job (or `job_id`) whose category has no running job; None when none."""

        def claim(db: sqlite_utils.Database) -> int | None:
            sql = (
                "SELECT id FROM jobs WHERE state='queued' AND category NOT IN "
                "(SELECT category FROM jobs WHERE state='running')"
            )
            args: list = []
            if job_id is not None:
                sql += " AND id = ?"
                args.append(int(job_id))
            row = db.execute(sql + " ORDER BY id LIMIT 1", args).fetchone()
            if row is None:
                return None
            stamp = time.time()
            db.execute(
                "UPDATE jobs SET state='running', attempts=attempts+1, worker=?, heartbeat=?, started=?, progress=0,"
                " message='starting', error=NULL WHERE id=?",
                [worker, stamp, now_iso(), row[0]],
            )
            return row[0]

        claimed = self._tx(claim)
        if claimed is None:
            return None
        job = self.job(claimed)
        self._clean_prompt_files(job.category)
        return job

    def heartbeat(self, job_id: int, worker: str, progress: float | None = None, message: str | None = None,
                  detector: str | None = None) -> bool:
        """Record that `worker` is alive on the job; False when the job is no longer its own."""

        def beat(db: sqlite_utils.Database) -> bool:
            cur = db.execute(
                "UPDATE jobs SET heartbeat=?, progress=COALESCE(?, progress), message=COALESCE(?, message),"
                " detector=COALESCE(?, detector) WHERE id=? AND worker=? AND state='running'",
                [time.time(), progress, message, detector, job_id, worker],
            )
            return cur.rowcount == 1

        return self._tx(beat)

    def next_prompt_version(self, category: str) -> int:
        row = self._tx(lambda db: db.execute("SELECT MAX(version) FROM prompt_versions WHERE category=?", [category]).fetchone(),
                       write=False)
        return (row[0] or 0) + 1

    def finish_job(self, job: Job, worker: str, new_versions: Sequence[NewVersion], note: str | None = None) -> list[int] | None:
        """Publish the job's prompts (rename into place, then the rows) and mark it done.

        `note` says what was not tuned (a detector that failed while others succeeded).

        Returns the new version numbers, or None when the job is no longer this worker's (its
        temporary files are then deleted and nothing becomes visible).
        """
        from pipeline.detectors.base import load_prompt

        for new in new_versions:  # a prompt that cannot be read back must never become a version
            load_prompt(new.temp_stem)

        def publish(db: sqlite_utils.Database) -> list[int] | None:
            owned = db.execute("SELECT 1 FROM jobs WHERE id=? AND worker=? AND state='running'", [job.id, worker]).fetchone()
            if owned is None:
                return None
            version = (db.execute("SELECT MAX(version) FROM prompt_versions WHERE category=?", [job.category]).fetchone()[0] or 0)
            numbers = []
            stamp = now_iso()
            for new in new_versions:
                version += 1
                rel = f"prompts/{job.category}/v{version}"
                for suffix in (".safetensors", ".json"):
                    new.temp_stem.with_suffix(suffix).replace(self.folder / (rel + suffix))
                db.execute(
                    "INSERT INTO prompt_versions (category, version, detector, file, shapes, metrics, job_id, created)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    [job.category, version, prompt_key(new.detector), rel, json.dumps(list(new.shapes)), json.dumps(new.metrics), job.id, stamp],
                )
                numbers.append(version)
            db.execute(
                "UPDATE jobs SET state='done', progress=1, message='done', error=?, finished=?, heartbeat=?, versions=? WHERE id=?",
                [note, stamp, time.time(), json.dumps(numbers), job.id],
            )
            return numbers

        try:
            numbers = self._tx(publish)
        finally:
            for new in new_versions:
                for suffix in (".safetensors", ".json"):
                    new.temp_stem.with_suffix(suffix).unlink(missing_ok=True)
        return numbers

    def fail_job(self, job: Job, worker: str, error: str) -> bool:
        def fail(db: sqlite_utils.Database) -> bool:
            cur = db.execute(
                "UPDATE jobs SET state='failed', error=?, message='failed', finished=? WHERE id=? AND worker=? AND state='running'",
                [error, now_iso(), job.id, worker],
            )
            return cur.rowcount == 1

        return self._tx(fail)

    def release_job(self, job: Job, worker: str, reason: str) -> bool:
        """Put a job this worker is giving up cleanly (shutdown) back in the queue, attempt not counted."""

        def release(db: sqlite_utils.Database) -> bool:
            if db.execute("SELECT 1 FROM jobs WHERE category=? AND state='queued'", [job.category]).fetchone():
                cur = db.execute(
                    "UPDATE jobs SET state='cancelled', error=?, finished=? WHERE id=? AND worker=? AND state='running'",
                    [f"{reason}; a newer queued job covers it", now_iso(), job.id, worker],
                )
            else:
                cur = db.execute(
                    "UPDATE jobs SET state='queued', attempts=attempts-1, worker=NULL, progress=0, message=? WHERE id=? AND worker=? AND state='running'",
                    [reason, job.id, worker],
                )
            return cur.rowcount == 1

        return self._tx(release)

    def recover_stale(self, stale_s: float) -> list[Job]:
        """Running jobs with no heartbeat for `stale_s` seconds: requeue once, then fail with the reason."""

        def recover(db: sqlite_utils.Database) -> list[int]:
            limit = time.time() - stale_s
            rows = db.execute(
                "SELECT id, category, attempts FROM jobs WHERE state='running' AND (heartbeat IS NULL OR heartbeat < ?)", [limit]
            ).fetchall()
            for job_id, category, attempts in rows:
                reason = f"its worker stopped (no heartbeat for {stale_s:.0f} s)"
                if attempts >= MAX_ATTEMPTS:
                    db.execute(
                        "UPDATE jobs SET state='failed', error=?, message='failed', finished=? WHERE id=?",
                        [f"{reason} on all {attempts} attempts; see the worker's log, then run `partslip tune`", now_iso(), job_id],
                    )
                elif db.execute("SELECT 1 FROM jobs WHERE category=? AND state='queued'", [category]).fetchone():
                    db.execute("UPDATE jobs SET state='cancelled', error=?, finished=? WHERE id=?",
                               [f"{reason}; a newer queued job covers it", now_iso(), job_id])
                else:
                    db.execute("UPDATE jobs SET state='queued', worker=NULL, message=? WHERE id=?",
                               [f"retrying: {reason}", job_id])
            return [r[0] for r in rows]

        return [self.job(i) for i in self._tx(recover)]

    def _clean_prompt_files(self, category: str) -> None:
        """Remove leftovers of dead workers: temp files and version files that never got their row.

        Called right after claiming a job of `category`, when no other job of it can be running.
        """
        folder = self.folder / "prompts" / category
        if not folder.is_dir():
            return
        known = {Path(v.file).name for v in self.prompt_versions(category)}
        for path in folder.iterdir():
            stem = path.name.split(".")[0] if not path.name.startswith(".") else ""
            if path.name.startswith(".") or (stem not in known and path.suffix in (".safetensors", ".json")):
                path.unlink(missing_ok=True)

    def temp_prompt_stem(self, category: str) -> Path:
        folder = self.folder / "prompts" / category
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f".tmp-{uuid.uuid4().hex}"


def _enqueue(db: sqlite_utils.Database, category: str, stamp: str) -> int:
    """Insert a queued job and cancel older queued ones of the category (coalescing)."""
    new_id = db.execute(
        "INSERT INTO jobs (category, state, progress, message, attempts, created) VALUES (?, 'queued', 0, 'queued', 0, ?)",
        [category, stamp],
    ).lastrowid
    db.execute(
        "UPDATE jobs SET state='cancelled', message='cancelled', error=?, finished=? WHERE category=? AND state='queued' AND id<>?",
        [f"superseded by job {new_id}", stamp, category, new_id],
    )
    return new_id


def _shape_info(r: dict) -> ShapeInfo:
    return ShapeInfo(r["id"], r["category"], r["source"], r["points"], r["revision"], r["who"] or "", r["created"],
                     r["updated"], r["scan_file"], r["label_file"])


def _prediction_row(r: dict) -> PredictionRow:
    return PredictionRow(r["scan"], r["category"], r["content_hash"], r["detector"], r["prompt_version"],
                         float(r["confidence"]), r["status"], r["file"], r["source"], r["iou"], float(r["seconds"] or 0.0),
                         r["created"], r["updated"])


def _job(r: dict) -> Job:
    return Job(
        id=r["id"], category=r["category"], state=r["state"], progress=float(r["progress"] or 0), message=r["message"] or "",
        error=r["error"], attempts=r["attempts"], detector=r["detector"], worker=r["worker"], heartbeat=r["heartbeat"],
        created=r["created"], started=r["started"], finished=r["finished"], versions=tuple(json.loads(r["versions"] or "[]")),
    )


def _read_npz(path: Path, keys: Sequence[str], what: str, hint: str) -> dict[str, np.ndarray]:
    """All `keys` of an NPZ (through the one safe reader), or a ScanError naming the file when it
    is missing, truncated, damaged or holds pickled objects."""
    if not path.is_file():
        raise ScanError(f"{path}: {what} is missing; {hint}")
    try:
        arrays = read_arrays(path)
    except PickleRefused:
        raise ScanError(f"{path}: {what} holds pickled Python objects that would run code when loaded; refused; {hint}") from None
    except ScanError as exc:
        raise ScanError(f"{path}: {what} is truncated or corrupted ({str(exc).removeprefix(f'{path}: ')}); {hint}") from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ScanError(f"{path}: {what} lacks {', '.join(missing)}; {hint}")
    if not all(isinstance(arrays[k], np.ndarray) for k in keys):
        raise ScanError(f"{path}: {what} holds something other than arrays; {hint}")
    return arrays


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"
