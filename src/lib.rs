//! stepp: STEPP (Semantic Traversability Estimation using Pose Projected Features) as a
//! wgpu compute engine: a camera image in, its traversability cost image out (DINOv2
//! features, SLIC superpixels, an autoencoder's reconstruction error).
//!
//! One entry point, [`Stepp::from_checkpoint`], which the `stepp` command line calls too:
//!
//! ```
//! use stepp::{Options, RgbImage, Stepp, Weights};
//!
//! // A checkpoint of the paper's autoencoder widths and seeded DINOv2 weights, so that this
//! // runs with no download. In real use: a trained model, its path or a `stepp weights
//! // fetch` name ("stepp-all"), `Options::default()` and `RgbImage::open(photo)`.
//! let model = std::env::temp_dir().join(format!("stepp-lib-{}.safetensors", std::process::id()));
//! stepp::autoencoder::Autoencoder::seeded(&[384, 32, 384]).save(&model)?;
//! let opts = Options::default().weights(Weights::Seeded).size(56).segments(12);
//! let engine = Stepp::from_checkpoint(&model, &opts)?;
//!
//! let photo = RgbImage { width: 64, height: 48, data: vec![120; 64 * 48 * 3] };
//! let frame = engine.process(&photo)?;
//! let threshold = engine.config().cost.threshold();
//! let traversable = frame.cost.iter().filter(|&&c| c < threshold).count();
//! assert_eq!((frame.width, frame.height), (64, 48));
//! assert!(traversable <= frame.cost.len());
//! # std::fs::remove_file(&model).ok();
//! # Ok::<(), stepp::Error>(())
//! ```
//!
//! [`Pipeline`] turns placed camera, depth and pose frames into pointclouds and costmaps
//! for a planner, as `stepp run` and `stepp node` do. The book (`docs/`, `mdbook build
//! docs`) is the reference: its Rust chapter, and its architecture chapter for the map of
//! every source file.
//!
//! The modules follow the paper's pipeline, on shared machinery:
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

pub use engine::{CostFrame, EngineConfig, ModelInfo, Placement, Stepp};
pub use error::{Error, ErrorKind, Result};
pub use features::preprocess::{RgbImage, RgbView};
pub use model::{Options, Weights};
pub use robot::pipeline::{Frame, Pipeline, RunConfig};
