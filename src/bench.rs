//! Benchmarks: the backbone's ms per image and GFLOP/s per size and precision, beside the
//! engine's own best matmul on a 2500x384x1536 product measured in the same run, so the
//! backbone's efficiency is a ratio of two numbers from one adapter at one moment. With
//! ONNX Runtime, also the CPU-only frame (its backbone, native SLIC, the host head) against
//! its backbone alone, timed in turns. At the batch sizes, two frames of one call through
//! the backbone as one batch against the same two in turn, per backend.

use std::sync::Arc;
use std::time::Instant;

use crate::autoencoder::Autoencoder;
use crate::backend::BackendKind;
use crate::cost::CostSettings;
use crate::engine::{BackboneSource, EngineConfig, Placement, StageTimes, Stepp, Want};
use crate::error::{Error, Result};
use crate::features::VitWeights;
use crate::features::ops::AttentionKernel;
use crate::features::preprocess::{RgbImage, normalize, resize_view};
use crate::gpu::{Gpu, Precision};
use crate::head::HeadPlacement;
use crate::nn::matmul::MatmulKernel;
use crate::segments::SlicParams;
use crate::segments::slic::SlicKernel;
use crate::tune::{Run, attention_gflops, interleaved_min_ms, matmul_gflops, slic_ms};
use crate::weights::seeded;

pub struct BenchOptions {
    pub backends: Vec<BackendKind>,
    pub sizes: Vec<usize>,
    pub precisions: Vec<Precision>,
    pub frames: usize,
    /// Per-kernel GPU timestamps of the wgpu backbone.
    pub profile: bool,
    /// The sizes (of `sizes`) at which two frames batched are timed against two in turn.
    pub batch_sizes: Vec<usize>,
}

fn min_median(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    (v[0], v[v.len() / 2])
}

/// (min, median) of one stage's times.
fn stat(times: &[StageTimes], f: fn(&StageTimes) -> f64) -> (f64, f64) {
    min_median(times.iter().map(f).collect())
}

