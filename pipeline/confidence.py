"""What Propose hands the user to start from: only what the detector is sure of.

A proposal is worth showing only where fixing it costs fewer clicks than labeling from nothing.
Measured by replaying recorded starting states through app.annotator under each rule (same
shapes, same stores; clicks per part instance). Two sets of replays:

- `simulate --limit 8 --orders 2`, all five large categories (stores of 1-7 shapes; mean of the
  five, from nothing 5.85): the prototype's per-point part probabilities in region clicks cost
  clicks (6.45 with them, 5.74 without): where the detector is wrong its log-odds (down to -6.9)
  price a true part out of a click's region. Proposed instances scored under SURE are mostly
  wrong (Oven: 88-91% of those at 0.6-0.8 match no part with IoU 0.5); dropping them 5.74 ->
  5.60 (SURE 0.6 / 0.7 / 0.8: 5.67 / 5.60 / 5.69).
- whole categories, `--orders 2` (stores up to 23 shapes; StorageFurniture, Bottle, Table),
  tuned on the labelings of the first 8 files' shapes, judged on the others; clicks per
  instance with 4+ stored, mean of the three, tuning / held-out: probabilities off 6.02 /
  6.56, on from 4 stored 6.35 / 6.36, on from 8 stored 6.12 / 6.37. They cost clicks with 1-7
  stored (Table 4-7: 7.19 -> 7.96 tuning, 57 instances; Bottle 1-3: 1.17 -> 4.50) and saved
  them where the detector had seen 8+ shapes: StorageFurniture 8-15 held-out 5.98 -> 5.23 (48
  instances); elsewhere at 8+ mixed: StorageFurniture 16+ held-out even (6.98, 43), its tuning
  labelings at 16+ lost (6.88 -> 7.75, 16), Bottle and Table 8-15 +0.14 / +0.08. So PROBABILITIES_FROM = 8: better than from 4 on the tuning half and as good held out;
  off was 0.1 better on the tuning half (whose 8+ labelings are few: 22 instances) and 0.2
  worse held out; the last session's full run, with them off, had lost StorageFurniture 6.01
  -> 6.78 at 8-15 stored. SURE stays 0.7: showing more (0.5, 0.6) cost StorageFurniture about
  +0.3 clicks per instance on both halves; 0.8 moved clicks by under 0.1 without the
  probabilities and, with them, in no direction both halves agree on. A lower SURE for small
  instances (under 1% of the points: 0.6; handles score low under the size prior) lost
  held-out StorageFurniture 6.67 -> 7.08. Real `simulate --orders 1` runs (file order, whole
  category), 4+ stored, main -> from 8: StorageFurniture 6.45 -> 5.91 (held-out shapes 6.79 ->
  6.04, 53 instances), Bottle 3.69 -> 3.00 (held-out 2.78 -> 1.78, 9).

A prompt tuned on one shape proposed about as well as nothing (201 clicks for 44 instances
against 195), and a user who pushed one shape expects a proposal from it (issue 11's 1-shot
target), so FIRST_STORED is 1 (no gate); 2 makes Propose wait for a second stored shape.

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
PROBABILITIES_FROM = 8  # stored shapes of the category from which region clicks get the detector's per-point part probabilities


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
