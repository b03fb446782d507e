//! stepp: STEPP (Semantic Traversability Estimation using Pose Projected Features) as a
//! wgpu compute engine. The modules follow the paper's pipeline, on shared machinery:
//! - `features` (preprocessing, the DINOv2 backbone), `segments` (SLIC, pooling),
//!   `autoencoder` (the MLP and its reconstruction error), `cost` (normalisation, painting),
//!   joined per frame by `engine` (`head`: pooling, the autoencoder and the cost on the host,
//!   for CPU adapters);
//! - the offline half: `data` (bags, messages, geometry, future-path projection, synthetic
//!   walks) and `training` (the training set, training, evaluation);
//! - the online half: `robot` (synchronised frames, the pipeline, pointclouds, the writer);
//! - machinery: `gpu` (the ground floor), `nn` (the matmul every network runs on), `tune`
//!   (kernel variants measured per adapter), `weights`, `backend` and `onnx`, `io`, `pictures`;
//! - around it: `demo` (the main job), `bench`, `fuzz`.

pub mod autoencoder;
pub mod backend;
// The CLI's machinery, not the embedder's face: reachable for the binary, out of the docs.
#[doc(hidden)]
pub mod bench;
pub mod cost;
pub mod data;
#[doc(hidden)]
pub mod demo;
pub mod engine;
pub mod error;
pub mod features;
#[doc(hidden)]
pub mod fuzz;
pub mod gpu;
pub mod head;
pub mod io;
pub mod model;
pub mod nn;
pub mod npy;
pub mod onnx;
pub mod pictures;
pub mod progress;
pub mod robot;
pub mod segments;
pub mod training;
pub mod tune;
pub mod weights;

pub use engine::{CostFrame, EngineConfig, ModelInfo, Placement, Processed, Stepp, Want};
pub use error::{Error, ErrorKind, Result};
pub use features::preprocess::{RgbImage, RgbView};
pub use model::{Options, Weights};
pub use robot::pipeline::{Frame, Pipeline, RunConfig};