/// Run the benchmark, printing as it goes; returns the JSON report. Backends are timed
/// interleaved, frame by frame, so drift in the machine's speed affects them alike.
pub fn run(
    gpu: Arc<Gpu>,
    weights: &Arc<VitWeights>,
    weights_label: &str,
    opts: &BenchOptions,
    shown: &mut dyn crate::progress::Report,
) -> Result<serde_json::Value> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    shown.line(&format!("adapter: {}", gpu.describe()));
    shown.line(&format!("weights: {weights_label}"));
    let coop = gpu.coop().map(|c| c.describe());
    shown.line(&format!(
        "cooperative matrices: {}",
        match &coop {
            Some(c) => format!(
                "{c} (the coop kernels, workgroups of {})",
                gpu.coop_invocations()
            ),
            None => gpu.coop_missing().unwrap_or_default(),
        }
    ));
    let ort_version = if opts.backends.contains(&BackendKind::Onnx) {
        let v = crate::onnx::runtime::version()?;
        shown.line(&format!(
            "onnx: ONNX Runtime {v} ({}), {threads} threads",
            crate::onnx::runtime::library_path()?.display()
        ));
        Some(v)
    } else {
        None
    };
    let (matmuls, attentions, best) = kernel_rows(&gpu, opts, shown)?;
    let slic = slic_rows(&gpu, &opts.sizes, shown)?;
    let ae = Autoencoder::seeded(&Autoencoder::PAPER_WIDTHS);
    let (cw, ch) = (1280, 720);
    let cam = RgbImage {
        width: cw,
        height: ch,
        data: (0..cw * ch * 3).map(|i| ((i * 7919) % 251) as u8).collect(),
    };
    let mut rows = vec![];
    let mut cpu_only = vec![];
    let mut batched = vec![];
    // the second camera of the batch rows: another image of the same size
    let cam2 = RgbImage {
        width: cw,
        height: ch,
        data: (0..cw * ch * 3)
            .map(|i| ((i * 104729) % 241) as u8)
            .collect(),
    };
    // every measured frame of every backend, size and precision (warm-ups not counted)
    let total =
        (opts.sizes.len() * opts.precisions.len() * opts.backends.len() * opts.frames.max(1))
            as u64;

    let mut done = 0u64;
    for &size in &opts.sizes {
        for &precision in &opts.precisions {
            let config = EngineConfig {
                size,
                precision,
                slic: SlicParams::default(),
                cost: CostSettings::for_model(None, None)?,
                placement: crate::engine::Placement::default(),
            };
            let mut engines = vec![];
            for &b in &opts.backends {
                let source = crate::engine::BackboneSource::of(b, weights);
                let e = Stepp::with_backend(gpu.clone(), source, &ae, config.clone())?;
                e.process(&cam, Want::COST)?; // warm-up: plans, pipelines, sessions
                engines.push((b, e, Vec::<StageTimes>::new()));
            }
            for _ in 0..opts.frames.max(1) {
                for (_, e, times) in engines.iter_mut() {
                    let out = e.process(&cam, Want::COST.with_times())?;
                    times.push(out.times.expect("asked for"));
                    done += 1;
                    shown.progress("bench: frames", done, Some(total));
                }
            }
            let gflop = weights.config.flops(size, size) / 1e9;
            let onnx_ms = engines
                .iter()
                .find(|(b, _, _)| *b == BackendKind::Onnx)
                .map(|(_, _, t)| stat(t, |t| t.backbone).0);
            let ctx = RowContext {
                size,
                precision,
                gflop,
                best,
                onnx_ms,
                profile: opts.profile,
            };
            for (b, e, times) in &engines {
                let mut row = report(*b, e, times, &ctx, shown)?;
                let (seq, piped) = throughput(e, &cam, opts.frames.max(2))?;
                shown.line(&format!(
                    "     frames/s: sequential {seq:.2}, two in flight {piped:.2} ({:.2}x)",
                    piped / seq
                ));
                row["frames_per_s_sequential"] = serde_json::json!(seq);
                row["frames_per_s_pipelined"] = serde_json::json!(piped);
                rows.push(row);
            }
            if opts.backends.contains(&BackendKind::Onnx) {
                let f = opts.frames;
                cpu_only.push(cpu_only_row(&gpu, weights, &ae, &config, &cam, f, shown)?);
            }
            if opts.batch_sizes.contains(&size) {
                for &b in &opts.backends {
                    let (two, f) = ([&cam, &cam2], opts.frames);
                    batched.push(batch_row(&gpu, (b, weights, &ae), &config, two, f, shown)?);
                }
            }
            // online adaptation's cost, on the first backend's engine
            if let Some((_, e, _)) = engines.first() {
                let r = adaptation_row(e, &ae, &cam, opts.frames.max(5), shown)?;
                if let Some(last) = rows.last_mut() {
                    last["adaptation"] = r;
                }
            }
        }
    }
    shown.finish("bench: frames");
    Ok(serde_json::json!({
        "adapter": gpu.info.name, "backend": format!("{:?}", gpu.info.backend),
        "driver": format!("{} {}", gpu.info.driver, gpu.info.driver_info),
        "onnxruntime": ort_version, "threads": threads, "camera": [cw, ch],
        "weights": weights_label, "coop_shape": coop, "matmul": matmuls, "best_matmul_gflops": best, "slic": slic, "attention": attentions,
        "results": rows, "cpu_only": cpu_only, "batched": batched,
    }))
}

