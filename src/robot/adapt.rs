//! Online adaptation: the robot learns from its own footprints while it walks. Every frame
//! the pipeline runs leaves its superpixels and their features here; once the robot has
//! walked on far enough that the frame's future path is known (the poses of the next
//! stretch the projection needs), the path is projected with `stepp extract`'s code and
//! the walked superpixels' features go into a bounded replay buffer. A trainer takes
//! gradient steps from it and hands a new autoencoder, calibrated on the newest rows it
//! has not trained on (the p95 rule), to the engine between frames (`Pipeline` installs
//! it with `Stepp::set_model`: never mid-frame, never a mix).
//!
//! Two paces: `Pace::Wall`, a trainer thread at a set rate (the node, `run --realtime`),
//! and `Pace::Frames`, so many steps after each frame (`run`, the demo: the same input
//! gives the same models).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::supervise;
use crate::autoencoder::Autoencoder;
use crate::data::geometry::{Camera, Rigid};
use crate::data::path::{Horizon, PathConfig, walked_path};
use crate::engine::SegmentFeatures;
use crate::error::{Error, Result};
use crate::gpu::hold;
use crate::training::dataset::walked_rows;
use crate::training::online::{OnlineTrainer, ReplayBuffer, ReplayConfig};

/// When the trainer steps and hands models over.
#[derive(Clone, Debug, PartialEq)]
pub enum Pace {
    /// A trainer thread: `steps_per_s` gradient steps a second, a new model every
    /// `update_s` seconds (the live node, `run --realtime`).
    Wall { steps_per_s: f64, update_s: f64 },
    /// In step with the frames: `steps` after each frame, a new model every
    /// `update_frames` frames (`run`, the demo: reproducible).
    Frames { steps: usize, update_frames: usize },
}

/// Where and how often the adapted model is written (`--save-model`).
#[derive(Clone, Debug, PartialEq)]
pub struct SaveTo {
    pub path: PathBuf,
    /// Also every this often while running (None: on exit only).
    pub every: Option<Duration>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct AdaptConfig {
    /// The future-path projection, as `stepp extract` takes it (camera height included).
    pub path: PathConfig,
    pub replay: ReplayConfig,
    /// Every n-th frame becomes training rows (1: all); the frames waiting for their
    /// footprint hold their superpixels, so this also bounds that memory.
    pub frame_stride: usize,
    pub batch: usize,
    pub lr: f32,
    /// Training rows before the first step (and so the first model).
    pub min_rows: usize,
    pub pace: Pace,
    pub seed: u64,
    /// Frames waiting for their footprint at most (a `Metres` horizon waits while the
    /// robot stands still): the oldest past it are given up and counted.
    pub max_pending: usize,
    pub save: Option<SaveTo>,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        AdaptConfig {
            path: PathConfig::default(),
            replay: ReplayConfig::default(),
            frame_stride: 2,
            batch: 32,
            lr: 1e-3,
            min_rows: 64,
            // about 4 steps a frame at 10 Hz: more overfits the few rows of a short walk
            pace: Pace::Wall {
                steps_per_s: 40.0,
                update_s: 5.0,
            },
            seed: 0,
            max_pending: 64,
            save: None,
        }
    }
}

impl AdaptConfig {
    /// Every value checked for sense, before anything runs.
    pub fn check(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Config(format!("adaptation: {what}")));
        let p = &self.path;
        if !(p.camera_height.is_finite() && p.camera_height > 0.0) {
            return bad(format!(
                "camera height {} m must be > 0 (give --camera-height)",
                p.camera_height
            ));
        }
        match p.horizon {
            Horizon::Frames(0) => return bad("the horizon must be at least one frame".into()),
            Horizon::Metres(m) if !(m.is_finite() && m > 0.0) => {
                return bad(format!("horizon {m} m must be > 0"));
            }
            _ => {}
        }
        if self.frame_stride == 0 || self.batch == 0 || self.max_pending == 0 {
            return bad("frame stride, batch and pending frames must be at least 1".into());
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("learning rate {} must be > 0", self.lr));
        }
        if self.replay.capacity < self.batch {
            return bad(format!(
                "the replay buffer ({} rows) must hold a batch ({})",
                self.replay.capacity, self.batch
            ));
        }
        if self.replay.calibration_rows == 0 {
            return bad("calibration rows must be at least 1 (the p95 needs a sample)".into());
        }
        if !(self.replay.half_life_s.is_finite() && self.replay.half_life_s > 0.0) {
            return bad(format!(
                "half life {} s must be > 0",
                self.replay.half_life_s
            ));
        }
        match self.pace {
            Pace::Wall {
                steps_per_s,
                update_s,
            } if !(steps_per_s.is_finite()
                && steps_per_s > 0.0
                && update_s.is_finite()
                && update_s > 0.0) =>
            {
                bad(format!(
                    "{steps_per_s} steps/s and an update every {update_s} s must be > 0"
                ))
            }
            Pace::Frames {
                update_frames: 0, ..
            } => bad("a model every 0 frames: give at least 1".into()),
            _ => Ok(()),
        }
    }
}

