//! The `stepp` binary: outputs that match the library, and bad input that fails with a
//! one-sentence error, a non-zero exit and no output file.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::*;
use stepp::npy;

fn stepp<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout),
    )
}

/// `stepp features` of a preprocessed input with the tiny test backbone, in f32.
fn tiny_features_args(input: &std::path::Path, out: &std::path::Path) -> Vec<String> {
    let weights = fixture("backbone/tiny_reg/model.safetensors");
    [
        "features",
        "--preprocessed",
        input.to_str().unwrap(),
        "--weights",
        weights.to_str().unwrap(),
        "--precision",
        "f32",
        "--out",
        out.to_str().unwrap(),
    ]
    .map(String::from)
    .to_vec()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepp-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn features_from_a_preprocessed_input_match_meta() {
    if gpu().is_none() {
        return;
    }
    let input = scratch("x.npy");
    npy::write_f32(
        &input,
        &[1, 3, 56, 42],
        &stepp::weights::seeded::image_input(56, 42, 7),
    )
    .unwrap();
    let out = scratch("f.npy");
    let (ok, log) = stepp(&tiny_features_args(&input, &out));
    assert!(ok, "{log}");
    let (shape, got) = npy::read_f32(&out).unwrap();
    assert_eq!(shape, vec![4, 3, 64]);
    let (_, want) = npy::read_f32(&fixture("backbone/tiny_reg/out_56x42.npy")).unwrap();
    assert_cosine("cli features", &got, &want, 64, 0.99999, 0.99999);
}

#[test]
fn score_matches_pytorch() {
    let Some(ckpt) =
        upstream_checkpoint("unreal_full_ViT_small_big_nn_checkpoint_20240819-2003.pth")
    else {
        return;
    };
    if gpu().is_none() {
        return;
    }
    let out = scratch("e.npy");
    let (ok, log) = stepp(&[
        "score",
        "--model",
        ckpt.to_str().unwrap(),
        "--features",
        fixture("autoencoder/features.npy").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{log}");
    let (_, got) = npy::read_f32(&out).unwrap();
    let (_, want) = npy::read_f32(&fixture(
        "autoencoder/errors_unreal_full_ViT_small_big_nn_checkpoint_20240819-2003.npy",
    ))
    .unwrap();
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-5 * w.abs(), "{g} vs {w}");
    }
}

#[test]
fn infer_writes_costs_segments_and_an_overlay() {
    if gpu().is_none() {
        return;
    }
    let (cost, overlay, segs) = (scratch("c.npy"), scratch("o.png"), scratch("s.npy"));
    let ae = scratch("ae.safetensors");
    stepp::autoencoder::Autoencoder::seeded(&[64, 32, 64])
        .save(&ae)
        .unwrap();
    let (ok, log) = stepp(&[
        "infer",
        "--image",
        fixture("preprocess/cv2_140x98.png").to_str().unwrap(),
        "--weights",
        fixture("backbone/tiny_reg/model.pth").to_str().unwrap(),
        "--model",
        ae.to_str().unwrap(),
        "--size",
        "112",
        "--segments",
        "30",
        "--precision",
        "f32",
        "--out",
        cost.to_str().unwrap(),
        "--overlay",
        overlay.to_str().unwrap(),
        "--segments-out",
        segs.to_str().unwrap(),
    ]);
    assert!(ok, "{log}");
    let (shape, c) = npy::read_f32(&cost).unwrap();
    assert_eq!(shape, vec![98, 140]);
    assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
    let img = stepp::features::preprocess::RgbImage::open(&overlay).unwrap();
    assert_eq!((img.width, img.height), (140, 98));
    // The segments file: int32 (112, 112) labels 0..n-1, every label used.
    let bytes = std::fs::read(&segs).unwrap();
    assert!(
        bytes.starts_with(b"\x93NUMPY")
            && std::str::from_utf8(&bytes[10..128])
                .unwrap()
                .contains("'<i4'")
    );
    assert!(
        std::str::from_utf8(&bytes[10..128])
            .unwrap()
            .contains("(112, 112)")
    );
    let labels: Vec<i32> = bytemuck::pod_collect_to_vec(&bytes[bytes.len() - 112 * 112 * 4..]);
    let n = *labels.iter().max().unwrap() + 1;
    assert!(
        labels.iter().all(|&l| l >= 0) && (10..=60).contains(&n),
        "{n} segments"
    );
    let mut seen = vec![false; n as usize];
    labels.iter().for_each(|&l| seen[l as usize] = true);
    assert!(seen.iter().all(|&s| s), "labels are not 0..n-1");
    // The overlay is the photo blended with the cost, not blank.
    let photo =
        stepp::features::preprocess::RgbImage::open(&fixture("preprocess/cv2_140x98.png")).unwrap();
    assert_ne!(img.data, photo.data);
    let distinct: std::collections::HashSet<&[u8]> = img.data.chunks(3).collect();
    assert!(
        distinct.len() > 100,
        "overlay has {} colours",
        distinct.len()
    );
}

#[test]
fn bad_input_fails_clearly_and_leaves_no_output() {
    let out = scratch("never.npy");
    let text = scratch("notes.png");
    std::fs::write(&text, b"not an image").unwrap();
    let tiny = fixture("backbone/tiny_reg/model.pth");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "notes.png",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--size",
                "100",
                "--out",
                out.to_str().unwrap(),
            ],
            "multiple of the 14",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                text.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "notes.png",
        ),
        (
            vec![
                "features",
                "--image",
                text.to_str().unwrap(),
                "--weights",
                "/no/such/file.pth",
                "--out",
                out.to_str().unwrap(),
            ],
            "/no/such/file.pth",
        ),
        (
            vec![
                "score",
                "--model",
                tiny.to_str().unwrap(),
                "--features",
                text.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "not a STEPP autoencoder",
        ),
        (
            vec![
                "features",
                "--preprocessed",
                text.to_str().unwrap(),
                "--weights",
                tiny.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            "not a .npy",
        ),
    ];
    for (args, needle) in cases {
        let (ok, log) = stepp(&args);
        assert!(!ok, "{args:?} succeeded");
        assert!(
            log.contains("error:") && log.contains(needle),
            "{args:?}: {log}"
        );
        assert!(!out.exists(), "{args:?} left an output file");
    }
}

