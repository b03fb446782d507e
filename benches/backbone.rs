//! `cargo bench`: the same measurement as `stepp bench`, at small sizes so it finishes
//! quickly on a software adapter. Sizes/precisions can be overridden with
//! STEPP_BENCH_SIZES=224,448, STEPP_BENCH_PRECISION=f16,f32, STEPP_BENCH_BACKENDS=wgpu,onnx
//! and STEPP_BENCH_BATCH_SIZES=224 (two frames batched against two in turn).

use std::sync::Arc;

use stepp::bench::{BenchOptions, run};
use stepp::features::VitWeights;
use stepp::gpu::{Gpu, GpuOptions, Precision};

fn list<T: clap::ValueEnum>(var: &str, default: &str) -> Vec<T> {
    std::env::var(var)
        .unwrap_or_else(|_| default.to_string())
        .split(',')
        .filter_map(|s| T::from_str(s.trim(), true).ok())
        .collect()
}

fn sizes(var: &str, default: &str) -> Vec<usize> {
    std::env::var(var)
        .unwrap_or_else(|_| default.to_string())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn main() {
    let gpu = match Gpu::new(GpuOptions::default()) {
        Ok(g) => Arc::new(g),
        Err(e) => {
            eprintln!("bench skipped: {e}");
            return;
        }
    };
    let mut backends: Vec<stepp::backend::BackendKind> = list("STEPP_BENCH_BACKENDS", "wgpu,onnx");
    if let Err(e) = stepp::onnx::runtime::find_library() {
        eprintln!("onnx backend left out: {e}");
        backends.retain(|b| *b != stepp::backend::BackendKind::Onnx);
    }
    let opts = BenchOptions {
        sizes: sizes("STEPP_BENCH_SIZES", "112,224"),
        precisions: list::<Precision>("STEPP_BENCH_PRECISION", "f16,f32"),
        frames: 2,
        profile: true,
        backends,
        batch_sizes: sizes("STEPP_BENCH_BATCH_SIZES", "112"),
    };
    let w = VitWeights::seeded_vits14();
    if let Err(e) = run(
        gpu,
        &std::sync::Arc::new(w),
        "seeded random ViT-S/14 (same cost as the real one)",
        &opts,
        &mut Lines,
    ) {
        eprintln!("bench failed: {e}");
        std::process::exit(1);
    }
}

/// The benchmark's lines on stdout; no progress bars here.
struct Lines;

impl stepp::progress::Report for Lines {
    fn line(&mut self, text: &str) {
        println!("{text}");
    }
    fn progress(&mut self, _: &str, _: u64, _: Option<u64>) {}
}
