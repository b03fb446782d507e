//! The `stepp` command line. Every failure prints one sentence naming what was wrong and
//! exits non-zero; outputs are written to a temporary file and renamed.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::{Parser, Subcommand};
use stepp::autoencoder::gpu::GpuAutoencoder;
use stepp::autoencoder::{Autoencoder, Calibration};
use stepp::backend::BackendKind;
use stepp::cost::{CostSettings, Normalize};
use stepp::data::bag::Bag;
use stepp::data::geometry::{Camera, Distortion, Rigid};
use stepp::data::path::{Horizon, PathConfig};
use stepp::data::synth::SynthConfig;
use stepp::data::walk::{Walk, WalkOptions};
use stepp::engine::{EngineConfig, Stepp};
use stepp::features::VitWeights;
use stepp::features::preprocess::{RgbImage, preprocess, resize_linear};
use stepp::gpu::{Gpu, GpuOptions, Precision};
use stepp::robot::runner::{Pipeline, RunConfig, RunOptions, RunSummary, run_bag};
use stepp::segments::SlicParams;
use stepp::segments::slic::GpuSlic;
use stepp::training::dataset::{Dataset, extract_walk};
use stepp::training::eval::{Evaluation, parse_thresholds};
use stepp::training::train::{RowFrame, Split, TrainConfig, train};
use stepp::{Error, Result, bench, npy, weights};

#[derive(Parser)]
#[command(
    name = "stepp",
    version,
    about = "STEPP traversability estimation on wgpu"
)]
struct Cli {
    /// Adapter to use (substring of its name; also STEPP_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct WeightsArgs {
    /// DINOv2 weights: a .pth, .safetensors or folder (default: see weights/README.md).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Use seeded random ViT-S/14 weights (exercises the engine; features mean nothing).
    #[arg(long, conflicts_with = "weights")]
    seeded_weights: bool,
}

impl WeightsArgs {
    fn load(&self) -> Result<(VitWeights, String)> {
        if self.seeded_weights {
            return Ok((
                VitWeights::seeded_vits14(),
                "seeded random ViT-S/14 (seed 1)".into(),
            ));
        }
        let path = weights::manifest::backbone_path(self.weights.as_deref())?;
        let w = VitWeights::load(&path)?;
        let c = &w.config;
        let label = format!(
            "{} (dim {}, depth {}, heads {}, registers {})",
            path.display(),
            c.embed_dim,
            c.depth,
            c.heads,
            c.registers
        );
        Ok((w, label))
    }
}

#[derive(clap::Args, Clone)]
struct WalkArgs {
    #[arg(long)]
    image_topic: Option<String>,
    #[arg(long)]
    camera_info_topic: Option<String>,
    #[arg(long)]
    odom_topic: Option<String>,
    /// Camera height above the ground, m (default: from TF).
    #[arg(long)]
    camera_height: Option<f64>,
    /// Camera optical frame in the odometry frame: "x y z qx qy qz qw" (default: from TF).
    #[arg(long)]
    extrinsic: Option<String>,
    /// Pinhole intrinsics instead of CameraInfo: "fx fy cx cy width height".
    #[arg(long)]
    intrinsics: Option<String>,
}

fn numbers(s: &str, n: usize, flag: &str) -> Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|x| !x.is_empty())
        .map(|x| x.parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::Input(format!("{flag} \"{s}\": expected {n} numbers")))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::Input(format!(
            "{flag} \"{s}\": expected {n} finite numbers"
        )));
    }
    Ok(v)
}

