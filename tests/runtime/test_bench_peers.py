"""plop-bench --vs-torch: a torch peer this machine cannot run is skipped with its reason, the rest measured.

The failure is forced (the peer's build raises the error oneDNN raises for a BF16 LSTM on an AVX2-only
CPU), so the test is the same on every machine. The cases run in this process, so the patch applies.
"""

from __future__ import annotations

import pytest

import test_bundle as bundles
from plop_runtime.errors import EngineError
from plop_runtime.tools import bench

pytestmark = pytest.mark.skipif(not bundles._has_plop_export(), reason="plop_export's pipeline is not importable")

ONEDNN = "could not create a primitive descriptor for the LSTM forward propagation primitive"


@pytest.fixture
def peers(tmp_path, monkeypatch, request):
    """(bundle folder, its source checkpoint, TorchRunner); torch's thread count restored afterwards."""
    torch = pytest.importorskip("torch")
    from plop_deploy.checkpoint import save_checkpoint
    from plop_export.torch_runner import TorchRunner

    threads = torch.get_num_threads()
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    folder, model = bundles.make_bundle(tmp_path, "no-seg", with_model=True)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, model, step=1, epoch=0, metrics={}, train_meta={})
    return folder, ckpt, TorchRunner


def _fail_in(monkeypatch, runner_class, method: str, mode: str) -> None:
    """Make ``runner_class.<method>`` raise oneDNN's RuntimeError for runners of ``mode``."""
    real = getattr(runner_class, method)

    def failing(self, *args):
        if self.mode == mode:
            raise RuntimeError(f"{ONEDNN}. Run workload with environment variable ONEDNN_VERBOSE=all to get "
                               "additional diagnostic information.")
        return real(self, *args)

    monkeypatch.setattr(runner_class, method, failing)


@pytest.mark.parametrize("method,stage", [("_build", "building and warming up"),
                                          ("infer_impl", "the load-time probe inference")])
def test_torch_failures_at_activation_are_engine_errors(peers, monkeypatch, method, stage):
    from plop_runtime.bundle import load_bundle

    folder, ckpt, runner_class = peers
    _fail_in(monkeypatch, runner_class, method, "eager")
    runner = runner_class.from_checkpoint(load_bundle(folder), ckpt, mode="eager", threads=1)
    with pytest.raises(EngineError, match=f"torch-eager: {stage} .*PyTorch eager FP32 failed on this machine: "
                                          f"RuntimeError: {ONEDNN}.*use another torch peer"):
        runner.activate()
    assert not runner.is_active


def test_a_peer_that_cannot_run_is_skipped_and_the_others_are_measured(peers, monkeypatch, tmp_path):
    folder, ckpt, runner_class = peers
    _fail_in(monkeypatch, runner_class, "_build", "compile-bf16")
    monkeypatch.setattr(bench, "_run_isolated", bench.measure_case)
    settings = bench.BenchSettings(bundles=(str(folder),), engines=("onnxruntime",), threads=1, duration=0.1,
                                   warmup=0.0, frames=22, repeats=1, vs_torch=str(ckpt),
                                   torch_engines=("torch-eager", "torch-compile-bf16"))
    report = bench.run_bench(settings, progress=False)

    rows = {r["engine"]: r for r in report["results"]}
    assert list(rows) == ["onnxruntime", "torch-eager", "torch-compile-bf16"]
    skipped = rows["torch-compile-bf16"]
    assert skipped["skipped"].startswith("EngineError: torch-compile-bf16: building and warming up torch.compile")
    assert ONEDNN in skipped["skipped"] and "end_to_end" not in skipped
    assert skipped["variant"] == "no-seg" and skipped["precision"] == "bf16-autocast"
    for engine in ("onnxruntime", "torch-eager"):
        assert "skipped" not in rows[engine] and "error" not in rows[engine]
        assert rows[engine]["end_to_end"]["fps"] > 0 and rows[engine]["engine_only"]["fps"] > 0
    ratios = rows["onnxruntime"]["end_to_end"]
    assert "x_torch_eager" in ratios and "x_torch_compile_bf16" not in ratios

    for text in (bench.format_table(report), bench.format_markdown(report)):
        assert f"skipped: {skipped['skipped']}" in text
    pytest.importorskip("matplotlib")
    assert bench.plot_fps(report, tmp_path / "fps.png").stat().st_size > 0
