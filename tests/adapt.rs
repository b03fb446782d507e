//! Online adaptation: rows only once a frame's future path is known (the same rows
//! `stepp extract` takes), models handed over whole between frames, bounded memory over a
//! long walk, `--model none` unknown until the first update, and a saved model that
//! `infer` and `eval` read.

mod common;

use std::path::Path;
use std::process::Command;
use std::sync::Arc;

use common::{Need, gpu, skip, tiny_engine_config, tiny_vit, tiny_walk_of, tiny_walk_with};
use stepp::autoencoder::{Autoencoder, Calibration, ErrorStats};
use stepp::data::bag::Bag;
use stepp::data::cdr::CdrReader;
use stepp::data::messages::{DiagnosticArray, Image};
use stepp::data::path::{Horizon, PathConfig, walk_paths};
use stepp::data::walk::{Walk, WalkOptions};
use stepp::engine::{SegmentFeatures, Stepp, Want};
use stepp::robot::adapt::{AdaptConfig, Adaptation, Pace};
use stepp::training::dataset::walked_rows;
use stepp::training::online::{OnlineTrainer, ReplayBuffer, ReplayConfig};

fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("stepp-adapt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Superpixels of a frame: four quadrants of an 8x8 grid, with features seeded by `seed`.
fn quadrants(seed: u64, dim: usize) -> SegmentFeatures {
    let size = 8;
    let labels = (0..size * size)
        .map(|i| ((i / size >= size / 2) as u32) * 2 + (i % size >= size / 2) as u32)
        .collect();
    SegmentFeatures {
        size,
        labels,
        count: 4,
        dim,
        means: common::random(4 * dim, seed, 1.0),
        cells: vec![4; 4],
    }
}

/// A distortion-free camera of focal length `f`, its principal point at the centre.
fn pinhole(f: f64, width: u32, height: u32) -> stepp::data::geometry::Camera {
    stepp::data::geometry::Camera {
        fx: f,
        fy: f,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
        width,
        height,
        model: stepp::data::geometry::Distortion::None,
        d: vec![],
    }
}

fn frames_pace(steps: usize) -> AdaptConfig {
    AdaptConfig {
        pace: Pace::Frames {
            steps,
            update_frames: 1,
        },
        frame_stride: 1,
        min_rows: 1,
        replay: ReplayConfig {
            holdout_frames: 1,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// The calibration is prequential: a row's error is the one models measured while it was
/// held out (it stays when the row moves into training, where the model then fits it), and
/// the p95 is over the newest `calibration_rows` such errors.
#[test]
fn the_calibration_takes_each_rows_error_from_before_it_was_trained_on() {
    let dim = 8;
    let mut buf = ReplayBuffer::new(
        dim,
        ReplayConfig {
            holdout_frames: 1,
            calibration_rows: 3,
            ..Default::default()
        },
    );
    let start = Autoencoder::seeded(&[dim, 4, dim]);
    let mut tr = OnlineTrainer::new(&start, 4, 1e-2, 7);
    // no held-out row yet: no statistics
    assert!(tr.model(&mut buf).stats.is_none());
    let frame = |f: u64| common::random(2 * dim, f, 1.0);
    let mut measured = vec![]; // each row's error while held out, oldest first
    for f in 0..4u64 {
        buf.add_frame(f * 1_000_000_000, &frame(f));
        let m = tr.model(&mut buf);
        let held = buf.holdout();
        assert_eq!(
            held.len(),
            2 * dim,
            "frame {f}: only the newest frame is held out"
        );
        measured.extend(m.reconstruction_error_cpu(&held, 2));
        // the sample: the newest 3 errors measured while held out, by the models of then
        let newest: Vec<f32> = measured.iter().rev().take(3).copied().collect();
        let want = ErrorStats::from_errors(&newest);
        let got = m.stats.clone().unwrap();
        assert_eq!(got.count, newest.len().min(3), "frame {f}");
        assert_eq!(
            got.p95, want.p95,
            "frame {f}: p95 of the newest held-out errors"
        );
        assert_eq!(got.rule, Calibration::P95);
        // train hard on everything but the newest frame: the old rows' errors fall, but
        // their recorded ones do not change
        for _ in 0..200 {
            if let Some(x) = tr.draw(&buf) {
                tr.train_on(&x);
            }
        }
    }
    let fitted = tr.model(&mut buf);
    let oldest = &frame(0)[..dim];
    let now = fitted.reconstruction_error_cpu(oldest, 1)[0];
    assert!(
        now < measured[0] * 0.8,
        "training fits the first row ({} -> {now}): a calibration on it now would be optimistic",
        measured[0]
    );
}

/// A frame's rows appear once the horizon's frames after it have been seen, never before,
/// and they are the rows `stepp extract` takes from that frame (same projection, same
/// walked superpixels), counted frame by frame over a synthetic walk.
#[test]
fn rows_appear_only_once_the_future_path_is_known() {
    let d = scratch("known");
    let w = tiny_walk_of(&d, 40);
    let walk = Walk::open(Path::new(&w.walk), &WalkOptions::default()).unwrap();
    let horizon = 20;
    let path = PathConfig {
        horizon: Horizon::Frames(horizon),
        camera_height: walk.require_camera_height().unwrap(),
        ..Default::default()
    };
    let offline = walk_paths(&walk, &path).unwrap();
    let dim = 16;
    let segs: Vec<SegmentFeatures> = (0..walk.image_stamps.len())
        .map(|i| quadrants(i as u64, dim))
        .collect();
    // the rows extract takes from each frame
    let rows_of: Vec<usize> = walk
        .image_stamps
        .iter()
        .zip(&segs)
        .map(|(t, seg)| {
            let p = offline.iter().find(|p| p.stamp_ns == *t).unwrap();
            let (_, f) = walked_rows(
                seg,
                p,
                walk.camera.width as usize,
                walk.camera.height as usize,
            );
            f.len() / dim
        })
        .collect();
    assert!(
        rows_of.iter().sum::<usize>() > 0,
        "the walk's footprints touch no superpixel"
    );
    let start = Autoencoder::seeded(&[dim, 8, dim]);
    let cfg = AdaptConfig {
        path: path.clone(),
        ..frames_pace(0)
    };
    let a = Adaptation::new(
        cfg,
        walk.camera.clone(),
        &start,
        false,
        serde_json::json!({}),
    )
    .unwrap();
    for (i, (&t, seg)) in walk.image_stamps.iter().zip(segs).enumerate() {
        a.observe(0, t, &walk.camera_pose(t).unwrap(), seg);
        let st = a.status();
        // frames 0..=i-horizon have `horizon` frames after them
        let known = (i + 1).saturating_sub(horizon);
        let want: usize = rows_of[..known].iter().sum();
        assert_eq!(
            st.rows_added, want,
            "after frame {i}: {} rows, extract takes {want} from the {known} frames with a known future",
            st.rows_added
        );
        assert_eq!(st.pending, i + 1 - known, "after frame {i}: frames waiting");
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// A long walk (here 3000 frames, with the timeline restarting twice) keeps the replay
/// buffer at its capacity, the frames waiting for their footprint at their bound and the
/// poses kept to those frames' span.
#[test]
fn the_buffer_and_the_waiting_frames_stay_bounded_over_a_long_walk() {
    let dim = 16;
    let cam = pinhole(40.0, 64, 48);
    let cfg = AdaptConfig {
        path: PathConfig {
            horizon: Horizon::Frames(10),
            camera_height: 1.0,
            footprint: 0.0,
            ..Default::default()
        },
        replay: ReplayConfig {
            capacity: 300,
            holdout_frames: 2,
            ..Default::default()
        },
        max_pending: 12,
        ..frames_pace(1)
    };
    let start = Autoencoder::seeded(&[dim, 8, dim]);
    let a = Adaptation::new(cfg, cam, &start, false, serde_json::json!({})).unwrap();
    // a camera looking down the x axis (optical z forward, x right, y down), walking on
    let look = glam::DQuat::from_mat3(&glam::DMat3::from_cols(
        glam::DVec3::new(0.0, -1.0, 0.0),
        glam::DVec3::new(0.0, 0.0, -1.0),
        glam::DVec3::new(1.0, 0.0, 0.0),
    ));
    for i in 0..3000u64 {
        let epoch = i / 1000;
        let t = 1_000_000_000 + (i % 1000) * 100_000_000;
        let pose = stepp::data::geometry::Rigid {
            rotation: look,
            translation: glam::DVec3::new(0.5 * (i % 1000) as f64, 0.0, 1.0),
        };
        a.observe(epoch, t, &pose, quadrants(i, dim));
        let st = a.status();
        assert!(st.rows <= 300, "frame {i}: {} rows kept", st.rows);
        assert!(st.pending <= 12, "frame {i}: {} waiting", st.pending);
    }
    let st = a.status();
    assert!(st.rows_added > 300, "{st:?}");
    assert_eq!(st.rows, 300, "{st:?}");
    assert!(
        st.expired >= 2 * 10,
        "the restarts gave up their frames: {st:?}"
    );
    assert!(
        st.steps > 0 && st.p95.is_some(),
        "trained and calibrated: {st:?}"
    );
}

/// Models handed over while frames run: every frame's cost is the one the model version
/// it reports gives on its own (three models, each with its own calibration, set in a
/// cycle from another thread), never a mix of two.
#[test]
fn the_engine_never_runs_a_half_swapped_model() {
    let Some(gpu) = gpu() else {
        return skip(Need::Gpu, "no adapter");
    };
    let vit = Arc::new(tiny_vit());
    let dim = vit.config.embed_dim;
    let models: Vec<Autoencoder> = (0..3)
        .map(|k| {
            // the same widths, the weights scaled apart, each with its own calibration
            let mut m = Autoencoder::seeded(&[dim, 16, dim]);
            for l in &mut m.layers {
                for w in &mut l.weight {
                    *w *= 1.0 + 0.5 * k as f32;
                }
            }
            m.stats = Some(ErrorStats {
                mean: 0.1 * (k + 1) as f32,
                std: 0.05,
                p50: 0.1 * (k + 1) as f32,
                p95: 0.2 * (k + 1) as f32,
                count: 10,
                rule: Calibration::P95,
            });
            m
        })
        .collect();
    let mut cfg = tiny_engine_config();
    cfg.cost = stepp::cost::CostSettings::for_model(models[0].stats.clone(), None).unwrap();
    let engine = Stepp::with_backend(
        gpu,
        stepp::engine::BackboneSource::Wgpu(&vit),
        &models[0],
        cfg,
    )
    .unwrap();
    let img = stepp::RgbImage {
        width: 64,
        height: 48,
        data: (0..64 * 48 * 3).map(|i| (i * 37 % 251) as u8).collect(),
    };
    // each model's own cost: version v runs models[v % 3]
    let mut alone = vec![];
    for v in 0..3u64 {
        if v > 0 {
            assert_eq!(engine.set_model(&models[v as usize]).unwrap(), v);
        }
        let c = engine.process(&img, Want::COST).unwrap().cost.unwrap();
        assert_eq!(c.model, v);
        alone.push(c.cost);
    }
    assert!(
        alone[0] != alone[1] && alone[1] != alone[2],
        "the three models must give different costs"
    );
    let swaps = std::sync::atomic::AtomicBool::new(true);
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut v = 3u64;
            while swaps.load(std::sync::atomic::Ordering::Relaxed) {
                assert_eq!(engine.set_model(&models[(v % 3) as usize]).unwrap(), v);
                v += 1;
                std::thread::sleep(std::time::Duration::from_millis(3));
            }
        });
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..24 {
            let c = engine.process(&img, Want::COST).unwrap().cost.unwrap();
            let want = &alone[(c.model % 3) as usize];
            let worst = c
                .cost
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-6,
                "frame of model {} differs from that model alone by {worst}",
                c.model
            );
            seen.insert(c.model % 3);
        }
        swaps.store(false, std::sync::atomic::Ordering::Relaxed);
        assert!(seen.len() >= 2, "frames ran only model {seen:?}");
    });
}

fn stepp<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_stepp"))
        .arg("--quiet")
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "stepp failed:\n{text}");
    text
}