#[test]
fn the_demo_runs_end_to_end_and_says_it_uses_seeded_weights() {
    if gpu().is_none() {
        return;
    }
    let out = scratch("demo");
    let (ok, log) = stepp(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "30",
        "--size",
        "56",
        "--seeded-weights",
    ]);
    assert!(ok, "{log}");
    assert!(
        log.contains("seeded random ViT-S/14") && log.contains("4/4"),
        "{log}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["run_frames"].as_u64(), Some(10));
    assert_eq!(summary["split"].as_str(), Some("time"));
    assert_eq!(summary["calibration_rule"].as_str(), Some("p95"));
    // Results at the fixed threshold beside the best one, and the cost of each class.
    assert!((summary["fixed"]["threshold"].as_f64().unwrap() - 0.35).abs() < 1e-6);
    for k in ["best", "fixed"] {
        let a = summary[k]["accuracy"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&a), "{k}: {a}");
    }
    assert!(summary["best"]["accuracy"].as_f64() >= summary["fixed"]["accuracy"].as_f64());
    for class in ["trail", "grass", "sky"] {
        assert!(
            summary["classes"][class]["pixels"].as_u64().unwrap() > 0,
            "{class}"
        );
    }
    assert_eq!(
        summary["trail_cost_per_frame"].as_array().unwrap().len(),
        10
    );
    assert!(log.contains("at the paper's fixed threshold 0.35"), "{log}");
    // The one picture: held-out frames side by side with their overlays.
    let strip = stepp::features::preprocess::RgbImage::open(&out.join("heldout.png")).unwrap();
    assert!(
        strip.width > 2 * 64 && strip.height > 2 * 48,
        "{}x{}",
        strip.width,
        strip.height
    );
    // Each output read back by the project's own readers, not only found on disk.
    let walk = stepp::data::bag::Bag::open(&out.join("walk.mcap")).unwrap();
    assert!(
        walk.topics()
            .unwrap()
            .iter()
            .any(|t| t.topic == stepp::data::synth::IMAGE_TOPIC)
    );
    let run = stepp::data::bag::Bag::open(&out.join("run.mcap")).unwrap();
    let clouds = run
        .topics()
        .unwrap()
        .into_iter()
        .find(|t| t.topic == "/stepp/cloud")
        .unwrap();
    assert_eq!(clouds.count, 10);
    let model = stepp::autoencoder::Autoencoder::load(&out.join("model.safetensors")).unwrap();
    assert!(
        model.stats.is_some(),
        "the demo's model must carry calibration statistics"
    );
    let loss = stepp::features::preprocess::RgbImage::open(&out.join("loss.png")).unwrap();
    assert!(loss.width >= 300 && loss.height >= 200);
    let overlays: Vec<_> = std::fs::read_dir(out.join("overlays"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(overlays.len(), 10);
    for p in overlays {
        stepp::features::preprocess::RgbImage::open(&p).unwrap();
    }
}

/// The costmap (`/stepp/costmap`, beyond the paper) on a synthetic walk whose ground truth is
/// known everywhere: over every held-out frame, trail cells cost less than box and tree
/// cells; cells nothing was seen in are unknown (-1); each grid is stamped with its frame
/// and lies in `odom`; the demo draws it beside the ground truth (`costmap.png`).
#[test]
fn the_costmap_puts_the_trail_below_boxes_and_trees() {
    if gpu().is_none() {
        return;
    }
    let out = scratch("costmap");
    let (ok, log) = stepp(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "40",
        "--size",
        "112",
        "--seeded-weights",
        "--seed",
        "3",
    ]);
    assert!(ok, "{log}");
    // scene 3 puts a box and a tree within sight of the held-out frames
    let truth = stepp::data::synth::ground_class(&stepp::data::synth::SynthConfig {
        frames: 40,
        seed: 3,
        ..Default::default()
    });
    let run = stepp::data::bag::Bag::open(&out.join("run.mcap")).unwrap();
    let mut sums: std::collections::BTreeMap<&str, (f64, usize)> = Default::default();
    let (mut grids, mut cloud_stamps, mut grid_stamps) = (0, vec![], vec![]);
    for m in run.messages().unwrap() {
        let m = m.unwrap();
        if m.topic() == "/stepp/cloud" {
            cloud_stamps.push(m.log_time);
        }
        if m.topic() != "/stepp/costmap" {
            continue;
        }
        assert_eq!(m.schema(), "nav_msgs/msg/OccupancyGrid");
        let (g, h) = stepp::robot::costmap::Grid::decode(&m.data, "costmap").unwrap();
        assert_eq!((h.frame_id.as_str(), g.width, g.height), ("odom", 200, 200));
        assert!((g.resolution - 0.1).abs() < 1e-6);
        grid_stamps.push(h.stamp_ns);
        let unknown = g.data.iter().filter(|&&v| v == -1).count();
        assert!(
            unknown > g.data.len() / 2,
            "most of a 20 m window is unseen"
        );
        assert!(unknown < g.data.len(), "something was seen");
        for j in 0..g.height {
            for i in 0..g.width {
                let v = g.data[(j * g.width + i) as usize];
                if v >= 0 {
                    let (x, y) = g.centre(i, j);
                    let e = sums.entry(truth(x, y).name()).or_default();
                    e.0 += v as f64;
                    e.1 += 1;
                }
            }
        }
        grids += 1;
    }
    assert_eq!(grids, 14, "one grid per held-out frame");
    assert_eq!(
        grid_stamps, cloud_stamps,
        "each grid stamped with its frame"
    );
    let mean = |c: &str| sums.get(c).map(|(s, n)| (s / *n as f64, *n));
    let (trail, _) = mean("trail").expect("trail cells seen");
    let (box_, nb) = mean("box").expect("box cells seen");
    eprintln!("cell cost by class: {sums:?}");
    assert!(nb >= 10, "too few box cells to judge: {sums:?}");
    assert!(
        trail + 5.0 < box_,
        "trail {trail:.1} vs box {box_:.1}: {sums:?}"
    );
    if let Some((tree, nt)) = mean("tree") {
        assert!(
            nt < 3 || trail < tree,
            "trail {trail:.1} vs tree {tree:.1}: {sums:?}"
        );
    }
    assert!(
        log.contains("last costmap (/stepp/costmap, costmap.png)"),
        "{log}"
    );
    let pic = stepp::features::preprocess::RgbImage::open(&out.join("costmap.png")).unwrap();
    assert_eq!((pic.width, pic.height), (2 * 600 + 6, 600));
}

