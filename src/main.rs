//! The `stepp` command line. Every failure prints one sentence naming what was wrong and
//! exits non-zero; outputs are written to a temporary file and renamed.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::{Parser, Subcommand};
use stepp::autoencoder::Autoencoder;
use stepp::autoencoder::gpu::GpuAutoencoder;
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
use stepp::segments::SlicParams;
use stepp::segments::slic::GpuSlic;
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
                bench::seeded_vits14(),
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
        weights: WeightsArgs,
        #[arg(long)]
        model: PathBuf,
        /// paper, upstream or calibrated (default: calibrated if the checkpoint has statistics).
        #[arg(long)]
        normalize: Option<Normalize>,
        #[arg(long, default_value_t = 700)]
        size: usize,
        #[arg(long, default_value = "f16")]
        precision: Precision,
        #[arg(long, default_value_t = 400)]
        segments: usize,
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
        #[arg(long, default_value = "wgpu")]
        backend: BackendKind,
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

fn run(cli: Cli) -> Result<()> {
    match cli.command {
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
            weights,
            model,
            normalize,
            size,
            precision,
            segments,
            compactness,
            absent_cost,
            bilinear,
            out,
            overlay,
            segments_out,
            backend,
        } => {
            let img = RgbImage::open(&image)?;
            let (w, label) = weights.load()?;
            let ae = Autoencoder::load(&model)?;
            let mut cost = CostSettings::for_model(ae.stats.clone(), normalize)?;
            cost.absent_cost = absent_cost;
            cost.bilinear = bilinear;
            let threshold = cost.threshold();
            let config = EngineConfig {
                size,
                precision,
                slic: SlicParams {
                    segments,
                    compactness,
                    ..Default::default()
                },
                cost,
            };
            let engine = Stepp::with_backend(gpu(&cli.adapter)?, &w, &ae, config, backend)?;
            eprintln!(
                "weights: {label}; model: {} ({})",
                model.display(),
                ae.architecture()
            );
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
                npy::write_i32(&p, &[size, size], &labels)?;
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
                    eprint!("\rrendering frame {f}/{frames}");
                }
            })?;
            eprintln!(
                "\nwrote {} ({frames} frames {w}x{h} in {:.1} s)",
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
            npy::write_atomic(&out, json.to_string().as_bytes())?;
            eprintln!(
                "{} frames ({} outside the odometry's time range skipped), camera height {:.2} m -> {}",
                paths.len(),
                w.skipped,
                w.camera_height,
                out.display()
            );
            Ok(())
        }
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
                npy::write_atomic(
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
