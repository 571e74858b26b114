"""Measure speed: `partslip bench load|pipeline|detect|store|app|superpoints|orientation|label|region` prints measured numbers."""

from __future__ import annotations

import argparse
import importlib

TARGETS = {
    "load": "load a 1M-point binary PLY and turn a PartNet-Mobility mesh into a scan",
    "pipeline": "per-stage seconds of views, superpoints and lifting",
    "superpoints": "superpoint purity and counts over a folder of labeled scans",
    "detect": "detector forward time for 10 views",
    "store": "pushes per second and list/load times of the few-shot store",
    "app": "server-side click-to-recolor and load latency",
    "orientation": "prototype proposal of a z-up chair, lying vs turned upright (Up axis z)",
    "label": "partslip label scans per minute: local 1 and 2 workers, ray 2 workers",
    "region": "region-click quality and CPU, the full point graph vs a large scan's voxel-sample graph",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", required=True, metavar="TARGET")
    for name, help_text in TARGETS.items():
        module = importlib.import_module(f"app.commands.bench_{name}")
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_bench=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench(args) or 0)
