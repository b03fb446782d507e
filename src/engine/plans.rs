//! One camera size's recorded plan, and running frames through plans: a frame is made
//! ready on the host first (`prepare`: resizing where the GPU does not, a host backbone,
//! native SLIC), then submitted (`submit`: preprocessing, the backbone, SLIC and the GPU
//! head in one submission), then read back. Several frames due together form one batch of
//! plans, built together: each frame has its own plan (its own SLIC, head and input
//! buffers), and all of them share one backbone plan that runs them as one batch.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use super::gpu_head::{GpuHead, HeadRun};
use super::results::{SegmentDetails, SegmentFeatures, StageTimes};
use super::stages::{ModelState, Stages};
use crate::error::Result;
use crate::features::backbone::Plan;
use crate::features::gpu_preprocess::{PreprocessPass, preprocess_pass};
use crate::features::preprocess::{RgbImage, RgbView, normalize, resize_view};
use crate::features::vit::PATCH;
use crate::gpu::{Step, hold};
use crate::head::HeadFrame;
use crate::segments::slic::SlicPlan;

pub(super) struct FramePlan {
    /// Its image in the backbone plan's batch.
    pub index: usize,
    /// The WGSL backbone's plan (None with a host backbone), shared by the frames of its
    /// batch.
    pub backbone: Option<Arc<Plan>>,
    /// Resize + normalise on the GPU from the camera's RGB8 bytes, when nothing on the host
    /// needs the resized image (a WGSL backbone and SLIC on the GPU).
    pub preprocess: Option<PreprocessPass>,
    /// GPU SLIC's plan, also where native SLIC's labels go for the GPU head; None with
    /// native SLIC and the host head (nothing on the GPU reads labels).
    pub slic: Option<Arc<SlicPlan>>,
    /// The head on the GPU; None when the host runs it.
    pub head: Option<GpuHead>,
    pub capacity: usize,
    /// Held from writing a frame's input to reading its results, so that concurrent callers
    /// cannot mix frames in the shared buffers (nor in the backbone's and SLIC's plans,
    /// whose own locks are taken after this one, always in that order). It guards the host
    /// head's buffers and last results (empty with the GPU head).
    pub busy: Mutex<HeadFrame>,
}

impl FramePlan {
    /// The plans of a batch of frames of these camera sizes (one frame: a batch of one),
    /// sharing one backbone plan for them all.
    pub fn batch(st: &Stages, cameras: &[(usize, usize)]) -> Result<Vec<FramePlan>> {
        let s = st.config.size;
        let backbone = match &st.backbone {
            Some(b) => Some(b.plan_batch(s, s, cameras.len())?),
            None => None,
        };
        cameras
            .iter()
            .enumerate()
            .map(|(index, &camera)| Self::build(st, camera, index, backbone.clone()))
            .collect()
    }

    fn build(
        st: &Stages,
        (cam_w, cam_h): (usize, usize),
        index: usize,
        backbone: Option<Arc<Plan>>,
    ) -> Result<FramePlan> {
        let gpu = &*st.gpu;
        let s = st.config.size;
        // Native SLIC's labels go to the GPU only for the GPU head; each frame of a batch
        // has SLIC buffers of its own.
        let slic = match (&st.native_slic, &st.host_head) {
            (Some(_), Some(_)) => None,
            _ => Some(st.slic.plan_slot(s, s, index)?),
        };
        let preprocess = match (&backbone, &slic) {
            // (a camera buffer over the binding limit stays on the host path)
            (Some(b), Some(slic))
                if st.native_slic.is_none()
                    && st.config.placement.gpu_preprocessing
                    && (cam_w * cam_h * 3) as u64 <= gpu.limits.max_storage_buffer_binding_size =>
            {
                Some(preprocess_pass(
                    gpu,
                    (cam_w, cam_h),
                    (s, s),
                    &b.inputs[index],
                    &slic.rgb,
                )?)
            }
            _ => None,
        };
        let min_size = st.config.slic.min_size(s, s).max(1) as usize;
        let capacity = (s * s / min_size + 1).min(s * s);
        let head = match (&st.host_head, &slic) {
            (None, Some(slic)) => Some(GpuHead::record(
                st,
                backbone.as_ref().map(|b| &b.features[index]),
                slic,
                capacity,
                (cam_w, cam_h),
            )?),
            _ => None,
        };
        Ok(FramePlan {
            index,
            backbone,
            preprocess,
            slic,
            head,
            capacity,
            busy: Mutex::new(HeadFrame::default()),
        })
    }

    /// Whether a frame of this plan has work for the GPU (a WGSL backbone, GPU SLIC, the
    /// GPU head); with a host backbone, native SLIC and the host head it has none.
    pub fn uses_gpu(&self) -> bool {
        self.backbone.is_some() || self.slic.is_some() || self.head.is_some()
    }
}

