//! The GPU machinery every stage shares, and the ground floor of the crate: it imports
//! nothing above it. One headless device (`device`), shader assembly and validation
//! (`shaders`), the cache of recorded plans (`plans`), the record of which kernel variants
//! are fastest here (`tuning`; the measuring is `crate::tune`), and the one lock policy
//! (`sync::hold`).

pub mod device;
pub mod plans;
pub mod shaders;
pub mod sync;
pub mod tuning;

pub use device::{Allocations, Gpu, GpuOptions, Mapping, PipelineKey, Step, coop_offered};
pub use plans::PlanCache;
pub use shaders::{CoopShape, Elem, Precision, SHADERS};
pub use sync::hold;
