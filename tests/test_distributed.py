"""Distributed runs on a Dask LocalCluster of two worker processes give exactly the numbers
of the in-process run, also when a worker dies mid-run; the chunked Monte Carlo gives the
numbers of one chunk; a plan that cannot fit is refused before it starts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import ctabs
import numpy as np
import pytest
from _models import ROOM, parse_text
from ctabs.app.distributed import check_plan, mdp_task_bytes, policy_bytes, worker_budget
from ctabs.app.pipeline import _classes, _monte_carlo_sizes
from ctabs.simulation.simulate import PATH_BLOCK, GroupSpec, chunk_sizes, simulate_closed_loop
from dask.distributed import Client, LocalCluster, get_task_stream
from test_cli import _ctabs
from test_exact_pipeline import ROOMS3

N_CLASSES = 20


def _hetero_text(n: int = N_CLASSES, paths: int = 600, counts: int = 21) -> str:
    """n rooms on a ring, each with its own noise gain G: n distinct classes."""
    overrides = "".join(
        f"[[network.override]]\nindex = {i}\nG = [[{0.40 + 0.01 * i:.2f}]]\n" for i in range(n)
    )
    return (
        '\n[model]\nname = "hetero"\n[options]\ntau = 0.1\n'
        + ROOM
        + f'[network]\nmembers = [{{ template = "room", count = {n} }}]\n'
        + 'coupling = { kind = "ring" }\n'
        + overrides
        + f"[abstraction]\ncounts = [{counts}]\n"
        + """inputs = { max = [0.1] }
noise_std = [0.02]
[certificate]
kappa_tilde = 191.8
kappa_bar = 0.499
[spec]
safe = { lower = [20.0], upper = [21.0] }
horizon = 5
eps = 0.3
[simulation]
"""
        + f"paths = {paths}\nseed = 9\nsubsteps = 2\nplot_paths = 5\n"
    )


def _numbers(d: dict) -> dict:
    """results.json without what may differ between identical runs: timings and the
    provenance's host fields."""
    d = dict(d)
    d.pop("timings")
    d.pop("provenance")
    if "monte_carlo" in d:
        d["monte_carlo"] = {k: v for k, v in d["monte_carlo"].items() if k != "seconds"}
    d["classes"] = [
        {k: v for k, v in c.items() if k not in ("seconds_build", "seconds_value_iteration")}
        for c in d["classes"]
    ]
    return d


