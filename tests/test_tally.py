"""The instance tally (app/tally.py) agrees with a full count after every edit, undo and redo."""

from __future__ import annotations

import numpy as np

from app.editing import EditSession
from pipeline.demo import generate
from pipeline.superpoints import compute_superpoints


def full_count(session) -> tuple[dict[int, int], int]:
    labeled = session.ins >= 0
    part = {}
    for i, s in zip(session.ins[labeled], session.sem[labeled]):
        part.setdefault(int(i), int(s))
    return part, int(session.ins.max(initial=-1)) + 1


def test_the_tally_follows_every_edit_undo_and_redo():
    scan = generate("Chair", seed=0, points=3000)
    sp = compute_superpoints(scan)
    s = EditSession(scan, sp, parts=scan.parts, labels=(scan.sem, scan.ins))
    rng = np.random.default_rng(0)
    assert (s.instances(), s.next_instance()) == full_count(s)
    for step in range(60):
        kind = rng.integers(6)
        if kind == 0:
            s.assign(rng.integers(0, sp.count, 3), int(rng.integers(len(s.parts))), None)
        elif kind == 1 and s.instances():
            s.assign(rng.integers(0, sp.count, 2), int(rng.integers(len(s.parts))), int(rng.choice(list(s.instances()))))
        elif kind == 2:
            s.erase(rng.integers(0, sp.count, 4))
        elif kind == 3 and len(s.instances()) > 1:
            a, b = rng.choice(list(s.instances()), 2, replace=False)
            s.merge(int(a), int(b))
        elif kind == 4:
            s.undo()
        else:
            s.redo()
        assert (s.instances(), s.next_instance()) == full_count(s), step
    s.set_segmentation(s.segmentation())  # a whole-scan change recounts
    assert (s.instances(), s.next_instance()) == full_count(s)
    s.set_parts(s.parts[1:])  # a removed part's instances go
    assert (s.instances(), s.next_instance()) == full_count(s)
    s.undo()
    assert (s.instances(), s.next_instance()) == full_count(s)
