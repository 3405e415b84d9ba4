"""Reliability (issue 9): no abort, no silent acceptance, no lost file.

One test group per defect class. Cases that must prove the process survives (an abort on
allocation would kill pytest itself) run in a subprocess, which must exit with the ctabs
error and no traceback; cases about messages run in-process and check that the error
names the argument.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import ctabs
import numpy as np
import pytest
from _models import SMALL
from ctabs import _validation as v
from ctabs.app.cli import main as cli_main
from ctabs.exceptions import (
    CtabsError,
    InvalidArgumentError,
    MemoryLimitError,
    SolverError,
)

SRC = str(Path(ctabs.__file__).resolve().parents[1])
ENV = dict(os.environ, PYTHONPATH=SRC)

# A small, fast model (three rooms on a ring, 21 cells) for the CLI cases.


def names(ei: pytest.ExceptionInfo, arg: str) -> None:
    """The error names the argument, as an attribute and in its message."""
    assert ei.value.argument == arg, (ei.value.argument, arg)
    assert re.search(rf"(?<![\w.]){re.escape(arg)}(?!\w)", str(ei.value)), str(ei.value)


def room() -> ctabs.AffineSubsystem:
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)


def py(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter (ctabs imported as ``ctabs``)."""
    prog = "import ctabs, time, resource\n" + textwrap.dedent(code)
    return subprocess.run(
        [sys.executable, "-c", prog],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=timeout,
    )


def cli(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ctabs", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=timeout,
    )


def one_line_error(r: subprocess.CompletedProcess, status: int, *fragments: str) -> str:
    """The process exited with ``status`` after one ``ctabs: error:`` line, no traceback
    and no signal."""
    assert r.returncode == status, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and "panicked" not in r.stderr, r.stderr[-2000:]
    errs = [ln for ln in r.stderr.splitlines() if ln.startswith("ctabs: error:")]
    assert len(errs) == 1, r.stderr[-2000:]
    for f in fragments:
        assert f in errs[0], (f, errs[0])
    return errs[0]


# ---------------------------------------------------------------- aborts on allocation

# The child prints "<class> <argument or limit> <seconds> <MiB the peak RSS grew by>" for
# a ctabs error; anything else (an abort, a traceback) fails the assertions.
_REFUSAL = """
def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

def refused(f):
    base = peak()
    t = time.perf_counter()
    try:
        f()
    except ctabs.CtabsError as e:
        dt = time.perf_counter() - t
        rss = peak() - base
        extra = getattr(e, "argument", None) or getattr(e, "limit_bytes", None)
        print(type(e).__name__, extra, f"{dt:.4f}", f"{rss:.0f}")
        raise SystemExit(3)
    raise SystemExit("accepted")
"""


