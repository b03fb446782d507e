//! One image at a time: backbone features, SLIC superpixels, autoencoder scores, the cost
//! image of a photo, and the backbone exported as ONNX.

use super::{ModelArgs, WeightsArgs, gpu, read_preprocessed};
use std::path::PathBuf;
use std::sync::Arc;
use stepp::autoencoder::Autoencoder;
use stepp::autoencoder::gpu::GpuAutoencoder;
use stepp::backend::BackendChoice;
use stepp::features::preprocess::{RgbImage, preprocess, resize_linear};
use stepp::gpu::Precision;
use stepp::segments::SlicParams;
use stepp::segments::native::NativeSlic;
use stepp::segments::slic::{GpuSlic, SlicKernel};
use stepp::{Error, Result, Want, npy};

#[derive(clap::Args)]
pub struct FeaturesArgs {
    /// Camera image (PNG or JPEG).
    #[arg(long, required_unless_present = "preprocessed")]
    pub image: Option<PathBuf>,
    /// An already-normalised float32 (3,S,S) or (1,3,S,S) .npy input instead of --image.
    #[arg(long, conflicts_with = "image")]
    pub preprocessed: Option<PathBuf>,
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// Side of the square backbone input (multiple of 14).
    #[arg(long, default_value_t = 700)]
    pub size: usize,
    #[arg(long, default_value = "f16")]
    pub precision: Precision,
    /// Who runs the backbone: wgpu (the engine), onnx (ONNX Runtime) or cpu (reference).
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    #[arg(long)]
    pub out: PathBuf,
}

impl FeaturesArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let FeaturesArgs {
            image,
            preprocessed,
            weights,
            size,
            precision,
            backend,
            out,
        } = self;
        let (w, label) = weights.load()?;
        let (h, wd, input) = match (&image, &preprocessed) {
            (_, Some(p)) => read_preprocessed(p)?,
            (Some(img), None) => {
                stepp::features::vit::check_input_size(size, size)?;
                (size, size, preprocess(&RgbImage::open(img)?, size))
            }
            (None, None) => unreachable!("clap requires one"),
        };
        // A named host backend needs no adapter; auto asks the adapter what it is.
        let mut adapter_gpu = None;
        let backend = match backend.named() {
            Some(k) => k,
            None => {
                let g = gpu(adapter)?;
                let (k, why) = backend.resolve(&g);
                eprintln!("{why}");
                adapter_gpu = Some(g);
                k
            }
        };
        eprintln!(
            "weights: {label}; backend {}; {} {h}x{wd}",
            backend.name(),
            precision.name()
        );
        let w = Arc::new(w);
        let gpu = || match adapter_gpu {
            Some(g) => Ok(g),
            None => gpu(adapter),
        };
        let f = stepp::backend::features(backend, &w, precision, gpu, &input, h, wd)?;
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
}

#[derive(clap::Args)]
pub struct ExportOnnxArgs {
    #[command(flatten)]
    pub weights: WeightsArgs,
    #[arg(long, default_value_t = 700)]
    pub size: usize,
    /// f16 stores the weights as float16 (widened to f32 inside the graph).
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
    #[arg(long)]
    pub out: PathBuf,
}

impl ExportOnnxArgs {
    pub fn run(self, _adapter: &Option<String>) -> Result<()> {
        let ExportOnnxArgs {
            weights,
            size,
            precision,
            out,
        } = self;
        let (w, label) = weights.load()?;
        stepp::onnx::export::write(&out, &w, size, size, precision)?;
        eprintln!(
            "wrote {} ({label}, input 1x3x{size}x{size}, weights {})",
            out.display(),
            precision.name()
        );
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct SlicArgs {
    #[arg(long)]
    pub image: PathBuf,
    #[arg(long, default_value_t = 700)]
    pub size: usize,
    #[arg(long, default_value_t = 400)]
    pub segments: usize,
    #[arg(long, default_value_t = 15.0)]
    pub compactness: f32,
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// Also draw the segment boundaries on the resized image.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Run this many times more and print the median GPU SLIC time.
    #[arg(long, default_value_t = 0)]
    pub repeat: usize,
}

impl SlicArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let SlicArgs {
            image,
            size,
            segments,
            compactness,
            iterations,
            out,
            png,
            repeat,
        } = self;
        if size == 0 {
            return Err(Error::Config("--size must be positive".into()));
        }
        let img = resize_linear(&RgbImage::open(&image)?, size, size);
        let params = SlicParams {
            segments,
            compactness,
            iterations,
            ..Default::default()
        };
        // The adapter's kernel, as the engine picks it (native on CPU adapters); all give
        // the same labels.
        let gpu = gpu(adapter)?;
        stepp::tune::ensure_side(&gpu, size, stepp::tune::Classes { backbone: false });
        let kernel = SlicKernel::for_adapter(&gpu, Some(size))?;
        eprintln!("SLIC: {} kernel on {}", kernel.name(), gpu.info.name);
        let (gpu_slic, native) = match kernel {
            SlicKernel::Native => (None, Some(NativeSlic::new(params)?)),
            k => (Some(GpuSlic::with_kernel(gpu, params, k)?), None),
        };
        let segment = |rgb: &[u8]| match (&gpu_slic, &native) {
            (Some(g), _) => g.segment(rgb, size, size),
            (_, Some(n)) => n.segment(rgb, size, size),
            _ => unreachable!("one SLIC is built"),
        };
        let (labels, n) = segment(&img.data)?;
        if repeat > 0 {
            let mut times = vec![];
            for _ in 0..repeat {
                let t = std::time::Instant::now();
                segment(&img.data)?;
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
}

#[derive(clap::Args)]
pub struct ScoreArgs {
    /// The authors' .pth or a stepp .safetensors checkpoint.
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub features: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
}

impl ScoreArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let ScoreArgs {
            model,
            features,
            out,
        } = self;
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
        let errors = GpuAutoencoder::new(gpu(adapter)?, &ae)?.reconstruction_errors(&x, rows)?;
        npy::write_f32(&out, &[rows], &errors)?;
        eprintln!("wrote {} reconstruction errors to {}", rows, out.display());
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct InferArgs {
    #[arg(long)]
    pub image: PathBuf,
    #[command(flatten)]
    pub m: ModelArgs,
    /// Cost of superpixels that miss every feature-grid cell.
    #[arg(long, default_value_t = 1.0)]
    pub absent_cost: f32,
    /// Bilinear instead of nearest upsampling of the cost (blurs segment edges).
    #[arg(long)]
    pub bilinear: bool,
    /// float32 (H, W) costs at the camera resolution.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// int32 (S, S) superpixel labels.
    #[arg(long)]
    pub segments_out: Option<PathBuf>,
}

impl InferArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let InferArgs {
            image,
            m,
            absent_cost,
            bilinear,
            out,
            overlay,
            segments_out,
        } = self;
        let img = RgbImage::open(&image)?;
        let engine = m.engine(adapter, |o| {
            o.absent_cost = Some(absent_cost);
            o.bilinear = bilinear;
        })?;
        let threshold = engine.config().cost.threshold();
        let t = std::time::Instant::now();
        let want = match segments_out.is_some() {
            true => Want::COST.with_segments(),
            false => Want::COST,
        };
        let processed = engine.process(&img, want)?;
        let frame = processed.cost.expect("asked for");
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
            let d = processed.segments.expect("asked for");
            let labels: Vec<i32> = d.labels.iter().map(|&l| l as i32).collect();
            let s = engine.config().size;
            npy::write_i32(&p, &[s, s], &labels)?;
        }
        Ok(())
    }
}
