"""Meshes become scans the way PartNet-Ensembled made its inputs: a virtual RGB-D scan.

Six perspective cameras (+-x, +-y, +-z) of 512x512 pixels look at the object; every pixel's ray
is cast against the triangles (trimesh + embree), so only surfaces a sensor could see become
points. The hit triangle gives the color (texture looked up at the interpolated UV, else the
material or vertex color), the normal (turned toward the camera, since CAD meshes are often
double-sided or inconsistently wound) and the label of the piece the triangle came from. The six
views are fused, points closer than about half a pixel are merged, and the result is randomly
subsampled (the released fused shapes keep 50,000 points).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.errors import ScanError
from pipeline.scan import DEFAULT_POINT_LIMIT, Scan, make_scan

MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".stl", ".ply", ".off")
VIEW_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
CAMERA_DISTANCE = 2.5  # in units of the object's bounding radius
HALF_FOV = float(np.arcsin(1.0 / CAMERA_DISTANCE) * 1.02)  # the bounding sphere just fits the image
FUSED_POINTS = 50_000


@dataclass(frozen=True, eq=False)
class MeshSoup:
    """Triangles with their color sources and the input piece each came from (labels are per piece)."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    corner_rgb: np.ndarray  # (F, 3, 3) float32 0-255: vertex or material colors (tint of a texture)
    uv: np.ndarray  # (F, 3, 2) float32 texture coordinates (0 where there is no texture)
    texture: np.ndarray  # (F,) int32 index into textures, -1 = none
    textures: tuple[np.ndarray, ...]  # (H, W, 3) uint8 images
    group: np.ndarray  # (F,) int32 index of the input piece
    colored: bool = True  # False when no piece had material, texture or vertex colors

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass(frozen=True, eq=False)
class VirtualScan:
    """Fused hits of the virtual cameras, in the mesh's own coordinates."""

    xyz: np.ndarray  # (N, 3) float64
    rgb: np.ndarray  # (N, 3) uint8
    normal: np.ndarray  # (N, 3) float32
    face: np.ndarray  # (N,) int64 hit triangle
    fused: int  # fused points before subsampling


def _material_color_and_image(material) -> tuple[np.ndarray, np.ndarray | None]:
    color = np.asarray(getattr(material, "main_color", None) if material is not None else None, dtype=np.float64)
    if color.shape != (4,) and color.shape != (3,):
        color = np.array([200, 200, 200], float)
    image = None
    if material is not None:
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
    if image is not None:
        image = np.asarray(image.convert("RGB"), dtype=np.uint8)
        if image.ndim != 3 or image.shape[0] == 0 or image.shape[1] == 0:
            image = None
    return color[:3].astype(np.float32), image


def soup_from_meshes(meshes: list, groups: list[int] | None = None) -> MeshSoup:
    """Concatenate trimesh.Trimesh pieces; piece i gets label group `groups[i]` (default i)."""
    verts, faces, corner, uvs, tex_index, group = [], [], [], [], [], []
    textures: list[np.ndarray] = []
    offset, colored = 0, False
    for i, mesh in enumerate(meshes):
        f = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        if len(f) == 0:
            continue
        v = np.asarray(mesh.vertices, dtype=np.float64)
        nf = len(f)
        rgb = np.full((nf, 3, 3), 200.0, np.float32)
        uv = np.zeros((nf, 3, 2), np.float32)
        tex = np.full(nf, -1, np.int32)
        visual = mesh.visual
        kind = getattr(visual, "kind", None)
        colored |= kind in ("texture", "vertex", "face")
        if kind == "texture":
            color, image = _material_color_and_image(getattr(visual, "material", None))
            rgb[:] = color
            vuv = getattr(visual, "uv", None)
            if image is not None and vuv is not None and len(vuv) == len(v):
                uv = np.asarray(vuv, np.float32)[f]
                tex[:] = len(textures)
                textures.append(image)
        elif kind == "vertex":
            rgb = np.asarray(visual.vertex_colors, np.float32)[:, :3][f]
        elif kind == "face":
            rgb = np.repeat(np.asarray(visual.face_colors, np.float32)[:, None, :3], 3, axis=1)
        verts.append(v)
        faces.append(f + offset)
        corner.append(rgb)
        uvs.append(uv)
        tex_index.append(tex)
        group.append(np.full(nf, i if groups is None else groups[i], np.int32))
        offset += len(v)
    if not faces:
        return MeshSoup(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3, 3), np.float32),
                        np.zeros((0, 3, 2), np.float32), np.zeros(0, np.int32), (), np.zeros(0, np.int32))
    return MeshSoup(np.concatenate(verts), np.concatenate(faces), np.concatenate(corner), np.concatenate(uvs),
                    np.concatenate(tex_index), tuple(textures), np.concatenate(group), colored)