def _same_simulation(a: ctabs.SimulationResult, b: ctabs.SimulationResult) -> None:
    for name in (
        "distance",
        "distance_inf",
        "distance_sup",
        "distance_inf_sup",
        "concrete_ok",
        "concrete_ok_continuous",
        "abstract_ok",
        "abstract_sink",
        "in_X",
        "record_xi",
        "record_x_hat",
        "record_nu",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.nu_stats == b.nu_stats


@pytest.fixture(scope="module")
def client():
    cluster = LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def hetero():
    model = parse_text(_hetero_text(), "hetero.toml")
    return model, ctabs.run_model(model)


class _Bars:
    """Stands in for ``ctabs._progress.Progress``: records each bar's total and updates."""

    log: list[list] = []

    def __init__(self, quiet: bool = True) -> None:
        pass

    @contextmanager
    def bar(self, desc: str, total: int | None = None, unit: str = "it"):
        row = [desc, total, 0]
        _Bars.log.append(row)

        class B:
            def update(self, n: int = 1) -> None:
                row[2] += n

            def set_postfix_str(self, s: str) -> None:
                pass

        yield B()

    def note(self, message: str) -> None:
        pass


def _stages(stream: list[dict]) -> dict[str, int]:
    """Finished tasks per stage, from the keys ``ctabs-<stage>-<k>-<run>`` of a task stream
    (each task once, also when a retry ran it again; not the shared arguments'
    ``ctabs-shared-…``)."""
    keys = {
        str(t["key"])
        for t in stream
        if str(t["key"]).startswith("ctabs-") and not str(t["key"]).startswith("ctabs-shared-")
    }
    out: dict[str, int] = {}
    for k in keys:
        stage = k[len("ctabs-") :].rsplit("-", 2)[0]
        out[stage] = out.get(stage, 0) + 1
    return out


def test_heterogeneous_network_identical_on_two_workers(client, hetero, monkeypatch):
    model, ref = hetero
    assert ref["model"]["classes"] == N_CLASSES
    import ctabs.app.pipeline as pipeline

    monkeypatch.setattr(pipeline, "Progress", _Bars)
    _Bars.log = []
    with get_task_stream(client) as ts:
        res = ctabs.run_model(model, client=client)
    stages = _stages(ts.data)
    # every independent step ran as a task: 2 modes of certificates and an MDP per class,
    # the closeness queries (3 sound methods, Kushner in paper mode, the error budget, the
    # curve's range per mode), the curve (4 bounds, 2 norms × 2 confidences of
    # Clopper–Pearson intervals) and the Monte Carlo chunks
    assert stages == {
        "certificate-sound": N_CLASSES,
        "certificate-paper": N_CLASSES,
        "mdp": N_CLASSES,
        "closeness": 4 + 1 + 2,
        "curve": 4 + 4,
        "mc": res.simulation.chunks,
    }
    # one bar per stage, which counted exactly its finished tasks
    bars = {desc: (total, done) for desc, total, done in _Bars.log}
    assert len(bars) == len(_Bars.log) == len(stages)
    for desc, stage in (
        ("certificates (sound)", "certificate-sound"),
        ("certificates (paper)", "certificate-paper"),
        ("MDPs + controllers", "mdp"),
        ("closeness bounds, smallest ε", "closeness"),
        ("bound-vs-ε curve", "curve"),
        ("closed-loop Monte Carlo", "mc"),
    ):
        assert bars[desc] == (stages[stage], stages[stage]), desc
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    _same_simulation(res.simulation, ref.simulation)
    for a, b in zip(res.controllers, ref.controllers, strict=True):
        np.testing.assert_array_equal(a.abstract.policy, b.abstract.policy)
    # 600 paths are 3 blocks: one chunk in this process, one per worker thread on the
    # cluster (512 + 88 paths), and the same numbers
    assert ref.simulation.chunks == 1 and res.simulation.chunks == 2


@pytest.mark.parametrize("name", ["coupled_ring4", "oscillators3", "rooms100"])
def test_shipped_examples_identical_on_two_workers(client, name):
    here = os.path.dirname(__file__)
    model = ctabs.load_model(os.path.join(here, "..", "examples", f"{name}.toml"))
    ref = ctabs.run_model(model, paths=300)
    with get_task_stream(client) as ts:
        res = ctabs.run_model(model, paths=300, client=client)
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    _same_simulation(res.simulation, ref.simulation)
    # ε from spec.closeness_target: the inverse query ran as a task
    assert ("eps-target" in _stages(ts.data)) == (model.spec.eps is None)


def test_kappa_tilde_query_identical_on_two_workers(client):
    """A vacuous, noise-dominated bound: the κ̃ inverse query runs as a task and gives the
    in-process κ̃, like every bound and the bound-vs-ε curve."""
    model = parse_text(
        ROOMS3 + "[simulation]\npaths = 300\nseed = 4\n",
        "noisy",
        COUNTS="21",
        NOISE="",
        EPS="0.05",
    )
    ref = ctabs.run_model(model)
    with get_task_stream(client) as ts:
        res = ctabs.run_model(model, client=client)
    assert _stages(ts.data)["kappa-tilde"] == 1
    kt = ref["bounds"]["sound"]["kappa_tilde_for_closeness_0.9"]
    assert kt is not None and kt > 191.8  # the query found a κ̃ (see test_exact_pipeline)
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    curves = {**ref.bound_curve.pop("methods"), **ref.bound_curve}
    got = {**res.bound_curve.pop("methods"), **res.bound_curve}
    assert sorted(got) == sorted(curves)
    for k, v in curves.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)


def _groups(model, res):
    """The run's refined controllers as the simulator's groups."""
    d = res.to_dict()
    groups = []
    for i, c in enumerate(res.controllers):
        sm = model.subsystems[int(c.members[0])]
        safe_abs = d["classes"][i]["safe_abstract"]
        groups.append(
            GroupSpec(
                subsystem=ctabs.AffineSubsystem(sm.A, sm.B, sm.C1, sm.C2, sm.D, sm.G, sm.b),
                interface=c.interface,
                controller=c.abstract,
                members=c.members,
                safe=sm.safe.as_tuple(),
                X=sm.X.as_tuple(),
                safe_abs=(np.asarray(safe_abs["lower"]), np.asarray(safe_abs["upper"])),
            )
        )
    return groups