/// The matmul of a ViT-S/14 MLP layer at the paper's 700 and attention there, per kernel
/// and precision: the figures each backend's rows are compared with (the best matmul).
fn kernel_rows(
    gpu: &Arc<Gpu>,
    opts: &BenchOptions,
    shown: &mut dyn crate::progress::Report,
) -> Result<(Vec<serde_json::Value>, Vec<serde_json::Value>, f64)> {
    let (m, n, k) = (2500, 1536, 384);
    let mut matmuls = vec![];
    let mut best = 0.0f64;
    for &p in &opts.precisions {
        let p = gpu.resolve_precision(p);
        // the cooperative-matrix kernel where the adapter has it (f16 storage)
        for kernel in MatmulKernel::candidates(gpu, p) {
            let g = matmul_gflops(gpu, kernel, p, m, n, k, 3)?;
            shown.line(&format!(
                "matmul {m}x{k}x{n} {:<8} {}: {g:7.1} GFLOP/s",
                kernel.name(),
                p.name()
            ));
            best = best.max(g);
            matmuls.push(
                serde_json::json!({"kernel": kernel.name(), "precision": p.name(), "gflops": g}),
            );
        }
    }
    // Attention at the paper's 700 (2501 tokens with the class token, 6 heads of 64).
    let mut attentions = vec![];
    for &p in &opts.precisions {
        let p = gpu.resolve_precision(p);
        for kernel in AttentionKernel::candidates(gpu, p) {
            let g = attention_gflops(
                gpu,
                kernel,
                MatmulKernel::for_adapter(gpu, p, Some(700))?,
                p,
                2501,
                384,
                // (4: single runs of split attention scatter on a shared CPU; the book's
                // Performance chapter has by how much)
                4,
            )?;
            shown.line(&format!(
                "attention 2501 tokens x 6 heads {:<5} {}: {g:7.1} GFLOP/s ({:.0}% of the best matmul)",
                kernel.name(),
                p.name(),
                100.0 * g / best
            ));
            attentions.push(serde_json::json!({
                "kernel": kernel.name(), "precision": p.name(), "gflops": g,
                "fraction_of_best_matmul": g / best,
            }));
        }
    }
    Ok((matmuls, attentions, best))
}

/// Frames per second over `n` frames: one by one (`process`), then two in flight
/// (`FrameStream`), back to back on the same engine and camera image.
fn throughput(e: &Stepp, cam: &RgbImage, n: usize) -> Result<(f64, f64)> {
    let t = Instant::now();
    for _ in 0..n {
        e.process(cam, Want::COST)?;
    }
    let seq = n as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut stream = e.stream(cam.width, cam.height)?;
    let mut done = 0;
    for _ in 0..n {
        done += stream.push(cam)?.is_some() as usize;
    }
    done += stream.finish()?.len();
    assert_eq!(done, n, "every streamed frame comes back");
    Ok((seq, n as f64 / t.elapsed().as_secs_f64()))
}

