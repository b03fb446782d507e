//! `/rosout`: the node's log records as `rcl_interfaces/Log`, logger name `<ns>.<node>`
//! (rcl's), beside stderr. The library prints nothing itself: while a node runs it holds
//! the tap open, and whoever prints the `log` records (the CLI's logger) hands each one to
//! `forward` too; the node's status lines go out the same way.

use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use super::args::LogLevel;
use super::interfaces::log_message;
use crate::gpu::hold;
use crate::robot::network::{RawWriter, publish};

pub const ROSOUT_TOPIC: &str = "/rosout";

/// A running node's rosout writer and logger name.
pub struct Rosout {
    writer: RawWriter,
    logger: String,
    /// Records below this are not published (`--log-level`).
    min: LogLevel,
}

static TAP: Mutex<Option<Arc<Rosout>>> = Mutex::new(None);

/// The wall clock, ns since the epoch (rosout and diagnostics stamps).
pub fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Rosout {
    pub fn new(writer: RawWriter, logger: String, min: LogLevel) -> Rosout {
        Rosout {
            writer,
            logger,
            min,
        }
    }

    /// Publish one record (never blocks; a full window drops it).
    pub fn log(&self, level: LogLevel, msg: &str, file: &str, function: &str, line: u32) {
        if level < self.min {
            return;
        }
        let m = log_message(
            wall_ns(),
            level as u8,
            &self.logger,
            msg,
            file,
            function,
            line,
        );
        let _ = publish(&self.writer, m, ROSOUT_TOPIC);
    }
}

/// While the guard lives, `forward` publishes on this node's `/rosout`.
pub struct Tap(Arc<Rosout>);

impl Tap {
    pub fn open(r: Rosout) -> Tap {
        let r = Arc::new(r);
        *hold(&TAP) = Some(r.clone());
        Tap(r)
    }

    pub fn rosout(&self) -> &Rosout {
        &self.0
    }
}

impl Drop for Tap {
    fn drop(&mut self) {
        let mut t = hold(&TAP);
        if t.as_ref().is_some_and(|r| Arc::ptr_eq(r, &self.0)) {
            *t = None;
        }
    }
}

/// Hand a `log` record to the running node's `/rosout`, if one runs (the CLI's logger
/// calls this for every record it prints). Only stepp's own records: dependencies' are
/// not the node's to report.
pub fn forward(r: &log::Record) {
    let ours = r.target() == "stepp" || r.target().starts_with("stepp::");
    if !ours {
        return;
    }
    let Some(tap) = hold(&TAP).clone() else {
        return;
    };
    let level = match r.level() {
        log::Level::Error => LogLevel::Error,
        log::Level::Warn => LogLevel::Warn,
        log::Level::Info => LogLevel::Info,
        _ => LogLevel::Debug,
    };
    tap.log(
        level,
        &r.args().to_string(),
        r.file().unwrap_or(""),
        r.module_path().unwrap_or(""),
        r.line().unwrap_or(0),
    );
}
