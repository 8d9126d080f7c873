"""docker/Dockerfile.runtime's steps, checked without Docker.

Light (default suite): the Dockerfile is parsed; what it COPYs exists and is not excluded by
.dockerignore; its RUN pip lines build the runtime wheel alone (--no-deps) and install only that
wheel (plus openvino when asked), whose declared dependencies hold no torch; and the image's CMD
arguments are accepted by the example script and run it on a tiny bundle.

Slow (``pytest -m slow tests/runtime/test_docker_steps.py -s``): the RUN lines themselves are
executed in a fresh virtual environment (``pip`` is the venv's, ``/wheels`` a temporary folder,
``useradd`` skipped), dependencies from PyPI; then no torch may be importable, the CMD must run a
prediction, and the site-packages size is printed. tests/runtime/test_wheel.py checks the wheel
the same way with its own commands; this one runs the Dockerfile's.
"""

from __future__ import annotations

import fnmatch
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "docker" / "Dockerfile.runtime"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def parse_dockerfile(path: Path = DOCKERFILE) -> list[dict]:
    """Stages in order: {"from", "name", "steps": [(INSTRUCTION, text)]}; continuation lines joined."""
    text = re.sub(r"\\\n\s*", " ", path.read_text())
    stages: list[dict] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        word = word.upper()
        if word == "FROM":
            parts = rest.split()
            stages.append({"from": parts[0], "name": parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else None,
                           "steps": []})
        elif stages:
            stages[-1]["steps"].append((word, rest.strip()))
    return stages


def _steps(stage: dict, word: str) -> list[str]:
    return [text for w, text in stage["steps"] if w == word]


def _ignored(relpath: str, patterns: list[str]) -> bool:
    ignored = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pat = pattern[1:] if negate else pattern
        parts = relpath.split("/")
        prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
        if any(fnmatch.fnmatch(p, pat) or fnmatch.fnmatch(p, pat.removeprefix("**/")) for p in prefixes):
            ignored = not negate
    return ignored


@pytest.fixture(scope="module")
def stages():
    return parse_dockerfile()


def test_two_stages_build_then_run(stages):
    assert len(stages) == 2 and stages[0]["name"] == "build"
    assert all(s["from"].startswith("python:") for s in stages)


def test_copied_sources_exist_and_are_not_dockerignored(stages):
    patterns = [p.strip() for p in (REPO / ".dockerignore").read_text().splitlines() if p.strip() and not p.startswith("#")]
    for stage in stages:
        for copy in _steps(stage, "COPY"):
            args = [a for a in shlex.split(copy) if not a.startswith("--")]
            if "--from=" in copy:
                continue
            for src in args[:-1]:
                rel = src.rstrip("/")
                assert (REPO / rel).exists(), f"COPY {src}: not in the repository"
                assert not _ignored(rel, patterns), f"COPY {src} is excluded by .dockerignore"
                if (REPO / rel).is_dir():  # the wheel build needs the package files inside it
                    files = [p.relative_to(REPO).as_posix() for p in (REPO / rel).rglob("*.py")]
                    assert files and not any(_ignored(f, patterns) for f in files if "__pycache__" not in f)


def test_run_pip_lines_install_the_runtime_wheel_alone(stages):
    build_runs = " && ".join(_steps(stages[0], "RUN"))
    assert re.search(r"pip wheel .*--no-deps .*-w /wheels \./runtime", build_runs), build_runs
    runs = " && ".join(_steps(stages[1], "RUN"))
    installs = re.findall(r"pip install ([^&;]*)", runs)
    assert installs and "/wheels/plop_runtime-*.whl" in installs[0]
    named = [tok for line in installs for tok in shlex.split(line) if not tok.startswith("-")]
    assert all(tok.startswith("/wheels/plop_runtime-") or tok.startswith("openvino") for tok in named), named
    assert not re.search(r"torch|plop[-_]deploy|plop[-_]export|\.\[|-e ", runs)
    deps = tomllib.loads((REPO / "runtime" / "pyproject.toml").read_text())["project"]["dependencies"]
    assert deps and not any(re.match(r"torch|onnx\b|plop", d) for d in deps), deps


def _cmd(stages) -> list[str]:
    cmd = _steps(stages[1], "CMD")
    assert len(cmd) == 1
    return json.loads(cmd[0])


