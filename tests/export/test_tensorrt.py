"""The TensorRT path without a GPU: naming, the manifest, verification, and the runner's decision.

TensorRT itself cannot run here. ``FakeTensorRT`` stands in for the ``tensorrt`` and Polygraphy
modules (it records what was asked of the builder; its "engine" runs the bundle's model.onnx in
ONNX Runtime) and ``probe_gpu`` is replaced by a fixed GPU, so every line of plop_runtime's
TensorRT module and of the export stage runs. ``scripts/check_tensorrt.py`` runs the real path on
an NVIDIA machine.
"""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from plop_export import bundle as bundle_stage
from plop_export.pipeline import export_bundle
from plop_runtime.bundle import load_bundle, read_verified_file
from plop_runtime.engines import tensorrt as trt
from plop_runtime.errors import EngineError, EngineUnavailableError, ExportError, IntegrityError, ManifestError

ROOT = Path(__file__).resolve().parents[2]
GPU = ("NVIDIA H100 80GB HBM3", "9.0")


class FakeTensorRT:
    """The ``tensorrt`` module and ``polygraphy.backend.trt`` as far as plop_runtime uses them."""

    def __init__(self, version: str = "10.3.0") -> None:
        self.__version__ = version
        self.builds: list[dict] = []  # one per plan built: the CreateConfig flags and the profile
        self.loaded: list[bytes] = []  # the plan bytes each engine was deserialised from

    # polygraphy.backend.trt
    class Profile(dict):
        def add(self, name, min, opt, max):
            self[name] = (tuple(min), tuple(opt), tuple(max))
            return self

    def CreateConfig(self, profiles, **flags):
        return {"profiles": profiles, **flags}

    def NetworkFromOnnxBytes(self, data: bytes):
        return data

    def EngineBytesFromNetwork(self, network: bytes, config: dict):
        def build() -> bytes:
            self.builds.append({k: v for k, v in config.items() if k != "profiles"} | {"profile": config["profiles"][0]})
            return b"PLAN|" + network  # a "plan" that carries the graph it was built from
        return build

    def EngineFromBytes(self, data: bytes):
        def load():
            self.loaded.append(data)
            return data
        return load

    def TrtRunner(self, engine: bytes):
        graph = engine.split(b"|", 1)[1] if engine.startswith(b"PLAN|") else None

        class Runner:
            def activate(self):
                if graph is None:
                    raise RuntimeError("not a plan this fake TensorRT built")
                self.session = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])

            def infer(self, feeds, check_inputs=True):
                names = [o.name for o in self.session.get_outputs()]
                return dict(zip(names, self.session.run(names, dict(feeds))))

            def deactivate(self):
                self.session = None

        return Runner()


@pytest.fixture
def fake_trt(monkeypatch):
    fake = FakeTensorRT()
    monkeypatch.setattr(trt, "_import_trt", lambda: (fake, fake))
    monkeypatch.setattr(trt, "probe_gpu", lambda: GPU)
    return fake


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def fp16_bundle(tiny_checkpoint, tmp_path_factory):
    """An ego-only FP32 bundle exported with a fake TensorRT asked for an fp16 plan."""
    mp = pytest.MonkeyPatch()
    fake = FakeTensorRT()
    mp.setattr(trt, "_import_trt", lambda: (fake, fake))
    mp.setattr(trt, "probe_gpu", lambda: GPU)
    try:
        out = export_bundle(tiny_checkpoint, tmp_path_factory.mktemp("trt") / "ego", variant="ego-only",
                            tensorrt=True, tensorrt_precision="fp16", progress=False)
    finally:
        mp.undo()
    return out, fake


# --- naming and precision ----------------------------------------------------------------------

def test_plan_precision_is_the_bundles_unless_asked():
    assert trt.plan_precision("fp32") == "fp32" and trt.plan_precision("int8") == "int8"
    assert trt.plan_precision("fp32", "fp16") == "fp16" and trt.plan_precision("int8", "int8") == "int8"
    with pytest.raises(EngineError, match="an INT8 \\(QDQ\\) bundle builds as int8 in TensorRT, not 'fp16'"):
        trt.plan_precision("int8", "fp16")
    with pytest.raises(EngineError, match="int8 needs an INT8 \\(QDQ\\) bundle: export with --int8"):
        trt.plan_precision("fp32", "int8")
    with pytest.raises(EngineError, match="precision must be one of"):
        trt.plan_precision("fp32", "fp8")


