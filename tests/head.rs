//! The STEPP head: the authors' autoencoders against PyTorch, the project checkpoint
//! format, pooling / cost / painting kernels against their CPU twins, the host head (CPU
//! adapters') against both, and the whole per-frame engine against a CPU pipeline in every
//! placement of the stages.

mod common;

use std::path::PathBuf;
use std::sync::Arc;

use common::*;
use stepp::autoencoder::gpu::GpuAutoencoder;
use stepp::autoencoder::native::NativeAutoencoder;
use stepp::autoencoder::{Autoencoder, ErrorStats};
use stepp::cost::gpu::{CostInputs, cost_pass};
use stepp::cost::{self, CostSettings, Normalize};
use stepp::engine::{CostFrame, EngineConfig, SegmentDetails, SegmentFeatures, Stepp, Want};
use stepp::features::cpu as vit_cpu;
use stepp::features::preprocess::{RgbImage, normalize, resize_linear};
use stepp::features::vit::VitWeights;
use stepp::gpu::Precision;
use stepp::head::HeadPlacement;
use stepp::npy;
use stepp::segments::pooling::{self, pooling_pass};
use stepp::segments::{SlicParams, cpu as slic_cpu};

/// The engine's cost image of one frame.
fn cost_of(e: &Stepp, img: &RgbImage) -> CostFrame {
    e.process(img, Want::COST).unwrap().cost.unwrap()
}

/// One frame's cost image and segments, from one call.
fn with_segments(e: &Stepp, img: &RgbImage) -> (CostFrame, SegmentDetails) {
    let out = e.process(img, Want::COST.with_segments()).unwrap();
    (out.cost.unwrap(), out.segments.unwrap())
}

/// One frame's superpixels and pooled features alone.
fn features_of(e: &Stepp, img: &RgbImage) -> SegmentFeatures {
    e.process(img, Want::FEATURES).unwrap().features.unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepp-head-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn authors_checkpoints_match_pytorch_on_cpu_and_gpu() {
    let Some(ckpts) = upstream_checkpoints() else {
        return;
    };
    let (_, x) = npy::read_f32(&fixture("autoencoder/features.npy")).unwrap();
    let gpu = gpu();
    for p in ckpts {
        let ae = Autoencoder::load(&p).unwrap();
        assert_eq!(ae.architecture(), "384-256-128-64-32-64-128-256-384");
        let stem = p.file_stem().unwrap().to_string_lossy();
        let (_, want) = npy::read_f32(&fixture(&format!("autoencoder/errors_{stem}.npy"))).unwrap();
        let cpu = ae.reconstruction_error_cpu(&x, 64);
        for (i, (c, w)) in cpu.iter().zip(&want).enumerate() {
            assert!(
                (c - w).abs() <= 1e-5 * w.abs(),
                "{stem} row {i}: cpu {c} torch {w}"
            );
        }
        // the host head's autoencoder, on two threads (32 rows each)
        let host = NativeAutoencoder::with_threads(&ae, 2)
            .reconstruction_errors(&x, 64)
            .unwrap();
        for (i, (c, w)) in host.iter().zip(&want).enumerate() {
            assert!(
                (c - w).abs() <= 1e-5 * w.abs(),
                "{stem} row {i}: host {c} torch {w}"
            );
        }
        if let Some(gpu) = &gpu {
            let g = GpuAutoencoder::new(gpu.clone(), &ae)
                .unwrap()
                .reconstruction_errors(&x, 64)
                .unwrap();
            for (i, (c, w)) in g.iter().zip(&want).enumerate() {
                assert!(
                    (c - w).abs() <= 1e-5 * w.abs(),
                    "{stem} row {i}: gpu {c} torch {w}"
                );
            }
        }
    }
}

#[test]
fn project_checkpoint_round_trips_with_its_metadata() {
    let mut ae = Autoencoder::seeded(&[64, 32, 16, 32, 64]);
    ae.stats = Some(ErrorStats {
        mean: 0.5,
        std: 0.1,
        p50: 0.45,
        p95: 0.7,
        count: 1234,
        rule: stepp::autoencoder::Calibration::P95,
    });
    ae.extractor =
        Some(serde_json::json!({"backbone": "dinov2_vits14", "size": 700, "precision": "f16"}));
    let p = scratch("model.safetensors");
    ae.save(&p).unwrap();
    let back = Autoencoder::load(&p).unwrap();
    assert_eq!(back.architecture(), "64-32-16-32-64");
    assert_eq!(back.stats, ae.stats);
    assert_eq!(back.extractor, ae.extractor);
    assert_eq!(back.layers[2].weight, ae.layers[2].weight);
}

#[test]
fn altered_known_checkpoint_fails_its_checksum() {
    let Some(src) = upstream_checkpoints().and_then(|v| v.into_iter().next()) else {
        return;
    };
    let mut bytes = std::fs::read(&src).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    let p = scratch(src.file_name().unwrap().to_str().unwrap());
    std::fs::write(&p, &bytes).unwrap();
    let err = Autoencoder::load(&p).unwrap_err().to_string();
    assert!(err.contains("sha256") && err.contains("corrupt"), "{err}");
}

#[test]
fn autoencoder_of_the_wrong_width_is_refused() {
    let Some(gpu) = gpu() else { return };
    let vit = VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    let ae = Autoencoder::seeded(&[384, 32, 384]);
    let config = EngineConfig {
        size: 112,
        precision: Precision::F32,
        slic: SlicParams::default(),
        cost: CostSettings::for_model(None, None).unwrap(),
        placement: stepp::engine::Placement::default(),
    };
    let err = Stepp::new(gpu, &vit, &ae, config)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("384-dim") && err.contains("64-dim"), "{err}");
    let err = CostSettings::for_model(None, Some(Normalize::Calibrated))
        .unwrap_err()
        .to_string();
    assert!(err.contains("statistics"), "{err}");
}

