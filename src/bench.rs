//! Benchmarks: the backbone's ms per image and GFLOP/s per size and precision, beside the
//! engine's own best matmul on a 2500x384x1536 product measured in the same run, so the
//! backbone's efficiency is a ratio of two numbers from one adapter at one moment.

use std::sync::Arc;
use std::time::Instant;

use crate::autoencoder::Autoencoder;
use crate::cost::CostSettings;
use crate::engine::{EngineConfig, StageTimes, Stepp};
use crate::error::Result;
use crate::features::cpu::Epilogue;
use crate::features::ops::{self, MatmulKernel, MatmulShape};
use crate::features::preprocess::RgbImage;
use crate::features::vit::Linear;
use crate::features::{Backbone, VitWeights};
use crate::gpu::{Gpu, Precision};
use crate::segments::SlicParams;
use crate::weights::seeded;

pub struct BenchOptions {
    pub sizes: Vec<usize>,
    pub precisions: Vec<Precision>,
    pub frames: usize,
    pub profile: bool,
    /// Also time the whole per-frame pipeline (SLIC, pooling, autoencoder, cost) per stage.
    pub pipeline: bool,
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
                "backbone {size}x{size} {}: min {:8.1} ms, median {:8.1} ms, {gflop:6.1} GFLOP, {rate:7.1} GFLOP/s = {:5.1}% of the best matmul (kernels: matmul {}, attention {})",
                backbone.precision.name(),
                min * 1e3,
                median * 1e3,
                100.0 * rate / best,
                backbone.matmul.name(),
                backbone.attention.name()
            );
            let mut row = serde_json::json!({
                "size": size, "precision": backbone.precision.name(), "min_ms": min * 1e3,
                "median_ms": median * 1e3, "gflop": gflop, "gflops": rate,
                "fraction_of_best_matmul": rate / best, "matmul_kernel": backbone.matmul.name(),
                "attention_kernel": backbone.attention.name(),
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
            if opts.pipeline {
                let stages = pipeline_stages(&gpu, weights, backbone.precision, size, opts.frames)?;
                let total = stages.preprocess
                    + stages.backbone
                    + stages.slic
                    + stages.head
                    + stages.readback;
                println!(
                    "  frame {size}x{size} from 1280x720: preprocess {:.1} ms, backbone {:.1} ms, SLIC {:.1} ms, pooling+autoencoder+cost {:.1} ms, readback {:.1} ms; after the backbone: {:.1}% of the frame",
                    stages.preprocess,
                    stages.backbone,
                    stages.slic,
                    stages.head,
                    stages.readback,
                    100.0 * (stages.slic + stages.head + stages.readback) / total
                );
                row["stages_ms"] = serde_json::json!({
                    "preprocess": stages.preprocess, "backbone": stages.backbone, "slic": stages.slic,
                    "pooling_autoencoder_cost": stages.head, "readback": stages.readback,
                });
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

/// Median stage times of the whole frame (a synthetic 1280x720 camera image, a seeded
/// paper-architecture autoencoder, 400 superpixels).
fn pipeline_stages(
    gpu: &Arc<Gpu>,
    weights: &VitWeights,
    precision: Precision,
    size: usize,
    frames: usize,
) -> Result<StageTimes> {
    let ae = seeded_autoencoder(&Autoencoder::PAPER_WIDTHS);
    let config = EngineConfig {
        size,
        precision,
        slic: SlicParams::default(),
        cost: CostSettings::for_model(None, None)?,
    };
    let engine = Stepp::new(gpu.clone(), weights, &ae, config)?;
    let (w, h) = (1280, 720);
    let data = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let cam = RgbImage {
        width: w,
        height: h,
        data,
    };
    engine.process_timed(&cam)?;
    let mut all = vec![];
    for _ in 0..frames.max(1) {
        all.push(engine.process_timed(&cam)?.1);
    }
    let med = |f: fn(&StageTimes) -> f64| min_median(all.iter().map(f).collect()).1;
    Ok(StageTimes {
        preprocess: med(|t| t.preprocess),
        backbone: med(|t| t.backbone),
        slic: med(|t| t.slic),
        head: med(|t| t.head),
        readback: med(|t| t.readback),
    })
}

/// An autoencoder of the given widths with seeded weights (benchmarks and the demo).
pub fn seeded_autoencoder(widths: &[usize]) -> Autoencoder {
    let layers = widths
        .windows(2)
        .enumerate()
        .map(|(i, w)| Linear {
            weight: seeded::tensor(&format!("ae.{i}.weight"), &[w[1], w[0]], 11).data,
            bias: seeded::tensor(&format!("ae.{i}.bias"), &[w[1]], 11).data,
            out_features: w[1],
            in_features: w[0],
        })
        .collect();
    Autoencoder {
        layers,
        source: "<seeded autoencoder>".into(),
        stats: None,
        extractor: None,
    }
}

/// Seeded ViT-S/14 weights: same shapes and cost as the real ones.
pub fn seeded_vits14() -> VitWeights {
    VitWeights::from_tensors(&seeded::dinov2_state_dict(384, 12, 0, 37, 1), None)
        .expect("seeded weights are well-formed")
}
