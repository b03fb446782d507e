//! Kernel tuning: on the first use of an adapter, each matmul, attention and SLIC variant
//! is timed on a mid-size problem (the 448 input's shapes), in each storage precision the
//! adapter has for the kernels whose speed depends on it, and the fastest of each class is
//! kept, cached (`gpu::tuning`) and installed on the device for the kernels to pick from.
//! `STEPP_MATMUL`, `STEPP_ATTENTION` and `STEPP_SLIC` still override it; `STEPP_TUNE=off`
//! skips it (each variant's default by adapter type), as do fault-injection runs, whose
//! wait counting must stay the pipeline's. `check` re-measures at other sizes and says
//! where the cached choice is no longer the fastest.
//!
//! This sits above the kernels it times (`nn::matmul`, `features::ops`, `segments`) and
//! below what runs them (`engine`, `bench`), so the GPU floor never imports a kernel.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use crate::error::Result;
use crate::features::ops::{self, AttentionKernel};
use crate::gpu::tuning::{self, DEFAULT_SIDE, Measured, Tuning, fastest};
use crate::gpu::{Gpu, Precision};
use crate::nn::Epilogue;
use crate::nn::matmul::{self, MatmulIo, MatmulKernel, MatmulOp, MatmulShape};
use crate::segments::SlicParams;
use crate::segments::native::NativeSlic;
use crate::segments::slic::{GpuSlic, SlicKernel};
use crate::weights::seeded;

/// ViT-S's width (its MLP is 4x): the shapes tuning times.
const DIM: usize = 384;

/// One measurement at a time in a process: threads that open their own device meanwhile
/// wait here, then find the cache written (other processes wait on the cache's file lock).
static MEASURING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// What `ensure` did, for the caller to say (the library prints nothing).
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Measured now and cached at this path (None: no cache directory, kept in memory).
    Measured(Option<std::path::PathBuf>),
    /// Read from the cache.
    Cached,
    /// `STEPP_TUNE=off` or fault injection: the defaults by adapter type.
    Off,
    /// Measuring failed: the defaults by adapter type.
    Failed(String),
    /// Already installed on this device by an earlier call.
    Installed,
}

/// This adapter's tuning, installed on `gpu` for the kernels: already installed, cached,
/// else measured now at the default side (once per process; other processes wait for the
/// cache's lock and then read it). None, with the reason in the outcome, when tuning is off
/// or failed.
pub fn ensure(gpu: &Arc<Gpu>) -> (Option<Arc<Tuning>>, Outcome) {
    if gpu.tuning_settled() {
        return (gpu.tuning(), Outcome::Installed);
    }
    if std::env::var("STEPP_TUNE").as_deref() == Ok("off")
        || std::env::var_os("STEPP_FAULT_GPU_WAIT").is_some()
    {
        return (gpu.install_tuning(None), Outcome::Off);
    }
    let _one = crate::gpu::hold(&MEASURING);
    if gpu.tuning_settled() {
        return (gpu.tuning(), Outcome::Installed);
    }
    match cached_or_measured(gpu, DEFAULT_SIDE, &Classes::ALL) {
        Ok((t, outcome)) => (gpu.install_tuning(Some(t)), outcome),
        Err(e) => {
            log::warn!("kernel tuning failed ({e}); using the defaults by adapter type");
            (gpu.install_tuning(None), Outcome::Failed(e.to_string()))
        }
    }
}

/// Which classes a measurement covers: SLIC always; the backbone's matmul and attention
/// only where the WGSL backbone will run them (a host backbone needs neither).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Classes {
    pub backbone: bool,
}

impl Classes {
    pub const ALL: Classes = Classes { backbone: true };

    fn covered_by(&self, m: &Measured, gpu: &Gpu) -> bool {
        let mut want = vec!["slic".to_string()];
        if self.backbone {
            for p in precisions(gpu) {
                want.push(tuning::class_key("matmul", Some(p)));
                want.push(tuning::class_key("attention", Some(p)));
            }
        }
        want.iter().all(|c| m.choices.contains_key(c))
    }
}