/// The host head's autoencoder against the twin (f64 error sums) and the GPU (f32): the
/// paper's widths and odd ones (padded to 16 on the host), row counts that leave partial
/// tiles of 4 and bands over threads, one to three threads. f32 products in another order
/// than the twin's move an error by ~1e-7 of its size; 1e-5 of the largest error is the
/// bound (the authors' checkpoints against PyTorch use the same).
#[test]
fn host_autoencoder_matches_the_twin_and_the_gpu() {
    let gpu = gpu();
    for widths in [&Autoencoder::PAPER_WIDTHS[..], &[50, 37, 9, 37, 50][..]] {
        let ae = Autoencoder::seeded(widths);
        let dim = widths[0];
        let rows = 203;
        let x = random(rows * dim, 21, 1.0);
        let twin = ae.reconstruction_error_cpu(&x, rows);
        let on_gpu = gpu.as_ref().map(|g| {
            GpuAutoencoder::new(g.clone(), &ae)
                .unwrap()
                .reconstruction_errors(&x, rows)
                .unwrap()
        });
        let zero_twin = ae.reconstruction_error_cpu(&vec![0.0; dim], 1)[0];
        for threads in [1, 2, 3] {
            let host = NativeAutoencoder::with_threads(&ae, threads);
            let label = format!("{widths:?} on {threads} threads");
            for n in [1, 6, rows] {
                let got = host.reconstruction_errors(&x[..n * dim], n).unwrap();
                assert_close_f32(&format!("{label}, {n} rows"), &got, &twin[..n], 1e-5);
                if let Some(g) = &on_gpu {
                    assert_close_f32(&format!("{label}, {n} rows vs GPU"), &got, &g[..n], 1e-5);
                }
            }
            let z = host.zero_error();
            assert!(
                (z - zero_twin).abs() <= 1e-5 * zero_twin.abs(),
                "{label}: zero row {z} vs {zero_twin}"
            );
        }
        let err = NativeAutoencoder::new(&ae)
            .reconstruction_errors(&x[..dim + 1], 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("expected 1 x"), "{err}");
    }
}

#[test]
fn pooling_matches_cpu_with_native_and_cas_atomics_and_absent_segments() {
    let Some(gpu) = gpu() else { return };
    // 70x56 labels over a 5x4 grid: stripes 3 px wide vanish between sampled rows.
    let (w, h, gw, gh, dim) = (70, 56, 5, 4, 48);
    let labels: Vec<u32> = (0..w * h).map(|i| ((i / w) / 3) as u32).collect();
    let capacity = 20;
    let feats = random(gw * gh * dim, 3, 2.0);
    let (want_means, want_counts) = pooling::segment_means(
        &pooling::Labels {
            segments: &labels,
            w,
            h,
        },
        &pooling::FeatureGrid {
            features: &feats,
            gw,
            gh,
            dim,
        },
        capacity,
    );
    assert!(want_counts.contains(&0), "the test needs absent segments");
    // The host head's pooling (f32 sums in cell order) against the twin (f64): the same
    // counts, means within f32 rounding of sums of at most 20 values.
    let mut host = pooling::Pooled::default();
    for _ in 0..2 {
        // twice into the same buffers: a second frame must not see the first's sums
        host.pool(
            &pooling::Labels {
                segments: &labels,
                w,
                h,
            },
            &pooling::FeatureGrid {
                features: &feats,
                gw,
                gh,
                dim,
            },
            capacity,
        );
        assert_eq!(host.counts, want_counts, "host pooling: cell counts");
        let present: Vec<u32> = (0..capacity as u32)
            .filter(|&s| want_counts[s as usize] > 0)
            .collect();
        assert_eq!(host.present, present);
        assert_close_f32("host pooling", &host.all_means(dim), &want_means, 1e-6);
    }
    let gl = gpu.upload("labels", &labels);
    let gf = gpu.upload("features", &feats);
    let mut shaders = vec!["pooling"];
    if gpu.features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC) {
        shaders.push("pooling_native");
    } else {
        // the compare-and-swap kernel still runs; the native float atomics cannot here
        skip(
            Need::Gpu,
            "the adapter has no SHADER_FLOAT32_ATOMIC for pooling_native",
        );
    }
    for shader in shaders {
        let count = gpu.upload("segment count", &[capacity as u32]);
        let pass = pooling_pass(
            &gpu,
            shader,
            &pooling::PoolingInputs {
                segments: &gl,
                label_size: (w, h),
                features: &gf,
                grid: (gw, gh),
                dim,
                seg_count: (&count, 0),
            },
            capacity,
        )
        .unwrap();
        gpu.run("pooling test", &pass.steps).unwrap();
        let means = gpu
            .read_elems(&pass.means, capacity * dim, stepp::gpu::Elem::F32)
            .unwrap();
        let counts = gpu
            .read::<u32>(&pass.counts, (capacity * 4) as u64)
            .unwrap();
        assert_eq!(counts, want_counts, "{shader}: cell counts");
        assert!(
            means.iter().all(|v| v.is_finite()),
            "{shader}: NaN in means"
        );
        assert_close_f32(shader, &means, &want_means, 1e-5);
    }
}