/// Two frames of one call (two cameras' images) through the backbone as one batch against
/// the same two in turn, on two engines alike but for `Placement::batch`, timed in turns (a
/// round: one call on each; minimum of the rounds); then the backbone alone likewise, on the
/// two frames' resized inputs: the WGSL plan of two images against two runs of the plan of
/// one, or ONNX Runtime's batch-of-two session against two runs of its single one.
fn batch_row(
    gpu: &Arc<Gpu>,
    (backend, weights, ae): (BackendKind, &Arc<VitWeights>, &Autoencoder),
    config: &EngineConfig,
    cams: [&RgbImage; 2],
    frames: usize,
    shown: &mut dyn crate::progress::Report,
) -> Result<serde_json::Value> {
    let engine = |batch| {
        let mut config = config.clone();
        config.placement.batch = Some(batch);
        let source = BackboneSource::of(backend, weights);
        Stepp::with_backend(gpu.clone(), source, ae, config)
    };
    let (batched, in_turn) = (engine(true)?, engine(false)?);
    let rounds = frames.max(3);
    let whole = interleaved_min_ms(
        rounds,
        &mut [
            Box::new(|| batched.process(&cams, Want::COST).map(|_| ())) as Run,
            Box::new(|| in_turn.process(&cams, Want::COST).map(|_| ())),
        ],
    )?;
    let s = config.size;
    let inputs: Vec<Vec<f32>> = cams
        .iter()
        .map(|c| normalize(&resize_view(c.view(), s, s)))
        .collect();
    let (a, b) = (&inputs[0][..], &inputs[1][..]);
    let backbone = match (batched.wgsl_backbone(), batched.host_backbone()) {
        (Some(bb), _) => interleaved_min_ms(
            rounds,
            &mut [
                Box::new(|| bb.features_batch(&[a, b], s, s).map(|_| ())) as Run,
                Box::new(|| {
                    bb.features(a, s, s)?;
                    bb.features(b, s, s).map(|_| ())
                }),
            ],
        )?,
        (None, Some(host)) => {
            let (two, one) = (host.session_batch(s, s, 2)?, host.session_batch(s, s, 1)?);
            match (two, one) {
                (Some(two), Some(one)) => interleaved_min_ms(
                    rounds,
                    &mut [
                        Box::new(|| two.features_batch(&[a, b]).map(|_| ())) as Run,
                        Box::new(|| {
                            one.features(a)?;
                            one.features(b).map(|_| ())
                        }),
                    ],
                )?,
                // the CPU reference runs batches in turn: nothing to compare
                _ => vec![f64::NAN, f64::NAN],
            }
        }
        (None, None) => unreachable!("an engine has a backbone"),
    };
    let precision = batched.precision().name();
    shown.line(&format!(
        "batch of 2 {} {s}x{s} {precision} ({rounds} rounds in turns): two frames batched min {:.1} ms, in turn {:.1} ms ({:.2}x); the backbone alone batched {:.1} ms, in turn {:.1} ms ({:.2}x)",
        backend.name(),
        whole[0],
        whole[1],
        whole[1] / whole[0],
        backbone[0],
        backbone[1],
        backbone[1] / backbone[0],
    ));
    Ok(serde_json::json!({
        "backend": backend.name(), "size": s, "precision": precision, "rounds": rounds,
        "frames_batched_min_ms": whole[0], "frames_in_turn_min_ms": whole[1],
        "frames_speedup": whole[1] / whole[0],
        "backbone_batched_min_ms": backbone[0], "backbone_in_turn_min_ms": backbone[1],
        "backbone_speedup": backbone[1] / backbone[0],
    }))
}

