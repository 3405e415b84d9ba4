"""Bounded safety value iteration on one Gaussian abstraction: ctabs (both engines,
forced) vs Storm vs a NumPy/SciPy CSR baseline, in one run, on the same MDP.

Usage: python benches/bench_vi.py [--n 250] [--dim 2] [--horizon 50] [--repeat 3]
       python benches/bench_vi.py --perturbed [--n 460] ...

``--perturbed``: every probability of the Gaussian kernel multiplied by an independent
uniform factor in [0.5, 1.5] (seed 0), each row renormalized, and the MDP loaded with
``FiniteMDP.from_csr``: the sparsity pattern of the Gaussian stencil but no shift
structure, so only the stored-kernel engines apply (n = 460: 5.25·10^7 nonzeros). The
sparse engine is then also timed with the per-step sweeps it used before the step
pipeline (``layout="offsets"``), whose values and policies must be bit-identical.

Prints the kernel build rate, the median time of each solver (repeats interleaved;
Storm: model checking only, the model already built), nonzeros processed per second
(nnz × horizon / time) and the ratios against ctabs' sparse engine (the stored kernel,
``engine="sparse"``; ``ctabs.safety``'s default ``engine="auto"`` would pick the
structured engine on this MDP, timed separately). The values are compared too: a
benchmark of wrong answers is no benchmark.

With ``--perturbed`` the run also measures the memory bandwidth (STREAM's triad on three
arrays of ``--triad-mib`` MiB, both threads, before and after the timed runs) and prints
each solver's rate as a fraction of issue 11's bound for a sweep per step: 10 bytes per
nonzero at the triad's bandwidth.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import ctabs
import numpy as np
from ctabs import _core


def build(n: int, dim: int) -> tuple[ctabs.FiniteMDP, np.ndarray, float]:
    grid = ctabs.Grid([0.0] * dim, [1.0] * dim, counts=[n] * dim)
    eta = grid.widths
    inputs = [np.zeros(dim)]
    for j in range(dim):
        for s in (1.0, -1.0):
            u = np.zeros(dim)
            u[j] = s * eta[j]
            inputs.append(u)
    t = time.perf_counter()
    mdp = ctabs.build_mdp(grid, np.array(inputs), noise_std=0.5 * eta, cutoff=1e-9)
    dt = time.perf_counter() - t
    c = grid.centers()
    safe = np.append(np.all(np.abs(c - 0.5) < 0.45, axis=1), False)
    return mdp, safe, dt


def perturbed(mdp: ctabs.FiniteMDP, seed: int = 0) -> ctabs.FiniteMDP:
    """The same sparsity pattern with randomly perturbed probabilities (rows renormalized)."""
    rng = np.random.default_rng(seed)
    ip = mdp.indptr
    d = mdp.data * rng.uniform(0.5, 1.5, mdp.nnz)
    d /= np.repeat(np.add.reduceat(d, ip[:-1]), np.diff(ip))
    return ctabs.FiniteMDP.from_csr(
        ip, mdp.indices, d, mdp.row_groups, n_internal=mdp.n_internal, sink=mdp.sink
    )


def machine() -> str:
    """CPU model, core count and the load average, for the record."""
    model = "?"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
        with open("/proc/loadavg") as f:
            load = " ".join(f.read().split()[:3])
    except (OSError, StopIteration):
        load = "?"
    return f"{model}, {os.cpu_count()} cores, load average {load}"


# Issue 11's bytes per nonzero of a sweep per step (16-bit offsets and float64 values).
BYTES_PER_NNZ = 10


def triad_gbs(mib: int, repeat: int = 5) -> float:
    """Median GB/s of STREAM's triad on 3 float64 arrays of `mib` MiB, 2 threads (24 B per
    element, as STREAM counts)."""
    n = mib * 2**20 // 8
    return 24 * n / statistics.median(_core._triad(n, 2, repeat)) / 1e9


def scipy_safety(mdp: ctabs.FiniteMDP, safe: np.ndarray, horizon: int) -> np.ndarray:
    """The baseline: one SciPy CSR product per step, then a max over each row group."""
    A, rg = mdp.to_scipy()
    v = safe.astype(float)
    starts = rg[:-1]
    for _ in range(horizon):
        q = A @ v
        v = np.maximum.reduceat(q, starts) * safe
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="cells per axis (250; 460 perturbed)")
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-storm", action="store_true")
    ap.add_argument("--perturbed", action="store_true", help="no shift structure (see above)")
    ap.add_argument("--triad-mib", type=int, default=1024, help="MiB per triad array")
    args = ap.parse_args()
    h = args.horizon
    if args.n is None:
        args.n = 460 if args.perturbed else 250

    print(f"machine: {machine()}")
    mdp, safe, t_build = build(args.n, args.dim)
    if args.perturbed:
        mdp = perturbed(mdp)
        assert mdp.structure is None
    work = mdp.nnz * h
    # Rows of unsafe states are never evaluated: count the nonzeros actually multiplied.
    rg, ip = mdp.row_groups, mdp.indptr
    per_state = ip[rg[1:]] - ip[rg[:-1]]
    processed = int(per_state[safe].sum()) * h
    print(
        f"MDP: {args.dim}-D, {args.n}^{args.dim} cells, {mdp.n_states} states, "
        f"{mdp.n_choices} choices, {mdp.nnz:.4g} nonzeros; {os.cpu_count()} cores"
    )
    print(f"kernel build (ctabs.build_mdp): {t_build:.3f} s, {mdp.nnz / t_build:.3g} nnz/s")

    policies: dict[str, np.ndarray] = {}

    def run(engine: str) -> np.ndarray:
        r = ctabs.safety(mdp, safe, h, engine=engine)  # type: ignore[arg-type]
        assert r.engine == engine
        policies[engine] = r.policy
        return r.values[0]

    def per_step() -> np.ndarray:
        # The sparse engine before the step pipeline: one parallel sweep per step.
        s = safe.copy()
        s[mdp.sink] = False
        m = mdp
        v, p = _core.value_iteration(
            m.n_states,
            m.row_groups,
            m.indptr,
            m.indices,
            m.data,
            m.n_internal,
            s,
            None,
            h,
            layout="offsets",
        )
        policies["per-step"] = p
        return np.asarray(v[0])

    sparse = 'ctabs safety, engine="sparse"'
    solvers: dict[str, object] = {sparse: lambda: run("sparse")}
    if args.perturbed:
        solvers['ctabs sparse, per-step sweeps (layout="offsets")'] = per_step
    else:
        solvers['ctabs safety, engine="structured"'] = lambda: run("structured")
    solvers["NumPy/SciPy CSR baseline"] = lambda: scipy_safety(mdp, safe, h)
    if not args.no_storm:
        import stormpy

        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "m.drn")
            t = time.perf_counter()
            mdp.to_drn(path, safe=safe)
            model = stormpy.build_model_from_drn(path)
            t_load = time.perf_counter() - t
        print(
            f"Storm model via DRN export + stormpy.build_model_from_drn: {t_load:.1f} s "
            "(not timed below)"
        )
        prop = stormpy.parse_properties(f'Pmin=? [F<={h} !"safe"]')[0]

        def storm() -> np.ndarray:
            r = stormpy.model_checking(model, prop, only_initial_states=False)
            return 1.0 - np.array(r.get_value_vector())

        solvers[f'Storm Pmin=? [F<={h} !"safe"] (model checking)'] = storm

    triad = [triad_gbs(args.triad_mib)] if args.perturbed else []
    # Interleaved repeats, so a burst of load from elsewhere hits every solver alike.
    times: dict[str, list[float]] = {k: [] for k in solvers}
    values: dict[str, np.ndarray] = {}
    for _ in range(args.repeat):
        for name, f in solvers.items():
            t = time.perf_counter()
            values[name] = f()  # type: ignore[operator]
            times[name].append(time.perf_counter() - t)
    ref = values[sparse]
    for name, v in list(values.items())[1:]:
        err = float(np.max(np.abs(v - ref)))
        print(f"max |ctabs sparse − {name}| over all states: {err:.2e}")
        assert err < 1e-9, f"{name} disagrees with ctabs"
    if "per-step" in policies:
        assert np.array_equal(policies["per-step"], policies["sparse"]), "policies differ"
        same = np.array_equal(values[sparse], values[list(values)[1]])
        print(
            f"default layout vs per-step offsets: identical policies, bit-identical values: {same}"
        )
    rows = [(name, statistics.median(ts)) for name, ts in times.items()]
    t_ctabs = rows[0][1]
    print(
        f"\nhorizon {h}, median of {args.repeat}; nnz/s = nnz × horizon / time; "
        f"evaluated nnz/s counts only the rows of safe states ({processed / work:.0%})"
    )
    print(
        f"{'solver':48s} {'median s':>10s} {'nnz/s':>10s} {'evaluated':>10s} "
        f"{'sparse speed-up':>15s}"
    )
    for name, t in rows:
        print(f"{name:48s} {t:10.3f} {work / t:10.3g} {processed / t:10.3g} {t / t_ctabs:14.2f}x")
    if not args.perturbed:
        print("(structured: nnz/s is the rate the stored kernel would need; it stores none)")
    if triad:
        triad.append(triad_gbs(args.triad_mib))
        bw = statistics.mean(triad)
        bound = bw * 1e9 / BYTES_PER_NNZ
        print(
            f"triad (2 threads, 3 × {args.triad_mib} MiB): {triad[0]:.1f} GB/s before, "
            f"{triad[1]:.1f} after; bound of a sweep per step at {BYTES_PER_NNZ} B per "
            f"nonzero: {bound:.3g} nnz/s"
        )
        for name, t in rows:
            print(f"  {name:48s} {work / t / bound:6.2f} of the bound")

    print(f"machine after the runs: {machine()}")


if __name__ == "__main__":
    main()