/// A frame made ready on the host, before any shared GPU buffer is touched (all empty when
/// the GPU preprocesses).
#[derive(Default)]
pub(super) struct Prepared {
    /// The resized image (None when the GPU resizes).
    pub small: Option<RgbImage>,
    /// The backbone's normalised input (WGSL backbone), its features (host backbone), or
    /// nothing (the GPU preprocesses).
    pub input: Vec<f32>,
    pub preprocess_ms: f64,
    /// Time in the host backbone (0 with the WGSL one; a batch's shared equally).
    pub host_backbone_ms: f64,
    /// Segment labels and their count, when SLIC runs natively on the host.
    pub segments: Option<(Vec<u32>, u32)>,
    pub native_slic_ms: f64,
}

/// Resize and normalise (and run a host backbone and native SLIC) each frame: work that
/// needs no shared buffer, so concurrent callers overlap here. Nothing for a frame the GPU
/// preprocesses. With `batched`, a host backbone runs the frames as one batch.
pub(super) fn prepare(
    st: &Stages,
    plans: &[FramePlan],
    images: &[RgbView],
    batched: bool,
) -> Result<Vec<Prepared>> {
    let s = st.config.size;
    let mut frames: Vec<Prepared> = plans
        .iter()
        .zip(images)
        .map(|(plan, &img)| {
            if plan.preprocess.is_some() {
                return Prepared::default();
            }
            let t = Instant::now();
            let small = resize_view(img, s, s);
            let input = normalize(&small);
            Prepared {
                small: Some(small),
                input,
                preprocess_ms: t.elapsed().as_secs_f64() * 1e3,
                ..Default::default()
            }
        })
        .collect();
    if let Some(host) = &st.host_backbone {
        if batched && frames.len() > 1 {
            let t = Instant::now();
            let inputs: Vec<&[f32]> = frames.iter().map(|f| f.input.as_slice()).collect();
            let features = host.features_batch(&inputs, s, s)?;
            let share = t.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
            for (f, features) in frames.iter_mut().zip(features) {
                f.input = features;
                f.host_backbone_ms = share;
            }
        } else {
            for f in &mut frames {
                let t = Instant::now();
                f.input = host.features(&f.input, s, s)?;
                f.host_backbone_ms = t.elapsed().as_secs_f64() * 1e3;
            }
        }
    }
    if let Some(slic) = &st.native_slic {
        for f in &mut frames {
            let t = Instant::now();
            let small = f
                .small
                .as_ref()
                .expect("native SLIC's frames are resized here");
            f.segments = Some(slic.segment(&small.data, s, s)?);
            f.native_slic_ms = t.elapsed().as_secs_f64() * 1e3;
        }
    }
    Ok(frames)
}

/// The locks one submission holds: each frame's plan's (in the batch's order), then their
/// backbone plan's, then each frame's SLIC plan's (in order), so that callers with frames
/// of any sizes, alone or batched, take them in one order.
pub(super) struct Held<'a> {
    /// The host head's buffers and last results, per frame.
    pub heads: Vec<MutexGuard<'a, HeadFrame>>,
    _backbone: Option<MutexGuard<'a, ()>>,
    _slic: Vec<MutexGuard<'a, ()>>,
}

pub(super) fn hold_frames(plans: &[FramePlan]) -> Held<'_> {
    let heads = plans.iter().map(|p| hold(&p.busy)).collect();
    Held {
        heads,
        _backbone: plans
            .first()
            .and_then(|p| p.backbone.as_ref())
            .map(|b| hold(&b.busy)),
        _slic: plans
            .iter()
            .filter_map(|p| p.slic.as_ref().map(|s| hold(&s.busy)))
            .collect(),
    }
}

/// One frame of a submission.
pub(super) struct Frame<'a> {
    pub plan: &'a FramePlan,
    pub img: RgbView<'a>,
    pub prepared: &'a Prepared,
}

/// The model's lock, held for a submission of the frames' heads: their calibration is
/// brought up to the model's first (written before the submission, so each frame sees the
/// weights and the calibration of one version).
fn model_for<'a>(st: &'a Stages, frames: &[Frame]) -> MutexGuard<'a, ModelState> {
    let m = hold(&st.model);
    for f in frames {
        if let Some(h) = &f.plan.head {
            h.follow(&st.gpu, &m);
        }
    }
    m
}

