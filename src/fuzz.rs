//! An in-process mutation fuzzer for every reader a user can point stepp at (stable Rust:
//! no nightly toolchain, no libFuzzer). Each target has seed inputs made here (small, so a
//! campaign runs ~10^4-10^5 executions a second) and a function that reads bytes the way the
//! CLI does. Inputs are mutated by truncation, bit flips, planted huge lengths, duplicated
//! slices, header damage and splicing. A reader may return any error; it may not panic,
//! abort, allocate without bound or hang. `stepp fuzz` runs each target in a child process
//! under an address-space cap (RLIMIT_AS), so an unbounded allocation is a failure, not a
//! slow machine; input `i` of a campaign is a pure function of (seed, target, i), so every
//! failure can be written out again with `stepp fuzz --replay`.

use std::io::Write;
use std::path::Path;

use crate::autoencoder::Autoencoder;
use crate::data::bag::Bag;
use crate::data::cdr::CdrReader;
use crate::data::frames::{decode_depth, decode_rgb};
use crate::data::messages::{
    CameraInfo, CompressedImage, Header, Image, Odometry, Pose, PoseStamped, TfMessage,
    TransformStamped,
};
use crate::data::synth::{SynthConfig, walk_bytes};
use crate::error::Result;
use crate::features::VitWeights;
use crate::features::preprocess::RgbImage;
use crate::weights::TensorMap;
use crate::weights::seeded::{Rng, fnv1a64};

/// One reader under test.
pub struct Target {
    pub name: &'static str,
    pub what: &'static str,
    pub seeds: fn() -> Vec<Vec<u8>>,
    pub run: fn(&[u8]) -> Result<()>,
}

/// Every reader a user's file reaches, by the name `stepp fuzz --targets` takes.
pub fn targets() -> Vec<Target> {
    vec![
        Target {
            name: "pth",
            what: "PyTorch .pth checkpoints (zip + pickle): DINOv2 and the authors' autoencoders",
            seeds: pth_seeds,
            run: run_checkpoint,
        },
        Target {
            name: "pickle",
            what: "the .pth pickle alone (inside a valid zip, so mutations reach the stack machine)",
            seeds: || {
                pth_seeds()
                    .iter()
                    .filter_map(|z| {
                        let mut a = zip::ZipArchive::new(std::io::Cursor::new(z)).ok()?;
                        let mut e = a.by_name("archive/data.pkl").ok()?;
                        let mut v = vec![];
                        std::io::Read::read_to_end(&mut e, &mut v).ok()?;
                        Some(v)
                    })
                    .collect()
            },
            run: |b| {
                let z = zip_with_pickle(b);
                run_checkpoint(&z)
            },
        },
        Target {
            name: "safetensors",
            what: "safetensors: Hugging Face DINOv2 layout and the stepp autoencoder checkpoint",
            seeds: safetensors_seeds,
            run: run_checkpoint,
        },
        Target {
            name: "npy",
            what: ".npy arrays (stepp score --features)",
            seeds: npy_seeds,
            run: |b| crate::npy::parse_f32(Path::new("fuzz.npy"), b).map(|_| ()),
        },
        Target {
            name: "mcap",
            what: "MCAP bags (chunked, unchunked, zstd, lz4), every message decoded",
            seeds: mcap_seeds,
            run: run_mcap,
        },
        Target {
            name: "cdr",
            what: "CDR messages: Image, CompressedImage, CameraInfo, Odometry, PoseStamped, TFMessage, depth, PointCloud2",
            seeds: cdr_seeds,
            run: run_cdr,
        },
        Target {
            name: "image",
            what: "PNG and JPEG images (camera frames, label masks)",
            seeds: image_seeds,
            run: |b| {
                RgbImage::decode(b).map_err(crate::Error::Input)?;
                Ok(())
            },
        },
        Target {
            name: "dataset",
            what: "dataset folders (stepp train --dataset, extract resuming): meta.json, rows.jsonl, features.f32",
            seeds: dataset_seeds,
            run: run_dataset,
        },
        Target {
            name: "tum",
            what: "TUM trajectories (trajectory.txt of an image folder)",
            seeds: || {
                vec![
                    b"# t x y z qx qy qz qw\n1712345678.0 0 0 0 0 0 0 1\n1712345678.1 0.1 0 0 0 0 0.0499792 0.9987503\n".to_vec(),
                    b"1.5 1e3 -2 3 0.5 0.5 0.5 0.5\n".to_vec(),
                ]
            },
            run: |b| {
                let text = String::from_utf8_lossy(b);
                crate::data::walk::parse_tum(Path::new("trajectory.txt"), &text).map(|_| ())
            },
        },
        Target {
            name: "config",
            what: "TOML run config (stepp run --config)",
            seeds: || {
                vec![
                    b"tolerance_ms = 50.0\n[cloud]\nmin_range = 2.0\nmax_range = 5.0\nmax_height = 0.5\nvoxel = 0.1\nvoxel_cost = \"latest\"\ndecay_s = 8.0\nclearing_distance = 10.0\n".to_vec(),
                    b"[cloud]\nvoxel_cost = \"max\"\n".to_vec(),
                ]
            },
            run: |b| {
                let text = String::from_utf8_lossy(b);
                crate::robot::pipeline::RunConfig::parse(Path::new("config.toml"), &text)
                    .map(|_| ())
            },
        },
        Target {
            name: "stream",
            what: "message sequences through World and the pipeline's terrain and adaptation: CameraInfo, TF, odometry, images and depth with random stamps and sizes",
            seeds: stream_seeds,
            run: run_stream,
        },
    ]
}

