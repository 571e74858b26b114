"""The prototype's tune fits LightGBM, the sparse model, the label transfer's references and the
border model on a second thread beside its MLP (`prototype.SIDE_THREAD`): the prompt must be the
one the fits give one after the other, bit for bit."""

from __future__ import annotations

import pipeline.detectors.prototype as P
from pipeline.ensemble import TRANSFER_SHAPES
from pipeline.superpoints import DENSE_POINTS


def test_the_side_thread_gives_the_prompt_of_the_fits_in_turn(monkeypatch):
    from pipeline.demo import generate

    # dense shapes (so a sparse model is fitted) and more than TRANSFER_SHAPES of them (so the
    # sparse references and their leave-one-out trust are built)
    train = [generate("Kettle", seed=s, points=DENSE_POINTS) for s in range(TRANSFER_SHAPES + 1)]
    parts = list(train[0].parts)
    detector = P.PrototypeDetector(epochs=20)
    monkeypatch.setattr(P, "SIDE_THREAD", True)
    side = detector.tune(train, parts)
    monkeypatch.setattr(P, "SIDE_THREAD", False)
    turn = detector.tune(train, parts)
    assert f"{P.SPARSE_PREFIX}w0" in side.tensors and "transfer_trust" in side.tensors and side.meta.get("gbm")
    assert list(side.tensors) == list(turn.tensors)
    for k, v in turn.tensors.items():
        assert v.dtype == side.tensors[k].dtype and v.tobytes() == side.tensors[k].tobytes(), k
    skip = {"seconds", "date"}
    assert {k: v for k, v in side.meta.items() if k not in skip} == {k: v for k, v in turn.meta.items() if k not in skip}