/// `stepp run --model none --adapt`: every frame the untrained model ran has no cost (NaN,
/// and `/stepp/adapt` says so, WARN), every later frame has one; the saved checkpoint
/// records where its rows came from, and `infer` and `eval` run it.
#[test]
fn model_none_is_unknown_until_the_first_update_and_the_saved_model_runs() {
    if gpu().is_none() {
        return skip(Need::Gpu, "no adapter");
    }
    let d = scratch("none");
    let w = tiny_walk_of(&d, 40);
    let (out, saved) = (d.join("run.mcap"), d.join("adapted.safetensors"));
    let text = stepp(&[
        "run",
        "--bag",
        &w.walk,
        "--weights",
        &w.weights,
        "--model",
        "none",
        "--adapt",
        "--size",
        "56",
        "--segments",
        "12",
        "--backend",
        "wgpu",
        "--adapt-horizon-frames",
        "20",
        "--adapt-stride",
        "1",
        "--adapt-min-rows",
        "2",
        "--holdout-frames",
        "1",
        "--steps-per-frame",
        "5",
        "--update-frames",
        "2",
        "--save-model",
        saved.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(text.contains("adaptation: "), "{text}");
    let bag = Bag::open(&out).unwrap();
    let (mut costs, mut diags) = (
        std::collections::BTreeMap::new(),
        std::collections::BTreeMap::new(),
    );
    for m in bag.messages().unwrap() {
        let m = m.unwrap();
        let mut r = CdrReader::new(&m.data, "test").unwrap();
        match m.topic() {
            "/stepp/cost" => {
                let img = Image::decode(&mut r).unwrap();
                let c: Vec<f32> = img
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                costs.insert(img.header.stamp_ns, c);
            }
            "/stepp/adapt" => {
                let a = DiagnosticArray::decode(&mut r).unwrap();
                diags.insert(a.header.stamp_ns, a);
            }
            _ => {}
        }
    }
    assert_eq!(costs.len(), 40);
    assert_eq!(diags.len(), 40, "one /stepp/adapt per frame");
    let (mut unknown, mut known) = (0, 0);
    for (t, c) in &costs {
        let a = &diags[t].status[0];
        let value = |k: &str| {
            a.values
                .iter()
                .find(|(key, _)| key == k)
                .map(|(_, v)| v.clone())
                .unwrap()
        };
        let version: u64 = value("frame_model_version").parse().unwrap();
        if version == 0 {
            unknown += 1;
            assert!(
                c.iter().all(|v| v.is_nan()),
                "frame {t} of the untrained model has a cost"
            );
            assert_eq!(value("cost_known"), "false");
            assert_eq!(a.level, 1, "unknown cost is a WARN");
        } else {
            known += 1;
            assert!(
                c.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)),
                "frame {t} of model {version} has no cost"
            );
            assert_eq!(value("cost_known"), "true");
        }
    }
    assert!(
        unknown > 0 && known > 0,
        "{unknown} unknown, {known} known frames"
    );
    // once known, never unknown again (versions only grow)
    let versions: Vec<u64> = diags
        .values()
        .map(|a| {
            a.status[0]
                .values
                .iter()
                .find(|(k, _)| k == "frame_model_version")
                .unwrap()
                .1
                .parse()
                .unwrap()
        })
        .collect();
    assert!(versions.windows(2).all(|v| v[0] <= v[1]), "{versions:?}");

    the_saved_model_runs_in_infer_and_eval(&d, &w, &saved);
    let _ = std::fs::remove_dir_all(&d);
}