#[test]
fn cost_normalisation_and_painting_match_cpu() {
    let Some(gpu) = gpu() else { return };
    let (w, h, dim, capacity) = (40, 30, 16, 12);
    let labels: Vec<u32> = (0..w * h)
        .map(|i| (((i % w) / 10) + 4 * ((i / w) / 10)) as u32)
        .collect();
    let n = 12u32;
    let means = random(capacity * dim, 5, 1.0);
    let recon = random(capacity * dim, 6, 3.0);
    let mut counts: Vec<u32> = (0..capacity as u32).map(|i| i % 4).collect();
    counts[1] = 0;
    let errors: Vec<f32> = (0..capacity)
        .map(|s| {
            (0..dim)
                .map(|d| (means[s * dim + d] - recon[s * dim + d]).powi(2))
                .sum::<f32>()
                / dim as f32
        })
        .collect();
    let stats = ErrorStats {
        mean: 2.0,
        std: 0.5,
        p50: 2.0,
        p95: 3.0,
        count: 10,
        rule: stepp::autoencoder::Calibration::MeanThreeStd,
    };
    let (gm, gr, gc, gs) = (
        gpu.upload("m", &means),
        gpu.upload("r", &recon),
        gpu.upload("c", &counts),
        gpu.upload("s", &labels),
    );
    let gn = gpu.upload("n", &[7u32, n]);
    // The autoencoder's reconstruction-error kernel against its twin, then the cost kernels
    // on its output.
    let gerr = gpu.storage_buffer("errors", (capacity * 4) as u64);
    let step = stepp::autoencoder::gpu::reconstruction_error_step(
        &gpu,
        (dim, capacity),
        &gm,
        &gr,
        (&gn, 1),
        &gerr,
    )
    .unwrap();
    gpu.run("reconstruction error test", &[step]).unwrap();
    let got_err = gpu.read::<f32>(&gerr, (capacity * 4) as u64).unwrap();
    // rows past the frame's count (n of capacity) are not computed
    assert_close_f32(
        "errors",
        &got_err[..n as usize],
        &errors[..n as usize],
        1e-5,
    );
    // Calibrated twice: the p95 rule and the older mean+3std one (old checkpoints keep it).
    let p95 = ErrorStats {
        rule: stepp::autoencoder::Calibration::P95,
        ..stats.clone()
    };
    for (mode, stats) in [
        (Normalize::Paper, &stats),
        (Normalize::Upstream, &stats),
        (Normalize::Calibrated, &stats),
        (Normalize::Calibrated, &p95),
    ] {
        for bilinear in [false, true] {
            let mut settings = CostSettings::for_model(Some(stats.clone()), Some(mode)).unwrap();
            settings.bilinear = bilinear;
            let want_seg = cost::segment_costs(&errors, &counts, &settings);
            let inputs = CostInputs {
                errors: &gerr,
                counts: &gc,
                seg_count: &gn,
                count_index: 1,
                segments: &gs,
                label_size: (w, h),
                capacity,
            };
            // Up in x and down in y, then a camera's 1280x720 (several threads on the host,
            // and rows that reuse the row above or its bilinear source rows).
            let mut got_seg = vec![];
            for (ow, oh) in [(57, 23), (1280, 720)] {
                let label = format!("{mode:?} bilinear={bilinear} {ow}x{oh}");
                let want_img = cost::paint(&labels, w, h, &want_seg, ow, oh, bilinear);
                let pass = cost_pass(&gpu, &settings, &inputs, (ow, oh)).unwrap();
                gpu.run("cost test", &pass.steps).unwrap();
                got_seg = gpu
                    .read::<f32>(&pass.seg_cost, (capacity * 4) as u64)
                    .unwrap();
                let got_img = gpu
                    .read::<f32>(&pass.cost_image, (ow * oh * 4) as u64)
                    .unwrap();
                for (i, (g, w)) in got_seg.iter().zip(&want_seg).enumerate() {
                    assert!((g - w).abs() < 1e-5, "{label} segment {i}: {g} vs {w}");
                }
                for (i, (g, w)) in got_img.iter().zip(&want_img).enumerate() {
                    assert!((g - w).abs() < 1e-5, "{label} pixel {i}: {g} vs {w}");
                }
                // The host head's painting: the twin's arithmetic in the twin's order, so the
                // same values bit for bit, on one thread or several, into a reused buffer.
                let mut scratch = cost::native::PaintScratch::default();
                let mut host = vec![f32::NAN; ow * oh];
                for threads in [1, 3] {
                    let src = cost::native::CostLabels {
                        segments: &labels,
                        w,
                        h,
                        seg_cost: &want_seg,
                        fallback: settings.absent_cost,
                    };
                    cost::native::paint_into(
                        &src,
                        &mut host,
                        (ow, oh),
                        bilinear,
                        threads,
                        &mut scratch,
                    );
                    if let Some(i) = (0..host.len()).find(|&i| host[i] != want_img[i]) {
                        panic!(
                            "{label}, host painting on {threads} threads: pixel {i} is {} , the twin's {}",
                            host[i], want_img[i]
                        );
                    }
                }
            }
            if mode == Normalize::Upstream {
                assert!(got_seg.iter().all(|&c| (0.0..=0.2).contains(&c)));
            } else {
                assert_eq!(got_seg[1], 1.0, "absent segment costs the absent cost");
            }
        }
    }
}

/// The whole frame on the CPU, twin by twin.
fn cpu_frame(vit: &VitWeights, ae: &Autoencoder, cfg: &EngineConfig, img: &RgbImage) -> Vec<f32> {
    let s = cfg.size;
    let small = resize_linear(img, s, s);
    let feats = vit_cpu::forward(vit, &normalize(&small), s, s);
    let (labels, n) = slic_cpu::slic(&small.data, s, s, &cfg.slic);
    let dim = vit.config.embed_dim;
    let (means, counts) = pooling::segment_means(
        &pooling::Labels {
            segments: &labels,
            w: s,
            h: s,
        },
        &pooling::FeatureGrid {
            features: &feats,
            gw: s / 14,
            gh: s / 14,
            dim,
        },
        n as usize,
    );
    let errors = ae.reconstruction_error_cpu(&means, n as usize);
    let seg = cost::segment_costs(&errors, &counts, &cfg.cost);
    cost::paint(
        &labels,
        s,
        s,
        &seg,
        img.width,
        img.height,
        cfg.cost.bilinear,
    )
}

