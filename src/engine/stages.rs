//! What an engine is built of, fixed when it is built: its settings (`EngineConfig`,
//! `Placement`), where the backbone's features come from (`BackboneSource`), the stage
//! objects each frame runs through (the backbone, SLIC, the autoencoder, the head), and the
//! model they run, which `set_model` replaces whole.

use std::sync::{Arc, Mutex};

use crate::autoencoder::Autoencoder;
use crate::autoencoder::gpu::GpuAutoencoder;
use crate::autoencoder::native::NativeAutoencoder;
use crate::backend::{BackendKind, HostBackbone};
use crate::cost::{CostSettings, Normalize};
use crate::error::{Error, Result};
use crate::features::backbone::Backbone;
use crate::features::vit::{VitConfig, VitWeights, check_input_size};
use crate::gpu::{Gpu, Precision, hold};
use crate::head::{HeadPlacement, HostHead};
use crate::segments::SlicParams;
use crate::segments::native::NativeSlic;
use crate::segments::slic::{GpuSlic, SlicKernel};

#[derive(Clone, Debug)]
pub struct EngineConfig {
    /// Side of the square backbone/SLIC input (the paper: 700).
    pub size: usize,
    pub precision: Precision,
    pub slic: SlicParams,
    pub cost: CostSettings,
    /// Where each stage runs; the default is the adapter's (`Placement::default`).
    pub placement: Placement,
}

/// Where the stages run, fixed when the engine is built. The default lets the adapter
/// decide (the tuned SLIC kernel, native SLIC and the host head on CPU adapters, resizing
/// on the GPU where nothing on the host needs the resized image, batching where it was
/// measured faster); tests and comparisons force the others.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    /// Resize + normalise on the GPU where nothing on the host needs the resized image.
    pub gpu_preprocessing: bool,
    /// The SLIC kernel (`Native`: on the host); None: the adapter's choice.
    pub slic: Option<SlicKernel>,
    /// Pooling, the autoencoder and the cost; None: the adapter's choice (the host on CPU
    /// adapters, `STEPP_HEAD` overrides).
    pub head: Option<HeadPlacement>,
    /// Several frames of one call through the backbone as one batch (`Some(true)`) or in
    /// turn (`Some(false)`); None: the backend's measured choice (`engine::batching`,
    /// `STEPP_BATCH` overrides).
    pub batch: Option<bool>,
}

impl Default for Placement {
    fn default() -> Self {
        Placement {
            gpu_preprocessing: true,
            slic: None,
            head: None,
            batch: None,
        }
    }
}

/// Where an engine's backbone features come from: the WGSL kernels (the weights are
/// uploaded and no host copy is kept) or a host backend (onnx, cpu) that holds the weights
/// it runs, shared with the caller rather than copied.
pub enum BackboneSource<'a> {
    Wgpu(&'a VitWeights),
    Host(BackendKind, Arc<VitWeights>),
}

