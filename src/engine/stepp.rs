//! The engine: built once from its stages (`Stepp::new`, `with_backend`, `features_only`,
//! or `Stepp::from_checkpoint` in `model`), then shared by threads; its settings are read
//! through methods, its model replaced by `set_model`. The call itself is `process`
//! (`engine::call`), frames in flight `stream` (`engine::stream`).

use std::sync::Arc;

use super::batching::Batching;
use super::plans::FramePlan;
use super::stages::{BackboneSource, EngineConfig, ModelInfo, Stages};
use crate::autoencoder::Autoencoder;
use crate::backend::HostBackbone;
use crate::cost::{CostSettings, Normalize};
use crate::error::{Error, Result};
use crate::features::backbone::Backbone;
use crate::features::vit::{VitConfig, VitWeights};
use crate::gpu::{Gpu, PlanCache, Precision, hold};
use crate::head::HeadPlacement;
use crate::segments::slic::SlicKernel;

/// The engine: camera images in, cost images out (`process`). Everything about it is
/// fixed when it is built (`Stepp::from_checkpoint`, or `new`/`with_backend` from loaded
/// weights), so it can be shared by threads; its settings are read through methods.
pub struct Stepp {
    pub(super) stages: Stages,
    /// What it was opened from (`from_checkpoint`).
    pub(crate) info: Option<ModelInfo>,
    /// The plans of each batch of camera sizes a call has brought (one size: a single
    /// frame's), the least recently used dropped past `PLANS_KEPT`.
    plans: PlanCache<Vec<(usize, usize)>, Vec<FramePlan>>,
    /// Batch or in turn, by frames per call (measured on the first calls).
    pub(super) batching: Batching,
}

impl Stepp {
    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.stages.gpu
    }
    pub fn config(&self) -> &EngineConfig {
        &self.stages.config
    }
    /// The backbone's architecture (width, depth, heads).
    pub fn vit(&self) -> &VitConfig {
        &self.stages.vit
    }
    /// The precision the backbone runs at (f32 where f16 was asked of an adapter without it).
    pub fn precision(&self) -> Precision {
        self.stages.precision
    }
    /// Whether the WGSL backbone computes the features (else a host backend does).
    pub fn runs_wgsl_backbone(&self) -> bool {
        self.stages.backbone.is_some()
    }
    /// Whether SLIC runs natively on the host.
    pub fn runs_native_slic(&self) -> bool {
        self.stages.native_slic.is_some()
    }
    /// Where pooling, the autoencoder and the cost run.
    pub fn head_placement(&self) -> HeadPlacement {
        match self.stages.host_head {
            Some(_) => HeadPlacement::Host,
            None => HeadPlacement::Gpu,
        }
    }
    /// The GPU SLIC kernel (used where SLIC runs on the GPU).
    pub fn slic_kernel(&self) -> SlicKernel {
        self.stages.slic.kernel
    }
    /// What the engine was opened from, when `from_checkpoint` opened it.
    pub fn info(&self) -> Option<&ModelInfo> {
        self.info.as_ref()
    }
    /// The WGSL backbone (None with a host backend).
    pub(crate) fn wgsl_backbone(&self) -> Option<&Backbone> {
        self.stages.backbone.as_ref()
    }
    /// The host backend computing the features (None with the WGSL backbone).
    pub(crate) fn host_backbone(&self) -> Option<&HostBackbone> {
        self.stages.host_backbone.as_ref()
    }

    /// An engine on the WGSL backbone.
    pub fn new(
        gpu: Arc<Gpu>,
        weights: &VitWeights,
        autoencoder: &Autoencoder,
        config: EngineConfig,
    ) -> Result<Stepp> {
        Self::with_backend(gpu, BackboneSource::Wgpu(weights), autoencoder, config)
    }

    /// An engine that stops after pooling: segment labels and mean features per frame
    /// (`process` with `Want::FEATURES`), the training set's path (one code path with
    /// inference).
    pub fn features_only(
        gpu: Arc<Gpu>,
        source: BackboneSource,
        config: EngineConfig,
    ) -> Result<Stepp> {
        Ok(Stepp {
            stages: Stages::new(gpu, source, config)?,
            info: None,
            plans: PlanCache::new(crate::gpu::plans::PLANS_KEPT),
            batching: Batching::default(),
        })
    }

    /// An engine whose backbone features come from `source`.
    pub fn with_backend(
        gpu: Arc<Gpu>,
        source: BackboneSource,
        autoencoder: &Autoencoder,
        config: EngineConfig,
    ) -> Result<Stepp> {
        let weights = source.weights();
        if autoencoder.input_dim() != weights.config.embed_dim {
            return Err(Error::Config(format!(
                "autoencoder {} takes {}-dim features but the backbone {} makes {}-dim ones",
                autoencoder.source.display(),
                autoencoder.input_dim(),
                weights.source.display(),
                weights.config.embed_dim
            )));
        }
        let mut engine = Self::features_only(gpu, source, config)?;
        engine.stages.add_autoencoder(autoencoder)?;
        Ok(engine)
    }

    /// The plans for a call's frames of these camera sizes (one: a frame alone; several: a
    /// batch through the backbone), built on first use.
    pub(super) fn plans(&self, cameras: &[(usize, usize)]) -> Result<Arc<Vec<FramePlan>>> {
        self.plans.get_or_build(&cameras.to_vec(), || {
            FramePlan::batch(&self.stages, cameras)
        })
    }

    /// Whether calls of `frames` frames go through the backbone as one batch: Some once
    /// decided (`Placement::batch`, `STEPP_BATCH`, or measured on the first calls: see
    /// `engine::batching`), None while still measuring.
    pub fn batches(&self, frames: usize) -> Result<Option<bool>> {
        let c = self.batching.choose(&self.stages, frames)?;
        Ok(match c.timed {
            false => Some(c.batch),
            true => self.batching.chosen(frames),
        })
    }

    /// Whether frames of this camera size are resized and normalised on the GPU.
    pub fn preprocesses_on_gpu(&self, cam_w: usize, cam_h: usize) -> Result<bool> {
        Ok(self.plans(&[(cam_w, cam_h)])?[0].preprocess.is_some())
    }

    /// Replace the autoencoder (same widths) and its calibration: frames submitted from
    /// now on run it, frames already submitted keep the one they were submitted with, and
    /// no frame runs a mix (online adaptation hands its models over this way). The
    /// normalisation follows the new model's statistics unless the engine was opened with
    /// one. Returns the new model's version. With the host head the weights and the
    /// calibration are swapped together under the same lock that frames take them from.
    pub fn set_model(&self, ae: &Autoencoder) -> Result<u64> {
        self.stages.set_model(ae)
    }

    /// The version of the model frames submitted now run (see `set_model`).
    pub fn model_version(&self) -> u64 {
        self.stages.model_version()
    }

    /// The cost settings frames submitted now run with (the model's calibration).
    pub fn cost_settings(&self) -> CostSettings {
        hold(&self.stages.model).cost.clone()
    }

    /// Keep this normalisation across `set_model` (None: each model's statistics decide).
    pub(crate) fn keep_normalize(&self, n: Option<Normalize>) {
        hold(&self.stages.model).normalize = n;
    }
}
