//! The one way to open a trained model as an engine, for the CLI and for embedders alike:
//! the checkpoint, the DINOv2 weights (given, looked up as the CLI does, or seeded), and the
//! settings the checkpoint recorded when its training features were extracted (input
//! size, superpixels, compactness), which an option may override (logged when it differs),
//! and the backbone backend (`auto`: the fastest this machine has).
//!
//! ```no_run
//! use stepp::{Options, Stepp, Want};
//!
//! let engine = Stepp::from_checkpoint(
//!     "weights/all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth",
//!     &Options::default(),
//! )?;
//! let photo = stepp::RgbImage::open(std::path::Path::new("photo.jpg"))?;
//! let frame = engine.process(&photo, Want::COST)?.cost.expect("asked for");
//! assert_eq!((frame.width, frame.height), (photo.width, photo.height));
//! # Ok::<(), stepp::Error>(())
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::autoencoder::Autoencoder;
use crate::backend::BackendChoice;
use crate::cost::{CostSettings, Normalize};
use crate::engine::{BackboneSource, EngineConfig, ModelInfo, Placement, Stepp};
use crate::error::Result;
use crate::features::VitWeights;
use crate::gpu::{Gpu, GpuOptions, Precision};
use crate::segments::SlicParams;

/// Where the DINOv2 backbone's weights come from.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum Weights {
    /// As the CLI looks them up: `STEPP_WEIGHTS`, then `STEPP_WEIGHTS_DIR`, then
    /// `weights/` (what `stepp weights fetch` puts there).
    #[default]
    Lookup,
    /// A `.pth`, `.safetensors` or a folder holding one.
    Path(PathBuf),
    /// Seeded random ViT-S/14 weights: exercises the engine, the features mean nothing.
    Seeded,
}

/// How to open a model; every field has the CLI's default. Built with the methods below:
/// `Options::default().size(448).backend(BackendChoice::Onnx)`.
#[derive(Clone)]
pub struct Options {
    pub weights: Weights,
    /// Backbone input side; None: the checkpoint's recorded one, else 700.
    pub size: Option<usize>,
    /// SLIC superpixels; None: the checkpoint's, else 400.
    pub segments: Option<usize>,
    /// SLIC compactness; None: the checkpoint's, else 15 (the paper's).
    pub compactness: Option<f32>,
    pub precision: Precision,
    /// None: calibrated when the checkpoint has statistics, else paper.
    pub normalize: Option<Normalize>,
    pub backend: BackendChoice,
    /// Cost of segments that miss every feature cell (default 1.0: untraversable).
    pub absent_cost: Option<f32>,
    /// Paint the cost back bilinearly (the authors' node) instead of nearest.
    pub bilinear: bool,
    /// The adapter to open (substring of its name; also `STEPP_ADAPTER`); ignored with `gpu`.
    pub adapter: Option<String>,
    /// A device already open (shared by several engines).
    pub gpu: Option<Arc<Gpu>>,
    /// Where each stage runs (tests and comparisons; the default is the adapter's).
    pub placement: Placement,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            weights: Weights::Lookup,
            size: None,
            segments: None,
            compactness: None,
            precision: Precision::F16,
            normalize: None,
            backend: BackendChoice::Auto,
            absent_cost: None,
            bilinear: false,
            adapter: None,
            gpu: None,
            placement: Placement::default(),
        }
    }
}

impl Options {
    pub fn weights(mut self, w: Weights) -> Self {
        self.weights = w;
        self
    }
    pub fn size(mut self, side: usize) -> Self {
        self.size = Some(side);
        self
    }
    pub fn segments(mut self, n: usize) -> Self {
        self.segments = Some(n);
        self
    }
    pub fn compactness(mut self, c: f32) -> Self {
        self.compactness = Some(c);
        self
    }
    pub fn precision(mut self, p: Precision) -> Self {
        self.precision = p;
        self
    }
    pub fn normalize(mut self, n: Normalize) -> Self {
        self.normalize = Some(n);
        self
    }
    pub fn backend(mut self, b: BackendChoice) -> Self {
        self.backend = b;
        self
    }
    pub fn adapter(mut self, name: impl Into<String>) -> Self {
        self.adapter = Some(name.into());
        self
    }
    pub fn gpu(mut self, gpu: Arc<Gpu>) -> Self {
        self.gpu = Some(gpu);
        self
    }
}