#[test]
fn engine_matches_the_cpu_pipeline_and_reuses_its_buffers() {
    if gpu().is_none() {
        return;
    }
    let gpu = Arc::new(stepp::gpu::Gpu::new(Default::default()).unwrap());
    let vit = VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap();
    let ae = Autoencoder::seeded(&[64, 32, 8, 32, 64]);
    let cfg = EngineConfig {
        size: 112,
        precision: Precision::F32,
        slic: SlicParams {
            segments: 30,
            ..Default::default()
        },
        cost: CostSettings::for_model(None, Some(Normalize::Paper)).unwrap(),
        placement: Default::default(),
    };
    // Every placement of the stages: resize on the GPU from RGB8 with either GPU SLIC
    // kernel; on the host with GPU SLIC; on the host with native SLIC; each with the head on
    // the GPU, and the head on the host (the CPU adapters' default, with native SLIC) after
    // GPU preprocessing and SLIC (features and labels read back) and after native SLIC.
    use stepp::segments::slic::SlicKernel;
    let (on_gpu, on_host) = (HeadPlacement::Gpu, HeadPlacement::Host);
    let mut first: Option<(Vec<f32>, stepp::engine::SegmentDetails)> = None;
    for (gpu_preprocessing, kernel, head) in [
        (true, SlicKernel::Window, on_gpu),
        (true, SlicKernel::Gather, on_gpu),
        (false, SlicKernel::Window, on_gpu),
        (false, SlicKernel::Native, on_gpu),
        (true, SlicKernel::Gather, on_host),
        (false, SlicKernel::Native, on_host),
    ] {
        let mut cfg = cfg.clone();
        // (batching forced, to check batched frames against frames alone in each placement)
        cfg.placement = stepp::Placement {
            gpu_preprocessing,
            slic: Some(kernel),
            head: Some(head),
            batch: Some(true),
        };
        let engine = Stepp::new(gpu.clone(), &vit, &ae, cfg.clone()).unwrap();
        assert_eq!(engine.runs_native_slic(), kernel == SlicKernel::Native);
        assert_eq!(engine.head_placement(), head);
        if kernel != SlicKernel::Native {
            assert_eq!(engine.slic_kernel(), kernel);
        }
        let label = format!(
            "gpu preprocessing {gpu_preprocessing}, SLIC {}, head {}",
            kernel.name(),
            head.name()
        );
        let got = engine_matches_the_cpu_pipeline(&gpu, &engine, &vit, &ae, &cfg, &label);
        assert_eq!(
            engine.preprocesses_on_gpu(150, 90).unwrap(),
            gpu_preprocessing,
            "{label}"
        );
        // Placements against one another: the same features and labels, so only the order of
        // f32 sums differs (pooling's atomics, the host autoencoder's tiles).
        match &first {
            None => first = Some(got),
            Some((cost, details)) => {
                let (worst, at) = worst_diff(&got.0, cost);
                eprintln!("{label}: worst cost difference to the first placement {worst:.2e}");
                assert!(worst <= 1e-5, "{label}: pixel {at} differs by {worst}");
                assert!(got.1.labels == details.labels && got.1.cells == details.cells);
                assert_close_f32(&label, &got.1.errors, &details.errors, 1e-5);
            }
        }
    }
}

/// Frames of one call batched through the backbone (the engine batches:
/// `Placement::batch`) give each frame's results alone: costs, segments and features, to
/// f32 rounding (pooling's atomics may sum in another order); the stage times say the
/// frames were batched.
fn frames_batched_are_frames_alone(engine: &Stepp, frames: [&RgbImage; 2], label: &str) {
    let want = Want::COST.with_segments().with_features();
    let batched = engine.process(&frames, want.with_times()).unwrap();
    assert_eq!(batched.len(), 2);
    for (i, (b, img)) in batched.iter().zip(frames).enumerate() {
        let alone = engine.process(img, want).unwrap();
        let label = format!("{label}, batched frame {i}");
        let (got, expected) = (b.cost.as_ref().unwrap(), alone.cost.as_ref().unwrap());
        assert_eq!((got.width, got.height), (img.width, img.height), "{label}");
        let (worst, at) = worst_diff(&got.cost, &expected.cost);
        assert!(worst <= 1e-5, "{label}: pixel {at} differs by {worst}");
        let (s, a) = (
            b.segments.as_ref().unwrap(),
            alone.segments.as_ref().unwrap(),
        );
        assert!(s.labels == a.labels && s.cells == a.cells, "{label}");
        assert_close_f32(&label, &s.errors, &a.errors, 1e-5);
        let (f, a) = (
            b.features.as_ref().unwrap(),
            alone.features.as_ref().unwrap(),
        );
        assert_eq!(f.cells, a.cells, "{label}");
        assert_close_f32(&label, &f.means, &a.means, 1e-5);
        assert_eq!(b.times.as_ref().unwrap().batched, 2, "{label}");
    }
}

/// The largest |a - b| and where.
fn worst_diff(a: &[f32], b: &[f32]) -> (f32, usize) {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .enumerate()
        .fold((0.0, 0), |w, (i, d)| if d > w.0 { (d, i) } else { w })
}

