//! Frames in flight: `FrameStream`, for a stream of one camera's images.

use std::sync::Arc;

use super::call::check_image;
use super::gpu_head::HeadRun;
use super::host_head;
use super::plans::{Frame, FramePlan, hold_frames, prepare, submit};
use super::results::CostFrame;
use super::stepp::Stepp;
use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;
use crate::gpu::Gpu;

/// Frames in flight at most.
const IN_FLIGHT: usize = 2;

/// Two frames in flight. `push` prepares frame N on the host (resize, a host backbone,
/// native SLIC) while the GPU still runs N-1, then hands back N-2's cost image, whose
/// readback was mapped asynchronously, and submits N without waiting for it. Each frame's
/// submission copies its cost image into one of two readback buffers, so the next frame may
/// overwrite the plan's buffers as soon as the queue reaches it: one queue runs submissions
/// in order, which is also why the plan itself needs no second copy. The plan's locks are
/// held per submission only, so other callers of the engine interleave safely. The costs are
/// those of `process` frame by frame (tested). With the host head (CPU adapters, where the
/// "GPU" is the host's own cores and nothing runs beside it) each push finishes its frame,
/// and the stream only keeps its cost image back for two pushes, so callers see the same
/// order and delay; a push that fails loses no other frame.
pub struct FrameStream<'a> {
    engine: &'a Stepp,
    /// The camera size's plan (a batch of one).
    plans: Arc<Vec<FramePlan>>,
    size: (usize, usize),
    /// The GPU head's readback buffers (none with the host head).
    slots: Vec<wgpu::Buffer>,
    /// The frames submitted (or finished on the host) and not yet handed back.
    pending: std::collections::VecDeque<InFlight>,
    /// A finished frame not yet handed back because the push that took it failed after
    /// taking it: the next `push` or `finish` returns it, so no result is lost.
    ready: Option<CostFrame>,
}

enum InFlight {
    /// Submitted to the GPU: its readback slot, submission, the slot's mapping and the
    /// model version the frame was submitted with.
    Gpu {
        slot: usize,
        submission: wgpu::SubmissionIndex,
        mapped: crate::gpu::Mapping,
        model: u64,
    },
    /// Finished by the host head at its push.
    Done(CostFrame),
}

impl Stepp {
    /// Frames in flight for a stream of camera images of one size: see `FrameStream`.
    pub fn stream(&self, cam_w: usize, cam_h: usize) -> Result<FrameStream<'_>> {
        if !self.stages.has_autoencoder() {
            return Err(Error::Config(
                "this engine was built for feature extraction only: it has no autoencoder".into(),
            ));
        }
        let plans = self.plans(&[(cam_w, cam_h)])?;
        let bytes = (cam_w * cam_h * 4) as u64;
        let slot = || self.gpu().readback_buffer("cost readback", bytes);
        // The host head finishes each frame at its push: no readback slots.
        let slots = match plans[0].head {
            Some(_) => vec![slot(), slot()],
            None => vec![],
        };
        Ok(FrameStream {
            engine: self,
            plans,
            size: (cam_w, cam_h),
            slots,
            pending: std::collections::VecDeque::new(),
            ready: None,
        })
    }
}

impl FrameStream<'_> {
    /// Submit one frame; returns the cost image of the frame two before it, once two are in
    /// flight.
    pub fn push(&mut self, img: &RgbImage) -> Result<Option<CostFrame>> {
        let img = img.view();
        check_image(img)?;
        if (img.width, img.height) != self.size {
            return Err(Error::Input(format!(
                "camera image is {}x{}, but this stream was opened for {}x{}",
                img.width, img.height, self.size.0, self.size.1
            )));
        }
        let st = &self.engine.stages;
        let plans = self.plans.clone();
        let mut prepared = prepare(st, &plans, &[img], false)?;
        let plan = &plans[0];
        if plan.head.is_none() {
            let done = {
                let mut held = hold_frames(&plans);
                if plan.uses_gpu() {
                    let frame = Frame {
                        plan,
                        img,
                        prepared: &prepared[0],
                    };
                    submit(st, &[frame], HeadRun::Whole, None, None)?;
                }
                let frame = prepared.pop().expect("one frame");
                host_head::finish(st, (plan, &mut held.heads[0]), img, frame, None, true)?
                    .expect("the host head painted")
            };
            if self.pending.len() == IN_FLIGHT {
                self.ready = Some(self.take_oldest()?);
            }
            self.pending.push_back(InFlight::Done(done));
            return Ok(self.ready.take());
        }
        if self.pending.len() == IN_FLIGHT {
            self.ready = Some(self.take_oldest()?);
        }
        // The slot no frame in flight uses (one is free: at most one frame is in flight now).
        let slot = (0..self.slots.len())
            .find(|s| {
                self.pending
                    .iter()
                    .all(|f| !matches!(f, InFlight::Gpu { slot, .. } if slot == s))
            })
            .expect("a free readback slot");
        let (submission, model) = {
            let _held = hold_frames(&plans);
            let frame = Frame {
                plan,
                img,
                prepared: &prepared[0],
            };
            let (index, model) =
                submit(st, &[frame], HeadRun::Whole, None, Some(&self.slots[slot]))?;
            (
                index.expect("a streamed submission returns its index"),
                model,
            )
        };
        self.pending.push_back(InFlight::Gpu {
            slot,
            submission,
            mapped: Gpu::start_map(&self.slots[slot]),
            model,
        });
        Ok(self.ready.take())
    }

    /// The cost images of the frames still in flight, oldest first.
    pub fn finish(mut self) -> Result<Vec<CostFrame>> {
        let mut out: Vec<CostFrame> = self.ready.take().into_iter().collect();
        while !self.pending.is_empty() {
            out.push(self.take_oldest()?);
        }
        Ok(out)
    }

    fn take_oldest(&mut self) -> Result<CostFrame> {
        let (slot, submission, mapped, model) =
            match self.pending.pop_front().expect("a frame in flight") {
                InFlight::Done(frame) => return Ok(frame),
                InFlight::Gpu {
                    slot,
                    submission,
                    mapped,
                    model,
                } => (slot, submission, mapped, model),
            };
        let buf = &self.slots[slot];
        let cost = self
            .engine
            .gpu()
            .finish_map(
                buf,
                mapped,
                submission,
                buf.size(),
                "processing a streamed frame",
            )
            // The slot is free again either way: a map still pending or done must not be
            // left on it, or the next frame's copy into it would fail.
            .inspect_err(|_| buf.unmap())?;
        Ok(CostFrame {
            width: self.size.0,
            height: self.size.1,
            cost,
            model,
        })
    }
}
