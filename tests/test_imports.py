"""Every module imports first in a fresh interpreter: an import cycle cannot come back unnoticed
(inside one test process, a module imported earlier would hide it)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                 for pkg in ("nm_core", "markeredit") for p in (ROOT / pkg).rglob("*.py")
                 if p.name != "__main__.py")


@pytest.mark.parametrize("module", MODULES)
@pytest.mark.long
def test_module_imports_first_in_a_fresh_interpreter(module):
    r = subprocess.run([sys.executable, "-c", f"import {module}"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr.strip().splitlines()[-1:]


def test_the_classical_matchers_load_without_torch():
    # torch costs a second or two of start-up: only a network needs it
    code = ("import sys, nm_core, markeredit.cli; nm_core.load_matcher('sift-h+flow'); "
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "False", (r.stdout, r.stderr)
