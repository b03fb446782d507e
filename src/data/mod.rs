//! The paper's offline half: recorded walks (ROS 2 MCAP bags or image folders with a TUM
//! trajectory), their messages, the camera geometry and the future-path projection.

pub mod bag;
pub mod cdr;
pub mod frames;
pub mod geometry;
pub mod messages;
pub mod path;
pub mod schemas;
pub mod synth;
pub mod walk;