/// What adaptation has done so far (the status line, `/stepp/adapt`, summaries).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct AdaptStatus {
    pub frames_seen: u64,
    /// Frames whose footprint is known and gave rows.
    pub frames_with_rows: u64,
    pub rows_added: usize,
    /// Rows in the replay buffer now (training + held out).
    pub rows: usize,
    pub held_out: usize,
    /// Frames waiting for their footprint.
    pub pending: usize,
    /// Frames given up waiting (the robot stood still, or the timeline restarted).
    pub expired: u64,
    pub steps: usize,
    /// Models handed to the engine.
    pub updates: u64,
    /// Mean per-row training loss (recent batches).
    pub loss: Option<f64>,
    /// The newest model's calibration: the 95th percentile of held-out reconstruction error.
    pub p95: Option<f32>,
    /// The engine's model version frames run now.
    pub model_version: u64,
    /// Models the engine refused (non-finite weights): the old one stays.
    pub rejected: u64,
    pub last_error: Option<String>,
    /// Trainer steps that panicked (supervised: each is lost, the trainer goes on), those
    /// since its last good step, and the latest panic's message.
    pub panics: u64,
    pub panics_in_a_row: usize,
    pub last_panic: Option<String>,
}

/// A frame waiting for its footprint, and the camera it was taken with.
struct Pending {
    stamp_ns: u64,
    seg: SegmentFeatures,
    camera: Camera,
}

/// The frames seen on the current timeline: their camera poses (the future path comes from
/// them) and the ones waiting for their footprint.
#[derive(Default)]
struct Footprints {
    epoch: u64,
    /// (stamp, odom_T_camera), by stamp.
    poses: VecDeque<(u64, Rigid)>,
    pending: VecDeque<Pending>,
    seen: u64,
}

impl Footprints {
    /// Whether the future of the frame at `t` is known: the horizon's frames (or metres)
    /// have been seen after it.
    fn known(&self, t: u64, horizon: Horizon) -> bool {
        let after = self.poses.partition_point(|p| p.0 <= t);
        match horizon {
            Horizon::Frames(n) => self.poses.len() - after >= n,
            Horizon::Metres(m) => {
                let mut walked = 0.0;
                let mut last = self
                    .poses
                    .get(after.wrapping_sub(1))
                    .map(|p| p.1.translation);
                for (_, p) in self.poses.range(after..) {
                    if let Some(l) = last {
                        walked += (p.translation - l).truncate().length();
                    }
                    if walked > m {
                        return true;
                    }
                    last = Some(p.translation);
                }
                false
            }
        }
    }
}

/// How many of `poses` before index `at` a frame's past path reaches: the horizon's frames,
/// or its metres walked.
fn past_reach(poses: &VecDeque<(u64, Rigid)>, at: usize, horizon: Horizon) -> usize {
    match horizon {
        Horizon::Frames(n) => n.min(at),
        Horizon::Metres(m) => {
            let mut walked = 0.0;
            let mut n = 0;
            let mut last = poses.get(at).map(|p| p.1.translation);
            for i in (0..at).rev() {
                let p = poses[i].1.translation;
                if let Some(l) = last {
                    walked += (p - l).truncate().length();
                }
                if walked > m {
                    break;
                }
                n += 1;
                last = Some(p);
            }
            n
        }
    }
}

/// What the trainer thread and the pipeline share.
struct Shared {
    cfg: AdaptConfig,
    buffer: Mutex<ReplayBuffer>,
    trainer: Mutex<OnlineTrainer>,
    /// The newest model, waiting for the next frame to install it.
    handover: Mutex<Option<Autoencoder>>,
    status: Mutex<AdaptStatus>,
    stop: (Mutex<bool>, Condvar),
}

impl Shared {
    /// One gradient step, when the buffer has its minimum of training rows.
    fn step(&self) -> bool {
        let x = {
            let buf = hold(&self.buffer);
            if buf.split().0 < self.cfg.min_rows {
                return false;
            }
            hold(&self.trainer).draw(&buf)
        };
        let Some(x) = x else { return false };
        let mut tr = hold(&self.trainer);
        tr.train_on(&x);
        let mut st = hold(&self.status);
        st.steps = tr.steps();
        st.loss = tr.loss;
        true
    }

