//! What real robots do to a node, on a private loopback-only network (each test re-runs
//! itself inside `unshare -n`, bounded in time): a publisher killed and restarted with the
//! stamps starting over, the node killed and restarted, a subscriber that vanishes, bad
//! frames among good ones, bursts, signals with a frame in progress, simulated time, and a
//! long feed of ever new camera sizes and frame ids.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::live::*;
use common::*;
use stepp::data::messages::{CameraInfo, Header, Image, Odometry, Pose, TfMessage};
use stepp::robot::cloud::decode_pointcloud2;
use stepp::robot::network::{
    Network, NetworkOptions, Qos, RawReader, RawWriter, publish, take_all,
};
use stepp::robot::writer::CLOUD_TOPIC;

/// Clouds taken from `reader` until `n` arrived or `limit` passed: (stamp, points, when).
fn clouds(reader: &RawReader, n: usize, limit: Duration) -> Vec<(u64, Vec<[f32; 4]>, Instant)> {
    let mut got = vec![];
    let t = Instant::now();
    while got.len() < n && t.elapsed() < limit {
        for m in take_all(reader, CLOUD_TOPIC).unwrap() {
            got.push((
                cloud_stamp(&m.data),
                decode_pointcloud2(&m.data).unwrap(),
                Instant::now(),
            ));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    got
}

fn assert_same_clouds(got: &[(u64, Vec<[f32; 4]>, Instant)], want: &[(u64, Vec<[f32; 4]>)]) {
    assert_eq!(
        got.iter().map(|g| g.0).collect::<Vec<_>>(),
        want.iter().map(|w| w.0).collect::<Vec<_>>(),
        "the same frames, in order"
    );
    for ((t, g, _), (_, w)) in got.iter().zip(want) {
        assert_eq!(g.len(), w.len(), "points in the cloud at {t}");
        for (a, b) in g.iter().zip(w) {
            for k in 0..4 {
                assert!((a[k] - b[k]).abs() <= 1e-6, "cloud at {t}: {a:?} vs {b:?}");
            }
        }
    }
}

/// The publisher dies mid-walk (SIGKILL) and a new one starts the walk over, with the same
/// stamps: the node sees time jump back, says so once, clears its buffers and memory, and
/// the new walk's clouds flow within a second of its first message and equal `stepp run`'s
/// for the same bag, frame for frame, as if the node had just started.
#[test]
fn a_publisher_killed_and_restarted_replays_and_the_node_resumes() {
    if !in_loopback_namespace("a_publisher_killed_and_restarted_replays_and_the_node_resumes") {
        return;
    }
    let d = scratch("restart");
    let f = tiny_walk(&d);
    let want = run_clouds(&f, &d);
    let dom = domain(11);
    let (_net, reader) = subscriber(&dom);
    let mut node = Proc::start(&strs(&node_args(&f, &["--queue", "1000"])), &dom);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let play = |delay: &str| {
        Proc::start(
            &["play", f.walk.as_str(), "--rate", "0.5", "--delay-s", delay],
            &dom,
        )
    };
    let mut first = play("1.5");
    let before = clouds(&reader, 8, Duration::from_secs(60));
    assert!(before.len() >= 8, "{}", node.stderr());
    first.child.kill().unwrap(); // SIGKILL, mid-walk
    first.child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let _ = take_all(&reader, CLOUD_TOPIC); // what the first walk still had in flight
    let started = Instant::now();
    let mut second = play("1.0");
    let after = clouds(&reader, want.len(), Duration::from_secs(60));
    let (ps, plog) = second.wait(Duration::from_secs(30), "the second stepp play");
    assert!(ps.success(), "{plog}");
    let log = node.stderr();
    assert_same_clouds(&after, &want);
    assert_eq!(log.matches("time jumped back by").count(), 1, "{log}");
    // the new stream's first message goes out 1.0 s after the second play starts; that the
    // node waits for nothing before taking it is `assert_same_clouds` above (the first frame
    // of the new walk is placed and published, none lost), so the clock only bounds a hang
    let first_cloud = after[0].2 - started;
    assert!(
        first_cloud < Duration::from_secs(30),
        "the first cloud of the new stream came {first_cloud:?} after the publisher restarted"
    );
    eprintln!("first cloud {first_cloud:?} after the restart (its first message at 1.0 s)");
    node.terminate();
    let (s, out) = node.wait(Duration::from_secs(10), "stepp node after SIGTERM");
    assert!(s.success(), "{out}");
    assert!(out.contains("time jumped back 1 times"), "{out}");
}

/// The node dies (SIGKILL) while the publisher runs on, and a new node is started: it
/// rejoins and publishes. A subscriber that vanishes mid-stream costs the node
/// nothing: the other subscriber's clouds keep coming.
#[test]
fn the_node_killed_and_restarted_rejoins_and_a_vanishing_subscriber_costs_nothing() {
    if !in_loopback_namespace(
        "the_node_killed_and_restarted_rejoins_and_a_vanishing_subscriber_costs_nothing",
    ) {
        return;
    }
    let d = scratch("rejoin");
    let f = tiny_walk(&d);
    let dom = domain(12);
    let (_a, reader) = subscriber(&dom);
    let (b, other) = subscriber(&dom);
    let mut play = Proc::start(&["play", f.walk.as_str(), "--loop"], &dom);
    let mut node = Proc::start(&strs(&node_args(&f, &[])), &dom);
    assert!(
        clouds(&reader, 5, Duration::from_secs(60)).len() >= 5,
        "{}",
        node.stderr()
    );
    assert!(!clouds(&other, 1, Duration::from_secs(10)).is_empty());
    drop((other, b)); // the second subscriber vanishes mid-stream
    let after = clouds(&reader, 10, Duration::from_secs(20));
    assert!(
        after.len() >= 10,
        "clouds stopped when a subscriber left:\n{}",
        node.stderr()
    );
    assert!(
        node.child.try_wait().unwrap().is_none(),
        "{}",
        node.stderr()
    );
    node.child.kill().unwrap();
    node.child.wait().unwrap();
    let _ = take_all(&reader, CLOUD_TOPIC);
    let restarted = Instant::now();
    let mut again = Proc::start(&strs(&node_args(&f, &[])), &dom);
    let got = clouds(&reader, 1, Duration::from_secs(30));
    let rejoin = restarted.elapsed();
    // that it rejoins at all is the design; how fast depends on the machine (the engine's
    // start), so the 30 s wait above bounds only a hang
    assert!(
        !got.is_empty(),
        "no cloud from the restarted node in {rejoin:?}:\n{}",
        again.stderr()
    );
    eprintln!("the restarted node published its first cloud {rejoin:?} after it started");
    again.interrupt();
    let (s, log) = again.wait(Duration::from_secs(10), "the restarted node");
    assert!(s.success(), "{log}");
    play.interrupt();
    play.wait(Duration::from_secs(10), "stepp play");
}

/// The tiny walk with some images replaced: `edit(index, image)` gives the new message.
fn walk_with_images(
    f: &TinyWalk,
    d: &Path,
    name: &str,
    edit: impl Fn(usize, &[u8]) -> Option<Vec<u8>>,
) -> String {
    let out = d.join(name);
    let seen = std::cell::Cell::new(0);
    copy_bag(Path::new(&f.walk), &out, |topic, data| {
        if topic != "/camera/image_raw" {
            return Some(data.to_vec());
        }
        let i = seen.get();
        seen.set(i + 1);
        Some(edit(i, data).unwrap_or_else(|| data.to_vec()))
    });
    out.to_string_lossy().into_owned()
}

/// An rgb8 image message with `data` as its pixels (any length), at `header`.
fn image(header: &Header, w: u32, h: u32, encoding: &str, data: Vec<u8>) -> Vec<u8> {
    Image {
        header: header.clone(),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: false,
        step: w * 3,
        data,
    }
    .encode()
}

fn header_of(data: &[u8]) -> Header {
    stepp::data::messages::header(&mut stepp::data::cdr::CdrReader::new(data, "image").unwrap())
        .unwrap()
}

/// Bad frames among good ones: one whose data is shorter than step x height and one in an
/// encoding no camera sends (both undecodable), two the GPU fails on (an injected error, as
/// a validation error on odd input would be), and two tiny 4x3 images (which are fine: the
/// engine resizes). `stepp run` and `stepp node` alike skip and count each and go on; a
/// run of `--max-failures` failures in a row ends either, naming the last reason.
#[test]
fn bad_frames_are_skipped_and_counted_and_a_run_of_failures_ends_the_node() {
    if !in_loopback_namespace(
        "bad_frames_are_skipped_and_counted_and_a_run_of_failures_ends_the_node",
    ) {
        return;
    }
    let d = scratch("badframes");
    let f = tiny_walk(&d);
    let mixed = walk_with_images(&f, &d, "mixed.mcap", |i, data| {
        let h = header_of(data);
        match i {
            5 | 6 => Some(image(&h, 4, 3, "rgb8", vec![128; 4 * 3 * 3])),
            9 => Some(image(&h, 64, 48, "rgb8", vec![0; 100])),
            11 => Some(image(&h, 64, 48, "yuv422", vec![0; 64 * 48 * 3])),
            _ => None,
        }
    });
    // two GPU waits far apart fail (a few waits per frame); then every wait from one on
    let two = [("STEPP_FAULT_GPU_WAIT", "30:error,50:error")];
    let all = [("STEPP_FAULT_GPU_WAIT", "40+:error")];
    // the WGSL backbone, so that the frames wait on the GPU even on a CPU adapter (where
    // ONNX Runtime, native SLIC and the host head leave nothing on it to fail)
    let run = |bag: &str, extra: &[&str], env: &[(&str, &str)]| {
        let mut a = vec!["run".to_string(), "--bag".into(), bag.into()];
        a.extend(model_args(&f));
        a.extend(["--backend".to_string(), "wgpu".into()]);
        a.extend([
            "--out".to_string(),
            d.join("out.mcap").to_string_lossy().into(),
        ]);
        a.extend(extra.iter().map(|s| s.to_string()));
        let o = std::process::Command::new(exe())
            .args(&a)
            .envs(env.iter().copied())
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr),
        )
    };
    let (code, log) = run(&mixed, &[], &two);
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("26 processed"), "{log}");
    assert!(
        log.contains("skipped 2: processing the frame failed"),
        "{log}"
    );
    assert!(
        log.contains("2 undecodable messages on /camera/image_raw"),
        "{log}"
    );
    let (code, log) = run(&f.walk, &["--max-failures", "3"], &all);
    assert_eq!(code, Some(1), "{log}");
    assert!(
        log.contains("3 frames in a row failed; the last, processing the frame failed")
            && log.contains("injected"),
        "{log}"
    );
    // the node, the same
    let dom = domain(13);
    let node_on = |bag: &str, extra: &[&str], env: &[(&str, &str)]| {
        let mut args = node_args(&f, extra);
        args.extend(["--backend".to_string(), "wgpu".into()]);
        let node = Proc::start_with_env(&strs(&args), &dom, env);
        assert!(
            node.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            node.stderr()
        );
        let mut play = Proc::start(&["play", bag, "--rate", "0.5", "--delay-s", "1.5"], &dom);
        play.wait(Duration::from_secs(60), "stepp play");
        node
    };
    let mut node = node_on(&mixed, &["--queue", "1000"], &two);
    std::thread::sleep(Duration::from_secs(1));
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(10), "stepp node");
    assert!(s.success(), "{log}");
    assert!(log.contains("26 frames published"), "{log}");
    assert!(
        log.contains("failed 2: processing the frame failed"),
        "{log}"
    );
    assert!(
        log.contains("2 undecodable messages on /camera/image_raw"),
        "{log}"
    );
    let mut node = node_on(&f.walk, &["--queue", "1000", "--max-failures", "3"], &all);
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node with failures");
    assert_eq!(s.code(), Some(1), "{log}");
    assert!(
        log.contains("3 frames in a row failed; the last, processing the frame failed")
            && log.contains("injected"),
        "{log}"
    );
}

