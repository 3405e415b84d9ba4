//! Criterion benches of the hot loops: the structured engine
//! (separable passes + max over 27 whole-cell shifts, ±4-cell Gaussian stencil) against the
//! sparse engine on the same 3-D abstraction, and the general affine kernel build.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ctabs::affine::{self, AffineSpec};
use ctabs::grid::Grid;
use ctabs::kernel::{build, KernelSpec};
use ctabs::mdp::MdpRef;
use ctabs::structured::{Axis1d, Plan};
use ctabs::vi::{value_iteration, Problem};

const HORIZON: usize = 5;

/// n³ cells on the unit cube, the 27 shifts {-1,0,1}³·η, σ = 0.6η (±4 kept cells at 1e-12).
fn cube(n: usize) -> (Grid, Vec<f64>, Vec<f64>, Vec<bool>) {
    let g = Grid::new(&[0.0; 3], &[1.0; 3], &[n, n, n]).unwrap();
    let e = g.widths[0];
    let mut shifts = Vec::new();
    for a in -1..=1 {
        for b in -1..=1 {
            for c in -1..=1 {
                shifts.extend([a as f64 * e, b as f64 * e, c as f64 * e]);
            }
        }
    }
    let safe: Vec<bool> = (0..=g.n_cells)
        .map(|s| s < g.n_cells && g.multi_index(s).iter().all(|&i| i > 0 && i + 1 < n))
        .collect();
    (g, shifts, vec![0.6 * e; 3], safe)
}

fn bench_engines(c: &mut Criterion) {
    let mut grp = c.benchmark_group("safety_h5_27inputs");
    grp.sample_size(10);
    for &n in &[16usize, 64] {
        let (g, shifts, sigma, safe) = cube(n);
        let ns = g.n_cells + 1;
        grp.throughput(Throughput::Elements((g.n_cells * 27 * HORIZON) as u64));
        let plan = Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, 27, 1, 1e-12).unwrap();
        grp.bench_with_input(BenchmarkId::new("structured", n), &n, |b, _| {
            let mut v = vec![0.0; (HORIZON + 1) * ns];
            let mut p = vec![0u8; HORIZON * ns];
            b.iter(|| {
                plan.run(&safe, None, HORIZON, &mut v, true, &mut p, &mut || false)
                    .unwrap()
            })
        });
        if n > 16 {
            continue; // the stored kernel of 64³ would need ~60 GB
        }
        let spec = KernelSpec {
            grid: &g,
            shifts: &shifts,
            sigma: &sigma,
            cutoff: 1e-12,
            n_internal: 1,
        };
        let (m, _) = build(spec, u64::MAX).unwrap();
        let rg: Vec<i64> = m.row_groups.iter().map(|&x| x as i64).collect();
        let ip: Vec<i64> = m.indptr.iter().map(|&x| x as i64).collect();
        let r = MdpRef {
            n_states: m.n_states,
            row_groups: &rg,
            indptr: &ip,
            indices: &m.indices,
            data: &m.data,
            n_internal: 1,
        };
        grp.bench_with_input(BenchmarkId::new("sparse", n), &n, |b, _| {
            let mut v = vec![0.0; (HORIZON + 1) * ns];
            let mut p = vec![0u8; HORIZON * ns];
            let pb = Problem {
                safe: &safe,
                target: None,
                horizon: HORIZON,
            };
            b.iter(|| value_iteration(&r, &pb, &mut v, &mut p, &mut || false).unwrap())
        });
    }
    grp.finish();
}

fn bench_affine(c: &mut Criterion) {
    let mut grp = c.benchmark_group("affine_build");
    grp.sample_size(10);
    // 3 coupled rooms, 6 cells per axis, 36 inputs (2 heaters × 6 levels).
    let g = Grid::new(&[20.0; 3], &[21.0; 3], &[6, 6, 6]).unwrap();
    let a = [
        0.9896, 0.0049, 0.0049, 0.0049, 0.9896, 0.0049, 0.0049, 0.0049, 0.9896,
    ];
    let b = [0.05, 0.0, 0.0, 0.05, 0.0, 0.0];
    let mut inputs = Vec::new();
    for i in 0..6 {
        for j in 0..6 {
            inputs.extend([i as f64 / 5.0, j as f64 / 5.0]);
        }
    }
    let spec = AffineSpec {
        grid: &g,
        a: &a,
        b: &b,
        inputs: &inputs,
        m: 2,
        c: &[-0.0005; 3],
        sigma: &[0.0158; 3],
        cutoff: 1e-12,
    };
    let nnz = affine::build(&spec, u64::MAX).unwrap().1.nnz;
    grp.throughput(Throughput::Elements(nnz as u64));
    grp.bench_function("rooms3", |bch| {
        bch.iter(|| affine::build(&spec, u64::MAX).unwrap())
    });
    grp.finish();
}

criterion_group!(benches, bench_engines, bench_affine);
criterion_main!(benches);