fn run_checkpoint(b: &[u8]) -> Result<()> {
    let path = Path::new("fuzz-checkpoint");
    let map = TensorMap::parse(path, b)?;
    // Both consumers of a checkpoint, as `--weights` and `--model` use it.
    let _ = VitWeights::from_tensors(&map, None);
    // an autoencoder that loads must also run (a zero-width layer once loaded, then
    // divided by zero in the host head)
    if let Ok(ae) = Autoencoder::parse(path, b)
        && ae.layers.iter().all(|l| l.weight.len() <= 1 << 16)
    {
        let zero = vec![0.0; ae.input_dim()];
        let _ = ae.reconstruction_error_cpu(&zero, 1);
        let _ = crate::autoencoder::native::NativeAutoencoder::with_threads(&ae, 1);
    }
    Ok(())
}

/// The three files of a dataset folder, in one input: separated by `DATASET_SEP`.
const DATASET_SEP: &[u8] = b"\n\0--stepp-dataset-file--\0\n";

/// The folder the dataset target writes its three files into (one per process; removed
/// when the campaign ends).
fn dataset_dir() -> std::path::PathBuf {
    std::env::temp_dir().join(format!("stepp-fuzz-dataset-{}", std::process::id()))
}

fn run_dataset(b: &[u8]) -> Result<()> {
    thread_local! {
        static DIR: std::path::PathBuf = {
            let d = dataset_dir();
            let _ = std::fs::create_dir_all(&d);
            d
        };
    }
    let mut parts = vec![];
    let mut rest = b;
    while let Some(i) = rest
        .windows(DATASET_SEP.len())
        .position(|w| w == DATASET_SEP)
    {
        parts.push(&rest[..i]);
        rest = &rest[i + DATASET_SEP.len()..];
    }
    parts.push(rest);
    DIR.with(|dir| {
        for (name, part) in ["meta.json", "rows.jsonl", "features.f32"]
            .iter()
            .zip(&parts)
        {
            std::fs::write(dir.join(name), part)
                .map_err(|e| crate::Error::io(dir.join(name), e))?;
        }
        for name in ["meta.json", "rows.jsonl", "features.f32"]
            .iter()
            .skip(parts.len())
        {
            let _ = std::fs::remove_file(dir.join(name));
        }
        crate::training::dataset::Dataset::open(dir).map(|_| ())
    })
}

fn dataset_seeds() -> Vec<Vec<u8>> {
    let meta = br#"{"format": "stepp-dataset-v1", "dim": 4, "extractor": {"size": 56}, "rows": 2, "frames_done": {"walk.mcap": [10, 20]}}"#;
    let rows = b"{\"bag\":\"walk.mcap\",\"stamp_ns\":10,\"segment\":1,\"segment_pixels\":9,\"path_pixels\":3}\n{\"bag\":\"walk.mcap\",\"stamp_ns\":20,\"segment\":4,\"segment_pixels\":7,\"path_pixels\":2}\n";
    let features: Vec<u8> = (0..8)
        .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
        .collect();
    vec![[&meta[..], DATASET_SEP, rows, DATASET_SEP, &features].concat()]
}

fn run_mcap(b: &[u8]) -> Result<()> {
    let bag = Bag::from_bytes(Path::new("fuzz.mcap"), b.to_vec())?;
    bag.topics()?;
    for m in bag.messages()? {
        let m = m?;
        let what = m.describe();
        let _ = decode_by_schema(m.schema(), &m.data, &what);
    }
    Ok(())
}

/// The CDR target's first byte picks the message type (so one target covers all of them).
fn run_cdr(b: &[u8]) -> Result<()> {
    let Some((&kind, data)) = b.split_first() else {
        return Ok(());
    };
    let schema = CDR_KINDS[kind as usize % CDR_KINDS.len()];
    decode_by_schema(schema, data, "fuzz message")
}

const CDR_KINDS: [&str; 8] = [
    Image::SCHEMA,
    CompressedImage::SCHEMA,
    CameraInfo::SCHEMA,
    Odometry::SCHEMA,
    PoseStamped::SCHEMA,
    TfMessage::SCHEMA,
    "depth",
    "sensor_msgs/msg/PointCloud2",
];

fn decode_by_schema(schema: &str, data: &[u8], what: &str) -> Result<()> {
    match schema {
        Image::SCHEMA | CompressedImage::SCHEMA => {
            let _ = decode_rgb(schema, data, what);
            if schema == Image::SCHEMA {
                let _ = decode_depth(data, what);
            }
            Ok(())
        }
        "depth" => decode_depth(data, what).map(|_| ()),
        CameraInfo::SCHEMA => CameraInfo::decode(&mut CdrReader::new(data, what)?).map(|_| ()),
        Odometry::SCHEMA => Odometry::decode(&mut CdrReader::new(data, what)?).map(|_| ()),
        PoseStamped::SCHEMA => PoseStamped::decode(&mut CdrReader::new(data, what)?).map(|_| ()),
        TfMessage::SCHEMA => TfMessage::decode(&mut CdrReader::new(data, what)?).map(|_| ()),
        "sensor_msgs/msg/PointCloud2" => crate::robot::cloud::decode_pointcloud2(data).map(|_| ()),
        _ => Ok(()),
    }
}

// ---- the stateful target ----------------------------------------------------------------

