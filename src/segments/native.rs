//! SLIC run natively on the host, for CPU adapters: there the "GPU" is the same cores, and
//! lavapipe runs SLIC's atomic window pass many times slower than fast_slic runs it (the
//! book's Performance chapter has the figures). The same
//! integer arithmetic as the twin (`cpu.rs`) and the WGSL kernels, so the labels are the
//! same label for label, but shaped for a CPU: Lab in separate planes, each centre's
//! window as contiguous row runs against a precomputed spatial patch (so the inner loop
//! vectorises), and the image split into bands of rows over threads. A band only takes the
//! part of each window that falls in it, and the minimum of (distance << 16 | cluster) is
//! order-free, so the split changes nothing; centre sums are integers, merged exactly.

use super::SlicParams;
use super::cpu::{self, Center, LabTables};
use crate::error::{Error, Result};

pub struct NativeSlic {
    pub params: SlicParams,
    tables: LabTables,
    threads: usize,
}

/// Lab planes of one image.
struct Planes {
    l: Vec<i32>,
    a: Vec<i32>,
    b: Vec<i32>,
}

impl NativeSlic {
    pub fn new(params: SlicParams) -> Result<NativeSlic> {
        check_params(&params)?;
        Ok(NativeSlic {
            params,
            tables: LabTables::new(),
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
        })
    }

    /// With a fixed number of threads (tests: 1 and several must agree).
    pub fn with_threads(params: SlicParams, threads: usize) -> Result<NativeSlic> {
        let mut s = Self::new(params)?;
        s.threads = threads.max(1);
        Ok(s)
    }

    /// The whole of SLIC: (H*W labels numbered 0..n-1, n), as `cpu::slic` computes them.
    pub fn segment(&self, rgb: &[u8], h: usize, w: usize) -> Result<(Vec<u32>, u32)> {
        let raw = self.raw(rgb, h, w)?;
        Ok(connectivity(&raw, h, w, self.params.min_size(h, w)))
    }

    /// Raw cluster labels before connectivity (`cpu::slic_raw`).
    pub fn raw(&self, rgb: &[u8], h: usize, w: usize) -> Result<Vec<u32>> {
        let k = self.params.segments;
        if rgb.len() != h * w * 3 {
            return Err(Error::Input(format!(
                "SLIC input has {} bytes, expected {w}x{h}x3",
                rgb.len()
            )));
        }
        if h * w < k || h < 2 || w < 2 {
            return Err(Error::Input(format!(
                "a {w}x{h} image is too small for {k} superpixels"
            )));
        }
        let s = super::grid_step(h, w, k);
        let planes = self.planes(rgb, h, w);
        let spatial = cpu::spatial_table(s, self.params.compactness);
        // patch[(dy + S) * side + dx + S] = spatial[|dy| + |dx|], row by row contiguous in dx
        let side = (2 * s + 1) as usize;
        let patch: Vec<u32> = (0..side * side)
            .map(|e| {
                let (dy, dx) = ((e / side) as i32 - s, (e % side) as i32 - s);
                spatial[(dy.abs() + dx.abs()) as usize]
            })
            .collect();
        let mut centers = cpu::seed_positions(h, w, k);
        for c in &mut centers {
            let p = c.y as usize * w + c.x as usize;
            (c.l, c.a, c.b) = (planes.l[p], planes.a[p], planes.b[p]);
        }
        let bands = self.bands(h);
        let mut best = vec![u32::MAX; h * w];
        for _ in 0..self.params.iterations {
            self.assign(&planes, w, &centers, s, &patch, &bands, &mut best);
            self.update(&planes, w, &best, &bands, &mut centers);
        }
        self.assign(&planes, w, &centers, s, &patch, &bands, &mut best);
        Ok(best.into_iter().map(cpu::best_to_label).collect())
    }

    /// Row ranges, one per thread (never more bands than rows).
    fn bands(&self, h: usize) -> Vec<(usize, usize)> {
        let t = self.threads.min(h).max(1);
        (0..t).map(|i| (i * h / t, (i + 1) * h / t)).collect()
    }