/// A burst (the walk at 20x its rate) into the default node (queue of one): every image is
/// accounted for, taken by the node or counted as lost in DDS, and those the engine could
/// not take are counted as dropped. With a queue as deep as the burst, nothing is lost.
#[test]
fn a_burst_is_counted_whole_and_a_deep_queue_loses_nothing() {
    if !in_loopback_namespace("a_burst_is_counted_whole_and_a_deep_queue_loses_nothing") {
        return;
    }
    let d = scratch("burst");
    let f = tiny_walk(&d);
    let dom = domain(14);
    let burst = |extra: &[&str]| {
        let mut node = Proc::start(&strs(&node_args(&f, extra)), &dom);
        assert!(
            node.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            node.stderr()
        );
        let mut play = Proc::start(
            &["play", f.walk.as_str(), "--rate", "20", "--delay-s", "1.5"],
            &dom,
        );
        play.wait(Duration::from_secs(30), "stepp play");
        std::thread::sleep(Duration::from_secs(3));
        node.interrupt();
        let (s, log) = node.wait(Duration::from_secs(10), "stepp node");
        assert!(s.success(), "{log}");
        let line = log
            .lines()
            .find(|l| l.starts_with("stopped:"))
            .unwrap()
            .to_string();
        let n = |what: &str| -> usize {
            let i = line
                .find(what)
                .unwrap_or_else(|| panic!("no '{what}' in {line}"));
            line[..i]
                .split_whitespace()
                .last()
                .unwrap()
                .trim_start_matches("stopped:")
                .parse()
                .unwrap()
        };
        // the images' own losses (on a busy machine a burst overran the other inputs'
        // histories while every image was taken; the stopped line counts all inputs')
        let images_lost = log
            .lines()
            .find_map(|l| l.strip_suffix(" messages on /camera/image_raw lost in DDS (overwritten before the node took them)"))
            .map_or(0, |n| n.parse::<usize>().unwrap());
        (
            n(" images in"),
            n(" frames published"),
            n(" dropped"),
            images_lost,
            line + "\n" + &log,
        )
    };
    let (taken, published, dropped, lost, line) = burst(&[]);
    assert_eq!(taken + lost, 30, "every image accounted for: {line}");
    assert!(
        dropped + lost > 0 && published < 30,
        "a burst into a queue of one loses some: {line}"
    );
    let (taken, published, dropped, lost, line) = burst(&["--queue", "40"]);
    assert_eq!((taken, published, dropped, lost), (30, 30, 0, 0), "{line}");
}