    /// The trainer's model, calibrated on the held-out rows, put up for the next frame.
    /// The locks are held only to copy (the held-out rows, the weights) and to record the
    /// errors: the calibration itself (every held-out row through the model) runs under
    /// none, so the engine's `observe` never waits for it.
    fn hand_over(&self) {
        let held = hold(&self.buffer).holdout_rows();
        let mut model = hold(&self.trainer).current();
        supervise::point("calibration");
        let errors = held.errors(&model);
        let sample = hold(&self.buffer).record_unseen_rows(&held, &errors);
        OnlineTrainer::calibrate(&mut model, &sample);
        hold(&self.status).p95 = model.stats.as_ref().map(|s| s.p95);
        *hold(&self.handover) = Some(model);
    }

    fn stopped(&self) -> bool {
        *hold(&self.stop.0)
    }
}

/// Online adaptation of one pipeline's autoencoder.
pub struct Adaptation {
    shared: Arc<Shared>,
    camera: Camera,
    /// Per camera (its index in the run), each its own poses and waiting frames: a
    /// camera's path is its own positions.
    footprints: Mutex<std::collections::BTreeMap<usize, Footprints>>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The model frames run now, once one has been installed (what `save` writes).
    installed: Mutex<Option<Autoencoder>>,
    /// Started from nothing: frames of the engine's first model (version 0) have no cost.
    untrained_start: bool,
    frames_since_update: Mutex<usize>,
    /// Provenance written into saved checkpoints (the extraction settings).
    extractor: serde_json::Value,
    last_save: Mutex<Instant>,
    dirty: AtomicBool,
}

impl Adaptation {
    /// Adaptation from `start`: the autoencoder the engine runs now, a checkpoint's, or
    /// (`untrained`) the untrained one `Stepp::untrained` made, whose frames' cost is
    /// unknown until the first update. `camera`: the colour camera the frames come from;
    /// `extractor`: the engine's extraction settings, recorded in saved checkpoints.
    pub fn new(
        cfg: AdaptConfig,
        camera: Camera,
        start: &Autoencoder,
        untrained: bool,
        extractor: serde_json::Value,
    ) -> Result<Adaptation> {
        cfg.check()?;
        let model = start;
        let dim = model.input_dim();
        let trainer = OnlineTrainer::new(model, cfg.batch, cfg.lr, cfg.seed);
        let shared = Arc::new(Shared {
            buffer: Mutex::new(ReplayBuffer::new(dim, cfg.replay.clone())),
            trainer: Mutex::new(trainer),
            handover: Mutex::new(None),
            status: Mutex::new(AdaptStatus::default()),
            stop: (Mutex::new(false), Condvar::new()),
            cfg,
        });
        let thread = match shared.cfg.pace {
            Pace::Wall {
                steps_per_s,
                update_s,
            } => {
                let s = shared.clone();
                let spawned = std::thread::Builder::new()
                    .name("stepp-adapt".into())
                    .spawn(move || trainer_thread(&s, steps_per_s, update_s))
                    .map_err(|e| Error::Input(format!("starting the trainer thread: {e}")))?;
                Some(spawned)
            }
            Pace::Frames { .. } => None,
        };
        Ok(Adaptation {
            shared,
            camera,
            footprints: Mutex::new(Default::default()),
            thread,
            installed: Mutex::new((!untrained).then(|| start.clone())),
            untrained_start: untrained,
            frames_since_update: Mutex::new(0),
            extractor,
            last_save: Mutex::new(Instant::now()),
            dirty: AtomicBool::new(false),
        })
    }

    /// Whether frames of model `version` have a cost (false only for the untrained start).
    pub fn knows(&self, version: u64) -> bool {
        !(self.untrained_start && version == 0)
    }

    /// The newest model, if one is waiting to be installed.
    pub fn take_handover(&self) -> Option<Autoencoder> {
        hold(&self.shared.handover).take()
    }

    /// The engine installed `model` as `version` (or refused it: `Err`).
    pub fn installed(&self, model: Autoencoder, version: Result<u64>) {
        let mut st = hold(&self.shared.status);
        match version {
            Ok(v) => {
                st.updates += 1;
                st.model_version = v;
                drop(st);
                *hold(&self.installed) = Some(model);
                self.dirty.store(true, Ordering::Relaxed);
                self.save_if_due();
            }
            Err(e) => {
                st.rejected += 1;
                st.last_error = Some(format!("model refused: {e}"));
            }
        }
    }