    fn planes(&self, rgb: &[u8], h: usize, w: usize) -> Planes {
        let n = h * w;
        let mut planes = Planes {
            l: vec![0; n],
            a: vec![0; n],
            b: vec![0; n],
        };
        let bands = self.bands(h);
        let (mut l, mut a, mut b) = (
            planes.l.as_mut_slice(),
            planes.a.as_mut_slice(),
            planes.b.as_mut_slice(),
        );
        let mut jobs = Vec::with_capacity(bands.len());
        for &(y0, y1) in &bands {
            let len = (y1 - y0) * w;
            let (lb, lr) = l.split_at_mut(len);
            let (ab, ar) = a.split_at_mut(len);
            let (bb, br) = b.split_at_mut(len);
            (l, a, b) = (lr, ar, br);
            let src = &rgb[y0 * w * 3..y1 * w * 3];
            let tables = &self.tables;
            jobs.push(move || {
                for (i, px) in src.chunks_exact(3).enumerate() {
                    let [pl, pa, pb] = tables.convert(px[0], px[1], px[2]);
                    (lb[i], ab[i], bb[i]) = (pl as i32, pa as i32, pb as i32);
                }
            });
        }
        on_bands(jobs);
        planes
    }

    #[allow(clippy::too_many_arguments)]
    fn assign(
        &self,
        planes: &Planes,
        w: usize,
        centers: &[Center],
        s: i32,
        patch: &[u32],
        bands: &[(usize, usize)],
        best: &mut [u32],
    ) {
        let side = (2 * s + 1) as usize;
        let mut jobs = Vec::with_capacity(bands.len());
        {
            let mut rest = &mut best[..];
            for &(y0, y1) in bands {
                let (mine, r) = rest.split_at_mut((y1 - y0) * w);
                rest = r;
                jobs.push(move || {
                    mine.fill(u32::MAX);
                    for (k, c) in centers.iter().enumerate() {
                        let ya = (c.y - s).max(y0 as i32);
                        let yb = (c.y + s).min(y1 as i32 - 1);
                        let xa = (c.x - s).max(0);
                        let xb = (c.x + s).min(w as i32 - 1);
                        if ya > yb || xa > xb {
                            continue;
                        }
                        let (xa, xb) = (xa as usize, xb as usize);
                        for y in ya..=yb {
                            let row = y as usize * w;
                            let prow =
                                (y - c.y + s) as usize * side + (xa as i32 - c.x + s) as usize;
                            let len = xb - xa + 1;
                            let local = (y as usize - y0) * w + xa;
                            window_row(
                                WindowRow {
                                    l: &planes.l[row + xa..row + xa + len],
                                    a: &planes.a[row + xa..row + xa + len],
                                    b: &planes.b[row + xa..row + xa + len],
                                    patch: &patch[prow..prow + len],
                                    center: [c.l, c.a, c.b],
                                    cluster: k as u32,
                                },
                                &mut mine[local..local + len],
                            );
                        }
                    }
                });
            }
        }
        on_bands(jobs);
    }

    /// New centres from exact integer sums per band (`cpu::update`).
    fn update(
        &self,
        planes: &Planes,
        w: usize,
        best: &[u32],
        bands: &[(usize, usize)],
        centers: &mut [Center],
    ) {
        let k = centers.len();
        let partial: Vec<Vec<[u64; 6]>> = on_bands(
            bands
                .iter()
                .map(|&(y0, y1)| {
                    move || {
                        let mut sums = vec![[0u64; 6]; k];
                        // row by row: no division per pixel for its (y, x)
                        for y in y0..y1 {
                            let row = y * w;
                            for (x, &b) in best[row..row + w].iter().enumerate() {
                                let label = cpu::best_to_label(b);
                                if label == cpu::UNASSIGNED {
                                    continue;
                                }
                                let p = row + x;
                                let s = &mut sums[label as usize];
                                s[0] += y as u64;
                                s[1] += x as u64;
                                s[2] += planes.l[p] as u64;
                                s[3] += planes.a[p] as u64;
                                s[4] += planes.b[p] as u64;
                                s[5] += 1;
                            }
                        }
                        sums
                    }
                })
                .collect(),
        );
        for (i, c) in centers.iter_mut().enumerate() {
            let mut s = [0u64; 6];
            for part in &partial {
                for j in 0..6 {
                    s[j] += part[i][j];
                }
            }
            let n = s[5];
            if n == 0 {
                continue;
            }
            let r = |v: u64| ((v + n / 2) / n) as i32;
            (c.y, c.x, c.l, c.a, c.b) = (r(s[0]), r(s[1]), r(s[2]), r(s[3]), r(s[4]));
        }
    }
}