/// Make sure the kernels for inputs of `side` are picked from a measurement at that side
/// (the order can change with the size): the default measurement first, then this side's,
/// cached or measured now. Nothing when tuning is off.
pub fn ensure_side(gpu: &Arc<Gpu>, side: usize, classes: Classes) {
    let (Some(t), _) = ensure(gpu) else {
        return;
    };
    if t.sides
        .get(&side)
        .is_some_and(|m| classes.covered_by(m, gpu))
    {
        return;
    }
    let _one = crate::gpu::hold(&MEASURING);
    match cached_or_measured(gpu, side, &classes) {
        Ok((t, _)) => {
            gpu.install_tuning(Some(t));
        }
        Err(e) => {
            log::warn!("kernel tuning at {side}x{side} failed ({e}); using the nearest size's")
        }
    }
}

/// The cache's entry for this adapter with `side` covered: read (another process may have
/// measured it), else measured now and saved, all under the cache's lock.
fn cached_or_measured(gpu: &Arc<Gpu>, side: usize, classes: &Classes) -> Result<(Tuning, Outcome)> {
    let key = gpu.tuning_key();
    let path = tuning::cache_path();
    let lock = path.as_deref().map(tuning::lock_cache).transpose()?;
    let mut t = path
        .as_deref()
        .and_then(|p| tuning::read_cache(p).remove(&key))
        .or_else(|| gpu.tuning().map(|t| (*t).clone()))
        .unwrap_or_else(|| Tuning {
            key: key.clone(),
            ..Default::default()
        });
    if t.sides
        .get(&side)
        .is_some_and(|m| classes.covered_by(m, gpu))
    {
        return Ok((t, Outcome::Cached));
    }
    log::info!(
        "tuning kernels for '{}' at {side}x{side} (once; cached in {})",
        gpu.info.name,
        path.as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "memory only: no HOME".into())
    );
    let m = measure_side(gpu, side, classes)?;
    let entry = t.sides.entry(side).or_default();
    entry.choices.extend(m.choices);
    entry.timings_ms.extend(m.timings_ms);
    let outcome = match (&path, &lock) {
        (Some(p), Some(l)) => match tuning::save(p, &t, l) {
            Ok(()) => Outcome::Measured(Some(p.clone())),
            Err(e) => {
                log::warn!("tuning not cached: {e}");
                Outcome::Failed(format!("measured, but not cached: {e}"))
            }
        },
        _ => Outcome::Measured(None),
    };
    Ok((t, outcome))
}

/// Measure every class again at each of `sides`, whatever the cache holds (`stepp tune`),
/// cache the result under the lock (other sides' measurements kept) and install it;
/// returns it with the cache file it went to (None: no cache directory).
pub fn remeasure(gpu: &Arc<Gpu>, sides: &[usize]) -> Result<(Tuning, Option<std::path::PathBuf>)> {
    let _one = crate::gpu::hold(&MEASURING);
    let path = tuning::cache_path();
    let lock = path.as_deref().map(tuning::lock_cache).transpose()?;
    let mut t = path
        .as_deref()
        .and_then(|p| tuning::read_cache(p).remove(&gpu.tuning_key()))
        .unwrap_or_else(|| Tuning {
            key: gpu.tuning_key(),
            ..Default::default()
        });
    for &side in sides {
        t.sides
            .insert(side, measure_side(gpu, side, &Classes::ALL)?);
    }
    if let (Some(p), Some(l)) = (&path, &lock) {
        tuning::save(p, &t, l)?;
    }
    gpu.install_tuning(Some(t.clone()));
    Ok((t, path))
}

/// This adapter's entry in the tuning cache, without measuring (None: not cached).
pub fn cached(gpu: &Gpu) -> Option<Tuning> {
    let path = tuning::cache_path()?;
    tuning::read_cache(&path).remove(&gpu.tuning_key())
}

/// The precisions this adapter stores in (f16 only with SHADER_F16).
fn precisions(gpu: &Gpu) -> Vec<Precision> {
    let mut v = vec![Precision::F32];
    if gpu.has_f16() {
        v.push(Precision::F16);
    }
    v
}