    /// One processed frame, taken with the camera `Adaptation::new` was given (`observe_in`).
    pub fn observe(&self, epoch: u64, stamp_ns: u64, camera_pose: &Rigid, seg: SegmentFeatures) {
        self.observe_in(&self.camera, epoch, stamp_ns, camera_pose, seg);
    }

    /// One processed frame, taken with `camera`: its superpixels wait for the footprint
    /// (projected with that camera, whatever later frames' is); frames whose future is now
    /// known become rows; with `Pace::Frames`, the trainer's steps for this frame.
    pub fn observe_in(
        &self,
        camera: &Camera,
        epoch: u64,
        stamp_ns: u64,
        camera_pose: &Rigid,
        seg: SegmentFeatures,
    ) {
        self.observe_from(0, camera, epoch, stamp_ns, camera_pose, seg);
    }

    /// `observe_in` for camera `index` of several: each camera keeps its own poses, and a
    /// frame's walked path is every one of that camera's positions the horizon reaches on
    /// either side of the frame, moved down to the ground: a forward camera sees the
    /// footprints the robot will make, a backward one those it has made. A frame becomes
    /// rows once its future is known (a backward camera's future is out of its view, but
    /// is waited for all the same: one rule for every camera).
    pub fn observe_from(
        &self,
        index: usize,
        camera: &Camera,
        epoch: u64,
        stamp_ns: u64,
        camera_pose: &Rigid,
        seg: SegmentFeatures,
    ) {
        let cfg = &self.shared.cfg;
        let mut all = hold(&self.footprints);
        let fp = all.entry(index).or_default();
        let mut expired = 0;
        if fp.epoch != epoch {
            // a new timeline: the old frames' futures will never come
            expired += fp.pending.len();
            *fp = Footprints {
                epoch,
                ..Default::default()
            };
        }
        let at = fp.poses.partition_point(|p| p.0 < stamp_ns);
        if fp.poses.get(at).is_some_and(|p| p.0 == stamp_ns) {
            return; // the same stamp again: nothing new about the walk
        }
        fp.poses.insert(at, (stamp_ns, *camera_pose));
        if fp.seen.is_multiple_of(cfg.frame_stride as u64) {
            fp.pending.push_back(Pending {
                stamp_ns,
                seg,
                camera: camera.clone(),
            });
        }
        fp.seen += 1;
        while fp.pending.len() > cfg.max_pending {
            fp.pending.pop_front();
            expired += 1;
        }
        // Frames whose future is known, oldest first (they are in stamp order).
        let mut ready = vec![];
        while fp
            .pending
            .front()
            .is_some_and(|p| fp.known(p.stamp_ns, cfg.path.horizon))
        {
            ready.push(fp.pending.pop_front().expect("front exists"));
        }
        let mut rows = vec![];
        for p in ready {
            let poses = &fp.poses;
            let pose = |t: u64| {
                let i = poses.partition_point(|q| q.0 < t);
                poses.get(i).filter(|q| q.0 == t).map(|q| q.1)
            };
            let stamps: Vec<u64> = poses.iter().map(|q| q.0).collect();
            let cam = &p.camera;
            if let Some(path) = walked_path(cam, &pose, p.stamp_ns, &stamps, &cfg.path) {
                let (w, h) = (cam.width as usize, cam.height as usize);
                let (_, feats) = walked_rows(&p.seg, &path, w, h);
                rows.push((p.stamp_ns, feats));
            }
        }
        // Poses further back than the horizon before the oldest waiting frame are needed
        // no more (that frame's past path reaches back that far).
        let keep_from = fp.pending.front().map_or(stamp_ns, |p| p.stamp_ns);
        let oldest = fp.poses.partition_point(|p| p.0 < keep_from);
        let keep = oldest - past_reach(&fp.poses, oldest, cfg.path.horizon);
        fp.poses.drain(..keep);
        let (seen, pending) = (fp.seen, fp.pending.len());
        drop(all);
        let with_rows = rows.iter().filter(|r| !r.1.is_empty()).count() as u64;
        let (buffered, held_out, added) = {
            let mut buf = hold(&self.shared.buffer);
            for (t, f) in &rows {
                buf.add_frame_of(epoch, *t, f);
            }
            let (train, held) = buf.split();
            (train + held, held, buf.added)
        };
        {
            let mut st = hold(&self.shared.status);
            st.frames_seen = seen;
            st.frames_with_rows += with_rows;
            st.rows_added = added;
            st.rows = buffered;
            st.held_out = held_out;
            st.pending = pending;
            st.expired += expired as u64;
        }
        if let Pace::Frames {
            steps,
            update_frames,
        } = cfg.pace
        {
            let mut stepped = false;
            for _ in 0..steps {
                stepped |= self.shared.step();
            }
            let mut since = hold(&self.frames_since_update);
            if stepped {
                *since += 1;
            }
            if *since >= update_frames {
                *since = 0;
                self.shared.hand_over();
            }
        }
    }