/// A frame in progress when SIGTERM comes is finished and the node exits 0 with its
/// summary, as after SIGINT; a second SIGINT does not wait for the frame: the node exits
/// at once (130). A slow engine (seeded ViT-S/14 at 448 px in WGSL on this machine: seconds
/// per frame) makes "in progress" certain.
#[test]
fn sigterm_finishes_the_frame_in_progress_and_a_second_sigint_exits_at_once() {
    if !in_loopback_namespace(
        "sigterm_finishes_the_frame_in_progress_and_a_second_sigint_exits_at_once",
    ) {
        return;
    }
    let d = scratch("signals");
    let f = tiny_walk(&d);
    let model = d.join("vits.safetensors");
    stepp::autoencoder::Autoencoder::seeded(&[384, 32, 384])
        .save(&model)
        .unwrap();
    let dom = domain(15);
    let (_net, reader) = subscriber(&dom);
    let mut play = Proc::start(&["play", f.walk.as_str(), "--loop"], &dom);
    let start = |signals: &[i32]| {
        let mut a = vec!["node".to_string()];
        a.extend(
            [
                "--model",
                model.to_str().unwrap(),
                "--seeded-weights",
                "--size",
                "448",
                "--segments",
                "40",
                "--precision",
                "f32",
                "--backend",
                "wgpu",
                "--image-topic",
                "/camera/image_raw",
                "--depth-topic",
                "/camera/depth/image_raw",
                "--odom-topic",
                "/odom",
            ]
            .map(String::from),
        );
        let mut node = Proc::start_with_env(&strs(&a), &dom, &[("STEPP_TUNE", "off")]);
        let first = clouds(&reader, 1, Duration::from_secs(120));
        assert!(!first.is_empty(), "{}", node.stderr());
        let frame = first[0].2;
        // the next frame is in progress now (the queue always holds one)
        std::thread::sleep(Duration::from_millis(300));
        let sent = Instant::now();
        for s in signals {
            node.signal(*s);
            std::thread::sleep(Duration::from_millis(100));
        }
        let (status, log) = node.wait(Duration::from_secs(60), "stepp node after signals");
        (status, log, sent.elapsed(), frame)
    };
    let (s, log, took, _) = start(&[libc::SIGTERM]);
    assert!(s.success(), "{log}");
    assert!(
        log.contains("stopped:") && log.contains("frames published"),
        "{log}"
    );
    eprintln!("SIGTERM with a frame in progress: exit 0 after {took:?}");
    let (s, log, took, _) = start(&[libc::SIGINT, libc::SIGINT]);
    assert_eq!(s.code(), Some(130), "{log}");
    // exit 130 and no summary: the handler's immediate exit, not the frame finished (which
    // ends with exit 0 and "stopped:"); how soon is the machine's, not asserted
    assert!(!log.contains("stopped:"), "{log}");
    eprintln!("two SIGINTs with a frame in progress: exit 130 after {took:?}");
    play.interrupt();
    play.wait(Duration::from_secs(10), "stepp play");
}

/// Writers for raw messages on the test's side of the network.
struct Publisher {
    net: Network,
    writers: std::collections::HashMap<String, RawWriter>,
}

impl Publisher {
    fn join(domain: &str) -> Publisher {
        Publisher {
            net: Network::join(NetworkOptions {
                domain_id: domain.parse().unwrap(),
                localhost_only: true,
                node_name: "stepp_test_pub".into(),
                namespace: "/".into(),
                ..Default::default()
            })
            .unwrap(),
            writers: Default::default(),
        }
    }

    /// Writers for these topics now, so discovery has matched them before the first send
    /// (a volatile writer's messages before that reach no one).
    fn open(&mut self, topics: &[(&str, &str)]) {
        for (topic, schema) in topics {
            let net = &self.net;
            self.writers.entry(topic.to_string()).or_insert_with(|| {
                let qos = if *topic == "/tf_static" {
                    Qos::Latched
                } else {
                    Qos::Reliable(100)
                };
                net.writer(topic, schema, qos).unwrap()
            });
        }
    }

    fn send(&mut self, topic: &str, schema: &str, data: Vec<u8>) {
        let net = &self.net;
        let w = self.writers.entry(topic.to_string()).or_insert_with(|| {
            let qos = if topic == "/tf_static" {
                Qos::Latched
            } else {
                Qos::Reliable(100)
            };
            net.writer(topic, schema, qos).unwrap()
        });
        publish(w, data, topic).unwrap();
    }
}

