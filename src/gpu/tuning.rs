//! Kernel variants picked per adapter by measurement: on the first use of an adapter, each
//! matmul, attention and SLIC variant is timed on a mid-size problem (the 448 input's
//! shapes), the fastest of each class is kept, and the choice is cached per adapter name,
//! backend, driver and kernel sources in `$XDG_CACHE_HOME/stepp/tuning.json` (else
//! `~/.cache/stepp/`), so later runs start at once. `STEPP_MATMUL`, `STEPP_ATTENTION`
//! and `STEPP_SLIC` still override it; `STEPP_TUNE=off` skips it (each variant's default by
//! adapter type), as do fault-injection runs, whose wait counting must stay the pipeline's.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use super::{Gpu, Precision};
use crate::error::Result;

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Tuning {
    /// Adapter, backend, driver and a hash of the kernel sources.
    pub key: String,
    pub matmul: String,
    pub attention: String,
    pub slic: String,
    /// Every variant's time, ms (min of 3 after a warm-up).
    pub timings_ms: BTreeMap<String, f64>,
}

/// What identifies an adapter's measurements: a new driver or changed kernels re-measure.
pub fn key(gpu: &Gpu) -> String {
    let i = &gpu.info;
    let mut h: u64 = 0xcbf29ce484222325; // FNV-1a over every kernel's source
    for (name, src) in super::SHADERS {
        for b in name.bytes().chain(src.bytes()) {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
    }
    format!(
        "{} | {:?} | {} {} | kernels {h:016x}",
        i.name, i.backend, i.driver, i.driver_info
    )
}

pub fn cache_path() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))?;
    Some(base.join("stepp").join("tuning.json"))
}

fn read_cache(path: &std::path::Path) -> BTreeMap<String, Tuning> {
    std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default()
}

/// This adapter's tuning: cached, else measured now (once per process), else None when
/// tuning is off or failed (with a warning).
pub fn tuned(gpu: &Arc<Gpu>) -> Option<&Tuning> {
    gpu.tuning
        .get_or_init(|| {
            if std::env::var("STEPP_TUNE").as_deref() == Ok("off")
                || std::env::var_os("STEPP_FAULT_GPU_WAIT").is_some()
            {
                return None;
            }
            let k = key(gpu);
            let path = cache_path();
            // One measurement per process: threads that open their own device meanwhile
            // wait here and then find the cache written.
            static MEASURING: std::sync::Mutex<()> = std::sync::Mutex::new(());
            let _one = super::hold(&MEASURING);
            if let Some(t) = path.as_ref().and_then(|p| read_cache(p).remove(&k)) {
                return Some(t);
            }
            eprintln!(
                "tuning kernels for '{}' (once; cached in {})",
                gpu.info.name,
                path.as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "memory only: no HOME".into())
            );
            match measure(gpu) {
                Ok(t) => {
                    if let Some(p) = &path
                        && let Err(e) = save(p, &t)
                    {
                        eprintln!("warning: tuning not cached: {e}");
                    }
                    Some(t)
                }
                Err(e) => {
                    eprintln!(
                        "warning: kernel tuning failed ({e}); using the defaults by adapter type"
                    );
                    None
                }
            }
        })
        .as_ref()
}

/// Add `t` to the cache file (atomically: other processes read a whole file or none).
pub fn save(path: &std::path::Path, t: &Tuning) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| crate::error::Error::io(dir, e))?;
    }
    let mut all = read_cache(path);
    all.insert(t.key.clone(), t.clone());
    let json = serde_json::to_vec_pretty(&all).expect("tuning serialises");
    crate::io::write_atomic(path, &json)
}

/// The fastest of `names` in `class` ("matmul", "attention", "slic") by `timings`; the
/// first name when none was timed.
pub fn fastest<'a>(timings: &BTreeMap<String, f64>, class: &str, names: &[&'a str]) -> &'a str {
    let t = |n: &&str| {
        timings
            .get(&format!("{class} {n}"))
            .copied()
            .unwrap_or(f64::INFINITY)
    };
    names
        .iter()
        .min_by(|a, b| t(a).total_cmp(&t(b)))
        .copied()
        .unwrap_or(names[0])
}

/// Time every variant and keep the fastest of each class.
pub fn measure(gpu: &Arc<Gpu>) -> Result<Tuning> {
    use crate::features::ops::{AttentionKernel, MatmulKernel};
    use crate::segments::slic::SlicKernel;
    let mut timings = BTreeMap::new();
    // The 448 input: 1025 tokens, ViT-S's 384 -> 1536 MLP and its attention.
    let (tokens, dim) = (1025, 384);
    let flops = 2.0 * (tokens * 4 * dim * dim) as f64;
    for k in MatmulKernel::ALL {
        let g = crate::bench::matmul_gflops(gpu, k, Precision::F32, tokens, 4 * dim, dim, 3)?;
        timings.insert(format!("matmul {}", k.name()), flops / g / 1e6);
    }
    let names: Vec<&str> = MatmulKernel::ALL.iter().map(|k| k.name()).collect();
    let matmul = fastest(&timings, "matmul", &names).to_string();
    let mk = MatmulKernel::ALL
        .into_iter()
        .find(|k| k.name() == matmul)
        .expect("a measured kernel");
    let att_flops = 4.0 * (tokens * tokens * dim) as f64;
    for a in [AttentionKernel::Split, AttentionKernel::Flash] {
        let g = crate::bench::attention_gflops(gpu, a, mk, Precision::F32, tokens, dim, 3)?;
        timings.insert(format!("attention {}", a.name()), att_flops / g / 1e6);
    }
    let attention = fastest(&timings, "attention", &["split", "flash"]).to_string();
    for k in SlicKernel::ALL {
        timings.insert(
            format!("slic {}", k.name()),
            crate::bench::slic_ms(gpu, k, 448)?,
        );
    }
    let slic = fastest(&timings, "slic", &["window", "gather", "native"]).to_string();
    Ok(Tuning {
        key: key(gpu),
        matmul,
        attention,
        slic,
        timings_ms: timings,
    })
}
