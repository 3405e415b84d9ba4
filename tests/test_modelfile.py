"""Model files: validation errors name the key; parsed data match the file."""

from __future__ import annotations

import textwrap
from pathlib import Path

import ctabs
import numpy as np
import pytest
from _models import ROOM
from ctabs.app.modelfile import load_model, parse_model
from ctabs.exceptions import ModelFileError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))

BASE = (
    """
[options]
tau = 0.1

"""
    + ROOM
    + """
[network]
members = [{ template = "room", count = 4 }]
coupling = { kind = "ring" }

[abstraction]
counts = [11]
inputs = { max = [0.2] }

[certificate]
kappa_tilde = 50.0

[spec]
safe = { lower = [20.0], upper = [21.0] }
horizon = 5
eps = 0.3
"""
)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_examples_load() -> None:
    assert EXAMPLES, "no example model files"
    for p in EXAMPLES:
        m = load_model(p)
        assert m.N >= 1
        assert m.M.shape == (sum(s.p for s in m.subsystems), sum(s.q2 for s in m.subsystems))


def test_base_model_parses(tmp_path: Path) -> None:
    m = load_model(_write(tmp_path, BASE))
    assert m.N == 4 and m.tau == 0.1 and m.spec.horizon == 5 and m.spec.eps == 0.3
    s = m.subsystems[0]
    assert s.A.shape == (1, 1) and s.b.shape == (1,)
    # identical copies share one class
    assert len({x.class_key for x in m.subsystems}) == 1
    # the lattice: multiples of the cell width 1/11 up to 0.2, smallest norm first
    u = s.abstraction.inputs[:, 0]
    w = 1.0 / 11
    assert u[0] == 0.0
    assert np.allclose(np.sort(u), np.array([-2, -1, 0, 1, 2]) * w)
    assert np.all(np.diff(np.abs(u)) >= -1e-15)


def test_ring_and_line_match_network_helpers(tmp_path: Path) -> None:
    m = load_model(_write(tmp_path, BASE))
    sub = ctabs.AffineSubsystem(-0.105, 0.5, 1, 1, 0.05, 0.5, -0.005)
    ref = ctabs.Network.ring(sub, 4).coupling
    assert (m.M != ref).nnz == 0
    m2 = load_model(_write(tmp_path, BASE.replace('kind = "ring"', 'kind = "line"')))
    ref2 = ctabs.Network.line(sub, 4).coupling
    assert (m2.M != ref2).nnz == 0


def test_grid_coupling_and_entries(tmp_path: Path) -> None:
    text = BASE.replace(
        'coupling = { kind = "ring" }', 'coupling = { kind = "grid", shape = [2, 2] }'
    )
    m = load_model(_write(tmp_path, text))
    dense = m.M.toarray()
    # 2x2 grid: every node has exactly 2 neighbours, no self loops, symmetric
    assert np.all(dense.sum(axis=1) == 2) and np.all(np.diag(dense) == 0)
    assert np.array_equal(dense, dense.T)
    text = BASE.replace(
        'coupling = { kind = "ring" }',
        'coupling = { kind = "entries", entries = [[0, 1, 0.5], [3, 2, -2.0]] }',
    )
    d = load_model(_write(tmp_path, text)).M.toarray()
    assert d[0, 1] == 0.5 and d[3, 2] == -2.0 and np.count_nonzero(d) == 2


def test_override_makes_a_distinct_subsystem(tmp_path: Path) -> None:
    text = BASE + "\n[[network.override]]\nindex = 2\nG = [[0.3]]\n"
    m = load_model(_write(tmp_path, text))
    assert m.subsystems[2].G[0, 0] == 0.3 and m.subsystems[1].G[0, 0] == 0.5
    assert len({x.class_key for x in m.subsystems}) == 2
    # a different initial state only: same class (shares the controller), different key
    text = BASE + "\n[[network.override]]\nindex = 1\nx0 = [20.6]\n"
    m = load_model(_write(tmp_path, text))
    assert len({x.class_key for x in m.subsystems}) == 1
    assert len({x.key for x in m.subsystems}) == 2