def _refusal(call: str) -> tuple[str, str, float, float]:
    r = py(_REFUSAL + call)
    assert r.returncode == 3, (r.returncode, r.stdout, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and "memory allocation" not in r.stderr, r.stderr
    cls, extra, dt, rss = r.stdout.split()
    return cls, extra, float(dt), float(rss)


INPUTS = "[[-1e-9], [0.0], [1e-9]]"


@pytest.mark.parametrize(
    "call, limit",
    [
        # the examples: 384 GB requested before any memory check
        (f"ctabs.build_mdp(ctabs.Grid([0], [1], counts=[4_000_000_000]), {INPUTS})", None),
        (
            f"ctabs.build_mdp(ctabs.Grid([0], [1], counts=[400_000_000]), {INPUTS}, "
            "memory_limit=10**9)",
            10**9,
        ),
        (
            "ctabs.build_affine_mdp(ctabs.Grid([0], [1], counts=[4_000_000_000]), [[1.0]], "
            f"[[1.0]], {INPUTS})",
            None,
        ),
        (
            "ctabs.build_affine_mdp(ctabs.Grid([0], [1], counts=[400_000_000]), [[1.0]], "
            f"[[1.0]], {INPUTS}, memory_limit=10**9)",
            10**9,
        ),
        # beyond the issue: the plan alone (materialize=False) holds per-axis tables
        (
            f"ctabs.build_mdp(ctabs.Grid([0], [1], counts=[400_000_000]), {INPUTS}, "
            "memory_limit=10**9, materialize=False)",
            10**9,
        ),
        # a noise spread over every cell: 20000^2 kept values (3.2 GB) in the tables
        (
            "ctabs.build_mdp(ctabs.Grid([0], [1], counts=[20_000]), [[0.0]], noise_std=100.0,"
            " cutoff=0.0, memory_limit=16 << 20, materialize=False)",
            16 << 20,
        ),
        # 3-D, several internal inputs
        (
            "ctabs.build_mdp(ctabs.Grid([0, 0, 0], [1, 1, 1], counts=[1600, 1600, 1600]), "
            "[[0, 0, 0]], D_tilde=[[1e-9], [0], [0]], w_points=[[0.0], [1.0]])",
            None,
        ),
    ],
)
def test_grid_sized_allocations_are_refused_before_they_happen(call, limit):
    cls, extra, dt, rss = _refusal(f"refused(lambda: {call})")
    assert cls == "MemoryLimitError"
    if limit is not None:
        assert int(extra) == limit  # an explicit memory_limit is the one in force
    # from the sizes: no grid-sized buffer (the smallest of these grids is 3.2 GB of
    # kernel tables; the refusal may grow the peak by a few MB at most). Speed is not
    # asserted here (benches/, never a timed test): the peak memory is the evidence.
    assert rss < 64, (dt, rss)


def test_a_40000_by_40000_grid_is_refused_from_the_arithmetic():
    cls, _, dt, rss = _refusal(
        "g = ctabs.Grid([0, 0], [1, 1], counts=[40_000, 40_000])\n"
        "refused(lambda: ctabs.build_mdp(g, [[0, 0], [0.1, 0]], noise_std=[0.01, 0.01]))"
    )
    assert cls == "MemoryLimitError"
    assert rss < 64, (dt, rss)


def test_structured_outputs_are_refused_before_the_plan():
    # 10^7 states x horizon 10^8: the outputs alone are ~10^16 bytes
    cls, _, dt, rss = _refusal(
        "from ctabs.abstraction import _structured\n"
        "g = ctabs.Grid([0, 0], [1, 1], counts=[10_000, 1_000])\n"
        "m = ctabs.build_mdp(g, [[0.0, 0.0]], materialize=False)\n"
        "safe = __import__('numpy').ones(m.n_states, bool)\n"
        "refused(lambda: _structured.value_iteration(m.structure, safe, None, 10**8,"
        " memory_limit=10**10))"
    )
    assert cls == "MemoryLimitError" and rss < 64, (dt, rss)


def test_network_ring_of_a_billion_is_refused_from_the_arithmetic():
    cls, extra, dt, rss = _refusal(
        "room = ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)\n"
        "refused(lambda: ctabs.Network.ring(room, 10**9))"
    )
    assert cls == "MemoryLimitError"
    assert rss < 64, (dt, rss)
    with pytest.raises(MemoryLimitError, match=r"^n: a network of 1000000000"):
        ctabs.Network.ring(room(), 10**9)


def _huge_grid_model(tmp_path: Path) -> Path:
    text = SMALL.replace("counts = [21]", "counts = [4000000000]").replace(
        "inputs = { max = [0.1] }", "inputs = { points = [[0.0]] }"
    )
    f = tmp_path / "huge.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("command", ["run", "export-prism"])
def test_cli_on_a_huge_grid_exits_with_one_line(tmp_path, command):
    f = _huge_grid_model(tmp_path)
    args = ["run", str(f), "--out", str(tmp_path / "o")] if command == "run" else []
    if command == "export-prism":
        args = ["export-prism", str(f), str(tmp_path / "e")]
    r = cli(*args, cwd=tmp_path)
    one_line_error(r, 1, "MemoryLimitError", "the kernel")
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- silent overflow / acceptance


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(widths=[1e-300]), "widths"),  # was counts = -9223372036854775808
        (dict(widths=[5e-324]), "widths"),
        (dict(counts=[10**30]), "counts"),  # was a TypeError from NumPy
        (dict(counts=[2**63]), "counts"),
        (dict(counts=[2.5]), "counts"),
        (dict(counts=[True]), "counts"),
        (dict(counts=[math.nan]), "counts"),
        (dict(counts=[math.inf]), "counts"),
        (dict(counts="3"), "counts"),
        (dict(counts=[-3]), "counts"),
        (dict(counts=[[3]]), "counts"),
        (dict(counts=[3, 3]), "counts"),
        (dict(widths=["0.5"]), "widths"),
        (dict(widths=[math.nan]), "widths"),
    ],
)
def test_grid_refuses_what_it_cannot_represent(kw, arg):
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Grid([0], [1], **kw)
    names(ei, arg)