def test_many_chunks_give_the_numbers_of_one_chunk(hetero):
    model, ref = hetero
    so = model.simulation
    assert ref.simulation.chunks == 1
    sizes = dict(
        paths=so.paths,
        horizon=model.spec.horizon,
        substeps=so.substeps,
        n_states=N_CLASSES,
        n_noise=N_CLASSES,
        n_coupling=N_CLASSES,
        n_inputs=N_CLASSES,
        n_subsystems=N_CLASSES,
        n_record=so.plot_paths,
        record_dim=1,
    )
    # the smallest budget that holds one block of paths: one block per chunk
    lo, hi = 1, 1 << 30
    while lo < hi:
        mid = (lo + hi) // 2
        try:
            chunk_sizes(mid, 10_000, **sizes)
            hi = mid
        except ctabs.MemoryLimitError:
            lo = mid + 1
    got, _ = chunk_sizes(lo, 10_000, **sizes)
    assert got == [PATH_BLOCK, PATH_BLOCK, so.paths - 2 * PATH_BLOCK]
    # a chunk per worker thread: at most ⌈blocks / min_chunks⌉ blocks each, whatever fits
    assert chunk_sizes(None, 10_000, 2, **sizes)[0] == [2 * PATH_BLOCK, so.paths - 2 * PATH_BLOCK]
    assert chunk_sizes(None, 10_000, 3, **sizes)[0] == got
    assert chunk_sizes(None, 10_000, 99, **sizes)[0] == got
    big = {**sizes, "paths": 40 * PATH_BLOCK}
    assert chunk_sizes(None, 10_000, 3, **big)[0] == [14 * PATH_BLOCK] * 2 + [12 * PATH_BLOCK]
    kw = dict(
        tau=model.tau,
        horizon=model.spec.horizon,
        paths=so.paths,
        seed=so.seed,
        substeps=so.substeps,
        n_record=so.plot_paths,
        trace_paths=10_000,
    )
    args = (_groups(model, ref), model.M, [s.x0 for s in model.subsystems])
    x_hat0 = [s.x0 for s in model.subsystems]
    one = simulate_closed_loop(*args, x_hat0, **kw)
    many = simulate_closed_loop(*args, x_hat0, memory_limit=lo, **kw)
    assert (one.chunks, many.chunks) == (1, 3)
    _same_simulation(one, ref.simulation)  # the pipeline's own Monte Carlo
    _same_simulation(many, one)
    # one byte less and not even one block fits: the run is refused up front, naming
    # the estimate
    import ctabs.app.pipeline as pipeline

    def no_work(*a: object, **k: object) -> None:
        raise AssertionError("the pipeline started (certificates) before refusing")

    certify = pipeline._certify
    pipeline._certify = no_work  # type: ignore[assignment]
    try:
        with pytest.raises(ctabs.MemoryLimitError, match=r"^paths/substeps: ") as ei:
            ctabs.run_model(model, memory_limit=lo - 1)
    finally:
        pipeline._certify = certify
    assert ei.value.estimate_bytes == lo and f"({lo} bytes)" in str(ei.value)


def test_the_mdp_estimate_bounds_the_kernel_it_builds():
    # the estimate must not undercount what build_mdp stores (12 bytes per nonzero), the
    # value and policy rows, and the sparse engine's 16-bit column offsets (2 bytes per
    # nonzero, a u32 base, length and reach per choice: rust/src/vi.rs, encode_offsets)
    for counts, sigma, cutoff in (([21], [0.02], 1e-12), ([40, 30], [0.05, 0.0], 1e-9)):
        lower, upper = [0.0] * len(counts), [1.0] * len(counts)
        g = ctabs.Grid(lower, upper, counts=counts)
        w = np.asarray(g.widths)
        inputs = np.array([[k * w[0]] + [0.0] * (len(counts) - 1) for k in (-2, 0, 2)])
        mdp = ctabs.build_mdp(g, inputs, noise_std=sigma, cutoff=cutoff)
        est = mdp_task_bytes(counts, w.tolist(), len(inputs), 1, sigma, cutoff, 10)
        stored = 12 * mdp.nnz + 8 * mdp.n_choices + (8 * 11 + 10) * mdp.n_states
        assert est >= stored + 2 * mdp.nnz + 12 * mdp.n_choices