/// One step of a `stream` input: 16 bytes, read as
/// `[kind, flags, w lo, w hi, h lo, h hi, dt (i32 ms, 4 bytes), value (f32, 4 bytes), a, b]`.
/// `kind` picks the input (7: the rest of the step as a raw message on input `flags`), `dt`
/// moves the stamp cursor (back too), `value` lands in a focal length, a depth, a pose.
const STEP: usize = 16;
/// Steps an input is read to at most (an execution stays well under a millisecond).
const MAX_STEPS: usize = 48;
const STREAM_FRAMES: [&str; 4] = ["camera", "depth_cam", "base_link", "/camera"];

/// A message sequence through `World` as the node feeds it (a receive, then placing, per
/// message, the caller's clock moving on), and every placed frame through the pipeline
/// after the engine (a cost image made from the frame's own pixels; `Terrain`'s cloud and
/// costmap, the frame's messages encoded) and online adaptation (its superpixels made up,
/// a model handed over every other frame).
fn run_stream(b: &[u8]) -> Result<()> {
    use crate::robot::world::{World, WorldOptions};
    let mut world = World::new(WorldOptions {
        image_topic: "/camera/image_raw".into(),
        depth_topic: "/camera/depth".into(),
        camera_info_topic: "/camera/camera_info".into(),
        odom_topic: "/odom".into(),
        image_schema: Image::SCHEMA,
        odom_schema: Odometry::SCHEMA,
        intrinsics: None,
        depth_camera_info_topic: "/camera/depth/camera_info".into(),
        depth_intrinsics: None,
        extrinsic: None,
        tolerance_ns: 50_000_000,
        wait_ns: 200_000_000,
    });
    // a 2 m costmap window (the default 20 m one is 40,000 cells to fill and encode for
    // every frame; the grid's code is the same at any size)
    let terrain = crate::robot::pipeline::Terrain::new(crate::robot::pipeline::RunConfig {
        costmap: crate::robot::costmap::CostmapConfig {
            resolution: 0.1,
            size_m: 2.0,
        },
        ..Default::default()
    });
    let adapt = crate::robot::adapt::Adaptation::new(
        crate::robot::adapt::AdaptConfig {
            path: crate::data::path::PathConfig {
                horizon: crate::data::path::Horizon::Frames(2),
                camera_height: 1.0,
                ..Default::default()
            },
            frame_stride: 1,
            batch: 2,
            min_rows: 1,
            pace: crate::robot::adapt::Pace::Frames {
                steps: 1,
                update_frames: 2,
            },
            replay: crate::training::online::ReplayConfig {
                capacity: 64,
                holdout_frames: 1,
                ..Default::default()
            },
            ..Default::default()
        },
        stream_camera(),
        &Autoencoder::seeded(&[4, 3, 4]),
        false,
        serde_json::json!({}),
    )?;
    let (mut cursor, mut now) = (1_700_000_000_000_000_000u64, 1_000_000_000u64);
    for step in b.chunks_exact(STEP).take(MAX_STEPS) {
        let dt = i32::from_le_bytes(step[6..10].try_into().expect("4 bytes")) as i64;
        cursor = cursor.saturating_add_signed(dt.saturating_mul(1_000_000));
        now += 10_000_000 + u64::from(step[15]) * 1_000_000;
        let (input, msg) = stream_message(step, cursor);
        let _ = world.receive(input, &msg, now);
        for p in world.place(now) {
            stream_frame(&terrain, &adapt, p)?;
        }
    }
    for p in world.finish() {
        stream_frame(&terrain, &adapt, p)?;
    }
    let _ = adapt.current_model();
    // a sequence with a message the World refused counts as refused (its error named)
    match world.counts.bad_messages.values().next() {
        Some((_, e)) => Err(crate::Error::Input(e.clone())),
        None => Ok(()),
    }
}

/// The camera the adaptation starts with (frames bring their own).
fn stream_camera() -> crate::data::geometry::Camera {
    crate::data::geometry::Camera {
        width: 16,
        height: 12,
        fx: 20.0,
        fy: 20.0,
        cx: 8.0,
        cy: 6.0,
        model: crate::data::geometry::Distortion::None,
        d: vec![],
    }
}

/// One placed frame after the engine: a cost image from its pixels (NaN where the red
/// channel is 255), its cloud, costmap and messages, and adaptation's share of it.
fn stream_frame(
    terrain: &crate::robot::pipeline::Terrain,
    adapt: &crate::robot::adapt::Adaptation,
    p: crate::robot::world::Placed,
) -> Result<()> {
    let f = &p.frame;
    let cost = crate::engine::CostFrame {
        width: f.rgb.width,
        height: f.rgb.height,
        cost: f
            .rgb
            .data
            .chunks_exact(3)
            .map(|px| match px[0] {
                255 => f32::NAN,
                r => r as f32 / 254.0,
            })
            .collect(),
        model: 0,
    };
    let camera = f.camera.clone().unwrap_or_else(stream_camera);
    let (cost, cloud) = terrain.cloud(f, &camera, cost, true)?;
    let grid = terrain.costmap(f, &cloud);
    crate::robot::writer::FrameMessages::encode(
        &p.header,
        "odom",
        Some((&f.rgb, 0.5)),
        &cost,
        &cloud,
        &grid,
    )?;
    // four superpixels (quadrants of an 8x8 SLIC grid) with features from the cost
    let labels = (0..64u32).map(|i| (i / 32) * 2 + (i % 8) / 4).collect();
    let mean = cost
        .cost
        .iter()
        .copied()
        .find(|c| c.is_finite())
        .unwrap_or(0.5);
    let seg = crate::engine::SegmentFeatures {
        size: 8,
        labels,
        count: 4,
        dim: 4,
        means: (0..16).map(|i| mean + i as f32 * 0.01).collect(),
        cells: vec![1; 4],
    };
    if let Some(m) = adapt.take_handover() {
        adapt.installed(m, Ok(1));
    }
    adapt.observe_in(&camera, f.epoch, f.stamp_ns, &f.camera_pose, seg);
    Ok(())
}