/// The backbone's tokens at an input side (the class token included).
fn tokens(side: usize) -> usize {
    (side / crate::features::vit::PATCH).pow(2) + 1
}

/// Time every variant of the classes asked for at an input side (the backbone's shapes
/// there: its tokens, ViT-S's 384 -> 1536 MLP and its attention, in each precision; SLIC on
/// a side x side image); the fastest of each class is the choice.
fn measure_side(gpu: &Arc<Gpu>, side: usize, classes: &Classes) -> Result<Measured> {
    if classes.backbone {
        // a coop kernel is timed (and may be chosen) only once it computed what the plain
        // kernel computes on this adapter; refused, it is no candidate from then on
        let _ = check_coop(gpu);
    }
    let tokens = tokens(side);
    // big problems scatter less and cost more: fewer runs there
    let reps = if tokens > 1500 { 2 } else { 3 };
    let mut timings = BTreeMap::new();
    let mut choices = BTreeMap::new();
    for p in precisions(gpu).into_iter().filter(|_| classes.backbone) {
        // the cooperative-matrix kernels join only where the adapter has them
        let class = tuning::class_key("matmul", Some(p));
        let kernels = MatmulKernel::candidates(gpu, p);
        let mut runs = kernels
            .iter()
            .map(|&k| matmul_run(gpu, k, p, (tokens, 4 * DIM, DIM)))
            .collect::<Result<Vec<_>>>()?;
        for (k, ms) in kernels.iter().zip(interleaved_min_ms(reps, &mut runs)?) {
            timings.insert(format!("{class} {}", k.name()), ms);
        }
        drop(runs);
        let names: Vec<&str> = kernels.iter().map(|k| k.name()).collect();
        let best = fastest(&timings, &class, &names);
        let mk = kernels
            .into_iter()
            .find(|k| k.name() == best)
            .expect("a measured kernel");
        choices.insert(class, best.to_string());
        // attention on the matmul it will run with
        let class = tuning::class_key("attention", Some(p));
        let kernels = AttentionKernel::candidates(gpu, p);
        let mut runs = kernels
            .iter()
            .map(|&a| attention_run(gpu, a, mk, p, (tokens, DIM)))
            .collect::<Result<Vec<_>>>()?;
        for (a, ms) in kernels.iter().zip(interleaved_min_ms(reps, &mut runs)?) {
            timings.insert(format!("{class} {}", a.name()), ms);
        }
        let names: Vec<&str> = kernels.iter().map(|k| k.name()).collect();
        choices.insert(class.clone(), fastest(&timings, &class, &names).to_string());
    }
    let mut runs = SlicKernel::ALL
        .into_iter()
        .map(|k| slic_run(gpu, k, side))
        .collect::<Result<Vec<_>>>()?;
    for (k, ms) in SlicKernel::ALL
        .iter()
        .zip(interleaved_min_ms(3, &mut runs)?)
    {
        timings.insert(format!("slic {}", k.name()), ms);
    }
    let names: Vec<&str> = SlicKernel::ALL.iter().map(|k| k.name()).collect();
    choices.insert("slic".into(), fastest(&timings, "slic", &names).to_string());
    Ok(Measured {
        choices,
        timings_ms: timings,
    })
}

/// Check the cooperative-matrix kernel against the plain tiled kernel on this device, once
/// per device (`Gpu::check_coop`), where it has cooperative matrices: they are experimental
/// in wgpu and were proven on lavapipe alone, and a driver whose tiles compute something
/// else must not have its kernel chosen for being fast. Refused (a disagreement, or an error
/// building or running it), the coop kernels are off on this device, said once.
pub fn check_coop(gpu: &Gpu) -> std::result::Result<(), String> {
    if gpu.coop().is_none() {
        return Ok(());
    }
    gpu.check_coop(|| compare_coop(gpu).map_err(|e| e.to_string())?)
}