def test_grid_cell_count_limit_is_exact():
    # 65536 * 65535 = 2^32 - 2^16 cells fit; 65536^2 = 2^32 do not
    assert ctabs.Grid([0, 0], [1, 1], counts=[65536, 65535]).n_cells == 65536 * 65535
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Grid([0, 0], [1, 1], counts=[65536, 65536])
    names(ei, "counts")
    # an integral float is an integer: 1e3 cells
    assert ctabs.Grid([0], [1], counts=[1e3]).counts.tolist() == [1000]


@pytest.fixture(scope="module")
def small_mdp():
    g = ctabs.Grid([0], [1], counts=[5])
    return ctabs.build_mdp(g, [[0.0], [0.2]], noise_std=0.1)


def test_reach_avoid_refuses_a_missing_target(small_mdp):
    safe = np.ones(small_mdp.n_states, bool)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.reach_avoid(small_mdp, None, safe, 5)
    names(ei, "target")


@pytest.mark.parametrize("horizon", [math.nan, math.inf, "5", -1, 2.5, True, [5]])
def test_horizons_that_are_not_step_counts(small_mdp, horizon):
    safe = np.ones(small_mdp.n_states, bool)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.safety(small_mdp, safe, horizon)
    names(ei, "horizon")


@pytest.mark.parametrize("n", [3.7, True, "5", math.nan, None, 2, -4, 10**30])
def test_network_ring_needs_a_whole_number_of_subsystems(n):
    with pytest.raises(CtabsError) as ei:
        ctabs.Network.ring(room(), n)
    assert isinstance(ei.value, InvalidArgumentError | MemoryLimitError)
    assert str(ei.value).startswith("n: ")


def test_network_line_and_edges_are_checked():
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.line(room(), 0)
    names(ei, "n")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.ring(room(), 4, weight=math.nan)
    names(ei, "weight")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.from_edges([room()] * 2, [(0, 1.5)])
    names(ei, "edges")
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.Network.from_edges([room()] * 2, [(0, 1)], weights=["x"])
    names(ei, "weights")
    # what is valid still works: a ring of 4.0 is a ring of 4
    assert ctabs.Network.ring(room(), 4.0).n_subsystems == 4


@pytest.fixture(scope="module")
def ring_and_cert():
    net = ctabs.Network.ring(room(), 4)
    c = ctabs.synthesize_storage(
        room(), 0.1, kappa_tilde=191.8, M_bar=1.0, kappa_bar=0.499, X=(20, 21), X_hat=(20, 21)
    )
    return net, c


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(method="bogus"), "method"),
        (dict(method=None), "method"),
        (dict(mu=[1.0, 1.0]), "mu"),  # wrong length: was a broadcasting error
        (dict(mu=[1.0, 1.0, 1.0, math.nan]), "mu"),
        (dict(mu="a"), "mu"),
        (dict(mu=-1.0), "mu"),
        (dict(mu=[1, 1, 1, 0]), "mu"),
        (dict(nu_hat_sup="x"), "nu_hat_sup"),
        (dict(nu_hat_sup=-1.0), "nu_hat_sup"),
        (dict(raise_on_failure="no"), "raise_on_failure"),
        (dict(joint_synthesis=1), "joint_synthesis"),
    ],
)
def test_compose_checks_its_arguments(ring_and_cert, kw, arg):
    net, c = ring_and_cert
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.compose(net, c, **kw)
    names(ei, arg)