/// `--backend auto`, the default, says in one line which backend it took and why: on a CPU
/// adapter ONNX Runtime where its library loads, else WGSL naming what was missing; on a
/// GPU the WGSL kernels. Both choices give Meta's features.
#[test]
fn auto_backend_takes_the_fastest_and_says_why() {
    let Some(gpu) = gpu() else { return };
    let input = scratch("auto-x.npy");
    npy::write_f32(
        &input,
        &[1, 3, 56, 42],
        &stepp::weights::seeded::image_input(56, 42, 7),
    )
    .unwrap();
    let (_, want) = npy::read_f32(&fixture("backbone/tiny_reg/out_56x42.npy")).unwrap();
    let run = |ort_path: Option<&str>| {
        let out = scratch("auto-f.npy");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_stepp"));
        cmd.args(tiny_features_args(&input, &out));
        if let Some(p) = ort_path {
            cmd.env("ORT_DYLIB_PATH", p);
        }
        let o = cmd.output().unwrap();
        let log = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "{log}");
        let (_, got) = npy::read_f32(&out).unwrap();
        assert_cosine("auto features", &got, &want, 64, 0.99999, 0.99999);
        log.lines()
            .find(|l| l.starts_with("backend: "))
            .unwrap_or_else(|| panic!("no backend line in:\n{log}"))
            .to_string()
    };
    let line = run(None);
    let ort_here = stepp::onnx::runtime::version().is_ok();
    if !gpu.is_cpu_adapter() {
        assert!(
            line.starts_with("backend: wgpu (auto:") && line.contains("is a GPU"),
            "{line}"
        );
        return;
    }
    if ort_here {
        assert!(
            line.starts_with("backend: onnx (auto:") && line.contains("CPU adapter"),
            "{line}"
        );
    } else {
        assert!(line.starts_with("backend: wgpu (auto:"), "{line}");
    }
    // Without a loadable ONNX Runtime the CPU adapter falls back to WGSL, saying why.
    let line = run(Some("/no/such/libonnxruntime.so"));
    assert!(
        line.starts_with("backend: wgpu (auto:") && line.contains("/no/such/libonnxruntime.so"),
        "{line}"
    );
}