def test_plan_file_name_carries_the_precision():
    assert [trt.plan_file_name(p) for p in trt.PRECISIONS] == [f"model.{p}.plan" for p in trt.PRECISIONS]
    with pytest.raises(EngineError):
        trt.plan_file_name("half")


def test_profile_spans_batch_and_neighbours(fp16_bundle):
    bundle = load_bundle(fp16_bundle[0])
    shapes = {name: (lo, opt, hi) for name, lo, opt, hi in
              trt.profile_shapes(bundle.inputs, max_batch=4, max_neighbours=10)}
    assert shapes["ego_past"] == ((1, 20, 2), (1, 20, 2), (4, 20, 2))
    assert shapes["command"] == ((1,), (1,), (4,))
    nbr = trt.profile_shapes((trt.IOSpec("nbr_mask", "float32", ("batch", "neighbours")),), max_batch=1,
                             max_neighbours=10)
    assert nbr == [("nbr_mask", (1, 1), (1, 10), (1, 10))]  # N = 0 is never in the profile


# --- what the exporter ships -------------------------------------------------------------------

def test_exported_plan_is_named_listed_hashed_and_described(fp16_bundle, tiny_config):
    out, fake = fp16_bundle
    assert sorted(p.name for p in out.iterdir()) == ["model.fp16.plan", "model.onnx", "plop.json", "reference.bin"]
    manifest = json.loads((out / "plop.json").read_text())
    entry = manifest["files"]["tensorrt_plan"]
    assert entry == {"path": "model.fp16.plan", "sha256": _sha(out / "model.fp16.plan"),
                     "bytes": (out / "model.fp16.plan").stat().st_size}
    assert manifest["tensorrt"] == {"file": "tensorrt_plan", "path": "model.fp16.plan", "precision": "fp16",
                                    "tensorrt": "10.3.0", "gpu": GPU[0], "compute_capability": GPU[1],
                                    "max_batch": 1, "max_neighbours": tiny_config.max_neighbours}
    assert manifest["precision"] == "fp32"  # the ONNX stays FP32; the plan says what it was built in
    assert manifest["reports"]["tensorrt"]["built"] and manifest["reports"]["tensorrt"]["path"] == "model.fp16.plan"
    (build,) = fake.builds
    assert build["fp16"] and not (build["tf32"] or build["bf16"] or build["int8"])
    assert build["profile"]["image"][0][0] == 1
    bundle = load_bundle(out)  # the embedded manifest lists the plan too
    assert trt.PlanInfo.from_manifest(bundle.manifest).precision == "fp16"
    assert read_verified_file(bundle, "tensorrt_plan") == (out / "model.fp16.plan").read_bytes()


def test_default_plan_precision_is_the_bundles(tiny_checkpoint, tmp_path, fake_trt):
    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", precision="int8", recipe="dynamic",
                        tensorrt=True, progress=False)
    assert (out / "model.int8.plan").is_file()
    assert json.loads((out / "plop.json").read_text())["tensorrt"]["precision"] == "int8"
    assert fake_trt.builds[0]["int8"] and not fake_trt.builds[0]["fp16"]


def test_plan_is_written_inside_the_atomic_bundle_write(tiny_checkpoint, tmp_path, fake_trt, monkeypatch):
    def crash(path, text):
        raise KeyboardInterrupt("simulated crash while writing plop.json")

    monkeypatch.setattr(bundle_stage, "_write_text", crash)
    with pytest.raises(KeyboardInterrupt):
        export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", tensorrt=True, progress=False)
    assert fake_trt.builds and list(tmp_path.iterdir()) == []  # built, then nothing left behind


def test_impossible_plan_fails_before_the_export(tiny_checkpoint, tmp_path):
    with pytest.raises(ExportError, match="--tensorrt-precision: TensorRT int8 needs an INT8"):
        export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", tensorrt=True, tensorrt_precision="int8",
                      progress=False)
    with pytest.raises(ExportError, match="given without tensorrt"):
        export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", tensorrt_precision="fp16", progress=False)
    assert not (tmp_path / "b").exists()