/// The message one step makes, on its input.
fn stream_message(step: &[u8], stamp_ns: u64) -> (crate::robot::world::Input, Vec<u8>) {
    use crate::robot::world::{INPUTS, Input};
    let (kind, flags) = (step[0] % 8, step[1]);
    let w = u16::from_le_bytes([step[2], step[3]]);
    let h = u16::from_le_bytes([step[4], step[5]]);
    let v = f32::from_le_bytes(step[10..14].try_into().expect("4 bytes")) as f64;
    let (a, bb) = (step[14], step[15]);
    let header = Header {
        stamp_ns,
        frame_id: STREAM_FRAMES[(flags & 3) as usize].into(),
    };
    // images stay small (an execution must be quick); camera models may be any size
    let (iw, ih) = (u32::from(w % 24), u32::from(h % 24));
    let pose = |x: f64| Pose {
        position: [x, 0.0, 0.0],
        orientation: match flags & 8 {
            0 => [0.0, 0.0, 0.0, 1.0],
            _ => [v, 0.0, 0.0, 1.0],
        },
    };
    let walked = (stamp_ns % 100_000_000_000) as f64 * 1e-9 * 0.5;
    match kind {
        0 => {
            let (enc, bpp) =
                [("rgb8", 3), ("bgr8", 3), ("mono8", 1), ("rgba8", 4)][((flags >> 2) & 3) as usize];
            let step = iw * bpp + u32::from(a % 3);
            let data = (0..step * ih)
                .map(|i| (i as u8).wrapping_mul(bb | 1))
                .collect();
            let m = Image {
                header,
                height: ih,
                width: iw,
                encoding: enc.into(),
                is_bigendian: false,
                step,
                data,
            };
            (Input::Image, m.encode())
        }
        1 => {
            let (enc, bpp) = [("32FC1", 4), ("16UC1", 2)][((flags >> 2) & 1) as usize];
            let mut data = vec![];
            for i in 0..iw * ih {
                let z = if i % u32::from(a | 1) == 0 {
                    v as f32
                } else {
                    2.5
                };
                match bpp {
                    4 => data.extend_from_slice(&z.to_le_bytes()),
                    _ => data.extend_from_slice(&((z * 1000.0) as u16).to_le_bytes()),
                }
            }
            let m = Image {
                header,
                height: ih,
                width: iw,
                encoding: enc.into(),
                is_bigendian: false,
                step: iw * bpp,
                data,
            };
            (Input::Depth, m.encode())
        }
        2 | 3 => {
            // a side may be any u16, or a thousand times one (past any camera)
            let scale = if flags & 0x40 != 0 { 1000 } else { 1 };
            let (cw, ch) = (u32::from(w % 2048) * scale, u32::from(h % 2048) * scale);
            let f = if flags & 0x10 != 0 {
                v
            } else {
                20.0 + v.abs() % 100.0
            };
            let (cx, cy) = (cw as f64 / 2.0, ch as f64 / 2.0);
            // the projection of K, with a baseline term from the bytes
            let mut p = [0.0; 12];
            (p[0], p[2], p[5], p[6], p[10], p[11]) = (f, cx, f, cy, 1.0, v * (bb % 2) as f64);
            let m = CameraInfo {
                header,
                height: ch,
                width: cw,
                distortion_model: ["plumb_bob", "", "rational_polynomial", "equidistant"]
                    [((flags >> 2) & 3) as usize]
                    .into(),
                d: vec![v * 1e-3; (a % 16) as usize],
                k: [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p,
            };
            let input = [Input::CameraInfo, Input::DepthInfo][(kind - 2) as usize];
            (input, m.encode())
        }
        4 => {
            let m = Odometry {
                header: Header {
                    frame_id: "odom".into(),
                    ..header
                },
                child_frame_id: ["base_link", "camera"][(flags >> 7) as usize].into(),
                pose: pose(walked),
            };
            (Input::Odometry, m.encode())
        }
        5 | 6 => {
            // base_link -> camera (optical: z forward along x), camera -> depth_cam, or
            // odom -> base_link, one or two of them
            let optical = [-0.5, 0.5, -0.5, 0.5];
            let edges = [
                ("base_link", "camera", [0.0, 0.0, 1.0], optical),
                (
                    "camera",
                    "depth_cam",
                    [0.05, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ),
                (
                    "odom",
                    "base_link",
                    [walked, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ),
            ];
            let transforms = (0..1 + (a % 2) as usize)
                .map(|i| {
                    let (parent, child, position, orientation) =
                        edges[(bb as usize + i) % edges.len()];
                    TransformStamped {
                        header: Header {
                            stamp_ns,
                            frame_id: parent.into(),
                        },
                        child_frame_id: child.into(),
                        transform: match flags & 0x20 {
                            0 => Pose {
                                position,
                                orientation,
                            },
                            _ => pose(v),
                        },
                    }
                })
                .collect();
            let input = [Input::Tf, Input::TfStatic][(kind - 5) as usize];
            (input, TfMessage { transforms }.encode())
        }
        _ => (INPUTS[flags as usize % INPUTS.len()], step[2..].to_vec()),
    }
}

/// A walk as the node would hear it: TF, CameraInfo (colour and depth), then odometry,
/// TF, image and depth every 100 ms; one seed aligned, one with a depth camera of its own,
/// one with its stamps jumping back halfway.
fn stream_seeds() -> Vec<Vec<u8>> {
    let op = |kind: u8, flags: u8, w: u16, h: u16, dt_ms: i32, v: f32, a: u8, b: u8| {
        let mut s = vec![kind, flags];
        s.extend_from_slice(&w.to_le_bytes());
        s.extend_from_slice(&h.to_le_bytes());
        s.extend_from_slice(&dt_ms.to_le_bytes());
        s.extend_from_slice(&v.to_le_bytes());
        s.extend([a, b]);
        s
    };
    let walk = |depth_flags: u8, jump: bool| {
        let mut s = vec![];
        s.extend(op(6, 0, 0, 0, 0, 0.0, 1, 0)); // static base_link -> camera, -> depth_cam
        s.extend(op(2, 0, 16, 12, 0, 20.0, 5, 0)); // CameraInfo 16x12
        s.extend(op(3, 1, 16, 12, 0, 20.0, 0, 0)); // depth CameraInfo
        for i in 0..9 {
            let back = if jump && i == 5 { -400 } else { 0 };
            s.extend(op(4, 0, 0, 0, 100 + back, 0.0, 0, 0)); // odometry
            s.extend(op(5, 0, 0, 0, 0, 0.0, 0, 2)); // TF odom -> base_link
            s.extend(op(0, 0, 16, 12, 0, 0.0, 0, 7)); // rgb8 16x12
            s.extend(op(1, depth_flags, 16, 12, 0, 3.0, 5, 0)); // depth
        }
        s
    };
    vec![walk(0, false), walk(1, false), walk(0, true)]
}

// ---- seeds ----------------------------------------------------------------------------

/// A tiny torch.save-style zip: `archive/data.pkl` (pickle protocol 2 of an OrderedDict of
/// float tensors), `archive/data/<i>`, `archive/byteorder`.
pub fn pth_bytes(tensors: &[(&str, &[usize], &[f32])]) -> Vec<u8> {
    let mut pkl = b"\x80\x02ccollections\nOrderedDict\nq\x00)Rq\x01(".to_vec();
    let int = |p: &mut Vec<u8>, v: usize| match i32::try_from(v) {
        Ok(v) => {
            p.push(b'J');
            p.extend_from_slice(&v.to_le_bytes());
        }
        Err(_) => {
            p.extend_from_slice(&[0x8a, 8]); // LONG1, 8 bytes
            p.extend_from_slice(&(v as u64).to_le_bytes());
        }
    };
    let text = |p: &mut Vec<u8>, s: &str| {
        p.push(b'X');
        p.extend_from_slice(&(s.len() as u32).to_le_bytes());
        p.extend_from_slice(s.as_bytes());
    };
    for (i, (name, shape, data)) in tensors.iter().enumerate() {
        text(&mut pkl, name);
        pkl.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        text(&mut pkl, "storage");
        pkl.extend_from_slice(b"ctorch\nFloatStorage\n");
        text(&mut pkl, &i.to_string());
        text(&mut pkl, "cpu");
        int(&mut pkl, data.len());
        pkl.extend_from_slice(b"tQ");
        int(&mut pkl, 0);
        pkl.push(b'(');
        for &d in *shape {
            int(&mut pkl, d);
        }
        pkl.extend_from_slice(b"t(");
        let mut stride = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            stride[d] = stride[d + 1] * shape[d + 1];
        }
        for s in stride {
            int(&mut pkl, s);
        }
        pkl.extend_from_slice(b"t\x89ccollections\nOrderedDict\n)RtR");
    }
    pkl.extend_from_slice(b"u.");
    let storages: Vec<&[u8]> = tensors
        .iter()
        .map(|(_, _, data)| bytemuck::cast_slice(data))
        .collect();
    torch_zip(&pkl, &storages)
}

/// The zip torch.save writes: `archive/data.pkl`, `archive/byteorder`, `archive/data/<i>`.
fn torch_zip(pickle: &[u8], storages: &[&[u8]]) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut put = |name: &str, bytes: &[u8]| {
        z.start_file(name, opts).expect("in-memory zip");
        z.write_all(bytes).expect("in-memory zip");
    };
    put("archive/data.pkl", pickle);
    put("archive/byteorder", b"little");
    for (i, data) in storages.iter().enumerate() {
        put(&format!("archive/data/{i}"), data);
    }
    z.finish().expect("in-memory zip").into_inner()
}

/// A torch zip around `pickle`, with storages '0'..'3' of 64 floats each.
pub fn zip_with_pickle(pickle: &[u8]) -> Vec<u8> {
    let storage = [0x3fu8; 256];
    torch_zip(pickle, &[&storage[..]; 4])
}

fn ramp(n: usize) -> Vec<f32> {
    (0..n).map(|i| (i as f32 * 0.37).sin()).collect()
}

/// A 6-4-6 autoencoder in the authors' layout, and a few DINOv2-named tensors.
fn pth_seeds() -> Vec<Vec<u8>> {
    let (w0, b0, w2, b2) = (ramp(24), ramp(4), ramp(24), ramp(6));
    let (cls, pos) = (ramp(64), ramp(2 * 64));
    vec![
        pth_bytes(&[
            ("model.0.weight", &[4, 6], &w0),
            ("model.0.bias", &[4], &b0),
            ("model.2.weight", &[6, 4], &w2),
            ("model.2.bias", &[6], &b2),
        ]),
        pth_bytes(&[
            ("cls_token", &[1, 1, 64], &cls),
            ("pos_embed", &[1, 2, 64], &pos),
        ]),
    ]
}

fn safetensors_seeds() -> Vec<Vec<u8>> {
    use crate::weights::safetensors::serialize;
    let (w0, b0, w1, b1) = (ramp(24), ramp(4), ramp(24), ramp(6));
    let (cls, pos) = (ramp(64), ramp(2 * 64));
    let stats = r#"{"mean":0.1,"std":0.05,"p50":0.09,"p95":0.2,"count":12}"#.to_string();
    vec![
        serialize(
            &[
                ("layers.0.weight", &[4, 6], &w0),
                ("layers.0.bias", &[4], &b0),
                ("layers.1.weight", &[6, 4], &w1),
                ("layers.1.bias", &[6], &b1),
            ],
            &[
                ("format", crate::autoencoder::FORMAT.to_string()),
                ("error_stats", stats),
            ],
        ),
        serialize(
            &[
                ("embeddings.cls_token", &[1, 1, 64], &cls),
                ("embeddings.position_embeddings", &[1, 2, 64], &pos),
            ],
            &[],
        ),
    ]
}

fn npy_seeds() -> Vec<Vec<u8>> {
    let mut out = vec![];
    for (shape, descr, elem) in [
        ("(3, 4)", "<f4", 4usize),
        ("(5,)", "<f8", 8),
        ("()", "<f4", 4),
    ] {
        let n: usize = match shape {
            "(3, 4)" => 12,
            "(5,)" => 5,
            _ => 1,
        };
        let h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}\n");
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        b.extend(std::iter::repeat_n(0x3fu8, n * elem));
        out.push(b);
    }
    out
}

