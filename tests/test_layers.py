"""The layer rules of docs/ARCHITECTURE.md: import-linter contracts kept, no import cycles, a torch-free --help."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def lint_imports() -> str:
    found = shutil.which("lint-imports", path=os.path.dirname(sys.executable)) or shutil.which("lint-imports")
    if found is None:
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    return found


def test_import_linter_contracts_are_kept():
    """The layers and the no-cycles contract of pyproject.toml ([tool.importlinter])."""
    done = subprocess.run([lint_imports(), "--config", str(ROOT / "pyproject.toml")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "2 kept, 0 broken" in done.stdout


def test_import_linter_would_catch_an_upward_import(tmp_path):
    """The layer contract is not vacuous: a copy of the package whose geometry imports the pipeline breaks it."""
    copy = tmp_path / "src"
    shutil.copytree(ROOT / "src" / "pomona", copy / "pomona", ignore=shutil.ignore_patterns("*.pt", "__pycache__"))
    (copy / "pomona" / "localize.py").write_text(
        (copy / "pomona" / "localize.py").read_text() + "\nfrom pomona.pipeline import Pipeline  # noqa\n")
    done = subprocess.run([lint_imports(), "--config", str(ROOT / "pyproject.toml")], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(copy)})
    assert done.returncode != 0
    assert "pomona.localize is not allowed to import pomona.pipeline" in done.stdout


@pytest.mark.parametrize("argv", [["--help"], ["predict", "--help"], ["model", "list", "--help"]])
def test_help_imports_no_torch(argv):
    code = ("import sys\nfrom pomona.cli import main\ntry:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))" % (argv,))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage: pomona" in done.stdout
    assert done.stdout.strip().splitlines()[-1] == "[]"