/// The CPU-only frame (ONNX Runtime's backbone, native SLIC and the host head: nothing on
/// the GPU) against ONNX Runtime's backbone alone, on the same session, and the same frame
/// with the GPU head (the placement before the host head), each engine timed in turns with
/// the backbone: a round is one wall-clock `process` and one backbone run on the frame's
/// resized input.
fn cpu_only_row(
    gpu: &Arc<Gpu>,
    weights: &Arc<VitWeights>,
    ae: &Autoencoder,
    config: &EngineConfig,
    cam: &RgbImage,
    frames: usize,
    shown: &mut dyn crate::progress::Report,
) -> Result<serde_json::Value> {
    let engine = |head| {
        let mut config = config.clone();
        config.placement = Placement {
            gpu_preprocessing: false,
            slic: Some(SlicKernel::Native),
            head: Some(head),
            batch: None,
        };
        let source = BackboneSource::of(BackendKind::Onnx, weights);
        Stepp::with_backend(gpu.clone(), source, ae, config)
    };
    let (host, on_gpu) = (engine(HeadPlacement::Host)?, engine(HeadPlacement::Gpu)?);
    let s = config.size;
    let session = host
        .host_backbone()
        .map(|h| h.session(s, s))
        .transpose()?
        .flatten()
        .ok_or_else(|| Error::Config("the CPU-only frame needs ONNX Runtime's session".into()))?;
    let input = normalize(&resize_view(cam.view(), s, s));
    let rounds = frames.max(3);
    // Each engine in turns with the backbone alone, one pair at a time: in one rotation of
    // all three, the frame after the lavapipe-head engine's ran slower than the same
    // engine's frames in the onnx rows above (the figure: the book's Performance chapter).
    let pair = |engine: &Stepp| -> Result<(f64, f64)> {
        let mut runs: Vec<Run> = vec![
            Box::new(|| engine.process(cam, Want::COST).map(|_| ())),
            Box::new(|| session.features(&input).map(|_| ())),
        ];
        let ms = interleaved_min_ms(rounds, &mut runs)?;
        Ok((ms[0], ms[1]))
    };
    let (frame, backbone) = pair(&host)?;
    let (gpu_head, gpu_head_backbone) = pair(&on_gpu)?;
    let times: Vec<StageTimes> = (0..rounds)
        .map(|_| {
            host.process(cam, Want::COST.with_times())
                .map(|o| o.times.expect("asked for"))
        })
        .collect::<Result<_>>()?;
    let med = |f: fn(&StageTimes) -> f64| stat(&times, f).1;
    let precision = config.precision.name();
    shown.line(&format!(
        "cpu-only {s}x{s} {precision} (onnx backbone, native SLIC, host head; {rounds} rounds in turns): frame min {frame:.1} ms = {:.3}x the onnx backbone alone (min {backbone:.1} ms); with the head on {}: {gpu_head:.1} ms = {:.3}x (backbone min {gpu_head_backbone:.1} ms)",
        frame / backbone,
        gpu.info.name,
        gpu_head / gpu_head_backbone,
    ));
    shown.line(&format!(
        "     cpu-only stages (median ms): preprocess {:.1}, backbone {:.1}, SLIC {:.1}, pooling+autoencoder+cost {:.1}, readback {:.1}",
        med(|t| t.preprocess),
        med(|t| t.backbone),
        med(|t| t.slic),
        med(|t| t.head),
        med(|t| t.readback),
    ));
    Ok(serde_json::json!({
        "size": s, "precision": precision, "rounds": rounds,
        "frame_min_ms": frame, "onnx_backbone_min_ms": backbone, "frame_vs_onnx_backbone": frame / backbone,
        "gpu_head_frame_min_ms": gpu_head, "gpu_head_onnx_backbone_min_ms": gpu_head_backbone,
        "gpu_head_frame_vs_onnx_backbone": gpu_head / gpu_head_backbone,
        "stages_median_ms": {"preprocess": med(|t| t.preprocess), "backbone": med(|t| t.backbone),
            "slic": med(|t| t.slic), "pooling_autoencoder_cost": med(|t| t.head), "readback": med(|t| t.readback)},
    }))
}