fn tiny_walk() -> SynthConfig {
    SynthConfig {
        frames: 2,
        width: 16,
        height: 16,
        ..Default::default()
    }
}

fn mcap_seeds() -> Vec<Vec<u8>> {
    let cfg = tiny_walk();
    let w = || mcap::WriteOptions::new();
    [
        w(),
        w().use_chunks(false),
        w().compression(Some(mcap::Compression::Lz4)),
        w().compression(None),
    ]
    .into_iter()
    .map(|o| walk_bytes(&cfg, o).expect("synthetic walk"))
    .collect()
}

fn cdr_seeds() -> Vec<Vec<u8>> {
    let header = Header {
        stamp_ns: 1_712_345_678_123_456_789,
        frame_id: "camera_optical".into(),
    };
    let pose = Pose {
        position: [1.0, 2.0, 0.5],
        orientation: [0.0, 0.0, 0.0499792, 0.9987503],
    };
    let image = |encoding: &str, bpp: u32, data: Vec<u8>| Image {
        header: header.clone(),
        height: 2,
        width: 3,
        encoding: encoding.into(),
        is_bigendian: false,
        step: 3 * bpp,
        data,
    };
    let png = crate::pictures::png_bytes(3, 2, &[90u8; 18]).expect("in-memory PNG");
    let msgs: Vec<(usize, Vec<u8>)> = vec![
        (0, image("rgb8", 3, (0..18).collect()).encode()),
        (0, image("mono8", 1, (0..6).collect()).encode()),
        (
            1,
            CompressedImage {
                header: header.clone(),
                format: "png".into(),
                data: png,
            }
            .encode(),
        ),
        (
            2,
            CameraInfo {
                header: header.clone(),
                height: 2,
                width: 3,
                distortion_model: "plumb_bob".into(),
                d: vec![0.1, -0.05, 0.0, 0.0, 0.0],
                k: [100.0, 0.0, 1.5, 0.0, 100.0, 1.0, 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [
                    100.0, 0.0, 1.5, 0.0, 0.0, 100.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
            }
            .encode(),
        ),
        (
            3,
            Odometry {
                header: header.clone(),
                child_frame_id: "base_link".into(),
                pose,
            }
            .encode(),
        ),
        (
            5,
            TfMessage {
                transforms: vec![
                    TransformStamped {
                        header: header.clone(),
                        child_frame_id: "base_link".into(),
                        transform: pose,
                    };
                    2
                ],
            }
            .encode(),
        ),
        (6, image("16UC1", 2, vec![0x10; 12]).encode()),
        (6, image("32FC1", 4, vec![0x3f; 24]).encode()),
        (
            7,
            crate::robot::cloud::pointcloud2(
                &[crate::robot::cloud::CostPoint {
                    p: glam::DVec3::new(1.0, 2.0, 0.0),
                    cost: 0.5,
                    stamp_ns: 0,
                }],
                header.stamp_ns,
                &header.frame_id,
            ),
        ),
    ];
    msgs.into_iter()
        .map(|(k, m)| {
            let mut b = vec![k as u8];
            b.extend(m);
            b
        })
        .collect()
}

fn image_seeds() -> Vec<Vec<u8>> {
    let rgb: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let mut jpeg = vec![];
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
        .encode(&rgb, 8, 6, image::ExtendedColorType::Rgb8)
        .expect("in-memory JPEG");
    vec![
        crate::pictures::png_bytes(8, 6, &rgb).expect("in-memory PNG"),
        jpeg,
    ]
}

// ---- mutation -------------------------------------------------------------------------

/// Lengths and counts that break readers which trust them.
const HUGE: [u64; 10] = [
    0xffff_ffff,
    0x7fff_ffff,
    0x8000_0000,
    0x4000_0000,
    0x0100_0000,
    0xffff,
    1 << 62,
    u64::MAX,
    1_000_000_000_000,
    0,
];

/// Input `i` of the campaign `seed` on `target`: a seed (or two spliced) with 1-4 mutations.
pub fn input(target: &str, seeds: &[Vec<u8>], seed: u64, i: u64) -> Vec<u8> {
    let mut r = Rng::new(seed ^ fnv1a64(target) ^ i.wrapping_mul(0x2545_f491_4f6c_dd1d));
    let mut b = seeds[r.below(seeds.len())].clone();
    if i == 0 {
        return b; // the seed itself must read
    }
    for _ in 0..1 + r.below(4) {
        mutate(&mut b, seeds, &mut r);
    }
    b
}

fn mutate(b: &mut Vec<u8>, seeds: &[Vec<u8>], r: &mut Rng) {
    let len = b.len();
    match r.below(9) {
        // truncation
        0 => b.truncate(r.below(len + 1)),
        // bit flips
        1 => {
            for _ in 0..1 + r.below(8) {
                if !b.is_empty() {
                    let at = r.below(b.len());
                    b[at] ^= 1 << r.below(8);
                }
            }
        }
        // a planted huge length, little or big endian, 2/4/8 bytes wide
        2 => {
            let v = HUGE[r.below(HUGE.len())];
            let width = [2usize, 4, 8][r.below(3)];
            let bytes = if r.below(2) == 0 {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            };
            let bytes = &bytes[..width];
            if len >= width {
                let at = r.below(len - width + 1);
                b[at..at + width].copy_from_slice(bytes);
            }
        }
        // a duplicated slice inserted elsewhere
        3 => {
            if len > 0 {
                let from = r.below(len);
                let n = 1 + r.below((len - from).min(4096));
                let slice = b[from..from + n].to_vec();
                let at = r.below(len + 1);
                b.splice(at..at, slice);
            }
        }
        // header damage: the first 64 bytes
        4 => {
            for _ in 0..1 + r.below(4) {
                let n = b.len().min(64);
                if n > 0 {
                    let at = r.below(n);
                    b[at] = r.next_u64() as u8;
                }
            }
        }
        // a removed range
        5 => {
            if len > 0 {
                let from = r.below(len);
                let n = 1 + r.below((len - from).min(1024));
                b.drain(from..from + n);
            }
        }
        // splice: our head, another seed's tail
        6 => {
            let other = &seeds[r.below(seeds.len())];
            let cut = r.below(len + 1);
            let from = r.below(other.len() + 1);
            b.truncate(cut);
            b.extend_from_slice(&other[from..]);
        }
        // interesting bytes
        7 => {
            if len > 0 {
                let at = r.below(len);
                b[at] = [0u8, 0xff, 0x7f, 0x80, b'(', b')', b'\'', b',', b'\n'][r.below(9)];
            }
        }
        // random bytes inserted
        _ => {
            let at = r.below(len + 1);
            let n = 1 + r.below(16);
            let junk: Vec<u8> = (0..n).map(|_| r.next_u64() as u8).collect();
            b.splice(at..at, junk);
        }
    }
}

// ---- campaigns ------------------------------------------------------------------------

/// What one campaign on one target saw.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Report {
    pub target: String,
    pub seed: u64,
    pub execs: u64,
    /// Inputs the reader accepted / refused with an error.
    pub accepted: u64,
    pub refused: u64,
    /// (input index, panic message)
    pub panics: Vec<(u64, String)>,
    /// (input index, ms) of executions slower than the time limit.
    pub slow: Vec<(u64, f64)>,
    pub max_exec_ms: f64,
    pub seconds: f64,
    /// The process's peak resident memory, KiB (Linux: VmHWM).
    pub peak_rss_kib: u64,
    /// Set by the parent when the child died: "aborted (signal 6) at input 1234", ...
    pub died: Option<String>,
    /// The first error message of each of a few refused inputs (to check they are clear).
    pub sample_errors: Vec<String>,
}

impl Report {
    pub fn clean(&self) -> bool {
        self.panics.is_empty() && self.slow.is_empty() && self.died.is_none()
    }
}

/// Peak resident memory of this process, KiB (0 where /proc is not there).
pub fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

/// Run `execs` inputs on `target` in this process. `at(i)` is told each input's index
/// before it runs (the parent reads it back if this process dies).
pub fn campaign(
    target: &Target,
    seed: u64,
    execs: u64,
    slow_ms: f64,
    mut at: impl FnMut(u64),
    mut progress: impl FnMut(&Report),
) -> Report {
    let seeds = (target.seeds)();
    let mut rep = Report {
        target: target.name.into(),
        seed,
        ..Default::default()
    };
    // Panics are caught and recorded; the default hook would print every one.
    let last_panic = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let lp = last_panic.clone();
    let previous = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        *crate::gpu::hold(&lp) = info.to_string();
    }));
    let start = std::time::Instant::now();
    let mut last_report = start;
    for i in 0..execs {
        at(i);
        let data = input(target.name, &seeds, seed, i);
        let t = std::time::Instant::now();
        let r = std::panic::catch_unwind(|| (target.run)(&data));
        let ms = t.elapsed().as_secs_f64() * 1e3;
        rep.max_exec_ms = rep.max_exec_ms.max(ms);
        if ms > slow_ms {
            rep.slow.push((i, ms));
        }
        match r {
            Ok(Ok(())) => rep.accepted += 1,
            Ok(Err(e)) => {
                rep.refused += 1;
                if rep.sample_errors.len() < 5 && rep.refused % 997 == 1 {
                    rep.sample_errors.push(e.to_string());
                }
            }
            Err(_) => {
                let msg = crate::gpu::hold(&last_panic).clone();
                rep.panics.push((i, msg));
            }
        }
        rep.execs = i + 1;
        if last_report.elapsed().as_secs_f64() >= 5.0 {
            last_report = std::time::Instant::now();
            rep.seconds = start.elapsed().as_secs_f64();
            progress(&rep);
        }
    }
    std::panic::set_hook(previous);
    rep.seconds = start.elapsed().as_secs_f64();
    rep.peak_rss_kib = peak_rss_kib();
    rep
}