def read_trimesh(path: str | Path) -> list:
    """The triangle meshes in a file (scene transforms applied), or ScanError naming the file."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: no such file; check the path")
    if path.stat().st_size == 0:
        raise ScanError(f"{path}: the file is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # textures often live beside the mesh folder (PartNet-Mobility: ../images)
            resolver = trimesh.resolvers.FilePathResolver(str(path), allow_anywhere=True)
            loaded = trimesh.load(str(path), process=False, maintain_order=True, resolver=resolver)
    except Exception as exc:  # trimesh raises many kinds on corrupt input
        why = " ".join(f"{type(exc).__name__}: {exc}".split())[:200]
        raise ScanError(f"{path}: cannot be read as a {path.suffix or 'mesh'} file ({why}); check that the file is complete") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            mesh = loaded.geometry.get(name)
            if isinstance(mesh, trimesh.Trimesh) and not np.allclose(transform, np.eye(4)):
                vertices = trimesh.transform_points(mesh.vertices, transform)  # keep the visual, skip a deep copy
                mesh = trimesh.Trimesh(vertices, mesh.faces, visual=mesh.visual, process=False, validate=False)
            if isinstance(mesh, trimesh.Trimesh):
                meshes.append(mesh)
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [loaded]
    else:
        meshes = []
    return [m for m in meshes if len(m.faces)]


@lru_cache(maxsize=4)
def _pixel_rays(size: int) -> np.ndarray:
    """Unit ray directions (size*size, 3) in camera coordinates (x right, y up, z forward)."""
    t = np.tan(HALF_FOV) * ((np.arange(size) + 0.5) / size * 2 - 1)
    gx, gy = np.meshgrid(t, -t)
    local = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
    local /= np.sqrt((local**2).sum(axis=1, keepdims=True))
    local.setflags(write=False)
    return local


def _view_rays(d: np.ndarray, center: np.ndarray, radius: float, lo: np.ndarray, hi: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera center and the directions of the pixels of view `d` that can see the box [lo, hi]."""
    forward = -d
    up = np.array([0, 1.0, 0]) if abs(d[1]) < 0.5 else np.array([0, 0, -d[1]])
    right = np.cross(forward, up)
    up = np.cross(right, forward)
    origin = center + d * CAMERA_DISTANCE * radius
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) - origin
    depth = corners @ forward
    col = ((corners @ right) / depth / np.tan(HALF_FOV) + 1) / 2 * size
    row = (1 - (corners @ up) / depth / np.tan(HALF_FOV)) / 2 * size
    c0, c1 = max(int(col.min()) - 1, 0), min(int(np.ceil(col.max())) + 1, size)
    r0, r1 = max(int(row.min()) - 1, 0), min(int(np.ceil(row.max())) + 1, size)
    local = _pixel_rays(size).reshape(size, size, 3)[r0:r1, c0:c1].reshape(-1, 3)
    dirs = local[:, :1] * right + local[:, 1:2] * up + local[:, 2:] * forward  # no BLAS: cheap and contention-free
    return origin, dirs


def _shade(soup: MeshSoup, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    rgb = np.einsum("nc,nck->nk", bary, soup.corner_rgb[face].astype(np.float64))
    tex = soup.texture[face]
    for t in np.unique(tex[tex >= 0]):
        sel = np.flatnonzero(tex == t)
        image = soup.textures[t]
        uv = np.mod(np.einsum("nc,nck->nk", bary[sel], soup.uv[face[sel]].astype(np.float64)), 1.0)
        h, w = image.shape[:2]
        x = np.clip((uv[:, 0] * w).astype(np.int64), 0, w - 1)
        y = np.clip(((1.0 - uv[:, 1]) * h).astype(np.int64), 0, h - 1)
        rgb[sel] = image[y, x].astype(np.float64) * (rgb[sel] / 255.0)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def virtual_scan(soup: MeshSoup, size: int = 512, points: int | None = None, seed: int = 0, merge: float = 0.5) -> VirtualScan:
    """Cast the six views' rays, keep first hits, fuse, merge points within `merge` pixels.

    With `points`, a random subset of that many fused points is kept before coloring (cheaper).
    """
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    lo, hi = soup.vertices.min(axis=0), soup.vertices.max(axis=0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(soup.vertices - center, axis=1).max()) or 1.0
    caster = RayMeshIntersector(trimesh.Trimesh(soup.vertices, soup.faces, process=False, validate=False))
    pad = 1e-3 * radius
    hits_xyz, hits_face, hits_dir = [], [], []
    for view in VIEW_DIRECTIONS:
        origin, d = _view_rays(view, center, radius, lo - pad, hi + pad, size)
        face, ray, loc = caster.intersects_id(np.broadcast_to(origin, d.shape), d, multiple_hits=False, return_locations=True)
        hits_xyz.append(loc)
        hits_face.append(face)
        hits_dir.append(d[ray])
    xyz = np.concatenate(hits_xyz)
    if len(xyz) == 0:
        return VirtualScan(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32), np.zeros(0, np.int64), 0)
    face = np.concatenate(hits_face).astype(np.int64)
    ray_dir = np.concatenate(hits_dir)
    # merge near-duplicates seen by several cameras: one point per voxel of about half a pixel
    pixel = 2 * CAMERA_DISTANCE * radius * np.tan(HALF_FOV) / size
    cell = np.floor((xyz - lo + pad) / (merge * pixel)).astype(np.int64)
    dims = cell.max(axis=0) + 1
    _, keep = np.unique((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2], return_index=True)
    fused = len(keep)
    if points is not None and fused > points:
        keep = np.random.default_rng(seed).choice(keep, points, replace=False)
    keep = np.sort(keep)
    xyz, face, ray_dir = xyz[keep], face[keep], ray_dir[keep]
    tri = soup.vertices[soup.faces[face]]
    bary = np.clip(np.nan_to_num(trimesh.triangles.points_to_barycentric(tri, xyz), nan=1 / 3), 0, 1)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)
    normal[np.einsum("ni,ni->n", normal, ray_dir) > 0] *= -1
    return VirtualScan(xyz, _shade(soup, face, bary), normal.astype(np.float32), face, fused)


