"""Region clicks on hand-made scenes: two boxes touching along a crease, hand-made superpoints."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import click_rules
from pipeline import region as rg
from pipeline import region_graph
from pipeline.scan import make_scan
from pipeline.superpoints import Superpoints, adjacency, knn_edges

H = 0.05  # grid spacing of the sampled faces


def _face(origin, u, v, nu: int, nv: int, normal) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.meshgrid(np.arange(nu) + 0.5, np.arange(nv) + 0.5, indexing="ij")
    pts = np.asarray(origin) + H * (i.reshape(-1, 1) * np.asarray(u) + j.reshape(-1, 1) * np.asarray(v))
    return pts, np.tile(np.asarray(normal, float), (len(pts), 1))


def _box(lo, hi, skip_top=None, skip_bottom=False):
    """Surface samples of an axis box with outward normals, a patch id per point (face*4 + quadrant)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = np.round((hi - lo) / H).astype(int)
    ex, ey, ez = np.eye(3)
    faces = [
        (lo, ex, ez, n[0], n[2], -ey), (lo + [0, n[1] * H, 0], ex, ez, n[0], n[2], ey),  # bottom, top
        (lo, ey, ez, n[1], n[2], -ex), (lo + [n[0] * H, 0, 0], ey, ez, n[1], n[2], ex),  # left, right
        (lo, ex, ey, n[0], n[1], -ez), (lo + [0, 0, n[2] * H], ex, ey, n[0], n[1], ez),  # back, front
    ]
    pts, nrm, patch = [], [], []
    for f, (o, u, v, nu, nv, normal) in enumerate(faces):
        p, q = _face(o, u, v, nu, nv, normal)
        keep = np.ones(len(p), bool)
        if f == 0 and skip_bottom:
            keep[:] = False
        if f == 1 and skip_top is not None:  # the part of the top another box covers
            x0, x1, z0, z1 = skip_top
            keep = ~((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 2] > z0) & (p[:, 2] < z1))
        centre = p.mean(axis=0)
        quadrant = (p @ u > centre @ u).astype(int) * 2 + (p @ v > centre @ v).astype(int)
        pts.append(p[keep])
        nrm.append(q[keep])
        patch.append((f * 4 + quadrant)[keep])
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(patch)


def two_boxes():
    """A wide low box A with a narrower box B standing on it: B's walls meet A's top in a concave crease."""
    pa, na, qa = _box([0, 0, 0], [2.0, 0.5, 1.5], skip_top=(0.5, 1.5, 0.25, 1.25))
    pb, nb, qb = _box([0.5, 0.5, 0.25], [1.5, 1.5, 1.25], skip_bottom=True)
    xyz = np.concatenate([pa, pb])
    box = np.r_[np.zeros(len(pa), int), np.ones(len(pb), int)]
    patch = np.r_[qa, 100 + qb]
    scan = make_scan(xyz, np.full((len(xyz), 3), 128, np.uint8), normal=np.concatenate([na, nb]))
    return scan, box, patch


def superpoints_of(scan, patch) -> Superpoints:
    _, labels = np.unique(patch, return_inverse=True)
    labels = labels.ravel().astype(np.int32)
    return Superpoints(labels, adjacency(labels, knn_edges(scan.xyz, 10)))


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def seed_of(scan, mask: np.ndarray) -> np.ndarray:
    """The point of `mask` nearest its centroid (a click in the middle of the part)."""
    idx = np.flatnonzero(mask)
    c = scan.xyz[idx].mean(axis=0)
    return idx[[np.argmin(np.linalg.norm(scan.xyz[idx] - c, axis=1))]]


@pytest.fixture(scope="module")
def scene():
    scan, box, patch = two_boxes()
    graph = rg.point_graph(scan)
    return scan, box, patch, graph