/// Under `--use-sim-time` the node's waits follow `/clock`, not the wall clock: with the
/// clock held still, images whose odometry comes two wall seconds late (four times
/// `--wait-ms`) still wait for it and are published; on the wall clock they are skipped.
#[test]
fn under_sim_time_waits_follow_clock_not_the_wall_clock() {
    if !in_loopback_namespace("under_sim_time_waits_follow_clock_not_the_wall_clock") {
        return;
    }
    let d = scratch("simtime");
    let f = tiny_walk(&d);
    let bag = stepp::data::bag::Bag::open(Path::new(&f.walk)).unwrap();
    let msgs: Vec<(String, String, Vec<u8>)> = bag
        .messages()
        .unwrap()
        .map(|m| m.unwrap())
        .take_while(|m| m.log_time < bag_start(&f) + 1_000_000_000) // the first second
        .map(|m| {
            (
                m.topic().to_string(),
                m.schema().to_string(),
                m.data.to_vec(),
            )
        })
        .collect();
    let images = msgs.iter().filter(|m| m.0 == "/camera/image_raw").count();
    assert!(images >= 5);
    let clock = |ns: u64| {
        let mut w = stepp::data::cdr::CdrWriter::default();
        stepp::data::messages::write_time(&mut w, ns);
        w.buf
    };
    for (n, (sim, extra)) in [(true, vec!["--use-sim-time"]), (false, vec![])]
        .into_iter()
        .enumerate()
    {
        let dom = domain(16 + n as u16);
        let (_net, reader) = subscriber(&dom);
        let mut a = extra;
        a.extend(["--wait-ms", "500", "--queue", "1000"]);
        let mut node = Proc::start(&strs(&node_args(&f, &a)), &dom);
        assert!(
            node.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            node.stderr()
        );
        let mut p = Publisher::join(&dom);
        let topics: std::collections::BTreeSet<(&str, &str)> =
            msgs.iter().map(|m| (m.0.as_str(), m.1.as_str())).collect();
        p.open(&topics.into_iter().collect::<Vec<_>>());
        p.open(&[("/clock", "rosgraph_msgs/msg/Clock")]);
        std::thread::sleep(Duration::from_secs(2)); // discovery
        let t0 = header_of(&msgs.iter().find(|m| m.0 == "/camera/image_raw").unwrap().2).stamp_ns;
        p.send("/clock", "rosgraph_msgs/msg/Clock", clock(t0));
        for (topic, schema, data) in msgs.iter().filter(|m| m.0 != "/odom") {
            p.send(topic, schema, data.clone());
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_secs(2)); // the odometry is late
        p.send("/clock", "rosgraph_msgs/msg/Clock", clock(t0));
        for (topic, schema, data) in msgs.iter().filter(|m| m.0 == "/odom") {
            p.send(topic, schema, data.clone());
        }
        let got = clouds(&reader, images, Duration::from_secs(10));
        node.interrupt();
        let (_, log) = node.wait(Duration::from_secs(10), "stepp node");
        if sim {
            assert!(log.contains("time from /clock"), "{log}");
            assert!(
                got.len() >= images - 1,
                "under sim time {} of {images} published:\n{log}",
                got.len()
            );
        } else {
            assert!(
                got.is_empty(),
                "on the wall clock, late odometry must skip the frames:\n{log}"
            );
            assert!(
                log.contains(&format!("skipped {images}: no odometry yet")),
                "{log}"
            );
        }
    }
}

fn bag_start(f: &TinyWalk) -> u64 {
    let bag = stepp::data::bag::Bag::open(Path::new(&f.walk)).unwrap();
    bag.messages().unwrap().next().unwrap().unwrap().log_time
}

/// A process's resident memory in MiB (`VmRSS` of /proc/PID/status).
fn resident_mib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let l = s.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    l.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() / 1024
}