/// The engine's frames against the CPU pipeline, its steady state allocating nothing on the
/// GPU; returns the first frame's cost and segments.
fn engine_matches_the_cpu_pipeline(
    gpu: &Arc<stepp::gpu::Gpu>,
    engine: &Stepp,
    vit: &VitWeights,
    ae: &Autoencoder,
    cfg: &EngineConfig,
    label: &str,
) -> (Vec<f32>, stepp::engine::SegmentDetails) {
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let cam = resize_linear(&src, 150, 90); // non-square camera
    let (frame, details) = with_segments(engine, &cam);
    assert_eq!((frame.width, frame.height), (150, 90));
    let want = cpu_frame(vit, ae, cfg, &cam);
    let bad = frame
        .cost
        .iter()
        .zip(&want)
        .filter(|(g, w)| (*g - *w).abs() > 1e-3)
        .count();
    assert!(
        bad == 0,
        "{label}: {bad} of {} cost pixels differ from the CPU pipeline by > 1e-3",
        want.len()
    );
    assert!(details.count > 10 && details.errors.iter().all(|e| e.is_finite()));
    assert_eq!(details.errors.len(), details.count, "{label}");
    // Steady state, with frames of two camera sizes alternating (a plan each) and two
    // frames in flight: nothing is created after each size's first frame.
    let other = resize_linear(&src, 96, 64);
    frames_batched_are_frames_alone(engine, [&cam, &other], label);
    let mut stream = engine.stream(150, 90).unwrap();
    let before = gpu.allocations();
    for _ in 0..2 {
        cost_of(engine, &cam);
        cost_of(engine, &other);
        engine.process(&cam, Want::COST.with_times()).unwrap();
        engine.process(&[&cam, &other], Want::COST).unwrap();
        stream.push(&cam).unwrap();
    }
    stream.finish().unwrap();
    assert_eq!(
        gpu.allocations(),
        before,
        "{label}: steady-state frames created buffers, pipelines or bind groups"
    );
    // A uniform image still has position-dependent features (position embeddings), so
    // costs vary; they must stay finite and in range, and match the CPU pipeline.
    // (Odd sizes: 64x47x3 bytes is not a multiple of 4, the GPU upload pads it.)
    let grey = RgbImage {
        width: 64,
        height: 47,
        data: vec![90; 64 * 47 * 3],
    };
    let f = cost_of(engine, &grey);
    assert!(f.cost.iter().all(|c| (0.0..=1.0).contains(c)));
    let want = cpu_frame(vit, ae, cfg, &grey);
    assert!(
        f.cost.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-3),
        "{label}: uniform image"
    );
    (frame.cost, details)
}

/// A host backend (here the CPU reference) holds the caller's weights (shared, not copied)
/// and uploads none of them to the GPU: the engine allocates fewer GPU buffers than the
/// WGSL one and gives the same cost image.
#[test]
fn a_host_backbone_neither_uploads_nor_copies_the_weights() {
    use stepp::backend::BackendKind;
    use stepp::engine::BackboneSource;
    if gpu().is_none() {
        return;
    }
    let gpu = Arc::new(stepp::gpu::Gpu::new(Default::default()).unwrap());
    let vit = Arc::new(tiny_vit());
    let ae = Autoencoder::seeded(&[64, 32, 64]);
    let cfg = tiny_engine_config();
    let img = resize_linear(
        &RgbImage::open(&fixture("preprocess/src.png")).unwrap(),
        80,
        60,
    );
    let count = |source: BackboneSource| {
        let before = gpu.allocations().buffers;
        let e = Stepp::with_backend(gpu.clone(), source, &ae, cfg.clone()).unwrap();
        let cost = cost_of(&e, &img).cost;
        (gpu.allocations().buffers - before, e, cost)
    };
    let (wgpu_buffers, wgpu_engine, wgpu_cost) = count(BackboneSource::Wgpu(&vit));
    assert!(wgpu_engine.runs_wgsl_backbone());
    let (cpu_buffers, cpu_engine, cpu_cost) = count(BackboneSource::of(BackendKind::Cpu, &vit));
    assert!(
        !cpu_engine.runs_wgsl_backbone(),
        "the cpu backend built a WGSL backbone"
    );
    assert!(
        cpu_buffers + 20 < wgpu_buffers,
        "cpu backend: {cpu_buffers} GPU buffers, wgpu: {wgpu_buffers}"
    );
    assert_eq!(
        Arc::strong_count(&vit),
        2,
        "the host backend copied the weights"
    );
    let off = wgpu_cost
        .iter()
        .zip(&cpu_cost)
        .filter(|(a, b)| (*a - *b).abs() > 1e-3)
        .count();
    assert!(
        off * 100 <= cpu_cost.len(),
        "{off} pixels differ between backends"
    );
}

