"""`partslip bench detect`: the plumbing on the toy configs (quick), and the published sizes' architectures.

The real runs (16 fused shapes, 50k points, tiny/base models on 10 views at 800 px) are minutes
long; they are benchmarks, not tests. Here the same code runs on demo scans and toy models.
"""

from __future__ import annotations

import json

import pytest

from app.cli import main


def test_bench_detect_on_toy_configs_writes_measured_numbers(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = ["bench", "detect", "--size", "toy", "--device", "cpu", "--views", "2", "--image", "96", "--batch", "2"]
    args += ["--shapes", "1", "--points", "2000", "--data", str(tmp_path / "no-fused-shapes"), "--json", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "speed and memory figure only" in printed
    report = json.loads(out.read_text())
    proto = report["prototype"]
    assert proto["shapes"] == 1 and proto["propose_points"] == 2000 and proto["source"].startswith("demo scans")
    for key in ("tune_cold", "tune_cold_store", "push", "tune_warm", "propose"):
        assert proto[key]["wall_s"] > 0 and proto[key]["cpu_s"] >= 0
    assert proto["targets_s"] == {"tune": 10.0, "propose": 0.3}
    sizes = report["sizes"]
    assert "speed and memory figure only" in sizes["note"]
    assert set(sizes["rows"]) == {"grounding-dino cpu", "owlv2 cpu"}
    for row in sizes["rows"].values():
        assert row["views"] == 2 and row["image_px"] == 96 and row["batch"] == 2
        assert row["wall_s"] > 0 and row["peak_mib"] >= row["held_mib"] > 0 and row["parameters_m"] > 0 and row["weights_mib"] >= 0


def test_cuda_request_without_cuda_is_one_clear_line(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    code = main(["bench", "detect", "--no-prototype", "--size", "toy", "--device", "cuda"])
    err = capsys.readouterr().err
    assert code == 2 and "no CUDA device" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "size,dino_m,owl_m",
    [("tiny", 172, 155), ("base", 233, 438)],  # the model cards' parameter counts (grounding-dino-tiny/-base, owlv2 B/16, L/14)
)
def test_published_sizes_have_the_published_parameter_counts(size, dino_m, owl_m):
    torch = pytest.importorskip("torch")
    from transformers import GroundingDinoForObjectDetection, Owlv2ForObjectDetection

    from pipeline.detectors.tiny import published_grounding_dino, published_owlv2

    with torch.device("meta"):  # architecture only: no memory, no weights
        dino = GroundingDinoForObjectDetection(published_grounding_dino(size)[0])
        owl = Owlv2ForObjectDetection(published_owlv2(size)[0])
    assert sum(p.numel() for p in dino.parameters()) / 1e6 == pytest.approx(dino_m, rel=0.01)
    assert sum(p.numel() for p in owl.parameters()) / 1e6 == pytest.approx(owl_m, rel=0.01)