impl<'a> BackboneSource<'a> {
    pub fn of(kind: BackendKind, weights: &'a Arc<VitWeights>) -> BackboneSource<'a> {
        match kind {
            BackendKind::Wgpu => BackboneSource::Wgpu(weights),
            other => BackboneSource::Host(other, weights.clone()),
        }
    }

    pub(super) fn weights(&self) -> &VitWeights {
        match self {
            BackboneSource::Wgpu(w) => w,
            BackboneSource::Host(_, w) => w,
        }
    }
}

/// What an engine opened from a checkpoint is running, for its caller to say.
#[derive(Clone, Debug)]
pub struct ModelInfo {
    pub model: std::path::PathBuf,
    /// "384-256-128-64-32-64-128-256-384"
    pub architecture: String,
    /// The backbone's weights: their file and shape, or "seeded ...".
    pub weights: String,
    /// Which backend runs the backbone, and why (`auto` names what it found).
    pub backend: String,
}

/// The autoencoder's version and the cost settings that go with it (its calibration),
/// replaced together by `set_model`.
pub(super) struct ModelState {
    pub version: u64,
    pub cost: CostSettings,
    /// The normalisation the engine was asked for (None: the model's statistics decide).
    pub normalize: Option<Normalize>,
    /// The host head's autoencoder (None with the GPU head, and for feature extraction): a
    /// frame takes it (with `cost` and `version`) under the lock and runs it after, so a
    /// `set_model` meanwhile changes the next frame, never this one.
    pub native: Option<Arc<NativeAutoencoder>>,
}

/// The stages every frame runs through, and the model they run.
pub(super) struct Stages {
    pub gpu: Arc<Gpu>,
    /// The WGSL backbone; None when a host backend computes the features.
    pub backbone: Option<Backbone>,
    /// When set, this computes the features instead of the WGSL backbone (onnx, cpu).
    pub host_backbone: Option<HostBackbone>,
    /// The backbone's architecture (width, depth, heads) and the precision it runs at.
    pub vit: VitConfig,
    pub precision: Precision,
    pub slic: GpuSlic,
    /// Set when SLIC runs on the host (CPU adapters): the GPU plan's SLIC steps are skipped
    /// and its labels written in their place.
    pub native_slic: Option<NativeSlic>,
    /// The GPU head's autoencoder; None with the host head, and for an engine that only
    /// extracts segment features (`stepp extract`).
    pub autoencoder: Option<GpuAutoencoder>,
    /// Set when the head runs on the host (CPU adapters): pooling, the autoencoder (its own
    /// copy of the weights) and the cost, after the backbone and SLIC.
    pub host_head: Option<HostHead>,
    /// Held while a new model is written and while a frame's head is submitted, so that
    /// every submission sees one model whole (the queue runs writes before the next
    /// submission, never inside an earlier one).
    pub model: Mutex<ModelState>,
    pub config: EngineConfig,
}

impl Stages {
    /// The stages up to pooling (no autoencoder yet): the kernels picked from this
    /// adapter's measurements at the engine's size, each stage placed as `config` asks.
    pub fn new(gpu: Arc<Gpu>, source: BackboneSource, config: EngineConfig) -> Result<Stages> {
        check_input_size(config.size, config.size)?;
        // Kernel variants are picked from this adapter's measurements at the engine's size
        // (measured once per adapter and size, then cached).
        let side = config.size;
        crate::tune::ensure_side(
            &gpu,
            side,
            crate::tune::Classes {
                backbone: matches!(source, BackboneSource::Wgpu(_)),
            },
        );
        let vit = source.weights().config.clone();
        let (backbone, host_backbone, precision) = match source {
            BackboneSource::Wgpu(w) => {
                let b = Backbone::for_side(gpu.clone(), w, config.precision, Some(side))?;
                let precision = b.precision;
                (Some(b), None, precision)
            }
            BackboneSource::Host(kind, w) => (
                None,
                Some(HostBackbone::new(kind, w, config.precision)?),
                config.precision,
            ),
        };
        let placement = config.placement;
        Ok(Stages {
            host_backbone,
            backbone,
            vit,
            precision,
            slic: match placement.slic {
                Some(k) if k != SlicKernel::Native => {
                    GpuSlic::with_kernel(gpu.clone(), config.slic.clone(), k)?
                }
                _ => GpuSlic::for_side(gpu.clone(), config.slic.clone(), Some(side))?,
            },
            native_slic: match placement
                .slic
                .map_or_else(|| SlicKernel::for_adapter(&gpu, Some(side)), Ok)?
            {
                SlicKernel::Native => Some(NativeSlic::new(config.slic.clone())?),
                _ => None,
            },
            autoencoder: None,
            host_head: match placement
                .head
                .map_or_else(|| HeadPlacement::for_adapter(&gpu), Ok)?
            {
                HeadPlacement::Host => Some(HostHead::default()),
                HeadPlacement::Gpu => None,
            },
            gpu,
            model: Mutex::new(ModelState {
                version: 0,
                cost: config.cost.clone(),
                normalize: None,
                native: None,
            }),
            config,
        })
    }

    /// The autoencoder where the head runs: its GPU copy, or the host head's.
    pub fn add_autoencoder(&mut self, autoencoder: &Autoencoder) -> Result<()> {
        match &self.host_head {
            Some(_) => {
                let native = Arc::new(NativeAutoencoder::new(autoencoder));
                hold(&self.model).native = Some(native);
            }
            None => self.autoencoder = Some(GpuAutoencoder::new(self.gpu.clone(), autoencoder)?),
        }
        Ok(())
    }

    /// Whether frames can be painted (an engine built by `features_only` cannot).
    pub fn has_autoencoder(&self) -> bool {
        self.autoencoder.is_some() || hold(&self.model).native.is_some()
    }

    /// Replace the autoencoder and its calibration (`Stepp::set_model`).
    pub fn set_model(&self, ae: &Autoencoder) -> Result<u64> {
        let mut m = hold(&self.model);
        let normalize = m.normalize;
        let mut cost = CostSettings::for_model(ae.stats.clone(), normalize)?;
        cost.absent_cost = m.cost.absent_cost;
        cost.bilinear = m.cost.bilinear;
        match (&self.autoencoder, &m.native) {
            (Some(gpu_ae), _) => gpu_ae.write(ae)?,
            (None, Some(native)) => m.native = Some(Arc::new(native.replacement(ae)?)),
            (None, None) => {
                return Err(Error::Config(
                    "this engine was built for feature extraction only".into(),
                ));
            }
        }
        m.cost = cost;
        m.version += 1;
        Ok(m.version)
    }

    pub fn model_version(&self) -> u64 {
        hold(&self.model).version
    }
}