/// The adapted checkpoint records where its rows came from, and `infer` and `eval` run it
/// with its recorded settings.
fn the_saved_model_runs_in_infer_and_eval(d: &Path, w: &common::TinyWalk, saved: &Path) {
    let m = Autoencoder::load(saved).unwrap();
    assert_eq!(m.layers.len(), Autoencoder::PAPER_WIDTHS.len() - 1);
    let ex = m.extractor.clone().unwrap();
    assert_eq!(ex["size"], 56, "{ex}");
    assert!(ex["online"]["rows_added"].as_u64().unwrap() > 0, "{ex}");
    assert_eq!(ex["online"]["start"], "untrained", "{ex}");
    assert!(m.stats.is_some(), "the adapted model is calibrated");
    // infer and eval read it, with its recorded settings
    let png = d.join("frame.png");
    stepp::pictures::save_png(
        &png,
        &stepp::RgbImage {
            width: 64,
            height: 48,
            data: vec![90; 64 * 48 * 3],
        },
    )
    .unwrap();
    let cost_out = d.join("cost.npy");
    stepp(&[
        "infer",
        "--model",
        saved.to_str().unwrap(),
        "--weights",
        &w.weights,
        "--backend",
        "wgpu",
        "--image",
        png.to_str().unwrap(),
        "--out",
        cost_out.to_str().unwrap(),
    ]);
    assert!(cost_out.exists());
    let ev_json = d.join("eval.json");
    stepp(&[
        "eval",
        "--model",
        saved.to_str().unwrap(),
        "--weights",
        &w.weights,
        "--backend",
        "wgpu",
        "--bag",
        &w.walk,
        "--skip",
        "30",
        "--json",
        ev_json.to_str().unwrap(),
    ]);
    let ev: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ev_json).unwrap()).unwrap();
    assert_eq!(ev["frames"].as_u64(), Some(10), "{ev}");
}