def test_a_plan_that_cannot_fit_is_refused_before_it_starts(client, hetero):
    model, _ = hetero
    plan = check_plan(client, model)
    assert plan["worker_budget"] == worker_budget(client)
    assert 0 < plan["mdp_task"] <= plan["worker_budget"]
    assert 0 < plan["monte_carlo_chunk"] <= plan["worker_budget"]
    # a grid of 20000 cells with σ/η = 400 and 4001 lattice inputs: terabytes per MDP
    fine = parse_text(_hetero_text(counts=20_000), "fine.toml")
    with pytest.raises(ctabs.MemoryLimitError, match=r"^client: the MDP task of class 0") as ei:
        ctabs.run_model(fine, client=client)
    assert ei.value.limit_bytes == plan["worker_budget"] < 10**12 < ei.value.estimate_bytes
    assert f"({ei.value.estimate_bytes} bytes)" in str(ei.value)
    # refused from the sizes, before any task was submitted
    assert not any(str(k).startswith("ctabs-") for k in client.who_has())


def test_the_monte_carlo_maps_one_policy_row_and_is_refused_naming_the_estimate(client):
    # 20 classes of 8000 cells (3 inputs, no abstraction noise) over 200 steps: the
    # policies (1 byte per state-step) outgrow any single class's MDP task; they stay in
    # the store, and a Monte Carlo task maps one class's row of one step at a time
    model = parse_text(
        _hetero_text(counts=8000),
        "long.toml",
        **{"horizon = 5": "horizon = 200", "noise_std = [0.02]\n": "", "[0.1]": "[0.0002]"},
    )
    assert model.subsystems[0].abstraction.inputs.shape[0] == 3
    policies = N_CLASSES * 200 * (8000 + 1)
    row = 8000 + 1
    # a budget of all the policies: refused while every task held them, fits now
    plan = check_plan(client, model, memory_limit=policies)
    assert plan["policies"] == policy_bytes(_classes(model), 200) == policies
    assert plan["policy_mapped"] == row and plan["mdp_task"] < policies
    sizes = _monte_carlo_sizes(model)
    assert plan["monte_carlo_chunk"] == chunk_sizes(policies - row, **sizes)[1]
    # 10^5 paths on a budget that holds the MDP tasks: refused naming the chunk's
    # estimate beside the row, which is the threshold (that many bytes fit, one fewer not)
    mdp = plan["mdp_task"]
    with pytest.raises(ctabs.MemoryLimitError, match=r"^paths/substeps: ") as ei:
        check_plan(client, model, paths=100_000, memory_limit=mdp)
    est = ei.value.estimate_bytes
    assert ei.value.limit_bytes == mdp - row and f"({est} bytes)" in str(ei.value)
    got = check_plan(client, model, paths=100_000, memory_limit=row + est)
    assert got["monte_carlo_chunk"] == est
    with pytest.raises(ctabs.MemoryLimitError, match=r"^paths/substeps: ") as ei:
        check_plan(client, model, paths=100_000, memory_limit=row + est - 1)
    assert ei.value.limit_bytes == est - 1
    assert not any(str(k).startswith("ctabs-") for k in client.who_has())
    # without the Monte Carlo the same budget holds every MDP task
    assert check_plan(client, model, simulate=False, memory_limit=policies)["policies"] == policies


