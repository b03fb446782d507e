//! The paper's online half: cost images and pointclouds for the local planner, and the
//! bag-to-bag runner that behaves like the live system.

pub mod cloud;
pub mod runner;
pub mod source;
pub mod sync;
pub mod writer;