def test_compose_with_a_zero_gain_is_a_solver_error_not_a_zero_division(ring_and_cert):
    net, c = ring_and_cert
    bad = dataclasses.replace(c, alpha_gain=0.0)
    with pytest.raises(SolverError, match="alpha_gain"):
        ctabs.compose(net, bad)


# ---------------------------------------------------------------- wrong types or values

STORAGE = dict(kappa_tilde=191.8, M_bar=1.0, kappa_bar=0.499, X=(20, 21), X_hat=(20, 21))


@pytest.mark.parametrize(
    "call, arg",
    [
        (lambda: ctabs.Grid(["a"], [1], counts=[3]), "lower"),
        (lambda: ctabs.Grid([0], [math.nan], counts=[3]), "upper"),
        (lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [["x"]]), "inputs"),
        (lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [[math.nan]]), "inputs"),
        (
            lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [[0.0]], noise_std="a"),
            "noise_std",
        ),
        (
            lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [[0.0]], cutoff=math.nan),
            "cutoff",
        ),
        (
            lambda: ctabs.build_mdp(
                ctabs.Grid([0], [1], counts=[3]), [[0.0]], D_tilde="a", w_points=[[0.0]]
            ),
            "D_tilde",
        ),
        (
            lambda: ctabs.build_mdp(
                ctabs.Grid([0], [1], counts=[3]), [[0.0]], D_tilde=[[1.0]], w_points=[["w"]]
            ),
            "w_points",
        ),
        (
            lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [[0.0]], memory_limit=1.5),
            "memory_limit",
        ),
        (
            lambda: ctabs.build_affine_mdp(
                ctabs.Grid([0], [1], counts=[3]), [[1.0]], ["b"], [[0.0]]
            ),
            "B_tilde",
        ),
        (
            lambda: ctabs.build_affine_mdp(ctabs.Grid([0], [1], counts=[3]), [[1.0]], [[1.0]], "u"),
            "inputs",
        ),
        (lambda: ctabs.synthesize_storage(room(), 0.1, **STORAGE, eta_bar=5), "eta_bar"),
        (lambda: ctabs.synthesize_storage(room(), 0.1, **STORAGE, eta_bar=(1, 2)), "eta_bar"),
        (lambda: ctabs.synthesize_storage(room(), "0.1", **STORAGE), "tau"),
        (lambda: ctabs.synthesize_storage(room(), math.nan, **STORAGE), "tau"),
        (lambda: ctabs.synthesize_storage(room(), True, **STORAGE), "tau"),
        (lambda: ctabs.synthesize_storage(room(), 0.1, **STORAGE, mode="Sound"), "mode"),
        (
            lambda: ctabs.synthesize_storage(room(), 0.1, **{**STORAGE, "M_bar": "m"}),
            "M_bar",
        ),
        (
            lambda: ctabs.synthesize_storage(room(), 0.1, **{**STORAGE, "X": ("a", 21)}),
            "X",
        ),
        (lambda: ctabs.AffineSubsystem("a", 0.5, 1.0, 1.0, 0.05, 0.5, 0.0), "A"),
        (lambda: ctabs.Grid([0], [1], counts=[3]).index_of("a"), "points"),
        (
            lambda: ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), [[0.0]], materialize="no"),
            "materialize",
        ),
        (lambda: ctabs.Network([room()] * 2, [["a", "b"], ["c", "d"]]), "coupling"),
        (
            lambda: ctabs.FiniteMDP.from_csr([0, 1], [0], [1.0], [0, 1], n_internal=True),
            "n_internal",
        ),
    ],
)
def test_wrong_types_and_values_name_the_argument(call, arg):
    with pytest.raises(InvalidArgumentError) as ei:
        call()
    names(ei, arg)


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(eps="x"), "eps"),  # was "non-numeric argument: could not convert ..."
        (dict(eps=math.nan), "eps"),
        (dict(horizon=math.nan), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(nu_hat_sup=None), "nu_hat_sup"),
        (dict(nu_hat_sup=-1.0), "nu_hat_sup"),
        (dict(V0="v"), "V0"),
    ],
)
def test_closeness_arguments_are_named(ring_and_cert, kw, arg):
    net, c = ring_and_cert
    cert = ctabs.compose(net, c)
    args = dict(eps=0.5, horizon=5, nu_hat_sup=0.0, V0=0.0)
    args.update(kw)
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.closeness_bound(cert, **args)
    names(ei, arg)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    f = tmp_path_factory.mktemp("m") / "small.toml"
    f.write_text(SMALL)
    return ctabs.load_model(f)


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(paths=2.5), "paths"),
        (dict(paths=0), "paths"),
        (dict(paths="10"), "paths"),
        (dict(mode="both"), "mode"),
        (dict(engine="fast"), "engine"),
        (dict(simulate="yes"), "simulate"),
    ],
)
def test_run_model_checks_arguments_before_any_work(small_model, kw, arg, monkeypatch):
    monkeypatch.setattr(ctabs.app.pipeline, "_certify", _no_work)  # refused up front
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.run_model(small_model, **kw)
    names(ei, arg)


