"""The compiled module's stub (`_core.pyi`) describes the module that was built."""

from __future__ import annotations

import subprocess
import sys


def test_core_stub_matches_the_compiled_module() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "ctabs._core"],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr
