//! Criterion benches of the core's hot loops: kernel construction and value iteration
//! steps on a 2-D Gaussian abstraction (the shape of the kernels of `Eq:1`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ctabs::grid::Grid;
use ctabs::kernel::{build, KernelSpec};
use ctabs::mdp::{MdpRef, SparseMdp};
use ctabs::vi::{value_iteration, Problem};

/// A `n × n` grid on the unit square, 5 lattice inputs, σ = η/2: about 49 nonzeros per row.
fn setup(n: usize) -> (Grid, Vec<f64>, Vec<f64>) {
    let g = Grid::new(&[0.0, 0.0], &[1.0, 1.0], &[n, n]).unwrap();
    let e = g.widths[0];
    let shifts = vec![0.0, 0.0, e, 0.0, -e, 0.0, 0.0, e, 0.0, -e];
    let sigma = vec![0.5 * e, 0.5 * e];
    (g, shifts, sigma)
}

fn kernel(m: &SparseMdp) -> (Vec<i64>, Vec<i64>) {
    m.offsets64()
}

fn bench_kernel(c: &mut Criterion) {
    let mut grp = c.benchmark_group("kernel_build");
    grp.sample_size(10);
    for &n in &[100usize, 250] {
        let (g, shifts, sigma) = setup(n);
        let spec = KernelSpec {
            grid: &g,
            shifts: &shifts,
            sigma: &sigma,
            cutoff: 1e-9,
            n_internal: 1,
        };
        let nnz = build(spec.clone(), u64::MAX).unwrap().1.nnz;
        grp.throughput(Throughput::Elements(nnz as u64));
        grp.bench_with_input(BenchmarkId::from_parameter(n), &spec, |b, spec| {
            b.iter(|| build(spec.clone(), u64::MAX).unwrap())
        });
    }
    grp.finish();
}

fn bench_vi(c: &mut Criterion) {
    let mut grp = c.benchmark_group("vi_safety_10_steps");
    grp.sample_size(10);
    for &n in &[100usize, 250] {
        let (g, shifts, sigma) = setup(n);
        let spec = KernelSpec {
            grid: &g,
            shifts: &shifts,
            sigma: &sigma,
            cutoff: 1e-9,
            n_internal: 1,
        };
        let (m, _) = build(spec, u64::MAX).unwrap();
        let (rg, ip) = kernel(&m);
        let r = MdpRef {
            n_states: m.n_states,
            row_groups: &rg,
            indptr: &ip,
            indices: &m.indices,
            data: &m.data,
            n_internal: 1,
        };
        let safe: Vec<bool> = (0..m.n_states)
            .map(|s| s + 1 < m.n_states && s % 7 != 0)
            .collect();
        let h = 10;
        grp.throughput(Throughput::Elements((m.nnz() * h) as u64));
        grp.bench_function(BenchmarkId::from_parameter(n), |b| {
            let mut v = vec![0.0; (h + 1) * m.n_states];
            let mut p = vec![0u8; h * m.n_states];
            b.iter(|| {
                value_iteration(
                    &r,
                    &Problem {
                        safe: &safe,
                        target: None,
                        horizon: h,
                    },
                    &mut v,
                    &mut p,
                    &mut || false,
                )
                .unwrap()
            })
        });
    }
    grp.finish();
}

criterion_group!(benches, bench_kernel, bench_vi);
criterion_main!(benches);