/// The coop kernel's products against the tiled kernel's on the same f16 operands, on shapes
/// that cut its 2 x 2-tile blocks in M, N and K, with B in both layouts (the linear layers'
/// N x K, attention's K x N). Both multiply the same f16 values exactly in f32; what is left
/// is the accumulation: 4 u (u = 2^-11) of the product's scale into f32, 2 u + sqrt(K) u into
/// f16 (as the kernels' tests bound it), where a wrong tile is off by the scale itself.
fn compare_coop(gpu: &Gpu) -> Result<std::result::Result<(), String>> {
    let Some(coop) = gpu.coop() else {
        return Ok(Ok(()));
    };
    const U16: f32 = 1.0 / 2048.0;
    for (m, n, k) in [(37, 70, 45), (65, 40, 384)] {
        let plain = product(gpu, MatmulKernel::Tiled, (m, n, k), false)?;
        let scale = plain.iter().fold(1e-6f32, |s, v| s.max(v.abs()));
        let tol = match coop.acc {
            crate::gpu::Elem::F32 => 4.0 * U16,
            crate::gpu::Elem::F16 => (2.0 + (k as f32).sqrt()) * U16,
        };
        for b_k_by_n in [false, true] {
            let got = product(gpu, MatmulKernel::Coop, (m, n, k), b_k_by_n)?;
            let (i, e) = got
                .iter()
                .zip(&plain)
                .map(|(g, p)| {
                    if g.is_finite() {
                        (g - p).abs()
                    } else {
                        f32::INFINITY
                    }
                })
                .enumerate()
                .fold((0, 0.0f32), |w, (i, e)| if e > w.1 { (i, e) } else { w });
            if e > tol * scale {
                return Ok(Err(format!(
                    "the cooperative-matrix kernel ({}) disagreed with the plain one on a \
                     {m}x{n}x{k} product (B {}): {} against {} at row {} col {}, beyond \
                     {:.1e} of the scale",
                    coop.describe(),
                    if b_k_by_n { "K x N" } else { "N x K" },
                    got[i],
                    plain[i],
                    i / n,
                    i % n,
                    tol
                )));
            }
        }
    }
    Ok(Ok(()))
}

/// An (m x k) . (n x k)^T product with `kernel` on seeded f16 operands (B stored K x N with
/// `b_k_by_n`), read back as f32.
fn product(
    gpu: &Gpu,
    kernel: MatmulKernel,
    (m, n, k): (usize, usize, usize),
    b_k_by_n: bool,
) -> Result<Vec<f32>> {
    let e = Precision::F16.elem();
    let b = seeded::uniform("coop check b", 2, n * k);
    let b = if b_k_by_n {
        matmul::transpose(&b, n, k)
    } else {
        b
    };
    let a = gpu.upload_elems(
        "coop check a",
        &seeded::uniform("coop check a", 1, m * k),
        e,
    );
    let b = gpu.upload_elems("coop check b", &b, e);
    let bias = gpu.upload_elems(
        "coop check bias",
        &seeded::uniform("coop check bias", 3, n),
        e,
    );
    let c = gpu.storage_buffer("coop check c", (m * n * 4) as u64);
    let shape = MatmulShape {
        b_k_by_n,
        ldb: if b_k_by_n { n } else { k },
        ..MatmulShape::new(m, n, k)
    };
    let step = matmul::matmul(
        gpu,
        MatmulOp {
            kernel,
            storage: e,
            output: crate::gpu::Elem::F32,
            epilogue: Epilogue::Bias,
            shape,
        },
        &MatmulIo {
            a: &a,
            b: &b,
            bias: &bias,
            gamma: &bias,
            c: &c,
        },
    )?;
    gpu.run("cooperative-matrix check", std::slice::from_ref(&step))?;
    gpu.read_elems(&c, m * n, crate::gpu::Elem::F32)
}

/// One class at one size where the choice the kernels would take is no longer the fastest.
#[derive(Clone, Debug, PartialEq)]
pub struct Stale {
    pub size: usize,
    pub class: String,
    pub cached: String,
    pub fastest: String,
    /// The cached choice's time over the fastest's there.
    pub slowdown: f64,
}