def test_the_plan_counts_one_policy_layer_per_automaton_state(client):
    # sequencing: 3 identical planar masses (one class), 41 x 41 cells + the sink, 25
    # lattice inputs (1 byte each), T_d = 40, an automaton of 4 states: the product's
    # policy is T x n_states x n_q
    model = ctabs.load_model(Path(__file__).parent.parent / "examples" / "sequencing.toml")
    classes = _classes(model)
    assert len(classes) == 1 and model.spec.horizon == 40
    per_layer = 40 * (41 * 41 + 1)
    plan = check_plan(client, model)
    assert plan["policies"] == 4 * per_layer == policy_bytes(classes, 40, n_q=4)
    assert policy_bytes(classes, 40) == per_layer
    # the MDP task holds 4 value and policy layers too
    safety_like = check_plan(client, model, simulate=False)["mdp_task"]
    c = classes[0]
    grid = ctabs.app.pipeline._make_grid(c.model)
    args = (
        np.asarray(grid.counts).tolist(),
        np.asarray(grid.widths, dtype=float).tolist(),
        int(c.model.abstraction.inputs.shape[0]),
        1,
        np.asarray(c.model.abstraction.noise_std).tolist(),
        float(c.model.abstraction.cutoff),
        40,
    )
    one, four = mdp_task_bytes(*args), mdp_task_bytes(*args, n_q=4)
    assert four - one == 3 * (8 * 41 * (41 * 41 + 1) + per_layer)
    assert safety_like == four


@pytest.mark.parametrize("stage", ["certificate", "mdp"])
def test_a_killed_worker_is_retried_and_the_numbers_stay(client, hetero, stage):
    # "mdp": the worker dies while the MDP tasks write their policies to the store
    model, ref = hetero
    pids = client.run(os.getpid)  # worker address -> pid
    killed: list[int] = []

    def kill_one_mid_task() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            for addr, keys in client.processing().items():
                if any(str(k).startswith(f"ctabs-{stage}-") for k in keys) and addr in pids:
                    os.kill(pids[addr], signal.SIGKILL)
                    killed.append(pids[addr])
                    return
            time.sleep(0.01)

    th = threading.Thread(target=kill_one_mid_task, daemon=True)
    th.start()
    res = ctabs.run_model(model, client=client)
    th.join()
    assert killed, "no worker was killed during the run"
    client.wait_for_workers(2, timeout=60)  # the nanny restarts it
    assert killed[0] not in client.run(os.getpid).values()  # it really died
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    _same_simulation(res.simulation, ref.simulation)


def test_cli_runs_on_a_scheduler_and_refuses_bad_worker_counts(client, tmp_path):
    f = tmp_path / "small.toml"
    f.write_text(_hetero_text(n=3))
    ref = ctabs.run_model(ctabs.load_model(str(f)), simulate=False)
    address = client.scheduler.address
    r = _ctabs(
        "run",
        str(f),
        "--out",
        str(tmp_path / "o"),
        "--no-simulation",
        "--quiet",
        "--scheduler",
        address,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    got = json.loads((tmp_path / "o" / "results.json").read_text())
    # what `ctabs run` adds to results.json: the files it wrote
    assert sorted(set(got) - set(ref.to_dict())) == ["controllers", "figures"]
    got = {k: v for k, v in got.items() if k not in ("controllers", "figures")}
    assert _numbers(got) == _numbers(ref.to_dict())
    # the temporary policy store next to --out is gone with the process
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".o.")]
    # --store: the policies stay there, and the saved controllers hold the same ones
    r = _ctabs(
        "run",
        str(f),
        "--out",
        str(tmp_path / "o2"),
        "--no-simulation",
        "--quiet",
        "--scheduler",
        address,
        "--store",
        str(tmp_path / "store"),
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    (run,) = (tmp_path / "store").iterdir()
    saved = ctabs.load_controllers(tmp_path / "o2" / "controllers")
    for c, a in enumerate(ref.controllers):
        np.testing.assert_array_equal(np.load(run / f"class{c}.npy"), a.abstract.policy)
        np.testing.assert_array_equal(saved[c].abstract.policy, a.abstract.policy)
    r = _ctabs("run", str(f), "--workers", "0", cwd=tmp_path)
    assert r.returncode == 2 and "--workers must be >= 1" in r.stderr
    r = _ctabs("run", str(f), "--workers", "2", "--scheduler", address, cwd=tmp_path)
    assert r.returncode == 2 and "not allowed with argument" in r.stderr


def test_ctrl_c_cancels_the_run_and_exits_130(tmp_path):
    f = tmp_path / "h.toml"
    f.write_text(_hetero_text())
    env = dict(os.environ, PYTHONPATH=str(Path(ctabs.__file__).resolve().parents[1]))
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ctabs",
            "run",
            str(f),
            "--out",
            str(tmp_path / "o"),
            "--workers",
            "1",
        ],
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    # stderr is not a terminal: one log line per finished step
    for line in p.stderr:
        if "certificates (sound): done" in line:
            break
    p.send_signal(signal.SIGINT)
    rest = p.communicate(timeout=120)[1]
    assert p.returncode == 130, rest
    assert "ctabs: interrupted" in rest
    assert not (tmp_path / "o").exists()


