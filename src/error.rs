//! One error type for the crate. Every variant names the thing that was wrong
//! (file, tensor, adapter, size) so the CLI can print it as one sentence.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(
        "no GPU adapter found{detail}. On headless Linux install a Vulkan driver, e.g. \
         `apt-get install -y mesa-vulkan-drivers` (lavapipe, a software adapter), or set \
         STEPP_ADAPTER to the name of one of: {available}"
    )]
    NoAdapter { detail: String, available: String },

    #[error("could not open the GPU device on adapter '{adapter}': {reason}")]
    Device { adapter: String, reason: String },

    #[error("GPU error during {stage}: {message}")]
    Gpu { stage: String, message: String },

    #[error("GPU device lost: {0}")]
    DeviceLost(String),

    #[error("GPU did not finish {stage} within {seconds} s (hung or far too slow adapter)")]
    Timeout { stage: String, seconds: u64 },

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },

    #[error(
        "{path}: pickle refers to '{global}', which a tensor state dict never needs; refusing to load it"
    )]
    ForbiddenGlobal { path: PathBuf, global: String },

    #[error("{path}: tensor '{name}' {message}")]
    Tensor {
        path: PathBuf,
        name: String,
        message: String,
    },

    #[error("{0}")]
    Input(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            message: message.into(),
        }
    }
    pub fn tensor(path: impl Into<PathBuf>, name: &str, message: impl Into<String>) -> Self {
        Error::Tensor {
            path: path.into(),
            name: name.to_string(),
            message: message.into(),
        }
    }
}

/// An error and the errors that caused it, as one line: "I/O error from writing: No space
/// left on device (os error 28)". Some crates' messages (mcap's) hide the cause.
pub fn with_causes(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let s = c.to_string();
        if !text.contains(&s) {
            text = format!("{text}: {s}");
        }
        cause = c.source();
    }
    text
}