/// Frame latency with online adaptation on against off, interleaved frame by frame on one
/// engine: off is `process`; on is what `Pipeline` does while adapting (the newest model
/// installed between frames, the features read back, the frame's superpixels kept for its
/// footprint and rows added) with the trainer thread stepping at 100 steps/s (2.5x the
/// default live pace) and a model every second, so that handovers happen within the run. The
/// camera walks 0.5 m a frame, so rows appear after the 10-frame horizon.
fn adaptation_row(
    e: &Stepp,
    ae: &Autoencoder,
    cam: &RgbImage,
    frames: usize,
    shown: &mut dyn crate::progress::Report,
) -> Result<serde_json::Value> {
    use crate::data::geometry::{Camera, Distortion, Rigid};
    use crate::robot::adapt::{AdaptConfig, Adaptation, Pace};
    let camera = Camera {
        fx: 600.0,
        fy: 600.0,
        cx: cam.width as f64 / 2.0,
        cy: cam.height as f64 / 2.0,
        width: cam.width as u32,
        height: cam.height as u32,
        model: Distortion::None,
        d: vec![],
    };
    let cfg = AdaptConfig {
        path: crate::data::path::PathConfig {
            horizon: crate::data::path::Horizon::Frames(10),
            camera_height: 1.0,
            ..Default::default()
        },
        frame_stride: 1,
        min_rows: 1,
        pace: Pace::Wall {
            steps_per_s: 100.0,
            update_s: 1.0,
        },
        ..Default::default()
    };
    let a = Adaptation::new(cfg, camera, ae, false, serde_json::json!({}))?;
    // optical z along x, x right (-y), y down (-z)
    let look = glam::DQuat::from_mat3(&glam::DMat3::from_cols(
        glam::DVec3::new(0.0, -1.0, 0.0),
        glam::DVec3::new(0.0, 0.0, -1.0),
        glam::DVec3::new(1.0, 0.0, 0.0),
    ));
    let (mut off, mut on) = (vec![], vec![]);
    // the horizon's frames first, so that the timed ones add rows and train
    for i in 0..(frames + 10) as u64 {
        let t = Instant::now();
        e.process(cam, Want::COST)?;
        let off_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        if let Some(m) = a.take_handover() {
            let v = e.set_model(&m);
            a.installed(m, v);
        }
        let seg = e
            .process(cam, Want::COST.with_features())?
            .features
            .expect("asked for");
        let pose = Rigid {
            rotation: look,
            translation: glam::DVec3::new(0.5 * i as f64, 0.0, 1.0),
        };
        a.observe(0, 1_000_000_000 + i * 100_000_000, &pose, seg);
        let on_ms = t.elapsed().as_secs_f64() * 1e3;
        if i >= 10 {
            off.push(off_ms);
            on.push(on_ms);
        }
    }
    let st = a.status();
    let q = |v: &[f64], p| crate::robot::pipeline::percentile(v, p).unwrap_or(0.0);
    let (off50, off95, on50, on95) = (q(&off, 0.5), q(&off, 0.95), q(&on, 0.5), q(&on, 0.95));
    shown.line(&format!(
        "     adaptation on vs off ({} frames, interleaved): p50 {on50:.1} vs {off50:.1} ms ({:.2}x), p95 {on95:.1} vs {off95:.1} ms ({:.2}x); {} steps, {} models, {} rows",
        off.len(),
        on50 / off50,
        on95 / off95,
        st.steps,
        st.updates,
        st.rows_added
    ));
    Ok(serde_json::json!({
        "frames": off.len(), "off_p50_ms": off50, "off_p95_ms": off95, "on_p50_ms": on50,
        "on_p95_ms": on95, "p95_ratio": on95 / off95, "steps": st.steps, "models": st.updates,
        "rows": st.rows_added,
    }))
}

/// SLIC alone at each size with every kernel.
fn slic_rows(
    gpu: &Arc<Gpu>,
    sizes: &[usize],
    shown: &mut dyn crate::progress::Report,
) -> Result<Vec<serde_json::Value>> {
    let mut rows = vec![];
    for &size in sizes {
        let mut parts = vec![];
        for kernel in SlicKernel::ALL {
            let min = slic_ms(gpu, kernel, size)?;
            parts.push(format!("{} {min:.1} ms", kernel.name()));
            rows.push(serde_json::json!({"size": size, "kernel": kernel.name(), "min_ms": min}));
        }
        shown.line(&format!(
            "slic {size}x{size} (400 superpixels): {}",
            parts.join(", ")
        ));
    }
    Ok(rows)
}

/// What one engine's row is reported against.
struct RowContext {
    size: usize,
    precision: Precision,
    gflop: f64,
    /// The best matmul GFLOP/s of the run.
    best: f64,
    /// ONNX Runtime's backbone ms, when it ran.
    onnx_ms: Option<f64>,
    profile: bool,
}

