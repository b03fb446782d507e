//! Whether several frames of one call go through the backbone as one batch or in turn.

use super::stages::Stages;

/// Whether `frames` frames of one call run as one batch on these stages:
/// `Placement::batch` when set, else `STEPP_BATCH=on|off`, else in turn.
pub(super) fn batches(st: &Stages, frames: usize) -> bool {
    if frames < 2 {
        return false;
    }
    if let Some(b) = st.config.placement.batch {
        return b;
    }
    match std::env::var("STEPP_BATCH").as_deref() {
        Ok("on") => true,
        _ => false,
    }
}
