//! The GPU machinery: adapter errors, pipeline caching, validation errors surfacing as
//! errors instead of zeroed output.

mod common;

use common::{fixture, gpu};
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

/// Kernel tuning: `stepp tune` times every variant, keeps the fastest of each class and
/// caches the choice under the adapter's key; later runs take it from the cache, and the
/// override variables still win over it.
#[test]
fn kernel_tuning_is_measured_cached_and_overridable() {
    if gpu().is_none() {
        return;
    }
    let cache = std::env::temp_dir().join(format!("stepp-tuning-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cache);
    let stepp = |args: &[&str], env: &[(&str, &str)]| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"));
        cmd.args(args)
            .env("XDG_CACHE_HOME", &cache)
            .env_remove("STEPP_TUNE");
        for (k, v) in env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{text}");
        text
    };
    let out = stepp(&["tune"], &[]);
    for v in [
        "matmul register",
        "matmul tiled",
        "attention split",
        "attention flash",
        "slic window",
        "slic gather",
        "slic native",
    ] {
        assert!(out.contains(v), "no timing for {v}:\n{out}");
    }
    let file = cache.join("stepp/tuning.json");
    let all: std::collections::BTreeMap<String, stepp::gpu::tuning::Tuning> =
        serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(all.len(), 1);
    let t = all.values().next().unwrap();
    // The choice is the fastest measured of each class.
    let fastest = |class: &str| {
        t.timings_ms
            .iter()
            .filter(|(k, _)| k.starts_with(class))
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, _)| k[class.len() + 1..].to_string())
            .unwrap()
    };
    assert_eq!(t.matmul, fastest("matmul"));
    assert_eq!(t.attention, fastest("attention"));
    assert_eq!(t.slic, fastest("slic"));
    assert!(t.key.contains(&gpu().unwrap().info.name), "{}", t.key);
    // A later run takes the cached choice without measuring; an override beats it.
    let img = std::env::temp_dir().join(format!("stepp-tuning-{}.png", std::process::id()));
    std::fs::copy(fixture("preprocess/src.png"), &img).unwrap();
    let labels = cache.join("l.npy");
    let args = [
        "slic",
        "--image",
        img.to_str().unwrap(),
        "--size",
        "112",
        "--segments",
        "30",
        "--out",
        labels.to_str().unwrap(),
    ];
    let out = stepp(&args, &[]);
    assert!(
        !out.contains("tuning kernels"),
        "measured again despite the cache:\n{out}"
    );
    assert!(out.contains(&format!("SLIC: {} kernel", t.slic)), "{out}");
    let other = if t.slic == "window" {
        "gather"
    } else {
        "window"
    };
    let out = stepp(&args, &[("STEPP_SLIC", other)]);
    assert!(out.contains(&format!("SLIC: {other} kernel")), "{out}");
    // STEPP_TUNE=off: the defaults by adapter type, nothing measured.
    let _ = std::fs::remove_dir_all(&cache);
    let out = stepp(&args, &[("STEPP_TUNE", "off")]);
    assert!(!out.contains("tuning kernels") && !file.exists(), "{out}");
    let _ = std::fs::remove_dir_all(&cache);
    let _ = std::fs::remove_file(&img);
}
