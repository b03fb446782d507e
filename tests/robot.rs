//! The online half: depth projection against an analytic scene, the filters and memory,
//! the bag-to-bag runner's output read back, bad input, and flat memory over long runs.

mod common;

use std::path::PathBuf;
use std::sync::Arc;

use common::*;
use glam::{DQuat, DVec3};
use stepp::data::bag::Bag;
use stepp::data::cdr::CdrReader;
use stepp::data::frames::Depth;
use stepp::data::geometry::{Camera, Distortion, Rigid, optical_in_body};
use stepp::data::messages::{Header, Image};
use stepp::data::synth::{self, SynthConfig};
use stepp::data::walk::{Walk, WalkOptions};
use stepp::engine::Stepp;
use stepp::robot::cloud::{
    CloudConfig, CostPoint, TerrainMemory, decode_pointcloud2, depth_points, scale_camera,
};
use stepp::robot::pipeline::{Frame, Pipeline, RunConfig};
use stepp::robot::runner::{self, RunOptions};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepp-robot-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn camera() -> Camera {
    Camera {
        width: 160,
        height: 120,
        fx: 120.0,
        fy: 120.0,
        cx: 80.0,
        cy: 60.0,
        model: Distortion::None,
        d: vec![],
    }
}

/// A camera at height h, pitched down, rolled a little: odom_T_camera.
fn camera_pose(h: f64, pitch: f64, roll: f64) -> Rigid {
    Rigid {
        rotation: DQuat::from_rotation_x(roll) * DQuat::from_rotation_y(pitch) * optical_in_body(),
        translation: DVec3::new(0.5, -0.2, h),
    }
}

/// Millimetre depth of flat ground z = 0 seen by `cam` at `pose` (0 where the ray misses).
fn ground_depth(cam: &Camera, pose: &Rigid, w: usize, h: usize) -> Depth {
    let c = scale_camera(cam, w, h);
    let mut metres = vec![0.0; w * h];
    for v in 0..h {
        for u in 0..w {
            let ray = DVec3::new(
                (u as f64 + 0.5 - c.cx) / c.fx,
                (v as f64 + 0.5 - c.cy) / c.fy,
                1.0,
            );
            let d = pose.rotation * ray;
            if d.z < -1e-6 {
                let t = -pose.translation.z / d.z; // z-depth, since ray.z = 1
                if t < 60.0 {
                    metres[v * w + u] = ((t * 1000.0).round() / 1000.0) as f32;
                }
            }
        }
    }
    Depth {
        width: w,
        height: h,
        metres,
        header: Header {
            stamp_ns: 0,
            frame_id: "cam".into(),
        },
    }
}

#[test]
fn flat_ground_back_projects_to_z_zero_through_a_rolled_and_pitched_camera() {
    let cam = camera();
    let pose = camera_pose(1.6, 0.5, 0.08);
    let base = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::new(0.5, -0.2, 0.0),
    };
    // depth at half the RGB resolution: intrinsics scale, the cost is sampled accordingly
    let depth = ground_depth(&cam, &pose, 80, 60);
    let cost = stepp::engine::CostFrame {
        width: 160,
        height: 120,
        cost: (0..160 * 120).map(|i| (i % 160) as f32 / 160.0).collect(),
        model: 0,
    };
    let cfg = CloudConfig {
        min_range: 0.0,
        max_range: 100.0,
        ..Default::default()
    };
    let pts = depth_points(&depth, &cam, &cost, &pose, &base, &cfg, 1).unwrap();
    assert!(pts.len() > 1000, "{}", pts.len());
    let worst = pts.iter().map(|p| p.p.z.abs()).fold(0.0, f64::max);
    assert!(
        worst < 0.02,
        "ground points up to {worst} m off the ground (depth quantised to 1 mm)"
    );
    // each point carries the cost of its pixel: left of the image cheap, right expensive
    assert!(pts.iter().all(|p| (0.0..1.0).contains(&p.cost)));
    // filters: range ring and height
    let cfg = CloudConfig::default();
    let pts = depth_points(&depth, &cam, &cost, &pose, &base, &cfg, 1).unwrap();
    assert!(!pts.is_empty());
    for p in &pts {
        let r = (p.p - base.translation).truncate().length();
        assert!((2.0..=5.0).contains(&r), "range {r}");
    }
    let low = CloudConfig {
        max_height: -0.5,
        ..Default::default()
    };
    assert!(
        depth_points(&depth, &cam, &cost, &pose, &base, &low, 1)
            .unwrap()
            .is_empty(),
        "ground is above base - 0.5"
    );
    let short = stepp::engine::CostFrame {
        cost: cost.cost[..10].to_vec(),
        ..cost
    };
    let err = depth_points(&depth, &cam, &short, &pose, &base, &cfg, 1)
        .unwrap_err()
        .to_string();
    assert!(err.contains("160x120"), "{err}");
}

#[test]
fn voxels_keep_the_newest_observation_and_memory_decays() {
    let cfg = CloudConfig::default();
    let pt = |x: f64, c: f32, t: u64| CostPoint {
        p: DVec3::new(x, 0.05, 0.0),
        cost: c,
        stamp_ns: t,
    };
    let mut mem = TerrainMemory::default();
    let s = 1_000_000_000u64;
    mem.update(
        &[pt(3.01, 0.2, 0), pt(3.04, 0.9, 0), pt(3.5, 0.5, 0)],
        |_| false,
        DVec3::ZERO,
        0,
        &cfg,
    );
    assert_eq!(mem.len(), 2, "3.01 and 3.04 share a 10 cm voxel");
    assert_eq!(
        mem.points()[0].cost,
        0.9,
        "the newest observation of a voxel wins"
    );
    let maxcfg = CloudConfig {
        voxel_cost: "max".into(),
        ..Default::default()
    };
    let mut m2 = TerrainMemory::default();
    m2.update(
        &[pt(3.01, 0.9, 0), pt(3.04, 0.2, 0)],
        |_| false,
        DVec3::ZERO,
        0,
        &maxcfg,
    );
    assert_eq!(m2.points()[0].cost, 0.9);
    // out of view: kept within the decay time...
    mem.update(&[], |_| false, DVec3::ZERO, 7 * s, &cfg);
    assert_eq!(mem.len(), 2);
    // ...in view: replaced by the new observation (here: nothing seen there any more)
    mem.update(&[], |p| p.x > 3.2, DVec3::ZERO, 7 * s, &cfg);
    assert_eq!(mem.len(), 1);
    // past the decay time: dropped
    mem.update(&[], |_| false, DVec3::ZERO, 9 * s, &cfg);
    assert!(mem.is_empty());
    // past the clearing distance: dropped
    mem.update(
        &[pt(3.0, 0.1, 10 * s)],
        |_| false,
        DVec3::ZERO,
        10 * s,
        &cfg,
    );
    mem.update(&[], |_| false, DVec3::new(20.0, 0.0, 0.0), 10 * s, &cfg);
    assert!(mem.is_empty());
}

fn tiny_pipeline(gpu: Arc<stepp::gpu::Gpu>, cam: Camera) -> Pipeline {
    tiny_pipeline_batching(gpu, cam, None)
}

/// `tiny_pipeline` with the engine's batching fixed (`Placement::batch`; None: measured).
fn tiny_pipeline_batching(gpu: Arc<stepp::gpu::Gpu>, cam: Camera, batch: Option<bool>) -> Pipeline {
    let vit = common::tiny_vit();
    let ae = stepp::autoencoder::Autoencoder::seeded(&[64, 32, 64]);
    let mut cfg = common::tiny_engine_config();
    cfg.placement.batch = batch;
    Pipeline::new(
        Stepp::new(gpu, &vit, &ae, cfg).unwrap(),
        cam,
        RunConfig::default(),
    )
}

