//! The command line, one module per group of commands: each command is an `Args` struct
//! (its flags and help) with a `run` that turns them into a library call. This module holds
//! the flag groups several commands share.

pub mod adapt;
pub mod fuzz_child;
pub mod image;
pub mod logger;
pub mod offline;
pub mod progress;
pub mod robot;
pub mod ros;
pub mod signals;
pub mod tools;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use stepp::backend::BackendChoice;
use stepp::cost::Normalize;
use stepp::data::geometry::{Camera, Distortion, Rigid};
use stepp::data::walk::WalkOptions;
use stepp::engine::Stepp;
use stepp::features::VitWeights;
use stepp::gpu::{Gpu, GpuOptions, Precision};
use stepp::robot::runner::RunSummary;
use stepp::{Error, Result, npy};

/// The program that runs this command line again (the fuzzer's child processes): this
/// executable, unless an embedder set another (the Python wheel's `stepp`, whose executable
/// is Python, sets its own script).
pub static OWN_PROGRAM: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

pub fn own_program() -> Result<PathBuf> {
    match OWN_PROGRAM.get() {
        Some(p) => Ok(p.clone()),
        None => std::env::current_exe().map_err(|e| Error::Input(format!("own executable: {e}"))),
    }
}

#[derive(clap::Args, Clone)]
pub struct WeightsArgs {
    /// DINOv2 weights: a .pth, .safetensors or folder (default: see weights/README.md).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Use seeded random ViT-S/14 weights (exercises the engine; features mean nothing).
    #[arg(long, conflicts_with = "weights")]
    pub seeded_weights: bool,
}

impl WeightsArgs {
    pub fn weights(&self) -> stepp::model::Weights {
        match (&self.weights, self.seeded_weights) {
            (_, true) => stepp::model::Weights::Seeded,
            (Some(p), false) => stepp::model::Weights::Path(p.clone()),
            (None, false) => stepp::model::Weights::Lookup,
        }
    }

    pub fn load(&self) -> Result<(VitWeights, String)> {
        stepp::model::load_weights(&self.weights())
    }
}

#[derive(clap::Args, Clone, Default)]
pub struct WalkArgs {
    /// The camera image (default: the only colour image topic); `stepp run` takes it
    /// repeated, one per camera.
    #[arg(long)]
    pub image_topic: Vec<String>,
    /// The camera's CameraInfo (default: the only one, else the one beside the image);
    /// `stepp run` takes it repeated, one per camera.
    #[arg(long)]
    pub camera_info_topic: Vec<String>,
    #[arg(long)]
    pub odom_topic: Option<String>,
    /// Camera height above the ground, m (default: from TF).
    #[arg(long)]
    pub camera_height: Option<f64>,
    /// Camera optical frame in the odometry frame: "x y z qx qy qz qw" (default: from TF).
    #[arg(long)]
    pub extrinsic: Option<String>,
    /// Pinhole intrinsics instead of CameraInfo: "fx fy cx cy width height".
    #[arg(long)]
    pub intrinsics: Option<String>,
}

impl WalkArgs {
    /// The options of the one camera a command reads (`--image-topic` at most once).
    pub fn options(&self) -> Result<WalkOptions> {
        for (flag, n) in [
            ("--image-topic", self.image_topic.len()),
            ("--camera-info-topic", self.camera_info_topic.len()),
        ] {
            if n > 1 {
                return Err(Error::Config(format!(
                    "{flag} is given {n} times: this command reads one camera (stepp run takes several)"
                )));
            }
        }
        self.camera_options(self.image_topic.first(), self.camera_info_topic.first())
    }

    /// The walk options of one camera of several: its image and CameraInfo topics, the
    /// rest shared. `--extrinsic` and `--intrinsics` describe one camera only.
    pub fn camera_options(
        &self,
        image_topic: Option<&String>,
        camera_info_topic: Option<&String>,
    ) -> Result<WalkOptions> {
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
            Some(s) => Some(pinhole(s, "--intrinsics")?),
            None => None,
        };
        Ok(WalkOptions {
            image_topic: image_topic.cloned(),
            camera_info_topic: camera_info_topic.cloned(),
            odom_topic: self.odom_topic.clone(),
            extrinsic,
            camera_height: self.camera_height,
            intrinsics,
        })
    }
}

/// Pinhole intrinsics from a flag: "fx fy cx cy width height" (no distortion).
pub fn pinhole(s: &str, flag: &str) -> Result<Camera> {
    let v = numbers(s, 6, flag)?;
    Camera {
        fx: v[0],
        fy: v[1],
        cx: v[2],
        cy: v[3],
        width: v[4] as u32,
        height: v[5] as u32,
        model: Distortion::None,
        d: vec![],
    }
    .check()
    .map_err(|e| Error::Config(format!("{flag}: {e}")))
}

/// A flag's number of seconds, milliseconds or a rate: finite and >= 0 (clap parser).
pub fn non_negative(s: &str) -> std::result::Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        Ok(v) => Err(format!("{v} is not a finite number >= 0")),
        Err(_) => Err(format!("'{s}' is not a number")),
    }
}

