//! Whether several frames of one call go through the backbone as one batch or in turn,
//! measured per engine (its adapter, backend and size) on its own calls: the first calls
//! of each number of frames alternate between the two ways (both give the same results),
//! and after a warm-up and `TIMED` calls of each the faster is kept, said in the log with
//! its figures. `Placement::batch` or `STEPP_BATCH=on|off` decide instead, measuring
//! nothing. On lavapipe and ONNX Runtime on the CPU the two ways measure alike (`stepp
//! bench`'s batch rows), so where a backend gains nothing its frames run in turn; on a GPU that
//! launches faster than it computes a small input, a batch fills it.

use std::collections::BTreeMap;
use std::sync::Mutex;

use super::stages::Stages;
use crate::backend::HostBackbone;
use crate::error::{Error, Result};
use crate::gpu::hold;

/// Timed calls of each way, after one warm-up of each (the plans' builds), before choosing.
pub const TIMED: usize = 3;

/// How much faster the batch must be to be kept (its best call under this fraction of the
/// best call in turn): a tie runs in turn, the simpler way.
pub const MARGIN: f64 = 0.97;

/// Whether calls measured `batched_ms` and `in_turn_ms` (ms, warm-ups dropped) keep the
/// batch: its fastest call beats the fastest in turn by `MARGIN`.
pub fn prefers_batch(batched_ms: &[f64], in_turn_ms: &[f64]) -> bool {
    let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    best(batched_ms) < MARGIN * best(in_turn_ms)
}

/// The measurements and choices of one engine, by number of frames per call.
#[derive(Default)]
pub(super) struct Batching {
    trials: Mutex<BTreeMap<usize, Trial>>,
}

#[derive(Default)]
struct Trial {
    /// Each call's ms, the first of each way its warm-up.
    batched: Vec<f64>,
    in_turn: Vec<f64>,
    chosen: Option<bool>,
}

/// How one call runs its frames.
#[derive(Clone, Copy, Debug)]
pub(super) struct Choice {
    pub batch: bool,
    /// The call is one of the measured ones: its time goes to `record`.
    pub timed: bool,
}

impl Batching {
    /// How a call of `frames` frames runs on these stages.
    pub fn choose(&self, st: &Stages, frames: usize) -> Result<Choice> {
        let fixed = |batch| {
            Ok(Choice {
                batch,
                timed: false,
            })
        };
        if frames < 2 {
            return fixed(false);
        }
        if let Some(b) = st.config.placement.batch {
            return fixed(b);
        }
        match std::env::var("STEPP_BATCH").as_deref() {
            Ok("on") => return fixed(true),
            Ok("off") => return fixed(false),
            Ok("") | Err(_) => {}
            Ok(other) => {
                return Err(Error::Config(format!(
                    "STEPP_BATCH={other}: expected on or off"
                )));
            }
        }
        // The CPU reference backbone runs a batch in turn anyway: nothing to measure.
        if st.backbone.is_none() && !matches!(st.host_backbone, Some(HostBackbone::Onnx { .. })) {
            return fixed(false);
        }
        let trials = hold(&self.trials);
        match trials.get(&frames) {
            Some(Trial {
                chosen: Some(b), ..
            }) => fixed(*b),
            // the way measured less so far next, the batch first
            t => Ok(Choice {
                batch: t.is_none_or(|t| t.batched.len() <= t.in_turn.len()),
                timed: true,
            }),
        }
    }

    /// A measured call's time; the choice is made once each way has its warm-up and
    /// `TIMED` calls.
    pub fn record(&self, frames: usize, batch: bool, ms: f64) {
        let mut trials = hold(&self.trials);
        let t = trials.entry(frames).or_default();
        if t.chosen.is_some() {
            return;
        }
        match batch {
            true => t.batched.push(ms),
            false => t.in_turn.push(ms),
        }
        if t.batched.len() > TIMED && t.in_turn.len() > TIMED {
            let (b, i) = (&t.batched[1..], &t.in_turn[1..]);
            let keep = prefers_batch(b, i);
            let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
            log::info!(
                "{frames} frames per call: batched {:.1} ms, in turn {:.1} ms (fastest of {TIMED} calls each): {}",
                best(b),
                best(i),
                if keep {
                    "batched from now on"
                } else {
                    "in turn from now on"
                }
            );
            t.chosen = Some(keep);
        }
    }

    /// The choice for calls of `frames` frames, once made (None while measuring).
    pub fn chosen(&self, frames: usize) -> Option<bool> {
        hold(&self.trials).get(&frames).and_then(|t| t.chosen)
    }
}
