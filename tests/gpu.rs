//! The GPU machinery: adapter errors, pipeline caching, validation errors surfacing as
//! errors instead of zeroed output.

mod common;

use common::gpu;
use stepp::gpu::{Elem, Gpu, GpuOptions, PipelineKey};

#[test]
fn a_missing_adapter_says_how_to_get_one() {
    let err = Gpu::new(GpuOptions {
        adapter: Some("no-such-adapter-xyz".into()),
        ..Default::default()
    })
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("no-such-adapter-xyz") && err.contains("mesa-vulkan-drivers"),
        "{err}"
    );
}

#[test]
fn pipelines_are_built_once_per_key() {
    let Some(gpu) = gpu() else { return };
    let key = PipelineKey::new("layernorm", Elem::F32, Elem::F32);
    let a = gpu.pipeline(&key).unwrap();
    let b = gpu.pipeline(&key).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a, &b));
    let c = gpu
        .pipeline(&PipelineKey::new("layernorm", Elem::F32, Elem::F16))
        .unwrap();
    assert!(!std::sync::Arc::ptr_eq(&a, &c));
}

#[test]
fn a_validation_error_is_an_error_not_a_zeroed_buffer() {
    if gpu().is_none() {
        return;
    }
    // Its own device: the error must not leak into other tests.
    let gpu = Gpu::new(GpuOptions::default()).unwrap();
    let pipeline = gpu
        .pipeline(&PipelineKey::new("patch_embed", Elem::F32, Elem::F32))
        .unwrap();
    let tiny = gpu.storage_buffer("too small for a uniform", 4);
    // Binding 0 must be a uniform buffer: wgpu rejects this bind group.
    let step = gpu.step("bad", pipeline, &[&tiny, &tiny, &tiny], [1, 1, 1]);
    let err = gpu.run("a bad dispatch", &[step]).unwrap_err().to_string();
    assert!(
        err.contains("a bad dispatch") || err.contains("GPU error"),
        "{err}"
    );
}