/// A flag's finite number > 0 (clap parser).
pub fn positive(s: &str) -> std::result::Result<f64, String> {
    match non_negative(s)? {
        0.0 => Err("0 is not a number > 0".into()),
        v => Ok(v),
    }
}

pub fn numbers(s: &str, n: usize, flag: &str) -> Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|x| !x.is_empty())
        .map(|x| x.parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::Config(format!("{flag} \"{s}\": expected {n} numbers")))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::Config(format!(
            "{flag} \"{s}\": expected {n} finite numbers"
        )));
    }
    Ok(v)
}

/// What runs a trained model: the checkpoint, the DINOv2 weights and the engine's settings
/// (shared by infer, eval and run).
#[derive(clap::Args, Clone)]
pub struct ModelArgs {
    /// The authors' .pth or a stepp .safetensors checkpoint (run and node with --adapt:
    /// `none`, an untrained autoencoder adaptation trains from nothing).
    #[arg(long)]
    pub model: PathBuf,
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// paper, upstream or calibrated (default: calibrated if the checkpoint has statistics).
    #[arg(long)]
    pub normalize: Option<Normalize>,
    /// Backbone input side (default: what the checkpoint's features were extracted at,
    /// else 700).
    #[arg(long)]
    pub size: Option<usize>,
    /// Arithmetic of the backbone's matmuls and attention: f16 or f32.
    #[arg(long, default_value = "f16")]
    pub precision: Precision,
    /// SLIC superpixels (default: the checkpoint's extraction setting, else 400).
    #[arg(long)]
    pub segments: Option<usize>,
    /// SLIC compactness (default: the checkpoint's extraction setting, else 15, the paper's).
    #[arg(long)]
    pub compactness: Option<f32>,
    /// Who runs the backbone: auto (the fastest here), wgpu, onnx or cpu.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
}

impl ModelArgs {
    /// The options `Stepp::from_checkpoint` takes for these flags: one way to open a
    /// model, the library's.
    pub fn options(&self, adapter: &Option<String>) -> stepp::Options {
        stepp::Options {
            weights: self.weights.weights(),
            size: self.size,
            segments: self.segments,
            compactness: self.compactness,
            precision: self.precision,
            normalize: self.normalize,
            backend: self.backend,
            adapter: adapter.clone(),
            ..Default::default()
        }
    }

    /// The engine, as `Stepp::from_checkpoint` opens it; `tweak` adjusts the options first.
    pub fn engine(
        &self,
        adapter: &Option<String>,
        tweak: impl FnOnce(&mut stepp::Options),
    ) -> Result<Stepp> {
        let mut opts = self.options(adapter);
        opts.gpu = Some(gpu(adapter)?);
        tweak(&mut opts);
        Stepp::from_checkpoint(&self.model, &opts)
    }
}

/// The adapter, with its kernel variants measured (on its first use) or read from the
/// tuning cache, so every command picks kernels the same way.
pub fn gpu(adapter: &Option<String>) -> Result<Arc<Gpu>> {
    let gpu = Arc::new(Gpu::new(GpuOptions {
        adapter: adapter.clone(),
        ..Default::default()
    })?);
    stepp::tune::ensure(&gpu);
    Ok(gpu)
}

pub fn read_preprocessed(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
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

/// Counts by reason, one line each, with the latest detail.
pub fn print_reasons(kind: &str, r: &stepp::robot::pipeline::Reasons) {
    for (reason, (n, detail)) in &r.0 {
        if detail.is_empty() {
            println!("{kind} {n}: {reason}");
        } else {
            println!("{kind} {n}: {reason} (latest: {detail})");
        }
    }
}

pub fn print_run_summary(s: &RunSummary, out: &Path) {
    for n in &s.notes {
        eprintln!("{n}");
    }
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
    if s.cameras.len() > 1 {
        let each: Vec<String> = s
            .cameras
            .iter()
            .map(|c| {
                format!(
                    "{} {} of {} processed, {} dropped",
                    c.name, c.processed, c.frames_in, c.dropped
                )
            })
            .collect();
        println!("cameras: {}", each.join("; "));
        if s.due_together > 0 {
            println!(
                "{} frames went to the engine together with another camera's (one call each)",
                s.due_together
            );
        }
    }
    print_reasons("skipped", &s.skipped);
    for (topic, n, e) in &s.bad_messages {
        println!("{n} undecodable messages on {topic} (last: {e})");
    }
    if s.nonfinite_points > 0 {
        println!(
            "{} cloud points dropped: NaN or infinite cost",
            s.nonfinite_points
        );
    }
    if s.outside_points > 0 {
        println!(
            "{} cloud points dropped: the depth camera saw them outside the colour image (no cost)",
            s.outside_points
        );
    }
    if !s.stage_ms.is_empty() && s.processed > 0 {
        let parts: Vec<String> = s
            .stage_ms
            .iter()
            .map(|(k, v)| format!("{k} {:.1}", v / s.processed as f64))
            .collect();
        println!("per frame (ms): {}", parts.join(", "));
    }
}