/// Settings that cannot work are refused by name before anything runs.
#[test]
fn adaptation_settings_that_cannot_work_are_refused() {
    let cam = pinhole(1.0, 2, 2);
    let m = Autoencoder::seeded(&[8, 4, 8]);
    let bad = |cfg: AdaptConfig, says: &str| {
        let e = Adaptation::new(cfg, cam.clone(), &m, false, serde_json::json!({}))
            .err()
            .expect("refused");
        assert!(matches!(e, stepp::Error::Config(_)), "{e}");
        assert!(e.to_string().contains(says), "{e} should say {says}");
    };
    let mut c = AdaptConfig::default();
    c.path.camera_height = 0.0;
    bad(c, "camera height");
    bad(
        AdaptConfig {
            lr: f32::NAN,
            ..Default::default()
        },
        "learning rate",
    );
    bad(
        AdaptConfig {
            replay: ReplayConfig {
                capacity: 4,
                ..Default::default()
            },
            ..Default::default()
        },
        "must hold a batch",
    );
    bad(
        AdaptConfig {
            replay: ReplayConfig {
                calibration_rows: 0,
                ..Default::default()
            },
            ..Default::default()
        },
        "calibration rows",
    );
    bad(
        AdaptConfig {
            pace: Pace::Wall {
                steps_per_s: 0.0,
                update_s: 1.0,
            },
            ..Default::default()
        },
        "steps/s",
    );
}