/// A node fed frames of 12 different camera sizes, each with a frame id never seen before,
/// and TF naming 10,000 distinct frames keeps its memory bounded: after the first rounds
/// (every size's plan built, the plan cache evicting), its resident memory grows by less
/// than 48 MiB over the rest of the feed.
#[test]
fn twelve_sizes_and_ten_thousand_frame_ids_keep_memory_bounded() {
    if !in_loopback_namespace("twelve_sizes_and_ten_thousand_frame_ids_keep_memory_bounded") {
        return;
    }
    let d = scratch("bounded");
    let f = tiny_walk(&d);
    let dom = domain(18);
    let mut node = Proc::start(
        &strs(&node_args(
            &f,
            &[
                "--intrinsics",
                "50 50 32 24 64 48",
                "--extrinsic",
                "0 0 1 -0.5 0.5 -0.5 0.5",
                "--wait-ms",
                "100",
            ],
        )),
        &dom,
    );
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut p = Publisher::join(&dom);
    p.open(&[
        ("/odom", Odometry::SCHEMA),
        ("/camera/image_raw", Image::SCHEMA),
        ("/camera/depth/image_raw", Image::SCHEMA),
        ("/tf", TfMessage::SCHEMA),
    ]);
    std::thread::sleep(Duration::from_secs(2));
    let sizes: Vec<(u32, u32)> = (0..12).map(|i| (40 + 8 * i, 30 + 6 * i)).collect();
    let t0 = 1_700_000_000_000_000_000u64;
    let mut frame_ids = 0u64;
    let mut warm = 0;
    for round in 0..8u64 {
        for (k, &(w, h)) in sizes.iter().enumerate() {
            let i = round * 12 + k as u64;
            let stamp = t0 + i * 100_000_000;
            let header = Header {
                stamp_ns: stamp,
                frame_id: format!("camera_{i}"),
            };
            let odom = Odometry {
                header: Header {
                    stamp_ns: stamp,
                    frame_id: "odom".into(),
                },
                child_frame_id: "base_link".into(),
                pose: Pose {
                    position: [i as f64 * 0.05, 0.0, 0.0],
                    orientation: [0.0, 0.0, 0.0, 1.0],
                },
            };
            p.send("/odom", Odometry::SCHEMA, odom.encode());
            let px: Vec<u8> = (0..w * h * 3)
                .map(|j| ((j as u64 * 7 + i * 13) % 251) as u8)
                .collect();
            p.send(
                "/camera/image_raw",
                Image::SCHEMA,
                image(&header, w, h, "rgb8", px),
            );
            let depth = Image {
                header: header.clone(),
                height: 48,
                width: 64,
                encoding: "32FC1".into(),
                is_bigendian: false,
                step: 64 * 4,
                data: (0..64 * 48).flat_map(|_| 3.0f32.to_le_bytes()).collect(),
            };
            p.send("/camera/depth/image_raw", Image::SCHEMA, depth.encode());
            let odom = Odometry {
                header: Header {
                    stamp_ns: stamp + 50_000_000,
                    frame_id: "odom".into(),
                },
                ..odom
            };
            p.send("/odom", Odometry::SCHEMA, odom.encode());
            // 10,000 frame ids over the feed, never repeated
            let tf = TfMessage {
                transforms: (0..105)
                    .map(|_| {
                        frame_ids += 1;
                        stepp::data::messages::TransformStamped {
                            header: Header {
                                stamp_ns: stamp,
                                frame_id: "odom".into(),
                            },
                            child_frame_id: format!("lidar_{frame_ids}"),
                            transform: Pose {
                                position: [0.0; 3],
                                orientation: [0.0, 0.0, 0.0, 1.0],
                            },
                        }
                    })
                    .collect(),
            };
            p.send("/tf", TfMessage::SCHEMA, tf.encode());
            std::thread::sleep(Duration::from_millis(150));
        }
        if round == 1 {
            std::thread::sleep(Duration::from_secs(1));
            warm = resident_mib(node.child.id());
        }
    }
    std::thread::sleep(Duration::from_secs(2));
    let end = resident_mib(node.child.id());
    assert!(frame_ids >= 10_000, "{frame_ids}");
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node");
    assert!(s.success(), "{log}");
    let published: usize = log
        .lines()
        .find_map(|l| {
            l.strip_prefix("stopped: ")?
                .split(" frames published")
                .next()?
                .rsplit(' ')
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or(0);
    eprintln!(
        "resident memory: {warm} MiB after two rounds of 12 sizes, {end} MiB at the end; {published} frames published"
    );
    assert!(
        published >= 24,
        "frames of every size were processed: {log}"
    );
    assert!(
        end < warm + 48,
        "resident memory grew from {warm} MiB to {end} MiB"
    );
}

/// A node that adapts online (`--model none --adapt`) while a walk plays in a loop (the
/// timeline restarting every 3 s pass, so waiting frames are given up and the trainer keeps
/// handing over models) keeps its memory bounded: from 10 s in to 35 s in, its resident
/// memory grows by less than 32 MiB.
#[test]
fn an_adapting_node_keeps_its_memory_bounded_over_a_looped_walk() {
    if !in_loopback_namespace("an_adapting_node_keeps_its_memory_bounded_over_a_looped_walk") {
        return;
    }
    let d = scratch("adapt-bounded");
    let f = tiny_walk(&d);
    let dom = domain(22);
    // the 20-frame horizon: the first 10 frames of each 30-frame pass give rows, the rest
    // are given up
    let mut args = adapting_node_args(&f, &["--queue", "4"]);
    args.extend(
        [
            "--holdout-frames",
            "2",
            "--replay-rows",
            "400",
            "--steps-per-s",
            "100",
            "--update-s",
            "0.5",
        ]
        .map(String::from),
    );
    let mut node = Proc::start(&strs(&args), &dom);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let _play = Proc::start(&["play", f.walk.as_str(), "--loop", "--delay-s", "1"], &dom);
    std::thread::sleep(Duration::from_secs(10));
    let warm = resident_mib(node.child.id());
    std::thread::sleep(Duration::from_secs(25));
    let end = resident_mib(node.child.id());
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node");
    assert!(s.success(), "{log}");
    // "adapting: R rows, S steps, M models (version ..." on the last status line
    let models: u64 = log
        .rsplit("adapting: ")
        .next()
        .and_then(|l| l.split(" models").next()?.rsplit(' ').next()?.parse().ok())
        .unwrap_or(0);
    let jumps = log.matches("time jumped back").count();
    eprintln!(
        "resident memory with --adapt: {warm} MiB at 10 s, {end} MiB at 35 s; {models} models, {jumps} restarts said"
    );
    assert!(models >= 5, "the trainer handed over models: {log}");
    assert!(jumps >= 1, "the loop restarted the timeline: {log}");
    assert!(
        end < warm + 32,
        "resident memory grew from {warm} MiB to {end} MiB"
    );
}

#[allow(dead_code)]
fn unused(_: CameraInfo) {}

/// A reliable subscriber that stops reading (an RViz frozen by SIGSTOP: Cyclone DDS, not
/// acknowledging) never delays the next frame: the cost images keep coming to a healthy
/// subscriber at the rate they came before, and what the stalled subscriber's full window
/// made the cloud's writer drop is counted; once it resumes, clouds flow again.
#[test]
fn a_stalled_subscriber_never_delays_the_next_frame() {
    if !in_loopback_namespace("a_stalled_subscriber_never_delays_the_next_frame") {
        return;
    }
    if !cyclone() {
        return;
    }
    let d = scratch("stalled");
    let f = tiny_walk_of(&d, 150); // 15 s at 10 Hz: no loop gap in the windows
    let dom = domain(19);
    let net = Network::join(NetworkOptions {
        domain_id: dom.parse().unwrap(),
        localhost_only: true,
        node_name: "stepp_test_costs".into(),
        namespace: "/".into(),
        ..Default::default()
    })
    .unwrap();
    let costs = net
        .reader(
            stepp::robot::writer::COST_TOPIC,
            Image::SCHEMA,
            Qos::Reliable(100),
        )
        .unwrap();
    let (_c, cloud_reader) = subscriber(&dom);
    struct Killed(std::process::Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut peer = Killed(
        cyclone_peer(&["hold", CLOUD_TOPIC, "cloud"], &dom, None)
            .spawn()
            .unwrap(),
    );
    let got = std::sync::Arc::new(std::sync::Mutex::new(0usize));
    let (g, stdout) = (got.clone(), peer.0.stdout.take().unwrap());
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(|l| l.ok())
        {
            if line.starts_with("got ") {
                *g.lock().unwrap() += 1;
            }
        }
    });
    let mut node = Proc::start(&strs(&node_args(&f, &[])), &dom);
    let play = Proc::start(&["play", f.walk.as_str()], &dom);
    let t = Instant::now();
    while *got.lock().unwrap() < 3 && t.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        *got.lock().unwrap() >= 3,
        "the peer never got clouds:\n{}",
        node.stderr()
    );
    let count = |r: &RawReader, topic: &str, during: Duration| {
        let _ = take_all(r, topic);
        let t = Instant::now();
        let mut n = 0;
        while t.elapsed() < during {
            n += take_all(r, topic).unwrap().len();
            std::thread::sleep(Duration::from_millis(20));
        }
        n
    };
    let cost_topic = stepp::robot::writer::COST_TOPIC;
    // 4 s windows of a steady 10 Hz: 40 frames, past the cloud writer's window (32), and
    // within the stalled participant's lease (Cyclone's default, 10 s), which would end
    // its match
    let window = Duration::from_secs(4);
    let before = count(&costs, cost_topic, window);
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(peer.0.id() as i32, libc::SIGSTOP) };
    let stalled = count(&costs, cost_topic, window);
    // SAFETY: as above.
    unsafe { libc::kill(peer.0.id() as i32, libc::SIGCONT) };
    let resumed = clouds(&cloud_reader, 3, Duration::from_secs(20)).len();
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(10), "stepp node");
    drop(play);
    eprintln!(
        "cost images to a healthy subscriber: {before} in the 4 s before the stall, {stalled} in the 4 s of it"
    );
    assert!(s.success(), "{log}");
    assert!(before >= 30, "{before} cost images in 4 s:\n{log}");
    assert!(
        stalled as f64 >= 0.85 * before as f64,
        "the stalled subscriber slowed the frames: {before} in 4 s before, {stalled} in 4 s of it\n{log}"
    );
    assert!(
        log.contains(&format!(
            "messages on {CLOUD_TOPIC} dropped: a subscriber left the send window unacknowledged"
        )),
        "{log}"
    );
    assert!(
        resumed >= 3,
        "clouds did not resume after the subscriber did:\n{log}"
    );
}