/// Durations and rates that cannot be waited (inf, NaN, negative) are refused by name
/// before anything starts, not a panic in the middle of a run.
#[test]
fn non_finite_durations_and_rates_are_refused_clearly() {
    for (args, flag) in [
        (&["node", "--wait-ms", "inf"][..], "--wait-ms"),
        (&["node", "--wait-ms", "NaN"][..], "--wait-ms"),
        (&["node", "--status-s", "0"][..], "--status-s"),
        (&["node", "--status-s=-1"][..], "--status-s"),
        (&["play", "x.mcap", "--rate", "inf"][..], "--rate"),
        (&["play", "x.mcap", "--delay-s=-2"][..], "--delay-s"),
    ] {
        let mut a = args.to_vec();
        if a[0] == "node" {
            a.extend([
                "--model",
                "m.pth",
                "--image-topic",
                "/i",
                "--depth-topic",
                "/d",
                "--odom-topic",
                "/o",
            ]);
        }
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_stepp"))
            .args(&a)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {err}");
        assert!(
            err.contains(flag) && !err.contains("panicked"),
            "{a:?}: {err}"
        );
    }
    // the library refuses them too (embedders build NodeOptions themselves)
    let mut opts = stepp::robot::live::NodeOptions::with_topics("/i", "/d", "/o");
    opts.wait_ms = f64::INFINITY;
    let err = opts.check().unwrap_err().to_string();
    assert!(err.contains("wait_ms"), "{err}");
}

