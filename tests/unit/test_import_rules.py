"""The layering rules of .importlinter hold, and a rule that is broken is reported."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(
    not LINT_IMPORTS.exists(), reason=f"import-linter not installed ({LINT_IMPORTS})"
)


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={**os.environ, "PYTHONPATH": str(root)},
    )


def test_the_tree_keeps_every_contract():
    done = _lint(REPO)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "0 broken" in done.stdout


def test_a_core_that_imports_zenoh_breaks_its_contract(tmp_path):
    for package in ("exolink", "gaitsim", "services", "offline", "deploy"):
        shutil.copytree(
            REPO / package,
            tmp_path / package,
            ignore=shutil.ignore_patterns("__pycache__", "weights", "*.npz"),
        )
    shutil.copy(REPO / ".importlinter", tmp_path / ".importlinter")
    core = tmp_path / "services" / "torque" / "pid.py"
    core.write_text(core.read_text() + "\nimport zenoh  # a core must not\n")
    done = _lint(tmp_path)
    assert done.returncode == 1, done.stdout[-3000:]
    assert "BROKEN" in done.stdout and "services.torque.pid -> zenoh" in done.stdout
