import os
import subprocess
import sys
from pathlib import Path

import pytest

# An optional folder of test footage (the Oxford sequences, real photos and videos):
# NM_TEST_DATA, else a "shared/data" folder beside the checkout. Tests that need it skip
# without it.
SHARED = Path(os.environ.get("NM_TEST_DATA")
              or Path(__file__).resolve().parents[2] / "shared" / "data")


@pytest.fixture
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"no test footage folder at {SHARED} (set NM_TEST_DATA)")
    return SHARED


def run_cli(module: str, *args, cwd=None) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` and capture its output."""
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def assert_clean_error(r: subprocess.CompletedProcess, *words: str) -> None:
    """A user-facing failure: non-zero exit, one line on stderr, no traceback."""
    assert r.returncode != 0
    err = r.stderr.strip()
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