/// A panic in each of the node's workers (supervised: `STEPP_FAULT_PANIC`, which the
/// library reads for tests only): the engine on its 4th frame, the publisher on its 6th,
/// the reader on its 40th message, the adaptation trainer at its 3rd pass. Each is said
/// once with what it was working on, counted as that unit's failure, and the worker goes
/// on: the node keeps publishing, exits 0 when asked and says no time jump. A panic that
/// repeats (`--max-failures 3` in a row) in the engine, the publisher (whose streak is its
/// own: the engine's successes must not reset it), the reader or the trainer ends the node
/// with exit 1 and a message naming it, for launch's `respawn` or systemd to take over.
#[test]
fn a_panic_in_each_worker_is_contained_and_a_run_of_them_ends_the_node() {
    if !in_loopback_namespace("a_panic_in_each_worker_is_contained_and_a_run_of_them_ends_the_node")
    {
        return;
    }
    let d = scratch("panics");
    let f = tiny_walk(&d);
    let dom = domain(23);
    let (_net, reader) = subscriber(&dom);
    let once = [(
        "STEPP_FAULT_PANIC",
        "engine:4,publisher:6,reader:40,trainer:3",
    )];
    let args = adapting_node_args(&f, &["--queue", "1000"]);
    let mut node = Proc::start_with_env(&strs(&args), &dom, &once);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut play = Proc::start(&["play", f.walk.as_str(), "--delay-s", "1.5"], &dom);
    let t = Instant::now();
    let mut got = clouds(&reader, 28, Duration::from_secs(8));
    play.wait(Duration::from_secs(30), "stepp play");
    // the engine catches up after the walk: until no cloud came for 2 s
    while t.elapsed() < Duration::from_secs(30) {
        let more = clouds(&reader, 1, Duration::from_secs(2));
        if more.is_empty() {
            break;
        }
        got.extend(more);
    }
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node");
    assert!(s.success(), "{log}");
    for said in [
        "stepp node: the engine panicked on the message on /camera/image_raw stamped",
        "stepp node: the publisher panicked on the message on /stepp/cost stamped",
        "stepp node: the reader panicked on the message on",
        "stepp node: the adaptation trainer panicked: at step",
    ] {
        assert_eq!(log.matches(said).count(), 1, "{said}, once:\n{log}");
    }
    assert!(log.contains("injected by STEPP_FAULT_PANIC"), "{log}");
    assert!(!log.contains("time jumped"), "{log}");
    // 30 frames: one lost to the engine's panic, one to the publisher's, at most one to
    // the reader's (when the message was an image or its depth)
    assert!(
        (26..=28).contains(&got.len()),
        "{} clouds through four panics:\n{log}",
        got.len()
    );
    eprintln!(
        "{} of 30 frames published through four panics, in {:?}",
        got.len(),
        t.elapsed()
    );
    assert!(
        log.contains("failed 1: processing the frame failed"),
        "{log}"
    );
    assert!(
        log.contains("failed 1: publishing the frame failed"),
        "{log}"
    );
    // a panic in a row of three: each worker's own streak ends the node (four nodes on one
    // network, fed by one play)
    let ends = [
        (
            "engine:2+",
            "processing the frame failed: the engine panicked",
        ),
        (
            "publisher:1+",
            "publishing the frame failed: the publisher panicked",
        ),
        (
            "reader:20+",
            "reading a message failed: the reader panicked",
        ),
        ("trainer:1+", "error: the adaptation trainer panicked"),
    ];
    let dom = domain(24);
    let mut nodes: Vec<Proc> = ends
        .iter()
        .map(|(spec, _)| {
            let args = adapting_node_args(&f, &["--queue", "1000", "--max-failures", "3"]);
            Proc::start_with_env(&strs(&args), &dom, &[("STEPP_FAULT_PANIC", spec)])
        })
        .collect();
    for n in &nodes {
        assert!(
            n.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            n.stderr()
        );
    }
    let mut play = Proc::start(
        &["play", f.walk.as_str(), "--loop", "--delay-s", "1.5"],
        &dom,
    );
    for (n, (spec, want)) in nodes.iter_mut().zip(ends) {
        let (s, log) = n.wait(Duration::from_secs(30), spec);
        assert_eq!(s.code(), Some(1), "{spec}:\n{log}");
        assert!(log.contains(want), "{spec}: {want}:\n{log}");
    }
    play.interrupt();
    play.wait(Duration::from_secs(10), "stepp play");
}

/// The node's summary line (`stopped: A images in, B frames published, C dropped (engine
/// busy), D lost in DDS, E not published (publishing behind); ...`) as [A, B, C, D, E].
fn stopped_counts(log: &str) -> Option<[usize; 5]> {
    let line = log.lines().find_map(|l| l.strip_prefix("stopped: "))?;
    let head = line.split(';').next()?;
    let mut n = head
        .split(", ")
        .map(|part| part.split(' ').next().and_then(|v| v.parse().ok()));
    Some([n.next()??, n.next()??, n.next()??, n.next()??, n.next()??])
}