def _no_work(*args: object, **kwargs: object) -> None:
    raise AssertionError("the pipeline started (certificates) before refusing")


def test_run_model_refuses_a_terabyte_monte_carlo_up_front(small_model, monkeypatch):
    monkeypatch.setattr(ctabs.app.pipeline, "_certify", _no_work)
    for kw, name in ((dict(paths=10**13), "paths = 10000000000000"), (dict(), "substeps")):
        m = small_model
        if not kw:
            m = dataclasses.replace(
                small_model,
                simulation=dataclasses.replace(small_model.simulation, substeps=10**11),
            )
        with pytest.raises(MemoryLimitError, match=r"^paths/substeps: ") as ei:
            ctabs.run_model(m, **kw)
        assert name in str(ei.value)
        assert ei.value.estimate_bytes > 10**12


def test_monte_carlo_estimate_counts_what_the_simulation_holds():
    # 10^5 paths of a 10-state network over 50 steps: per path 10 state-sized arrays and
    # two horizon-long traces dominate (8 bytes each)
    sizes = dict(
        paths=10**5,
        horizon=50,
        substeps=1,
        n_states=10,
        n_noise=10,
        n_coupling=10,
        n_inputs=10,
        n_subsystems=10,
        n_record=0,
        record_dim=1,
        nu_sample_paths=0,
    )
    b = ctabs.simulation.simulate.monte_carlo_bytes(**sizes)
    assert b == 10**5 * (8 * (100 + 30 + 20 + 102) + 60)
    sizes["substeps"] = 10**9
    sizes["n_record"] = 20
    assert ctabs.simulation.simulate.monte_carlo_bytes(**sizes) > 20 * 50 * 10**9 * 8


@pytest.mark.parametrize(
    "check, x, ok",
    [
        (lambda x: v.integer(x, "k", minimum=0), 7, 7),
        (lambda x: v.integer(x, "k", minimum=0), np.int32(7), 7),
        (lambda x: v.integer(x, "k", minimum=0), 7.0, 7),
        (lambda x: v.integer(x, "k", minimum=0), np.array(7), 7),
        (lambda x: v.real(x, "r"), np.float32(0.5), 0.5),
        (lambda x: v.real(x, "r", finite=False), -math.inf, -math.inf),
        (lambda x: v.seed(x), None, None),
        (lambda x: v.choice(x, "c", ("a", "b")), "b", "b"),
    ],
)
def test_validation_accepts_what_is_valid(check, x, ok):
    assert check(x) == ok


