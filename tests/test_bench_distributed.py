"""benches/bench_distributed.py: its network has the distinct classes and grid it claims,
and its on-paper estimate is the arithmetic of the functions it names (no timings)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

from ctabs.app.distributed import mdp_task_bytes, policy_bytes
from ctabs.app.pipeline import _classes
from ctabs.simulation.simulate import chunk_sizes

_PATH = Path(__file__).resolve().parent.parent / "benches" / "bench_distributed.py"
_spec = importlib.util.spec_from_file_location("bench_distributed", _PATH)
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_the_network_has_200_distinct_classes_of_about_1e5_cells():
    model = bench.load(200, 1e5, 10, 1000)
    classes = _classes(model)
    assert len(classes) == model.N == 200
    # every subsystem its own class: the drift matrices differ pairwise
    As = {tuple(s.A.ravel().tolist()) for s in model.subsystems}
    assert len(As) == 200
    ab = model.subsystems[0].abstraction
    assert ab.inputs.shape == (9, 2) and model.M.shape[1] == 0  # fully actuated, decoupled
    # 316 × 316 cells and a uint8 policy per state-step
    assert policy_bytes(classes, 10) == 200 * 10 * (316 * 316 + 1)


def test_the_on_paper_estimate_is_the_arithmetic_of_its_functions():
    measured = {
        "certificate (sound)": {"seconds_median": 0.02},
        "certificate (paper)": {"seconds_median": 0.03},
        "mdp": {"seconds_median": 0.5},
        "monte carlo chunk": {
            "seconds_total": 8.0,
            "paths": 4000,
            "subsystems": 20,
            "bytes_to_client_per_path": 300.0,
            # the measured plan: 20 classes of 2000 bytes besides 20 policies of 10^5
            "bytes_shared": 20 * 2000 + 2_000_000,
            "policy_bytes": 2_000_000,
        },
    }
    got = bench.on_paper(measured, cells_measured=10_000, nnz_measured=2_000_000, horizon=10)
    n, eta = 1000, 2.0 / 1000
    assert got["memory_mdp_task"] == mdp_task_bytes(
        [n, n], [eta, eta], 9, 1, [bench.SIGMA_CELLS * eta] * 2, bench.CUTOFF, 10
    )
    policies = 10_000 * 10 * (n * n + 1)
    assert got["memory_policies"] == policies
    row = n * n + 1  # one step of one class's policy, uint8
    sizes, chunk = chunk_sizes(
        16 * 2**30 - row,
        10_000,
        100,  # a chunk for each of the 100 workers
        paths=100_000,
        horizon=10,
        substeps=1,
        n_states=20_000,
        n_noise=20_000,
        n_coupling=0,
        n_inputs=20_000,
        n_subsystems=10_000,
        n_record=5,
        record_dim=2,
    )
    assert sum(sizes) == 100_000
    assert len(sizes) == 98 and sizes[0] == 4 * 256  # 391 blocks: ⌈391 / 100⌉ per chunk
    # the policies stay in the store: a chunk maps one row of one class at a time
    assert got["memory_mc_chunk"] == chunk and got["memory_mc_worker"] == chunk + row
    assert got["memory_policy_mapped"] == row
    assert got["mc_fits_worker"] is True and chunk + row <= 16 * 2**30
    assert got["tasks"] == {"certificates": 20_000, "mdp": 10_000, "monte_carlo_chunks": len(sizes)}
    # costs scaled by cells (100×) for the MDP, by paths × subsystems for the Monte Carlo
    assert math.isclose(got["seconds_mdp"], 0.5 * 100, rel_tol=1e-12)
    per = 8.0 / (4000 * 20)
    assert math.isclose(got["seconds_mc_chunk"], per * sizes[0] * 10_000, rel_tol=1e-12)
    wall = 100 * 0.05 + 100 * 50.0 + math.ceil(len(sizes) / 100) * per * sizes[0] * 10_000
    assert math.isclose(got["wall_seconds"], wall, rel_tol=1e-12)
    # the plan: per class its measured 2000 bytes and a reference, to each of 100 workers
    plan = 10_000 * (2000 + bench.REF_BYTES)
    assert math.isclose(got["bytes_moved"]["plan_to_all_workers"], 100 * plan, rel_tol=1e-12)
    assert got["bytes_moved"]["policies_to_store"] == policies
    blocks = math.ceil(100_000 / 256)  # PATH_BLOCK
    wall = 100 * (0.05 + 50.0) + math.ceil(blocks / 100) * per * 256 * 10_000
    assert math.isclose(got["wall_seconds_block_chunks"], wall, rel_tol=1e-12)