#[test]
fn the_runner_writes_costs_and_clouds_and_copies_the_input_byte_for_byte() {
    let Some(gpu) = gpu() else { return };
    let bag = scratch("walk.mcap");
    synth::write_walk(
        &bag,
        &SynthConfig {
            frames: 6,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    let walk = Walk::open(&bag, &WalkOptions::default()).unwrap();
    let pipeline = Arc::new(tiny_pipeline(gpu, walk.camera.clone()));
    let out = scratch("run.mcap");
    let opts = RunOptions {
        depth_topic: None,
        copy_input: true,
        overlay: true,
        realtime: false,
        skip_frames: 0,
        keep_costs: false,
        failure_limit: stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT,
        ..Default::default()
    };
    let s = runner::run_bag(&bag, &out, pipeline, &walk, &opts, |_, _| {}).unwrap();
    assert_eq!((s.processed, s.unmatched, s.dropped), (6, 0, 0));
    let (inp, outp) = (Bag::open(&bag).unwrap(), Bag::open(&out).unwrap());
    let collect = |b: &Bag, pred: &dyn Fn(&str) -> bool| -> Vec<(String, u64, Vec<u8>)> {
        b.messages()
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| pred(m.topic()))
            .map(|m| (m.topic().to_string(), m.log_time, m.data.to_vec()))
            .collect()
    };
    let input = collect(&inp, &|_| true);
    let copied = collect(&outp, &|t| !t.starts_with("/stepp/"));
    let sort = |mut v: Vec<(String, u64, Vec<u8>)>| {
        v.sort();
        v
    };
    assert!(
        sort(input) == sort(copied),
        "copied topics must be byte-identical"
    );
    let mut clouds = 0;
    let mut maps: std::collections::BTreeMap<u64, [Vec<u8>; 2]> = Default::default();
    for m in outp.messages().unwrap() {
        let m = m.unwrap();
        match m.topic() {
            runner::COSTMAP_TOPIC => maps.entry(m.log_time).or_default()[0] = m.data.to_vec(),
            runner::GRID_MAP_TOPIC => {
                let (name, encoding, text) = m.schema_parts();
                assert_eq!((name, encoding), ("grid_map_msgs/msg/GridMap", "ros2msg"));
                let text = String::from_utf8(text.to_vec()).unwrap();
                for dep in [
                    "MSG: grid_map_msgs/GridMapInfo\n",
                    "MSG: std_msgs/Float32MultiArray\n",
                    "MSG: std_msgs/MultiArrayLayout\n",
                    "MSG: std_msgs/MultiArrayDimension\n",
                ] {
                    assert!(text.contains(dep), "schema embeds {dep}");
                }
                maps.entry(m.log_time).or_default()[1] = m.data.to_vec();
            }
            runner::COST_TOPIC => {
                let img = Image::decode(&mut CdrReader::new(&m.data, "cost").unwrap()).unwrap();
                assert_eq!(
                    (img.encoding.as_str(), img.width, img.height),
                    ("32FC1", 64, 48)
                );
                assert_eq!(
                    m.log_time, img.header.stamp_ns,
                    "stamped with the camera's time"
                );
                let c: Vec<f32> = img
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
            }
            runner::CLOUD_TOPIC => {
                let pts = decode_pointcloud2(&m.data).unwrap();
                assert!(pts.iter().all(|p| p.iter().all(|v| v.is_finite())));
                clouds += !pts.is_empty() as usize;
            }
            _ => {}
        }
    }
    assert!(clouds >= 3, "most frames see ground within 2..5 m");
    assert_eq!(maps.len(), 6, "a costmap and a grid_map per frame");
    let mut seen = 0.0;
    for (t, [costmap, grid_map]) in &maps {
        let g = check_grid_map_against_costmap(grid_map, costmap);
        assert_eq!(g.stamp_ns, *t, "logged at the image's stamp");
        seen += g.data[1].values.iter().sum::<f32>();
    }
    assert!(seen > 0.0, "some cells were observed");
}

#[test]
fn bags_without_depth_or_tf_fail_clearly_and_leave_no_output() {
    let Some(gpu) = gpu() else { return };
    let bag = scratch("nodepth_src.mcap");
    synth::write_walk(
        &bag,
        &SynthConfig {
            frames: 3,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    let nodepth = scratch("nodepth.mcap");
    copy_without(&bag, &nodepth, synth::DEPTH_TOPIC);
    let walk = Walk::open(&nodepth, &WalkOptions::default()).unwrap();
    let pipeline = Arc::new(tiny_pipeline(gpu, walk.camera.clone()));
    let out = scratch("never.mcap");
    let opts = RunOptions {
        depth_topic: None,
        copy_input: true,
        overlay: false,
        realtime: false,
        skip_frames: 0,
        keep_costs: false,
        failure_limit: stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT,
        ..Default::default()
    };
    let err = runner::run_bag(&nodepth, &out, pipeline.clone(), &walk, &opts, |_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no depth topic"), "{err}");
    assert!(!out.exists());
    let err = runner::run_bag(
        &bag,
        &out,
        pipeline,
        &walk,
        &RunOptions {
            depth_topic: Some(synth::IMAGE_TOPIC.into()),
            ..opts
        },
        |_, _| {},
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("depth encoding 'rgb8'"), "{err}");
    assert!(!out.exists(), "no half-written output");
    // no camera TF and no --extrinsic: the walk cannot place the camera
    let notf = scratch("notf.mcap");
    copy_without(&bag, &notf, "/tf_static");
    let err = Walk::open(&notf, &WalkOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("--extrinsic") && err.contains("camera_optical"),
        "{err}"
    );
}

/// Copy a bag, leaving one topic out.
fn copy_without(src: &std::path::Path, dst: &std::path::Path, topic: &str) {
    copy_bag(src, dst, |t, data| (t != topic).then(|| data.to_vec()));
}

#[test]
fn memory_stays_flat_over_a_long_run() {
    let Some(gpu) = gpu() else { return };
    let cam = Camera {
        width: 56,
        height: 42,
        fx: 40.0,
        fy: 40.0,
        cx: 28.0,
        cy: 21.0,
        model: Distortion::None,
        d: vec![],
    };
    let pipeline = tiny_pipeline(gpu, cam.clone());
    // Resident pages from /proc/self/statm; a figure that cannot be read fails the test
    // (it must not pass by measuring 0 twice).
    let rss = || -> u64 {
        let s = std::fs::read_to_string("/proc/self/statm")
            .expect("/proc/self/statm is needed to measure resident memory");
        let pages: u64 = s
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("cannot parse /proc/self/statm: {s:?}"));
        assert!(pages > 0, "resident memory read as 0");
        pages * 4096
    };
    let rgb = stepp::features::preprocess::RgbImage {
        width: 56,
        height: 42,
        data: (0..56 * 42 * 3).map(|i| (i * 13 % 251) as u8).collect(),
    };
    let mut before = 0;
    let n = 1500;
    for i in 0..n {
        // walking forward: the camera moves, so memory both gains and forgets points
        let pose = Rigid {
            rotation: DQuat::from_rotation_y(0.5) * optical_in_body(),
            translation: DVec3::new(i as f64 * 0.1, 0.0, 1.6),
        };
        let depth = ground_depth(&cam, &pose, 56, 42);
        let base = Rigid {
            rotation: DQuat::IDENTITY,
            translation: DVec3::new(i as f64 * 0.1, 0.0, 0.0),
        };
        let f = Frame {
            stamp_ns: i as u64 * 100_000_000,
            rgb: rgb.clone(),
            depth: Arc::new(depth),
            camera_pose: pose,
            base_pose: base,
            camera: None,
            depth_camera: None,
            epoch: 0,
            camera_index: 0,
        };
        let (_, cloud) = pipeline.process(&f).unwrap();
        assert!(
            cloud
                .iter()
                .all(|p| (p.p.x - base.translation.x).abs() < 12.0),
            "points past the clearing distance were kept"
        );
        if i == 200 {
            before = rss();
        }
    }
    let after = rss();
    let grown = after.saturating_sub(before) as f64 / (1 << 20) as f64;
    eprintln!(
        "resident memory: {:.1} MiB at frame 200, {:.1} MiB at frame {n}",
        before as f64 / 1048576.0,
        after as f64 / 1048576.0
    );
    assert!(
        grown < 16.0,
        "resident memory grew by {grown:.1} MiB over {} frames",
        n - 200
    );
}

#[test]
fn the_pipeline_can_be_shared_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Pipeline>();
    let Some(gpu) = gpu() else { return };
    // four threads through one pipeline: each frame's cost image is the one a sequential
    // run gives it (the engine's per-size hold), and the shared terrain memory stays whole
    // (every returned cloud finite, in range, none lost to a panic)
    let cam = camera();
    let pipeline = Arc::new(tiny_pipeline(gpu, cam.clone()));
    let src = stepp::features::preprocess::RgbImage::open(&fixture("preprocess/src.png")).unwrap();
    let frames: Vec<Frame> = (0..8)
        .map(|i| {
            let pose = camera_pose(1.6, 0.4 + 0.02 * i as f64, 0.0);
            Frame {
                stamp_ns: 1 + i as u64,
                rgb: stepp::features::preprocess::resize_linear(&src, 160 - 8 * (i % 2), 120),
                depth: Arc::new(ground_depth(&cam, &pose, 64, 48)),
                camera_pose: pose,
                base_pose: Rigid::IDENTITY,
                camera: None,
                depth_camera: None,
                epoch: 0,
                camera_index: 0,
            }
        })
        .collect();
    let sequential: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| pipeline.process(f).unwrap().0.cost)
        .collect();
    let frames = Arc::new(frames);
    let handles: Vec<_> = (0..4)
        .map(|t| {
            let (p, frames, want) = (pipeline.clone(), frames.clone(), sequential.clone());
            std::thread::spawn(move || {
                for k in 0..6 {
                    let i = (t * 3 + k * 5) % frames.len();
                    let (cost, cloud) = p.process(&frames[i]).unwrap();
                    let d = cost
                        .cost
                        .iter()
                        .zip(&want[i])
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    assert!(d <= 1e-6, "thread {t}: frame {i}'s cost differs by {d}");
                    assert!(
                        !cloud.is_empty()
                            && cloud
                                .iter()
                                .all(|q| q.p.is_finite() && (0.0..=1.0).contains(&q.cost)),
                        "thread {t}: a broken cloud"
                    );
                }
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap();
    }
}

/// The queue between a source and the engine: depth N keeps N waiting, the oldest dropped
/// (and counted) past that; close lets the worker drain, stop refuses offers.
#[test]
fn the_frame_queue_keeps_its_depth_and_counts_what_it_drops() {
    use stepp::robot::queue::{FrameQueue, Offer};
    let q = FrameQueue::new(3);
    for i in 0..3 {
        assert_eq!(q.offer(i), Offer::Queued);
    }
    assert_eq!(q.offer(3), Offer::QueuedDroppingOldest);
    assert_eq!(q.dropped(), 1);
    q.close();
    let got: Vec<i32> = std::iter::from_fn(|| q.take(None)).collect();
    assert_eq!(got, vec![1, 2, 3], "the newest three, oldest first");
    let q = FrameQueue::new(1);
    assert_eq!(q.offer(1), Offer::Queued);
    assert_eq!(q.offer(2), Offer::QueuedDroppingOldest);
    assert_eq!(q.take(None), Some(2), "depth 1: the newest wins");
    assert_eq!(q.take(Some(std::time::Duration::from_millis(20))), None);
    q.stop();
    assert_eq!(q.offer(3), Offer::Refused);
}

#[test]
fn the_toml_config_reads_and_rejects_unknown_keys() {
    let p = scratch("c.toml");
    std::fs::write(
        &p,
        "tolerance_ms = 20.0\n[cloud]\nmin_range = 1.5\nvoxel_cost = \"max\"\n",
    )
    .unwrap();
    let c = RunConfig::load(&p).unwrap();
    assert_eq!(
        (
            c.tolerance_ms,
            c.cloud.min_range,
            c.cloud.max_range,
            c.cloud.voxel_cost.as_str()
        ),
        (20.0, 1.5, 5.0, "max")
    );
    std::fs::write(&p, "[cloud]\nminrange = 1.5\n").unwrap();
    let err = RunConfig::load(&p).unwrap_err().to_string();
    assert!(err.contains("c.toml") && err.contains("minrange"), "{err}");
    let ply = stepp::robot::cloud::ply(&[CostPoint {
        p: DVec3::new(1.0, 2.0, 0.5),
        cost: 0.25,
        stamp_ns: 0,
    }]);
    let text = String::from_utf8(ply).unwrap();
    assert!(
        text.starts_with("ply\n")
            && text.contains("element vertex 1")
            && text.trim_end().ends_with("1 2 0.5 0.25"),
        "{text}"
    );
}

#[test]
fn depth_from_another_camera_without_tf_is_refused() {
    let Some(gpu) = gpu() else { return };
    let bag = scratch("otherdepth_src.mcap");
    synth::write_walk(
        &bag,
        &SynthConfig {
            frames: 2,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    let moved = scratch("otherdepth.mcap");
    copy_bag(&bag, &moved, |topic, data| {
        if topic != synth::DEPTH_TOPIC {
            return Some(data.to_vec());
        }
        let mut img = Image::decode(&mut CdrReader::new(data, "depth").unwrap()).unwrap();
        img.header.frame_id = "other_camera".into();
        Some(img.encode())
    });
    let walk = Walk::open(&moved, &WalkOptions::default()).unwrap();
    let pipeline = Arc::new(tiny_pipeline(gpu, walk.camera.clone()));
    let out = scratch("otherdepth_out.mcap");
    let opts = RunOptions {
        depth_topic: None,
        copy_input: true,
        overlay: false,
        realtime: false,
        skip_frames: 0,
        keep_costs: false,
        failure_limit: stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT,
        ..Default::default()
    };
    let err = runner::run_bag(&moved, &out, pipeline, &walk, &opts, |_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("other_camera") && err.contains("aligned"),
        "{err}"
    );
    assert!(!out.exists());
}

/// `--realtime`: frames offered at their recorded times to a queue of one. With an engine
/// slower than the camera every frame is either processed or dropped (the newest wins, so
/// the last is always processed), the output holds one cloud per processed frame in stamp
/// order, and latencies are measured; with a camera slower than the engine nothing drops.
#[test]
fn realtime_replay_drops_what_a_slow_engine_cannot_take() {
    let Some(gpu) = gpu() else { return };
    for (rate, frames, expect_drops) in [(1000.0, 20usize, true), (2.0, 4, false)] {
        let bag = scratch(&format!("rt_{rate}.mcap"));
        synth::write_walk(
            &bag,
            &SynthConfig {
                frames,
                width: 64,
                height: 48,
                rate,
                ..Default::default()
            },
            |_| {},
        )
        .unwrap();
        let walk = Walk::open(&bag, &WalkOptions::default()).unwrap();
        let pipeline = Arc::new(tiny_pipeline(gpu.clone(), walk.camera.clone()));
        let out = scratch(&format!("rt_{rate}_out.mcap"));
        let opts = RunOptions {
            depth_topic: None,
            copy_input: false,
            overlay: false,
            realtime: true,
            skip_frames: 0,
            keep_costs: false,
            failure_limit: stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT,
            ..Default::default()
        };
        let s = runner::run_bag(&bag, &out, pipeline, &walk, &opts, |_, _| {}).unwrap();
        eprintln!(
            "{rate} Hz: {} processed, {} dropped, p50 {:.1} ms",
            s.processed,
            s.dropped,
            s.percentile(0.5)
        );
        assert_eq!(
            s.processed + s.dropped,
            frames,
            "every frame processed or dropped"
        );
        if expect_drops {
            // 20 frames in 19 ms: the engine cannot take them all
            assert!(
                s.dropped > 0 && s.processed >= 1,
                "{rate} Hz: no frame was dropped"
            );
        } else {
            assert_eq!(s.dropped, 0, "{rate} Hz: frames were dropped");
        }
        assert_eq!(s.latencies_ms.len(), s.processed);
        assert!(s.latencies_ms.iter().all(|l| l.is_finite() && *l >= 0.0));
        let outp = Bag::open(&out).unwrap();
        let stamps: Vec<u64> = outp
            .messages()
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| m.topic() == runner::CLOUD_TOPIC)
            .map(|m| m.log_time)
            .collect();
        assert_eq!(stamps.len(), s.processed);
        assert!(
            stamps.windows(2).all(|w| w[0] < w[1]),
            "clouds out of order"
        );
        // the newest frame always wins: the last image is processed
        assert_eq!(stamps.last(), walk.image_stamps.last());
    }
}

/// The synchroniser pairs each image with the nearest depth frame within the tolerance, in
/// a single streaming pass: an image is decided only once depth at or past its stamp has
/// been seen (depth arrives in stamp order, so later ones are farther), or the input ends;
/// unmatched images are counted; a depth frame with the image's own stamp decides at once.
#[test]
fn the_synchroniser_pairs_nearest_depth_while_streaming() {
    use stepp::data::frames::Depth;
    use stepp::robot::sync::Synchroniser;
    let ms = 1_000_000u64;
    let depth = |v: f32| Depth {
        width: 1,
        height: 1,
        metres: vec![v],
        header: stepp::data::messages::Header {
            stamp_ns: 0,
            frame_id: "d".into(),
        },
    };
    let rgb = || stepp::features::preprocess::RgbImage {
        width: 1,
        height: 1,
        data: vec![0; 3],
    };
    let mut s = Synchroniser::new(50 * ms);
    s.push_depth(100 * ms, depth(1.0));
    s.push_rgb(130 * ms, rgb()); // nearest: 100 (30 ms) or 150 (20 ms), once 150 is seen
    assert!(
        s.ready().is_empty(),
        "decided before a nearer depth could arrive"
    );
    s.push_depth(150 * ms, depth(2.0));
    let r = s.ready();
    assert_eq!(
        r.len(),
        1,
        "depth past 130 was seen: every later one is farther"
    );
    assert_eq!((r[0].stamp_ns, r[0].depth.metres[0]), (130 * ms, 2.0));
    s.push_depth(200 * ms, depth(3.0));
    // aligned depth with the image's own stamp: decided with no wait
    s.push_rgb(300 * ms, rgb());
    s.push_depth(300 * ms, depth(3.5));
    let r = s.ready();
    assert_eq!((r.len(), r[0].depth.metres[0]), (1, 3.5));
    // two images share one depth frame; one image has none within 50 ms
    let mut s = Synchroniser::new(50 * ms);
    s.push_depth(200 * ms, depth(3.0));
    s.push_rgb(205 * ms, rgb());
    s.push_rgb(210 * ms, rgb());
    s.push_rgb(400 * ms, rgb());
    s.push_depth(500 * ms, depth(4.0));
    let r = s.ready();
    let got: Vec<(u64, f32)> = r
        .iter()
        .map(|p| (p.stamp_ns / ms, p.depth.metres[0]))
        .collect();
    assert_eq!(got, vec![(205, 3.0), (210, 3.0)]);
    assert_eq!(
        s.unmatched, 1,
        "the image at 400 ms has no depth within 50 ms"
    );
    // the end of the input decides what is left
    s.push_rgb(520 * ms, rgb());
    assert!(s.ready().is_empty());
    let r = s.finish();
    assert_eq!((r.len(), r[0].depth.metres[0]), (1, 4.0));
    // a stalled depth stream: at most `keep` images wait, the oldest are decided
    for t in [600, 610, 620] {
        s.push_rgb(t * ms, rgb());
    }
    assert!(s.ready().is_empty() && s.holds(600 * ms));
    assert!(
        s.expire(1).is_empty(),
        "nothing within 50 ms of 600 and 610"
    );
    assert_eq!((s.holds(610 * ms), s.holds(620 * ms)), (false, true));
    assert_eq!(s.unmatched, 3);
}

/// The rolling grid: each cell the highest cost of its points (0-100), unknown (-1) where
/// none fell, the origin snapped to the cells (a cell keeps its place as the window rolls),
/// and the OccupancyGrid message reads back to the same grid.
#[test]
fn the_costmap_grid_takes_the_worst_point_per_cell_and_rolls_with_the_base() {
    use stepp::robot::costmap::{CostmapConfig, Grid};
    let cfg = CostmapConfig {
        resolution: 0.5,
        size_m: 4.0,
    };
    let pt = |x: f64, y: f64, cost: f32| CostPoint {
        p: glam::DVec3::new(x, y, 0.0),
        cost,
        stamp_ns: 0,
    };
    let points = [
        pt(10.1, 5.1, 0.2),
        pt(10.2, 5.2, 0.7), // same cell: the worse wins
        pt(11.3, 4.2, 1.5), // clamped to 100
        pt(30.0, 5.0, 0.0), // outside the window
    ];
    let base = glam::DVec3::new(10.26, 5.01, 0.0);
    let g = Grid::from_points(&points, base, &cfg);
    assert_eq!((g.width, g.height), (8, 8));
    assert_eq!((g.origin_x, g.origin_y), (8.0, 3.0), "snapped to 0.5 m");
    let at = |x: f64, y: f64| {
        let (i, j) = (
            ((x - g.origin_x) / 0.5) as u32,
            ((y - g.origin_y) / 0.5) as u32,
        );
        g.data[(j * g.width + i) as usize]
    };
    assert_eq!(at(10.1, 5.1), 70);
    assert_eq!(at(11.3, 4.2), 100);
    assert_eq!(g.data.iter().filter(|&&v| v >= 0).count(), 2);
    assert_eq!(g.data.iter().filter(|&&v| v == -1).count(), 62);
    // the base moves less than a cell: the same cells, the same origin
    let g2 = Grid::from_points(&points, base + glam::DVec3::new(0.2, 0.1, 0.0), &cfg);
    assert_eq!(g2, g);
    let (back, h) =
        Grid::decode(&g.encode(1_700_000_000_123_456_789, "camera_init"), "grid").unwrap();
    // an OccupancyGrid carries the rounded cost only
    let occupancy_only = Grid {
        cost: vec![],
        observations: vec![],
        ..g.clone()
    };
    assert_eq!(back, occupancy_only);
    assert_eq!(
        (h.stamp_ns, h.frame_id.as_str()),
        (1_700_000_000_123_456_789, "camera_init")
    );
    let pic = g.picture(Some(base));
    assert_eq!((pic.width, pic.height, pic.data.len()), (8, 8, 8 * 8 * 3));
}

/// The same walk twice in one bag, the second pass with the same stamps (a looped
/// recording, a restarted driver): the stamps jump back, the runner says so once, clears
/// its buffers and its terrain memory, and the second pass gives the first pass's clouds
/// again, frame for frame (memory and all), instead of stalling or mixing timelines.
#[test]
fn stamps_that_jump_back_clear_the_buffers_and_the_second_pass_repeats_the_first() {
    let Some(gpu) = gpu() else { return };
    let once = scratch("jump_once.mcap");
    synth::write_walk(
        &once,
        &SynthConfig {
            frames: 8,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    let twice = scratch("jump_twice.mcap");
    loop_bag(&once, &twice, 2);
    let walk = Walk::open(&twice, &WalkOptions::default()).unwrap();
    let run = |bag: &std::path::Path, out: &str| {
        let pipeline = Arc::new(tiny_pipeline(gpu.clone(), walk.camera.clone()));
        let out = scratch(out);
        let s = runner::run_bag(
            bag,
            &out,
            pipeline,
            &walk,
            &RunOptions::default(),
            |_, _| {},
        )
        .unwrap();
        (s, clouds_by_order(&out))
    };
    let (s1, first) = run(&once, "jump_once_out.mcap");
    let (s2, both) = run(&twice, "jump_twice_out.mcap");
    assert_eq!(s1.processed, 8);
    assert_eq!(s2.processed, 16, "both passes processed: {:?}", s2.skipped);
    assert_eq!(s2.time_jumps, 1, "{:?}", s2.notes);
    assert!(
        s2.notes.len() == 1 && s2.notes[0].starts_with("time jumped back by "),
        "{:?}",
        s2.notes
    );
    assert_eq!(both.len(), 16);
    for (i, (a, b)) in first.iter().zip(&both[8..]).enumerate() {
        assert_eq!(a.0, b.0, "frame {i}: stamps differ");
        assert_eq!(
            a.1, b.1,
            "frame {i}: the second pass's cloud differs from the first's"
        );
    }
    // and the second pass did not keep the first's terrain: its first cloud is the first
    // pass's first, not the union with what the first pass remembered at its end
    assert!(both[8].1.len() < both[7].1.len() || both[7].1.is_empty());
}

/// (stamp, points) of every cloud in a run's output, in the order written.
fn clouds_by_order(out: &std::path::Path) -> Vec<(u64, Vec<[f32; 4]>)> {
    let b = Bag::open(out).unwrap();
    b.messages()
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.topic() == runner::CLOUD_TOPIC)
        .map(|m| {
            let h = stepp::data::messages::header(&mut CdrReader::new(&m.data, "cloud").unwrap())
                .unwrap();
            (h.stamp_ns, decode_pointcloud2(&m.data).unwrap())
        })
        .collect()
}

/// The world on its own: a lone header far in the future is skipped and does not move the
/// clock (the next, normal stamps are no jump back), two that agree are a jump forward,
/// and a real jump back clears and starts a new epoch.
#[test]
fn a_lone_far_future_header_is_skipped_without_clearing() {
    use stepp::robot::world::{Input, World, WorldOptions};
    let bag = scratch("future.mcap");
    synth::write_walk(
        &bag,
        &SynthConfig {
            frames: 6,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    let walk = Walk::open(&bag, &WalkOptions::default()).unwrap();
    let mut world = World::new(WorldOptions {
        image_topic: synth::IMAGE_TOPIC.into(),
        depth_topic: synth::DEPTH_TOPIC.into(),
        camera_info_topic: synth::INFO_TOPIC.into(),
        odom_topic: synth::ODOM_TOPIC.into(),
        image_schema: Image::SCHEMA,
        odom_schema: stepp::data::messages::Odometry::SCHEMA,
        intrinsics: Some(walk.camera.clone()),
        depth_camera_info_topic: String::new(),
        depth_intrinsics: None,
        extrinsic: Some(walk.extrinsic),
        tolerance_ns: 50_000_000,
        wait_ns: 2_000_000_000,
    });
    let b = Bag::open(&bag).unwrap();
    let mut images = 0;
    let mut placed = 0;
    for m in b.messages().unwrap() {
        let m = m.unwrap();
        let input = match m.topic() {
            synth::IMAGE_TOPIC => Input::Image,
            synth::DEPTH_TOPIC => Input::Depth,
            synth::ODOM_TOPIC => Input::Odometry,
            _ => continue,
        };
        let mut data = m.data.to_vec();
        if input == Input::Image {
            images += 1;
            if images == 3 {
                // one header an hour ahead (sec is the i32 after the 4-byte encapsulation)
                let sec = i32::from_le_bytes(data[4..8].try_into().unwrap()) + 3600;
                data[4..8].copy_from_slice(&sec.to_le_bytes());
            }
        }
        assert!(world.receive(input, &data, m.log_time).is_none());
        placed += world.place(m.log_time).len();
    }
    placed += world.finish().len();
    let notes = world.take_notes();
    assert_eq!(world.counts.time_jumps, 0, "{notes:?}");
    assert_eq!(world.epoch, 0);
    assert_eq!(
        placed, 5,
        "every image but the far one: {:?}",
        world.counts.skipped
    );
    assert_eq!(
        world.counts.skipped.total(),
        1,
        "{:?}",
        world.counts.skipped
    );
    assert!(
        world
            .counts
            .skipped
            .0
            .keys()
            .any(|r| r.contains("far ahead")),
        "{:?}",
        world.counts.skipped
    );
}

/// A NaN or infinite cost is no number: its points never reach the planner as free (they
/// are dropped and counted), and its cells stay unknown.
#[test]
fn nan_and_infinite_costs_are_dropped_never_free() {
    let Some(gpu) = gpu() else { return };
    let cam = camera();
    let pipeline = tiny_pipeline(gpu, cam.clone());
    let pose = camera_pose(1.6, 0.5, 0.0);
    let depth = ground_depth(&cam, &pose, 64, 48);
    let frame = Frame {
        stamp_ns: 1,
        rgb: stepp::features::preprocess::RgbImage {
            width: 64,
            height: 48,
            data: vec![100; 64 * 48 * 3],
        },
        depth: Arc::new(depth),
        camera_pose: pose,
        base_pose: Rigid::IDENTITY,
        camera: None,
        depth_camera: None,
        epoch: 0,
        camera_index: 0,
    };
    let (w, h) = (cam.width as usize, cam.height as usize);
    // the left half NaN, a column of +inf, the rest a finite 0.2
    let cost: Vec<f32> = (0..w * h)
        .map(|i| match i % w {
            x if x < w / 2 => f32::NAN,
            x if x == w - 1 => f32::INFINITY,
            _ => 0.2,
        })
        .collect();
    let (_, cloud) = pipeline
        .with_cost(
            &frame,
            stepp::engine::CostFrame {
                width: w,
                height: h,
                cost,
                model: 0,
            },
        )
        .unwrap();
    assert!(!cloud.is_empty(), "the finite half gives points");
    assert!(
        cloud.iter().all(|p| p.cost == 0.2),
        "a non-finite cost reached the cloud"
    );
    assert!(pipeline.nonfinite_points() > 0);
    let grid = pipeline.costmap(&frame, &cloud);
    assert!(
        grid.data.iter().all(|&c| c == -1 || c == 20),
        "{:?}",
        &grid.data[..20]
    );
    // and a grid built from NaN points directly leaves their cells unknown
    let nan = vec![CostPoint {
        p: DVec3::new(3.0, 0.0, 0.0),
        cost: f32::NAN,
        stamp_ns: 1,
    }];
    let g = stepp::robot::costmap::Grid::from_points(&nan, DVec3::ZERO, &Default::default());
    assert!(g.data.iter().all(|&c| c == -1));
}

/// Little-endian CDR as the GridMap and OccupancyGrid tests read it, written here apart from
/// stepp's reader (alignment counted from the end of the 4-byte encapsulation header).
struct Cdr<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cdr<'a> {
    fn new(b: &'a [u8]) -> Cdr<'a> {
        assert_eq!(&b[..2], &[0, 1], "little-endian CDR");
        Cdr { b, at: 4 }
    }
    fn take(&mut self, n: usize, align: usize) -> &'a [u8] {
        while !(self.at - 4).is_multiple_of(align) {
            self.at += 1;
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        s
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take(2, 2).try_into().unwrap())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take(4, 4).try_into().unwrap())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take(4, 4).try_into().unwrap())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take(8, 8).try_into().unwrap())
    }
    fn string(&mut self) -> String {
        let n = self.u32() as usize;
        let s = self.take(n, 1);
        assert_eq!(s.last(), Some(&0), "strings end in NUL");
        String::from_utf8(s[..n - 1].to_vec()).unwrap()
    }
    fn strings(&mut self) -> Vec<String> {
        (0..self.u32()).map(|_| self.string()).collect()
    }
    fn stamp(&mut self) -> u64 {
        let sec = self.u32() as u64;
        sec * 1_000_000_000 + self.u32() as u64
    }
    fn done(&self) -> bool {
        self.at == self.b.len()
    }
}

/// A decoded `grid_map_msgs/GridMap`.
struct GridMapMsg {
    stamp_ns: u64,
    frame: String,
    resolution: f64,
    length: (f64, f64),
    centre: (f64, f64),
    layers: Vec<String>,
    basic_layers: Vec<String>,
    data: Vec<MultiArray>,
    start: (u16, u16),
}

/// A decoded `std_msgs/Float32MultiArray`.
struct MultiArray {
    /// (label, size, stride), outermost first.
    dims: Vec<(String, u32, u32)>,
    offset: u32,
    values: Vec<f32>,
}

fn read_grid_map(bytes: &[u8]) -> GridMapMsg {
    let mut r = Cdr::new(bytes);
    let (stamp_ns, frame) = (r.stamp(), r.string());
    let resolution = r.f64();
    let length = (r.f64(), r.f64());
    let centre = (r.f64(), r.f64());
    let _z = r.f64();
    let q = [r.f64(), r.f64(), r.f64(), r.f64()];
    assert_eq!(q, [0.0, 0.0, 0.0, 1.0]);
    let (layers, basic_layers) = (r.strings(), r.strings());
    let data = (0..r.u32())
        .map(|_| {
            let dims = (0..r.u32())
                .map(|_| (r.string(), r.u32(), r.u32()))
                .collect();
            let offset = r.u32();
            let values = (0..r.u32()).map(|_| r.f32()).collect();
            MultiArray {
                dims,
                offset,
                values,
            }
        })
        .collect();
    let start = (r.u16(), r.u16());
    assert!(r.done(), "nothing after inner_start_index");
    GridMapMsg {
        stamp_ns,
        frame,
        resolution,
        length,
        centre,
        layers,
        basic_layers,
        data,
        start,
    }
}

/// A decoded `nav_msgs/OccupancyGrid`.
struct OccupancyGridMsg {
    stamp_ns: u64,
    frame: String,
    resolution: f32,
    width: u32,
    height: u32,
    origin: (f64, f64),
    cells: Vec<i8>,
}

fn read_occupancy_grid(bytes: &[u8]) -> OccupancyGridMsg {
    let mut r = Cdr::new(bytes);
    let (stamp_ns, frame) = (r.stamp(), r.string());
    let _load_time = r.stamp();
    let (resolution, width, height) = (r.f32(), r.u32(), r.u32());
    let origin = (r.f64(), r.f64());
    for _ in 0..5 {
        r.f64(); // origin z, orientation
    }
    let n = r.u32() as usize;
    let cells = r.take(n, 1).iter().map(|&b| b as i8).collect();
    assert!(r.done());
    OccupancyGridMsg {
        stamp_ns,
        frame,
        resolution,
        width,
        height,
        origin,
        cells,
    }
}

/// grid_map's convention for a cell centre: rows along x, columns along y, index (0, 0) at
/// max x, max y (grid_map_core's getPositionFromIndex with start index (0, 0)).
fn grid_map_position(m: &GridMapMsg, r: u32, c: u32) -> (f64, f64) {
    (
        m.centre.0 + m.length.0 / 2.0 - (r as f64 + 0.5) * m.resolution,
        m.centre.1 + m.length.1 / 2.0 - (c as f64 + 0.5) * m.resolution,
    )
}

/// Checks a GridMap against the OccupancyGrid of the same frame, cell by cell through
/// grid_map's index convention: the same stamp, frame, window and resolution, `cost` x 100
/// rounded is the occupancy value and NaN exactly where it is -1, and the layout is
/// column-major as grid_map_ros writes it. Returns the message.
fn check_grid_map_against_costmap(grid_map: &[u8], costmap: &[u8]) -> GridMapMsg {
    let m = read_grid_map(grid_map);
    let o = read_occupancy_grid(costmap);
    let (w, h, origin) = (o.width, o.height, o.origin);
    assert_eq!(
        (m.stamp_ns, m.frame.as_str()),
        (o.stamp_ns, o.frame.as_str())
    );
    assert_eq!(m.frame, "odom");
    assert_eq!(m.resolution as f32, o.resolution);
    assert_eq!(m.layers, ["cost", "observations"]);
    assert_eq!(m.basic_layers, ["cost"]);
    assert_eq!(m.start, (0, 0));
    assert_eq!(m.data.len(), 2, "one array per layer");
    let (rows, cols) = (w, h); // rows run along x, columns along y
    for a in &m.data {
        let want = vec![
            ("column_index".to_string(), cols, rows * cols),
            ("row_index".to_string(), rows, rows),
        ];
        assert_eq!(a.dims, want, "column-major, grid_map_ros's labels");
        assert_eq!(a.offset, 0);
        assert_eq!(a.values.len(), (rows * cols) as usize);
    }
    let res = m.resolution;
    assert!(
        (m.length.0 - w as f64 * res).abs() < 1e-9 && (m.length.1 - h as f64 * res).abs() < 1e-9
    );
    let (cost, seen) = (&m.data[0].values, &m.data[1].values);
    for c in 0..cols {
        for r in 0..rows {
            let k = (c * rows + r) as usize;
            let (x, y) = grid_map_position(&m, r, c);
            let (i, j) = (
                ((x - origin.0) / res).floor() as u32,
                ((y - origin.1) / res).floor() as u32,
            );
            let v = o.cells[(j * w + i) as usize];
            if v < 0 {
                assert!(cost[k].is_nan(), "cell ({r},{c}) unknown in the costmap");
                assert_eq!(seen[k], 0.0);
            } else {
                assert!(
                    (0.0..=1.0).contains(&cost[k]),
                    "cost {} at ({r},{c})",
                    cost[k]
                );
                assert_eq!((cost[k] * 100.0).round() as i8, v, "cell ({r},{c})");
                assert!(seen[k] >= 1.0, "a known cell saw a point");
            }
        }
    }
    m
}

/// `/stepp/grid_map` decoded by this test's own reader: grid_map's layers and column-major
/// dims, a known point in the cell grid_map's index convention puts it in, NaN where
/// nothing was seen, the observation count, and cell-for-cell agreement with the
/// OccupancyGrid of the same grid.
#[test]
fn the_grid_map_follows_grid_maps_convention_and_agrees_with_the_costmap() {
    use stepp::robot::costmap::{CostmapConfig, Grid};
    let cfg = CostmapConfig {
        resolution: 0.5,
        size_m: 4.0,
    };
    let pt = |x: f64, y: f64, cost: f32| CostPoint {
        p: glam::DVec3::new(x, y, 0.0),
        cost,
        stamp_ns: 0,
    };
    let points = [
        pt(10.1, 5.1, 0.2),
        pt(10.2, 5.2, 0.734), // same cell: the worse wins, unrounded
        pt(10.3, 5.3, 0.5),
        pt(11.3, 4.2, 1.5), // clamped to 1
        pt(8.1, 6.9, 0.0),  // the window's min x, max y corner cell
        pt(30.0, 5.0, 0.0), // outside the window
    ];
    let g = Grid::from_points(&points, glam::DVec3::new(10.26, 5.01, 0.0), &cfg);
    assert_eq!(
        (g.width, g.height, g.origin_x, g.origin_y),
        (8, 8, 8.0, 3.0)
    );
    let stamp = 1_700_000_000_123_456_789;
    let m = check_grid_map_against_costmap(&g.grid_map(stamp, "odom"), &g.encode(stamp, "odom"));
    assert_eq!(m.stamp_ns, stamp);
    assert_eq!(m.length, (4.0, 4.0));
    assert_eq!(m.centre, (10.0, 5.0), "pose at the window's centre");
    let rows = 8u32;
    // grid_map_core's getIndexFromPosition: r = floor((cx + lx/2 - x) / res), c likewise
    let index = |x: f64, y: f64| {
        (
            ((m.centre.0 + m.length.0 / 2.0 - x) / m.resolution).floor() as u32,
            ((m.centre.1 + m.length.1 / 2.0 - y) / m.resolution).floor() as u32,
        )
    };
    let at = |layer: usize, x: f64, y: f64| {
        let (r, c) = index(x, y);
        m.data[layer].values[(c * rows + r) as usize]
    };
    assert_eq!(index(10.2, 5.2), (3, 3));
    assert_eq!(at(0, 10.2, 5.2), 0.734);
    assert_eq!(at(1, 10.2, 5.2), 3.0, "three points in that cell");
    assert_eq!(at(0, 11.3, 4.2), 1.0);
    assert_eq!(at(1, 11.3, 4.2), 1.0);
    // the corner cell at min x, max y is the last row of the first column
    assert_eq!(index(8.1, 6.9), (7, 0));
    assert_eq!(m.data[0].values[7], 0.0);
    let pos = grid_map_position(&m, 7, 0);
    assert_eq!(pos, (8.25, 6.75), "the cell's centre by grid_map's formula");
    // nothing else was seen: NaN cost and no observations everywhere else
    let known: Vec<usize> = (0..64).filter(|&k| !m.data[0].values[k].is_nan()).collect();
    assert_eq!(known.len(), 3);
    assert_eq!(
        m.data[1].values.iter().sum::<f32>(),
        5.0,
        "five points inside the window"
    );
}

/// |z| of every point (off the flat ground z = 0): (max, median), m.
fn off_the_ground(z: impl Iterator<Item = f64>) -> (f64, f64) {
    let mut v: Vec<f64> = z.map(f64::abs).collect();
    v.sort_by(f64::total_cmp);
    (
        v.last().copied().unwrap_or(0.0),
        v.get(v.len() / 2).copied().unwrap_or(0.0),
    )
}

/// A depth camera of its own (wider, another principal point, 5 cm to the right and turned
/// a little): its pixels back-project with its own intrinsics, move into the colour frame
/// and take the cost of the colour pixel they land on; what the colour camera does not see
/// (outside its image, or behind it) is dropped and counted. The old projection (the colour
/// camera's intrinsics and pose) puts the same ground far off z = 0.
#[test]
fn a_depth_camera_of_its_own_is_reprojected_into_the_colour_camera() {
    use stepp::robot::cloud::{DepthCamera, DepthRig, cost_points};
    let colour = camera();
    let pose = camera_pose(1.6, 0.5, 0.08);
    let base = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::new(0.5, -0.2, 0.0),
    };
    let dc = DepthCamera {
        camera: Camera {
            width: 128,
            height: 96,
            fx: 70.0,
            fy: 70.0,
            cx: 68.0,
            cy: 45.0,
            model: Distortion::None,
            d: vec![],
        },
        colour_t_depth: Rigid {
            rotation: DQuat::from_rotation_y(0.03),
            translation: DVec3::new(0.05, 0.0, 0.0),
        },
    };
    let depth = ground_depth(&dc.camera, &pose.then_after(&dc.colour_t_depth), 128, 96);
    let returns = depth.metres.iter().filter(|&&z| z > 0.0).count();
    // each colour pixel's cost names it: column + 160 * row
    let cost = stepp::engine::CostFrame {
        width: 160,
        height: 120,
        cost: (0..160 * 120).map(|i| i as f32).collect(),
        model: 0,
    };
    let cfg = CloudConfig {
        min_range: 0.0,
        max_range: 100.0,
        ..Default::default()
    };
    let own = DepthRig::Own {
        depth: &dc,
        colour: &colour,
    };
    let (pts, dropped) = cost_points(&depth, own, &cost, &pose, &base, &cfg, 1).unwrap();
    let (worst, median) = off_the_ground(pts.iter().map(|p| p.p.z));
    assert!(pts.len() > 3000, "{}", pts.len());
    assert!(worst < 0.02, "reprojected ground up to {worst} m off z = 0");
    let to_colour = pose.inverse();
    for p in &pts {
        let (u, v) = colour.project(to_colour.apply(p.p), 0.0).unwrap();
        let (cu, cv) = (
            (p.cost as usize % 160) as f64,
            (p.cost as usize / 160) as f64,
        );
        assert!(
            (cu + 0.5 - u).abs() <= 0.5 + 1e-6 && (cv + 0.5 - v).abs() <= 0.5 + 1e-6,
            "a point at colour pixel ({u:.2}, {v:.2}) took the cost of ({cu}, {cv})"
        );
    }
    assert!(
        dropped.outside > 100,
        "the wider depth view sees more: {dropped:?}"
    );
    assert_eq!(
        pts.len() + dropped.outside,
        returns,
        "every return is a point or counted outside"
    );
    assert_eq!(dropped.nonfinite, 0);
    // the old projection: the colour camera's intrinsics (rescaled) and pose
    let old = depth_points(&depth, &colour, &cost, &pose, &base, &cfg, 1).unwrap();
    let (old_worst, old_median) = off_the_ground(old.iter().map(|p| p.p.z));
    eprintln!(
        "off the ground: reprojected max {:.1} mm, median {:.1} mm; as aligned depth (before) max {:.0} mm, median {:.0} mm",
        worst * 1e3,
        median * 1e3,
        old_worst * 1e3,
        old_median * 1e3
    );
    assert!(old_worst > 0.1, "{old_worst}");
    // a depth camera looking backwards: everything it sees is behind the colour camera
    let back = DepthCamera {
        colour_t_depth: Rigid {
            rotation: DQuat::from_rotation_y(std::f64::consts::PI),
            translation: DVec3::ZERO,
        },
        ..dc.clone()
    };
    let depth = ground_depth(
        &back.camera,
        &pose.then_after(&back.colour_t_depth),
        128,
        96,
    );
    let returns = depth.metres.iter().filter(|&&z| z > 0.0).count();
    let rig = DepthRig::Own {
        depth: &back,
        colour: &colour,
    };
    let (pts, dropped) = cost_points(&depth, rig, &cost, &pose, &base, &cfg, 1).unwrap();
    assert!(returns > 1000 && pts.is_empty(), "{returns} {}", pts.len());
    assert_eq!(dropped.outside, returns);
}

/// A raw-depth synthetic walk: colour 320x240, the depth camera 256x192 (wider, its own
/// principal point, 5 cm beside it), with its CameraInfo beside its image.
fn raw_walk(name: &str, frames: usize, flat: bool) -> (PathBuf, SynthConfig) {
    let cfg = SynthConfig {
        frames,
        depth: synth::SynthDepth::Raw,
        flat,
        ..Default::default()
    };
    let bag = scratch(name);
    synth::write_walk(&bag, &cfg, |_| {}).unwrap();
    (bag, cfg)
}

/// The cloud points of every frame a run wrote.
fn cloud_points(out: &std::path::Path) -> Vec<[f32; 4]> {
    clouds_by_order(out)
        .into_iter()
        .flat_map(|(_, p)| p)
        .collect()
}

/// Flat ground seen by a depth camera of its own (the RealSense case: 256x192,
/// wider, 5 cm beside a 320x240 colour camera) through `stepp run`'s code: the bag holds
/// two CameraInfos and needs no flag; the clouds lie on the ground within 3 cm, like the
/// aligned walk's; points the colour camera does not see are counted. The old projection
/// (colour intrinsics and pose for the raw depth) is measured on the same frames.
#[test]
fn a_raw_depth_camera_over_flat_ground_gives_clouds_on_the_ground() {
    let Some(gpu) = gpu() else { return };
    let (bag, cfg) = raw_walk("raw_flat.mcap", 6, true);
    let walk = Walk::open(&bag, &WalkOptions::default()).unwrap();
    assert_eq!((walk.camera.width, walk.camera.fx), (320, 320.0 * 0.78));
    let pipeline = Arc::new(tiny_pipeline(gpu.clone(), walk.camera.clone()));
    let out = scratch("raw_flat_out.mcap");
    let t = std::time::Instant::now();
    let s = runner::run_bag(
        &bag,
        &out,
        pipeline,
        &walk,
        &RunOptions::default(),
        |_, _| {},
    )
    .unwrap();
    assert_eq!((s.processed, s.unmatched), (6, 0), "{:?}", s.skipped);
    assert!(s.outside_points > 1000, "{}", s.outside_points);
    let pts = cloud_points(&out);
    let (worst, median) = off_the_ground(pts.iter().map(|p| p[2] as f64));
    assert!(
        pts.len() > 1000 && worst < 0.03,
        "{} points, up to {worst} m",
        pts.len()
    );
    // the aligned walk of the same scene
    let aligned = scratch("aligned_flat.mcap");
    let acfg = SynthConfig {
        depth: synth::SynthDepth::Aligned,
        ..cfg.clone()
    };
    synth::write_walk(&aligned, &acfg, |_| {}).unwrap();
    let awalk = Walk::open(&aligned, &WalkOptions::default()).unwrap();
    let apipe = Arc::new(tiny_pipeline(gpu, awalk.camera.clone()));
    let aout = scratch("aligned_flat_out.mcap");
    runner::run_bag(
        &aligned,
        &aout,
        apipe,
        &awalk,
        &RunOptions::default(),
        |_, _| {},
    )
    .unwrap();
    let (aworst, amedian) = off_the_ground(cloud_points(&aout).iter().map(|p| p[2] as f64));
    assert!(aworst < 0.03, "{aworst}");
    // before: the raw depth projected as if aligned (colour intrinsics rescaled, colour pose)
    let b = Bag::open(&bag).unwrap();
    let mut old = vec![];
    for m in b.messages().unwrap().map(|m| m.unwrap()) {
        if m.topic() != synth::RAW_DEPTH_TOPIC {
            continue;
        }
        let d = stepp::data::frames::decode_depth(&m.data, "depth").unwrap();
        let t = d.header.stamp_ns;
        let zero = stepp::engine::CostFrame {
            width: 320,
            height: 240,
            cost: vec![0.0; 320 * 240],
            model: 0,
        };
        let (pose, base) = (walk.camera_pose(t).unwrap(), walk.trajectory.at(t).unwrap());
        let cfg = CloudConfig::default();
        old.extend(depth_points(&d, &walk.camera, &zero, &pose, &base, &cfg, t).unwrap());
    }
    let (old_worst, old_median) = off_the_ground(old.iter().map(|p| p.p.z));
    eprintln!(
        "flat ground, 6 frames: raw depth reprojected max {:.1} mm, median {:.1} mm ({} points, {} outside the colour image); aligned walk max {:.1} mm, median {:.1} mm; raw depth projected as aligned (before) max {:.0} mm, median {:.0} mm; {:.1} s",
        worst * 1e3,
        median * 1e3,
        pts.len(),
        s.outside_points,
        aworst * 1e3,
        amedian * 1e3,
        old_worst * 1e3,
        old_median * 1e3,
        t.elapsed().as_secs_f64()
    );
    assert!(old_worst > 0.08, "{old_worst}");
}

/// Depth of its own with no intrinsics: the bag runner refuses when it opens the bag,
/// naming the depth topic, the CameraInfo looked for and the flag; given intrinsics
/// (`--depth-intrinsics`) it runs. The World the node feeds skips such frames with that
/// reason and says why; with the depth CameraInfo it places them with the depth camera
/// and colour_T_depth from TF.
#[test]
fn depth_of_its_own_without_intrinsics_is_refused_by_run_and_skipped_by_the_world() {
    use stepp::robot::source::{BagSource, DepthOptions};
    let (bag, cfg) = raw_walk("raw_noinfo_src.mcap", 3, false);
    let stripped = scratch("raw_noinfo.mcap");
    copy_without(&bag, &stripped, synth::RAW_DEPTH_INFO_TOPIC);
    let walk = Walk::open(&stripped, &WalkOptions::default()).unwrap();
    let err = BagSource::open(&stripped, &walk, &DepthOptions::default(), 50_000_000, 0)
        .err()
        .unwrap()
        .to_string();
    for want in [
        synth::RAW_DEPTH_TOPIC,
        synth::RAW_DEPTH_INFO_TOPIC,
        "--depth-intrinsics",
        synth::RAW_DEPTH_FRAME,
    ] {
        assert!(err.contains(want), "{want}: {err}");
    }
    let ((w, h), (fx, fy, cx, cy)) = synth::raw_depth_camera(&cfg);
    let given = Camera {
        width: w,
        height: h,
        fx,
        fy,
        cx,
        cy,
        model: Distortion::None,
        d: vec![],
    };
    let with = DepthOptions {
        intrinsics: Some(given.clone()),
        ..Default::default()
    };
    assert!(BagSource::open(&stripped, &walk, &with, 50_000_000, 0).is_ok());
    let named = DepthOptions {
        camera_info_topic: Some("/nobody/camera_info".into()),
        ..Default::default()
    };
    let err = BagSource::open(&bag, &walk, &named, 50_000_000, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("/nobody/camera_info"), "{err}");
    // the World, as the node feeds it
    let (placed, world) = feed_world(&stripped, &walk);
    assert_eq!(placed.len(), 0);
    let reason =
        "the depth camera's intrinsics are unknown (a depth frame of its own, no depth CameraInfo)";
    assert_eq!(
        world.counts.skipped.count(reason),
        3,
        "{:?}",
        world.counts.skipped
    );
    let said = world.depth_intrinsics_missing().unwrap();
    assert!(
        said.contains(synth::RAW_DEPTH_INFO_TOPIC) && said.contains("--depth-intrinsics"),
        "{said}"
    );
    let (placed, world) = feed_world(&bag, &walk);
    assert_eq!(placed.len(), 3, "{:?}", world.counts.skipped);
    assert!(world.depth_intrinsics_missing().is_none());
    for p in &placed {
        let dc = p.frame.depth_camera.as_ref().unwrap();
        let c = &dc.camera;
        assert_eq!(
            (c.width, c.height, c.fx, c.fy, c.cx, c.cy),
            (w, h, fx, fy, cx, cy)
        );
        let (got, want) = (dc.colour_t_depth, synth::raw_depth_in_colour());
        assert!(
            (got.translation - want.translation).length() < 1e-9
                && got.rotation.angle_between(want.rotation) < 1e-6,
            "colour_T_depth {got:?}"
        );
    }
}

/// Every message of a raw-depth walk into a World as the node sets it up (CameraInfo
/// topics beside the images, no intrinsics given): the frames it placed, and the World.
fn feed_world(
    bag: &std::path::Path,
    walk: &Walk,
) -> (Vec<stepp::robot::world::Placed>, stepp::robot::world::World) {
    use stepp::robot::world::{Input, World, WorldOptions};
    let mut world = World::new(WorldOptions {
        image_topic: synth::IMAGE_TOPIC.into(),
        depth_topic: synth::RAW_DEPTH_TOPIC.into(),
        camera_info_topic: synth::INFO_TOPIC.into(),
        odom_topic: synth::ODOM_TOPIC.into(),
        image_schema: Image::SCHEMA,
        odom_schema: stepp::data::messages::Odometry::SCHEMA,
        intrinsics: None,
        depth_camera_info_topic: synth::RAW_DEPTH_INFO_TOPIC.into(),
        depth_intrinsics: None,
        extrinsic: Some(walk.extrinsic),
        tolerance_ns: 50_000_000,
        wait_ns: 2_000_000_000,
    });
    let mut placed = vec![];
    for m in Bag::open(bag).unwrap().messages().unwrap() {
        let m = m.unwrap();
        let input = match m.topic() {
            synth::IMAGE_TOPIC => Input::Image,
            synth::RAW_DEPTH_TOPIC => Input::Depth,
            synth::INFO_TOPIC => Input::CameraInfo,
            synth::RAW_DEPTH_INFO_TOPIC => Input::DepthInfo,
            synth::ODOM_TOPIC => Input::Odometry,
            "/tf_static" => Input::TfStatic,
            _ => continue,
        };
        assert!(world.receive(input, &m.data, m.log_time).is_none());
        placed.extend(world.place(m.log_time));
    }
    placed.extend(world.finish());
    (placed, world)
}

// ---- contained: stale stamps, far-future TF, CameraInfo checked at the edge ------------

/// A synthetic walk's messages as the node hears them: (input, message, arrival time).
fn walk_messages(bag: &std::path::Path) -> Vec<(stepp::robot::world::Input, Vec<u8>, u64)> {
    use stepp::robot::world::Input;
    Bag::open(bag)
        .unwrap()
        .messages()
        .unwrap()
        .map(|m| m.unwrap())
        .filter_map(|m| {
            let input = match m.topic() {
                synth::IMAGE_TOPIC => Input::Image,
                synth::DEPTH_TOPIC => Input::Depth,
                synth::INFO_TOPIC => Input::CameraInfo,
                synth::ODOM_TOPIC => Input::Odometry,
                "/tf" => Input::Tf,
                "/tf_static" => Input::TfStatic,
                _ => return None,
            };
            Some((input, m.data.to_vec(), m.log_time))
        })
        .collect()
}

/// A World as the node sets it up for the synthetic walk (CameraInfo and TF from the
/// messages, nothing given), fed `msgs`: the frames it placed.
fn world_fed(
    msgs: &[(stepp::robot::world::Input, Vec<u8>, u64)],
) -> (Vec<stepp::robot::world::Placed>, stepp::robot::world::World) {
    use stepp::robot::world::{World, WorldOptions};
    let mut world = World::new(WorldOptions {
        image_topic: synth::IMAGE_TOPIC.into(),
        depth_topic: synth::DEPTH_TOPIC.into(),
        camera_info_topic: synth::INFO_TOPIC.into(),
        odom_topic: synth::ODOM_TOPIC.into(),
        image_schema: Image::SCHEMA,
        odom_schema: stepp::data::messages::Odometry::SCHEMA,
        intrinsics: None,
        depth_camera_info_topic: String::new(),
        depth_intrinsics: None,
        extrinsic: None,
        tolerance_ns: 50_000_000,
        wait_ns: 500_000_000,
    });
    let mut placed = vec![];
    for (input, data, now) in msgs {
        world.receive(*input, data, *now);
        placed.extend(world.place(*now));
    }
    placed.extend(world.finish());
    (placed, world)
}

/// `data` (a message starting with a Header) restamped `by_ns` later (earlier if < 0).
fn restamped(data: &[u8], by_ns: i64) -> Vec<u8> {
    let h = stepp::data::messages::header(&mut CdrReader::new(data, "msg").unwrap()).unwrap();
    let t = h.stamp_ns.checked_add_signed(by_ns).unwrap();
    let mut out = data.to_vec();
    // sec (i32) and nanosec (u32) follow the 4-byte encapsulation header
    out[4..8].copy_from_slice(&((t / 1_000_000_000) as i32).to_le_bytes());
    out[8..12].copy_from_slice(&((t % 1_000_000_000) as u32).to_le_bytes());
    out
}

fn ten_frame_walk(name: &str) -> PathBuf {
    let bag = scratch(name);
    synth::write_walk(
        &bag,
        &SynthConfig {
            frames: 10,
            width: 64,
            height: 48,
            ..Default::default()
        },
        |_| {},
    )
    .unwrap();
    bag
}

/// One odometry sample 1 s behind mid-walk (a delayed message; a second publisher on the
/// topic) is a stale sample: skipped, counted and said once, never a new timeline, so
/// nothing is cleared and every image is placed. Three samples behind that agree are a
/// jump back: the World clears then, and loses none of them (they start the new timeline).
#[test]
fn a_stale_odometry_sample_is_skipped_and_only_a_confirmed_jump_clears() {
    use stepp::robot::world::{CONFIRM_BACK, Input};
    let msgs = walk_messages(&ten_frame_walk("stale.mcap"));
    let odom: Vec<usize> = (0..msgs.len())
        .filter(|&i| msgs[i].0 == Input::Odometry)
        .collect();
    let mid = odom[odom.len() / 2];
    let mut stale = msgs.clone();
    let late = (
        Input::Odometry,
        restamped(&msgs[mid].1, -1_000_000_000),
        msgs[mid].2,
    );
    stale.insert(mid + 1, late);
    let (placed, mut world) = world_fed(&stale);
    let all = world.take_notes();
    assert_eq!(world.counts.time_jumps, 0, "{all:?}");
    assert_eq!(world.epoch, 0);
    assert_eq!(placed.len(), 10, "{:?}", world.counts.skipped);
    assert_eq!(
        world
            .counts
            .skipped
            .count("a stale sample (older than its topic's newest)"),
        1,
        "{:?}",
        world.counts.skipped
    );
    let said: Vec<&String> = all
        .iter()
        .filter(|n| n.starts_with("a stale sample on /odom, 1.000 s behind"))
        .collect();
    assert_eq!(said.len(), 1, "said once: {all:?}");
    // the walk again after it, from its start (a restarted driver): a new timeline, said
    // once, and every frame of the second pass placed as in the first
    let mut twice = msgs.clone();
    let end = msgs.last().unwrap().2;
    twice.extend(msgs.iter().map(|(i, d, t)| (*i, d.clone(), t + end)));
    let (placed, mut world) = world_fed(&twice);
    let notes = world.take_notes();
    assert_eq!(world.counts.time_jumps, 1, "{notes:?}");
    assert_eq!(placed.len(), 20, "{:?}", world.counts.skipped);
    let first: Vec<u64> = placed[..10].iter().map(|p| p.frame.stamp_ns).collect();
    let second: Vec<u64> = placed[10..].iter().map(|p| p.frame.stamp_ns).collect();
    assert_eq!(first, second, "the second timeline's frames, none lost");
    assert!(placed[10..].iter().all(|p| p.frame.epoch == 1));
    const { assert!(CONFIRM_BACK >= 2) };
}

/// A `/tf` sample a thousand seconds in the future is held as suspect, as any topic's
/// far-ahead stamp: it does not forget every dynamic edge (here the camera's, published
/// on /tf, which the next image needs), so no image is lost to it.
#[test]
fn a_far_future_tf_sample_keeps_every_dynamic_edge() {
    use stepp::data::messages::{TfMessage, TransformStamped};
    use stepp::robot::world::Input;
    let msgs = walk_messages(&ten_frame_walk("future_tf.mcap"));
    // the camera's edge on /tf at every odometry stamp, instead of on /tf_static
    let (_, statics, _) = msgs.iter().find(|m| m.0 == Input::TfStatic).unwrap();
    let camera_edge = TfMessage::decode(&mut CdrReader::new(statics, "tf").unwrap())
        .unwrap()
        .transforms
        .remove(0);
    let edge_at = |stamp_ns: u64, child: &str| {
        let mut e: TransformStamped = camera_edge.clone();
        e.header.stamp_ns = stamp_ns;
        if child != e.child_frame_id {
            e.header.frame_id = "odom".into();
            e.child_frame_id = child.into();
        }
        TfMessage {
            transforms: vec![e],
        }
        .encode()
    };
    let mut fed = vec![];
    let mut images = 0;
    for (input, data, now) in &msgs {
        match input {
            Input::TfStatic => continue,
            Input::Odometry => {
                let h = stepp::data::messages::header(&mut CdrReader::new(data, "o").unwrap());
                fed.push((*input, data.clone(), *now));
                let child = camera_edge.child_frame_id.clone();
                fed.push((Input::Tf, edge_at(h.unwrap().stamp_ns, &child), *now));
                continue;
            }
            Input::Image => {
                images += 1;
                if images == 5 {
                    // between the TF at this image's stamp and the image
                    let far = header_stamp(data) + 1_000_000_000_000;
                    fed.push((Input::Tf, edge_at(far, "imu_link"), *now));
                }
            }
            _ => {}
        }
        fed.push((*input, data.clone(), *now));
    }
    let (placed, mut world) = world_fed(&fed);
    let notes = world.take_notes();
    assert_eq!(world.counts.time_jumps, 0, "{notes:?}");
    assert_eq!(placed.len(), 10, "{:?}", world.counts.skipped);
    assert_eq!(
        world
            .counts
            .skipped
            .count("a header stamp far ahead of its topic's others (held until another agrees)"),
        1,
        "{:?}",
        world.counts.skipped
    );
}

fn header_stamp(data: &[u8]) -> u64 {
    stepp::data::messages::header(&mut CdrReader::new(data, "msg").unwrap())
        .unwrap()
        .stamp_ns
}

/// A driver restarted with other intrinsics: the newest CameraInfo is the colour camera's,
/// as for depth; each frame carries the camera it was taken with.
#[test]
fn the_newest_camera_info_is_the_colour_cameras() {
    use stepp::data::messages::CameraInfo;
    use stepp::robot::world::Input;
    let mut msgs = walk_messages(&ten_frame_walk("newest_info.mcap"));
    let mut infos = 0;
    for m in msgs.iter_mut().filter(|m| m.0 == Input::CameraInfo) {
        infos += 1;
        if infos > 5 {
            let mut info = CameraInfo::decode(&mut CdrReader::new(&m.1, "info").unwrap()).unwrap();
            info.k[0] *= 2.0;
            info.k[4] *= 2.0;
            m.1 = info.encode();
        }
    }
    let (placed, world) = world_fed(&msgs);
    assert_eq!(placed.len(), 10, "{:?}", world.counts.skipped);
    let fx: Vec<f64> = placed
        .iter()
        .map(|p| p.frame.camera.as_ref().unwrap().fx)
        .collect();
    assert_eq!(fx[9], 2.0 * fx[0], "{fx:?}");
    assert_eq!(world.camera.as_ref().unwrap().fx, fx[9]);
}

/// Every size, count and matrix of a CameraInfo is checked where it is decoded: a side of
/// 0 or past 16384 pixels (70000x70000 wrapped `width * height` in u32), a non-finite
/// principal point or P, too many distortion coefficients are refused naming what is
/// wrong, and the World keeps waiting for a good one. The future path's footprint of an
/// unchecked huge camera neither wraps nor allocates its whole image.
#[test]
fn camera_info_is_checked_where_it_is_decoded() {
    use stepp::data::messages::CameraInfo;
    use stepp::robot::world::Input;
    let msgs = walk_messages(&ten_frame_walk("bad_info.mcap"));
    let good = msgs
        .iter()
        .find(|m| m.0 == Input::CameraInfo)
        .unwrap()
        .1
        .clone();
    let info = CameraInfo::decode(&mut CdrReader::new(&good, "info").unwrap()).unwrap();
    type Edit = fn(&mut CameraInfo);
    let cases: [(&str, Edit); 6] = [
        ("width 70000", |i| (i.width, i.height) = (70000, 70000)),
        ("width 0", |i| i.width = 0),
        ("height 0", |i| i.height = 0),
        ("camera matrix K", |i| i.k[2] = f64::NAN),
        ("projection matrix P", |i| i.p[3] = f64::INFINITY),
        ("distortion coefficients", |i| i.d = vec![0.0; 20]),
    ];
    for (want, edit) in cases {
        let mut bad = info.clone();
        edit(&mut bad);
        let e = Camera::from_info(&bad).unwrap_err().to_string();
        assert!(e.contains(want), "{want}: {e}");
        // a bad first CameraInfo: refused and counted; the next good one is the camera
        let mut fed = msgs.clone();
        let first = fed.iter().position(|m| m.0 == Input::CameraInfo).unwrap();
        fed.insert(first, (Input::CameraInfo, bad.encode(), fed[first].2));
        let (placed, world) = world_fed(&fed);
        assert_eq!(placed.len(), 10, "{want}: {:?}", world.counts.skipped);
        assert_eq!(world.counts.bad_messages[&Input::CameraInfo].0, 1, "{want}");
    }
    let huge = Camera {
        width: 70000,
        height: 70000,
        ..camera()
    };
    let path = stepp::data::path::PathConfig {
        camera_height: 1.0,
        footprint: 0.5,
        ..Default::default()
    };
    let pose = camera_pose(1.0, 0.3, 0.0);
    let ahead = |t: u64| {
        Some(Rigid {
            translation: pose.translation + DVec3::new(t as f64 * 1e-9, 0.0, 0.0),
            ..pose
        })
    };
    let future: Vec<u64> = (1..=20).map(|i| i * 200_000_000).collect();
    let p = stepp::data::path::frame_path(&huge, &ahead, 0, &future, &path).unwrap();
    assert!(!p.pixels.is_empty());
    assert!(p.pixels.iter().all(|&[u, v]| u < 70000 && v < 70000));
}

/// A NaN depth (a 32FC1 camera's no-return) never reaches the cloud, which is published
/// `is_dense`: the filters keep what passes them, and NaN passes none. A camera of no
/// pixels scales by 1, not by infinity.
#[test]
fn nan_depth_never_reaches_the_cloud() {
    let cam = camera();
    let pose = camera_pose(1.6, 0.5, 0.0);
    let base = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::new(0.5, -0.2, 0.0),
    };
    let mut depth = ground_depth(&cam, &pose, 80, 60);
    let mut planted = 0;
    for (i, z) in depth.metres.iter_mut().enumerate() {
        if *z > 0.0 && i % 7 == 0 {
            *z = f32::NAN;
            planted += 1;
        }
    }
    assert!(planted > 100);
    let cost = stepp::engine::CostFrame {
        width: 160,
        height: 120,
        cost: vec![0.5; 160 * 120],
        model: 0,
    };
    let cfg = CloudConfig::default();
    let pts = depth_points(&depth, &cam, &cost, &pose, &base, &cfg, 0).unwrap();
    assert!(!pts.is_empty());
    assert!(
        pts.iter().all(|p| p.p.is_finite()),
        "{} of {} points are not finite",
        pts.iter().filter(|p| !p.p.is_finite()).count(),
        pts.len()
    );
    let none = Camera {
        width: 0,
        ..camera()
    };
    let s = scale_camera(&none, 80, 60);
    assert!(s.fx.is_finite() && s.cx.is_finite(), "{s:?}");
}

/// A synthetic walk on flat ground with a front and a backward-looking camera (`rear`),
/// opened as two walks (each camera's images, CameraInfo beside them, extrinsic from TF).
fn two_camera_walk(name: &str, cfg: &SynthConfig) -> (PathBuf, Walk, Walk) {
    let bag = scratch(name);
    synth::write_walk(&bag, cfg, |_| {}).unwrap();
    let open = |image: &str| {
        let o = WalkOptions {
            image_topic: Some(image.into()),
            ..Default::default()
        };
        Walk::open(&bag, &o).unwrap()
    };
    let (front, rear) = (open(synth::IMAGE_TOPIC), open(synth::REAR_IMAGE_TOPIC));
    (bag, front, rear)
}

fn two_cameras<'a>(front: &'a Walk, rear: &'a Walk) -> Vec<runner::RunCamera<'a>> {
    let depth = |t: &str| stepp::robot::source::DepthOptions {
        topic: Some(t.into()),
        ..Default::default()
    };
    vec![
        runner::RunCamera {
            name: "front".into(),
            walk: front,
            depth: depth(synth::DEPTH_TOPIC),
        },
        runner::RunCamera {
            name: "rear".into(),
            walk: rear,
            depth: depth(synth::REAR_DEPTH_TOPIC),
        },
    ]
}

/// Two cameras through one pipeline: each camera's cost and cloud on its own topics (no
/// single-camera topic left), each cloud on the ground on its own side of the robot (in
/// the base's frame at the cloud's stamp: ahead for the front camera, behind for the
/// rear), and one costmap per frame holding both sides: cells only the rear camera saw
/// (behind the walk's start, where the front camera never looked) beside the front's.
#[test]
fn two_cameras_write_their_own_clouds_and_one_fused_costmap() {
    let Some(gpu) = gpu() else { return };
    let cfg = SynthConfig {
        frames: 5,
        width: 64,
        height: 48,
        flat: true,
        rear: true,
        ..Default::default()
    };
    let (bag, front, rear) = two_camera_walk("two.mcap", &cfg);
    assert_eq!(rear.image_frame, synth::REAR_FRAME);
    let pipeline = Arc::new(tiny_pipeline(gpu, front.camera.clone()));
    let out = scratch("two-run.mcap");
    let opts = RunOptions {
        copy_input: false,
        ..Default::default()
    };
    let cams = two_cameras(&front, &rear);
    let s = runner::run_cameras(&bag, &out, pipeline, &cams, &opts, |_, _| {}).unwrap();
    assert_eq!(s.processed, 10);
    let per: Vec<(String, usize)> = s
        .cameras
        .iter()
        .map(|c| (c.name.clone(), c.processed))
        .collect();
    assert_eq!(per, [("front".to_string(), 5), ("rear".to_string(), 5)]);
    let mut topics = std::collections::BTreeMap::<String, usize>::new();
    let (mut behind_start, mut both) = (0, 0);
    for m in Bag::open(&out).unwrap().messages().unwrap() {
        let m = m.unwrap();
        *topics.entry(m.topic().to_string()).or_default() += 1;
        let side = match m.topic() {
            "/stepp/front/cloud" => 1.0,
            "/stepp/rear/cloud" => -1.0,
            runner::COSTMAP_TOPIC => {
                let (g, _) = stepp::robot::costmap::Grid::decode(&m.data, "costmap").unwrap();
                let (mut back, mut ahead) = (false, false);
                for j in 0..g.height {
                    for i in 0..g.width {
                        if g.data[(j * g.width + i) as usize] >= 0 {
                            let (x, _) = g.centre(i, j);
                            back |= x < -1.0;
                            ahead |= x > 2.0;
                        }
                    }
                }
                behind_start += back as usize;
                both += (back && ahead) as usize;
                continue;
            }
            _ => continue,
        };
        let base = front.trajectory.at(m.log_time).unwrap().inverse();
        let pts = decode_pointcloud2(&m.data).unwrap();
        assert!(!pts.is_empty(), "{} at {}", m.topic(), m.log_time);
        for p in &pts {
            let q = base.apply(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            assert!(
                q.z.abs() < 0.1 && q.x * side > 1.0,
                "{}: point {q} (base frame) must lie on the ground on its camera's side",
                m.topic()
            );
        }
    }
    for t in [
        "/stepp/front/cost",
        "/stepp/rear/cost",
        "/stepp/front/cloud",
        "/stepp/rear/cloud",
    ] {
        assert_eq!(topics.get(t), Some(&5), "{t}: {topics:?}");
    }
    assert_eq!(topics.get(runner::COSTMAP_TOPIC), Some(&10), "{topics:?}");
    assert!(!topics.contains_key(runner::COST_TOPIC) && !topics.contains_key(runner::CLOUD_TOPIC));
    // every costmap after the rear camera's first frame holds its cells, beside the front's
    assert!(behind_start >= 9 && both >= 9, "{behind_start} {both}");
}

/// `--realtime` with two cameras published faster than the engine serves them (50 Hz
/// each, both at every stamp): the newest frame of each camera in turn, so their shares
/// stay within 20% of each other however fast the machine (a queue of one shared by both
/// would hand the engine whichever camera's frame came last).
#[test]
fn two_cameras_in_realtime_share_the_engine() {
    let Some(gpu) = gpu() else { return };
    let cfg = SynthConfig {
        frames: 60,
        width: 64,
        height: 48,
        rate: 50.0,
        flat: true,
        rear: true,
        ..Default::default()
    };
    let (bag, front, rear) = two_camera_walk("two-rt.mcap", &cfg);
    let pipeline = Arc::new(tiny_pipeline(gpu, front.camera.clone()));
    let out = scratch("two-rt-run.mcap");
    let opts = RunOptions {
        copy_input: false,
        realtime: true,
        ..Default::default()
    };
    let cams = two_cameras(&front, &rear);
    let s = runner::run_cameras(&bag, &out, pipeline, &cams, &opts, |_, _| {}).unwrap();
    let (a, b) = (s.cameras[0].processed as f64, s.cameras[1].processed as f64);
    assert!(a > 0.0 && b > 0.0, "{:?}", s.cameras);
    assert!(
        (a - b).abs() <= 0.2 * (a + b) / 2.0 + 1.0,
        "{:?}",
        s.cameras
    );
    for c in &s.cameras {
        assert_eq!(
            c.processed + c.dropped,
            60,
            "every frame served or dropped: {c:?}"
        );
    }
}

/// Frames due together (both cameras' newest, waiting while the engine was busy: a test
/// hook holds each engine call 40 ms while both cameras publish at 50 Hz) go to the engine
/// in one call, batched through the backbone where the engine batches (forced on here:
/// lavapipe measures no gain, so by itself it would serve them in turn). Each camera's
/// cost images are those it gets from the engine one frame at a time. Where the engine
/// does not batch, the frames are served one by one, the first not kept waiting for the
/// others.
#[test]
fn frames_due_together_go_to_the_engine_in_one_call() {
    let Some(gpu) = gpu() else { return };
    let cfg = SynthConfig {
        frames: 24,
        width: 64,
        height: 48,
        rate: 50.0,
        flat: true,
        rear: true,
        ..Default::default()
    };
    let (bag, front, rear) = two_camera_walk("due.mcap", &cfg);
    let cams = two_cameras(&front, &rear);
    let pipeline = |batch: Option<bool>| {
        Arc::new(tiny_pipeline_batching(
            gpu.clone(),
            front.camera.clone(),
            batch,
        ))
    };
    let run = |batch: Option<bool>, realtime: bool, name: &str| {
        let opts = RunOptions {
            copy_input: false,
            realtime,
            keep_costs: true,
            ..Default::default()
        };
        let out = scratch(name);
        runner::run_cameras(&bag, &out, pipeline(batch), &cams, &opts, |_, _| {}).unwrap()
    };
    // every frame, one at a time: each camera's cost images by stamp
    let alone = run(Some(false), false, "due-alone.mcap");
    assert_eq!(alone.processed, 48);
    assert_eq!(alone.due_together, 0);
    let slow = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let s = slow.clone();
    stepp::robot::supervise::set_test_hook("engine", move || {
        if s.load(std::sync::atomic::Ordering::Relaxed) {
            std::thread::sleep(std::time::Duration::from_millis(40));
        }
    });
    let batched = run(Some(true), true, "due-batched.mcap");
    let in_turn = run(Some(false), true, "due-in-turn.mcap");
    slow.store(false, std::sync::atomic::Ordering::Relaxed);
    assert!(
        batched.due_together >= batched.processed / 2,
        "{} of {} frames in calls of two",
        batched.due_together,
        batched.processed
    );
    assert_eq!(
        in_turn.due_together, 0,
        "the engine does not batch: one frame a call"
    );
    for c in &batched.cameras {
        assert!(c.processed > 0, "{:?}", batched.cameras);
    }
    // a batched frame's cost is one of the two cameras' own at its stamp
    for (stamp, cost) in &batched.costs {
        let theirs: Vec<&stepp::engine::CostFrame> = alone
            .costs
            .iter()
            .filter(|(t, _)| t == stamp)
            .map(|(_, c)| c)
            .collect();
        assert_eq!(theirs.len(), 2, "both cameras at {stamp}");
        let diff = |a: &stepp::engine::CostFrame| {
            a.cost
                .iter()
                .zip(&cost.cost)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        let best = theirs.iter().map(|c| diff(c)).fold(f32::INFINITY, f32::min);
        // batched and single images run the same kernels on the same rows (f32)
        assert!(
            best <= 1e-5,
            "cost at {stamp} differs by {best} from either camera's own"
        );
    }
}
