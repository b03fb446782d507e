//! Training while the robot walks: a bounded replay buffer of walked superpixels' features
//! (newest weighted most, the newest frames held out for calibration) and an autoencoder
//! trained on it a step at a time, with the offline trainer's Adam and loss. The robot's
//! side (which frames' footprints are known, when a model goes to the engine) is
//! `robot::adapt`.
//!
//! Calibration (the p95 rule) is prequential: each row's error is measured while it is
//! held out, by models that have not trained on it, and the p95 is taken over the newest
//! `calibration_rows` such errors, not only over the few rows held out at this update. A
//! short holdout is ~10 rows, whose p95 is nearly their maximum: on a demo walk it swung
//! 0.26-0.57 between consecutive models, and the trail's traversable share with it.

use std::collections::VecDeque;

use super::train::{Adam, adam_step, init};
use crate::autoencoder::{Autoencoder, Calibration, ErrorStats};
use crate::nn::Linear;
use crate::weights::seeded::Rng;

/// How the replay buffer keeps and weights rows.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayConfig {
    /// Rows kept at most; the oldest go first.
    pub capacity: usize,
    /// A row this many seconds (of stamps) older than the newest is drawn half as often.
    pub half_life_s: f64,
    /// The newest frames' rows are held out of training and calibrate the cost (the p95
    /// rule on terrain the model has not trained on, as the offline time split does).
    pub holdout_frames: usize,
    /// The p95 is taken over the errors of the newest this-many rows, each as measured
    /// while it was held out (see the module's note).
    pub calibration_rows: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            capacity: 20_000,
            half_life_s: 120.0,
            holdout_frames: 10,
            calibration_rows: 200,
        }
    }
}

/// One walked superpixel: its mean feature, and the frame it came from.
struct Buffered {
    /// Its place in the order rows were added (contiguous: the buffer drops the oldest).
    id: u64,
    stamp_ns: u64,
    /// Where the stamp lies on the buffer's own clock, which runs on across timelines (a
    /// jump back in the stamps continues it from the newest row): ages are measured here.
    time_ns: u64,
    /// The timeline (the robot's epoch) the row was seen on.
    timeline: u64,
    /// The frame's place in arrival order (rows of one frame share it).
    frame: u64,
    feature: Box<[f32]>,
    /// Its reconstruction error by the newest model that had not trained on it (measured
    /// while it was held out).
    unseen_error: Option<f32>,
}

/// Walked rows, oldest first, bounded by `capacity`.
pub struct ReplayBuffer {
    cfg: ReplayConfig,
    dim: usize,
    rows: VecDeque<Buffered>,
    frames: u64,
    next_id: u64,
    /// The current timeline, its first stamp and that stamp's time on the buffer's clock.
    timeline: Option<(u64, u64, u64)>,
    /// Rows ever added (the buffer drops the oldest past its capacity).
    pub added: usize,
}

/// The held-out rows as a calibration saw them: a copy taken under the buffer's lock, so
/// that the errors are computed under none (`ReplayBuffer::record_unseen_rows` puts them
/// back on the same rows, whatever was added or dropped meanwhile).
pub struct HeldOut {
    first_id: u64,
    rows: usize,
    dim: usize,
    features: Vec<f32>,
}

impl HeldOut {
    /// The rows (rows x dim).
    pub fn features(&self) -> &[f32] {
        &self.features
    }

    /// Each row's reconstruction error under `m`.
    pub fn errors(&self, m: &Autoencoder) -> Vec<f32> {
        match self.rows {
            0 => vec![],
            rows => m.reconstruction_error_cpu(&self.features, rows),
        }
    }
}

impl ReplayBuffer {
    pub fn new(dim: usize, cfg: ReplayConfig) -> ReplayBuffer {
        ReplayBuffer {
            cfg,
            dim,
            rows: VecDeque::new(),
            frames: 0,
            next_id: 0,
            timeline: None,
            added: 0,
        }
    }

    /// One frame's walked rows (`features`: rows x dim) on the current timeline, newer than
    /// every row before.
    pub fn add_frame(&mut self, stamp_ns: u64, features: &[f32]) {
        let timeline = self.timeline.map_or(0, |t| t.0);
        self.add_frame_of(timeline, stamp_ns, features);
    }