@pytest.mark.parametrize(
    "check, x",
    [
        (lambda x: v.integer(x, "k"), True),
        (lambda x: v.integer(x, "k"), np.bool_(False)),
        (lambda x: v.integer(x, "k"), "7"),
        (lambda x: v.integer(x, "k"), 7.5),
        (lambda x: v.integer(x, "k"), math.inf),
        (lambda x: v.integer(x, "k"), 2**63),
        (lambda x: v.integer(x, "k"), 1 + 0j),
        (lambda x: v.real(x, "k"), True),
        (lambda x: v.real(x, "k"), math.nan),
        (lambda x: v.real(x, "k"), 10**400),
        (lambda x: v.real(x, "k"), [1.0]),
        (lambda x: v.positive(x, "k"), 0.0),
        (lambda x: v.probability(x, "k"), 1.0),
        (lambda x: v.as_vector(x, "k"), ["1", "2"]),
        (lambda x: v.as_vector(x, "k"), [[1.0], [2.0, 3.0]]),
        (lambda x: v.as_vector(x, "k"), [1 + 1j]),
        (lambda x: v.as_matrix(x, "k"), [True, 1.0]),
        (lambda x: v.as_vector(x, "k"), [10**400]),
        (lambda x: v.mask(x, "k", 2), [0, 2]),
        (lambda x: v.mask(x, "k", 2), [True]),
        (lambda x: v.box(x, [0.0], "k"), [1.0]),
        (lambda x: v.choice(x, "k", ("a",)), "A"),
        (lambda x: v.seed(x), -1),
    ],
)
def test_validation_refuses_and_names(check, x):
    with pytest.raises(InvalidArgumentError) as ei:
        check(x)
    assert str(ei.value).startswith("k") or ei.value.argument == "seed"


def test_a_memory_limit_beyond_64_bits_is_no_limit():
    g = ctabs.Grid([0], [1], counts=[3])
    assert ctabs.build_mdp(g, [[0.0]], memory_limit=2**70).nnz == 3 + 1


def test_a_thousand_deep_list_is_an_argument_error_not_a_recursion_error():
    x: list = [1.0]
    for _ in range(3000):
        x = [x]
    with pytest.raises(InvalidArgumentError) as ei:
        ctabs.build_mdp(ctabs.Grid([0], [1], counts=[3]), x)
    names(ei, "inputs")


# ---------------------------------------------------------------- solver input


@pytest.mark.parametrize(
    "matrix, extra",
    [
        ("B", {}),
        ("C1", {}),
        ("G", {}),
        ("D", {}),
        (None, {"M_bar": 1e308}),
        (None, {"D_tilde": 1e308, "W_hat": ([-1.0], [1.0])}),
        (None, {"kappa_tilde": 1e300}),
        ("B", {"_value": 1e13}),
    ],
)
def test_extreme_values_never_reach_the_solver(matrix, extra):
    d = dict(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)
    value = extra.pop("_value", 1e308)
    if matrix:
        d[matrix] = value
    args = dict(k_max=50.0, X=([20.0], [21.0]), X_hat=([20.0], [21.0]))
    args.update(extra)
    name = matrix or next(iter(k for k in extra if k != "W_hat"))
    with pytest.raises(SolverError) as ei:
        ctabs.synthesize_storage(ctabs.AffineSubsystem(**d), 0.1, **args)
    msg = str(ei.value)
    assert msg.startswith("Con_1: ") and f" {name} reaches a magnitude" in msg, msg


def test_a_panic_inside_the_solver_becomes_a_solver_error(monkeypatch):
    import cvxpy as cp
    from ctabs.certificates import _lmi

    class FakePanic(BaseException):  # pyo3's PanicException derives from BaseException
        pass

    def boom(self, *a, **k):
        raise FakePanic("assertion failed: PSD cone")

    x = cp.Variable()
    prob = cp.Problem(cp.Minimize(x), [x >= 1])
    monkeypatch.setattr(cp.Problem, "solve", boom)
    with pytest.raises(SolverError, match=r"^Con_1: Clarabel failed .*FakePanic"):
        _lmi.solve(prob, "Con_1", "a test problem")


def test_lmi_data_beyond_the_limit_are_refused_before_solving():
    import cvxpy as cp
    from ctabs.certificates import _lmi

    X = cp.Variable((2, 2), symmetric=True)
    prob = cp.Problem(cp.Minimize(cp.trace(X)), [X >> np.diag([1e13, 1.0])])
    with pytest.raises(SolverError, match=r"^Eq_8a: the data of .* magnitude of 1e\+13"):
        _lmi.solve(prob, "Eq_8a", "a test LMI")
    assert prob.status is None  # Clarabel never ran


# ---------------------------------------------------------------- the CLI: one line, early


