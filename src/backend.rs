//! Who computes the backbone features: the engine's own WGSL kernels (`wgpu`, default),
//! ONNX Runtime on the exported graph (`onnx`), or the CPU reference kernels (`cpu`:
//! slow and exact, for tests and machines without an adapter). Everything after the
//! backbone does not care which produced the features.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::features::Backbone;
use crate::features::cpu;
use crate::features::vit::{VitWeights, check_input_size};
use crate::gpu::{Gpu, PlanCache, Precision};
use crate::onnx::runtime::OrtBackbone;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum BackendKind {
    Wgpu,
    Onnx,
    Cpu,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Wgpu => "wgpu",
            BackendKind::Onnx => "onnx",
            BackendKind::Cpu => "cpu",
        }
    }
}

/// What `--backend` asks for: a backend, or `auto`, the fastest one this machine has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    Auto,
    Wgpu,
    Onnx,
    Cpu,
}

impl BackendChoice {
    /// The backend named, when one is (not `auto`).
    pub fn named(self) -> Option<BackendKind> {
        match self {
            BackendChoice::Auto => None,
            BackendChoice::Wgpu => Some(BackendKind::Wgpu),
            BackendChoice::Onnx => Some(BackendKind::Onnx),
            BackendChoice::Cpu => Some(BackendKind::Cpu),
        }
    }

    /// The backend to run, and one line saying which and why. `auto`: the WGSL backbone on
    /// a real GPU; on a CPU adapter (lavapipe), ONNX Runtime when its library can be loaded
    /// (its CPU kernels run the backbone an order of magnitude faster than WGSL on lavapipe:
    /// the book's Performance chapter), else WGSL.
    pub fn resolve(self, gpu: &Gpu) -> (BackendKind, String) {
        let adapter = &gpu.info.name;
        let chosen = |k: BackendKind, why: String| (k, format!("backend: {} ({why})", k.name()));
        if let Some(k) = self.named() {
            return chosen(k, format!("--backend {}", k.name()));
        }
        match self {
            BackendChoice::Auto if !gpu.is_cpu_adapter() => chosen(
                BackendKind::Wgpu,
                format!("auto: {adapter} is a GPU, the WGSL kernels run there"),
            ),
            _ => match crate::onnx::runtime::version() {
                Ok(v) => chosen(
                    BackendKind::Onnx,
                    format!(
                        "auto: {adapter} is a CPU adapter and ONNX Runtime {v} is here, ~12x faster on a CPU; --backend wgpu to use the WGSL kernels"
                    ),
                ),
                Err(e) => chosen(
                    BackendKind::Wgpu,
                    format!(
                        "auto: {adapter} is a CPU adapter, but ONNX Runtime, ~12x faster there, cannot be loaded: {e}"
                    ),
                ),
            },
        }
    }
}

/// A backbone that runs off the engine's GPU pipeline and hands features back to the host.
pub enum HostBackbone {
    Onnx {
        weights: Arc<VitWeights>,
        precision: Precision,
        threads: usize,
        /// By (height, width, images per run).
        sessions: PlanCache<(usize, usize, usize), OrtBackbone>,
    },
    Cpu(Arc<VitWeights>),
}

impl HostBackbone {
    pub fn new(
        kind: BackendKind,
        weights: Arc<VitWeights>,
        precision: Precision,
    ) -> Result<HostBackbone> {
        match kind {
            BackendKind::Onnx => Ok(HostBackbone::Onnx {
                weights,
                precision,
                threads: std::thread::available_parallelism()
                    .map(|n| n.get())
                    .unwrap_or(1),
                sessions: PlanCache::new(crate::gpu::plans::PLANS_KEPT),
            }),
            BackendKind::Cpu => Ok(HostBackbone::Cpu(weights)),
            BackendKind::Wgpu => Err(Error::Config(
                "the wgpu backbone runs inside the GPU pipeline".into(),
            )),
        }
    }

    pub fn session(&self, h: usize, w: usize) -> Result<Option<Arc<OrtBackbone>>> {
        self.session_batch(h, w, 1)
    }

    /// ONNX Runtime's session for `batch` inputs of h x w per run (None for `cpu`).
    pub fn session_batch(
        &self,
        h: usize,
        w: usize,
        batch: usize,
    ) -> Result<Option<Arc<OrtBackbone>>> {
        let HostBackbone::Onnx {
            weights,
            precision,
            threads,
            sessions,
        } = self
        else {
            return Ok(None);
        };
        sessions
            .get_or_build(&(h, w, batch), || {
                OrtBackbone::batched(weights, (h, w), *precision, *threads, batch)
            })
            .map(Some)
    }

    /// (grid_h * grid_w, D) features of a normalised (3, h, w) input.
    pub fn features(&self, image: &[f32], h: usize, w: usize) -> Result<Vec<f32>> {
        check_input_size(h, w)?;
        match self {
            HostBackbone::Onnx { .. } => self.session(h, w)?.unwrap().features(image),
            HostBackbone::Cpu(weights) => {
                if image.len() != 3 * h * w {
                    return Err(Error::Input(format!(
                        "backbone input has {} values, expected 3x{h}x{w}",
                        image.len()
                    )));
                }
                Ok(cpu::forward(weights, image, h, w))
            }
        }
    }

    /// The features of several normalised (3, h, w) inputs: one run of a batched session
    /// with ONNX Runtime; the CPU reference runs them in turn (it is the twin, not a fast
    /// path).
    pub fn features_batch(&self, images: &[&[f32]], h: usize, w: usize) -> Result<Vec<Vec<f32>>> {
        check_input_size(h, w)?;
        match self {
            HostBackbone::Onnx { .. } => self
                .session_batch(h, w, images.len())?
                .expect("an onnx session")
                .features_batch(images),
            HostBackbone::Cpu(_) => images.iter().map(|i| self.features(i, h, w)).collect(),
        }
    }
}

/// Features of one input with the chosen backend (the `stepp features` path).
pub fn features(
    kind: BackendKind,
    weights: &Arc<VitWeights>,
    precision: Precision,
    gpu: impl FnOnce() -> Result<Arc<Gpu>>,
    image: &[f32],
    h: usize,
    w: usize,
) -> Result<Vec<f32>> {
    match kind {
        BackendKind::Wgpu => Backbone::new(gpu()?, weights, precision)?.features(image, h, w),
        other => HostBackbone::new(other, weights.clone(), precision)?.features(image, h, w),
    }
}