    /// One frame's walked rows seen on `timeline` (the robot's epoch: it changes when the
    /// stamps jump back). A new timeline's stamps are placed on the buffer's clock after
    /// the newest row's, so an old timeline's rows age (by the time since, as the new
    /// stamps count it) instead of all looking as new as the newest.
    pub fn add_frame_of(&mut self, timeline: u64, stamp_ns: u64, features: &[f32]) {
        if features.is_empty() {
            return;
        }
        let start = match self.timeline {
            Some(t) if t.0 == timeline => t,
            _ => {
                let newest = self.rows.back().map_or(0, |r| r.time_ns);
                let t = (timeline, stamp_ns, newest);
                self.timeline = Some(t);
                t
            }
        };
        // within a timeline stamps only move on (the world skips stale ones)
        let time_ns = start.2 + stamp_ns.saturating_sub(start.1);
        self.frames += 1;
        for f in features.chunks_exact(self.dim) {
            if f.iter().all(|v| v.is_finite()) {
                self.rows.push_back(Buffered {
                    id: self.next_id,
                    stamp_ns,
                    time_ns,
                    timeline,
                    frame: self.frames,
                    feature: f.into(),
                    unseen_error: None,
                });
                self.next_id += 1;
                self.added += 1;
            }
        }
        while self.rows.len() > self.cfg.capacity {
            self.rows.pop_front();
        }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Where training rows end: rows from here on belong to the held-out newest frames.
    fn holdout_start(&self) -> usize {
        let first_held = self.frames.saturating_sub(self.cfg.holdout_frames as u64) + 1;
        self.rows.partition_point(|r| r.frame < first_held)
    }

    /// Rows the trainer may draw from and rows held out.
    pub fn split(&self) -> (usize, usize) {
        let h = self.holdout_start();
        (h, self.rows.len() - h)
    }

    /// A batch of up to `n` training rows (rows x dim), drawn with replacement, each with
    /// weight 0.5^(age / half_life) by its stamp's age behind the newest training row.
    pub fn sample(&self, n: usize, rng: &mut Rng) -> Vec<f32> {
        let end = self.holdout_start();
        if end == 0 {
            return vec![];
        }
        let newest = self.rows[end - 1].time_ns;
        let half = (self.cfg.half_life_s * 1e9).max(1.0);
        let mut cum = Vec::with_capacity(end);
        let mut total = 0.0f64;
        for r in self.rows.range(..end) {
            total += 0.5f64.powf(newest.saturating_sub(r.time_ns) as f64 / half);
            cum.push(total);
        }
        let mut out = Vec::with_capacity(n * self.dim);
        for _ in 0..n {
            let u = rng.uniform() as f64 * total;
            let i = cum.partition_point(|&c| c <= u).min(end - 1);
            out.extend_from_slice(&self.rows[i].feature);
        }
        out
    }

    /// The held-out rows (rows x dim).
    pub fn holdout(&self) -> Vec<f32> {
        let h = self.holdout_start();
        self.rows
            .range(h..)
            .flat_map(|r| r.feature.iter().copied())
            .collect()
    }

    /// The held-out rows, copied (for `record_unseen_rows`).
    pub fn holdout_rows(&self) -> HeldOut {
        let h = self.holdout_start();
        HeldOut {
            first_id: self.rows.get(h).map_or(self.next_id, |r| r.id),
            rows: self.rows.len() - h,
            dim: self.dim,
            features: self.holdout(),
        }
    }

    /// Record the held-out rows' errors (one per row of `holdout()`, same order) by a model
    /// that has not trained on them, and return the newest `calibration_rows` errors so
    /// measured, newest first: the calibration sample.
    pub fn record_unseen(&mut self, errors: &[f32]) -> Vec<f32> {
        let held = self.holdout_rows();
        self.record_unseen_rows(&held, errors)
    }

    /// `record_unseen` for rows copied earlier (`holdout_rows`): each error goes to its own
    /// row, which may have been dropped since (then it is not recorded).
    pub fn record_unseen_rows(&mut self, held: &HeldOut, errors: &[f32]) -> Vec<f32> {
        debug_assert_eq!(held.dim, self.dim);
        let front = self.rows.front().map_or(self.next_id, |r| r.id);
        for (i, &e) in errors.iter().enumerate().take(held.rows) {
            let id = held.first_id + i as u64;
            if let Some(r) = id
                .checked_sub(front)
                .and_then(|k| self.rows.get_mut(k as usize))
            {
                r.unseen_error = Some(e);
            }
        }
        self.rows
            .iter()
            .rev()
            .filter_map(|r| r.unseen_error)
            .take(self.cfg.calibration_rows.max(1))
            .collect()
    }

    /// The stamps of the oldest and newest rows kept of each timeline, oldest first (one
    /// span per timeline: stamps of two timelines do not compare).
    pub fn spans(&self) -> Vec<(u64, u64)> {
        let mut out: Vec<(u64, u64, u64)> = vec![];
        for r in &self.rows {
            match out.last_mut() {
                Some(s) if s.0 == r.timeline => s.2 = r.stamp_ns,
                _ => out.push((r.timeline, r.stamp_ns, r.stamp_ns)),
            }
        }
        out.into_iter().map(|(_, a, b)| (a, b)).collect()
    }
}

/// The autoencoder being trained online: its layers, Adam's state and the steps taken.
pub struct OnlineTrainer {
    layers: Vec<Linear>,
    opt: Vec<(Adam, Adam)>,
    step: i32,
    pub batch: usize,
    pub lr: f32,
    rng: Rng,
    /// Mean per-row loss of recent batches (exponentially averaged).
    pub loss: Option<f64>,
}

impl OnlineTrainer {
    /// Start from a model's weights (a checkpoint, or `fresh`'s), with Adam's state new.
    pub fn new(start: &Autoencoder, batch: usize, lr: f32, seed: u64) -> OnlineTrainer {
        let layers = start.layers.clone();
        let opt = layers
            .iter()
            .map(|l| (Adam::new(l.weight.len()), Adam::new(l.bias.len())))
            .collect();
        OnlineTrainer {
            layers,
            opt,
            step: 0,
            batch: batch.max(1),
            lr,
            rng: Rng::new(seed ^ 0x4144_4150_5400),
            loss: None,
        }
    }