def _write(tmp_path: Path, name: str, data: bytes | str) -> Path:
    f = tmp_path / name
    f.write_bytes(data if isinstance(data, bytes) else data.encode())
    return f


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda s: s.encode().replace(b'name = "small"', b'name = "\xff\xfesmall"'), "not UTF-8"),
        (lambda s: s.replace("paths = 300", "paths = 99999999999999999999"), "simulation.paths"),
        (lambda s: s.replace("horizon = 5", "horizon = -99999999999999999999"), "spec.horizon"),
        (lambda s: s.replace("max = [0.1]", "max = [1e308]"), "abstraction.inputs.max"),
        (lambda s: s.replace("max = [0.1]", "max = [inf]"), "abstraction.inputs.max"),
        (lambda s: s.replace("B = [[0.5]]", "B = [[1e308]]"), "subsystems.room.B"),
        (lambda s: s.replace("B = [[0.5]]", "B = " + "[" * 3000 + "0.5" + "]" * 3000), "nested"),
        (lambda s: s.replace("B = [[0.5]]", "B = " + "[" * 60 + "0.5" + "]" * 60), "nested"),
        (lambda s: s.replace("B = [[0.5]]", "B = [[123456789012345678901234567890]]"), "B"),
        (lambda s: s.replace("kappa_bar = 0.499", "kappa_bar = nan"), "kappa_bar"),
    ],
)
def test_cli_check_gives_one_line_for_unreadable_model_files(tmp_path, mutate, fragment):
    f = _write(tmp_path, "m.toml", mutate(SMALL))
    r = cli("check", str(f), cwd=tmp_path, timeout=120)  # a hang fails by timeout
    one_line_error(r, 2, fragment)


def test_cli_refuses_a_terabyte_monte_carlo_before_the_pipeline(tmp_path):
    f = _write(tmp_path, "m.toml", SMALL.replace("paths = 300", "paths = 10000000000000"))
    r = cli("run", str(f), "--out", str(tmp_path / "o"), cwd=tmp_path)
    one_line_error(r, 1, "MemoryLimitError", "paths/substeps")
    assert "certificates" not in r.stderr  # nothing of the pipeline ran
    f = _write(tmp_path, "s.toml", SMALL.replace("substeps = 2", "substeps = 100000000000"))
    r = cli("run", str(f), "--out", str(tmp_path / "o"), cwd=tmp_path)
    one_line_error(r, 1, "MemoryLimitError", "substeps = 100000000000")
    assert not (tmp_path / "o").exists()


def test_cli_option_values_are_usage_errors(tmp_path):
    f = _write(tmp_path, "m.toml", SMALL)
    r = cli("run", str(f), "--seed", "-1", "--out", str(tmp_path / "o"), cwd=tmp_path)
    one_line_error(r, 2, "seed")


def test_out_that_is_a_regular_file_is_never_replaced(tmp_path):
    f = _write(tmp_path, "m.toml", SMALL)
    precious = _write(tmp_path, "precious.txt", "the user's data\n")
    r = cli("run", str(f), "--out", str(precious), cwd=tmp_path)
    one_line_error(r, 2, "existing file")
    assert precious.read_text() == "the user's data\n"
    assert "certificates" not in r.stderr  # refused before the run
    # below a regular file: an environment fault
    r = cli("run", str(f), "--out", str(precious / "sub"), cwd=tmp_path)
    one_line_error(r, 1, "regular file")
    assert precious.read_text() == "the user's data\n"
    # export refuses the same
    r = cli("export", str(f), str(precious), cwd=tmp_path)
    one_line_error(r, 2, "existing file")
    assert precious.read_text() == "the user's data\n"


def test_out_that_is_a_foreign_directory_is_not_replaced(tmp_path):
    from ctabs.app.report import prepare_output

    d = tmp_path / "home"
    d.mkdir()
    (d / "notes.txt").write_text("keep")
    with pytest.raises(InvalidArgumentError) as ei:
        prepare_output(d)
    names(ei, "out")
    assert (d / "notes.txt").read_text() == "keep"
    # an empty directory and an earlier result are fine
    assert prepare_output(tmp_path / "new" / "deeper") == (tmp_path / "new" / "deeper")
    (d / "notes.txt").unlink()
    (d / "results.json").write_text("{}")
    assert prepare_output(d) == d


