//! The one call: `Stepp::process` takes one camera frame or several and a `Want` (the
//! cost image, and any of the segments, the pooled features and the stage times), and
//! hands back each frame's `Processed`. Several frames (the cameras' newest, due together)
//! go through the backbone as one batch where that measured faster on this engine
//! (`engine::batching`), else in turn; either way each frame's results are those it gets
//! alone.

use std::time::Instant;

use super::gpu_head::HeadRun;
use super::host_head;
use super::plans::{Frame, hold_frames, prepare, read_features, read_segments, submit};
use super::results::{CostFrame, Processed, StageTimes, Want};
use super::stepp::Stepp;
use crate::error::{Error, Result};
use crate::features::preprocess::{RgbImage, RgbView};

/// A camera image the engine can read where it lies: an `RgbImage`, or an `RgbView` of a
/// caller's buffer.
pub trait AsView {
    fn as_view(&self) -> RgbView<'_>;
}

impl AsView for RgbImage {
    fn as_view(&self) -> RgbView<'_> {
        self.view()
    }
}

impl AsView for RgbView<'_> {
    fn as_view(&self) -> RgbView<'_> {
        *self
    }
}

impl<T: AsView> AsView for &T {
    fn as_view(&self) -> RgbView<'_> {
        (**self).as_view()
    }
}

/// What `process` takes: one frame (`&RgbImage`, `RgbView`), answered with one
/// `Processed`, or several (a slice, array or `Vec` of them), answered with one
/// `Processed` each, in order.
pub trait Frames<'a> {
    type Out;
    fn views(self) -> Vec<RgbView<'a>>;
    fn out(results: Vec<Processed>) -> Self::Out;
}

impl<'a> Frames<'a> for &'a RgbImage {
    type Out = Processed;
    fn views(self) -> Vec<RgbView<'a>> {
        vec![self.view()]
    }
    fn out(mut results: Vec<Processed>) -> Processed {
        results.pop().expect("one frame in, one out")
    }
}

impl<'a> Frames<'a> for RgbView<'a> {
    type Out = Processed;
    fn views(self) -> Vec<RgbView<'a>> {
        vec![self]
    }
    fn out(mut results: Vec<Processed>) -> Processed {
        results.pop().expect("one frame in, one out")
    }
}

impl<'a, T: AsView> Frames<'a> for &'a [T] {
    type Out = Vec<Processed>;
    fn views(self) -> Vec<RgbView<'a>> {
        self.iter().map(|f| f.as_view()).collect()
    }
    fn out(results: Vec<Processed>) -> Vec<Processed> {
        results
    }
}

impl<'a, T: AsView, const N: usize> Frames<'a> for &'a [T; N] {
    type Out = Vec<Processed>;
    fn views(self) -> Vec<RgbView<'a>> {
        self.as_slice().views()
    }
    fn out(results: Vec<Processed>) -> Vec<Processed> {
        results
    }
}

impl<'a, T: AsView> Frames<'a> for &'a Vec<T> {
    type Out = Vec<Processed>;
    fn views(self) -> Vec<RgbView<'a>> {
        self.as_slice().views()
    }
    fn out(results: Vec<Processed>) -> Vec<Processed> {
        results
    }
}

impl Stepp {
    /// The engine's one call: one camera frame or several in, for each what `want` asks
    /// for out: its cost image at the camera's resolution (`Want::COST`), and beside it its
    /// segments, its superpixels' pooled features and its stage times (`with_segments`,
    /// `with_features`, `with_times`), all read back under the same hold, so concurrent
    /// callers never see each other's frames. A features-only engine (`features_only`)
    /// takes `Want::FEATURES`.
    ///
    /// Several frames (the cameras' newest, of any sizes) go through the backbone as one
    /// batch where that measured faster on this engine (its first calls of that many frames
    /// try both ways: `engine::batching`; `Placement::batch`, `STEPP_BATCH` fix it), else in
    /// turn; the results are each frame's own either way. A bad frame (wrong byte count)
    /// fails the call before anything runs, naming the frame.
    ///
    /// ```
    /// use stepp::{Options, RgbImage, Stepp, Want, Weights};
    ///
    /// # let model = std::env::temp_dir().join(format!("stepp-call-{}.safetensors", std::process::id()));
    /// # stepp::autoencoder::Autoencoder::seeded(&[384, 32, 384]).save(&model)?;
    /// let opts = Options::default().weights(Weights::Seeded).size(56).segments(12);
    /// let engine = Stepp::from_checkpoint(&model, &opts)?;
    /// let front = RgbImage { width: 64, height: 48, data: vec![120; 64 * 48 * 3] };
    /// let back = RgbImage { width: 80, height: 60, data: vec![90; 80 * 60 * 3] };
    ///
    /// // one frame: its cost image
    /// let frame = engine.process(&front, Want::COST)?.cost.expect("asked for");
    /// assert_eq!((frame.width, frame.height), (64, 48));
    ///
    /// // two cameras' frames together, with their segments
    /// let both = engine.process(&[&front, &back], Want::COST.with_segments())?;
    /// assert_eq!(both[1].cost.as_ref().unwrap().width, 80);
    /// assert!(both.iter().all(|f| f.segments.as_ref().unwrap().count > 0));
    /// # std::fs::remove_file(&model).ok();
    /// # Ok::<(), stepp::Error>(())
    /// ```
    pub fn process<'a, F: Frames<'a>>(&self, frames: F, want: Want) -> Result<F::Out> {
        Ok(F::out(self.run(&frames.views(), want)?))
    }

