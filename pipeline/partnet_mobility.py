"""PartNet-Mobility folders as labeled scans, with the category's PartNet-Ensembled part names.

A folder holds textured_objs/*.obj (+ .mtl, ../images textures), result.json (the PartNet part
tree; leaves list their obj files), mobility_v2.json / semantics.txt (the movable links) and
meta.json (model_cat = the category). The meshes become a virtual scan (pipeline.mesh_scan), and
every tree node is mapped to a part name by name rules: a node whose name is a part name (or a
known synonym such as rotation_lid, cabinet_door, chair_back) starts a new part instance, and its
descendants inherit it unless a deeper node names another part (a handle on a door); the root
stands for the whole object and never names a part (a Switch's root is "Switch"). Leaves no
rule reaches fall back to their mobility link's semantic label, and an instance that spans
several mobility links is split per link. The rules were checked against ../shared/data/fused,
which was made the same way (label and instance counts).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import ScanError
from pipeline.mesh_scan import FUSED_POINTS, mesh_to_scan, read_trimesh, soup_from_meshes
from pipeline.scan import DEFAULT_POINT_LIMIT, Scan

META_PATH = Path(__file__).with_name("data") / "partnete_meta.json"

# PartNet node name -> PartNet-Ensembled part name, for names that are not themselves a part name.
SYNONYMS: dict[str, str] = {
    "rotation_lid": "lid",
    "translation_lid": "lid",
    "cover_lid": "lid",
    "rotation_blade": "blade",
    "translation_blade": "blade",
    "cabinet_door": "door",
    "rotation_door": "door",
    "translation_door": "door",
    "keyboard_tray": "drawer",
    "chair_arm": "arm",
    "chair_back": "back",
    "chair_seat": "seat",
    "chair_base": "leg",
    "tabletop_connector": "tabletop",
    "outside_frame": "frame",
    "control_button": "button",
    "toggle_button": "switch",
    "display_panel": "display",
}
# Category-specific names (checked against the fused reference shapes).
CATEGORY_SYNONYMS: dict[str, dict[str, str]] = {
    "Bottle": {"mouth": "lid"},
    "Eyeglasses": {"base_body": "body", "glasses_body": "body"},
    "Table": {"caster": "wheel"},
}


@dataclass(frozen=True)
class Leaf:
    """A leaf of the part tree: its obj files and the PartNet-Ensembled label it gets."""

    path: str  # node names from the root, "/"-joined
    objs: tuple[str, ...]
    part: str | None
    instance: int  # -1 = no part
    link: int = -1  # the mobility link (movable piece) the leaf belongs to, -1 = unknown


def category_parts(category: str) -> tuple[str, ...]:
    meta = json.loads(META_PATH.read_text())
    if category not in meta:
        raise ScanError(f"{META_PATH}: category {category!r} is not a PartNet-Ensembled category")
    return tuple(meta[category])


def part_of(name: str, category: str, parts: tuple[str, ...]) -> str | None:
    """The part a PartNet node or link name stands for in `category`, or None."""
    name = name.strip().lower()
    part = name if name in parts else CATEGORY_SYNONYMS.get(category, {}).get(name, SYNONYMS.get(name))
    return part if part in parts else None


def _read_json(path: Path):
    if not path.is_file():
        raise ScanError(f"{path}: missing; a PartNet-Mobility folder needs result.json, meta.json and textured_objs/")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ScanError(f"{path}: not valid JSON ({getattr(exc, 'msg', type(exc).__name__)}); re-download the folder") from None


@dataclass(frozen=True)
class Links:
    """The movable links of mobility_v2.json: which link holds each tree node, and its part (semantics.txt)."""

    node_link: dict[int, int]
    node_part: dict[int, str]


def read_links(folder: Path, category: str, parts: tuple[str, ...]) -> Links:
    mobility, semantics = folder / "mobility_v2.json", folder / "semantics.txt"
    if not mobility.is_file():
        return Links({}, {})
    labels = {}
    if semantics.is_file():
        for line in semantics.read_text().splitlines():
            fields = line.split()
            if len(fields) >= 3:
                labels[fields[0]] = fields[2]
    node_link, node_part = {}, {}
    links = _read_json(mobility)
    if not isinstance(links, list) or not all(isinstance(link, dict) for link in links):
        raise ScanError(f"{mobility}: expected a list of links; re-download the folder")
    for link in links:
        link_id = int(link.get("id", -1))
        part = part_of(labels.get(f"link_{link_id}", ""), category, parts)
        for node in link.get("parts") or []:
            if isinstance(node, dict) and "id" in node:
                node_link[int(node["id"])] = link_id
                if part is not None:
                    node_part[int(node["id"])] = part
    return Links(node_link, node_part)


def part_leaves(tree: list[dict], category: str, parts: tuple[str, ...], links: Links | None = None) -> list[Leaf]:
    """Walk the part tree top-down, giving each leaf its part, instance and link (see module doc)."""
    leaves: list[Leaf] = []
    links = links or Links({}, {})
    count = 0

    def walk(node: dict, names: tuple[str, ...], ids: tuple[int, ...], part: str | None, instance: int) -> None:
        nonlocal count
        name = str(node.get("name", node.get("text", "")))
        ids = (int(node.get("id", -1)),) + ids
        own = part_of(name, category, parts) if names else None  # the root is the whole object (e.g. "Switch")
        if own is not None and own != part:
            part, instance, count = own, count, count + 1
        children = node.get("children") or []
        if children:
            for child in children:
                walk(child, names + (name,), ids, part, instance)
            return
        if part is None and ids[0] in links.node_part:
            part, instance, count = links.node_part[ids[0]], count, count + 1
        link = next((links.node_link[i] for i in ids if i in links.node_link), -1)
        leaves.append(Leaf("/".join(names[1:] + (name,)), tuple(node.get("objs", ())), part, instance, link))

    for root in tree:
        walk(root, (), (), None, -1)
    return leaves


def load_partnet_mobility(folder: str | Path, point_limit: int = DEFAULT_POINT_LIMIT, points: int | None = FUSED_POINTS,
                          size: int | None = 512) -> Scan:
    """A PartNet-Mobility folder as a labeled virtual scan (sem/ins over the category's parts);
    `points`, `size`: pipeline.mesh_scan.mesh_to_scan's (size None: views as large as the limit needs)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ScanError(f"{folder}: not a folder; a PartNet-Mobility shape is a folder with result.json and textured_objs/")
    meta = _read_json(folder / "meta.json")
    category = str(meta.get("model_cat", "")) if isinstance(meta, dict) else ""
    if not category:
        raise ScanError(f"{folder / 'meta.json'}: no model_cat; cannot tell the category")
    if category not in json.loads(META_PATH.read_text()):
        raise ScanError(f"{folder / 'meta.json'}: model_cat {category!r} is not a PartNet-Ensembled category; fix model_cat")
    parts = category_parts(category)
    tree = _read_json(folder / "result.json")
    if not isinstance(tree, list):
        raise ScanError(f"{folder / 'result.json'}: expected a list of part-tree roots")
    leaves = part_leaves(tree, category, parts, read_links(folder, category, parts))
    meshes, groups = [], []
    for i, leaf in enumerate(leaves):
        for obj in leaf.objs:
            for mesh in read_trimesh(folder / "textured_objs" / f"{obj}.obj"):
                meshes.append(mesh)
                groups.append(i)
    if not meshes:
        raise ScanError(f"{folder}: the part tree names no mesh with faces under textured_objs/")
    group_sem = np.array([parts.index(leaf.part) if leaf.part else -1 for leaf in leaves], np.int32)
    # an instance is a named node's piece within one movable link (a swivel chair's column turns
    # with the seat, apart from the star legs), numbered 0.. in tree order
    group_ins = np.full(len(leaves), -1, np.int32)
    labeled = group_sem >= 0
    keys = np.array([(leaf.instance, leaf.link) for leaf in leaves], np.int64).reshape(-1, 2)
    if labeled.any():
        group_ins[labeled] = np.unique(keys[labeled], axis=0, return_inverse=True)[1].ravel()
    return mesh_to_scan(soup_from_meshes(meshes, groups), group_sem, group_ins, parts, category, folder,
                        point_limit=point_limit, points=points, size=size)