@pytest.mark.parametrize("method", ["cut", "walk"])
def test_one_click_selects_one_box(scene, method):
    scan, box, patch, graph = scene
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    for b in (0, 1):
        seed = seed_of(scan, (box == b) & (patch % 100 // 4 == 5))  # the front face's middle
        got = rg.region(graph, levels, seed, method=method)[0]
        assert iou(got, box == b) > 0.97, (b, iou(got, box == b))


def test_negative_click_removes_a_wrongly_included_piece(scene):
    scan, box, patch, graph = scene
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    seed = seed_of(scan, (box == 0) & (patch // 4 == 5))
    base = np.ones(scan.n, bool)  # a proposal that merged both boxes into one instance
    first, price = rg.region(graph, levels, seed, base=base)
    assert (first & (box == 1)).mean() / (box == 1).mean() > 0.9  # the proposal's wrong box is kept
    neg = seed_of(scan, (box == 1) & (patch % 100 // 4 == 5))
    removed = rg.negative_region(graph, levels, neg, seed)  # what the Ctrl-click takes away
    second = rg.region(graph, levels, seed, neg, base=base, price=price, removed=removed)[0]
    assert iou(second, box == 0) > 0.97, iou(second, box == 0)


def test_a_superpoint_the_cut_runs_through_is_split_at_point_level(scene):
    scan, box, patch, graph = scene
    # one hand-made superpoint straddles the crease: B's lowest wall strip and A's top strip next to it
    straddle = (np.abs(scan.xyz[:, 0] - scan.xyz[box == 1, 0].min()) < 0.12) & (scan.xyz[:, 1] < scan.xyz[box == 1, 1].min() + 0.1)
    straddle &= scan.xyz[:, 1] > scan.xyz[box == 0, 1].max() - 0.1
    assert (straddle & (box == 0)).sum() > 10 and (straddle & (box == 1)).sum() > 10
    patch = np.where(straddle, 999, patch)
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    seed = seed_of(scan, (box == 1) & (patch % 100 // 4 == 5))
    got = rg.region(graph, levels, seed)[0]
    assert iou(got, box == 1) > 0.99
    assert got[straddle & (box == 1)].all() and not got[straddle & (box == 0)].any()


def test_the_coarsest_level_that_separates_the_seeds_is_used(scene):
    scan, box, patch, graph = scene
    one = Superpoints(np.zeros(scan.n, np.int32), np.zeros((0, 2), np.int32))  # everything one superpoint
    levels = [rg.level(graph, one), rg.level(graph, superpoints_of(scan, patch))]
    front = (box == 0) & (patch // 4 == 5)  # A's front face: one flat piece even after the crease split
    left, right = front & (scan.xyz[:, 0] < np.median(scan.xyz[front, 0])), front & (scan.xyz[:, 0] > np.median(scan.xyz[front, 0]))
    pos, neg = seed_of(scan, left), seed_of(scan, right)
    assert levels[0].labels[pos] == levels[0].labels[neg]
    got = rg.region(graph, levels, pos, neg)[0]
    assert got[pos].all() and not got[neg].any()
    assert iou(rg.region(graph, levels[:1], pos)[0], box == 0) > 0.97  # alone, the coarse level finds box A


def test_a_region_over_max_share_of_the_scan_is_not_taken_for_a_part(scene, monkeypatch):
    scan, box, patch, graph = scene
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    seed = seed_of(scan, (box == 0) & (patch % 100 // 4 == 5))
    assert iou(rg.region(graph, levels, seed)[0], box == 0) > 0.97 and (box == 0).mean() < rg.MAX_SHARE
    monkeypatch.setattr(rg, "MAX_SHARE", 0.9 * (box == 0).mean())  # box A is now "most of the object"
    got = rg.region(graph, levels, seed)[0]
    assert got[seed].all() and got.mean() <= rg.MAX_SHARE


def test_a_flat_superpoint_holding_seeds_of_both_signs_is_split_where_the_seeds_pull(monkeypatch):
    """A flush door on its frame: one flat superpoint, no crease. A click at one end and a
    Ctrl-click at the other split it between them, not a speck around the Ctrl-click."""
    pts, nrm = _face([0, 0, 0], [1, 0, 0], [0, 1, 0], 60, 20, [0, 0, 1])
    scan = make_scan(pts, np.full((len(pts), 3), 128, np.uint8), normal=nrm)
    graph = rg.point_graph(scan)
    one = Superpoints(np.zeros(scan.n, np.int32), np.zeros((0, 2), np.int32))
    levels = [rg.level(graph, one)]
    x = scan.xyz[:, 0]
    pos, neg = seed_of(scan, x < 0.3), seed_of(scan, x > x.max() - 0.3)
    got = rg.region(graph, levels, pos, neg)[0]
    assert got[pos].all() and not got[neg].any()
    assert 0.3 < got.mean() < 0.7, got.mean()
    monkeypatch.setattr(rg, "SPLIT_FREE", False)  # tied to the atom's side, the Ctrl-click took a speck
    assert rg.region(graph, levels, pos, neg)[0].mean() > 0.8


def test_nearer_keeps_the_points_of_a_region_nearer_the_click_than_the_other_seeds():
    xyz = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    among = np.ones(10, bool)
    among[9] = False
    got = click_rules.nearer(xyz, 8, np.array([0]), among)
    assert got.tolist() == [False] * 5 + [True] * 4 + [False]  # beyond halfway to point 0, and not outside `among`
    assert (click_rules.nearer(xyz, 8, np.zeros(0, np.int64), among) == among).all()


def test_a_further_click_adds_no_more_than_its_limit(scene):
    scan, box, patch, graph = scene
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    seed = seed_of(scan, (box == 0) & (patch % 100 // 4 == 5))
    price = rg.region(graph, levels, seed_of(scan, (box == 1) & (patch % 100 // 4 == 5)))[1]
    whole = rg.positive_region(graph, levels, seed, np.zeros(0, np.int64), price=price)
    assert iou(whole, box == 0) > 0.97  # no limit: box A
    limit = int(0.3 * (box == 0).sum())
    got = rg.positive_region(graph, levels, seed, np.zeros(0, np.int64), price=price, limit=limit)
    assert got[seed].all() and 0 < got.sum() <= limit


def flush_door():
    """A door flush in its frame: one plane, one colour, split by a slit a third of the point spacing
    wide whose two walls (the door's edge, the frame's) are sampled 2 spacings deep."""
    g = (np.arange(60) + 0.5) * H
    x, y = np.meshgrid(g, g, indexing="ij")
    front = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    lo, hi = 0.75, 2.25  # the door's outline, between two rows of points
    door_front = (np.abs(front[:, 0] - 1.5) < hi - 1.5) & (np.abs(front[:, 1] - 1.5) < hi - 1.5)
    pts, nrm, door = [front], [np.tile([0.0, 0.0, 1.0], (len(front), 1))], [door_front]
    t = (np.arange(int((hi - lo) / (H / 2))) + 0.5) * H / 2 + lo  # along each side of the outline
    z = -np.array([0.5, 1.0, 1.5, 2.0]) * H
    tt, zz = np.meshgrid(t, z, indexing="ij")
    tt, zz = tt.ravel(), zz.ravel()
    for axis in (0, 1):
        for edge, outward in ((lo, -1.0), (hi, 1.0)):
            for offset, is_door in ((-0.15 * H * outward, True), (0.15 * H * outward, False)):
                p = np.zeros((len(tt), 3))
                p[:, axis], p[:, 1 - axis], p[:, 2] = edge + offset, tt, zz
                n = np.zeros((len(tt), 3))
                n[:, axis] = outward if is_door else -outward  # the door's edge faces out, the frame's faces in
                pts.append(p), nrm.append(n), door.append(np.full(len(tt), is_door))
    xyz, normal, door = np.concatenate(pts), np.concatenate(nrm), np.concatenate(door)
    return make_scan(xyz, np.full((len(xyz), 3), 128, np.uint8), normal=normal), door


def test_walls_cut_the_edges_across_a_flush_slit_and_next_to_nothing_on_plain_boxes(scene):
    scan, door = flush_door()
    graph = rg.point_graph(scan)
    e = graph.edges
    across = door[e[:, 0]] != door[e[:, 1]]
    front = (scan.normal[e[:, 0], 2] > 0.9) & (scan.normal[e[:, 1], 2] > 0.9)
    cut = rg.walls(scan.xyz.astype(np.float64), scan.normal.astype(np.float64), e, graph.spacing)
    assert cut[across & front].mean() > 0.95
    lo, hi = scan.xyz[door, :2].min(axis=0), scan.xyz[door, :2].max(axis=0)
    far = np.minimum(np.abs(scan.xyz[e[:, 0], None, :2] - np.stack([lo, hi])), 1).min(axis=1)  # (E, 2) to the outline's lines
    corner = far.max(axis=1) < 2 * graph.spacing
    assert not cut[~across & ~corner].any()  # where the slit's walls end (the door's corners) their planes may reach past
    # convex corners and concave creases: their faces separate no edge's ends, but where B's walls
    # meet (a concave corner), their planes reach past it and cut a few of A's top edges round it
    box_scan, _, _, box_graph = scene
    cut = rg.walls(box_scan.xyz.astype(np.float64), box_scan.normal.astype(np.float64), box_graph.edges, box_graph.spacing)
    assert cut.mean() < 0.005, cut.mean()


@pytest.mark.parametrize("wall", [region_graph.WALL, 1.0])
def test_one_click_selects_a_door_flush_in_its_frame_only_with_walls(monkeypatch, wall):
    monkeypatch.setattr(region_graph, "WALL", wall)
    scan, door = flush_door()
    graph = rg.point_graph(scan)
    one = np.zeros(scan.n, np.int32)  # one superpoint holds door and frame: only the slit tells them apart
    levels = [rg.level(graph, Superpoints(one, np.zeros((0, 2), np.int64)))]
    got = rg.region(graph, levels, seed_of(scan, door & (scan.normal[:, 2] > 0.9)))[0]
    if wall < 1.0:
        assert iou(got, door) > 0.95, iou(got, door)
    else:  # the hand-made affinity alone sees no border there
        assert iou(got, door) < 0.9, iou(got, door)


def _chain() -> region_graph.Level:
    """Five atoms in a row, of 10, 10, 100, 100 and 1000 points, joined by affinities 10, 5, 100
    and 3: a price sweep from atom 0 finds everything (optimal over 4 grid prices), atoms 0-3 (4),
    atoms 0-1 (13) and atom 0 alone (the seeds, 7)."""
    size = np.array([10.0, 10.0, 100.0, 100.0, 1000.0])
    labels = np.repeat(np.arange(5), size.astype(int))
    sp = Superpoints(labels.astype(np.int32), np.zeros((0, 2), np.int32))
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    return region_graph.Level(sp, labels, pairs, np.array([10.0, 5.0, 100.0, 3.0]), size, size.copy(), np.zeros((0, 2), np.int64))


@pytest.mark.parametrize(
    "sizes, atoms",
    [
        (None, [0, 1]),  # no store: the most stable region
        (np.array([0.016]), [0, 1]),  # a stored instance of its size: the same
        (np.array([0.2]), [0, 1, 2, 3]),  # the parts the store holds are that big: the stable region of that size
        (np.array([0.5, 0.006]), [0]),  # of no size between: the click's own atom, which the store's small instance fits
        (np.array([0.05]), [0, 1]),  # no region of a stored size: the most stable one still
        (np.array([0.0082] + [0.5] * 19), [0, 1]),  # the seeds' size is one stray instance's of 20: not a size the part has
        (np.array([0.006, 0.5, 0.45]), [0, 1]),  # ... nor one stray's of three (a 0.28% door beside doors of 20-26%)
    ],
)
def test_a_first_click_takes_the_stable_region_of_a_stored_instances_size(sizes, atoms):
    lv = _chain()
    grow, keep = lv.size.copy(), np.zeros(lv.count)
    inside, _ = rg._most_stable(lv, np.array([0]), np.zeros(0, np.int64), grow, keep, rg._cut_solve, rg.LAMBDAS, sizes)
    assert np.flatnonzero(inside).tolist() == atoms