/// Runs one job per band: the first on the caller's thread, the others on threads of their
/// own (so one band spawns nothing: SLIC beside a host backbone runs on one thread, and a
/// thread spawned per pass was a measurable part of SLIC's time at 224; the figure is in
/// the book's Performance chapter). Results in band order.
fn on_bands<T: Send, F: FnOnce() -> T + Send>(jobs: Vec<F>) -> Vec<T> {
    let mut jobs = jobs.into_iter();
    let Some(first) = jobs.next() else {
        return Vec::new();
    };
    std::thread::scope(|scope| {
        let others: Vec<_> = jobs.map(|job| scope.spawn(job)).collect();
        let mut out = vec![first()];
        // a panic in a band is a bug: it goes on as the caller's
        out.extend(
            others
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))),
        );
        out
    })
}

/// `cpu::connectivity`'s result, label for label, over runs of equal raw labels in each row
/// instead of pixels: at 224 with 400 superpixels (grid step 11) a row is ~20 runs for 224
/// pixels, and the pixel union-find was about a quarter of native SLIC's time there (the
/// book's Performance chapter has the figures). The twin's rules carry over because
/// runs are numbered in raster order of their first pixel: a component's smallest run holds
/// its first pixel (the twin's root), the pixel left of a run's start lies in the run before
/// it, and the pixel above a row's first pixel in the previous row's first run.
pub fn connectivity(raw: &[u32], h: usize, w: usize, min_size: u32) -> (Vec<u32>, u32) {
    assert_eq!(
        raw.len(),
        h * w,
        "connectivity: {} labels for {w}x{h}",
        raw.len()
    );
    if raw.is_empty() {
        return (Vec::new(), 0);
    }
    // Runs: (first pixel, length); row_first[y] = the first run of row y.
    let mut start: Vec<u32> = Vec::new();
    let mut len: Vec<u32> = Vec::new();
    let mut row_first = Vec::with_capacity(h + 1);
    for y in 0..h {
        row_first.push(start.len());
        let row = &raw[y * w..(y + 1) * w];
        let mut x0 = 0;
        for x in 1..=w {
            if x == w || row[x] != row[x0] {
                start.push((y * w + x0) as u32);
                len.push((x - x0) as u32);
                x0 = x;
            }
        }
    }
    row_first.push(start.len());
    let runs = start.len();
    // Union-find over runs, the smaller index the root.
    let mut parent: Vec<u32> = (0..runs as u32).collect();
    for y in 1..h {
        let (mut i, mut j) = (row_first[y - 1], row_first[y]);
        let (i_end, j_end) = (row_first[y], row_first[y + 1]);
        let x_of = |r: usize| start[r] as usize % w;
        // Two pointers over the rows' runs: every pair that overlaps in x is visited once.
        while i < i_end && j < j_end {
            let (ia, ib) = (x_of(i), x_of(i) + len[i] as usize);
            let (ja, jb) = (x_of(j), x_of(j) + len[j] as usize);
            if ia < jb && ja < ib && raw[start[i] as usize] == raw[start[j] as usize] {
                let (a, b) = (
                    cpu::find(&mut parent, i as u32),
                    cpu::find(&mut parent, j as u32),
                );
                let (lo, hi) = (a.min(b), a.max(b));
                parent[hi as usize] = lo;
            }
            if ib <= jb {
                i += 1;
            } else {
                j += 1;
            }
        }
    }
    let root: Vec<u32> = (0..runs as u32)
        .map(|r| cpu::find(&mut parent, r))
        .collect();
    let mut size = vec![0u32; runs];
    for (r, &l) in root.iter().zip(&len) {
        size[*r as usize] += l;
    }
    // The twin's merge of small components, per run in raster order (see `cpu::connectivity`).
    let mut kept = vec![0u32; runs];
    let mut row = 0;
    for r in 0..runs {
        while row_first[row + 1] <= r {
            row += 1;
        }
        let root_r = root[r] as usize;
        kept[r] = if root_r != r {
            kept[root_r]
        } else if r == 0 || size[r] >= min_size {
            r as u32
        } else if !(start[r] as usize).is_multiple_of(w) {
            kept[r - 1]
        } else {
            kept[row_first[row - 1]]
        };
    }
    let mut rank = vec![0u32; runs];
    let mut count = 0u32;
    for r in 0..runs {
        rank[r] = count;
        if kept[r] == r as u32 {
            count += 1;
        }
    }
    let mut labels = vec![0u32; h * w];
    for r in 0..runs {
        let s = start[r] as usize;
        labels[s..s + len[r] as usize].fill(rank[kept[r] as usize]);
    }
    (labels, count)
}