def test_unwritable_out_fails_before_the_run(tmp_path, monkeypatch, capsys):
    import ctabs.app.pipeline as pipeline

    f = _write(tmp_path, "m.toml", SMALL)

    def never(*a, **k):
        raise AssertionError("the pipeline ran")

    monkeypatch.setattr(pipeline, "run_model", never)
    ro = tmp_path / "ro"
    ro.mkdir()
    real_mkdir = Path.mkdir

    def mkdir(self, *a, **k):
        if ro in self.parents or self == ro / "x":
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    assert cli_main(["run", str(f), "--out", str(ro / "x" / "y")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ctabs: error: out: ") and "Permission" in err[0]
    monkeypatch.setattr(Path, "mkdir", real_mkdir)
    # a full disk
    import shutil

    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10, 10, 0))
    assert cli_main(["run", str(f), "--out", str(tmp_path / "full")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bytes free" in err[0]


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs a read-only /sys (Linux)")
def test_out_on_a_read_only_file_system_fails_in_a_subprocess(tmp_path):
    f = _write(tmp_path, "m.toml", SMALL)
    r = cli("run", str(f), "--out", "/sys/ctabs-test-out/x", cwd=tmp_path)
    one_line_error(r, 1, "out: cannot write the results to /sys/ctabs-test-out/x")
    assert "certificates" not in r.stderr


def test_model_names_stay_inside_the_output_folder_and_dirs_respect_the_umask(tmp_path):
    text = SMALL.replace('name = "small"', 'name = "../escaped"')
    f = _write(tmp_path, "m.toml", text)
    work = tmp_path / "work"
    work.mkdir()
    code = (
        "import os, sys; os.umask(0o027); from ctabs.app.cli import main; "
        f"sys.exit(main(['run', {str(f)!r}, '--no-simulation', '-q']))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=work,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert not (tmp_path / "escaped").exists() and not (work / "escaped").exists()
    out = work / "out" / "_escaped"
    assert (out / "results.json").is_file()
    assert [p.name for p in (work / "out").iterdir()] == ["_escaped"]  # no tmp left
    for d in (out, *[p for p in out.rglob("*") if p.is_dir()]):
        assert stat.S_IMODE(d.stat().st_mode) == 0o750, (d, oct(d.stat().st_mode))


def test_output_names_are_single_safe_components():
    from ctabs.app.report import output_name

    for name in ["../escaped", "/etc/passwd", "a/../../b", "..", ".hidden", "", "x\x00y", "c:\\w"]:
        s = output_name(name)
        assert s and "/" not in s and "\\" not in s and "\x00" not in s and not s.startswith(".")
        assert Path(s).name == s and s not in (".", "..")
    assert output_name("rooms100") == "rooms100"


def test_an_interrupted_runs_temporary_directory_is_cleaned_up(tmp_path):
    from ctabs.app.report import prepare_output

    # a process id that is not running: the child's, after it exited
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    stale = tmp_path / f".res.tmp-{dead}-abcd"
    stale.mkdir()
    (stale / "results.json").write_text("half")
    alive = tmp_path / f".res.tmp-{os.getppid()}-efgh"  # a live process: maybe running
    alive.mkdir()
    other = tmp_path / ".other.tmp-1-x"
    other.mkdir()
    prepare_output(tmp_path / "res")
    assert not stale.exists()
    assert alive.exists() and other.exists()


def test_unexpected_exceptions_in_the_cli_are_one_line(tmp_path, monkeypatch, capsys):
    import ctabs.app.pipeline as pipeline

    f = _write(tmp_path, "m.toml", SMALL)

    def bug(*a, **k):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(pipeline, "check_model", bug)
    assert cli_main(["check", str(f)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "ctabs: error: unexpected ZeroDivisionError: float division by zero (a bug in ctabs: "
        "rerun with --debug for the traceback and please report it)"
    ]
    with pytest.raises(ZeroDivisionError):
        cli_main(["check", str(f), "--debug"])