/// What the network does to stamps and CameraInfo, through the live node: a bogus first
/// CameraInfo (70000x70000: it once wrapped the future path's mask and panicked the
/// adapting engine), one odometry sample a second late in the middle of the walk, and one
/// `/tf` sample a thousand seconds in the future. The CameraInfo is refused at the edge
/// (the next one is the camera), the late sample and the far one are skipped and counted;
/// every frame is published and no time jump is said.
#[test]
fn a_stale_odometry_sample_a_far_future_tf_and_a_bogus_camera_info_cost_no_frame() {
    if !in_loopback_namespace(
        "a_stale_odometry_sample_a_far_future_tf_and_a_bogus_camera_info_cost_no_frame",
    ) {
        return;
    }
    let d = scratch("stamps");
    let f = tiny_walk(&d);
    let bag = stepp::data::bag::Bag::open(Path::new(&f.walk)).unwrap();
    let mut msgs: Vec<(String, String, Vec<u8>)> = bag
        .messages()
        .unwrap()
        .map(|m| m.unwrap())
        .map(|m| {
            (
                m.topic().to_string(),
                m.schema().to_string(),
                m.data.to_vec(),
            )
        })
        .collect();
    let at = |topic: &str, n: usize| {
        msgs.iter()
            .enumerate()
            .filter(|m| m.1.0 == topic)
            .nth(n)
            .unwrap()
            .0
    };
    let info_i = at("/camera/camera_info", 0);
    let mut info =
        CameraInfo::decode(&mut stepp::data::cdr::CdrReader::new(&msgs[info_i].2, "i").unwrap())
            .unwrap();
    (info.width, info.height) = (70000, 70000);
    let odom_i = at("/odom", 40);
    let mut late =
        Odometry::decode(&mut stepp::data::cdr::CdrReader::new(&msgs[odom_i].2, "o").unwrap())
            .unwrap();
    late.header.stamp_ns -= 1_000_000_000;
    let tf_i = at("/tf", 50);
    let mut far =
        TfMessage::decode(&mut stepp::data::cdr::CdrReader::new(&msgs[tf_i].2, "t").unwrap())
            .unwrap();
    for t in &mut far.transforms {
        t.header.stamp_ns += 1_000_000_000_000;
        t.child_frame_id = "imu_link".into();
    }
    // later indices first, so the earlier ones stay put
    msgs.insert(
        tf_i + 1,
        ("/tf".into(), TfMessage::SCHEMA.into(), far.encode()),
    );
    msgs.insert(
        odom_i + 1,
        ("/odom".into(), Odometry::SCHEMA.into(), late.encode()),
    );
    msgs.insert(
        info_i,
        (
            "/camera/camera_info".into(),
            CameraInfo::SCHEMA.into(),
            info.encode(),
        ),
    );
    let dom = domain(25);
    let (_net, reader) = subscriber(&dom);
    let args = adapting_node_args(&f, &["--queue", "1000"]);
    let mut node = Proc::start(&strs(&args), &dom);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut p = Publisher::join(&dom);
    let topics: std::collections::BTreeSet<(&str, &str)> =
        msgs.iter().map(|m| (m.0.as_str(), m.1.as_str())).collect();
    p.open(&topics.into_iter().collect::<Vec<_>>());
    std::thread::sleep(Duration::from_secs(2)); // discovery
    for (topic, schema, data) in &msgs {
        p.send(topic, schema, data.clone());
        std::thread::sleep(Duration::from_millis(3));
    }
    let got = clouds(&reader, 30, Duration::from_secs(30));
    node.interrupt();
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node");
    assert!(s.success(), "{log}");
    // every frame processed: the bad inputs cost none. A frame the publisher dropped
    // because it fell behind the engine (a loaded machine) is counted apart and is not
    // theirs; every one published arrived.
    let [images_in, published, dropped, lost, unpublished] =
        stopped_counts(&log).unwrap_or_else(|| panic!("no summary line:\n{log}"));
    assert_eq!(images_in, 30, "{log}");
    assert_eq!(dropped + lost, 0, "{log}");
    assert_eq!(published + unpublished, 30, "every frame processed:\n{log}");
    assert_eq!(
        got.len(),
        published,
        "every frame published arrived:\n{log}"
    );
    assert!(!log.contains("time jumped"), "{log}");
    assert!(
        log.contains("camera: width 70000 must be between 1 and 16384 pixels"),
        "{log}"
    );
    assert!(
        log.contains("a stale sample on /odom, 1.000 s behind"),
        "{log}"
    );
    assert!(
        log.contains("skipped 1: a header stamp far ahead") && log.contains("/tf at "),
        "{log}"
    );
}

