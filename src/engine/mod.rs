//! The engine: camera images in, cost images out, one call for one frame or several
//! (`Stepp::process`). Preprocessing, DINOv2, SLIC, pooling, the autoencoder and the cost
//! painting are recorded once per camera size and replayed in one GPU submission; only the
//! cost image comes back. On CPU adapters the head (pooling, autoencoder, cost) runs on
//! the host instead (`crate::head`), and with a host backbone and native SLIC a frame then
//! never touches the GPU. Frames due together go through the backbone as one batch where
//! the backend gains from it.
//!
//! By responsibility, bottom up: `results` (what a call asks for and gets back), `stages`
//! (what an engine is built of), `gpu_head` (the head recorded for the GPU), `plans` (one
//! camera size's plan, and running frames through plans), `host_head` (the head on the
//! host), `stepp` (the engine), `batching` (batch or in turn), `call` (the one call),
//! `stream` (frames in flight).

pub mod batching;
mod call;
mod gpu_head;
mod host_head;
mod plans;
mod results;
mod stages;
mod stepp;
mod stream;

pub use call::{AsView, Frames};
pub use results::{CostFrame, Processed, SegmentDetails, SegmentFeatures, StageTimes, Want};
pub use stages::{BackboneSource, EngineConfig, ModelInfo, Placement};
pub use stepp::Stepp;
pub use stream::FrameStream;