// ---- isolation ------------------------------------------------------------------------

/// How `supervise` runs campaigns.
#[derive(Clone, Debug)]
pub struct Options {
    pub targets: Vec<String>,
    pub execs: u64,
    pub seed: u64,
    /// Address-space cap of each child, MiB.
    pub mem_mb: u64,
    /// An execution slower than this counts as a failure (a reader that is slow on a small
    /// input is a denial of service on a large one).
    pub slow_ms: f64,
    /// A child whose single execution runs this long is killed and reported as hung.
    pub hang_s: f64,
    /// Where failing inputs are written (`<target>-<seed>-<index>.bin`).
    pub crashes: Option<std::path::PathBuf>,
    pub quiet: bool,
}

/// Run each target's campaign in a child process (`exe fuzz --child`) under the memory cap;
/// a child that dies (abort on a failed allocation, a signal, a hang) becomes a failed
/// report naming the input, which is written to `crashes`.
pub fn supervise(exe: &Path, opts: &Options) -> Result<Vec<Report>> {
    let all = targets();
    let mut reports = vec![];
    for name in &opts.targets {
        let Some(target) = all.iter().find(|t| t.name == name) else {
            return Err(crate::Error::Input(format!(
                "unknown fuzz target '{name}'; targets: {}",
                all.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
            )));
        };
        let progress = tempfile_path(&format!("fuzz-{name}"));
        std::fs::write(&progress, [0u8; 8]).map_err(|e| crate::Error::io(&progress, e))?;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(["fuzz", "--child", "--targets", name])
            .args(["--execs", &opts.execs.to_string()])
            .args(["--seed", &opts.seed.to_string()])
            .args(["--slow-ms", &opts.slow_ms.to_string()])
            .args(["--hang-s", &opts.hang_s.to_string()])
            .arg("--progress-file")
            .arg(&progress)
            .stdout(std::process::Stdio::piped())
            .stderr(if opts.quiet {
                std::process::Stdio::null()
            } else {
                std::process::Stdio::inherit()
            });
        limit_memory(&mut cmd, opts.mem_mb);
        let out = cmd
            .output()
            .map_err(|e| crate::Error::Input(format!("could not start {}: {e}", exe.display())))?;
        let index = std::fs::read(&progress)
            .ok()
            .and_then(|b| Some(u64::from_le_bytes(b.get(..8)?.try_into().ok()?)))
            .unwrap_or(0);
        let _ = std::fs::remove_file(&progress);
        let stdout = String::from_utf8_lossy(&out.stdout);
        let mut rep: Report = match stdout
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str(l).ok())
        {
            Some(r) if out.status.success() => r,
            parsed => {
                let mut r = parsed.unwrap_or_else(|| Report {
                    target: name.clone(),
                    seed: opts.seed,
                    execs: index,
                    ..Default::default()
                });
                r.died.get_or_insert_with(|| {
                    format!("{} at input {index}", describe_exit(&out.status))
                });
                r
            }
        };
        if let Some(dir) = &opts.crashes {
            let seeds = (target.seeds)();
            let mut bad: Vec<u64> = rep.panics.iter().map(|p| p.0).collect();
            bad.extend(rep.slow.iter().map(|s| s.0));
            if rep.died.is_some() {
                bad.push(index);
            }
            bad.sort();
            bad.dedup();
            for i in bad.into_iter().take(20) {
                std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
                let p = dir.join(format!("{name}-{}-{i}.bin", opts.seed));
                crate::io::write_atomic(&p, &input(name, &seeds, opts.seed, i))?;
            }
        }
        rep.target = name.clone();
        reports.push(rep);
    }
    Ok(reports)
}