    fn run(&self, images: &[RgbView], want: Want) -> Result<Vec<Processed>> {
        self.check_want(want)?;
        for (i, &img) in images.iter().enumerate() {
            check_image(img).map_err(|e| match (e, images.len()) {
                (Error::Input(m), n) if n > 1 => {
                    Error::Input(format!("frame {} of {n}: {m}", i + 1))
                }
                (e, _) => e,
            })?;
        }
        let choice = self.batching.choose(&self.stages, images.len())?;
        let t = Instant::now();
        let out = match choice.batch {
            true => self.batch(images, want)?,
            false => {
                let mut out = Vec::with_capacity(images.len());
                for img in images {
                    out.extend(self.batch(std::slice::from_ref(img), want)?);
                }
                out
            }
        };
        if choice.timed {
            let ms = t.elapsed().as_secs_f64() * 1e3;
            self.batching.record(images.len(), choice.batch, ms);
        }
        Ok(out)
    }

    fn check_want(&self, want: Want) -> Result<()> {
        if !(want.cost || want.segments || want.features) {
            return Err(Error::Config(
                "the call asks for nothing: Want::COST, Want::FEATURES or both".into(),
            ));
        }
        if want.segments && !want.cost {
            return Err(Error::Config(
                "segments carry the autoencoder's errors, which come with the cost: ask for \
                 Want::COST.with_segments()"
                    .into(),
            ));
        }
        if want.cost && !self.stages.has_autoencoder() {
            return Err(Error::Config(
                "this engine was built for feature extraction only: it has no autoencoder \
                 (ask for Want::FEATURES)"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The frames through their plans as one batch (one frame: alone): prepared, their GPU
    /// part submitted once, then each finished and read back under the batch's hold.
    fn batch(&self, images: &[RgbView], want: Want) -> Result<Vec<Processed>> {
        let st = &self.stages;
        let n = images.len();
        let cameras: Vec<(usize, usize)> = images.iter().map(|i| (i.width, i.height)).collect();
        let plans = self.plans(&cameras)?;
        let prepared = prepare(st, &plans, images, n > 1)?;
        let mut times = vec![
            StageTimes {
                batched: n,
                ..Default::default()
            };
            n
        ];
        let mut held = hold_frames(&plans);
        let run = if want.cost {
            HeadRun::Whole
        } else {
            HeadRun::Pooling
        };
        let mut version = None;
        if plans.iter().any(|p| p.uses_gpu()) {
            let frames: Vec<Frame> = plans
                .iter()
                .zip(images)
                .zip(&prepared)
                .map(|((plan, &img), prepared)| Frame {
                    plan,
                    img,
                    prepared,
                })
                .collect();
            let timed = want.times.then_some(&mut times[..]);
            version = Some(submit(st, &frames, run, timed, None)?.1);
        }
        let mut out = Vec::with_capacity(n);
        for (i, ((plan, &img), frame)) in plans.iter().zip(images).zip(prepared).enumerate() {
            let head = &mut *held.heads[i];
            let t = want.times.then(|| &mut times[i]);
            let cost = match &plan.head {
                Some(gpu_head) if want.cost => {
                    let r = Instant::now();
                    let cost = st
                        .gpu
                        .read::<f32>(&gpu_head.cost_image, (img.width * img.height * 4) as u64)?;
                    if let Some(t) = t {
                        t.readback = r.elapsed().as_secs_f64() * 1e3;
                    }
                    Some(CostFrame {
                        width: img.width,
                        height: img.height,
                        cost,
                        model: version.expect("the GPU head ran"),
                    })
                }
                Some(_) => None,
                None => host_head::finish(st, (plan, head), img, frame, t, want.cost)?,
            };
            out.push(Processed {
                cost,
                segments: want
                    .segments
                    .then(|| read_segments(st, plan, head))
                    .transpose()?,
                features: want
                    .features
                    .then(|| read_features(st, plan, head))
                    .transpose()?,
                times: want.times.then(|| times[i].clone()),
            });
        }
        Ok(out)
    }
}

pub(super) fn check_image(img: RgbView) -> Result<()> {
    if img.width == 0 || img.height == 0 || img.data.len() != img.width * img.height * 3 {
        return Err(Error::Input(format!(
            "camera image is {}x{} with {} bytes; expected width*height*3",
            img.width,
            img.height,
            img.data.len()
        )));
    }
    Ok(())
}
