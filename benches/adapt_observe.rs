//! `cargo bench --bench adapt_observe`: how long the engine thread's `Adaptation::observe`
//! takes while the trainer thread hands models over (each hand-over calibrates: every
//! held-out row through the model). The paper's autoencoder (384 -> 32 -> 384), 100
//! superpixels a frame of which the footprint walks ~10, the default 10 held-out frames and
//! 200 calibration rows; a hand-over every 50 ms (the live default is 5 s: this makes the
//! overlap happen within a short run) and frames at 20 Hz. What the engine thread feels is
//! the tail: p99 and the worst frame, beside p50. No GPU: the features are made up.
//! `STEPP_BENCH_FRAMES` (default 400) sets the run's length.

use std::time::{Duration, Instant};

use glam::{DMat3, DQuat, DVec3};
use stepp::autoencoder::Autoencoder;
use stepp::data::geometry::{Camera, Distortion, Rigid};
use stepp::data::path::{Horizon, PathConfig};
use stepp::engine::SegmentFeatures;
use stepp::robot::adapt::{AdaptConfig, Adaptation, Pace};

const DIM: usize = 384;
const SIZE: usize = 224;
const SEGMENTS: usize = 100;

/// A 10x10 grid of superpixels over the SLIC input, features seeded by the frame.
fn superpixels(frame: u64) -> SegmentFeatures {
    let cell = SIZE / 10;
    let labels = (0..SIZE * SIZE)
        .map(|i| (((i / SIZE) / cell).min(9) * 10 + ((i % SIZE) / cell).min(9)) as u32)
        .collect();
    let mut x = frame.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let means = (0..SEGMENTS * DIM)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 1000) as f32 * 1e-3
        })
        .collect();
    SegmentFeatures {
        size: SIZE,
        labels,
        count: SEGMENTS,
        dim: DIM,
        means,
        cells: vec![4; SEGMENTS],
    }
}

fn percentile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let frames: u64 = std::env::var("STEPP_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(400);
    let camera = Camera {
        width: 640,
        height: 480,
        fx: 400.0,
        fy: 400.0,
        cx: 320.0,
        cy: 240.0,
        model: Distortion::None,
        d: vec![],
    };
    let cfg = AdaptConfig {
        path: PathConfig {
            horizon: Horizon::Frames(10),
            camera_height: 1.0,
            ..Default::default()
        },
        frame_stride: 1,
        min_rows: 64,
        pace: Pace::Wall {
            steps_per_s: 40.0,
            update_s: 0.05,
        },
        ..Default::default()
    };
    let start = Autoencoder::seeded(&Autoencoder::paper_widths(DIM));
    let a = Adaptation::new(cfg, camera, &start, false, serde_json::json!({})).unwrap();
    // the camera walks 0.25 m a frame, looking ahead and down a little
    let look = DQuat::from_mat3(&DMat3::from_cols(
        DVec3::new(0.0, -1.0, 0.0),
        DVec3::new(0.0, 0.0, -1.0),
        DVec3::new(1.0, 0.0, 0.0),
    )) * DQuat::from_rotation_x(-0.3);
    let mut ms = vec![];
    let run = Instant::now();
    for i in 0..frames {
        let pose = Rigid {
            rotation: look,
            translation: DVec3::new(0.25 * i as f64, 0.0, 1.0),
        };
        // what the pipeline does between frames: install the model handed over
        if let Some(m) = a.take_handover() {
            a.installed(m, Ok(i));
        }
        let seg = superpixels(i);
        let t = Instant::now();
        a.observe(0, 1_000_000_000 + i * 50_000_000, &pose, seg);
        let took = t.elapsed();
        if i >= 20 {
            ms.push(took.as_secs_f64() * 1e3);
        }
        std::thread::sleep(Duration::from_millis(50).saturating_sub(took));
    }
    let st = a.status();
    println!(
        "observe while handing over: {} frames in {:.1} s, {} rows, {} steps, {} models: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        ms.len(),
        run.elapsed().as_secs_f64(),
        st.rows_added,
        st.steps,
        st.updates,
        percentile(&ms, 0.5),
        percentile(&ms, 0.99),
        percentile(&ms, 1.0)
    );
}