/// A host backbone, native SLIC and the host head: a frame never touches the GPU (no
/// buffer, pipeline or bind group made, not even for its first frame's plan, and no GPU
/// wait), in every entry point, and gives the GPU head's costs and segments.
#[test]
fn a_cpu_only_frame_never_touches_the_gpu() {
    use stepp::backend::BackendKind;
    use stepp::engine::BackboneSource;
    use stepp::segments::slic::SlicKernel;
    if gpu().is_none() {
        return;
    }
    let gpu = Arc::new(stepp::gpu::Gpu::new(Default::default()).unwrap());
    let vit = Arc::new(tiny_vit());
    let ae = Autoencoder::seeded(&[64, 32, 64]);
    let engine = |head| {
        let mut cfg = tiny_engine_config();
        cfg.placement = stepp::Placement {
            gpu_preprocessing: true,
            slic: Some(SlicKernel::Native),
            head: Some(head),
            batch: Some(true),
        };
        Stepp::with_backend(
            gpu.clone(),
            BackboneSource::of(BackendKind::Cpu, &vit),
            &ae,
            cfg,
        )
        .unwrap()
    };
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let img = resize_linear(&src, 80, 60);
    let host = engine(HeadPlacement::Host);
    let (allocations, waits) = (gpu.allocations(), gpu.waits());
    let (frame, details) = with_segments(&host, &img);
    let cost = frame.cost;
    assert_eq!(cost_of(&host, &img).cost, cost);
    let small = resize_linear(&src, 64, 48);
    host.process(&small, Want::COST.with_times()).unwrap();
    let features = features_of(&host, &img);
    host.process(&[&img, &small], Want::COST.with_features())
        .unwrap();
    let mut stream = host.stream(80, 60).unwrap();
    let mut streamed = vec![];
    for _ in 0..3 {
        streamed.extend(stream.push(&img).unwrap());
    }
    streamed.extend(stream.finish().unwrap());
    assert_eq!(streamed.len(), 3);
    assert!(streamed.iter().all(|f| f.cost == cost));
    assert_eq!(
        (gpu.allocations(), gpu.waits()),
        (allocations, waits),
        "a CPU-only frame made GPU objects or waited on the GPU"
    );
    assert!(!host.preprocesses_on_gpu(80, 60).unwrap());
    // the same frame with the head on the GPU
    let on_gpu = engine(HeadPlacement::Gpu);
    let (want, want_details) = with_segments(&on_gpu, &img);
    let (worst, at) = worst_diff(&cost, &want.cost);
    eprintln!("CPU-only frame vs the GPU head: worst cost difference {worst:.2e} at {at}");
    assert!(worst <= 1e-5, "pixel {at} differs by {worst}");
    assert!(details.labels == want_details.labels && details.cells == want_details.cells);
    assert_close_f32("errors", &details.errors, &want_details.errors, 1e-5);
    let want_features = features_of(&on_gpu, &img);
    assert_eq!(features.cells, want_features.cells);
    assert_close_f32("means", &features.means, &want_features.means, 1e-5);
}

/// Two frames in flight give the costs of processing the frames one by one, in order, and
/// refuse a frame of another size.
#[test]
fn frames_in_flight_match_sequential_processing() {
    if gpu().is_none() {
        return;
    }
    let gpu = Arc::new(stepp::gpu::Gpu::new(Default::default()).unwrap());
    let vit = tiny_vit();
    let ae = Autoencoder::seeded(&[64, 32, 64]);
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    // Distinct frames: crops of the photo at different offsets, all 96x72.
    let frames: Vec<RgbImage> = (0..5)
        .map(|i| {
            let (x0, y0) = (i * 9, i * 5);
            let (w, h) = (src.width - 50, src.height - 30);
            let mut data = vec![];
            for y in y0..y0 + h {
                data.extend_from_slice(
                    &src.data[(y * src.width + x0) * 3..(y * src.width + x0 + w) * 3],
                );
            }
            resize_linear(
                &RgbImage {
                    width: w,
                    height: h,
                    data,
                },
                96,
                72,
            )
        })
        .collect();
    use stepp::segments::slic::SlicKernel;
    for (slic, head) in [
        (SlicKernel::Window, HeadPlacement::Gpu),
        (SlicKernel::Native, HeadPlacement::Gpu),
        (SlicKernel::Native, HeadPlacement::Host),
    ] {
        let mut cfg = tiny_engine_config();
        cfg.placement.slic = Some(slic);
        cfg.placement.head = Some(head);
        let label = format!("SLIC {}, head {}", slic.name(), head.name());
        let engine = Stepp::new(gpu.clone(), &vit, &ae, cfg).unwrap();
        let sequential: Vec<Vec<f32>> = frames.iter().map(|f| cost_of(&engine, f).cost).collect();
        let mut stream = engine.stream(96, 72).unwrap();
        let mut streamed = vec![];
        for (i, f) in frames.iter().enumerate() {
            let done = stream.push(f).unwrap();
            // nothing comes back until two frames are in flight
            assert_eq!(done.is_some(), i >= 2, "frame {i}");
            streamed.extend(done);
        }
        streamed.extend(stream.finish().unwrap());
        assert_eq!(streamed.len(), frames.len());
        for (i, (s, q)) in streamed.iter().zip(&sequential).enumerate() {
            let worst = s
                .cost
                .iter()
                .zip(q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(worst <= 1e-5, "{label}: frame {i} differs by {worst}");
        }
        // The frames differ from one another, so an order mix-up could not pass.
        let apart = sequential[0]
            .iter()
            .zip(&sequential[4])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(apart > 1e-3, "test frames too alike ({apart})");
        let mut stream = engine.stream(96, 72).unwrap();
        let err = stream.push(&src).unwrap_err().to_string();
        assert!(err.contains("opened for 96x72"), "{err}");
        a_failed_push_leaves_the_stream_usable(&gpu, &engine, &frames, &sequential);
    }
}

/// The GPU fails during a push: that push is an error, and the stream goes on, returning
/// every later frame's cost in order. With the GPU head the failing wait is the one taking
/// frame 0's cost image back (its readback slot already taken off the queue), so frame 0 is
/// lost; the host head finishes each frame at its push, so the failing wait is frame 2's own
/// (its backbone here) and no other frame is lost.
fn a_failed_push_leaves_the_stream_usable(
    gpu: &stepp::gpu::Gpu,
    engine: &Stepp,
    frames: &[RgbImage],
    sequential: &[Vec<f32>],
) {
    let mut stream = engine.stream(96, 72).unwrap();
    assert!(stream.push(&frames[0]).unwrap().is_none());
    assert!(stream.push(&frames[1]).unwrap().is_none());
    gpu.fail_wait(1, false);
    let err = stream.push(&frames[2]).unwrap_err().to_string();
    assert!(err.contains("injected"), "{err}");
    let mut got = vec![];
    for f in &frames[2..] {
        got.extend(stream.push(f).unwrap());
    }
    got.extend(stream.finish().unwrap());
    let first = match engine.head_placement() {
        HeadPlacement::Gpu => 1,
        HeadPlacement::Host => 0,
    };
    assert_eq!(
        got.len(),
        frames.len() - first,
        "frames {first}-4 come back after the failure"
    );
    for (g, want) in got.iter().zip(&sequential[first..]) {
        let worst = g
            .cost
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            worst <= 1e-5,
            "a frame after the failure differs by {worst}"
        );
    }
}

