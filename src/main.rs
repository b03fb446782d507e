//! The `stepp` command line. Every failure prints one sentence naming what was wrong and
//! exits non-zero; outputs are written to a temporary file and renamed.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::{Parser, Subcommand};
use stepp::features::preprocess::{RgbImage, preprocess, resize_linear};
use stepp::segments::SlicParams;
use stepp::segments::slic::GpuSlic;
use stepp::features::{Backbone, VitWeights};
use stepp::gpu::{Gpu, GpuOptions, Precision};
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
    /// Backbone ms per image and GFLOP/s beside the engine's best matmul, in one run.
    Bench {
        #[command(flatten)]
        weights: WeightsArgs,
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
            let gpu = gpu(&cli.adapter)?;
            let backbone = Backbone::new(gpu.clone(), &w, precision)?;
            eprintln!(
                "weights: {label}; adapter: {}; {} {}x{wd}",
                gpu.info.name,
                backbone.precision.name(),
                h
            );
            let f = backbone.features(&input, h, wd)?;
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
        Command::Slic { image, size, segments, compactness, iterations, out, png, repeat } => {
            if size == 0 {
                return Err(Error::Input("--size must be positive".into()));
            }
            let img = resize_linear(&RgbImage::open(&image)?, size, size);
            let params = SlicParams { segments, compactness, iterations, ..Default::default() };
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
        Command::Bench {
            weights,
            sizes,
            precision,
            frames,
            profile,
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
