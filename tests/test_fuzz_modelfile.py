"""Fuzz of the model-file reader (issue 9): seeded random mutations of the shipped examples.

Every mutant is read in-process (``ctabs.load_model``) and through ``ctabs check``; the
outcome must be a ctabs error (one ``ctabs: error:`` line, exit status 2 for a file the
reader refuses) or a valid check — never another exception, a traceback, a signal or a
hang. Mutations: byte flips, deleted / duplicated lines, values swapped between keys,
huge, tiny and non-finite numbers, deep nesting, wrong types, truncation, invalid UTF-8,
misspelt keys. All mutants the reader accepts run the full ``ctabs check`` up to a small
budget; a sample of the refused ones also runs in a subprocess (a signal would kill it).
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import ctabs
import pytest
from ctabs.app.cli import main as cli_main
from ctabs.exceptions import CtabsError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))
N_CASES = 300
SEED = 20261216
# mutants the reader accepts are checked in full (SDPs), each a few seconds
FULL_CHECKS = 3
SUBPROCESS_SAMPLE = 6
CASE_TIMEOUT_S = 60

NUMBER = re.compile(rb"(?<![\w.])-?\d+(\.\d*)?([eE][-+]?\d+)?(?![\w.])")
ODD_NUMBERS = [
    b"1e308",
    b"-1e308",
    b"1.7976931348623157e308",
    b"5e-324",
    b"1e-320",
    b"99999999999999999999",
    b"-99999999999999999999",
    b"123456789012345678901234567890",
    b"9223372036854775808",
    b"nan",
    b"inf",
    b"-inf",
    b"0",
    b"-0.0",
    b"1e12",
    b"1e13",
    b"4000000000",
    b"-1",
]
ODD_VALUES = [b'"x"', b"true", b"[]", b"{}", b"[[]]", b'["1"]', b"[1, [2]]", b"1979-05-27"]


def _lines(b: bytes) -> list[bytes]:
    return b.split(b"\n")


def _value_lines(lines: list[bytes]) -> list[int]:
    return [i for i, ln in enumerate(lines) if b"=" in ln and not ln.lstrip().startswith(b"#")]


def mutate(src: bytes, rng: random.Random) -> tuple[bytes, list[str]]:
    """``src`` with 1 to 3 random mutations, and their names."""
    b = bytearray(src)
    done = []
    for _ in range(rng.randint(1, 3)):
        kind = rng.choice(
            [
                "flip",
                "delete",
                "duplicate",
                "swap",
                "number",
                "nest",
                "type",
                "truncate",
                "utf8",
                "key",
            ]
        )
        lines = _lines(bytes(b))
        vals = _value_lines(lines)
        if kind == "flip" and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif kind == "delete" and lines:
            del lines[rng.randrange(len(lines))]
            b = bytearray(b"\n".join(lines))
        elif kind == "duplicate" and lines:
            i = rng.randrange(len(lines))
            lines.insert(i, lines[i])
            b = bytearray(b"\n".join(lines))
        elif kind == "swap" and len(vals) >= 2:
            i, j = rng.sample(vals, 2)
            ki, _, vi = lines[i].partition(b"=")
            kj, _, vj = lines[j].partition(b"=")
            lines[i], lines[j] = ki + b"=" + vj, kj + b"=" + vi
            b = bytearray(b"\n".join(lines))
        elif kind == "number":
            nums = list(NUMBER.finditer(bytes(b)))
            if nums:
                m = rng.choice(nums)
                b[m.start() : m.end()] = rng.choice(ODD_NUMBERS)
        elif kind == "nest" and vals:
            i = rng.choice(vals)
            k = rng.choice([3, 40, 300, 3000])
            key = lines[i].partition(b"=")[0]
            lines[i] = key + b"= " + b"[" * k + b"1.0" + b"]" * k
            b = bytearray(b"\n".join(lines))
        elif kind == "type" and vals:
            i = rng.choice(vals)
            key = lines[i].partition(b"=")[0]
            lines[i] = key + b"= " + rng.choice(ODD_VALUES)
            b = bytearray(b"\n".join(lines))
        elif kind == "truncate" and b:
            b = b[: rng.randrange(len(b))]
        elif kind == "utf8":
            pos = rng.randrange(len(b) + 1)
            b[pos:pos] = rng.choice([b"\xff\xfe", b"\xc3", b"\x00", b"\xed\xa0\x80"])
        elif kind == "key" and vals:
            i = rng.choice(vals)
            key, eq, rest = lines[i].partition(b"=")
            lines[i] = key.rstrip() + b"x " + eq + rest
            b = bytearray(b"\n".join(lines))
        else:
            continue
        done.append(kind)
    return bytes(b), done


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


@pytest.fixture
def alarm():
    old = signal.signal(signal.SIGALRM, _alarm)
    yield lambda s: signal.setitimer(signal.ITIMER_REAL, s)
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.signal(signal.SIGALRM, old)


def _cli_check(path: Path, capsys) -> tuple[int, list[str]]:
    rc = cli_main(["check", str(path), "-q"])
    err = capsys.readouterr().err
    return rc, [ln for ln in err.splitlines() if ln.strip()]


def test_mutated_model_files_give_a_ctabs_error_or_a_valid_check(tmp_path, capsys, alarm):
    assert len(EXAMPLES) >= 3
    rng = random.Random(SEED)
    sources = [p.read_bytes() for p in EXAMPLES]
    refused: list[Path] = []
    accepted: list[Path] = []
    for case in range(N_CASES):
        k = rng.randrange(len(sources))
        data, kinds = mutate(sources[k], rng)
        path = tmp_path / f"case{case:03d}.toml"
        path.write_bytes(data)
        what = f"case {case} ({EXAMPLES[k].name}: {', '.join(kinds)})"
        alarm(CASE_TIMEOUT_S)
        try:
            ctabs.load_model(path)
        except CtabsError as exc:
            assert str(exc).startswith(str(path)), (what, str(exc))
            refused.append(path)
            rc, err = _cli_check(path, capsys)
            assert rc == 2, (what, rc, err)
            assert len(err) == 1 and err[0].startswith("ctabs: error: "), (what, err)
        except Hang:
            pytest.fail(f"{what}: the reader hung for {CASE_TIMEOUT_S} s")
        except BaseException as exc:  # noqa: BLE001 - any other outcome is the bug
            pytest.fail(f"{what}: {type(exc).__name__}: {str(exc)[:300]}")
        else:
            accepted.append(path)
        finally:
            alarm(0)
    # the mutations reach past the parser: both outcomes occur often
    assert len(refused) >= N_CASES // 3 and len(accepted) >= 10, (len(refused), len(accepted))
    for path in accepted[:FULL_CHECKS]:
        alarm(3 * CASE_TIMEOUT_S)
        try:
            rc, err = _cli_check(path, capsys)
        except Hang:
            pytest.fail(f"{path.name}: ctabs check hung")
        finally:
            alarm(0)
        assert rc in (0, 1, 2), (path.name, rc, err)
        errors = [ln for ln in err if ln.startswith("ctabs: error:")]
        assert len(errors) == (rc != 0), (path.name, rc, err)
        assert not any("Traceback" in ln for ln in err), (path.name, err)
    env = dict(os.environ, PYTHONPATH=str(Path(ctabs.__file__).resolve().parents[1]))
    for path in random.Random(SEED + 1).sample(refused, SUBPROCESS_SAMPLE):
        r = subprocess.run(
            [sys.executable, "-m", "ctabs", "check", str(path)],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
        assert r.returncode == 2, (path.name, r.returncode, r.stderr[-1000:])  # no signal
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("ctabs: error: "), (path.name, lines)