/// `stepp run` on depth from a camera of its own without its CameraInfo refuses, naming the
/// depth topic, the CameraInfo looked for and the flag, and writes nothing;
/// `--depth-intrinsics` runs it, and the summary counts the points the colour camera does
/// not see.
#[test]
fn run_refuses_a_depth_camera_without_intrinsics_and_takes_the_flag() {
    if gpu().is_none() {
        return;
    }
    let d = scratch("rawcli");
    std::fs::create_dir_all(&d).unwrap();
    let f = tiny_walk_with(&d, 4, &["--depth-camera", "raw"]);
    let stripped = d.join("noinfo.mcap");
    copy_bag(std::path::Path::new(&f.walk), &stripped, |topic, data| {
        (topic != stepp::data::synth::RAW_DEPTH_INFO_TOPIC).then(|| data.to_vec())
    });
    let out = d.join("out.mcap");
    let mut args = vec![
        "run".to_string(),
        "--bag".into(),
        stripped.to_string_lossy().into(),
    ];
    args.extend(common::live::model_args(&f));
    args.extend(["--out".to_string(), out.to_string_lossy().into()]);
    let (ok, log) = stepp(&args);
    assert!(!ok && !out.exists(), "{log}");
    for want in [
        "/camera/depth/image_rect_raw",
        "/camera/depth/camera_info",
        "--depth-intrinsics",
    ] {
        assert!(log.contains(want), "{want}: {log}");
    }
    let cfg = stepp::data::synth::SynthConfig {
        width: 64,
        height: 48,
        ..Default::default()
    };
    let ((w, h), (fx, fy, cx, cy)) = stepp::data::synth::raw_depth_camera(&cfg);
    args.extend([
        "--depth-intrinsics".to_string(),
        format!("{fx} {fy} {cx} {cy} {w} {h}"),
    ]);
    let (ok, log) = stepp(&args);
    assert!(ok && out.exists(), "{log}");
    assert!(
        log.contains("4 processed") && log.contains("outside the colour image"),
        "{log}"
    );
    let n = args.len();
    args[n - 1] = "1 2 3".into();
    let (ok, log) = stepp(&args);
    assert!(!ok && log.contains("--depth-intrinsics"), "{log}");
}

/// `stepp demo --adapt`: the whole walk learnt online from an untrained model beside the
/// offline one: the first third has no cost yet (the horizon is not walked), the last third
/// has one everywhere, the offline model's figures on the same frames stand beside it, and
/// the picture and the run's MCAP (with `/stepp/adapt`) are written.
#[test]
fn the_adaptive_demo_learns_from_nothing_beside_the_offline_model() {
    if gpu().is_none() {
        return;
    }
    let out = scratch("demo-adapt");
    let (ok, log) = stepp(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "60",
        "--size",
        "56",
        "--seeded-weights",
        "--adapt",
    ]);
    assert!(ok, "{log}");
    assert!(log.contains("online adaptation from nothing"), "{log}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let a = &summary["adapt"];
    assert_eq!(a["frames"].as_u64(), Some(60), "{a}");
    assert_eq!(a["first_third"]["unknown"].as_f64(), Some(1.0), "{a}");
    assert_eq!(a["last_third"]["unknown"].as_f64(), Some(0.0), "{a}");
    assert_eq!(a["offline_last_third"]["frames"].as_u64(), Some(20), "{a}");
    assert!(a["status"]["updates"].as_u64().unwrap() > 0, "{a}");
    assert!(!a["update_frames"].as_array().unwrap().is_empty(), "{a}");
    assert!(out.join("adapt/adapt.png").exists());
    let bag = stepp::data::bag::Bag::open(&out.join("adapt/run.mcap")).unwrap();
    let adapt_msgs = bag
        .messages()
        .unwrap()
        .filter(|m| m.as_ref().unwrap().topic() == "/stepp/adapt")
        .count();
    assert_eq!(adapt_msgs, 60);
}

/// A reader that leaves (`stepp weights list | grep -q x`) ends the command as it ends any
/// Unix tool, by SIGPIPE and with nothing said; Rust ignores SIGPIPE, and the next print
/// panicked with a backtrace (the wheel's check failed on it with `set -o pipefail`).
#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_the_command_quietly() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().unwrap();
    // the reader is gone before the command writes a byte: its first print meets EPIPE
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(["weights", "list"])
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(
        out.status.signal(),
        Some(libc::SIGPIPE),
        "{:?}: {stderr}",
        out.status
    );
}

