"""Packaging: the licence text and its SPDX metadata, and a checkout the README's Quick start leaves clean."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

try:
    import tomllib
except ImportError:  # Python 3.10
    tomllib = None


def _pyproject():
    if tomllib is None:
        pytest.skip("tomllib needs Python >= 3.11")
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def test_the_licence_is_the_full_apache_2_text_and_the_metadata_uses_its_spdx_id():
    text = (REPO / "LICENSE").read_text(encoding="utf-8")
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    # All nine sections of the terms and the end marker: the whole licence, not a pointer to it.
    for number, title in enumerate(["Definitions", "Grant of Copyright License", "Grant of Patent License",
                                    "Redistribution", "Submission of Contributions", "Trademarks",
                                    "Disclaimer of Warranty", "Limitation of Liability",
                                    "Accepting Warranty or Additional Liability"], start=1):
        assert re.search(rf"^\s*{number}\. {title}\.", text, re.M), title
    assert "END OF TERMS AND CONDITIONS" in text
    project = _pyproject()["project"]
    assert project["license"] == "Apache-2.0" and project["license-files"] == ["LICENSE"]
    assert not any(c.startswith("License ::") for c in project.get("classifiers", []))  # PEP 639: SPDX only
    torch_req = next(d for d in project["dependencies"] if re.match(r"torch\b(?!vision)", d))
    from packaging.requirements import Requirement

    assert "2.14.1" in Requirement(torch_req).specifier


def test_the_build_backend_writes_the_spdx_licence_metadata(tmp_path):
    """setuptools >= 77 (PEP 639): License-Expression and License-File, in a copy of the project files."""
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, tmp_path / name)
    (tmp_path / "src" / "pomona").mkdir(parents=True)
    (tmp_path / "src" / "pomona" / "__init__.py").write_text("")
    (tmp_path / "meta").mkdir()
    code = ("import sys\nfrom setuptools import build_meta\n"
            "print(build_meta.prepare_metadata_for_build_wheel(sys.argv[1]))")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "meta")], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    if done.returncode and "setuptools" in done.stderr and "No module named" in done.stderr:
        pytest.skip("setuptools is not installed")
    assert done.returncode == 0, done.stderr[-2000:]
    metadata = (tmp_path / "meta" / done.stdout.strip().splitlines()[-1] / "METADATA").read_text()
    assert "License-Expression: Apache-2.0" in metadata.splitlines()
    assert "License-File: LICENSE" in metadata.splitlines()


def test_no_stray_wheel_in_the_checkout():
    assert not list(REPO.glob("*.whl"))


def _quick_start_outputs():
    """What the README's Quick start writes: --out / --plot / --jsonl targets and `data convert`'s destinations,
    plus the defaults of the verbs it runs (train: runs/, val: eval/)."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    outputs = {"runs/", "eval/"}
    for line in section.splitlines():
        command = line.split("#", 1)[0]
        outputs.update(re.findall(r"--(?:out|plot|jsonl)\s+(\S+)", command))
        convert = re.search(r"pomona (?:data convert|foreground)\s+(\S+)\s+(\S+)", command)
        if convert:  # SOURCE DESTINATION
            outputs.add(convert.group(2))
    return sorted(outputs)


def test_the_quick_start_outputs_are_git_ignored():
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    outputs = _quick_start_outputs()
    assert subprocess.run(["git", "check-ignore", "-q", "--no-index", "src/pomona/x.py"], cwd=REPO).returncode == 1
    assert {"demo-out", "scenes", "info.png", "predictions", "picks", "picking", "fg-scenes"} <= {o.rstrip("/") for o in outputs}
    for output in outputs:
        probe = output.rstrip("/") + ("/x" if not Path(output).suffix else "")  # a file inside a folder output
        done = subprocess.run(["git", "check-ignore", "-q", "--no-index", probe], cwd=REPO)
        assert done.returncode == 0, f"{output} (written by the README's Quick start) is not git-ignored"
