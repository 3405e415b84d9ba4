"""The README's promises: its set-up commands are what CI runs, its full model-file
example is the shipped case study, and its API tour runs."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_setup_commands_are_what_ci_runs() -> None:
    sh = _blocks("sh")
    assert sh[0].strip() == "pip install . && ctabs run examples/rooms100.toml --out out/rooms100"
    test_cmd = sh[1].strip()
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    # CI spells each step with python3 -m; the steps and their order are the README's
    ci_line = next(line for line in ci.splitlines() if "pytest" in line and "&&" in line)
    norm = ci_line.replace("python3 -m pip", "pip")
    assert norm.strip() == test_cmd


def test_full_model_example_is_the_shipped_case_study() -> None:
    section = README.split("### Full example", 1)[1]
    block = re.search(r"```toml\n(.*?)```", section, flags=re.S)
    assert block is not None
    shipped = tomllib.loads((ROOT / "examples" / "rooms100.toml").read_text(encoding="utf-8"))
    assert tomllib.loads(block.group(1)) == shipped


def test_api_tour_runs() -> None:
    code = _blocks("python")[0]
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    # the sound closeness bound of the case study is vacuous at ε = 0.5 (SPEC §10)
    assert lines[1].endswith("1.0")