impl WalkArgs {
    fn options(&self) -> Result<WalkOptions> {
        let extrinsic = match &self.extrinsic {
            Some(s) => {
                let v = numbers(s, 7, "--extrinsic")?;
                let pose = stepp::data::messages::Pose {
                    position: [v[0], v[1], v[2]],
                    orientation: [v[3], v[4], v[5], v[6]],
                };
                Some(Rigid::from_pose(&pose)?)
            }
            None => None,
        };
        let intrinsics = match &self.intrinsics {
            Some(s) => {
                let v = numbers(s, 6, "--intrinsics")?;
                Some(Camera {
                    fx: v[0],
                    fy: v[1],
                    cx: v[2],
                    cy: v[3],
                    width: v[4] as u32,
                    height: v[5] as u32,
                    model: Distortion::None,
                    d: vec![],
                })
            }
            None => None,
        };
        Ok(WalkOptions {
            image_topic: self.image_topic.clone(),
            camera_info_topic: self.camera_info_topic.clone(),
            odom_topic: self.odom_topic.clone(),
            extrinsic,
            camera_height: self.camera_height,
            intrinsics,
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// List the GPU adapters wgpu can see.
    Adapters,
    /// Fuzz every file reader: mutated inputs, each target in a child process under a memory
    /// cap; fails (exit 1) on any panic, abort, hang or slow input, writing it to --crashes.
    Fuzz(FuzzArgs),
    /// DINOv2 patch features of one image, as float32 (H/14, W/14, D) .npy.
    Features {
        /// Camera image (PNG or JPEG).
        #[arg(long, required_unless_present = "preprocessed")]
        image: Option<PathBuf>,
        /// An already-normalised float32 (3,S,S) or (1,3,S,S) .npy input instead of --image.
        #[arg(long, conflicts_with = "image")]
        preprocessed: Option<PathBuf>,
        #[command(flatten)]
        weights: WeightsArgs,
        /// Side of the square backbone input (multiple of 14).
        #[arg(long, default_value_t = 700)]
        size: usize,
        #[arg(long, default_value = "f16")]
        precision: Precision,
        /// Who runs the backbone: wgpu (the engine), onnx (ONNX Runtime) or cpu (reference).
        #[arg(long, default_value = "wgpu")]
        backend: BackendKind,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the backbone as an ONNX graph for one input size (position embeddings baked in).
    ExportOnnx {
        #[command(flatten)]
        weights: WeightsArgs,
        #[arg(long, default_value_t = 700)]
        size: usize,
        /// f16 stores the weights as float16 (widened to f32 inside the graph).
        #[arg(long, default_value = "f32")]
        precision: Precision,
        #[arg(long)]
        out: PathBuf,
    },
    /// SLIC superpixels of one image: int32 (S, S) labels 0..n-1 as .npy.
    Slic {
        #[arg(long)]
        image: PathBuf,
        #[arg(long, default_value_t = 700)]
        size: usize,
        #[arg(long, default_value_t = 400)]
        segments: usize,
        #[arg(long, default_value_t = 15.0)]
        compactness: f32,
        #[arg(long, default_value_t = 10)]
        iterations: usize,
        #[arg(long)]
        out: PathBuf,
        /// Also draw the segment boundaries on the resized image.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Run this many times more and print the median GPU SLIC time.
        #[arg(long, default_value_t = 0)]
        repeat: usize,
    },
    /// Reconstruction errors of (N, D) float32 features under an autoencoder checkpoint.
    Score {
        /// The authors' .pth or a stepp .safetensors checkpoint.
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        features: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// The traversability cost image of one camera image.
    Infer {
        #[arg(long)]
        image: PathBuf,
        #[command(flatten)]
        m: ModelArgs,
        #[arg(long, default_value_t = 15.0)]
        compactness: f32,
        /// Cost of superpixels that miss every feature-grid cell.
        #[arg(long, default_value_t = 1.0)]
        absent_cost: f32,
        /// Bilinear instead of nearest upsampling of the cost (blurs segment edges).
        #[arg(long)]
        bilinear: bool,
        /// float32 (H, W) costs at the camera resolution.
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// int32 (S, S) superpixel labels.
        #[arg(long)]
        segments_out: Option<PathBuf>,
    },
    /// Render a synthetic walk (trail, grass, obstacles, water) to a ROS 2 MCAP.
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 64)]
        frames: usize,
        /// WIDTHxHEIGHT
        #[arg(long, default_value = "320x240")]
        size: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Topics, types, counts, rates and time range of a bag.
    Inspect { bag: PathBuf },
    /// Project each image's future walked path into it (JSON; optional previews).
    Path {
        #[arg(long)]
        bag: PathBuf,
        #[command(flatten)]
        walk: WalkArgs,
        /// Future poses at the next N image stamps (the paper: 40)...
        #[arg(long, default_value_t = 40)]
        horizon_frames: usize,
        /// ...or along the next D metres walked instead.
        #[arg(long)]
        horizon_m: Option<f64>,
        /// Footprint width in metres (0: points only).
        #[arg(long, default_value_t = 0.3)]
        footprint: f64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        preview_dir: Option<PathBuf>,
    },
    /// Build a training set: features of the superpixels each image's future path touches.
    Extract {
        /// One or more bags (repeat --bag).
        #[arg(long, required = true)]
        bag: Vec<PathBuf>,
        #[command(flatten)]
        walk: WalkArgs,
        #[command(flatten)]
        weights: WeightsArgs,
        #[arg(long, default_value_t = 700)]
        size: usize,
        #[arg(long, default_value = "f16")]
        precision: Precision,
        #[arg(long, default_value = "wgpu")]
        backend: BackendKind,
        /// Use every K-th image.
        #[arg(long, default_value_t = 1)]
        every: usize,
        #[arg(long, default_value_t = 400)]
        segments: usize,
        #[arg(long, default_value_t = 15.0)]
        compactness: f32,
        #[arg(long, default_value_t = 40)]
        horizon_frames: usize,
        #[arg(long)]
        horizon_m: Option<f64>,
        #[arg(long, default_value_t = 0.3)]
        footprint: f64,
        /// Skip this many images at the start of each bag.
        #[arg(long, default_value_t = 0)]
        skip: usize,
        /// Use at most this many images of each bag (after --skip).
        #[arg(long)]
        limit: Option<usize>,
        /// Dataset folder (resumable: an interrupted run continues).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the autoencoder on one or more datasets.
    Train {
        #[arg(long, required = true)]
        dataset: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 200)]
        epochs: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Layer widths, e.g. 384-256-128-64-32-64-128-256-384 (the paper's, the default).
        #[arg(long)]
        arch: Option<String>,
        #[arg(long, default_value_t = 5)]
        val_every: usize,
        /// Validation: time (the last 20% of each bag's frames, the default) or rows (a random
        /// 20% of rows: near-duplicates of training rows, so an optimistic loss).
        #[arg(long, default_value = "time")]
        split: Split,
        /// Time split: frames before each held-out block used for neither side.
        #[arg(long, default_value_t = 5)]
        val_gap_frames: usize,
        /// Calibration rule recorded in the checkpoint: p95 or mean+3std (for comparison).
        #[arg(long, default_value = "p95")]
        calibration: Calibration,
    },
    /// Accuracy, IoU, precision and recall against labelled masks, per threshold.
    Eval {
        #[command(flatten)]
        m: ModelArgs,
        /// Images folder (with --labels: PNG masks of the same names, non-zero = traversable)...
        #[arg(long, requires = "labels")]
        images: Option<PathBuf>,
        #[arg(long)]
        labels: Option<PathBuf>,
        /// ...or a bag whose frames carry masks on --mask-topic.
        #[arg(long, conflicts_with = "images")]
        bag: Option<PathBuf>,
        #[arg(long, default_value = "/ground_truth/traversable")]
        mask_topic: String,
        #[command(flatten)]
        walk: WalkArgs,
        #[arg(long, default_value_t = 0)]
        skip: usize,
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long, default_value = "0:1:0.05")]
        thresholds: String,
        /// Accuracy-vs-threshold plot.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// A recorded walk in, cost images and pointclouds for the planner out (ROS 2 MCAP).
    Run {
        #[arg(long)]
        bag: PathBuf,
        #[command(flatten)]
        m: ModelArgs,
        #[command(flatten)]
        walk: WalkArgs,
        #[arg(long)]
        depth_topic: Option<String>,
        /// TOML: tolerance_ms and a [cloud] table (see README).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Do not copy the input topics into the output.
        #[arg(long)]
        no_copy: bool,
        /// Also write an overlay image per frame.
        #[arg(long)]
        overlay: bool,
        /// Replay at the recorded rate like the live system (queue of one, newest wins).
        #[arg(long)]
        realtime: bool,
    },
    /// The whole story on a fresh machine: synthesise a walk, train on its first part, run
    /// on the rest, and report.
    Demo(DemoArgs),
    /// Backbone ms per image and GFLOP/s beside the engine's best matmul, in one run.
    Bench {
        #[command(flatten)]
        weights: WeightsArgs,
        #[arg(long, value_delimiter = ',', default_value = "wgpu,onnx")]
        backends: Vec<BackendKind>,
        #[arg(long, value_delimiter = ',', default_value = "224,448,700")]
        sizes: Vec<usize>,
        #[arg(long, value_delimiter = ',', default_value = "f16,f32")]
        precision: Vec<Precision>,
        #[arg(long, default_value_t = 3)]
        frames: usize,
        /// Per-kernel GPU times (timestamp queries) for each size.
        #[arg(long)]
        profile: bool,
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn gpu(adapter: &Option<String>) -> Result<Arc<Gpu>> {
    Ok(Arc::new(Gpu::new(GpuOptions {
        adapter: adapter.clone(),
        ..Default::default()
    })?))
}

fn read_preprocessed(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let (shape, data) = npy::read_f32(path)?;
    let hw = match shape.as_slice() {
        [3, h, w] | [1, 3, h, w] => (*h, *w),
        other => {
            return Err(Error::format(
                path,
                format!(
                    "preprocessed input has shape {other:?}, expected (3, S, S) or (1, 3, S, S)"
                ),
            ));
        }
    };
    Ok((hw.0, hw.1, data))
}

fn print_run_summary(s: &RunSummary, out: &Path) {
    println!(
        "{} frames in, {} processed, {} without a depth frame within tolerance, {} dropped (late) -> {}",
        s.frames_in,
        s.processed,
        s.unmatched,
        s.dropped,
        out.display()
    );
    println!(
        "achieved {:.2} frames/s over {:.1} s; latency p50 {:.0} ms, p95 {:.0} ms, p99 {:.0} ms",
        s.processed as f64 / s.wall_s.max(1e-9),
        s.wall_s,
        s.percentile(0.5),
        s.percentile(0.95),
        s.percentile(0.99)
    );
    if !s.stage_ms.is_empty() && s.processed > 0 {
        let parts: Vec<String> = s
            .stage_ms
            .iter()
            .map(|(k, v)| format!("{k} {:.1}", v / s.processed as f64))
            .collect();
        println!("per frame (ms): {}", parts.join(", "));
    }
}

/// `stepp demo`: synth -> extract (first two thirds) -> train -> run + eval (the rest).
fn demo(adapter: &Option<String>, a: &DemoArgs) -> Result<()> {
    let (out, weights) = (&a.out, &a.weights);
    let gpu = gpu(adapter)?;
    let seeded = weights.seeded_weights
        || (weights.weights.is_none() && weights::manifest::backbone_path(None).is_err());
    let (w, label) = if seeded {
        println!(
            "No DINOv2 weights found in weights/: using seeded random ViT-S/14 weights. The engine runs exactly as with real ones (same shapes, same cost), but the features carry no learned meaning, so the accuracy below says little about STEPP; put dinov2_vits14_pretrain.pth in weights/ for real numbers."
        );
        (
            VitWeights::seeded_vits14(),
            "seeded random ViT-S/14".to_string(),
        )
    } else {
        weights.load()?
    };
    let size = a
        .size
        .unwrap_or(if gpu.is_cpu_adapter() { 168 } else { 700 });
    if gpu.is_cpu_adapter() {
        println!(
            "Adapter '{}' is a CPU adapter: using a {size}x{size} backbone input to finish in minutes.",
            gpu.info.name
        );
    }
    let report = stepp::demo::run(
        gpu,
        &w,
        &label,
        &stepp::demo::DemoOptions {
            out: out.to_path_buf(),
            frames: a.frames,
            size,
            seed: a.seed,
            split: a.split,
            calibration: a.calibration,
            epochs: 150,
        },
        &mut |line| println!("{line}"),
    )?;
    for line in report.summary_lines() {
        println!("{line}");
    }
    println!("summary -> {}", out.join("summary.json").display());
    Ok(())
}

/// What runs a trained model: the checkpoint, the DINOv2 weights and the engine's settings
/// (shared by infer, eval and run).
#[derive(clap::Args, Clone)]
struct ModelArgs {
    /// The authors' .pth or a stepp .safetensors checkpoint.
    #[arg(long)]
    model: PathBuf,
    #[command(flatten)]
    weights: WeightsArgs,
    /// paper, upstream or calibrated (default: calibrated if the checkpoint has statistics).
    #[arg(long)]
    normalize: Option<Normalize>,
    #[arg(long, default_value_t = 700)]
    size: usize,
    #[arg(long, default_value = "f16")]
    precision: Precision,
    #[arg(long, default_value_t = 400)]
    segments: usize,
    #[arg(long, default_value = "wgpu")]
    backend: BackendKind,
}

impl ModelArgs {
    /// The engine: cost settings from the checkpoint (its default normalisation unless
    /// given), and a warning when it was trained at another input size.
    fn engine(
        &self,
        adapter: &Option<String>,
        compactness: f32,
        tweak: impl FnOnce(&mut CostSettings),
    ) -> Result<(Stepp, Autoencoder, String)> {
        let (w, label) = self.weights.load()?;
        let ae = Autoencoder::load(&self.model)?;
        if let Some(trained) = ae.extractor.as_ref().and_then(|e| e["size"].as_u64())
            && trained as usize != self.size
        {
            eprintln!(
                "warning: {} was trained on features at {trained}x{trained}; running at {}x{}",
                self.model.display(),
                self.size,
                self.size
            );
        }
        let mut cost = CostSettings::for_model(ae.stats.clone(), self.normalize)?;
        tweak(&mut cost);
        let slic = SlicParams {
            segments: self.segments,
            compactness,
            ..Default::default()
        };
        let config = EngineConfig {
            size: self.size,
            precision: self.precision,
            slic,
            cost,
        };
        let engine = Stepp::with_backend(gpu(adapter)?, &w, &ae, config, self.backend)?;
        eprintln!(
            "weights: {label}; model: {} ({})",
            self.model.display(),
            ae.architecture()
        );
        Ok((engine, ae, label))
    }
}

#[derive(clap::Args)]
struct DemoArgs {
    #[arg(long, default_value = "stepp-demo")]
    out: PathBuf,
    #[command(flatten)]
    weights: WeightsArgs,
    #[arg(long, default_value_t = 64)]
    frames: usize,
    /// Backbone input size (default: 700, or 168 on a CPU adapter).
    #[arg(long)]
    size: Option<usize>,
    /// Seed of the synthetic scene.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Validation split: time (hold out the last frames) or rows (random rows; optimistic).
    #[arg(long, default_value = "time")]
    split: Split,
    /// Calibration rule: p95 (cost 0.35 at the 95th percentile of held-out walked-terrain
    /// error) or mean+3std (the rule before it, kept for comparison).
    #[arg(long, default_value = "p95")]
    calibration: Calibration,
}

#[derive(clap::Args)]
struct FuzzArgs {
    /// Comma-separated targets, or "all": pth, pickle, safetensors, npy, mcap, cdr, image, tum, config.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    targets: Vec<String>,
    /// Executions per target.
    #[arg(long, default_value_t = 10_000)]
    execs: u64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Address-space cap of each target's process, MiB.
    #[arg(long, default_value_t = 2048)]
    mem_mb: u64,
    /// An execution slower than this fails the campaign, ms.
    #[arg(long, default_value_t = 1000.0)]
    slow_ms: f64,
    /// An execution running this long is killed as hung, s.
    #[arg(long, default_value_t = 30.0)]
    hang_s: f64,
    /// Folder for failing inputs.
    #[arg(long, default_value = "fuzz-crashes")]
    crashes: PathBuf,
    /// Write the reports as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// TARGET:INDEX: write that input of the campaign (--seed) to --out instead of fuzzing.
    #[arg(long, requires = "out")]
    replay: Option<String>,
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long, hide = true)]
    child: bool,
    #[arg(long, hide = true)]
    progress_file: Option<PathBuf>,
}

fn fuzz(a: FuzzArgs) -> Result<()> {
    use stepp::fuzz;
    let all: Vec<String> = fuzz::targets().iter().map(|t| t.name.to_string()).collect();
    let targets = if a.targets.iter().any(|t| t == "all") {
        all
    } else {
        a.targets.clone()
    };
    if a.child {
        let progress = a
            .progress_file
            .as_deref()
            .ok_or_else(|| Error::Input("--child needs --progress-file".into()))?;
        return fuzz::child(&targets[0], a.execs, a.seed, a.slow_ms, a.hang_s, progress);
    }
    if let Some(r) = &a.replay {
        let (name, index) = r
            .split_once(':')
            .and_then(|(n, i)| Some((n, i.parse::<u64>().ok()?)))
            .ok_or_else(|| Error::Input(format!("--replay '{r}': expected TARGET:INDEX")))?;
        let target = fuzz::targets()
            .into_iter()
            .find(|t| t.name == name)
            .ok_or_else(|| Error::Input(format!("unknown fuzz target '{name}'")))?;
        let out = a.out.as_deref().expect("clap requires --out");
        stepp::io::write_atomic(out, &fuzz::input(name, &(target.seeds)(), a.seed, index))?;
        eprintln!(
            "wrote input {index} of {name} (seed {}) to {}",
            a.seed,
            out.display()
        );
        return Ok(());
    }
    let exe = std::env::current_exe().map_err(|e| Error::Input(format!("own executable: {e}")))?;
    let opts = fuzz::Options {
        targets,
        execs: a.execs,
        seed: a.seed,
        mem_mb: a.mem_mb,
        slow_ms: a.slow_ms,
        hang_s: a.hang_s,
        crashes: Some(a.crashes.clone()),
        quiet: false,
    };
    eprintln!(
        "fuzzing {} target(s), {} executions each, seed {}, memory cap {} MiB per target",
        opts.targets.len(),
        opts.execs,
        opts.seed,
        opts.mem_mb
    );
    let reports = fuzz::supervise(&exe, &opts)?;
    println!(
        "| target | executions | refused | accepted | panics | aborts/hangs | slowest ms | peak RSS MiB | execs/s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for r in &reports {
        println!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {:.0} | {:.0} |",
            r.target,
            r.execs,
            r.refused,
            r.accepted,
            r.panics.len(),
            r.died.as_deref().unwrap_or("0"),
            r.max_exec_ms,
            r.peak_rss_kib as f64 / 1024.0,
            r.execs as f64 / r.seconds.max(1e-9)
        );
        for (i, m) in r.panics.iter().take(3) {
            println!("  panic at input {i}: {m}");
        }
        for (i, ms) in r.slow.iter().take(3) {
            println!("  slow input {i}: {ms:.0} ms");
        }
    }
    if let Some(p) = &a.json {
        stepp::io::write_atomic(
            p,
            serde_json::to_string_pretty(&reports).unwrap().as_bytes(),
        )?;
    }
    let bad: Vec<&str> = reports
        .iter()
        .filter(|r| !r.clean())
        .map(|r| r.target.as_str())
        .collect();
    if !bad.is_empty() {
        return Err(Error::Input(format!(
            "fuzzing found failures in {}; failing inputs are in {} (replay one with --replay TARGET:INDEX --out F)",
            bad.join(", "),
            a.crashes.display()
        )));
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Fuzz(a) => fuzz(a),
        Command::Adapters => {
            let instance =
                wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
            let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
            if adapters.is_empty() {
                println!(
                    "no adapters (install a Vulkan driver, e.g. apt-get install -y mesa-vulkan-drivers)"
                );
            }
            for a in adapters {
                let i = a.get_info();
                let f16 = a.features().contains(wgpu::Features::SHADER_F16);
                println!(
                    "{} ({:?}, {:?}, driver {} {}), shader-f16: {f16}",
                    i.name, i.backend, i.device_type, i.driver, i.driver_info
                );
            }
            Ok(())
        }
        Command::Features {
            image,
            preprocessed,
            weights,
            size,
            precision,
            backend,
            out,
        } => {
            let (w, label) = weights.load()?;
            let (h, wd, input) = match (&image, &preprocessed) {
                (_, Some(p)) => read_preprocessed(p)?,
                (Some(img), None) => {
                    stepp::features::vit::check_input_size(size, size)?;
                    (size, size, preprocess(&RgbImage::open(img)?, size))
                }
                (None, None) => unreachable!("clap requires one"),
            };
            eprintln!(
                "weights: {label}; backend {}; {} {h}x{wd}",
                backend.name(),
                precision.name()
            );
            let w = Arc::new(w);
            let f = stepp::backend::features(
                backend,
                &w,
                precision,
                || gpu(&cli.adapter),
                &input,
                h,
                wd,
            )?;
            npy::write_f32(&out, &[h / 14, wd / 14, w.config.embed_dim], &f)?;
            eprintln!(
                "wrote {} ({}x{}x{})",
                out.display(),
                h / 14,
                wd / 14,
                w.config.embed_dim
            );
            Ok(())
        }
        Command::ExportOnnx {
            weights,
            size,
            precision,
            out,
        } => {
            let (w, label) = weights.load()?;
            stepp::onnx::export::write(&out, &w, size, size, precision)?;
            eprintln!(
                "wrote {} ({label}, input 1x3x{size}x{size}, weights {})",
                out.display(),
                precision.name()
            );
            Ok(())
        }
        Command::Slic {
            image,
            size,
            segments,
            compactness,
            iterations,
            out,
            png,
            repeat,
        } => {
            if size == 0 {
                return Err(Error::Input("--size must be positive".into()));
            }
            let img = resize_linear(&RgbImage::open(&image)?, size, size);
            let params = SlicParams {
                segments,
                compactness,
                iterations,
                ..Default::default()
            };
            let slic = GpuSlic::new(gpu(&cli.adapter)?, params)?;
            let (labels, n) = slic.segment(&img.data, size, size)?;
            if repeat > 0 {
                let mut times = vec![];
                for _ in 0..repeat {
                    let t = std::time::Instant::now();
                    slic.segment(&img.data, size, size)?;
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
                times.sort_by(|a, b| a.partial_cmp(b).unwrap());
                println!("slic_ms_median {:.2}", times[times.len() / 2]);
            }
            let as_i32: Vec<i32> = labels.iter().map(|&l| l as i32).collect();
            npy::write_i32(&out, &[size, size], &as_i32)?;
            if let Some(p) = png {
                stepp::pictures::save_png(&p, &stepp::pictures::boundaries(&img, &labels))?;
            }
            println!("segments {n}");
            Ok(())
        }
        Command::Score {
            model,
            features,
            out,
        } => {
            let ae = Autoencoder::load(&model)?;
            let (shape, x) = npy::read_f32(&features)?;
            let rows = match shape.as_slice() {
                [n, d] if *d == ae.input_dim() => *n,
                other => {
                    return Err(Error::format(
                        &features,
                        format!(
                            "features have shape {other:?}, expected (N, {}) for {}",
                            ae.input_dim(),
                            model.display()
                        ),
                    ));
                }
            };
            let errors =
                GpuAutoencoder::new(gpu(&cli.adapter)?, &ae)?.reconstruction_errors(&x, rows)?;
            npy::write_f32(&out, &[rows], &errors)?;
            eprintln!("wrote {} reconstruction errors to {}", rows, out.display());
            Ok(())
        }
        Command::Infer {
            image,
            m,
            compactness,
            absent_cost,
            bilinear,
            out,
            overlay,
            segments_out,
        } => {
            let img = RgbImage::open(&image)?;
            let (engine, _, _) = m.engine(&cli.adapter, compactness, |c| {
                c.absent_cost = absent_cost;
                c.bilinear = bilinear;
            })?;
            let threshold = engine.config.cost.threshold();
            let t = std::time::Instant::now();
            let frame = engine.process(&img)?;
            eprintln!(
                "{}x{} -> cost image in {:.0} ms",
                img.width,
                img.height,
                t.elapsed().as_secs_f64() * 1e3
            );
            npy::write_f32(&out, &[frame.height, frame.width], &frame.cost)?;
            if let Some(p) = overlay {
                stepp::pictures::save_png(
                    &p,
                    &stepp::pictures::cost_overlay(&img, &frame.cost, threshold),
                )?;
            }
            if let Some(p) = segments_out {
                let d = engine.last_segments(img.width, img.height)?;
                let labels: Vec<i32> = d.labels.iter().map(|&l| l as i32).collect();
                npy::write_i32(&p, &[m.size, m.size], &labels)?;
            }
            Ok(())
        }
        Command::Synth {
            out,
            frames,
            size,
            seed,
        } => {
            let (w, h) = size
                .split_once('x')
                .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
                .ok_or_else(|| Error::Input(format!("--size {size}: expected WIDTHxHEIGHT")))?;
            let cfg = SynthConfig {
                frames,
                width: w,
                height: h,
                seed,
                ..Default::default()
            };
            let t = std::time::Instant::now();
            stepp::data::synth::write_walk(&out, &cfg, |f| {
                if f % 8 == 0 || f == frames {
                    eprintln!("rendered frame {f}/{frames}");
                }
            })?;
            eprintln!(
                "wrote {} ({frames} frames {w}x{h} in {:.1} s)",
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Inspect { bag } => {
            let b = Bag::open(&bag)?;
            let topics = b.topics()?;
            if topics.is_empty() {
                println!("{}: no messages", bag.display());
            }
            let (t0, t1) = topics.iter().fold((u64::MAX, 0), |(a, c), t| {
                (a.min(t.first_ns), c.max(t.last_ns))
            });
            println!(
                "{:<32} {:<34} {:>8} {:>9}",
                "topic", "type", "count", "rate Hz"
            );
            for t in &topics {
                println!(
                    "{:<32} {:<34} {:>8} {:>9.2}",
                    t.topic,
                    t.schema,
                    t.count,
                    t.rate_hz()
                );
            }
            if !topics.is_empty() {
                println!(
                    "time range: {:.3} s to {:.3} s ({:.2} s)",
                    t0 as f64 * 1e-9,
                    t1 as f64 * 1e-9,
                    (t1 - t0) as f64 * 1e-9
                );
            }
            Ok(())
        }
        Command::Path {
            bag,
            walk,
            horizon_frames,
            horizon_m,
            footprint,
            out,
            preview_dir,
        } => {
            let w = Walk::open(&bag, &walk.options()?)?;
            let cfg = PathConfig {
                horizon: horizon_m
                    .map(Horizon::Metres)
                    .unwrap_or(Horizon::Frames(horizon_frames)),
                camera_height: w.camera_height,
                footprint,
                ..Default::default()
            };
            let paths = stepp::data::path::walk_paths(&w, &cfg)?;
            if let Some(dir) = &preview_dir {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                w.for_each_image(1, |i, t, img| {
                    if let Some(p) = paths.iter().find(|p| p.stamp_ns == t) {
                        let pic = stepp::pictures::path_preview(&img, &p.points, &p.pixels);
                        stepp::pictures::save_png(&dir.join(format!("{i:05}_{t}.png")), &pic)?;
                    }
                    Ok(())
                })?;
            }
            let json = serde_json::json!({
                "frames": paths.iter().map(|p| serde_json::json!({"stamp_ns": p.stamp_ns, "points": p.points, "pixels": p.pixels})).collect::<Vec<_>>()
            });
            stepp::io::write_atomic(&out, json.to_string().as_bytes())?;
            eprintln!(
                "{} frames ({} outside the odometry's time range skipped), camera height {:.2} m -> {}",
                paths.len(),
                w.skipped,
                w.camera_height,
                out.display()
            );
            Ok(())
        }
        Command::Extract {
            bag,
            walk,
            weights,
            size,
            precision,
            backend,
            every,
            segments,
            compactness,
            horizon_frames,
            horizon_m,
            footprint,
            skip,
            limit,
            out,
        } => {
            let (w, label) = weights.load()?;
            let config = EngineConfig {
                size,
                precision,
                slic: SlicParams {
                    segments,
                    compactness,
                    ..Default::default()
                },
                cost: CostSettings::for_model(None, None)?,
            };
            let engine = Stepp::features_only(gpu(&cli.adapter)?, &w, config, backend)?;
            let extractor = serde_json::json!({
                "backbone": label, "size": size, "precision": engine.backbone.precision.name(),
                "segments": segments, "compactness": compactness,
            });
            let mut ds = Dataset::open_or_create(&out, w.config.embed_dim, extractor)?;
            let resumed = ds.rows.len();
            for b in &bag {
                let walk = Walk::open(b, &walk.options()?)?;
                let cfg = PathConfig {
                    horizon: horizon_m
                        .map(Horizon::Metres)
                        .unwrap_or(Horizon::Frames(horizon_frames)),
                    camera_height: walk.camera_height,
                    footprint,
                    ..Default::default()
                };
                let paths = stepp::data::path::walk_paths(&walk, &cfg)?;
                let name = b.display().to_string();
                let selected: Vec<u64> = walk
                    .image_stamps
                    .iter()
                    .step_by(every.max(1))
                    .skip(skip)
                    .take(limit.unwrap_or(usize::MAX))
                    .copied()
                    .collect();
                let start = std::time::Instant::now();
                let mut last_report = -1.0f64;
                extract_walk(
                    &engine,
                    &walk,
                    &paths,
                    &mut ds,
                    &name,
                    &selected,
                    |done, total, rows| {
                        let el = start.elapsed().as_secs_f64();
                        if el - last_report >= 1.0 || done == total {
                            last_report = el;
                            let fps = done as f64 / el.max(1e-9);
                            eprintln!(
                                "{name}: frame {done}/{total}, {fps:.2} frames/s, ETA {:.0} s, {rows} rows",
                                (total - done) as f64 / fps.max(1e-9)
                            );
                        }
                    },
                )?;
                if walk.skipped > 0 {
                    eprintln!(
                        "{name}: {} images outside the odometry's time range skipped",
                        walk.skipped
                    );
                }
            }
            ds.write_npy()?;
            eprintln!(
                "dataset {}: {} rows ({} new)",
                out.display(),
                ds.rows.len(),
                ds.rows.len() - resumed
            );
            Ok(())
        }
        Command::Train {
            dataset,
            out,
            epochs,
            seed,
            arch,
            val_every,
            split,
            val_gap_frames,
            calibration,
        } => {
            let mut feats = vec![];
            let mut frames = vec![];
            let mut dim = 0;
            let mut extractor = serde_json::Value::Null;
            for d in &dataset {
                let ds = Dataset::open(d)?;
                if dim != 0 && ds.dim != dim {
                    return Err(Error::format(
                        d,
                        format!("holds {}-dim features, the others {dim}-dim", ds.dim),
                    ));
                }
                dim = ds.dim;
                if extractor.is_null() {
                    extractor = ds.extractor.clone();
                } else if extractor != ds.extractor {
                    eprintln!(
                        "warning: {} was extracted with other settings ({})",
                        d.display(),
                        ds.extractor
                    );
                }
                feats.extend_from_slice(&ds.features);
                // The same bag in two datasets is two recordings for the split.
                frames.extend(ds.rows.iter().map(|r| RowFrame {
                    recording: format!("{}#{}", d.display(), r.bag),
                    stamp_ns: r.stamp_ns,
                }));
            }
            let widths = match &arch {
                Some(a) => a
                    .split('-')
                    .map(|x| x.parse::<usize>())
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(|_| {
                        Error::Input(format!("--arch {a}: expected widths like 384-256-384"))
                    })?,
                None => {
                    let mut w = Autoencoder::PAPER_WIDTHS.to_vec();
                    let n = w.len();
                    w[0] = dim;
                    w[n - 1] = dim;
                    w
                }
            };
            let cfg = TrainConfig {
                widths,
                epochs,
                seed,
                val_every,
                split,
                gap_frames: val_gap_frames,
                calibration,
                ..Default::default()
            };
            let rows = feats.len() / dim.max(1);
            eprintln!(
                "training {} on {rows} rows",
                cfg.widths
                    .iter()
                    .map(|w| w.to_string())
                    .collect::<Vec<_>>()
                    .join("-")
            );
            let mut trained = train(&feats, dim, &frames, &cfg, |e, eta| {
                if let Some(v) = e.val_loss {
                    eprintln!(
                        "epoch {}/{epochs}: train {:.5}, validation {v:.5}, ETA {eta:.0} s",
                        e.epoch, e.train_loss
                    );
                }
            })?;
            trained.model.extractor = Some(extractor);
            trained.model.save(&out)?;
            let plot = out.with_extension("loss.png");
            stepp::pictures::save_png(&plot, &stepp::training::train::loss_plot(&trained.log))?;
            let st = trained.model.stats.clone().unwrap();
            let summary = serde_json::json!({
                "model": out.display().to_string(), "architecture": trained.model.architecture(),
                "train_rows": trained.train_rows, "val_rows": trained.val_rows, "epochs_run": trained.log.len(),
                "best_epoch": trained.best_epoch, "best_val_loss": trained.best_val,
                "split": cfg.split.name(), "val_frames": trained.split.val_frames,
                "train_frames": trained.split.train_frames, "gap_rows": trained.split.dropped,
                "error_stats": {"mean": st.mean, "std": st.std, "p50": st.p50, "p95": st.p95, "rule": st.rule.name()},
            });
            stepp::io::write_atomic(
                &out.with_extension("summary.json"),
                serde_json::to_string_pretty(&summary).unwrap().as_bytes(),
            )?;
            println!("{}", serde_json::to_string_pretty(&summary).unwrap());
            eprintln!(
                "loss curve (blue train, red validation, log scale): {}",
                plot.display()
            );
            Ok(())
        }
        Command::Eval {
            m,
            images,
            labels,
            bag,
            mask_topic,
            walk,
            skip,
            limit,
            thresholds,
            plot,
            json,
        } => {
            let (engine, _, label) = m.engine(&cli.adapter, 15.0, |_| {})?;
            // The grid, plus the thresholds a robot would run with: the paper's fixed one and
            // the checkpoint's calibrated one.
            let fixed = engine.config.cost.threshold();
            let calibrated = engine.config.cost.calibrated_threshold();
            let mut grid = parse_thresholds(&thresholds).map_err(Error::Input)?;
            grid.push(fixed);
            grid.extend(calibrated);
            let mut ev = Evaluation::new(grid);
            let mut add = |img: &RgbImage, mask: &[bool]| -> Result<()> {
                let f = engine.process(img)?;
                ev.add(&f.cost, mask);
                Ok(())
            };
            match (&images, &labels, &bag) {
                (Some(idir), Some(ldir), _) => {
                    let mut files: Vec<PathBuf> = std::fs::read_dir(idir)
                        .map_err(|e| Error::io(idir, e))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.is_file())
                        .collect();
                    files.sort();
                    for f in files.iter().skip(skip).take(limit.unwrap_or(usize::MAX)) {
                        let img = RgbImage::open(f)?;
                        let stem = f
                            .file_stem()
                            .unwrap_or_default()
                            .to_string_lossy()
                            .to_string();
                        let lp = ldir.join(format!("{stem}.png"));
                        let lab = RgbImage::open(&lp)?;
                        if (lab.width, lab.height) != (img.width, img.height) {
                            return Err(Error::format(
                                &lp,
                                format!(
                                    "mask is {}x{}, its image {}x{}",
                                    lab.width, lab.height, img.width, img.height
                                ),
                            ));
                        }
                        let mask: Vec<bool> = lab
                            .data
                            .chunks_exact(3)
                            .map(|p| p.iter().any(|&v| v > 0))
                            .collect();
                        add(&img, &mask)?;
                    }
                }
                (_, _, Some(b)) => {
                    let wk = Walk::open(b, &walk.options()?)?;
                    let bagf = Bag::open(b)?;
                    let mut masks = std::collections::HashMap::new();
                    for m in bagf.messages()? {
                        let m = m?;
                        if m.topic() == mask_topic {
                            let what = format!("{}: {}", b.display(), m.describe());
                            let (img, h) =
                                stepp::data::frames::decode_rgb(m.schema(), &m.data, &what)?;
                            masks.insert(
                                h.stamp_ns,
                                img.data
                                    .chunks_exact(3)
                                    .map(|p| p[0] > 0)
                                    .collect::<Vec<bool>>(),
                            );
                        }
                    }
                    if masks.is_empty() {
                        return Err(Error::format(b, format!("has no masks on {mask_topic}")));
                    }
                    let keep: std::collections::HashSet<u64> = wk
                        .image_stamps
                        .iter()
                        .skip(skip)
                        .take(limit.unwrap_or(usize::MAX))
                        .copied()
                        .collect();
                    wk.for_each_image(1, |_, t, img| {
                        if let (true, Some(mask)) = (keep.contains(&t), masks.get(&t)) {
                            add(&img, mask)?;
                        }
                        Ok(())
                    })?;
                }
                _ => return Err(Error::Input("give --images and --labels, or --bag".into())),
            }
            let results = ev.results();
            println!("weights: {label}; {} frames", ev.frames);
            println!(
                "{:>9} {:>9} {:>9} {:>9} {:>9}",
                "threshold", "accuracy", "IoU", "precision", "recall"
            );
            for r in &results {
                println!(
                    "{:>9.2} {:>9.4} {:>9.4} {:>9.4} {:>9.4}",
                    r.threshold, r.accuracy, r.iou, r.precision, r.recall
                );
            }
            let best = ev
                .best()
                .ok_or_else(|| Error::Input("no thresholds".into()))?;
            let at_fixed = ev.at(fixed).expect("the fixed threshold is on the grid");
            let at_calibrated = calibrated.and_then(|c| ev.at(c));
            println!(
                "at the paper's fixed threshold {:.2}: accuracy {:.4}, IoU {:.4}",
                at_fixed.threshold, at_fixed.accuracy, at_fixed.iou
            );
            if let Some(c) = &at_calibrated {
                println!(
                    "at the checkpoint's calibrated threshold {:.2} (95% of its held-out walked terrain below): accuracy {:.4}, IoU {:.4}",
                    c.threshold, c.accuracy, c.iou
                );
            }
            println!(
                "best threshold {:.2} (chosen on these labels): accuracy {:.4} (constant predictor {:.4}), IoU {:.4}",
                best.threshold,
                best.accuracy,
                ev.constant_accuracy(),
                best.iou
            );
            if let Some(p) = plot {
                let acc: Vec<(f64, f64)> = results
                    .iter()
                    .map(|r| (r.threshold as f64, r.accuracy))
                    .collect();
                let iou: Vec<(f64, f64)> = results
                    .iter()
                    .map(|r| (r.threshold as f64, r.iou))
                    .collect();
                stepp::pictures::save_png(
                    &p,
                    &stepp::pictures::line_plot(
                        &[(&acc, [31, 119, 180]), (&iou, [44, 160, 44])],
                        false,
                    ),
                )?;
            }
            if let Some(j) = json {
                let v = serde_json::json!({
                    "frames": ev.frames, "constant_accuracy": ev.constant_accuracy(),
                    "best": best, "fixed": at_fixed, "calibrated": at_calibrated,
                    "thresholds": results.iter().map(|r| serde_json::json!({"threshold": r.threshold, "accuracy": r.accuracy, "iou": r.iou, "precision": r.precision, "recall": r.recall})).collect::<Vec<_>>(),
                });
                stepp::io::write_atomic(&j, serde_json::to_string_pretty(&v).unwrap().as_bytes())?;
            }
            Ok(())
        }
        Command::Run {
            bag,
            m,
            walk,
            depth_topic,
            config,
            out,
            no_copy,
            overlay,
            realtime,
        } => {
            let run_cfg = match &config {
                Some(p) => RunConfig::load(p)?,
                None => RunConfig::default(),
            };
            let (engine, _, _) = m.engine(&cli.adapter, 15.0, |_| {})?;
            let wk = Walk::open(&bag, &walk.options()?)?;
            let pipeline = Arc::new(Pipeline::new(engine, wk.camera.clone(), run_cfg));
            let opts = RunOptions {
                depth_topic,
                copy_input: !no_copy,
                overlay,
                realtime,
                skip_frames: 0,
                keep_costs: false,
            };
            let mut last = std::time::Instant::now();
            let s = run_bag(&bag, &out, pipeline, &wk, &opts, |done, total| {
                if last.elapsed().as_secs_f64() >= 1.0 || done == total {
                    last = std::time::Instant::now();
                    eprintln!("frame {done}/{total}");
                }
            })?;
            print_run_summary(&s, &out);
            Ok(())
        }
        Command::Demo(a) => demo(&cli.adapter, &a),
        Command::Bench {
            weights,
            sizes,
            precision,
            frames,
            profile,
            backends,
            json,
        } => {
            let (w, label) = weights.load()?;
            for &s in &sizes {
                stepp::features::vit::check_input_size(s, s)?;
            }
            let report = bench::run(
                gpu(&cli.adapter)?,
                &w,
                &label,
                &bench::BenchOptions {
                    sizes,
                    precisions: precision,
                    frames,
                    profile,
                    backends,
                },
            )?;
            if let Some(p) = json {
                stepp::io::write_atomic(
                    &p,
                    serde_json::to_string_pretty(&report).unwrap().as_bytes(),
                )?;
            }
            Ok(())
        }
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