/// What a campaign leaves behind in the temporary folder (the dataset target's files).
pub fn clean_up() {
    let _ = std::fs::remove_dir_all(dataset_dir());
}

fn tempfile_path(stem: &str) -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    std::env::temp_dir().join(format!(
        "stepp-{stem}-{}-{}",
        std::process::id(),
        N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ))
}

fn describe_exit(status: &std::process::ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            let what = match sig {
                6 => "aborted (SIGABRT: typically a failed allocation under the memory cap)",
                9 => "killed (SIGKILL)",
                11 => "crashed (SIGSEGV: stack overflow or memory fault)",
                _ => "killed by a signal",
            };
            return format!("{what}, signal {sig},");
        }
    }
    match status.code() {
        Some(3) => "hung (an execution ran past the hang limit)".into(),
        Some(c) => format!("exited with code {c}"),
        None => "ended abnormally".into(),
    }
}

#[cfg(unix)]
fn limit_memory(cmd: &mut std::process::Command, mem_mb: u64) {
    use std::os::unix::process::CommandExt;
    let bytes = mem_mb.saturating_mul(1 << 20);
    // Safety: setrlimit is async-signal-safe, as pre_exec requires.
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes as libc::rlim_t,
                rlim_max: bytes as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

#[cfg(not(unix))]
fn limit_memory(_cmd: &mut std::process::Command, _mem_mb: u64) {}