def test_skip_is_recorded_and_ships_no_plan(tiny_checkpoint, tmp_path, caplog):
    available, reason = trt.availability()
    if available:
        pytest.skip("TensorRT and a GPU are present: the skip path cannot be exercised")
    out = export_bundle(tiny_checkpoint, tmp_path / "b", variant="ego-only", tensorrt=True, progress=False)
    manifest = json.loads((out / "plop.json").read_text())
    assert "tensorrt_plan" not in manifest["files"] and "tensorrt" not in manifest
    assert manifest["reports"]["tensorrt"] == {"built": False, "reason": f"TensorRT skipped: {reason}", "path": None,
                                               "bytes": 0}
    assert "TensorRT skipped" in caplog.text
    assert trt.PlanInfo.from_manifest(manifest) is None


# --- the manifest section ----------------------------------------------------------------------

def test_malformed_plan_descriptions_are_manifest_errors(fp16_bundle):
    manifest = json.loads((fp16_bundle[0] / "plop.json").read_text())
    no_section = {k: v for k, v in manifest.items() if k != "tensorrt"}
    with pytest.raises(ManifestError, match="needs both files.tensorrt_plan and a 'tensorrt' section"):
        trt.PlanInfo.from_manifest(no_section)
    bad_type = dict(manifest, tensorrt=dict(manifest["tensorrt"], max_batch="1"))
    with pytest.raises(ManifestError, match=r"fields \['max_batch'\] missing or of the wrong type"):
        trt.PlanInfo.from_manifest(bad_type)
    relabelled = dict(manifest, tensorrt=dict(manifest["tensorrt"], precision="fp32"))
    with pytest.raises(ManifestError, match="is 'model.fp16.plan' but the plan was built fp32"):
        trt.PlanInfo.from_manifest(relabelled)


# --- the decision ------------------------------------------------------------------------------

PLAN = trt.PlanInfo(path="model.fp16.plan", precision="fp16", tensorrt="10.3.0", gpu=GPU[0],
                    compute_capability=GPU[1], max_batch=2, max_neighbours=10)
HERE = trt.Device(tensorrt="10.3.0", gpu=GPU[0], compute_capability=GPU[1])


@pytest.mark.parametrize("plan,device,asked,use,why", [
    (PLAN, HERE, dict(), True, "model.fp16.plan matches TensorRT 10.3.0 on NVIDIA H100"),
    (PLAN, HERE, dict(precision="fp16", max_batch=2), True, "matches"),
    (None, HERE, dict(), False, "the bundle ships no TensorRT plan"),
    (PLAN, trt.Device("10.4.1", GPU[0], GPU[1]), dict(), False,
     "built with TensorRT 10.3.0, this machine has TensorRT 10.4.1"),
    (PLAN, trt.Device("10.3.0", "NVIDIA A100-SXM4-40GB", "8.0"), dict(), False,
     "built for NVIDIA H100 80GB HBM3 \\(compute capability 9.0\\), this GPU is NVIDIA A100-SXM4-40GB "
     "\\(compute capability 8.0\\)"),
    (PLAN, trt.Device("10.3.0", "NVIDIA H100 PCIe", "9.0"), dict(), False, "this GPU is NVIDIA H100 PCIe"),
    (PLAN, HERE, dict(precision="fp32"), False, "model.fp16.plan is fp16, fp32 was asked for"),
    (PLAN, HERE, dict(max_batch=4), False, "covers batch 1..2, max_batch 4 was asked for"),
    (PLAN, HERE, dict(max_neighbours=16), False, "covers neighbours 1..10, the model takes up to 16"),
])
def test_plan_decision(plan, device, asked, use, why):
    kwargs = dict(precision=None, max_batch=1, max_neighbours=10) | asked
    decided, reason = trt.plan_decision(plan, device, **kwargs)
    assert decided is use
    assert __import__("re").search(why, reason), reason


# --- the runner --------------------------------------------------------------------------------

def _feeds(bundle) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {s.name: (np.zeros([1], np.int64) if s.dtype == "int64" else
                     rng.normal(size=[d if isinstance(d, int) else 1 for d in s.shape]).astype(np.float32))
            for s in bundle.inputs}


