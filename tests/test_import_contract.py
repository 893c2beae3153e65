"""The layer contracts of pyproject.toml ([tool.importlinter]), checked by import-linter."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_import_contracts_hold():
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.fail("import-linter is not installed: pip install -e '.[test]'")
    run = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "broken" in run.stdout and " 0 broken" in run.stdout, run.stdout[-2000:]


@pytest.mark.slow
def test_compensator_modules_import_without_the_emulator():
    """An independent check of the first contract: import hil's product packages with firmware_sim hidden."""
    code = ("import sys, importlib, pkgutil; sys.modules['firmware_sim'] = None\n"
            "import hil\n"
            "for pkg in ('hil.core', 'hil.model', 'hil.protocol', 'hil.algorithms', 'hil.runtime', 'hil.telemetry',"
            " 'hil.commands'):\n"
            "    m = importlib.import_module(pkg)\n"
            "    for info in pkgutil.walk_packages(getattr(m, '__path__', []), pkg + '.'):\n"
            "        importlib.import_module(info.name)\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