/// Run the frames' GPU part in one submission: each frame's inputs (preprocessed on the
/// GPU or written from the host), the backbone once for all of them, then each frame's
/// SLIC and `run` of its GPU head (nothing for the host head). The caller holds
/// `hold_frames(plans)` until it has read the results back. With `stream_to` (one frame), its
/// cost image is copied there in the same submission, which is returned without waiting
/// (frames in flight; the caller may release the hold). With `times` (one per frame), each
/// stage is submitted and waited for on its own. Returns the model version the heads ran.
pub(super) fn submit(
    st: &Stages,
    frames: &[Frame],
    run: HeadRun,
    times: Option<&mut [StageTimes]>,
    stream_to: Option<&wgpu::Buffer>,
) -> Result<(Option<wgpu::SubmissionIndex>, u64)> {
    let gpu = &*st.gpu;
    let mut preprocess: Vec<&[Step]> = vec![];
    let mut slic: Vec<&[Step]> = vec![];
    for f in frames {
        // Where the backbone's and SLIC's inputs come from: the GPU's preprocessing pass
        // (from the camera image itself), or the host's prepared frame.
        match (&f.plan.preprocess, &f.plan.slic) {
            (Some(pass), Some(s)) => {
                pass.write(gpu, f.img)?;
                st.slic.write_seeds(s);
                preprocess.push(std::slice::from_ref(&pass.step));
                slic.push(&s.steps);
            }
            _ => {
                write_host_backbone(st, f.plan, f.prepared)?;
                slic.push(write_host_slic(st, f.plan, f.prepared)?);
            }
        }
    }
    // every frame of a batch shares one backbone plan: it runs once
    let backbone = frames
        .first()
        .and_then(|f| f.plan.backbone.as_ref())
        .map_or(&[][..], |p| &p.steps[..]);
    let heads: Vec<&[Step]> = frames
        .iter()
        .map(|f| f.plan.head.as_ref().map_or(&[][..], |h| h.steps(run)))
        .collect();
    let count_copy = |enc: &mut wgpu::CommandEncoder| {
        for f in frames {
            if let (Some(h), Some(s)) = (&f.plan.head, &f.plan.slic) {
                enc.copy_buffer_to_buffer(&s.count, (s.count_index * 4) as u64, &h.rows, 0, 4);
            }
        }
    };
    let has_gpu_head = frames.iter().any(|f| f.plan.head.is_some());
    let Some(times) = times else {
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        encode(gpu, &mut enc, &preprocess);
        gpu.encode_into(&mut enc, backbone);
        encode(gpu, &mut enc, &slic);
        count_copy(&mut enc);
        encode(gpu, &mut enc, &heads);
        if let (Some(slot), [f]) = (stream_to, frames)
            && let Some(h) = &f.plan.head
        {
            enc.copy_buffer_to_buffer(&h.cost_image, 0, slot, 0, slot.size());
        }
        let (idx, version) = {
            let model = model_for(st, frames);
            (gpu.queue.submit([enc.finish()]), model.version)
        };
        if stream_to.is_some() {
            return Ok((Some(idx), version));
        }
        gpu.wait("processing a frame", Some(idx))?;
        return Ok((None, version));
    };
    // Each stage on its own, its time shared among the frames of the batch.
    let share = 1e3 / frames.len() as f64;
    let p = Instant::now();
    run_parts(gpu, "preprocessing", &preprocess)?;
    let pre = p.elapsed().as_secs_f64() * share;
    let a = Instant::now();
    gpu.run("backbone", backbone)?;
    let b = Instant::now();
    run_parts(gpu, "SLIC", &slic)?;
    let c = Instant::now();
    let version = if has_gpu_head {
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        count_copy(&mut enc);
        encode(gpu, &mut enc, &heads);
        let (idx, version) = {
            let model = model_for(st, frames);
            (gpu.queue.submit([enc.finish()]), model.version)
        };
        gpu.wait("pooling, autoencoder and cost", Some(idx))?;
        version
    } else {
        // (the host head takes its model itself, after this)
        st.model_version()
    };
    let d = Instant::now();
    for (t, f) in times.iter_mut().zip(frames) {
        t.preprocess = f.prepared.preprocess_ms + pre;
        t.backbone = (b - a).as_secs_f64() * share + f.prepared.host_backbone_ms;
        t.slic = (c - b).as_secs_f64() * share + f.prepared.native_slic_ms;
        t.head = (d - c).as_secs_f64() * share;
        t.batched = frames.len();
    }
    Ok((None, version))
}

fn encode(gpu: &crate::gpu::Gpu, enc: &mut wgpu::CommandEncoder, parts: &[&[Step]]) {
    for part in parts {
        gpu.encode_into(enc, part);
    }
}

/// Several frames' steps of one stage in one submission, waited for.
fn run_parts(gpu: &crate::gpu::Gpu, what: &str, parts: &[&[Step]]) -> Result<()> {
    if parts.iter().all(|p| p.is_empty()) {
        return Ok(());
    }
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    encode(gpu, &mut enc, parts);
    let idx = gpu.queue.submit([enc.finish()]);
    gpu.wait(what, Some(idx))
}