    /// An untrained autoencoder of these widths, initialised as the offline trainer does.
    pub fn fresh(widths: &[usize], seed: u64) -> Autoencoder {
        let mut rng = Rng::new(seed ^ 0x5354_4550_5000);
        Autoencoder {
            layers: init(widths, &mut rng),
            source: "<untrained>".into(),
            stats: None,
            extractor: None,
        }
    }

    pub fn steps(&self) -> usize {
        self.step as usize
    }

    /// A batch drawn from `buf`, for `train_on` (None: no training rows yet). Drawing is
    /// separate from the step so that a trainer thread holds the buffer only to draw.
    pub fn draw(&mut self, buf: &ReplayBuffer) -> Option<Vec<f32>> {
        let x = buf.sample(self.batch, &mut self.rng);
        (!x.is_empty()).then_some(x)
    }

    /// One Adam step on `x` (a drawn batch); returns its mean per-row loss.
    pub fn train_on(&mut self, x: &[f32]) -> f64 {
        let dim = self.layers[0].in_features;
        self.step += 1;
        let rows = (x.len() / dim).max(1);
        let loss = adam_step(&mut self.layers, &mut self.opt, x, self.lr, self.step) / rows as f64;
        self.loss = Some(match self.loss {
            Some(l) => 0.95 * l + 0.05 * loss,
            None => loss,
        });
        loss
    }

    /// The model as it stands, calibrated by the p95 rule on `buf`'s walked rows as this
    /// and earlier models saw them before training on them (`record_unseen`); with no such
    /// row yet it carries no statistics (the paper's fixed normalisation then applies).
    pub fn model(&self, buf: &mut ReplayBuffer) -> Autoencoder {
        let held = buf.holdout_rows();
        let mut m = self.current();
        let sample = buf.record_unseen_rows(&held, &held.errors(&m));
        Self::calibrate(&mut m, &sample);
        m
    }

    /// The model as it stands, uncalibrated (a copy of the weights).
    pub fn current(&self) -> Autoencoder {
        Autoencoder {
            layers: self.layers.clone(),
            source: "<adapted online>".into(),
            stats: None,
            extractor: None,
        }
    }

    /// `m` calibrated by the p95 rule on `sample` (`record_unseen`'s); an empty sample
    /// leaves it without statistics.
    pub fn calibrate(m: &mut Autoencoder, sample: &[f32]) {
        if !sample.is_empty() {
            m.stats = Some(ErrorStats {
                rule: Calibration::P95,
                ..ErrorStats::from_errors(sample)
            });
        }
    }
}
