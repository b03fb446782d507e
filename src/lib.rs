//! stepp: STEPP (Semantic Traversability Estimation using Pose Projected Features) as a
//! wgpu compute engine. The modules follow the paper's pipeline:
//! `features` (DINOv2 ViT-S/14 backbone and its preprocessing) on the shared `gpu`
//! machinery, with `weights` readers for the checkpoints it needs.

pub mod autoencoder;
pub mod backend;
pub mod bench;
pub mod cost;
pub mod data;
pub mod demo;
pub mod engine;
pub mod error;
pub mod features;
pub mod fuzz;
pub mod gpu;
pub mod io;
pub mod nn;
pub mod npy;
pub mod onnx;
pub mod pictures;
pub mod robot;
pub mod segments;
pub mod training;
pub mod weights;

pub use error::{Error, Result};