def test_runner_uses_the_shipped_plan_when_it_matches(fp16_bundle, fake_trt):
    out, _ = fp16_bundle
    bundle = load_bundle(out)
    with trt.TensorRtRunner(bundle) as runner:
        result = runner.infer(_feeds(bundle))
        assert runner.describe()["plan"].startswith("shipped model.fp16.plan: model.fp16.plan matches TensorRT 10.3.0")
        assert runner.describe()["precision"] == "fp16"
    assert fake_trt.builds == [] and fake_trt.loaded == [(out / "model.fp16.plan").read_bytes()]
    reference = ort.InferenceSession(bundle.model_bytes, providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(result["ego_coef"], reference.run(["ego_coef"], _feeds(bundle))[0], rtol=1e-6)


def test_runner_builds_and_says_why_when_the_plan_does_not_fit(fp16_bundle, monkeypatch, caplog):
    fake = FakeTensorRT(version="10.4.1")
    monkeypatch.setattr(trt, "_import_trt", lambda: (fake, fake))
    monkeypatch.setattr(trt, "probe_gpu", lambda: GPU)
    bundle = load_bundle(fp16_bundle[0])
    with caplog.at_level(logging.WARNING, logger="plop_runtime"):
        with trt.TensorRtRunner(bundle) as runner:
            runner.infer(_feeds(bundle))
            source = runner.describe()["plan"]
    assert source == ("built fp32 from model.onnx: model.fp16.plan was built with TensorRT 10.3.0, this machine "
                      "has TensorRT 10.4.1")
    assert "model.fp16.plan was built with TensorRT 10.3.0" in caplog.text
    (build,) = fake.builds
    assert not build["fp16"] and not build["tf32"]  # the bundle's own precision: FP32, TF32 off
    assert fake.loaded == [b"PLAN|" + bundle.model_bytes]


def test_runner_asked_for_another_precision_builds_it(fp16_bundle, fake_trt):
    bundle = load_bundle(fp16_bundle[0])
    with trt.TensorRtRunner(bundle, precision="bf16") as runner:
        assert runner.describe()["plan"] == "built bf16 from model.onnx: model.fp16.plan is fp16, bf16 was asked for"
    assert fake_trt.builds[0]["bf16"]


def test_a_tampered_plan_is_refused(fp16_bundle, fake_trt, tmp_path):
    import shutil

    copy = Path(shutil.copytree(fp16_bundle[0], tmp_path / "copy"))
    plan = copy / "model.fp16.plan"
    plan.write_bytes(plan.read_bytes()[:-1] + b"X")  # same size, other content
    bundle = load_bundle(copy)  # other engines never read the plan: loading still works
    runner = trt.TensorRtRunner(bundle)
    with pytest.raises(IntegrityError, match="model.fp16.plan: sha256 mismatch"):
        runner.activate()
    assert not runner.is_active and fake_trt.loaded == []


def test_runner_without_a_gpu_says_so(fp16_bundle, monkeypatch):
    fake = FakeTensorRT()
    monkeypatch.setattr(trt, "_import_trt", lambda: (fake, fake))
    monkeypatch.setattr(trt, "_cuda_driver", lambda: None)
    with pytest.raises(EngineUnavailableError, match="no NVIDIA GPU driver found"):
        trt.TensorRtRunner(load_bundle(fp16_bundle[0])).activate()
    assert trt.availability() == (False, "no NVIDIA GPU driver found (libcuda could not be loaded); the tensorrt "
                                         "engine needs an NVIDIA GPU, use onnxruntime or openvino here")


def test_check_script_skips_cleanly_without_tensorrt():
    if trt.availability()[0]:
        pytest.skip("TensorRT and a GPU are present: run scripts/check_tensorrt.py itself")
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_tensorrt.py")], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("SKIPPED: ")
    required = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_tensorrt.py"), "--require"],
                              capture_output=True, text=True, timeout=300)
    assert required.returncode == 1 and "tensorrt" in required.stdout


def test_check_script_logic_passes_on_the_fake(fake_trt, tmp_path, capsys):
    import importlib.util

    loader = importlib.util.spec_from_file_location("check_tensorrt", ROOT / "scripts" / "check_tensorrt.py")
    script = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(script)
    assert script.main(["--out", str(tmp_path), "--precisions", "fp16", "--require"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads(printed[printed.index("{"):])
    assert summary["passed"] and [c["check"] for c in summary["checks"]] == [
        "fp16 plan shipped", "fp16 shipped plan runs", "fp16 matches ONNX Runtime",
        "fp16 plan not fitting is rebuilt, with the reason", "fp16 tampered plan refused"]