/// `stepp run` with two cameras (`stepp synth --rear-camera`): repeated `--image-topic` and
/// `--depth-topic` paired in order, names from the topics' first segments, each camera's
/// outputs on `/stepp/<name>/...`, the summary per camera; flags that do not pair refuse
/// before any work, naming the flag.
#[test]
fn run_takes_several_cameras_paired_in_order() {
    if gpu().is_none() {
        return;
    }
    let d = scratch("twocams");
    std::fs::create_dir_all(&d).unwrap();
    let f = tiny_walk_with(&d, 3, &["--rear-camera"]);
    let out = d.join("out.mcap");
    let base = |extra: &[&str]| {
        let mut a = vec!["run".to_string(), "--bag".into(), f.walk.clone()];
        a.extend(common::live::model_args(&f));
        a.extend(["--out".to_string(), out.to_string_lossy().into()]);
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let two = [
        "--image-topic",
        "/camera/image_raw",
        "--image-topic",
        "/rear/image_raw",
        "--depth-topic",
        "/camera/depth/image_raw",
        "--depth-topic",
        "/rear/depth/image_raw",
        "--overlay",
    ];
    let (ok, log) = stepp(&base(&two));
    assert!(ok, "{log}");
    assert!(
        log.contains("cameras: camera 3 of 3 processed, 0 dropped; rear 3 of 3 processed"),
        "{log}"
    );
    let bag = stepp::data::bag::Bag::open(&out).unwrap();
    let topics: Vec<String> = bag.topics().unwrap().into_iter().map(|t| t.topic).collect();
    for t in [
        "/stepp/camera/cost",
        "/stepp/camera/cloud",
        "/stepp/camera/overlay",
        "/stepp/rear/cost",
        "/stepp/rear/cloud",
        "/stepp/rear/overlay",
        "/stepp/costmap",
        "/stepp/grid_map",
    ] {
        assert!(topics.iter().any(|x| x == t), "{t}: {topics:?}");
    }
    assert!(!topics.iter().any(|x| x == "/stepp/cost"), "{topics:?}");
    std::fs::remove_file(&out).unwrap();
    let refusals: [(&[&str], &str); 6] = [
        (
            &[&two[..], &["--camera-weight", "2", "--camera-weight", "1"]].concat(),
            "--camera-weight shares the engine under --realtime",
        ),
        (
            &[&two[..2], &two[..]].concat(),
            "--image-topic /camera/image_raw is given twice",
        ),
        (&two[..6], "1 --depth-topic for 2 --image-topic"),
        (
            &[&two[..], &["--camera-name", "a", "--camera-name", "a"]].concat(),
            "two cameras are named 'a'",
        ),
        (
            &[&two[..], &["--camera-name", "front"]].concat(),
            "--camera-name",
        ),
        (
            &[&two[..], &["--extrinsic", "0 0 0 0 0 0 1"]].concat(),
            "--extrinsic describes one camera",
        ),
    ];
    for (args, want) in refusals {
        let (ok, log) = stepp(&base(args));
        assert!(!ok && log.contains(want) && !out.exists(), "{want}: {log}");
    }
    // a command that reads one camera says so
    let (ok, log) = stepp(&[
        "extract",
        "--bag",
        &f.walk,
        "--weights",
        &f.weights,
        "--image-topic",
        "/camera/image_raw",
        "--image-topic",
        "/rear/image_raw",
        "--out",
        d.join("x").to_str().unwrap(),
    ]);
    assert!(!ok && log.contains("reads one camera"), "{log}");
}

/// `stepp node` refuses cameras that do not pair, and the one-camera flags with several,
/// naming the flag, before it loads anything or joins the network.
#[test]
fn node_refuses_cameras_that_do_not_pair() {
    let node = |extra: &[&str]| {
        let mut a = vec![
            "node",
            "--model",
            "m.safetensors",
            "--odom-topic",
            "/odom",
            "--image-topic",
            "/front/image",
            "--image-topic",
            "/rear/image",
        ];
        a.extend(extra);
        stepp(&a)
    };
    for (extra, want) in [
        (
            &["--depth-topic", "/front/depth"][..],
            "1 --depth-topic for 2 --image-topic",
        ),
        (
            &["--depth-topic", "/front/depth,/rear/depth", "--queue", "4"][..],
            "--queue is for one camera",
        ),
        (
            &[
                "--depth-topic",
                "/d1",
                "--depth-topic",
                "/d2",
                "--intrinsics",
                "1 1 1 1 2 2",
            ][..],
            "--intrinsics is for one camera",
        ),
        (
            &["--depth-topic", "/d1,/d2", "--camera-name", "a,a"][..],
            "two cameras are named 'a'",
        ),
        (
            &["--depth-topic", "/d1,/d2", "--camera-weight", "1,0"][..],
            "--camera-weight must be at least 1",
        ),
    ] {
        let (ok, log) = node(extra);
        assert!(!ok && log.contains(want), "{want}: {log}");
    }
}
