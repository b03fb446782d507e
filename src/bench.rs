//! Benchmarks: the backbone's ms per image and GFLOP/s per size and precision, beside the
//! engine's own best matmul on a 2500x384x1536 product measured in the same run, so the
//! backbone's efficiency is a ratio of two numbers from one adapter at one moment.

use std::sync::Arc;
use std::time::Instant;

use crate::error::Result;
use crate::features::cpu::Epilogue;
use crate::features::ops::{self, MatmulKernel, MatmulShape};
use crate::features::{Backbone, VitWeights};
use crate::gpu::{Gpu, Precision};
use crate::weights::seeded;

pub struct BenchOptions {
    pub sizes: Vec<usize>,
    pub precisions: Vec<Precision>,
    pub frames: usize,
    pub profile: bool,
}

fn min_median(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (v[0], v[v.len() / 2])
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
    let e = precision.elem();
    let a = gpu.upload_elems("bench a", &seeded::uniform("bench a", 1, m * k), e);
    let b = gpu.upload_elems("bench b", &seeded::uniform("bench b", 1, n * k), e);
    let bias = gpu.upload_elems("bench bias", &vec![0.0; n], e);
    let c = gpu.storage_buffer("bench c", (m * n) as u64 * e.bytes());
    let step = ops::matmul(
        gpu,
        kernel,
        e,
        e,
        Epilogue::Bias,
        MatmulShape::new(m, n, k),
        &a,
        &b,
        &bias,
        &bias,
        &c,
    )?;
    let steps = [step];
    gpu.run("matmul warm-up", &steps)?;
    let mut times = vec![];
    for _ in 0..reps {
        let t = Instant::now();
        gpu.run("matmul bench", &steps)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let (min, _) = min_median(times);
    Ok(2.0 * (m * n * k) as f64 / min / 1e9)
}

/// Run the benchmark, printing as it goes; returns the JSON report.
pub fn run(
    gpu: Arc<Gpu>,
    weights: &VitWeights,
    weights_label: &str,
    opts: &BenchOptions,
) -> Result<serde_json::Value> {
    println!("adapter: {}", gpu.describe());
    println!("weights: {weights_label}");
    let (m, n, k) = (2500, 1536, 384);
    let mut matmuls = vec![];
    let mut best = 0.0f64;
    for &p in &opts.precisions {
        let p = gpu.resolve_precision(p);
        for kernel in [MatmulKernel::Register, MatmulKernel::Tiled] {
            let g = matmul_gflops(&gpu, kernel, p, m, n, k, 3)?;
            println!(
                "matmul {m}x{k}x{n} {:<8} {}: {g:7.1} GFLOP/s",
                kernel.name(),
                p.name()
            );
            best = best.max(g);
            matmuls.push(
                serde_json::json!({"kernel": kernel.name(), "precision": p.name(), "gflops": g}),
            );
        }
    }
    let mut rows = vec![];
    for &p in &opts.precisions {
        let backbone = Backbone::new(gpu.clone(), weights, p)?;
        for &size in &opts.sizes {
            let img = seeded::image_input(size, size, 1);
            backbone.features(&img, size, size)?; // warm-up: plan, pipelines, first upload
            let mut times = vec![];
            for _ in 0..opts.frames.max(1) {
                let t = Instant::now();
                backbone.features(&img, size, size)?;
                times.push(t.elapsed().as_secs_f64());
            }
            let (min, median) = min_median(times);
            let gflop = weights.config.flops(size, size) / 1e9;
            let rate = gflop / min;
            println!(
                "backbone {size}x{size} {}: min {:8.1} ms, median {:8.1} ms, {gflop:6.1} GFLOP, {rate:7.1} GFLOP/s = {:5.1}% of the best matmul (matmul kernel: {})",
                backbone.precision.name(),
                min * 1e3,
                median * 1e3,
                100.0 * rate / best,
                backbone.matmul.name()
            );
            let mut row = serde_json::json!({
                "size": size, "precision": backbone.precision.name(), "min_ms": min * 1e3,
                "median_ms": median * 1e3, "gflop": gflop, "gflops": rate,
                "fraction_of_best_matmul": rate / best, "matmul_kernel": backbone.matmul.name(),
            });
            if opts.profile {
                if let Some(times) = backbone.profile(&img, size, size)? {
                    let mut by: Vec<(&str, f64)> = vec![];
                    for (label, ms) in times {
                        match by.iter_mut().find(|(l, _)| *l == label) {
                            Some(e) => e.1 += ms,
                            None => by.push((label, ms)),
                        }
                    }
                    let total: f64 = by.iter().map(|(_, t)| t).sum();
                    let parts: Vec<String> = by
                        .iter()
                        .map(|(l, t)| format!("{l} {:.0}%", 100.0 * t / total))
                        .collect();
                    println!("  GPU time by kernel ({total:.1} ms): {}", parts.join(", "));
                    row["kernels_ms"] = serde_json::json!(
                        by.iter()
                            .map(|(l, t)| (l.to_string(), *t))
                            .collect::<std::collections::BTreeMap<_, _>>()
                    );
                } else {
                    println!("  (adapter has no timestamp queries: no per-kernel times)");
                }
            }
            rows.push(row);
        }
    }
    Ok(serde_json::json!({
        "adapter": gpu.info.name, "backend": format!("{:?}", gpu.info.backend),
        "driver": format!("{} {}", gpu.info.driver, gpu.info.driver_info),
        "weights": weights_label, "matmul": matmuls, "best_matmul_gflops": best, "backbone": rows,
    }))
}

/// Seeded ViT-S/14 weights: same shapes and cost as the real ones.
pub fn seeded_vits14() -> VitWeights {
    VitWeights::from_tensors(&seeded::dinov2_state_dict(384, 12, 0, 37, 1), None)
        .expect("seeded weights are well-formed")
}
