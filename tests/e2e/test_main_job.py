"""The main job in miniature, through the real command-line tools: synthetic drive logs -> samples ->
train (tiny) -> export FP32 and INT8 -> runtime predictions scored like a submission -> plop-bench.

The same sequence as scripts/main_job.sh, at a size that runs in the default suite.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def run(tool: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(BIN / tool), *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{tool} {' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    work = tmp_path_factory.mktemp("job")
    data = work / "data"
    run("plop-data", "synth", "--out", str(data), "--scenes", "4", "--frames", "90", "--seed", "3", "--no-progress")
    run("plop-data", "build", "--data", str(data), "--config", "tiny", "--no-progress")
    ckpt = work / "tiny.pt"
    run("plop-train", "--data", str(data), "--config", "tiny", "--epochs", "1", "--max-steps", "6",
        "--batch-size", "4", "--out", str(ckpt), "--no-progress")
    fp32 = work / "bundles" / "noseg-fp32"
    int8 = work / "bundles" / "egoonly-int8"
    run("plop-export", str(ckpt), "--out", str(fp32), "--no-seg", "--eval-data", str(data), "--quiet")
    # The accuracy gate is exercised on a trained checkpoint elsewhere; six steps from scratch are not one
    # (their mixture weights are near uniform, so INT8 flips top modes): measured and recorded, not gated.
    run("plop-export", str(ckpt), "--out", str(int8), "--ego-only", "--int8", "--calib", str(data),
        "--calib-samples", "8", "--eval-data", str(data), "--report-only", "accuracy,branches,sensitivity", "--quiet")
    return {"work": work, "data": data, "ckpt": ckpt, "fp32": fp32, "int8": int8}


def test_bundles_carry_their_reports(job):
    for key, precision, variant in (("fp32", "fp32", "no-seg"), ("int8", "int8", "ego-only")):
        manifest = json.loads((job[key] / "plop.json").read_text())
        assert manifest["precision"] == precision and manifest["variant"] == variant
        assert {"parity", "accuracy"} <= set(manifest["reports"])
    manifest = json.loads((job["int8"] / "plop.json").read_text())
    assert manifest["quantization"]["recipe"] == "static-qdq"


def test_runtime_predictions_score_like_the_model(job):
    pred = job["work"] / "pred.json"
    run("plop-predict", str(job["fp32"]), "--data", str(job["data"]), "--split", "test", "--out", str(pred),
        "--no-progress")
    doc = json.loads(pred.read_text())
    assert doc["format"] == "plop-predictions" and doc["predictions"]
    assert {e["agent"] for e in doc["predictions"]} > {"ego"}  # neighbours too
    runtime_eval = job["work"] / "eval_runtime.json"
    torch_eval = job["work"] / "eval_torch.json"
    run("plop-eval", "--predictions", str(pred), "--data", str(job["data"]), "--split", "test",
        "--json", str(runtime_eval), "--no-progress")
    run("plop-eval", "--checkpoint", str(job["ckpt"]), "--data", str(job["data"]), "--split", "test",
        "--json", str(torch_eval), "--no-progress")
    r, t = json.loads(runtime_eval.read_text()), json.loads(torch_eval.read_text())
    # The runtime replays the raw logs; the model reads the samples built from the same logs by the
    # same preprocessing: the FP32 bundle must score what the checkpoint scores.
    r_ade = r["metrics"]["ego"]["model"]["minADE_12"]
    t_ade = t["metrics"]["ego"]["model"]["minADE_12"]
    assert abs(r_ade - t_ade) <= 1e-3 * max(1.0, t_ade), (r_ade, t_ade)


def test_eval_reports_strata_and_input_ablations(job):
    report_path = job["work"] / "eval_ablate.json"
    plot = job["work"] / "eval.png"
    proc = run("plop-eval", "--checkpoint", str(job["ckpt"]), "--data", str(job["data"]), "--split", "test",
               "--json", str(report_path), "--plot", str(plot), "--ablate", "camera,bev,neighbours", "--no-progress")
    report = json.loads(report_path.read_text())
    ego = report["metrics"]["ego"]
    assert {"ca_miss", "ca_right"} & set(ego["by_stratum"]) and set(ego["by_stratum"]) <= {
        "light", "lead_braking", "starting", "stopped", "turning", "free", "ca_miss", "ca_right"}
    for stratum in ego["by_stratum"].values():  # the model beside both physics baselines in every stratum
        assert set(stratum) == {"model", "cv", "ca"}
    assert sum(s["model"]["count"] for k, s in ego["by_stratum"].items() if k in ("ca_miss", "ca_right")) == \
        ego["model"]["count"]
    changes = report["ablations"]["changes"]
    assert set(changes) == {"camera", "bev", "neighbours"} and "all" in changes["camera"]["ego"]
    assert changes["neighbours"]["ego"]["all"]["confADE"] == 0.0  # the ego heads never read the neighbour tracks
    assert "Ego: change without each input" in proc.stdout and "Ego by situation" in proc.stdout
    assert (job["work"] / "eval_strata.png").is_file() and plot.is_file()
    bad = subprocess.run([str(BIN / "plop-eval"), "--checkpoint", str(job["ckpt"]), "--data", str(job["data"]),
                          "--ablate", "lidar"], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown input" in bad.stderr + bad.stdout


def test_bench_report_has_every_field(job):
    out = job["work"] / "bench.json"
    md = job["work"] / "bench.md"
    png = job["work"] / "bench.png"
    proc = run("plop-bench", str(job["fp32"]), str(job["int8"]), "--fps", "--engine", "onnxruntime,openvino",
               "--threads", "2", "--cores", str(min(os.sched_getaffinity(0))), "--data", str(job["data"]), "--duration", "0.5", "--warmup", "0.2",
               "--frames", "30", "--vs-torch", str(job["ckpt"]), "--json", str(out), "--markdown", str(md),
               "--plot", str(png), "--no-progress")
    assert "e2e FPS" in proc.stdout
    report = json.loads(out.read_text())
    assert set(report) >= {"machine", "versions", "settings", "results"}
    assert {"model", "flags", "usable_cores"} <= set(report["machine"]["cpu"])
    engines = {(r["variant"], r["engine"]) for r in report["results"]}
    assert ("no-seg", "torch-eager") in engines and ("ego-only", "openvino") in engines
    # A torch peer this CPU cannot run is skipped with its reason (torch-compile-bf16 on an AVX2-only CPU:
    # oneDNN has no BF16 LSTM there); every other case is measured.
    skipped = {r["engine"] for r in report["results"] if "skipped" in r}
    assert skipped <= {"torch-compile-bf16"}, [r for r in report["results"] if "skipped" in r]
    for r in report["results"]:
        assert "error" not in r, r
        if "skipped" in r:
            assert r["skipped"] and f"skipped: {r['skipped']}" in md.read_text()
            continue
        for key in ("startup_s", "first_inference_s", "peak_rss_mb", "model_bytes", "variant", "precision",
                    "image_size", "engine_settings"):
            assert key in r
        e2e, eng = r["end_to_end"], r["engine_only"]
        for key in ("fps", "mean_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms", "preprocess_share",
                    "postprocess_share", "engine_share"):
            assert key in e2e and e2e[key] >= 0
        assert eng["fps"] > 0 and eng["count"] >= 1
        if not r["engine"].startswith("torch"):
            assert "x_torch_eager" in e2e and ("x_torch_compile_bf16" in e2e) == ("torch-compile-bf16" not in skipped)
    assert md.read_text().count("|") > 20 and png.stat().st_size > 1000
