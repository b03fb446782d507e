//! Shared test helpers: one GPU per test binary, and comparisons whose tolerances follow
//! the precision (f32: error relative to the reference's scale; f16: cosine similarity).
#![allow(dead_code)]

pub mod live;

use std::sync::{Arc, OnceLock};

use stepp::gpu::{Gpu, GpuOptions};

/// What a test needs that some machines lack. `scripts/test` sets `STEPP_REQUIRE_<...>=1`
/// for every one this machine has, and there a test missing it fails instead of skipping,
/// so CI cannot pass by skipping what it could run.
#[derive(Clone, Copy, Debug)]
pub enum Need {
    /// A Vulkan (or Metal, DX12) adapter.
    Gpu,
    /// `../shared` beside the checkout: the authors' checkpoints.
    Shared,
    /// Root with `unshare` (private network and mount namespaces).
    Namespaces,
    /// ONNX Runtime's library.
    OnnxRuntime,
    /// Python's `cyclonedds`.
    Cyclone,
    /// colcon (colcon-core, colcon-ros-cargo) and cargo-ament-build, for the ROS 2 package.
    Colcon,
    /// An adapter with cooperative matrices of a shape the coop kernels take (lavapipe 26
    /// in the Debian sid root `scripts/test` makes, or a real GPU).
    CoopMatrix,
    /// mdBook, to build the book (docs/): `mdbook` on PATH or `STEPP_MDBOOK`.
    Mdbook,
}

impl Need {
    pub fn required_by(self) -> &'static str {
        match self {
            Need::Gpu => "STEPP_REQUIRE_GPU",
            Need::Shared => "STEPP_REQUIRE_SHARED",
            Need::Namespaces => "STEPP_REQUIRE_NAMESPACES",
            Need::OnnxRuntime => "STEPP_REQUIRE_ORT",
            Need::Cyclone => "STEPP_REQUIRE_CYCLONE",
            Need::CoopMatrix => "STEPP_REQUIRE_COOP",
            Need::Colcon => "STEPP_REQUIRE_COLCON",
            Need::Mdbook => "STEPP_REQUIRE_MDBOOK",
        }
    }
}