/// The engine in f16 (the CLI's default precision: the backbone stores f16, the head runs
/// in f32) against the f32 CPU pipeline: f16's ~3 decimal digits in the features move
/// segment errors a little, so the cost image agrees to the f16 scale, not to 1e-3.
#[test]
fn the_f16_engine_matches_the_cpu_pipeline_to_f16_precision() {
    let Some(gpu) = gpu() else { return };
    if !gpu.has_f16() {
        skip(Need::Gpu, "the adapter has no SHADER_F16");
        return;
    }
    let vit = tiny_vit();
    let ae = Autoencoder::seeded(&[64, 32, 8, 32, 64]);
    let mut cfg = tiny_engine_config();
    cfg.size = 112;
    cfg.slic.segments = 30;
    cfg.precision = Precision::F16;
    let engine = Stepp::new(gpu.clone(), &vit, &ae, cfg.clone()).unwrap();
    assert_eq!(engine.precision(), Precision::F16);
    let cam = resize_linear(
        &RgbImage::open(&fixture("preprocess/src.png")).unwrap(),
        150,
        90,
    );
    let got = cost_of(&engine, &cam).cost;
    let want = cpu_frame(&vit, &ae, &cfg, &cam);
    let diffs: Vec<f32> = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).collect();
    let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
    let worst = diffs.iter().fold(0.0f32, |a, &b| a.max(b));
    let scale = want.iter().fold(0.0f32, |a, &b| a.max(b.abs()));
    let inside = want.iter().filter(|c| **c > 0.0 && **c < 1.0).count();
    eprintln!(
        "f16 engine vs f32 CPU pipeline: mean {mean:.2e}, worst {worst:.2e}, scale {scale}, {inside} of {} unclamped",
        want.len()
    );
    assert!(
        mean <= 2e-3 * scale && worst <= 2e-2 * scale,
        "f16 engine: mean {mean:.2e}, worst {worst:.2e} of scale {scale}"
    );
    // and it is not the f32 engine in disguise: the two differ
    cfg.precision = Precision::F32;
    let f32_cost = cost_of(&Stepp::new(gpu, &vit, &ae, cfg).unwrap(), &cam).cost;
    assert!(got.iter().zip(&f32_cost).any(|(a, b)| a != b));
}