/// The host-resized input for the WGSL backbone (into the frame's image of the batch), or
/// a host backbone's features straight into the GPU head's features buffer.
fn write_host_backbone(st: &Stages, plan: &FramePlan, frame: &Prepared) -> Result<()> {
    match (&st.backbone, &plan.backbone) {
        (Some(b), Some(p)) => b.write_input_at(p, plan.index, &frame.input),
        _ => {
            if let Some(h) = &plan.head {
                st.gpu
                    .queue
                    .write_buffer(&h.features, 0, bytemuck::cast_slice(&frame.input));
            }
            Ok(())
        }
    }
}

/// The host-resized image for GPU SLIC (its steps), or native SLIC's labels in the
/// place of the GPU's (no steps; nowhere, with the host head).
fn write_host_slic<'p>(st: &Stages, plan: &'p FramePlan, frame: &Prepared) -> Result<&'p [Step]> {
    let Some(slic) = &plan.slic else {
        return Ok(&[]);
    };
    Ok(match &frame.segments {
        Some((labels, count)) => {
            let q = &st.gpu.queue;
            q.write_buffer(&slic.segments, 0, bytemuck::cast_slice(labels));
            q.write_buffer(
                &slic.count,
                (slic.count_index * 4) as u64,
                bytemuck::bytes_of(count),
            );
            &[]
        }
        None => {
            if let Some(small) = &frame.small {
                st.slic.write_frame(slic, &small.data)?;
            }
            &slic.steps
        }
    })
}

/// The frame's backbone features, read back from its image of the batch (WGSL backbone).
pub(super) fn read_backbone_features(st: &Stages, plan: &FramePlan) -> Result<Option<Vec<f32>>> {
    let s = st.config.size;
    let bytes = ((s / PATCH) * (s / PATCH) * st.vit.embed_dim * 4) as u64;
    plan.backbone
        .as_ref()
        .map(|p| st.gpu.read::<f32>(&p.features[plan.index], bytes))
        .transpose()
}

/// The frame's segment labels (size x size) and segment count, from GPU SLIC's plan.
pub(super) fn read_labels(st: &Stages, plan: &FramePlan) -> Result<(Vec<u32>, usize)> {
    let s = st.config.size;
    let gpu = &*st.gpu;
    let slic = plan
        .slic
        .as_ref()
        .expect("labels are read back where SLIC's plan is on the GPU");
    let labels = gpu.read::<u32>(&slic.segments, (s * s * 4) as u64)?;
    let count = gpu.read::<u32>(&slic.count, ((slic.count_index + 1) * 4) as u64)?[slic.count_index]
        as usize;
    Ok((labels, count.min(plan.capacity)))
}

/// The last frame's segments: from the GPU head's buffers, or the host head's `head`.
pub(super) fn read_segments(
    st: &Stages,
    plan: &FramePlan,
    head: &HeadFrame,
) -> Result<SegmentDetails> {
    let Some(gpu_head) = &plan.head else {
        return Ok(SegmentDetails {
            labels: head.labels.clone(),
            count: head.count,
            errors: head.errors.clone(),
            cells: head.pooled.counts.clone(),
        });
    };
    let (labels, count) = read_labels(st, plan)?;
    let gpu = &*st.gpu;
    let errors = gpu.read::<f32>(&gpu_head.errors, (plan.capacity * 4) as u64)?[..count].to_vec();
    let cells = gpu.read::<u32>(&gpu_head.counts, (plan.capacity * 4) as u64)?[..count].to_vec();
    Ok(SegmentDetails {
        labels,
        count,
        errors,
        cells,
    })
}

/// The frame's superpixels and pooled features, from its GPU head or the host head's
/// `head`.
pub(super) fn read_features(
    st: &Stages,
    plan: &FramePlan,
    head: &HeadFrame,
) -> Result<SegmentFeatures> {
    let dim = st.vit.embed_dim;
    let Some(gpu_head) = &plan.head else {
        return Ok(SegmentFeatures {
            size: st.config.size,
            labels: head.labels.clone(),
            count: head.count,
            dim,
            means: head.pooled.all_means(dim),
            cells: head.pooled.counts.clone(),
        });
    };
    let (labels, count) = read_labels(st, plan)?;
    let gpu = &*st.gpu;
    let means =
        gpu.read::<f32>(&gpu_head.means, (plan.capacity * dim * 4) as u64)?[..count * dim].to_vec();
    let cells = gpu.read::<u32>(&gpu_head.counts, (plan.capacity * 4) as u64)?[..count].to_vec();
    Ok(SegmentFeatures {
        size: st.config.size,
        labels,
        count,
        dim,
        means,
        cells,
    })
}