MAX_VIEW_SIZE = 4096  # pixels: 6 views of 4096^2 rays is about 100M rays, the most a dense import casts


def view_size(points: int) -> int:
    """Pixel size of the six views whose fused cloud should hold `points` points: 512 px views
    fuse to about 0.25-0.4M points of a shape (1024 px to 1.2-1.8M), so the side grows as the
    square root, in steps of 128 px."""
    return int(min(MAX_VIEW_SIZE, max(512, np.ceil(512 * np.sqrt(points / 250_000) / 128) * 128)))


def mesh_to_scan(
    soup: MeshSoup,
    group_sem: np.ndarray | None = None,
    group_ins: np.ndarray | None = None,
    parts: tuple[str, ...] = (),
    category: str | None = None,
    source: str | Path = "",
    point_limit: int = DEFAULT_POINT_LIMIT,
    points: int | None = FUSED_POINTS,
    size: int | None = 512,
    seed: int = 0,
) -> Scan:
    """A virtual scan of `soup`; per-piece labels (`group_sem/ins[group]`) are carried to the points.

    `points` subsamples the fused cloud at random (None keeps every fused point); `point_limit`
    is the usual scan limit applied after that. `size` None: views of `view_size(point_limit)`
    pixels, larger (x1.5 each time, up to MAX_VIEW_SIZE) while they fuse to fewer points than that.
    """
    if soup.n_faces == 0:
        raise ScanError(f"{source}: the mesh has no faces; load it as a point cloud instead")
    want = points if points is not None else point_limit
    side = size or view_size(want)
    scan = virtual_scan(soup, size=side, points=points, seed=seed)
    while size is None and 0 < scan.fused < want and side < MAX_VIEW_SIZE:
        side = min(MAX_VIEW_SIZE, int(np.ceil(side * 1.5 / 128)) * 128)
        scan = virtual_scan(soup, size=side, points=points, seed=seed)
    if len(scan.xyz) == 0:
        raise ScanError(f"{source}: the virtual cameras saw no surface (degenerate mesh); check the file")
    sem = ins = None
    if group_sem is not None:
        group = soup.group[scan.face]
        sem = np.asarray(group_sem, np.int32)[group]
        ins = np.asarray(group_ins, np.int32)[group] if group_ins is not None else np.full(len(group), -1, np.int32)
    result = make_scan(scan.xyz, scan.rgb if soup.colored else None, scan.normal, sem, ins, parts, category, source, point_limit=point_limit, seed=seed)
    notice = f"mesh turned into a virtual scan: {scan.fused:,} visible points from 6 views, {len(scan.xyz):,} kept"
    return replace(result, notices=(notice,) + result.notices)


def load_mesh(path: str | Path, point_limit: int = DEFAULT_POINT_LIMIT, points: int | None = FUSED_POINTS, size: int | None = 512) -> Scan:
    """An .obj/.glb/.gltf/.stl/.ply/.off mesh as a virtual scan (no labels)."""
    path = Path(path)
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise ScanError(f"{path}: {path.suffix or 'no extension'} is not a mesh format; use one of {', '.join(MESH_EXTENSIONS)}")
    meshes = read_trimesh(path)
    if not meshes:
        raise ScanError(f"{path}: the file has no faces (a point cloud, not a mesh); load it as a point cloud instead")
    return mesh_to_scan(soup_from_meshes(meshes), source=path, point_limit=point_limit, points=points, size=size)