/// After a jump back (a new timeline: a looped walk, a restarted driver), the old
/// timeline's rows age on: the buffer's clock runs on from its newest row, so a row is as
/// old as the time since it was seen, not 0 because its stamp is larger than the new
/// ones. With a 1 s half life, rows 10 s older are drawn almost never; the kept stamps are
/// one span per timeline, each in order.
#[test]
fn the_replay_buffer_ages_old_timelines_rows_across_a_jump_back() {
    let dim = 4;
    let mut buf = ReplayBuffer::new(
        dim,
        ReplayConfig {
            half_life_s: 1.0,
            holdout_frames: 1,
            ..Default::default()
        },
    );
    let old = [1.0f32; 4];
    let new = [2.0f32; 4];
    for f in 0..10u64 {
        buf.add_frame_of(0, 100_000_000_000 + f * 100_000_000, &old);
    }
    // ten seconds of the new timeline, its stamps starting at 0
    for f in 0..100u64 {
        buf.add_frame_of(1, f * 100_000_000, &new);
    }
    let mut rng = stepp::weights::seeded::Rng::new(3);
    let x = buf.sample(2000, &mut rng);
    let olds = x.chunks_exact(dim).filter(|r| r[0] == 1.0).count();
    assert!(
        olds < 20,
        "{olds} of 2000 draws from rows 10 s older (half life 1 s): they count as new"
    );
    let spans = buf.spans();
    assert_eq!(
        spans,
        vec![(100_000_000_000, 100_900_000_000), (0, 9_900_000_000)]
    );
}

