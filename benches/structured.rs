//! Criterion benches of the hot loops: the structured engine
//! (separable passes + max over 27 whole-cell shifts, ±4-cell Gaussian stencil; the
//! separable box max and the per-input max) against the sparse engine on the same 3-D
//! abstraction, and the general affine kernel build.
//!
//! `CTABS_ROOFLINE=1 cargo bench --bench structured` instead runs the roofline of
//! benches/README.md ("Structured engine roofline"): a STREAM triad on arrays far larger
//! than the caches, then 215³ states × 27 inputs × horizon 50 with the per-input and the
//! separable max, interleaved (`CTABS_ROOFLINE_REPEAT` rounds, default 3; `CTABS_ROOFLINE_N`
//! cells per axis, default 215), medians of wall and CPU time. `CTABS_ROOFLINE_SEP_ONLY=1`
//! runs the separable max alone (for profiling; nothing compared).

// The roofline mode is a report printed by this bench binary (the library never prints).
#![allow(clippy::print_stdout)]

use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use ctabs::affine::{self, AffineSpec};
use ctabs::grid::Grid;
use ctabs::kernel::{build, KernelSpec};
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
        let mut plan = Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, 27, 1, 1e-12).unwrap();
        assert!(plan.separable_max());
        for (name, on) in [("structured", true), ("structured_per_input_max", false)] {
            plan.set_separable_max(on);
            grp.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                let mut v = vec![0.0; (HORIZON + 1) * ns];
                let mut p = vec![0u8; HORIZON * ns];
                b.iter(|| {
                    plan.run(&safe, None, HORIZON, &mut v, true, &mut p, &mut || false)
                        .unwrap()
                })
            });
        }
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
        let off = m.offsets64();
        let r = m.view(&off);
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

/// CPU seconds of this process so far (user + system, Linux /proc; clock ticks of 1/100 s).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // fields after the parenthesised command name: state is field 3, utime 14, stime 15
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .map(|x| x.parse().unwrap_or(0.0))
        .collect();
    if f.len() < 13 {
        return f64::NAN;
    }
    (f[11] + f[12]) / 100.0
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// STREAM triad a = b + 3c on 3 × 2^26 doubles (1.5 GB), rayon over all threads; GB/s
/// counted as STREAM does (24 bytes per element: two reads, one write).
fn triad() -> f64 {
    use rayon::prelude::*;
    const N: usize = 1 << 26;
    const CH: usize = 1 << 16;
    let mut a = vec![0.0f64; N];
    let b = vec![1.0f64; N];
    let c = vec![2.0f64; N];
    a.par_chunks_mut(CH).for_each(|x| x.fill(0.5)); // fault the pages in first
    let mut rates = Vec::new();
    for _ in 0..7 {
        let t = std::time::Instant::now();
        a.par_chunks_mut(CH)
            .zip(b.par_chunks(CH))
            .zip(c.par_chunks(CH))
            .for_each(|((a, b), c)| {
                for i in 0..a.len() {
                    a[i] = b[i] + 3.0 * c[i];
                }
            });
        rates.push(24.0 * N as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    std::hint::black_box(&a);
    median(rates)
}

fn roofline() {
    let rounds: usize = std::env::var("CTABS_ROOFLINE_REPEAT")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let n: usize = std::env::var("CTABS_ROOFLINE_N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(215);
    let h = 50;
    let (g, shifts, sigma, safe) = cube(n);
    let ns = g.n_cells + 1;
    let mut plan = Plan::new(Axis1d::from_grid(&g, &sigma), &shifts, 27, 1, 1e-12).unwrap();
    assert!(plan.separable_max());
    // profiling aid: the separable max alone, no comparison (and no bit-identity check)
    let sep_only = std::env::var_os("CTABS_ROOFLINE_SEP_ONLY").is_some();
    let threads = rayon::current_num_threads();
    println!("threads {threads}, load before {}", loadavg());
    let mut bw = vec![triad()];
    println!("triad {:.2} GB/s", bw[0]);
    let (mut v_on, mut p_on) = (vec![0.0; ns], vec![0u8; h * ns]);
    let (mut v_off, mut p_off) = (vec![0.0; ns], vec![0u8; h * ns]);
    let mut wall = [Vec::new(), Vec::new()];
    let mut cpu = [Vec::new(), Vec::new()];
    for round in 0..rounds {
        for (i, on) in [(0, false), (1, true)] {
            if sep_only && !on {
                continue;
            }
            plan.set_separable_max(on);
            let (v, p) = if on {
                (&mut v_on, &mut p_on)
            } else {
                (&mut v_off, &mut p_off)
            };
            let (t, c) = (std::time::Instant::now(), cpu_seconds());
            plan.run(&safe, None, h, v, false, p, &mut || false)
                .unwrap();
            wall[i].push(t.elapsed().as_secs_f64());
            cpu[i].push(cpu_seconds() - c);
            println!(
                "round {round} {}: wall {:.3} s, cpu {:.2} s, load {}",
                if on { "separable" } else { "per-input" },
                wall[i].last().unwrap(),
                cpu[i].last().unwrap(),
                loadavg()
            );
        }
        bw.push(triad());
    }
    if sep_only {
        println!(
            "separable only: wall median {:.3} s, cpu median {:.2} s",
            median(wall[1].clone()),
            median(cpu[1].clone())
        );
        return;
    }
    assert!(v_on
        .iter()
        .zip(&v_off)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert_eq!(p_on, p_off);
    let bwm = median(bw.clone());
    let steps = (g.n_cells * h) as f64;
    let model = 16.0 * 3.0; // 16·d bytes per state-step (issue 11's model), d = 3
    println!(
        "triad median {:.2} GB/s over {} runs (min {:.2}, max {:.2}); model {} B/state-step, bound {:.3e} state-steps/s",
        bwm,
        bw.len(),
        bw.iter().cloned().fold(f64::INFINITY, f64::min),
        bw.iter().cloned().fold(0.0, f64::max),
        model,
        bwm * 1e9 / model
    );
    println!("| max | wall median (s) | CPU median (s) | state-steps/s (wall) | × 48 B (GB/s) | of triad | state-steps per CPU-s |");
    println!("|---|---|---|---|---|---|---|");
    for (i, name) in [(0, "per-input"), (1, "separable")] {
        let w = median(wall[i].clone());
        let c = median(cpu[i].clone());
        let rate = steps / w;
        println!(
            "| {name} | {w:.2} | {c:.2} | {rate:.3e} | {:.2} | {:.2} | {:.3e} |",
            rate * model / 1e9,
            rate * model / (bwm * 1e9),
            steps / c
        );
    }
    println!(
        "speed-up (wall medians) {:.2}×; load after {}; values and policies bit-identical",
        median(wall[0].clone()) / median(wall[1].clone()),
        loadavg()
    );
}

criterion_group!(benches, bench_engines, bench_affine);

fn main() {
    if std::env::var_os("CTABS_ROOFLINE").is_some() {
        roofline();
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