def _policy_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != ".ctabs-store-token")


def test_a_policy_store_gives_the_numbers_and_controllers_on_two_workers(client, hetero, tmp_path):
    model, ref = hetero
    res = ctabs.run_model(model, client=client, store=tmp_path / "store")
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    _same_simulation(res.simulation, ref.simulation)
    # one .npy per class, written by the workers, and nothing half-written beside them
    (run,) = (tmp_path / "store").iterdir()
    files = _policy_files(run)
    assert [p.name for p in files] == sorted(f"class{c}.npy" for c in range(N_CLASSES))
    for a, b in zip(res.controllers, ref.controllers, strict=True):
        pol = a.abstract.policy
        # the client maps the file read-only; it holds no copy
        assert isinstance(pol, np.memmap) and not pol.flags.writeable
        assert Path(pol.filename).parent == run
        np.testing.assert_array_equal(pol, b.abstract.policy)
    # saved controllers load back equal to the in-memory ones of the in-process run
    from ctabs.app.report import write_controllers

    write_controllers(res, tmp_path / "controllers")
    for a, b in zip(ctabs.load_controllers(tmp_path / "controllers"), ref.controllers, strict=True):
        np.testing.assert_array_equal(a.abstract.policy, b.abstract.policy)
        np.testing.assert_array_equal(a.interface.K, b.interface.K)


def test_a_temporary_store_is_removed_with_the_run_controllers(client, tmp_path, monkeypatch):
    import gc

    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    model = parse_text(_hetero_text(n=3, paths=100), "small.toml")
    ref = ctabs.run_model(model, simulate=False)
    res = ctabs.run_model(model, simulate=False, client=client)
    (tmp,) = tmp_path.glob("ctabs-policies-*")
    assert len(_policy_files(tmp)) == 3
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    del res
    gc.collect()
    assert not tmp.exists()


def test_a_store_a_worker_cannot_see_is_refused_naming_store(client, hetero, tmp_path):
    model, _ = hetero
    # the workers read the token file through ctabs.app.policy_store._read_token: make it
    # find nothing there, as on a machine where the path is not shared
    client.run(
        exec,
        "import ctabs.app.policy_store as s\n"
        "s._saved = s._read_token\ns._read_token = lambda p: None",
    )
    try:
        with pytest.raises(ctabs.InvalidArgumentError, match=r"^store: the worker tcp://") as ei:
            ctabs.run_model(model, client=client, store=tmp_path / "s")
    finally:
        client.run(exec, "import ctabs.app.policy_store as s\ns._read_token = s._saved")
    assert ei.value.argument == "store"
    assert "cannot see the policy store" in str(ei.value) and str(tmp_path / "s") in str(ei.value)
    # refused before the first task
    assert not any(str(k).startswith("ctabs-") for k in client.who_has())


def test_the_monte_carlo_plan_carries_references_not_policies(client, tmp_path):
    import pickle

    import ctabs.app.distributed as dist

    # 3 classes of 8000 cells over 200 steps: 4.8 MB of policies
    model = parse_text(
        _hetero_text(n=3, paths=300, counts=8000),
        "long.toml",
        **{"horizon = 5": "horizon = 200", "noise_std = [0.02]\n": "", "[0.1]": "[0.0002]"},
    )
    policies = 3 * 200 * (8000 + 1)
    seen: list[int] = []
    monte_carlo = dist.monte_carlo

    def sized(client_, plan, bar):
        seen.append(len(pickle.dumps(plan)))
        return monte_carlo(client_, plan, bar)

    dist.monte_carlo = sized
    try:
        res = ctabs.run_model(model, client=client, store=tmp_path / "s")
    finally:
        dist.monte_carlo = monte_carlo
    assert sum(c.abstract.policy.nbytes for c in res.controllers) == policies
    # what travels to every Monte Carlo task: the plan with three references
    (size,) = seen
    assert size < policies / 100
