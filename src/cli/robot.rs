//! The paper's online half: a bag through the robot pipeline, and the demo (the main job).

use super::{ModelArgs, WalkArgs, WeightsArgs, gpu, print_run_summary};
use std::path::PathBuf;
use std::sync::Arc;
use stepp::autoencoder::Calibration;
use stepp::data::walk::Walk;
use stepp::features::VitWeights;
use stepp::robot::runner::{Pipeline, RunConfig, RunOptions, run_bag};
use stepp::training::train::Split;
use stepp::{Result, weights};

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(long)]
    pub bag: PathBuf,
    #[command(flatten)]
    pub m: ModelArgs,
    #[command(flatten)]
    pub walk: WalkArgs,
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// TOML: tolerance_ms and a [cloud] table (see README).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Do not copy the input topics into the output.
    #[arg(long)]
    pub no_copy: bool,
    /// Also write an overlay image per frame.
    #[arg(long)]
    pub overlay: bool,
    /// Replay at the recorded rate like the live system (queue of one, newest wins).
    #[arg(long)]
    pub realtime: bool,
}

impl RunArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let RunArgs {
            bag,
            m,
            walk,
            depth_topic,
            config,
            out,
            no_copy,
            overlay,
            realtime,
        } = self;
        let run_cfg = match &config {
            Some(p) => RunConfig::load(p)?,
            None => RunConfig::default(),
        };
        let (engine, _, _) = m.engine(adapter, |_| {})?;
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
}

/// `stepp demo`: synth -> extract (first two thirds) -> train -> run + eval (the rest).
pub fn demo(adapter: &Option<String>, a: &DemoArgs) -> Result<()> {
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

#[derive(clap::Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "stepp-demo")]
    pub out: PathBuf,
    #[command(flatten)]
    pub weights: WeightsArgs,
    #[arg(long, default_value_t = 64)]
    pub frames: usize,
    /// Backbone input size (default: 700, or 168 on a CPU adapter).
    #[arg(long)]
    pub size: Option<usize>,
    /// Seed of the synthetic scene.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Validation split: time (hold out the last frames) or rows (random rows; optimistic).
    #[arg(long, default_value = "time")]
    pub split: Split,
    /// Calibration rule: p95 (cost 0.35 at the 95th percentile of held-out walked-terrain
    /// error) or mean+3std (the rule before it, kept for comparison).
    #[arg(long, default_value = "p95")]
    pub calibration: Calibration,
}