/// What `check` found.
pub struct Check {
    /// Classes and sizes where the cached choice is no longer the fastest.
    pub stale: Vec<Stale>,
    /// The fresh measurements, one per size checked.
    pub fresh: Vec<(usize, Measured)>,
}

/// Re-measure every class at each input side in `sizes` and compare with what `cached`
/// would pick there (its own measurement at that side, else the nearest side's): the
/// classes whose choice is slower than another variant by more than `margin` (0.05: 5%,
/// below which two runs on a busy machine disagree anyway).
pub fn check(gpu: &Arc<Gpu>, cached: &Tuning, sizes: &[usize], margin: f64) -> Result<Check> {
    let mut stale = vec![];
    let mut fresh = vec![];
    for &size in sizes {
        let now = measure_side(gpu, size, &Classes::ALL)?;
        for (class, best) in &now.choices {
            let Some(was) = cached.at(size).and_then(|m| m.choices.get(class)) else {
                continue;
            };
            let t = |v: &str| now.timings_ms.get(&format!("{class} {v}")).copied();
            if let (Some(tw), Some(tb)) = (t(was), t(best))
                && was != best
                && tw > tb * (1.0 + margin)
            {
                stale.push(Stale {
                    size,
                    class: class.clone(),
                    cached: was.clone(),
                    fastest: best.clone(),
                    slowdown: tw / tb,
                });
            }
        }
        fresh.push((size, now));
    }
    Ok(Check { stale, fresh })
}

/// One run of a prepared kernel variant on inputs it owns (what a measurement times).
pub type Run<'a> = Box<dyn FnMut() -> Result<()> + 'a>;

/// The fastest of `reps` runs of `f` after a warm-up, in ms.
pub fn min_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    Ok(interleaved_min_ms(reps, &mut [Box::new(&mut f) as Run])?[0])
}

/// The fastest of `reps` runs of each of `runs`, in ms, taken in turns (a warm-up of each,
/// then rounds of one run of each): variants compared side by side, so a machine that slows
/// down or speeds up during the measurement (a shared CPU, a clock that changes) moves all
/// of them alike. Timed one variant after another, the same variants swapped places from
/// run to run on a shared machine (the book's Performance chapter, "Kernel tuning").
pub fn interleaved_min_ms(reps: usize, runs: &mut [Run]) -> Result<Vec<f64>> {
    for r in runs.iter_mut() {
        r()?;
    }
    let mut best = vec![f64::INFINITY; runs.len()];
    for _ in 0..reps.max(1) {
        for (r, b) in runs.iter_mut().zip(&mut best) {
            let t = Instant::now();
            r()?;
            *b = b.min(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(best)
}

/// One matmul kernel on an (m x k) . (n x k)^T product (2 m n k FLOPs), ready to run.
pub fn matmul_run<'a>(
    gpu: &'a Gpu,
    kernel: MatmulKernel,
    precision: Precision,
    (m, n, k): (usize, usize, usize),
) -> Result<Run<'a>> {
    let e = precision.elem();
    let a = gpu.upload_elems("bench a", &seeded::uniform("bench a", 1, m * k), e);
    let b = gpu.upload_elems("bench b", &seeded::uniform("bench b", 1, n * k), e);
    let bias = gpu.upload_elems("bench bias", &vec![0.0; n], e);
    let c = gpu.storage_buffer("bench c", (m * n) as u64 * e.bytes());
    let step = matmul::matmul(
        gpu,
        MatmulOp {
            kernel,
            storage: e,
            output: e,
            epilogue: Epilogue::Bias,
            shape: MatmulShape::dense_for(kernel, m, n, k),
        },
        &MatmulIo {
            a: &a,
            b: &b,
            bias: &bias,
            gamma: &bias,
            c: &c,
        },
    )?;
    Ok(Box::new(move || {
        // the buffers live as long as the run that reads them
        let _held = (&a, &b, &bias, &c);
        gpu.run("matmul bench", std::slice::from_ref(&step))
    }))
}

/// GFLOP/s of one matmul kernel on an (m x k) . (n x k)^T product, min over `reps`.
pub fn matmul_gflops(
    gpu: &Gpu,
    kernel: MatmulKernel,
    precision: Precision,
    m: usize,
    n: usize,
    k: usize,
    reps: usize,
) -> Result<f64> {
    let ms = min_ms(reps, matmul_run(gpu, kernel, precision, (m, n, k))?)?;
    Ok(2.0 * (m * n * k) as f64 / ms / 1e6)
}

/// One attention layer (t tokens, `dim` wide, heads of 64: 4 t^2 dim FLOPs for QK^T and
/// PV) with the given kernel (split attention's matmuls on `matmul`, the cooperative
/// one's on `MatmulKernel::Coop`), ready to run.
pub fn attention_run<'a>(
    gpu: &'a Gpu,
    kernel: AttentionKernel,
    matmul: MatmulKernel,
    precision: Precision,
    (tokens, dim): (usize, usize),
) -> Result<Run<'a>> {
    let e = precision.elem();
    // Token rows padded to 4 with zeros, as split attention reads them.
    let mut qkv = seeded::uniform("bench qkv", 1, tokens * 3 * dim);
    qkv.resize(ops::SplitScratch::qkv_rows(tokens) * 3 * dim, 0.0);
    let qkv = gpu.upload_elems("bench qkv", &qkv, e);
    let out = gpu.storage_buffer("bench attention out", (tokens * dim) as u64 * e.bytes());
    let (steps, scratch) = match kernel.split_matmul(matmul) {
        Some(matmul) => {
            let scratch = ops::SplitScratch::new(gpu, e, tokens);
            let steps = ops::attention_split(
                gpu,
                (matmul, ops::fixed_subgroup(gpu)),
                e,
                (tokens, dim),
                &qkv,
                &out,
                &scratch,
            )?;
            (steps, Some(scratch))
        }
        None => (vec![ops::attention(gpu, e, tokens, dim, &qkv, &out)?], None),
    };
    Ok(Box::new(move || {
        let _held = (&scratch, &qkv, &out);
        gpu.run("attention bench", &steps)
    }))
}

