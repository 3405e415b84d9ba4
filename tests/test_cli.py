"""The ``ctabs`` command through a subprocess (``python -m ctabs``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import ctabs
import pytest
from _models import SMALL
from ctabs.app.modelfile import parse_model


def _ctabs(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(Path(ctabs.__file__).resolve().parents[1]))
    return subprocess.run(
        [sys.executable, "-m", "ctabs", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def _numbers(d, prefix=""):
    """Every number in a JSON tree, keyed by its path."""
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_numbers(v, f"{prefix}.{k}"))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.update(_numbers(v, f"{prefix}[{i}]"))
    elif isinstance(d, int | float) and not isinstance(d, bool):
        out[prefix] = d
    return out


def test_run_writes_outputs_matching_the_api(tmp_path: Path) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    out = tmp_path / "out"
    r = _ctabs("run", str(f), "--out", str(out), "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""  # --quiet: no progress bars
    assert "sampling instants" in r.stdout
    for name in (
        "results.json",
        "report.md",
        "fig_trajectories.png",
        "fig_closeness.png",
        "fig_bound_vs_eps.png",
    ):
        assert (out / name).is_file(), name
    assert (out / "fig_trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    d = json.loads((out / "results.json").read_text())
    api = ctabs.run_model(parse_model(tomllib.loads(SMALL), str(f))).to_dict()
    got, want = _numbers(d), _numbers(api)
    skip = ("timings", "seconds")
    keys = [k for k in want if not any(s in k for s in skip)]
    assert len(keys) > 50
    for k in keys:
        assert got[k] == pytest.approx(want[k], rel=1e-12, abs=1e-300), k
    report = (out / "report.md").read_text()
    assert "sampling instants" in report
    assert "95 % CI" in report and "sound" in report and "paper" in report
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]


def test_paper_mode_flag(tmp_path: Path) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    out = tmp_path / "o"
    r = _ctabs(
        "run",
        str(f),
        "--out",
        str(out),
        "--quiet",
        "--mode",
        "paper",
        "--paths",
        "50",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads((out / "results.json").read_text())
    assert d["mode"] == "paper" and "NOT A GUARANTEE" in d["guarantee"]["assumptions"]
    assert d["monte_carlo"]["paths"] == 50


@pytest.mark.parametrize(
    "old,new,key",
    [
        ("horizon = 5", "horizon = -5", "spec.horizon"),
        ("B = [[0.5]]", "B = [[0.5, 1.0], [1.0, 2.0]]", "subsystems.room.B"),
        ("[simulation]", "[simulation]\nbogus = 1", "simulation.bogus"),
    ],
)
def test_malformed_file_exit_2_nothing_written(tmp_path: Path, old: str, new: str, key: str):
    f = tmp_path / "bad.toml"
    f.write_text(SMALL.replace(old, new, 1))
    out = tmp_path / "out"
    r = _ctabs("run", str(f), "--out", str(out), cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], r.stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_failed_run_keeps_previous_output(tmp_path: Path) -> None:
    f = tmp_path / "m.toml"
    f.write_text(SMALL)
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text("{}")
    # κ̃ = 2 leaves κ̂ = κ̃ − j/π = 2 − 3 < 0: the sound certificate fails, exit 1, and
    # the previous output stays intact
    f.write_text(SMALL.replace("kappa_tilde = 191.8", "kappa_tilde = 2.0"))
    r = _ctabs("run", str(f), "--out", str(out), "--quiet", cwd=tmp_path)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1
    assert (out / "results.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.toml", "out"]


def test_check_and_export_prism(tmp_path: Path) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    r = _ctabs("check", str(f), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "sound" in r.stdout and "paper" in r.stdout and "Con_1a holds = True" in r.stdout
    r = _ctabs("check", str(f), "--json", cwd=tmp_path)
    info = json.loads(r.stdout)
    assert info["N"] == 3 and info["network"]["sound"]["holds"]
    r = _ctabs("export-prism", str(f), str(tmp_path / "prism"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    tra = tmp_path / "prism" / "class0.tra"
    assert tra.is_file()
    n_states, n_choices, nnz = (int(x) for x in tra.read_text().splitlines()[0].split())
    assert n_states == 22 and n_choices >= 22 and nnz >= n_choices
    lab = (tmp_path / "prism" / "class0.lab").read_text()
    assert "safe" in lab


def test_internal_inputs_through_the_command(tmp_path: Path) -> None:
    """D̃ ≠ 0: `check` reports the enumerated ŵ set, `export-prism` writes the worst case
    over ŵ of the synthesized controller (time-unrolled, a choice per ŵ), and given
    w_points that miss a value exit with status 2."""
    text = SMALL.replace(
        "noise_std = [0.02]",
        "noise_std = [0.02]\nD_tilde = [[0.01]]\nW_hat = { lower = [40.0], upper = [42.0] }",
    )
    f = tmp_path / "coupled.toml"
    f.write_text(text)
    r = _ctabs("check", str(f), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # ring of 3: ŵ_i = sum of two of the 21 centres, i.e. 41 values
    assert "41 reachable values, the MDP ranges over 41" in r.stdout
    r = _ctabs("export-prism", str(f), str(tmp_path / "prism"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    n_states, n_choices, _ = (
        int(x) for x in (tmp_path / "prism" / "class0.tra").read_text().splitlines()[0].split()
    )
    # horizon 5: steps 0..5 of 22 states; one choice per ŵ below the last step
    assert n_states == 6 * 22 and n_choices == 5 * 22 * 41 + 22
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("D_tilde = [[0.01]]", "D_tilde = [[0.01]]\nw_points = [41.0]"))
    r = _ctabs("run", str(bad), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 2
    assert "abstraction.w_points" in r.stderr and "misses 40 of the 41" in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("text", "size"),
    [
        ("4GiB", 4 * 2**30),
        ("4G", 4 * 2**30),
        ("4 gib", 4 * 2**30),
        ("1.1GB", 1_100_000_000),
        ("500MB", 500_000_000),
        ("1.5k", 1536),
        ("1e9", 10**9),
        ("12", 12),
        ("0", None),
        ("0.5", None),
        ("-3", None),
        ("4GiBs", None),
        ("1e30", None),
        ("", None),
    ],
)
def test_memory_limit_sizes(text, size):
    from ctabs.app.cli import parse_size

    assert parse_size(text) == size


def test_memory_limit_sets_the_chunks_and_changes_no_number(tmp_path: Path) -> None:
    from ctabs.app.pipeline import _monte_carlo_sizes
    from ctabs.simulation.simulate import PATH_BLOCK, chunk_sizes

    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    model = parse_model(tomllib.loads(SMALL), str(f))
    paths = 3 * PATH_BLOCK
    sizes = _monte_carlo_sizes(model, paths)
    # the smallest limit that holds one block of paths: three chunks
    lo, hi = 1, 1 << 40
    while lo < hi:
        mid = (lo + hi) // 2
        try:
            chunk_sizes(mid, **sizes)
            hi = mid
        except ctabs.MemoryLimitError:
            lo = mid + 1
    limit = lo
    assert chunk_sizes(limit, **sizes)[0] == [PATH_BLOCK] * 3
    assert chunk_sizes(None, **sizes)[0] == [paths]
    runs = {}
    for name, extra in (("one", []), ("three", ["--memory-limit", str(limit)])):
        out = tmp_path / name
        r = _ctabs("run", str(f), "--out", str(out), "--quiet", "--paths", str(paths), *extra,
                   cwd=tmp_path)  # fmt: skip
        assert r.returncode == 0, r.stderr
        runs[name] = json.loads((out / "results.json").read_text())
    skip = ("timings", "seconds")
    a, b = _numbers(runs["one"]), _numbers(runs["three"])
    assert [k for k in a if not any(s in k for s in skip)] == [
        k for k in b if not any(s in k for s in skip)
    ]
    for k in a:
        if not any(s in k for s in skip):
            assert a[k] == b[k], k
    # a size that is not one is refused naming the flag, and nothing is written
    out = tmp_path / "bad"
    r = _ctabs("run", str(f), "--out", str(out), "--memory-limit", "lots", cwd=tmp_path)
    assert r.returncode == 2 and "--memory-limit" in r.stderr and "'lots'" in r.stderr
    assert not out.exists()
    # one byte holds no block of paths: refused before the run, naming paths and the estimate
    r = _ctabs("run", str(f), "--out", str(out), "--memory-limit", "1", cwd=tmp_path)
    assert r.returncode == 1 and "paths" in r.stderr and "GiB" in r.stderr, r.stderr
    assert not out.exists()
