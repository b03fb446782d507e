//! The paper's online half: cost images and pointclouds for the local planner, and the
//! bag-to-bag runner that behaves like the live system, the live ROS 2 node (`live`) and
//! bag playback onto the network (`play`).

pub mod adapt;
pub mod cameras;
pub mod cloud;
pub mod costmap;
pub mod foxglove;
pub mod live;
pub mod network;
pub mod pipeline;
pub mod play;
pub mod queue;
pub mod ros;
pub mod runner;
pub mod source;
pub mod supervise;
pub mod sync;
pub mod world;
pub mod writer;