    pub fn status(&self) -> AdaptStatus {
        hold(&self.shared.status).clone()
    }

    /// The model frames run now, with where its rows came from recorded in its metadata
    /// (the checkpoint `save` writes). None before the first update from an untrained start.
    pub fn current_model(&self) -> Option<Autoencoder> {
        let mut m = hold(&self.installed).clone()?;
        let st = self.status();
        let spans = hold(&self.shared.buffer).spans();
        let mut extractor = self.extractor.clone();
        if let Some(obj) = extractor.as_object_mut() {
            obj.insert(
                "online".into(),
                serde_json::json!({
                    "start": if self.untrained_start { "untrained".to_string() } else { m.source.display().to_string() },
                    "frames_with_rows": st.frames_with_rows,
                    "rows_added": st.rows_added,
                    "rows_kept": st.rows,
                    // one [first, last] per timeline the kept rows come from
                    "kept_stamps_ns": spans.iter().map(|&(a, b)| [a, b]).collect::<Vec<_>>(),
                    "steps": st.steps,
                    "updates": st.updates,
                    "model_version": st.model_version,
                    "horizon": format!("{:?}", self.shared.cfg.path.horizon),
                    "camera_height": self.shared.cfg.path.camera_height,
                    "footprint": self.shared.cfg.path.footprint,
                }),
            );
        }
        m.extractor = Some(extractor);
        Some(m)
    }

    /// Write the current model to `--save-model`'s path (atomically, `train`'s format).
    /// Ok(None): nothing to save (no path, or no model yet from an untrained start).
    pub fn save(&self) -> Result<Option<PathBuf>> {
        let Some(to) = &self.shared.cfg.save else {
            return Ok(None);
        };
        let Some(m) = self.current_model() else {
            return Ok(None);
        };
        m.save(&to.path)?;
        *hold(&self.last_save) = Instant::now();
        self.dirty.store(false, Ordering::Relaxed);
        Ok(Some(to.path.clone()))
    }

    /// The periodic save; a failure is kept in the status (the run goes on, the final save
    /// says it).
    fn save_if_due(&self) {
        let Some(every) = self.shared.cfg.save.as_ref().and_then(|s| s.every) else {
            return;
        };
        if self.dirty.load(Ordering::Relaxed)
            && hold(&self.last_save).elapsed() >= every
            && let Err(e) = self.save()
        {
            hold(&self.shared.status).last_error = Some(format!("saving the model: {e}"));
        }
    }
}

impl Drop for Adaptation {
    fn drop(&mut self) {
        *hold(&self.shared.stop.0) = true;
        self.shared.stop.1.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// `Pace::Wall`: steps at a rate, a model every `update_s` once a step has been taken since
/// the last one, until the adaptation is dropped.
fn trainer_thread(s: &Shared, steps_per_s: f64, update_s: f64) {
    let period = Duration::from_secs_f64(1.0 / steps_per_s);
    let every = Duration::from_secs_f64(update_s);
    let mut next = Instant::now();
    let mut last_update = Instant::now();
    let mut stepped = false;
    loop {
        next += period;
        {
            let mut stop = hold(&s.stop.0);
            while !*stop {
                let Some(wait) = next.checked_duration_since(Instant::now()) else {
                    break;
                };
                stop = s
                    .stop
                    .1
                    .wait_timeout(stop, wait)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
            }
            if *stop {
                return;
            }
        }
        // behind (a slow machine): do not make up for lost steps in a burst
        if Instant::now() > next + every {
            next = Instant::now();
        }
        // supervised: a panicking step is lost and counted, and the trainer goes on (the
        // node ends after `--max-failures` of them in a row)
        let r = supervise::guard(|| {
            supervise::point("trainer");
            stepped |= s.step();
            if stepped && last_update.elapsed() >= every && !s.stopped() {
                s.hand_over();
                last_update = Instant::now();
                stepped = false;
            }
        });
        let mut st = hold(&s.status);
        match r {
            Ok(()) => st.panics_in_a_row = 0,
            Err(why) => {
                st.panics += 1;
                st.panics_in_a_row += 1;
                st.last_panic = Some(format!("at step {}: {why}", st.steps + 1));
            }
        }
    }
}
