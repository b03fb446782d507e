//! The engine's frame on the host head (CPU adapters, whose "GPU" is the host's own
//! cores): after the frame's GPU part, if it has one (a WGSL backbone, GPU SLIC), what the
//! head needs is read back, and pooling, the autoencoder and the cost run here
//! (`crate::head`), with one version of the model taken whole at the start.

use std::time::Instant;

use super::plans::{FramePlan, Prepared, read_backbone_features, read_labels};
use super::results::{CostFrame, StageTimes};
use super::stages::Stages;
use crate::error::Result;
use crate::features::preprocess::RgbView;
use crate::head::HeadFrame;

/// Finish one frame on the host head, under its plan's hold (`head` is its guarded
/// state), its GPU part already run (`plans::submit`): the features and labels read back
/// where the GPU made them, then pooling and, with `paint`, the cost image. `times` has
/// the GPU part's stages already (or none, where the frame had no GPU part).
pub(super) fn finish(
    st: &Stages,
    (plan, head): (&FramePlan, &mut HeadFrame),
    img: RgbView,
    frame: Prepared,
    times: Option<&mut StageTimes>,
    paint: bool,
) -> Result<Option<CostFrame>> {
    let host = st.host_head.as_ref().expect("no GPU head: the host's");
    let s = st.config.size;
    let dim = st.vit.embed_dim;
    let r = Instant::now();
    let gpu_features = read_backbone_features(st, plan)?;
    (head.labels, head.count) = match frame.segments {
        Some((labels, n)) => (labels, n as usize),
        None => read_labels(st, plan)?,
    };
    let readback_ms = r.elapsed().as_secs_f64() * 1e3;
    let h = Instant::now();
    host.pool(
        head,
        gpu_features.as_deref().unwrap_or(&frame.input),
        s,
        dim,
    );
    let cost = if paint {
        // One version of the model, whole: the lock is held only to take it.
        let (model, ae, settings) = {
            let m = crate::gpu::hold(&st.model);
            (m.version, m.native.clone(), m.cost.clone())
        };
        let ae = ae.expect("a painting engine's host head has its autoencoder");
        let mut cost = vec![0.0; img.width * img.height];
        host.paint(
            (&ae, &settings),
            head,
            s,
            &mut cost,
            (img.width, img.height),
        );
        Some(CostFrame {
            width: img.width,
            height: img.height,
            cost,
            model,
        })
    } else {
        None
    };
    if let Some(t) = times {
        if !plan.uses_gpu() {
            t.preprocess = frame.preprocess_ms;
            t.backbone = frame.host_backbone_ms;
            t.slic = frame.native_slic_ms;
        }
        t.head = h.elapsed().as_secs_f64() * 1e3;
        t.readback = readback_ms;
    }
    Ok(cost)
}
