//! The head on the GPU: segment pooling, the autoencoder's reconstruction error per
//! segment and the cost painted at the camera's resolution, recorded once per camera size
//! with its plan and replayed in each frame's submission after the backbone and SLIC, so
//! that only the cost image comes back. The cost kernels' calibration follows the model:
//! it is rewritten before a submission whenever `set_model` has changed it since.

use std::sync::atomic::{AtomicU64, Ordering};

use super::stages::{ModelState, Stages};
use crate::cost::gpu::{CostInputs, CostUniform, cost_pass};
use crate::error::Result;
use crate::features::vit::PATCH;
use crate::gpu::{Gpu, Step};
use crate::segments::pooling::{PoolingInputs, pooling_pass, pooling_shader};
use crate::segments::slic::SlicPlan;

/// How much of the head a submission runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum HeadRun {
    /// Pooling, the autoencoder and the cost.
    Whole,
    /// Pooling alone (segment features, no cost).
    Pooling,
}

/// Pooling, the autoencoder and the cost, recorded for the GPU.
pub(super) struct GpuHead {
    /// (grid cells x dim) f32 features: the backbone plan's, or the engine's own buffer
    /// that a host backbone's features are written into.
    pub features: wgpu::Buffer,
    steps: Vec<Step>,
    /// The first `pool_steps` of `steps` are the pooling; the rest the autoencoder and cost.
    pool_steps: usize,
    pub cost_image: wgpu::Buffer,
    /// The cost kernels' uniform block and its contents; its calibration is rewritten
    /// (under the model's lock, before a frame's submission) when the model has changed
    /// since `cost_version`.
    cost_params: Option<(wgpu::Buffer, CostUniform)>,
    cost_version: AtomicU64,
    pub errors: wgpu::Buffer,
    pub counts: wgpu::Buffer,
    /// Pooled mean feature per segment (capacity x dim).
    pub means: wgpu::Buffer,
    /// rows[0] caps the autoencoder's rows at the frame's segment count.
    pub rows: wgpu::Buffer,
    _keep: Vec<wgpu::Buffer>,
}

impl GpuHead {
    /// The head over `capacity` segments of `slic`'s labels and `backbone_features` (None:
    /// a host backbone's, written into a buffer of the head's own), painting a cam_w x
    /// cam_h cost image; pooling alone for an engine without an autoencoder.
    pub fn record(
        st: &Stages,
        backbone_features: Option<&wgpu::Buffer>,
        slic: &SlicPlan,
        capacity: usize,
        (cam_w, cam_h): (usize, usize),
    ) -> Result<GpuHead> {
        let gpu = &*st.gpu;
        let s = st.config.size;
        let dim = st.vit.embed_dim;
        let features = match backbone_features {
            Some(f) => f.clone(),
            None => gpu.storage_buffer(
                "host backbone features",
                ((s / PATCH) * (s / PATCH) * dim * 4) as u64,
            ),
        };
        let pool = pooling_pass(
            gpu,
            pooling_shader(gpu),
            &PoolingInputs {
                segments: &slic.segments,
                label_size: (s, s),
                features: &features,
                grid: (s / PATCH, s / PATCH),
                dim,
                seg_count: (&slic.count, slic.count_index),
            },
            capacity,
        )?;
        // The segment count sits at `count_index` of the SLIC prefix-sum buffer; the matmul
        // kernels read their cap at index 0, so each frame copies it there on the GPU.
        let rows = gpu.storage_buffer("segment count", 4);
        let pool_steps = pool.steps.len();
        let mut steps = pool.steps;
        let mut keep = pool.keep;
        let (model_version, settings) = {
            let m = crate::gpu::hold(&st.model);
            (m.version, m.cost.clone())
        };
        let (cost_image, errors, cost_params) = match &st.autoencoder {
            Some(autoencoder) => {
                let ae = autoencoder.pass(&pool.means, capacity, &rows)?;
                let cost = cost_pass(
                    gpu,
                    &settings,
                    &CostInputs {
                        errors: &ae.errors,
                        counts: &pool.counts,
                        seg_count: &slic.count,
                        count_index: slic.count_index,
                        segments: &slic.segments,
                        label_size: (s, s),
                        capacity,
                    },
                    (cam_w, cam_h),
                )?;
                steps.extend(ae.steps);
                steps.extend(cost.steps);
                keep.extend(ae.keep);
                keep.extend([ae.reconstruction, cost.seg_cost]);
                (
                    cost.cost_image,
                    ae.errors,
                    Some((cost.uniform, cost.params)),
                )
            }
            None => (
                gpu.storage_buffer("no cost image", 4),
                gpu.storage_buffer("no errors", 4),
                None,
            ),
        };
        Ok(GpuHead {
            features,
            steps,
            pool_steps,
            cost_image,
            cost_params,
            cost_version: AtomicU64::new(model_version),
            errors,
            counts: pool.counts,
            means: pool.means,
            rows,
            _keep: keep,
        })
    }

    /// The steps a submission records for `run`.
    pub fn steps(&self, run: HeadRun) -> &[Step] {
        match run {
            HeadRun::Whole => &self.steps,
            HeadRun::Pooling => &self.steps[..self.pool_steps],
        }
    }

    /// Bring the cost kernels' calibration up to the model `m` (held by the caller through
    /// the submission, so the frame sees the weights and the calibration of one version).
    pub fn follow(&self, gpu: &Gpu, m: &ModelState) {
        if self.cost_version.load(Ordering::Relaxed) != m.version
            && let Some((buf, params)) = &self.cost_params
        {
            let mut p = *params;
            p.set_settings(&m.cost);
            gpu.queue.write_buffer(buf, 0, bytemuck::bytes_of(&p));
            self.cost_version.store(m.version, Ordering::Relaxed);
        }
    }
}