/// `set_model` on either head (the GPU's, and the host's after a host backbone and native
/// SLIC: the CPU-only frame): frames after it run the new weights and the new calibration,
/// each naming its model's version; frames racing a stream of swaps each run one model
/// whole (their costs are one model's or the other's, never weights of one with the
/// calibration of the other); a model of other widths or with a NaN is refused and changes
/// nothing, and a feature-extraction engine has no model to swap.
#[test]
fn set_model_swaps_weights_and_calibration_whole_on_either_head() {
    use stepp::backend::BackendKind;
    use stepp::engine::BackboneSource;
    use stepp::segments::slic::SlicKernel;
    let Some(gpu) = gpu() else { return };
    let vit = Arc::new(tiny_vit());
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let img = resize_linear(&src, 80, 60);
    // A: the paper's cost. B: other weights, calibrated by statistics of its own errors
    // (so its costs spread over (0, 1) rather than saturating).
    let a = Autoencoder::seeded(&[64, 32, 64]);
    let mut b = a.clone();
    for (i, w) in b.layers[0].weight.iter_mut().enumerate() {
        *w *= if i % 3 == 0 { -1.5 } else { 0.7 };
    }
    for (head, slic, host_backbone) in [
        (HeadPlacement::Gpu, SlicKernel::Window, false),
        (HeadPlacement::Host, SlicKernel::Native, true),
    ] {
        let label = &format!("head {}", head.name());
        let engine = |ae: &Autoencoder| {
            let mut cfg = tiny_engine_config();
            cfg.cost = CostSettings::for_model(ae.stats.clone(), None).unwrap();
            cfg.placement = stepp::Placement {
                gpu_preprocessing: true,
                slic: Some(slic),
                head: Some(head),
                batch: None,
            };
            let kind = if host_backbone {
                BackendKind::Cpu
            } else {
                BackendKind::Wgpu
            };
            let source = BackboneSource::of(kind, &vit);
            Stepp::with_backend(gpu.clone(), source, ae, cfg).unwrap()
        };
        let mut errors = with_segments(&engine(&b), &img).1.errors;
        errors.sort_by(f32::total_cmp);
        let q = |p: f32| errors[((errors.len() - 1) as f32 * p) as usize];
        b.stats = Some(ErrorStats {
            mean: q(0.5),
            std: (q(0.9) - q(0.1)).max(1e-6) / 2.0,
            p50: q(0.5),
            p95: q(0.95),
            count: errors.len(),
            rule: stepp::autoencoder::Calibration::MeanThreeStd,
        });
        let want = [&a, &b].map(|ae| cost_of(&engine(ae), &img).cost);
        let (apart, _) = worst_diff(&want[0], &want[1]);
        assert!(
            apart > 0.05,
            "{label}: the two models' costs must differ ({apart})"
        );
        let check = |f: &stepp::engine::CostFrame, what: &str| {
            let (worst, at) = worst_diff(&f.cost, &want[(f.model % 2) as usize]);
            assert!(
                worst <= 1e-5,
                "{label}, {what}: model {} frame differs by {worst} at {at}",
                f.model
            );
        };

        let e = engine(&a);
        let f = cost_of(&e, &img);
        assert_eq!(f.model, 0, "{label}");
        check(&f, "before a swap");
        assert_eq!(e.set_model(&b).unwrap(), 1, "{label}");
        assert_eq!(
            e.cost_settings().normalize,
            Normalize::Calibrated,
            "{label}"
        );
        let (f, details) = with_segments(&e, &img);
        assert_eq!(f.model, 1, "{label}");
        check(&f, "after a swap");
        let want_errors = with_segments(&engine(&b), &img).1.errors;
        assert_close_f32(label, &details.errors, &want_errors, 1e-5);

        // refused: other widths, a NaN; the model stays B, version 1
        let err = e
            .set_model(&Autoencoder::seeded(&[64, 16, 64]))
            .unwrap_err();
        assert!(err.to_string().contains("64-16-64"), "{label}: {err}");
        let mut nan = a.clone();
        nan.layers[1].bias[3] = f32::NAN;
        let err = e.set_model(&nan).unwrap_err();
        assert!(err.to_string().contains("non-finite"), "{label}: {err}");
        let f = cost_of(&e, &img);
        assert_eq!(f.model, 1, "{label}");
        check(&f, "after refused swaps");

        // Swaps racing frames on two threads and a stream: every frame is one model's whole,
        // and each thread sees versions only go up.
        let swaps = 6;
        std::thread::scope(|s| {
            for t in 0..2 {
                let (e, img, check) = (&e, &img, &check);
                s.spawn(move || {
                    let mut last = 0;
                    for i in 0..swaps {
                        let f = if t == 0 {
                            cost_of(e, img)
                        } else {
                            let out = e.process(img, Want::COST.with_features()).unwrap();
                            out.cost.unwrap()
                        };
                        check(&f, &format!("thread {t} frame {i}"));
                        assert!(f.model >= last, "{label}: versions went back");
                        last = f.model;
                    }
                });
            }
            let (e, img, check) = (&e, &img, &check);
            s.spawn(move || {
                let mut stream = e.stream(80, 60).unwrap();
                let mut got = vec![];
                for _ in 0..swaps {
                    got.extend(stream.push(img).unwrap());
                }
                got.extend(stream.finish().unwrap());
                assert_eq!(got.len(), swaps);
                for (i, f) in got.iter().enumerate() {
                    check(f, &format!("streamed frame {i}"));
                }
            });
            for i in 0..swaps {
                let v = e.set_model(if i % 2 == 0 { &a } else { &b }).unwrap();
                assert_eq!(v, 2 + i as u64, "{label}");
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        });
        let f = cost_of(&e, &img);
        assert_eq!(f.model, 1 + swaps as u64, "{label}");
        check(&f, "after the race");

        let mut cfg = tiny_engine_config();
        cfg.placement.head = Some(head);
        cfg.placement.slic = Some(slic);
        let features_only =
            Stepp::features_only(gpu.clone(), BackboneSource::of(BackendKind::Cpu, &vit), cfg)
                .unwrap();
        let err = features_only.set_model(&a).unwrap_err();
        assert!(
            err.to_string().contains("feature extraction"),
            "{label}: {err}"
        );
        let err = features_only.process(&img, Want::COST).unwrap_err();
        assert!(
            err.to_string().contains("feature extraction"),
            "{label}: {err}"
        );
    }
}

/// Batch or in turn: forced by `Placement::batch`; otherwise measured on the engine's own
/// first calls of two frames (a warm-up and `TIMED` calls each way, alternating, every
/// call's results each frame's own), then fixed. The rule keeps the batch only when its
/// fastest call beats the fastest in turn by the margin.
#[test]
fn batching_is_forced_or_measured_on_the_first_calls() {
    use stepp::engine::batching::{MARGIN, TIMED, prefers_batch};
    assert!(prefers_batch(&[90.0, 200.0], &[100.0, 95.0]));
    assert!(
        !prefers_batch(&[95.0 * MARGIN + 0.5], &[95.0]),
        "within the margin: in turn"
    );
    assert!(!prefers_batch(&[120.0], &[100.0]));
    let Some(gpu) = gpu() else { return };
    let vit = tiny_vit();
    let ae = Autoencoder::seeded(&[64, 32, 64]);
    let src = RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let (a, b) = (resize_linear(&src, 80, 60), resize_linear(&src, 64, 48));
    let engine = Stepp::new(gpu.clone(), &vit, &ae, tiny_engine_config()).unwrap();
    let alone = [&a, &b].map(|f| cost_of(&engine, f).cost);
    assert_eq!(engine.batches(1).unwrap(), Some(false));
    assert_eq!(engine.batches(2).unwrap(), None, "nothing measured yet");
    for call in 0..2 * (TIMED + 1) {
        let both = engine.process(&[&a, &b], Want::COST).unwrap();
        for (f, want) in both.iter().zip(&alone) {
            let (worst, at) = worst_diff(&f.cost.as_ref().unwrap().cost, want);
            assert!(worst <= 1e-5, "call {call}: pixel {at} differs by {worst}");
        }
    }
    let chosen = engine.batches(2).unwrap();
    assert!(chosen.is_some(), "measured, then chosen");
    engine.process(&[&a, &b], Want::COST).unwrap();
    assert_eq!(engine.batches(2).unwrap(), chosen, "and kept");
    let mut cfg = tiny_engine_config();
    cfg.placement.batch = Some(false);
    let forced = Stepp::new(gpu, &vit, &ae, cfg).unwrap();
    assert_eq!(forced.batches(2).unwrap(), Some(false));
}
