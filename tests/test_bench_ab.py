"""benches/ab_builds.py: two copies of the installed build, loaded as separate modules,
give the same bits on the bench MDP; a build argument that is not NAME=PATH is refused
with the argument named."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import ctabs._core as core

_BENCH = Path(__file__).resolve().parent.parent / "benches" / "ab_builds.py"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(_BENCH), *args], capture_output=True, text=True, timeout=300
    )


def test_two_loads_of_one_build_agree_bit_for_bit(tmp_path: Path) -> None:
    copy = tmp_path / "copy.so"
    shutil.copy(core.__file__, copy)
    r = _run("--n", "30", "--horizon", "3", "--repeat", "2", f"a={core.__file__}", f"b={copy}")
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if "same bits as a:" in ln]
    assert [ln.split()[0] for ln in rows] == ["a", "b"]
    assert all(ln.endswith("True") for ln in rows)


def test_a_build_that_is_not_name_equals_path_is_refused(tmp_path: Path) -> None:
    r = _run("--n", "30", str(tmp_path / "missing.so"))
    assert r.returncode == 2
    assert "missing.so" in r.stderr and "NAME=PATH" in r.stderr