/// The calibration (every held-out row through the model) runs under no lock the engine's
/// `observe` takes: while the trainer thread is held inside it, another frame's `observe`
/// still returns. (Held under the replay buffer's lock, as it was, every update stalled the
/// engine thread for the whole calibration.) Run alone in its own process: the hook it
/// sets is process-wide.
#[test]
fn observe_never_waits_for_the_calibration() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc;
    use std::time::Duration;
    use stepp::robot::supervise;
    const NAME: &str = "observe_never_waits_for_the_calibration";
    if std::env::var_os("STEPP_TEST_ALONE").is_none() {
        let o = Command::new(std::env::current_exe().unwrap())
            .args([NAME, "--exact", "--nocapture", "--test-threads", "1"])
            .env("STEPP_TEST_ALONE", "1")
            .output()
            .unwrap();
        let log =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success() && log.contains("1 passed"), "{log}");
        return;
    }
    let dim = 8;
    let cam = pinhole(60.0, 64, 48);
    let cfg = AdaptConfig {
        path: PathConfig {
            horizon: Horizon::Frames(10),
            camera_height: 1.0,
            ..Default::default()
        },
        frame_stride: 1,
        min_rows: 1,
        batch: 2,
        pace: Pace::Wall {
            steps_per_s: 1000.0,
            update_s: 0.001,
        },
        ..Default::default()
    };
    let a = Arc::new(
        Adaptation::new(
            cfg,
            cam.clone(),
            &Autoencoder::seeded(&[dim, 4, dim]),
            false,
            serde_json::json!({}),
        )
        .unwrap(),
    );
    let (calibrating, wait) = mpsc::channel::<()>();
    let (observed, seen) = mpsc::channel::<()>();
    let seen = std::sync::Mutex::new(seen);
    let first = AtomicBool::new(true);
    let in_time = Arc::new(AtomicBool::new(false));
    let ok = in_time.clone();
    supervise::set_test_hook("calibration", move || {
        if first.swap(false, Ordering::SeqCst) {
            // the trainer thread, inside the calibration: another frame must get through
            calibrating.send(()).unwrap();
            let got = seen.lock().unwrap().recv_timeout(Duration::from_secs(10));
            ok.store(got.is_ok(), Ordering::SeqCst);
        }
    });
    // the camera walks 0.25 m a frame, looking ahead and down: a frame's footprint is
    // known 10 frames on
    let look = glam::DQuat::from_mat3(&glam::DMat3::from_cols(
        glam::DVec3::new(0.0, -1.0, 0.0),
        glam::DVec3::new(0.0, 0.0, -1.0),
        glam::DVec3::new(1.0, 0.0, 0.0),
    )) * glam::DQuat::from_rotation_x(-0.3);
    let frame = |i: u64| {
        let pose = stepp::data::geometry::Rigid {
            rotation: look,
            translation: glam::DVec3::new(0.25 * i as f64, 0.0, 1.0),
        };
        a.observe(0, 1_000_000_000 + i * 100_000_000, &pose, quadrants(i, dim));
    };
    let mut i = 0;
    while wait.try_recv().is_err() {
        assert!(
            i < 2000,
            "no calibration after {i} frames: {:?}",
            a.status()
        );
        frame(i);
        i += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    frame(i);
    observed.send(()).unwrap();
    // the trainer leaves the hook, and hands the model over
    let t = std::time::Instant::now();
    while a.status().p95.is_none() && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(5));
    }
    supervise::clear_test_hooks();
    assert!(
        in_time.load(Ordering::SeqCst),
        "observe waited for the calibration to end (it ran under the buffer's lock)"
    );
    assert!(a.status().rows_added > 0);
}