/// The DINOv2 weights `w` names, with a label saying what they are.
pub fn load_weights(w: &Weights) -> Result<(VitWeights, String)> {
    match w {
        Weights::Seeded => Ok((
            VitWeights::seeded_vits14(),
            "seeded random ViT-S/14 (seed 1)".into(),
        )),
        Weights::Lookup | Weights::Path(_) => {
            let given = match w {
                Weights::Path(p) => Some(p.as_path()),
                _ => None,
            };
            let path = crate::weights::manifest::backbone_path(given)?;
            let weights = VitWeights::load(&path)?;
            let c = &weights.config;
            let label = format!(
                "{} (dim {}, depth {}, heads {}, registers {})",
                path.display(),
                c.embed_dim,
                c.depth,
                c.heads,
                c.registers
            );
            Ok((weights, label))
        }
    }
}

/// A setting: the option if given (logged when it differs from what the checkpoint
/// recorded), else the checkpoint's, else the default.
fn setting(model: &Path, ae: &Autoencoder, given: Option<f64>, key: &str, default: f64) -> f64 {
    let recorded = ae.extractor.as_ref().and_then(|e| e[key].as_f64());
    match (given, recorded) {
        (Some(g), Some(r)) if (g - r).abs() > 1e-6 => {
            log::warn!(
                "{} was trained with --{key} {r}; running with --{key} {g}",
                model.display()
            );
            g
        }
        (Some(g), _) => g,
        (None, Some(r)) => r,
        (None, None) => default,
    }
}

/// A checkpoint given as a path, or by the name `stepp weights fetch` knows it by
/// (`stepp-all`, `stepp-richmond-forest`, `stepp-unreal`), found in the weights folders
/// (`STEPP_WEIGHTS_DIR`, `weights/`).
pub fn checkpoint_path(model: &Path) -> Result<PathBuf> {
    if model.exists() {
        return Ok(model.to_path_buf());
    }
    let name = model.to_string_lossy();
    let known = crate::weights::manifest::entries()
        .into_iter()
        .find(|e| e.kind == crate::weights::manifest::Kind::Autoencoder && e.name == name);
    match known {
        Some(e) => match crate::weights::manifest::present(&e) {
            Some(dir) => Ok(dir.join(&e.download[0].file)),
            None => Err(crate::error::Error::io(
                model,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("not downloaded yet: `stepp weights fetch {name}` fetches it"),
                ),
            )),
        },
        None => Err(crate::error::Error::io(
            model,
            std::io::Error::new(std::io::ErrorKind::NotFound, "checkpoint not found"),
        )),
    }
}

impl Stepp {
    /// ```
    /// use stepp::{Options, RgbImage, Stepp, Want, Weights};
    ///
    /// // a checkpoint of the paper's autoencoder widths, and seeded DINOv2 weights: no
    /// // download (a trained model and `Weights::Lookup` in real use)
    /// let model = std::env::temp_dir().join(format!("stepp-doc-{}.safetensors", std::process::id()));
    /// stepp::autoencoder::Autoencoder::seeded(&[384, 32, 384]).save(&model)?;
    /// let opts = Options::default().weights(Weights::Seeded).size(56).segments(12);
    /// let engine = Stepp::from_checkpoint(&model, &opts)?;
    /// let photo = RgbImage { width: 64, height: 48, data: vec![120; 64 * 48 * 3] };
    /// let frame = engine.process(&photo, Want::COST)?.cost.expect("asked for");
    /// assert_eq!((frame.width, frame.height), (64, 48));
    /// assert!(frame.cost.iter().all(|c| (0.0..=1.0).contains(c)));
    /// # std::fs::remove_file(&model).ok();
    /// # Ok::<(), stepp::Error>(())
    /// ```
    ///
    /// The engine for a trained model (the authors' `.pth` or a stepp `.safetensors`, or
    /// a `stepp weights fetch` name: `checkpoint_path`), set
    /// up exactly as `stepp infer`, `eval`, `run` and `node` set it up: the checkpoint's
    /// recorded extraction settings, its cost calibration, the backend `opts` asks for.
    pub fn from_checkpoint(model: impl AsRef<Path>, opts: &Options) -> Result<Stepp> {
        let model = &checkpoint_path(model.as_ref())?;
        let ae = Autoencoder::load(model)?;
        Self::from_autoencoder(&ae, model, opts)
    }

