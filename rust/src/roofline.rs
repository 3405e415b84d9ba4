//! Memory-bandwidth probe for the benches: a STREAM-like triad. Not part of the API.

use rayon::prelude::*;

/// Elements per parallel task of the triad: large enough that rayon's overhead is
/// negligible, small enough that both threads get equal shares.
const TRIAD_CHUNK: usize = 1 << 16;

/// STREAM's triad `a[i] = b[i] + s·c[i]` on three arrays of `n` float64, `reps` times, on
/// a pool of `threads` threads. Returns the seconds of each repetition. STREAM counts 24
/// bytes per element (read `b` and `c`, write `a`); with write-allocate caches the
/// hardware moves 32 (`a` is read before it is written), so the counted rate is a
/// lower bound on the bandwidth.
///
/// The arrays are first touched by the pool that runs the triad.
#[doc(hidden)]
pub fn triad(n: usize, threads: usize, reps: usize) -> Result<Vec<f64>, String> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| e.to_string())?;
    Ok(pool.install(|| {
        // An indexed parallel collect: the pages are first touched by the pool's threads.
        let fill = |x: f64| -> Vec<f64> { (0..n).into_par_iter().map(|_| x).collect() };
        let mut a = fill(0.0);
        let b = fill(1.0);
        let c = fill(2.0);
        let s = 3.0;
        let mut out = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = std::time::Instant::now();
            a.par_chunks_mut(TRIAD_CHUNK)
                .zip(b.par_chunks(TRIAD_CHUNK))
                .zip(c.par_chunks(TRIAD_CHUNK))
                .for_each(|((a, b), c)| {
                    for ((a, b), c) in a.iter_mut().zip(b).zip(c) {
                        *a = b + s * c;
                    }
                });
            out.push(t.elapsed().as_secs_f64());
        }
        // Keeps the stores from being optimised away.
        std::hint::black_box(&a);
        out
    }))
}

/// Read-only stream: the sum of `n` float64 (8 bytes per element, nothing written), the
/// access pattern of the sparse engine's kernel arrays. Seconds of each repetition.
#[doc(hidden)]
pub fn read(n: usize, threads: usize, reps: usize) -> Result<Vec<f64>, String> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| e.to_string())?;
    Ok(pool.install(|| {
        let b: Vec<f64> = (0..n).into_par_iter().map(|_| 1.0).collect();
        let mut out = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = std::time::Instant::now();
            let s: f64 = b
                .par_chunks(TRIAD_CHUNK)
                .map(|c| {
                    // Eight sums: the adds' latency must not limit the stream.
                    let mut acc = [0.0f64; 8];
                    for w in c.chunks_exact(8) {
                        for (a, x) in acc.iter_mut().zip(w) {
                            *a += x;
                        }
                    }
                    acc.iter().sum::<f64>()
                })
                .sum();
            std::hint::black_box(s);
            out.push(t.elapsed().as_secs_f64());
        }
        out
    }))
}
