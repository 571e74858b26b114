"""What Propose hands the user to start from: only what the detector is sure of.

A proposal is worth showing only where fixing it costs fewer clicks than labeling from nothing.
Measured on replays of `partslip simulate --limit 8 --orders 2` start states (StorageFurniture,
Oven, Bottle, Refrigerator, Table: each labeling's starting state replayed through
app.annotator under each rule, so shapes and stores are the same; clicks per part instance,
mean of the five; from nothing on the same labelings: 5.85):

- the prototype's per-point part probabilities in the region click cost clicks in every
  category: 6.45 with them, 5.74 without (Oven 4.64 -> 3.69, Refrigerator 9.15 -> 7.83). Where
  the detector is wrong its log-odds (down to -6.9) price a true part out of a click's region.
  Mixing them half with uniform, or keeping them only inside sure instances, did not help
  (measured on four of the five);
- proposed instances the detector scores under SURE are mostly wrong (Oven: 88-91% of those
  scoring 0.6-0.8 match no part with IoU 0.5) and cost a Remove click or a fresh start each;
  dropping them: 5.74 -> 5.60 (thresholds 0.6 / 0.7 / 0.8: 5.67 / 5.60 / 5.69);
- a prompt tuned on one shape proposed a little worse than nothing in four of the five
  categories (all five: 201 clicks for 44 instances against 195 from nothing; Table alone the
  other way). A 3% margin on 44 instances is within noise, and a user who pushed one shape
  expects a proposal from it (issue 11's 1-shot target), so FIRST_STORED is 1 (no gate); 2
  makes Propose wait for a second stored shape.

Only the prototype's scores are calibrated here, so other detectors' proposals pass unchanged.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from pipeline.errors import DetectorError
from pipeline.segmentation import Segmentation

if TYPE_CHECKING:
    from pipeline.detections import Detections
    from pipeline.detectors.base import Detector, Prompt
    from pipeline.scene import Scene

SURE = 0.7  # prototype instance_score under which a proposed instance is left unlabeled
FIRST_STORED = 1  # stored shapes a prototype prompt needs before Propose shows anything (2: measured a 3% margin only)
PROBABILITIES_FROM = 4  # stored shapes of the category from which region clicks get the detector's per-point part probabilities


def sure_instances(seg: Segmentation, least: float = SURE) -> Segmentation:
    """`seg` without the instances scored under `least` (their points unlabeled), ids compacted."""
    keep = np.asarray(seg.instance_score) >= least
    lookup = np.full(len(keep) + 1, -1, np.int32)  # index -1 (unlabeled) maps to the last entry
    lookup[np.flatnonzero(keep)] = np.arange(int(keep.sum()), dtype=np.int32)
    ins = lookup[seg.ins]
    sem = np.where(ins >= 0, seg.sem, -1).astype(np.int32)
    return Segmentation(sem, ins, seg.instance_part[keep], seg.instance_score[keep], seg.parts)


def stored_shapes(prompt: Prompt | None) -> int:
    """How many labeled shapes the prompt was tuned on (the store's ids in its meta)."""
    if prompt is None:
        return 0
    shapes = prompt.meta.get("shapes", 0)
    return len(shapes) if isinstance(shapes, (list, tuple)) else int(shapes)


def calibrated(detector: Detector) -> bool:
    """Whether this module's thresholds were measured on the detector's scores (the prototype's)."""
    from pipeline.detectors.prototype import PrototypeDetector

    return isinstance(detector, PrototypeDetector)


def presented(
    scene: Scene, parts: Sequence[str], detector: Detector, prompt: Prompt | None
) -> tuple[Detections, Segmentation, np.ndarray | None]:
    """Propose as the user starts from it: (boxes, the sure instances, per-point part
    probabilities for region clicks or None). The app's Propose and `partslip simulate` both
    call this. Raises DetectorError (one line) when the store is too small to propose from."""
    from pipeline.scene import propose

    if calibrated(detector) and prompt is not None and stored_shapes(prompt) < FIRST_STORED:
        raise DetectorError(
            f"the store holds {stored_shapes(prompt)} labeled shape of this category: a proposal from fewer than"
            f" {FIRST_STORED} costs more clicks than labeling from nothing, so label this one too and push it"
        )
    detections, seg = propose(scene, parts, detector, prompt)
    probabilities = None
    if calibrated(detector):
        seg = sure_instances(seg)
        if stored_shapes(prompt) >= PROBABILITIES_FROM:
            from pipeline.region import prototype_probabilities

            probabilities = prototype_probabilities(prompt, scene.scan, scene.superpoints, parts)
    return detections, seg, probabilities
