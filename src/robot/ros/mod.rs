//! The node as ROS 2 tools expect one, without ROS: rcl's argument grammar (`args`), names
//! and remapping (`names`), parameters from flags, `-p` and params files (`params`, read
//! as rcl reads YAML: `yaml`), the plumbing messages (`interfaces`), the rcl_interfaces
//! parameter services for rmw_fastrtps and rmw_cyclonedds clients (`services`),
//! `/rosout` (`rosout`), `/diagnostics` (`diagnostics`) and the whole of it beside the
//! pipeline (`node`). The node's graph registration (`ros_discovery_info`) is the
//! network's own (`robot::network`).

pub mod args;
pub mod diagnostics;
pub mod interfaces;
pub mod names;
pub mod node;
pub mod params;
pub mod rosout;
pub mod services;
pub mod yaml;