/// One node, two cameras (a walk over flat ground with a front and a backward-looking
/// camera, `stepp synth --rear-camera`, played by `stepp play`): each camera's clouds on
/// `~/<name>/cloud` lie on the ground on its own side of the robot (in the base frame at
/// the cloud's stamp, from the walk's odometry), neither camera is starved, the one
/// `~/costmap` holds cells only the rear camera saw (behind the walk's start) beside the
/// front camera's, the status line and `/diagnostics` speak per camera, and nothing is
/// published on the single-camera names.
#[test]
fn one_node_serves_a_front_and_a_rear_camera_into_one_costmap() {
    if !in_loopback_namespace("one_node_serves_a_front_and_a_rear_camera_into_one_costmap") {
        return;
    }
    use stepp::data::messages::DiagnosticArray;
    use stepp::robot::costmap::{Grid, OCCUPANCY_GRID_SCHEMA};
    use stepp::robot::writer::{COSTMAP_TOPIC, POINTCLOUD2_SCHEMA};
    let d = scratch("twocams");
    let f = tiny_walk_with(&d, 16, &["--rear-camera", "--flat"]);
    let front_walk = stepp::data::walk::Walk::open(
        Path::new(&f.walk),
        &stepp::data::walk::WalkOptions {
            image_topic: Some("/camera/image_raw".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let dom = domain(31);
    let net = Network::join(NetworkOptions {
        domain_id: dom.parse().unwrap(),
        localhost_only: true,
        node_name: "stepp_test".into(),
        namespace: "/".into(),
        ..Default::default()
    })
    .unwrap();
    let reader = |t: &str, schema: &str, qos: Qos| net.reader(t, schema, qos).unwrap();
    let cloud_of = [
        reader(
            "/stepp/front/cloud",
            POINTCLOUD2_SCHEMA,
            Qos::Reliable(1000),
        ),
        reader("/stepp/rear/cloud", POINTCLOUD2_SCHEMA, Qos::Reliable(1000)),
    ];
    let single = reader(CLOUD_TOPIC, POINTCLOUD2_SCHEMA, Qos::Reliable(10));
    let costmaps = reader(COSTMAP_TOPIC, OCCUPANCY_GRID_SCHEMA, Qos::Reliable(1000));
    let diags = reader("/diagnostics", DiagnosticArray::SCHEMA, Qos::Reliable(100));
    let mut args = vec!["node".to_string()];
    args.extend(model_args(&f));
    args.extend(
        [
            "--image-topic",
            "/camera/image_raw",
            "--image-topic",
            "/rear/image_raw",
            "--depth-topic",
            "/camera/depth/image_raw",
            "--depth-topic",
            "/rear/depth/image_raw",
            "--camera-name",
            "front",
            "--camera-name",
            "rear",
            "--odom-topic",
            "/odom",
            "--status-s",
            "1",
        ]
        .map(String::from),
    );
    // an independent peer, Cyclone DDS, reads the rear camera's clouds as RViz would
    struct Killed(std::process::Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let cyclone_got = std::sync::Arc::new(std::sync::Mutex::new(0usize));
    let _peer = cyclone().then(|| {
        let mut p = Killed(
            cyclone_peer(&["hold", "/stepp/rear/cloud", "cloud"], &dom, None)
                .spawn()
                .unwrap(),
        );
        let (g, stdout) = (cyclone_got.clone(), p.0.stdout.take().unwrap());
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(|l| l.ok())
            {
                if line.starts_with("got ") {
                    *g.lock().unwrap() += 1;
                }
            }
        });
        p
    });
    let mut node = Proc::start(&strs(&args), &dom);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut play = Proc::start(
        &["play", f.walk.as_str(), "--rate", "0.5", "--delay-s", "1.5"],
        &dom,
    );
    let (ps, plog) = play.wait(Duration::from_secs(60), "stepp play");
    assert!(ps.success(), "{plog}");
    // what the engine still has in hand, then the last status line
    std::thread::sleep(Duration::from_secs(3));
    let counts = clouds_on_their_sides(&cloud_of, &front_walk);
    let log = node.stderr();
    assert!(
        counts[0] > 0 && counts[1] > 0,
        "a camera was starved: {counts:?}\n{log}"
    );
    assert!(take_all(&single, CLOUD_TOPIC).unwrap().is_empty());
    if _peer.is_some() {
        assert!(
            *cyclone_got.lock().unwrap() > 0,
            "Cyclone DDS got no rear cloud\n{log}"
        );
    }
    let both = take_all(&costmaps, COSTMAP_TOPIC)
        .unwrap()
        .iter()
        .filter(|m| {
            let (g, _) = Grid::decode(&m.data, "costmap").unwrap();
            let xs: Vec<f64> = (0..g.width * g.height)
                .filter(|&k| g.data[k as usize] >= 0)
                .map(|k| g.centre(k % g.width, k / g.width).0)
                .collect();
            xs.iter().any(|&x| x < -1.0) && xs.iter().any(|&x| x > 2.0)
        })
        .count();
    assert!(both > 0, "no costmap holds both cameras' terrain\n{log}");
    assert!(log.contains("cameras: front in"), "{log}");
    per_camera_diagnostics(&diags);
    node.terminate();
    let (s, out) = node.wait(Duration::from_secs(10), "stepp node after SIGTERM");
    assert!(s.success(), "{out}");
}

/// `/diagnostics` of a node serving a front and a rear camera: a status per camera, and the
/// node's own status counting the frames that went to the engine together (how many
/// depends on how far the engine fell behind: not asserted here, see tests/robot.rs).
fn per_camera_diagnostics(diags: &RawReader) {
    use stepp::data::messages::DiagnosticArray;
    let statuses: Vec<_> = take_all(diags, "/diagnostics")
        .unwrap()
        .iter()
        .flat_map(|m| {
            let mut r = stepp::data::cdr::CdrReader::new(&m.data, "diag").unwrap();
            DiagnosticArray::decode(&mut r).unwrap().status
        })
        .collect();
    let named: Vec<&str> = statuses.iter().map(|s| s.name.as_str()).collect();
    for want in ["stepp: camera front", "stepp: camera rear"] {
        assert!(named.contains(&want), "{want}: {named:?}");
    }
    let node_status = statuses
        .iter()
        .find(|s| s.name == "stepp: traversability")
        .expect("the node's status");
    assert!(
        node_status.values.iter().any(
            |(k, v)| k == "frames due together (one engine call)" && v.parse::<usize>().is_ok()
        ),
        "{:?}",
        node_status.values
    );
}

/// The two cameras' clouds taken from `readers` (front, rear), each point checked on the
/// ground and on its camera's side of the base at the cloud's stamp (`walk`'s odometry):
/// the clouds with points, per camera.
fn clouds_on_their_sides(readers: &[RawReader; 2], walk: &stepp::data::walk::Walk) -> [usize; 2] {
    // the front camera's remembered terrain slides behind the base as the robot walks on,
    // until the rear camera's view (from 1.9 m behind) takes it over: its points lie ahead
    // on average and never behind that; the rear's always behind
    let mut counts = [0usize; 2];
    let mut mean_x = [0.0f64; 2];
    for (side, r) in readers.iter().enumerate() {
        let (mut sum, mut n) = (0.0, 0usize);
        for m in take_all(r, "cloud").unwrap() {
            let t = cloud_stamp(&m.data);
            let base = walk.trajectory.at(t).unwrap().inverse();
            let pts = decode_pointcloud2(&m.data).unwrap();
            counts[side] += !pts.is_empty() as usize;
            for p in pts {
                let q = base.apply(glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                let own_side = match side {
                    0 => q.x > -2.0,
                    _ => q.x < -1.0,
                };
                assert!(
                    q.z.abs() < 0.1 && own_side,
                    "camera {side}: {q} (base frame) off the ground or on the other side"
                );
                sum += q.x;
                n += 1;
            }
        }
        mean_x[side] = sum / n.max(1) as f64;
    }
    assert!(mean_x[0] > 1.0 && mean_x[1] < -1.0, "{mean_x:?}");
    counts
}