/// The same checks as the GPU kernels' (one message for one mistake, whichever runs).
pub fn check_params(params: &SlicParams) -> Result<()> {
    if params.segments == 0 || params.segments > 0xFFFE {
        return Err(Error::Config(format!(
            "SLIC needs 1..65534 segments, got {}",
            params.segments
        )));
    }
    if !(params.compactness.is_finite() && params.compactness > 0.0) {
        return Err(Error::Config(format!(
            "SLIC compactness must be positive, got {}",
            params.compactness
        )));
    }
    if params.compactness > MAX_COMPACTNESS {
        return Err(Error::Config(format!(
            "SLIC compactness {} is above {MAX_COMPACTNESS}: the assignment packs \
             (distance << 16 | cluster) into 32 bits, and a larger spatial term would overflow \
             the distance's 16 bits (the paper uses 15)",
            params.compactness
        )));
    }
    Ok(())
}

/// The largest compactness whose distances fit the assignment's 16 bits: the colour term
/// is at most 1023 + 2047 + 2047 (L, a, b in 10, 11 and 11 bits) and the spatial term at
/// most 16 x compactness (8 x compactness / S per pixel over the window's 2S), so
/// 5117 + 16 c <= 65535.
pub const MAX_COMPACTNESS: f32 = ((65535 - 5117) / 16) as f32;

/// One row of one centre's window.
struct WindowRow<'a> {
    l: &'a [i32],
    a: &'a [i32],
    b: &'a [i32],
    patch: &'a [u32],
    center: [i32; 3],
    cluster: u32,
}

/// best = min(best, (|dL| + |da| + |db| + spatial) << 16 | cluster) along a row: the hot
/// loop, compiled a second time for AVX2 where the CPU has it (the default x86-64 target
/// has no packed unsigned minimum).
fn window_row(r: WindowRow, best: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { window_row_avx2(r, best) };
        }
    }
    window_row_portable(r, best)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn window_row_avx2(r: WindowRow, best: &mut [u32]) {
    window_row_portable(r, best)
}

#[inline(always)]
fn window_row_portable(r: WindowRow, best: &mut [u32]) {
    let [cl, ca, cb] = r.center;
    let n = best.len();
    let (l, a, b, patch) = (&r.l[..n], &r.a[..n], &r.b[..n], &r.patch[..n]);
    for i in 0..n {
        let d = (l[i] - cl).unsigned_abs()
            + (a[i] - ca).unsigned_abs()
            + (b[i] - cb).unsigned_abs()
            + patch[i];
        best[i] = best[i].min((d << 16) | r.cluster);
    }
}
