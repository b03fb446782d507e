//! Feature extraction (the paper's Sec. III-A): camera image -> preprocessing -> DINOv2
//! ViT-S/14 -> (H/14, W/14, 384) patch features.

pub mod backbone;
pub mod cpu;
pub mod gpu_preprocess;
pub mod ops;
pub mod preprocess;
pub mod vit;

pub use backbone::Backbone;
pub use vit::{VitConfig, VitWeights};