BAD = [
    # (replace this, with that, expected key)
    ("tau = 0.1", "tau = 0.1\nfoo = 1", "options.foo"),
    ("A = [[-0.105]]", "A = [[-0.105, 1.0]]", "subsystems.room.A"),
    ("B = [[0.5]]", "B = [[0.5], [1.0]]", "subsystems.room.B"),
    ("C1 = [[1.0]]", "C1 = [[1.0, 2.0]]", "subsystems.room.C1"),
    ("b = [-0.005]", "b = [-0.005, 1.0]", "subsystems.room.b"),
    ("G = [[0.5]]", 'G = "big"', "subsystems.room.G"),
    (
        "X = { lower = [20.0], upper = [21.0] }",
        "X = { lower = [22.0], upper = [21.0] }",
        "subsystems.room.X",
    ),
    (
        "X_hat = { lower = [20.0], upper = [21.0] }",
        "X_hat = { lower = [20.0] }",
        "subsystems.room.X_hat.upper",
    ),
    ("x0 = [20.5]\n", "", "subsystems.room.x0"),
    ("x0 = [20.5]", "x0 = [25.0]", "subsystems.room.x0"),
    ("horizon = 5", "horizon = 0", "spec.horizon"),
    ("horizon = 5", "horizon = 2.5", "spec.horizon"),
    ("horizon = 5\n", "", "spec.horizon"),
    ("eps = 0.3", "eps = -1.0", "spec.eps"),
    ("eps = 0.3", "eps = 0.3\ncloseness_target = 0.1", "spec.eps"),
    (
        "safe = { lower = [20.0], upper = [21.0] }",
        "safe = { lower = [21.5], upper = [21.0] }",
        "spec.safe",
    ),
    ("counts = [11]", "counts = [11]\nwidths = [0.1]", "abstraction.widths"),
    ("counts = [11]", "counts = [0]", "abstraction.counts"),
    ("inputs = { max = [0.2] }", "inputs = { maxx = [0.2] }", "abstraction.inputs.maxx"),
    ("kappa_tilde = 50.0", "kappa_tilde = -3.0", "certificate.kappa_tilde"),
    ("kappa_tilde = 50.0", "kappa_tilde = 50.0\nM_bar = [[-1.0]]", "certificate.M_bar"),
    ('coupling = { kind = "ring" }', 'coupling = { kind = "star" }', "network.coupling.kind"),
    (
        'coupling = { kind = "ring" }',
        'coupling = { kind = "entries", entries = [[9, 0, 1.0]] }',
        "network.coupling.entries[0]",
    ),
    ('template = "room"', 'template = "kitchen"', "network.members[0].template"),
    ("[spec]", "[spex]", "spex"),
    ("tau = 0.1", 'tau = 0.1\nmode = "exact"', "options.mode"),
]


@pytest.mark.parametrize("old,new,key", BAD)
def test_malformed_names_the_key(tmp_path: Path, old: str, new: str, key: str) -> None:
    assert old in BASE
    p = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ModelFileError) as ei:
        load_model(p)
    err = ei.value
    assert err.key == key
    msg = str(err)
    assert "\n" not in msg
    assert key in msg and str(p) in msg


def test_override_errors_name_the_override(tmp_path: Path) -> None:
    text = BASE + "\n[[network.override]]\nindex = 1\nx0 = [20.1]\n"
    text += "\n[[network.override]]\nindex = 2\nG = [[0.3], [0.1]]\n"
    with pytest.raises(ModelFileError) as ei:
        load_model(_write(tmp_path, text))
    assert ei.value.key == "network.override[1].G"
    text = BASE + "\n[[network.override]]\nindex = 7\nx0 = [20.1]\n"
    with pytest.raises(ModelFileError) as ei:
        load_model(_write(tmp_path, text))
    assert ei.value.key == "network.override[0].index"


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    p = _write(tmp_path, "this is = = not toml")
    with pytest.raises(ModelFileError) as ei:
        load_model(p)
    assert "not valid TOML" in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(ModelFileError, match="no such file"):
        load_model(tmp_path / "nope.toml")


def test_parse_model_dict_is_data_only() -> None:
    # a string where a matrix belongs is rejected, never evaluated
    import tomllib

    data = tomllib.loads(BASE)
    data["subsystems"]["room"]["A"] = "__import__('os').system('false')"
    with pytest.raises(ModelFileError) as ei:
        parse_model(data, "x.toml")
    assert ei.value.key == "subsystems.room.A"
