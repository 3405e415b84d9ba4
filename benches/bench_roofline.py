"""Roofline of the sparse engine: the machine's memory bandwidth against the bytes the value
iteration must move per nonzero, on an MDP with no shift structure.

Usage: python benches/bench_roofline.py [--mib 1024] [--n 460] [--horizon 50] [--repeat 5]

1. Bandwidth, in Rust (rayon; ``ctabs._core._triad`` / ``_read_stream``, bench helpers
   outside the API), with 1 and 2 threads, repeats interleaved, median:
   - STREAM's triad ``a[i] = b[i] + s·c[i]`` on three float64 arrays of ``--mib`` MiB
     each, counted as STREAM does, 24 bytes per element (the write-allocate read of
     ``a`` is not counted, so the hardware moves 32);
   - a read-only sum over one array of ``2·--mib`` MiB, 8 bytes per element: the access
     pattern of the kernel arrays, which the value iteration only reads.
2. The value iteration of ``bench_vi.py --perturbed`` (the 2-D Gaussian kernel of n²
   cells with its probabilities randomly perturbed, loaded with ``FiniteMDP.from_csr``;
   n = 460: 5.25·10^7 nonzeros), horizon 50, with each column layout and schedule of
   the sparse engine (also with the scalar row kernel instead of the AVX2 one,
   ``_core._sparse_simd``; the default, ``layout="auto"``, is the pipelined stencils
   since the seventh session), repeats interleaved, median of the whole call.
   Values and policies must be bit-identical across them.
3. The table: bytes per nonzero of each layout (from the encoded arrays), the measured
   rate, the bound bandwidth / bytes, and the fraction of the bound reached.

The machine is shared: the script prints the load average before and after; compare
runs at the same load only.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import ctabs
import numpy as np
from ctabs import _core

sys.path.insert(0, str(Path(__file__).parent))
from bench_vi import build, machine, perturbed  # noqa: E402

# Steps in flight of the pipelined schedules on this MDP, keeping every step's values
# (`vi::PIPE_DEPTH` in rust/src/vi.rs; 2 before the sixth session, 6 in its first half).
DEPTH = 12


def cache_sizes() -> str:
    """The cache sizes the kernel reports (L2, L3), for the record."""
    out = []
    base = Path("/sys/devices/system/cpu/cpu0/cache")
    for d in sorted(base.glob("index*")):
        try:
            level = (d / "level").read_text().strip()
            kind = (d / "type").read_text().strip()
            size = (d / "size").read_text().strip()
        except OSError:
            continue
        if kind != "Instruction":
            out.append(f"L{level} {size}")
    return ", ".join(out) or "?"


def bandwidth(mib: int, repeat: int) -> dict[str, float]:
    """Median GB/s of the triad and the read stream, 1 and 2 threads."""
    n = mib * 2**20 // 8
    runs = {}
    for threads in (1, 2):
        runs[f"triad, {threads} thread(s)"] = (lambda t=threads: _core._triad(n, t, repeat), 24 * n)
        runs[f"read, {threads} thread(s)"] = (
            lambda t=threads: _core._read_stream(2 * n, t, repeat),
            16 * n,
        )
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(2):  # two rounds, interleaved
        for name, (f, _b) in runs.items():
            times[name] += f()
    return {k: runs[k][1] / statistics.median(ts) / 1e9 for k, ts in times.items()}


def layout_bytes(mdp: ctabs.FiniteMDP, safe: np.ndarray) -> dict[str, float]:
    """Bytes per nonzero each layout streams per step, evaluated rows only."""
    rg, ip = mdp.row_groups, mdp.indptr
    per_state = ip[rg[1:]] - ip[rg[:-1]]
    ev = safe.copy()
    ev[mdp.sink] = False
    nnz = float(per_state[ev].sum())
    rows = float((rg[1:] - rg[:-1])[ev].sum())
    # The sink's trailing entry is not read (its value is always 0), but its
    # probability sits in the data stream and is fetched with its cache line.
    data = 8 * nnz
    # Per state: its value (8) and policy (1) written, safe mask read (1).
    states = 10.0 * ev.sum()
    return {
        "offsets": (data + 2 * nnz + rows * (8 + 4 + 4) + states) / nnz,
        "stencils": (data + rows * (8 + 4 + 4) + states) / nnz,
        "plain": (data + 4 * nnz + rows * 8 + states) / nnz,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mib", type=int, default=1024, help="MiB per triad array")
    ap.add_argument("--n", type=int, default=460, help="cells per axis of the MDP")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-bandwidth", action="store_true")
    args = ap.parse_args()
    h = args.horizon

    print(f"machine: {machine()}; caches: {cache_sizes()}")
    bw: dict[str, float] = {}
    if not args.no_bandwidth:
        bw = bandwidth(args.mib, args.repeat)
        print(f"\nbandwidth (arrays of {args.mib} MiB, median of {2 * args.repeat}):")
        for k, v in bw.items():
            print(f"  {k:22s} {v:6.1f} GB/s")

    g, safe, _ = build(args.n, 2)
    mdp = perturbed(g)
    del g
    s = safe.copy()
    s[mdp.sink] = False
    rg, ip = mdp.row_groups, mdp.indptr
    evaluated = int((ip[rg[1:]] - ip[rg[:-1]])[s].sum()) * h
    print(
        f"\nMDP: perturbed 2-D Gaussian, {args.n}^2 cells, {mdp.n_states} states, "
        f"{mdp.n_choices} choices, {mdp.nnz:.4g} nonzeros ({evaluated / (mdp.nnz * h):.0%} "
        f"in rows of safe states); horizon {h}"
    )
    # (layout, SIMD row kernel allowed): some rows also with the scalar kernel.
    layouts = {
        "offsets, per-step sweeps": ("offsets", True),
        "offsets, pipelined": ("pipelined", True),
        "offsets, sweeps, scalar": ("offsets", False),
        "offsets, pipelined, scalar": ("pipelined", False),
        "stencils, per-step sweeps": ("stencils", True),
        "stencils, pipelined": ("stencils_pipelined", True),
        "stencils, pipelined, scalar": ("stencils_pipelined", False),
    }
    times: dict[str, list[float]] = {k: [] for k in layouts}
    cpu: dict[str, list[float]] = {k: [] for k in layouts}
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for _ in range(args.repeat):
        for name, (lay, simd) in layouts.items():
            _core._sparse_simd(simd)
            t, c = time.perf_counter(), time.process_time()
            v, p = _core.value_iteration(
                mdp.n_states, rg, ip, mdp.indices, mdp.data, 1, s, None, h, layout=lay
            )
            times[name].append(time.perf_counter() - t)
            cpu[name].append(time.process_time() - c)
            out[name] = (v, p)
    _core._sparse_simd(True)
    ref = out["offsets, per-step sweeps"]
    for name, (v, p) in out.items():
        assert np.array_equal(v, ref[0]) and np.array_equal(p, ref[1]), name
    print("values and policies bit-identical across the layouts")
    nb = layout_bytes(mdp, safe)
    read = {t: bw.get(f"read, {t} thread(s)", float("nan")) for t in (1, 2)}
    triad2 = bw.get("triad, 2 thread(s)", float("nan"))
    print(
        f"\n{'layout, schedule':28s} {'median s':>9s} {'nnz/s':>9s} {'B/nnz':>6s} "
        f"{'B/nnz·step':>10s} {'bound (read)':>12s} {'fraction':>8s} {'triad bound':>11s} "
        f"{'CPU s':>6s}"
    )
    for name, ts in times.items():
        t = statistics.median(ts)
        rate = evaluated / t
        b = nb["stencils" if name.startswith("stencils") else "offsets"]
        # Pipelined: one trip to memory per DEPTH steps, if the window between the
        # first and the last of them stays in the cache.
        per_step = b / DEPTH if "pipelined" in name else b
        bound = read[2] * 1e9 / per_step
        print(
            f"{name:28s} {t:9.3f} {rate:9.3g} {b:6.2f} {per_step:10.2f} {bound:12.3g} "
            f"{rate / bound:8.0%} {triad2 * 1e9 / per_step:11.3g} "
            f"{statistics.median(cpu[name]):6.2f}"
        )
    print(
        "(nnz/s counts the nonzeros in rows of safe states, the ones multiplied; "
        "bound = 2-thread read bandwidth / bytes per nonzero-step; CPU s = median process "
        "CPU time of the call, both threads, which on a shared machine moves less than the "
        "wall time; 'scalar' = the SIMD row kernel switched off, same bits)"
    )
    print(f"machine after the runs: {machine()}")


if __name__ == "__main__":
    main()