    /// `from_checkpoint` for an autoencoder already in memory (the untrained start of
    /// online adaptation, a model trained in the caller's own code); `model` names it in
    /// messages and `info`.
    pub fn from_autoencoder(ae: &Autoencoder, model: &Path, opts: &Options) -> Result<Stepp> {
        Self::open(ae, model, opts, None)
    }

    /// An engine running an untrained autoencoder of the paper's widths with this
    /// backbone's feature width at both ends, and that autoencoder (`seed` picks its
    /// initial weights): online adaptation's start from nothing (`--model none`).
    pub fn untrained(seed: u64, opts: &Options) -> Result<(Stepp, Autoencoder)> {
        let (w, label) = load_weights(&opts.weights)?;
        let dim = w.config.embed_dim;
        let mut widths = Autoencoder::PAPER_WIDTHS.to_vec();
        let last = widths.len() - 1;
        (widths[0], widths[last]) = (dim, dim);
        let ae = crate::training::online::OnlineTrainer::fresh(&widths, seed);
        let engine = Self::open(&ae, Path::new("none (untrained)"), opts, Some((w, label)))?;
        Ok((engine, ae))
    }

    /// `from_autoencoder`, with the weights already loaded where `loaded` has them.
    fn open(
        ae: &Autoencoder,
        model: &Path,
        opts: &Options,
        loaded: Option<(VitWeights, String)>,
    ) -> Result<Stepp> {
        let size = setting(model, ae, opts.size.map(|v| v as f64), "size", 700.0) as usize;
        let segments = setting(
            model,
            ae,
            opts.segments.map(|v| v as f64),
            "segments",
            400.0,
        ) as usize;
        let compactness = setting(
            model,
            ae,
            opts.compactness.map(f64::from),
            "compactness",
            15.0,
        ) as f32;
        let mut cost = CostSettings::for_model(ae.stats.clone(), opts.normalize)?;
        if let Some(a) = opts.absent_cost {
            cost.absent_cost = a;
        }
        cost.bilinear = opts.bilinear;
        let config = EngineConfig {
            size,
            precision: opts.precision,
            slic: SlicParams {
                segments,
                compactness,
                ..Default::default()
            },
            cost,
            placement: opts.placement,
        };
        // Settings that cannot work are said before a device is opened or anything built.
        crate::features::vit::check_input_size(size, size)?;
        crate::segments::native::check_params(&config.slic)?;
        let (w, label) = match loaded {
            Some(l) => l,
            None => load_weights(&opts.weights)?,
        };
        let gpu = match &opts.gpu {
            Some(g) => g.clone(),
            None => Arc::new(Gpu::new(GpuOptions {
                adapter: opts.adapter.clone(),
                ..Default::default()
            })?),
        };
        let (backend, why) = opts.backend.resolve(&gpu);
        log::info!("{why}");
        // The weights move into the engine: a host backend keeps them, the WGSL one uploads
        // them and they are dropped here.
        let w = Arc::new(w);
        let mut engine = Stepp::with_backend(gpu, BackboneSource::of(backend, &w), ae, config)?;
        engine.keep_normalize(opts.normalize);
        engine.info = Some(ModelInfo {
            model: model.to_path_buf(),
            architecture: ae.architecture(),
            weights: label,
            backend: why,
        });
        log::info!(
            "weights: {}; model: {} ({})",
            engine.info.as_ref().map_or("", |i| i.weights.as_str()),
            model.display(),
            ae.architecture()
        );
        Ok(engine)
    }
}
