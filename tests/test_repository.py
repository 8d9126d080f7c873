"""The repository's own rules: the README's layout map lists every file that has a job and nothing that
is gone, and the benchmark scripts are a package (no sys.path edits, nothing imported from tests/).

The map is the indented block under ``## Layout``: one entry per line at four spaces (a path, then its
description), continued on deeper-indented lines. Inside a folder's entry, ``sub/ (a.py, b.py (what it
does), ...)`` lists the files of ``sub/``; any other parenthesis is a description. A file is listed
when its name is written in its folder's scope, or when its path is an entry of its own.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plop_deploy", "export/plop_export", "runtime/plop_runtime")  # every .py (but __init__) and .c
SCRIPT_FOLDERS = {"benchmarks": (".py", ".sh"), "examples": None, ".ci": None, "scripts": None,
                  "docker": None}  # the files of these folders (not their subfolders); None: every file
FILE_WORD = re.compile(r"^[\w-]+\.(py|c|sh)$")  # what a listed name must resolve to, where it is written


def layout_map(readme: str) -> dict[str, set[str]]:
    """The words of the README's layout section by the scope they are written in: a folder ("pkg/",
    "pkg/sub/"), a file entry's own path (its description), "" for the entries' paths. Raises
    AssertionError on a section it cannot read."""
    assert "\n## Layout\n" in readme, "README.md has no '## Layout' section"
    section = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    entries: list[list[str]] = []
    for line in section.splitlines():
        if re.match(r"^ {4}\S", line):
            path, _, text = line[4:].partition(" ")
            entries.append([path, text])
        elif re.match(r"^ {5,}\S", line) and entries:
            entries[-1][1] += " " + line.strip()
    words: dict[str, set[str]] = defaultdict(set)
    for path, text in entries:
        words[""].add(path)
        stack = [path]
        tokens = re.findall(r"[()]|[^\s()]+", text)
        for i, token in enumerate(tokens):
            if token == "(":
                before = tokens[i - 1].strip("`") if i else ""
                folder = stack[-1].endswith("/") and before.endswith("/") and "/" not in before[:-1]
                stack.append(stack[-1] + before if folder else stack[-1])
            elif token == ")":
                assert len(stack) > 1, f"README layout entry {path}: a ')' closes nothing"
                stack.pop()
            else:
                words[stack[-1]].add(token.strip("`").rstrip(",;:."))
        assert len(stack) == 1, f"README layout entry {path}: {len(stack) - 1} '(' left open"
    return words


def files_with_a_job() -> list[str]:
    """Repository paths the map must list: package modules and C sources, benchmark scripts, examples,
    CI, scripts and Docker files."""
    found = []
    for package in PACKAGES:
        for p in (ROOT / package).rglob("*"):
            if p.is_file() and p.suffix in (".py", ".c") and p.name != "__init__.py" and "__pycache__" not in p.parts:
                found.append(p.relative_to(ROOT).as_posix())
    for folder, suffixes in SCRIPT_FOLDERS.items():
        for p in (ROOT / folder).iterdir():
            if p.is_file() and p.name != "__init__.py" and (suffixes is None or p.suffix in suffixes):
                found.append(p.relative_to(ROOT).as_posix())
    return sorted(found)


def test_the_readme_layout_lists_every_file_with_a_job():
    words = layout_map((ROOT / "README.md").read_text())
    missing = []
    for path in files_with_a_job():
        folder, _, name = path.rpartition("/")
        if path not in words[""] and name not in words[folder + "/"]:
            missing.append(path)
    assert not missing, ("README.md's Layout section does not list " + ", ".join(missing) + ": write each name in "
                         "its folder's entry (a subfolder as 'sub/ (a.py, b.py, ...)') with what it does")


def test_the_readme_layout_names_no_file_that_is_gone():
    words = layout_map((ROOT / "README.md").read_text())
    gone = sorted({path for path in words[""] if not (ROOT / path).exists()}
                  | {folder + word for folder, names in words.items() if folder.endswith("/") for word in names
                     if FILE_WORD.match(word) and not (ROOT / folder / word).is_file()})
    assert not gone, "README.md's Layout section names files that do not exist: " + ", ".join(gone)


def test_the_layout_reader_scopes_subfolders():
    readme = ("intro\n\n## Layout\n\n    pkg/        a.py (what (it) does), sub/ (b.py,\n"
              "                c.py), d/e.py\n    top.toml    f.py\n\n## Next\n\n    g.py\n")
    words = layout_map(readme)
    assert {"a.py", "d/e.py"} <= words["pkg/"] and {"b.py", "c.py"} <= words["pkg/sub/"]
    assert words[""] == {"pkg/", "top.toml"} and words["top.toml"] == {"f.py"}
    assert "g.py" not in set().union(*words.values())


def test_benchmark_scripts_are_a_package():
    assert (ROOT / "benchmarks" / "__init__.py").is_file()
    offenders = []
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        text = script.read_text()
        if "sys.path.insert" in text or "sys.path.append" in text:
            offenders.append(f"{script.name}: edits sys.path (import a sibling as 'from .name import ...')")
        if re.search(r"^\s*(from|import)\s+(tests|test_\w+)\b", text, re.M) or '"tests"' in text:
            offenders.append(f"{script.name}: imports from tests/ (move the shared code into benchmarks or a package)")
    assert not offenders, "; ".join(offenders)