/// A backward-looking camera learns from the footprints already made: every walked pose
/// the horizon reaches on either side of a frame is projected, and the rear camera (which
/// never sees where the robot goes next) gets rows from where it has been. Fed beside the
/// front camera at the same stamps, each camera keeps its own path: the rows are the two
/// cameras' alone, added up (a shared path would mix the two cameras' positions, and
/// drop the second frame of each stamp).
#[test]
fn a_rear_camera_learns_from_the_footprints_already_made() {
    let d = scratch("rear");
    let w = tiny_walk_with(&d, 40, &["--rear-camera"]);
    let open = |topic: &str| {
        let o = WalkOptions {
            image_topic: Some(topic.into()),
            ..Default::default()
        };
        Walk::open(Path::new(&w.walk), &o).unwrap()
    };
    let front = open(stepp::data::synth::IMAGE_TOPIC);
    let rear = open(stepp::data::synth::REAR_IMAGE_TOPIC);
    let dim = 16;
    let cfg = AdaptConfig {
        path: PathConfig {
            horizon: Horizon::Frames(20),
            camera_height: front.require_camera_height().unwrap(),
            ..Default::default()
        },
        ..frames_pace(0)
    };
    let start = Autoencoder::seeded(&[dim, 8, dim]);
    let adapt = || {
        let j = serde_json::json!({});
        Adaptation::new(cfg.clone(), front.camera.clone(), &start, false, j).unwrap()
    };
    let feed = |a: &Adaptation, index: usize, walk: &Walk| {
        for (i, &t) in walk.image_stamps.iter().enumerate() {
            let seg = quadrants(i as u64 + 1000 * index as u64, dim);
            a.observe_from(
                index,
                &walk.camera,
                0,
                t,
                &walk.camera_pose(t).unwrap(),
                seg,
            );
        }
    };
    let alone = |index: usize, walk: &Walk| {
        let a = adapt();
        feed(&a, index, walk);
        a.status().rows_added
    };
    let (front_rows, rear_rows) = (alone(0, &front), alone(1, &rear));
    assert!(front_rows > 0, "the front camera sees the path ahead");
    assert!(rear_rows > 0, "the rear camera sees the footprints behind");
    // both, interleaved frame by frame as a run delivers them
    let a = adapt();
    for (i, &t) in front.image_stamps.iter().enumerate() {
        for (index, walk) in [(0, &front), (1, &rear)] {
            let seg = quadrants(i as u64 + 1000 * index as u64, dim);
            a.observe_from(
                index,
                &walk.camera,
                0,
                t,
                &walk.camera_pose(t).unwrap(),
                seg,
            );
        }
    }
    assert_eq!(a.status().rows_added, front_rows + rear_rows);
    let _ = std::fs::remove_dir_all(&d);
}