/// GFLOP/s of one attention layer (t tokens, `dim` wide, heads of 64: 4 t^2 dim FLOPs
/// for QK^T and PV), min over `reps`, with the given kernel.
pub fn attention_gflops(
    gpu: &Gpu,
    kernel: AttentionKernel,
    matmul: MatmulKernel,
    precision: Precision,
    tokens: usize,
    dim: usize,
    reps: usize,
) -> Result<f64> {
    let ms = min_ms(
        reps,
        attention_run(gpu, kernel, matmul, precision, (tokens, dim))?,
    )?;
    Ok(4.0 * (tokens * tokens * dim) as f64 / ms / 1e6)
}

/// SLIC alone on a `side` x `side` gradient image (the paper's 400 superpixels, compactness
/// 15), ready to run: a GPU kernel's dispatches (the input written beforehand), or native
/// SLIC on the host with all its threads.
pub fn slic_run(gpu: &Arc<Gpu>, kernel: SlicKernel, side: usize) -> Result<Run<'static>> {
    let img: Vec<u8> = (0..side * side * 3)
        .map(|i| {
            (((i / 3) % side * 255 / side + (i / 3 / side) * 97 / side + i % 3 * 40) % 256) as u8
        })
        .collect();
    match kernel {
        SlicKernel::Native => {
            let slic = NativeSlic::new(SlicParams::default())?;
            Ok(Box::new(move || slic.segment(&img, side, side).map(|_| ())))
        }
        k => {
            let slic = GpuSlic::with_kernel(gpu.clone(), SlicParams::default(), k)?;
            let plan = slic.plan(side, side)?;
            slic.write_frame(&plan, &img)?;
            let gpu = gpu.clone();
            Ok(Box::new(move || {
                let _held = &slic;
                gpu.run("SLIC bench", &plan.steps)
            }))
        }
    }
}

/// ms of SLIC alone on a `side` x `side` gradient image, min of 3 after a warm-up.
pub fn slic_ms(gpu: &Arc<Gpu>, kernel: SlicKernel, side: usize) -> Result<f64> {
    min_ms(3, slic_run(gpu, kernel, side)?)
}