def _tiny_dataset(root: Path) -> Path:
    from plop_runtime.logs import DriveLogWriter
    from plop_runtime.tools.replay import procedural_drive

    writer = DriveLogWriter(root / "logs" / "drive", scene="drive", source="test", camera={"fov_deg": 70})
    for frame in procedural_drive(4, points=1000, vehicles=3, image_size=(90, 160)):
        writer.add(frame)
    writer.close()
    return root


def _translate(argv: list[str], bundle: Path, data: Path) -> list[str]:
    """The CMD with its /data paths pointing at a tiny bundle and dataset, /app at examples/."""
    out = []
    for a in argv:
        if a.startswith("/data/bundles/"):
            a = str(bundle)
        elif a == "/data/data":
            a = str(data)
        elif a.startswith("/app/"):
            a = str(REPO / "examples" / Path(a).name)
        out.append(a)
    return out


def test_cmd_arguments_are_accepted_and_run(stages, tmp_path, capsys):
    argv = _cmd(stages)
    assert argv[0] == "python" and argv[1] == "/app/vehicle_loop.py"
    copied = [shlex.split(c) for c in _steps(stages[1], "COPY")]
    assert ["examples/vehicle_loop.py", "/app/vehicle_loop.py"] in copied
    bundle = _load("_bundle_factory", Path(__file__).with_name("test_bundle.py")).make_bundle(tmp_path)
    args = _translate(argv, bundle, _tiny_dataset(tmp_path / "data"))
    example = _load("vehicle_loop", Path(args[1]))
    assert example.main(args[2:]) == 0
    assert capsys.readouterr().out.count("target=(") == 4


def _site_size(site: Path) -> int:
    return sum(p.stat().st_size for p in site.rglob("*") if p.is_file() and not p.is_symlink())


@pytest.mark.slow
def test_dockerfile_run_steps_in_a_fresh_venv(stages, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(REPO / "runtime", src / "runtime",
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".plop-cache", "*.so"))
    wheels = tmp_path / "wheels"
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    env = dict(os.environ, PATH=f"{venv / 'bin'}:{os.environ['PATH']}", WITH_OPENVINO="0", PIP_DISABLE_PIP_VERSION_CHECK="1")
    env.pop("VIRTUAL_ENV", None)

    def run(line: str, cwd: Path) -> None:
        clauses = [c.strip() for c in line.replace("/wheels", str(wheels)).split("&&")]
        # useradd and the system packages (apt: the image's C compiler; this machine has its own)
        # need root and change nothing Python sees.
        script = " && ".join(c for c in clauses if not c.startswith(("useradd", "apt-get", "rm -rf /var/lib/apt"))) or "true"
        done = subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, f"RUN {script} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"

    for line in _steps(stages[0], "RUN"):
        run(line, src)
    assert sorted(p.name.split("-")[0] for p in wheels.iterdir()) == ["plop_runtime"]
    wheel = next(wheels.iterdir())
    assert any(n.startswith("plop_runtime/_tick") and n.endswith(".so") for n in zipfile.ZipFile(wheel).namelist()), \
        "the runtime wheel lacks its compiled tick loops (plop_runtime/_tick.c did not build)"
    for line in _steps(stages[1], "RUN"):
        run(line, tmp_path)
    assert not wheels.exists()  # the RUN line removes them, as in the image
    py = venv / "bin" / "python"
    assert subprocess.run([str(py), "-c", "import torch"], capture_output=True).returncode != 0

    bundle = _load("_bundle_factory", Path(__file__).with_name("test_bundle.py")).make_bundle(tmp_path)
    args = _translate(_cmd(stages), bundle, _tiny_dataset(tmp_path / "data"))
    done = subprocess.run([str(py)] + args[1:], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("target=(") == 4

    site = next((venv / "lib").glob("python*/site-packages"))
    sizes = sorted(((p.name, _site_size(p)) for p in site.iterdir() if p.is_dir()), key=lambda kv: -kv[1])
    assert "torch" not in dict(sizes)
    print(f"\nDockerfile.runtime steps: venv site-packages {_site_size(site) / 2**20:.1f} MiB; largest: "
          + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes[:5]))
