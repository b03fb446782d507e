//! `--adapt` for `run`, `node` and `demo`: the flags of online adaptation, and the engine
//! for `--model none` (an untrained autoencoder that adaptation trains from nothing).

use std::path::{Path, PathBuf};

use super::{ModelArgs, positive};
use stepp::autoencoder::Autoencoder;
use stepp::data::path::{Horizon, PathConfig};
use stepp::engine::Stepp;
use stepp::robot::adapt::{AdaptConfig, AdaptStatus, Pace, SaveTo};
use stepp::training::online::ReplayConfig;
use stepp::{Error, Result};

#[derive(clap::Args, Clone, Debug)]
pub struct AdaptArgs {
    /// Learn from the robot's own footprints while it walks (README "Online adaptation");
    /// with `--model none`, from nothing.
    #[arg(long)]
    pub adapt: bool,
    /// Write the adapted checkpoint here (train's format) at the end, and every
    /// --save-every-min minutes while running.
    #[arg(long, requires = "adapt")]
    pub save_model: Option<PathBuf>,
    /// Minutes between saves of the adapted checkpoint while running (with --save-model).
    #[arg(long, requires = "save_model", value_parser = positive)]
    pub save_every_min: Option<f64>,
    /// Replay buffer rows at most (the oldest go first).
    #[arg(long, default_value_t = 20_000)]
    pub replay_rows: usize,
    /// A row this many seconds older than the newest is drawn half as often.
    #[arg(long, default_value_t = 120.0, value_parser = positive)]
    pub replay_half_life_s: f64,
    /// The newest frames whose rows are held out to calibrate each model (p95 rule).
    #[arg(long, default_value_t = 10)]
    pub holdout_frames: usize,
    /// The p95 is taken over the newest this-many walked rows' errors, each measured while
    /// the row was held out (README "Online adaptation").
    #[arg(long, default_value_t = 200)]
    pub calibration_rows: usize,
    /// Future path over the next n frames (the paper: 40), as `extract --horizon-frames`.
    #[arg(long, default_value_t = 40)]
    pub adapt_horizon_frames: usize,
    /// Future path over this many metres walked instead.
    #[arg(long, value_parser = positive)]
    pub adapt_horizon_m: Option<f64>,
    /// Footprint width, m, as `extract --footprint`.
    #[arg(long, default_value_t = 0.3)]
    pub adapt_footprint: f64,
    /// Every n-th frame becomes training rows.
    #[arg(long, default_value_t = 2)]
    pub adapt_stride: usize,
    /// Rows in each gradient step's batch.
    #[arg(long, default_value_t = 32)]
    pub adapt_batch: usize,
    /// Adam's learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub adapt_lr: f32,
    /// Training rows before the first step.
    #[arg(long, default_value_t = 64)]
    pub adapt_min_rows: usize,
    /// Live pace (node, run --realtime): gradient steps a second on a trainer thread.
    #[arg(long, default_value_t = 40.0, value_parser = positive)]
    pub steps_per_s: f64,
    /// Live pace: seconds between models handed to the engine.
    #[arg(long, default_value_t = 5.0, value_parser = positive)]
    pub update_s: f64,
    /// Recorded pace (run, demo; reproducible): gradient steps after each frame.
    #[arg(long, default_value_t = 4)]
    pub steps_per_frame: usize,
    /// Recorded pace: frames between models handed to the engine.
    #[arg(long, default_value_t = 2)]
    pub update_frames: usize,
    /// Seed of the untrained start and the batches.
    #[arg(long, default_value_t = 0)]
    pub adapt_seed: u64,
}

impl AdaptArgs {
    /// The adaptation's settings; `live`: the trainer on a thread at wall-clock pace,
    /// else in step with the frames.
    pub fn config(&self, camera_height: f64, live: bool) -> AdaptConfig {
        AdaptConfig {
            path: PathConfig {
                horizon: self
                    .adapt_horizon_m
                    .map(Horizon::Metres)
                    .unwrap_or(Horizon::Frames(self.adapt_horizon_frames)),
                camera_height,
                footprint: self.adapt_footprint,
                ..Default::default()
            },
            replay: ReplayConfig {
                capacity: self.replay_rows,
                half_life_s: self.replay_half_life_s,
                holdout_frames: self.holdout_frames,
                calibration_rows: self.calibration_rows,
            },
            frame_stride: self.adapt_stride,
            batch: self.adapt_batch,
            lr: self.adapt_lr,
            min_rows: self.adapt_min_rows,
            pace: if live {
                Pace::Wall {
                    steps_per_s: self.steps_per_s,
                    update_s: self.update_s,
                }
            } else {
                Pace::Frames {
                    steps: self.steps_per_frame,
                    update_frames: self.update_frames,
                }
            },
            seed: self.adapt_seed,
            save: self.save_model.as_ref().map(|p| SaveTo {
                path: p.clone(),
                every: self
                    .save_every_min
                    .map(|m| std::time::Duration::from_secs_f64(m * 60.0)),
            }),
            ..Default::default()
        }
    }
}

/// `--model none`: an untrained autoencoder, for `--adapt` only.
pub fn untrained_model(m: &ModelArgs) -> bool {
    m.model == Path::new("none")
}

/// The engine for `m`, and with `--adapt` the autoencoder it runs (adaptation's start)
/// and whether that is `--model none`'s untrained one.
pub fn engine(
    m: &ModelArgs,
    a: &AdaptArgs,
    adapter: &Option<String>,
) -> Result<(Stepp, Option<(Autoencoder, bool)>)> {
    if !untrained_model(m) {
        let engine = m.engine(adapter, |_| {})?;
        let start = match a.adapt {
            true => Some((
                Autoencoder::load(&stepp::model::checkpoint_path(&m.model)?)?,
                false,
            )),
            false => None,
        };
        return Ok((engine, start));
    }
    if !a.adapt {
        return Err(Error::Config(
            "--model none is an untrained autoencoder: it needs --adapt to learn one".into(),
        ));
    }
    let mut opts = m.options(adapter);
    opts.gpu = Some(super::gpu(adapter)?);
    let (engine, untrained) = Stepp::untrained(a.adapt_seed, &opts)?;
    Ok((engine, Some((untrained, true))))
}

/// What `stepp extract` records of how features were made, for a saved adapted model
/// (so `infer` and `eval` run it with the same settings).
pub fn extractor(engine: &Stepp) -> serde_json::Value {
    let c = engine.config();
    serde_json::json!({
        "backbone": engine.info().map_or("", |i| i.weights.as_str()),
        "size": c.size, "precision": engine.precision().name(),
        "segments": c.slic.segments, "compactness": c.slic.compactness,
    })
}

/// The summary's adaptation lines.
pub fn status_line(s: &AdaptStatus) -> String {
    format!(
        "adaptation: {} rows kept ({} added from {} frames, {} held out), {} waiting for their footprint, {} given up; {} steps, {} models (now version {}), loss {}, calibration p95 {}{}",
        s.rows,
        s.rows_added,
        s.frames_with_rows,
        s.held_out,
        s.pending,
        s.expired,
        s.steps,
        s.updates,
        s.model_version,
        s.loss.map_or("-".into(), |l| format!("{l:.4}")),
        s.p95.map_or("-".into(), |p| format!("{p:.4}")),
        s.last_error
            .as_ref()
            .map_or(String::new(), |e| format!("; last problem: {e}"))
    )
}
