//! The head on the host, for CPU adapters: segment pooling, the autoencoder's reconstruction
//! error per segment, the cost normalisation and painting the cost image at the camera's
//! resolution, with no GPU dispatch. On lavapipe the GPU head cost a fixed time a frame
//! (most of it painting a 1280x720 image through the software rasteriser's dispatch) that
//! at 224 px was half of ONNX Runtime's backbone; here the same work is a few ms (the
//! book's Performance chapter, "The CPU-only frame", has the figures). The
//! numbers are the GPU head's within f32 rounding (tested against it and against the CPU
//! twins); each camera size keeps its buffers between frames (`HeadFrame`).
//!
//! Only segments present on the feature grid go through the autoencoder: an absent one's
//! cost never reads its error (`cost::segment_costs`), and the error it reports is that of
//! an all-zero mean, the GPU's value for it, worked out once per autoencoder.

use crate::autoencoder::native::{NativeAutoencoder, Scratch};
use crate::cost::native::{CostLabels, PaintScratch, paint_into};
use crate::cost::{CostSettings, segment_costs_into};
use crate::error::Result;
use crate::gpu::Gpu;
use crate::segments::pooling::{FeatureGrid, Labels, Pooled};

/// Where pooling, the autoencoder and the cost run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadPlacement {
    /// Recorded into the frame's GPU submission (real GPUs).
    Gpu,
    /// On the host after the backbone and SLIC (CPU adapters, whose "GPU" is these cores).
    Host,
}

impl HeadPlacement {
    pub const ALL: [HeadPlacement; 2] = [HeadPlacement::Gpu, HeadPlacement::Host];

    pub fn name(self) -> &'static str {
        match self {
            HeadPlacement::Gpu => "gpu",
            HeadPlacement::Host => "host",
        }
    }

    /// `STEPP_HEAD=gpu|host` overrides; otherwise the host on CPU adapters, the GPU elsewhere.
    pub fn for_adapter(gpu: &Gpu) -> Result<HeadPlacement> {
        gpu.pick(
            "STEPP_HEAD",
            (&Self::ALL, Self::name),
            ("head", None, None),
            (HeadPlacement::Host, HeadPlacement::Gpu),
        )
    }
}

/// The head's threads, shared by every camera size. The model (the autoencoder laid out
/// for the CPU and its cost settings) comes with each frame: the engine keeps it behind
/// its model lock, where `Stepp::set_model` replaces the whole of it and a frame takes one
/// version of it whole.
pub struct HostHead {
    threads: usize,
}

/// One camera size's buffers, and the last frame's segments and their results (what
/// `SegmentDetails` reads). Held under that size's plan lock.
#[derive(Default)]
pub struct HeadFrame {
    /// Labels at the SLIC resolution (size x size), 0..count-1.
    pub labels: Vec<u32>,
    pub count: usize,
    /// The pooled means of the present segments and every segment's cell count.
    pub pooled: Pooled,
    /// Reconstruction error per segment (count of them).
    pub errors: Vec<f32>,
    present_errors: Vec<f32>,
    seg_cost: Vec<f32>,
    ae: Scratch,
    paint: PaintScratch,
}

impl Default for HostHead {
    /// As many threads as the host has cores.
    fn default() -> HostHead {
        HostHead {
            threads: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
        }
    }
}

impl HostHead {
    /// Pool the frame's features (grid cells x dim, row-major over a side/14 square grid)
    /// over the labels already in `f` (side x side).
    pub fn pool(&self, f: &mut HeadFrame, features: &[f32], side: usize, dim: usize) {
        let g = side / crate::features::vit::PATCH;
        f.pooled.pool(
            &Labels {
                segments: &f.labels,
                w: side,
                h: side,
            },
            &FeatureGrid {
                features,
                gw: g,
                gh: g,
                dim,
            },
            f.count,
        );
    }

    /// After `pool`: every present segment's reconstruction error, the costs, and the cost
    /// image painted into `out` (out_w x out_h).
    pub fn paint(
        &self,
        (ae, cost): (&NativeAutoencoder, &CostSettings),
        f: &mut HeadFrame,
        side: usize,
        out: &mut [f32],
        size: (usize, usize),
    ) {
        let HeadFrame {
            labels,
            pooled,
            errors,
            present_errors,
            seg_cost,
            ae: scratch,
            paint,
            ..
        } = f;
        present_errors.clear();
        present_errors.resize(pooled.present.len(), 0.0);
        ae.errors_into(&pooled.means, present_errors, scratch);
        errors.clear();
        errors.resize(pooled.counts.len(), ae.zero_error());
        for (&s, &e) in pooled.present.iter().zip(present_errors.iter()) {
            errors[s as usize] = e;
        }
        segment_costs_into(errors, &pooled.counts, cost, seg_cost);
        paint_into(
            &CostLabels {
                segments: labels,
                w: side,
                h: side,
                seg_cost,
                fallback: cost.absent_cost,
            },
            out,
            size,
            cost.bilinear,
            self.threads,
            paint,
        );
    }
}