/// Print one engine's backbone and frame times, stages and kernels; return its JSON row.
fn report(
    b: BackendKind,
    e: &Stepp,
    times: &[StageTimes],
    ctx: &RowContext,
    shown: &mut dyn crate::progress::Report,
) -> Result<serde_json::Value> {
    let RowContext {
        size,
        precision,
        gflop,
        best,
        onnx_ms,
        ..
    } = *ctx;
    let (bb_min, bb_med) = stat(times, |t| t.backbone);
    let frame = |t: &StageTimes| t.preprocess + t.backbone + t.slic + t.head + t.readback;
    let (fr_min, fr_med) = min_median(times.iter().map(frame).collect());
    let rate = gflop / (bb_min / 1e3);
    let prec = match b {
        BackendKind::Wgpu => e.precision().name(),
        _ => precision.name(),
    };
    let vs_onnx = onnx_ms.map(|o| o / bb_min);
    shown.line(&format!(
        "{:<4} {size}x{size} {prec}: backbone min {bb_min:8.1} ms (median {bb_med:8.1}), {rate:6.1} GFLOP/s; frame min {fr_min:8.1} ms (median {fr_med:8.1}){}{}",
        b.name(),
        vs_onnx
            .map(|r| format!("; {r:.2}x the speed of onnx"))
            .unwrap_or_default(),
        match (&b, e.wgsl_backbone()) {
            (BackendKind::Wgpu, Some(bb)) => format!(
                "; {:.0}% of the best matmul (kernels: matmul {}, attention {})",
                100.0 * rate / best,
                bb.matmul.name(),
                bb.attention.name()
            ),
            (BackendKind::Onnx, _) => onnx_provider(e, size)
                .map(|p| format!("; {p} provider"))
                .unwrap_or_default(),
            _ => String::new(),
        }
    ));
    if let Some(o) = onnx_ms {
        shown.line(&format!(
            "     whole frame = {:.2}x the onnx backbone alone (min {fr_min:.1} / {o:.1} ms)",
            fr_min / o
        ));
    }
    let med = |f: fn(&StageTimes) -> f64| stat(times, f).1;
    let rest = med(|t| t.slic) + med(|t| t.head) + med(|t| t.readback);
    shown.line(&format!(
        "     stages (median ms): preprocess {:.1}, backbone {:.1}, SLIC {:.1}, pooling+autoencoder+cost {:.1}, readback {:.1}; after the backbone: {:.1}% of the frame",
        med(|t| t.preprocess),
        bb_med,
        med(|t| t.slic),
        med(|t| t.head),
        med(|t| t.readback),
        100.0 * rest / fr_med
    ));
    let mut row = serde_json::json!({
        "backend": b.name(), "size": size, "precision": prec, "gflop": gflop,
        "backbone_min_ms": bb_min, "backbone_median_ms": bb_med, "backbone_gflops": rate,
        "frame_min_ms": fr_min, "frame_median_ms": fr_med, "speed_vs_onnx": vs_onnx,
        "frame_vs_onnx_backbone": onnx_ms.map(|o| fr_min / o),
        "stages_median_ms": {"preprocess": med(|t| t.preprocess), "backbone": bb_med, "slic": med(|t| t.slic),
            "pooling_autoencoder_cost": med(|t| t.head), "readback": med(|t| t.readback)},
    });
    if b == BackendKind::Onnx {
        row["provider"] = serde_json::json!(onnx_provider(e, size));
    }
    if let Some(bb) = e.wgsl_backbone() {
        row["fraction_of_best_matmul"] = serde_json::json!(rate / best);
        row["matmul_kernel"] = serde_json::json!(bb.matmul.name());
        row["attention_kernel"] = serde_json::json!(bb.attention.name());
        if ctx.profile {
            let img = seeded::image_input(size, size, 1);
            if let Some(times) = bb.profile(&img, size, size)? {
                let mut by: Vec<(&str, f64)> = vec![];
                for (label, ms) in times {
                    match by.iter_mut().find(|(l, _)| *l == label) {
                        Some(x) => x.1 += ms,
                        None => by.push((label, ms)),
                    }
                }
                let total: f64 = by.iter().map(|(_, t)| t).sum();
                let parts: Vec<String> = by
                    .iter()
                    .map(|(l, t)| format!("{l} {:.0}%", 100.0 * t / total))
                    .collect();
                shown.line(&format!(
                    "     GPU time by kernel ({total:.1} ms): {}",
                    parts.join(", ")
                ));
                row["kernels_ms"] = serde_json::json!(
                    by.iter()
                        .map(|(l, t)| (l.to_string(), *t))
                        .collect::<std::collections::BTreeMap<_, _>>()
                );
            }
        }
    }
    Ok(row)
}

/// The ONNX Runtime execution provider an engine's onnx backbone runs on.
fn onnx_provider(e: &Stepp, size: usize) -> Option<String> {
    e.host_backbone()?
        .session(size, size)
        .ok()?
        .map(|s| s.provider.clone())
}
