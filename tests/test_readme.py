"""The README's promises: its set-up commands are what CI runs, its full model-file
example is the shipped case study, and its API tour runs."""

from __future__ import annotations

import copy
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from ctabs.app.modelfile import parse_model
from ctabs.exceptions import ModelFileError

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


def test_lint_commands_are_what_ci_runs() -> None:
    """The README's Development section lists exactly the checks dev/lint.sh runs, and the
    test command (which CI runs) runs dev/lint.sh before the tests."""
    section = README.split("## Development", 1)[1]
    listed = re.findall(r"```sh\n(.*?)```", section, flags=re.S)[1].strip().splitlines()
    script = (ROOT / "dev" / "lint.sh").read_text(encoding="utf-8").splitlines()
    skip = ("#", "set ", "cd ", "start=", "echo ")
    run = [line for line in script if line.strip() and not line.startswith(skip)]
    assert listed == run
    steps = [step.strip() for step in _blocks("sh")[1].split("&&")]
    assert steps.index("bash dev/lint.sh") < steps.index("cargo test --release")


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
    # on the case study Kushner's bound (Thm_1a, sound constants) is vacuous at ε = 0.5
    # whatever the constants (docs/exact-law.md), while the exact law of the sampled error
    # makes closeness at ε = 0.5 nearly certain
    assert lines[1].endswith(" 1.0")
    assert 0.0 < float(lines[2].rsplit(" ", 1)[1]) < 1e-5


def _allowed_keys(data: dict, where: list) -> set[str]:
    """The keys parse_model accepts at ``where``, read from its unknown-key message."""
    doc = copy.deepcopy(data)
    table = doc
    for k in where:
        table = table.setdefault(k, {}) if isinstance(k, str) else table[k]
    table["zzz_not_a_key"] = 1
    with pytest.raises(ModelFileError, match="unknown key") as exc:
        parse_model(doc, "m.toml")
    listed = re.search(r"allowed: ([^)]*)\)", str(exc.value))
    assert listed is not None, str(exc.value)
    return set(listed.group(1).split(", "))


def test_model_file_reference_documents_every_key() -> None:
    """docs/model-file.md names, in code font, every key the parser accepts (asked from
    the parser itself, so a new key without documentation fails here)."""
    ref = (ROOT / "docs" / "model-file.md").read_text(encoding="utf-8")
    inline = re.sub(r"```.*?```", "", ref, flags=re.S)
    spans = re.findall(r"`([^`\n]+)`", inline)
    documented = {w for span in spans for w in re.findall(r"\w+", span)}
    data = tomllib.loads((ROOT / "examples" / "rooms100.toml").read_text(encoding="utf-8"))
    data["network"]["override"] = [{"index": 0}]
    places: list[list] = [
        [],
        ["model"],
        ["options"],
        ["subsystems", "room"],
        ["subsystems", "room", "X"],
        ["network"],
        ["network", "coupling"],
        ["network", "members", 0],
        ["network", "override", 0],
        ["abstraction"],
        ["abstraction", "inputs"],
        ["certificate"],
        ["spec"],
        ["simulation"],
        ["paper"],
    ]
    for where in places:
        keys = _allowed_keys(data, where)
        assert keys, where
        missing = sorted(keys - documented)
        assert not missing, (where, missing)
    for where in places[1:]:
        if len(where) == 1:
            assert f"## `[{where[0]}]`" in ref, where


def test_nothing_cites_files_outside_the_repository() -> None:
    """Docstrings, messages and comments point at docs/ and the paper's labels, never at
    the specification users of the wheel do not have."""
    spec = "SP" + "EC"  # spelled apart so this file does not match itself
    bad = re.compile(rf"{spec} §|{spec}\.md|\.\./shared|shared/{spec}")
    hits = []
    for top in ("python", "rust", "tests", "benches", "dev", "examples", "docs"):
        for path in sorted((ROOT / top).rglob("*")):
            if path.suffix not in {".py", ".pyi", ".rs", ".md", ".toml", ".sh"}:
                continue
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                if bad.search(line):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    for name in ("README.md", "pyproject.toml", "Cargo.toml"):
        text = (ROOT / name).read_text(encoding="utf-8")
        hits += [f"{name}: {m.group(0)}" for m in bad.finditer(text)]
    assert not hits, "\n".join(hits)