/// The running test does not run on this machine because `need` is missing (`why`): it
/// says so, and records it under the target folder, where `scripts/test` counts and lists
/// the skips in the suite's closing line. Where `scripts/test` found the machine has it
/// (`STEPP_REQUIRE_...=1`), the test fails here instead.
pub fn skip(need: Need, why: &str) {
    let var = need.required_by();
    if std::env::var(var).as_deref() == Ok("1") {
        panic!("{var}=1 but {why}");
    }
    let test = std::thread::current().name().unwrap_or("?").to_string();
    let binary = std::env::current_exe()
        .ok()
        .and_then(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .map(|s| s.rsplit_once('-').map_or(s.clone(), |(b, _)| b.to_string()))
        .unwrap_or_default();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("stepp-skips");
    let _ = std::fs::create_dir_all(&dir);
    let _ = std::fs::write(
        dir.join(format!("{binary}--{}", test.replace("::", "-"))),
        format!("{binary}::{test}: {why}\n"),
    );
    eprintln!("skipping {test}: {why}");
}

/// The test GPU (one per test binary); None, recorded as a skip, without an adapter.
pub fn gpu() -> Option<Arc<Gpu>> {
    static GPU: OnceLock<std::result::Result<Arc<Gpu>, String>> = OnceLock::new();
    let g = GPU.get_or_init(|| match Gpu::new(GpuOptions::default()) {
        Ok(g) => {
            eprintln!("test adapter: {}", g.describe());
            Ok(Arc::new(g))
        }
        Err(e) => Err(e.to_string()),
    });
    match g {
        Ok(g) => Some(g.clone()),
        Err(e) => {
            skip(Need::Gpu, &format!("no GPU adapter: {e}"));
            None
        }
    }
}

/// The test GPU where it has cooperative matrices the coop kernels take; None, recorded as
/// a skip naming what the adapter lacks, elsewhere.
pub fn coop_gpu() -> Option<Arc<Gpu>> {
    let gpu = gpu()?;
    match gpu.coop_missing() {
        None => Some(gpu),
        Some(why) => {
            skip(Need::CoopMatrix, &why);
            None
        }
    }
}

/// Whether this machine gives tests root with `unshare` for private network and mount
/// namespaces (as CI does); where not, the calling test is recorded as skipped.
pub fn namespaces() -> bool {
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0"));
    let unshare = |flag: &str| {
        std::process::Command::new("unshare")
            .args([flag, "true"])
            .status()
            .is_ok_and(|s| s.success())
    };
    if root && unshare("-n") && unshare("-m") {
        return true;
    }
    if root {
        panic!("running as root but `unshare -n`/`-m` fails: the namespace tests cannot run");
    }
    skip(
        Need::Namespaces,
        "it needs root and `unshare` for a private network or mount namespace",
    );
    false
}

pub fn fixture(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// Max |got - want| / max |want|, with the worst index, after checking shapes and finiteness.
pub fn rel_max_err(got: &[f32], want: &[f32]) -> (f32, usize) {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(g.is_finite(), "non-finite output {g} at {i}");
        let e = (g - w).abs() / scale;
        if e > worst.0 {
            worst = (e, i);
        }
    }
    worst
}

pub fn assert_close_f32(what: &str, got: &[f32], want: &[f32], tol: f32) {
    let (e, i) = rel_max_err(got, want);
    assert!(
        e <= tol,
        "{what}: max error {e:.3e} of scale > {tol:.1e}, worst at {i}: got {} want {}",
        got[i],
        want[i]
    );
}

/// Cosine similarity of each row of `dim` values: (mean, min, argmin).
pub fn row_cosines(got: &[f32], want: &[f32], dim: usize) -> (f64, f64, usize) {
    assert_eq!(got.len(), want.len());
    let rows = got.len() / dim;
    let mut sum = 0.0;
    let mut min = (f64::INFINITY, 0);
    for r in 0..rows {
        let (g, w) = (&got[r * dim..(r + 1) * dim], &want[r * dim..(r + 1) * dim]);
        let dot: f64 = g.iter().zip(w).map(|(a, b)| *a as f64 * *b as f64).sum();
        let ng: f64 = g.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        let nw: f64 = w.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        let c = if ng == 0.0 && nw == 0.0 {
            1.0
        } else {
            dot / (ng * nw).max(1e-30)
        };
        sum += c;
        if c < min.0 {
            min = (c, r);
        }
    }
    (sum / rows as f64, min.0, min.1)
}

pub fn assert_cosine(
    what: &str,
    got: &[f32],
    want: &[f32],
    dim: usize,
    mean_min: f64,
    min_min: f64,
) {
    let (mean, min, at) = row_cosines(got, want, dim);
    assert!(
        mean >= mean_min && min >= min_min,
        "{what}: cosine mean {mean:.6} (need {mean_min}), min {min:.6} at row {at} (need {min_min})"
    );
}

/// Deterministic pseudo-random values in [-scale, scale).
pub fn random(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    stepp::weights::seeded::uniform(&format!("test-{seed}"), seed, n)
        .into_iter()
        .map(|v| v * scale)
        .collect()
}

/// The authors' three trained checkpoints in ../shared/weights/stepp-upstream/, sorted.
/// None where that folder does not exist (a checkout without shared/); if it exists, it
/// must be readable and hold all three, or the test fails instead of skipping.
pub fn upstream_checkpoints() -> Option<Vec<std::path::PathBuf>> {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/weights/stepp-upstream");
    if !dir.exists() {
        skip(Need::Shared, &format!("{} is absent", dir.display()));
        return None;
    }
    let mut v: Vec<std::path::PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{} exists but cannot be read: {e}", dir.display()))
        .map(|e| {
            e.unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .path()
        })
        .filter(|p| p.extension().is_some_and(|x| x == "pth"))
        .collect();
    v.sort();
    assert_eq!(
        v.len(),
        3,
        "{} exists but holds {} of the authors' 3 checkpoints",
        dir.display(),
        v.len()
    );
    for p in &v {
        std::fs::File::open(p).unwrap_or_else(|e| panic!("{} cannot be read: {e}", p.display()));
    }
    Some(v)
}

/// One of the authors' checkpoints by file name (None where shared/ is absent).
pub fn upstream_checkpoint(name: &str) -> Option<std::path::PathBuf> {
    let all = upstream_checkpoints()?;
    Some(
        all.into_iter()
            .find(|p| p.file_name().is_some_and(|n| n == name))
            .unwrap_or_else(|| panic!("the authors' {name} is missing")),
    )
}

/// The tiny 2-block register ViT of the fixtures, at 56 px with 12 superpixels, f32, and
/// the paper's cost: the small engine the runner, hardening and head tests share.
pub fn tiny_engine_config() -> stepp::engine::EngineConfig {
    stepp::engine::EngineConfig {
        size: 56,
        precision: stepp::gpu::Precision::F32,
        slic: stepp::segments::SlicParams {
            segments: 12,
            ..Default::default()
        },
        cost: stepp::cost::CostSettings::for_model(None, Some(stepp::cost::Normalize::Paper))
            .unwrap(),
        placement: Default::default(),
    }
}

pub fn tiny_vit() -> stepp::features::VitWeights {
    stepp::features::VitWeights::load(&fixture("backbone/tiny_reg/model.pth")).unwrap()
}

/// A 30-frame 64x48 synthetic walk, a seeded 64-32-64 autoencoder for the tiny test
/// backbone and that backbone's weights, as paths for command lines.
pub struct TinyWalk {
    pub walk: String,
    pub model: String,
    pub weights: String,
}

/// `TinyWalk` in `d` (the walk rendered by `stepp synth`).
pub fn tiny_walk(d: &std::path::Path) -> TinyWalk {
    tiny_walk_with(d, 30, &[])
}

/// `tiny_walk` with `frames` frames.
pub fn tiny_walk_of(d: &std::path::Path, frames: usize) -> TinyWalk {
    tiny_walk_with(d, frames, &[])
}

/// `TinyWalk` of `frames` frames, with more `stepp synth` flags (`--depth-camera raw`).
pub fn tiny_walk_with(d: &std::path::Path, frames: usize, synth: &[&str]) -> TinyWalk {
    let walk = d.join("walk.mcap");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(["synth", "--frames", &frames.to_string(), "--size", "64x48"])
        .args(synth)
        .arg("--out")
        .arg(&walk)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let model = d.join("model.safetensors");
    stepp::autoencoder::Autoencoder::seeded(&[64, 32, 64])
        .save(&model)
        .unwrap();
    let s = |p: std::path::PathBuf| p.to_string_lossy().into_owned();
    TinyWalk {
        walk: s(walk),
        model: s(model),
        weights: s(fixture("backbone/tiny_reg/model.pth")),
    }
}

/// Copy a bag message by message through `edit(topic, data)`: None drops the message.
pub fn copy_bag(
    src: &std::path::Path,
    dst: &std::path::Path,
    edit: impl Fn(&str, &[u8]) -> Option<Vec<u8>>,
) {
    let src = stepp::data::bag::Bag::open(src).unwrap();
    let f = std::io::BufWriter::new(std::fs::File::create(dst).unwrap());
    let mut w = mcap::Writer::new(f).unwrap();
    let mut chans = std::collections::HashMap::new();
    for m in src.messages().unwrap() {
        let m = m.unwrap();
        let Some(data) = edit(m.topic(), &m.data) else {
            continue;
        };
        let id = *chans.entry(m.topic().to_string()).or_insert_with(|| {
            let (n, e, d) = m.schema_parts();
            let s = w.add_schema(n, e, d).unwrap();
            w.add_channel(s, m.topic(), "cdr", &Default::default())
                .unwrap()
        });
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: 0,
            log_time: m.log_time,
            publish_time: m.log_time,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    }
    w.finish().unwrap();
}

/// `src`'s messages `times` times over, each pass with the same header stamps but later
/// log times (as a looped `ros2 bag play` records them).
pub fn loop_bag(src: &std::path::Path, dst: &std::path::Path, times: u64) {
    let bag = stepp::data::bag::Bag::open(src).unwrap();
    let msgs: Vec<_> = bag.messages().unwrap().map(|m| m.unwrap()).collect();
    let (t0, t1) = (msgs[0].log_time, msgs.last().unwrap().log_time);
    let f = std::io::BufWriter::new(std::fs::File::create(dst).unwrap());
    let mut w = mcap::Writer::new(f).unwrap();
    let mut chans = std::collections::HashMap::new();
    for pass in 0..times {
        for m in &msgs {
            let id = *chans.entry(m.topic().to_string()).or_insert_with(|| {
                let (n, e, d) = m.schema_parts();
                let s = w.add_schema(n, e, d).unwrap();
                w.add_channel(s, m.topic(), "cdr", &Default::default())
                    .unwrap()
            });
            let log_time = m.log_time + pass * (t1 - t0 + 100_000_000);
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: 0,
                log_time,
                publish_time: log_time,
            };
            w.write_to_known_channel(&header, &m.data).unwrap();
        }
    }
    w.finish().unwrap();
}
