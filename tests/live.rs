//! The live node on a ROS 2 network, as separate processes: `stepp play` -> `stepp node`
//! -> a subscriber, and Cyclone DDS (an independent implementation, from pip) on the other
//! side. Nothing leaves the machine: each test re-runs itself inside a fresh network
//! namespace that holds only loopback (`unshare -n`), so DDS's multicast discovery cannot
//! reach any other host; each uses its own ROS domain and every wait is bounded.

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::live::*;
use common::*;
use stepp::data::bag::Bag;
use stepp::data::messages::Image;
use stepp::robot::cloud::decode_pointcloud2;
use stepp::robot::costmap::{CostmapConfig, GRID_MAP_SCHEMA, Grid};
use stepp::robot::network::{LATEST_MAP_HISTORY, Network, NetworkOptions, Qos, publish, take_all};
use stepp::robot::writer::CLOUD_TOPIC;

/// Lossless mode (a deep queue, half the recorded rate): every frame's cloud on the network
/// equals what `stepp run` writes for the same bag, same stamps, points within 1e-6.
#[test]
fn play_to_node_to_subscriber_equals_the_bag_runner() {
    if !in_loopback_namespace("play_to_node_to_subscriber_equals_the_bag_runner") {
        return;
    }
    let d = scratch("equal");
    let f = tiny_walk(&d);
    let want = run_clouds(&f, &d);
    assert_eq!(want.len(), 30, "the bag runner processes every frame");
    let dom = domain(1);
    let (_net, reader) = subscriber(&dom);
    let frames = want.len().to_string();
    let mut node = Proc::start(
        &strs(&node_args(&f, &["--queue", "1000", "--frames", &frames])),
        &dom,
    );
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut play = Proc::start(
        &["play", f.walk.as_str(), "--rate", "0.5", "--delay-s", "1.5"],
        &dom,
    );
    let mut got: Vec<(u64, Vec<[f32; 4]>)> = vec![];
    let t = Instant::now();
    while got.len() < want.len() && t.elapsed() < Duration::from_secs(60) {
        for m in take_all(&reader, CLOUD_TOPIC)
            .unwrap()
            .into_iter()
            .map(|r| r.data)
        {
            got.push((cloud_stamp(&m), decode_pointcloud2(&m).unwrap()));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ps, plog) = play.wait(Duration::from_secs(30), "stepp play");
    assert!(ps.success(), "play: {plog}");
    let (ns, nlog) = node.wait(Duration::from_secs(10), "stepp node");
    assert!(ns.success(), "node: {nlog}");
    assert!(
        nlog.contains("30 frames published"),
        "the node says what it did:\n{nlog}"
    );
    assert_eq!(
        got.iter().map(|g| g.0).collect::<Vec<_>>(),
        want.iter().map(|w| w.0).collect::<Vec<_>>(),
        "the same frames, stamped with their images' stamps, in order\nnode: {nlog}"
    );
    for ((t, g), (_, w)) in got.iter().zip(&want) {
        assert_eq!(g.len(), w.len(), "points in the cloud at {t}");
        for (a, b) in g.iter().zip(w) {
            for k in 0..4 {
                assert!((a[k] - b[k]).abs() <= 1e-6, "cloud at {t}: {a:?} vs {b:?}");
            }
        }
    }
}

/// A depth camera of its own (the raw synthetic walk over flat ground: its image on
/// /camera/depth/image_rect_raw, its CameraInfo beside it, TF to the colour camera): the
/// node's clouds equal `stepp run`'s (which needs no flag for the bag's two CameraInfos)
/// and lie on the ground within 3 cm. A second node, pointed at a depth CameraInfo nobody
/// publishes, says why once, skips those frames with the reason and keeps running.
#[test]
fn a_depth_camera_of_its_own_through_the_node_equals_the_bag_runner() {
    if !in_loopback_namespace("a_depth_camera_of_its_own_through_the_node_equals_the_bag_runner") {
        return;
    }
    let d = scratch("rawdepth");
    let f = tiny_walk_with(&d, 12, &["--depth-camera", "raw", "--flat"]);
    let want = run_clouds(&f, &d);
    assert_eq!(want.len(), 12, "the bag runner processes every frame");
    let points: Vec<&[f32; 4]> = want.iter().flat_map(|(_, p)| p).collect();
    let worst = points.iter().map(|p| p[2].abs()).fold(0.0, f32::max);
    assert!(
        points.len() > 100 && worst < 0.03,
        "{} points, up to {worst} m",
        points.len()
    );
    let dom = domain(9);
    let (_net, reader) = subscriber(&dom);
    let raw = |extra: &[&str]| {
        let mut a = node_args(&f, extra);
        let i = a
            .iter()
            .position(|x| x == "/camera/depth/image_raw")
            .unwrap();
        a[i] = "/camera/depth/image_rect_raw".into();
        a
    };
    let mut node = Proc::start(&strs(&raw(&["--queue", "1000", "--frames", "12"])), &dom);
    let blind_args = raw(&[
        "--depth-camera-info-topic",
        "/nobody/camera_info",
        "--cloud-topic",
        "/blind/cloud",
        "--cost-topic",
        "/blind/cost",
        "--costmap-topic",
        "/blind/costmap",
        "--grid-map-topic",
        "/blind/grid_map",
    ]);
    let mut blind = Proc::start(&strs(&blind_args), &dom);
    for p in [&node, &blind] {
        assert!(
            p.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            p.stderr()
        );
    }
    let mut play = Proc::start(
        &["play", f.walk.as_str(), "--rate", "0.5", "--delay-s", "1.5"],
        &dom,
    );
    let mut got: Vec<(u64, Vec<[f32; 4]>)> = vec![];
    let t = Instant::now();
    while got.len() < want.len() && t.elapsed() < Duration::from_secs(60) {
        for m in take_all(&reader, CLOUD_TOPIC).unwrap() {
            got.push((cloud_stamp(&m.data), decode_pointcloud2(&m.data).unwrap()));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ps, plog) = play.wait(Duration::from_secs(30), "stepp play");
    assert!(ps.success(), "play: {plog}");
    let (ns, nlog) = node.wait(Duration::from_secs(10), "stepp node");
    assert!(
        ns.success() && nlog.contains("12 frames published"),
        "node: {nlog}"
    );
    assert!(nlog.contains("outside the colour image"), "counted: {nlog}");
    assert_eq!(got.len(), want.len(), "node: {nlog}");
    for ((t, g), (wt, w)) in got.iter().zip(&want) {
        assert_eq!((t, g.len()), (wt, w.len()), "the cloud at {t}");
        for (a, b) in g.iter().zip(w) {
            assert!(
                (0..4).all(|k| (a[k] - b[k]).abs() <= 1e-6),
                "at {t}: {a:?} vs {b:?}"
            );
        }
    }
    let said = "waiting: the depth on /camera/depth/image_rect_raw";
    assert!(
        blind.wait_for_line(said, Duration::from_secs(10)),
        "{}",
        blind.stderr()
    );
    let skipping = "skipping frames: the depth camera's intrinsics are unknown";
    assert!(
        blind.wait_for_line(skipping, Duration::from_secs(10)),
        "{}",
        blind.stderr()
    );
    assert!(
        blind.child.try_wait().unwrap().is_none(),
        "the node keeps running"
    );
    blind.interrupt();
    let (s, log) = blind.wait(Duration::from_secs(10), "the blind node");
    assert!(s.success(), "{log}");
    assert_eq!(log.matches(said).count(), 1, "said once:\n{log}");
    for want in [
        "12 images in, 0 frames published",
        "/nobody/camera_info",
        "--depth-intrinsics",
    ] {
        assert!(log.contains(want), "{want}:\n{log}");
    }
}

/// A node whose camera topic has no publisher says so (once, naming the topic and what the
/// network has), keeps running, and stops cleanly on SIGINT within 2 s with exit 0.
#[test]
fn a_missing_topic_is_said_and_sigint_stops_the_node_cleanly() {
    if !in_loopback_namespace("a_missing_topic_is_said_and_sigint_stops_the_node_cleanly") {
        return;
    }
    let d = scratch("sigint");
    let f = tiny_walk(&d);
    let dom = domain(2);
    let mut a = node_args(&f, &[]);
    let i = a.iter().position(|x| x == "/camera/image_raw").unwrap();
    a[i] = "/nobody/image_raw".into();
    let mut node = Proc::start(&strs(&a), &dom);
    // something else on the network for the node to name
    let mut play = Proc::start(
        &["play", f.walk.as_str(), "--loop", "--topics", "/odom"],
        &dom,
    );
    assert!(
        node.wait_for_line(
            "waiting: no messages on /nobody/image_raw yet",
            Duration::from_secs(30)
        ),
        "{}",
        node.stderr()
    );
    assert!(
        node.wait_for_line("/odom (nav_msgs/msg/Odometry)", Duration::from_secs(10)),
        "the waiting line names the topics seen:\n{}",
        node.stderr()
    );
    std::thread::sleep(Duration::from_millis(1500));
    let log = node.stderr();
    assert_eq!(
        log.matches("waiting: no messages on /nobody/image_raw")
            .count(),
        1,
        "said once:\n{log}"
    );
    node.interrupt();
    // waiting for nothing, it stops at once; the bound is only for a hang (a busy machine
    // must not fail it)
    let (s, log) = node.wait(Duration::from_secs(20), "stepp node after SIGINT");
    assert!(s.success() && !log.contains("panicked"), "{log}");
    assert!(log.contains("stopped: 0 images in"), "{log}");
    play.interrupt();
    let (s, log) = play.wait(Duration::from_secs(5), "stepp play after SIGINT");
    assert!(s.success(), "{log}");
}

/// 1280x720 rgb8 images (2.7 MB, many DDS fragments) cross the network byte for byte.
#[test]
fn hd_frames_arrive_intact() {
    if !in_loopback_namespace("hd_frames_arrive_intact") {
        return;
    }
    let dom: u16 = domain(3).parse().unwrap();
    let join = |name: &str| {
        Network::join(NetworkOptions {
            domain_id: dom,
            localhost_only: true,
            node_name: name.into(),
            namespace: "/".into(),
            ..Default::default()
        })
        .unwrap()
    };
    let (a, b) = (join("hd_pub"), join("hd_sub"));
    let reader = b
        .reader("/hd/image", Image::SCHEMA, Qos::Reliable(10))
        .unwrap();
    let writer = a
        .writer("/hd/image", Image::SCHEMA, Qos::Reliable(10))
        .unwrap();
    let frame = |k: u32| {
        Image {
            header: stepp::data::messages::Header {
                stamp_ns: 1_700_000_000_000_000_000 + k as u64,
                frame_id: "camera".into(),
            },
            height: 720,
            width: 1280,
            encoding: "rgb8".into(),
            is_bigendian: false,
            step: 1280 * 3,
            data: (0..1280 * 720 * 3u32)
                .map(|i| (i.wrapping_mul(7) ^ k) as u8)
                .collect(),
        }
        .encode()
    };
    std::thread::sleep(Duration::from_secs(2)); // discovery
    let sent: Vec<Vec<u8>> = (0..3).map(frame).collect();
    let mut got = vec![];
    let t = Instant::now();
    for m in &sent {
        publish(&writer, m.clone(), "/hd/image").unwrap();
        std::thread::sleep(Duration::from_millis(200));
    }
    while got.len() < sent.len() && t.elapsed() < Duration::from_secs(20) {
        got.extend(
            take_all(&reader, "/hd/image")
                .unwrap()
                .into_iter()
                .map(|r| r.data),
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(got.len(), 3, "all three frames arrive");
    for (g, s) in got.iter().zip(&sent) {
        assert!(
            g == s,
            "a frame changed on the way ({} vs {} bytes)",
            g.len(),
            s.len()
        );
        let img = stepp::data::frames::decode_rgb(Image::SCHEMA, g, "hd")
            .unwrap()
            .0;
        assert_eq!((img.width, img.height), (1280, 720));
    }
}

/// Cyclone DDS (pip `cyclonedds`, its C library bundled) publishes the walk with its own
/// CDR encoder (camera best-effort, as drivers do) and subscribes to the node's cloud with
/// its own decoder; it also sends HD frames that RustDDS must receive intact.
#[test]
fn cyclone_dds_publishes_the_walk_and_reads_the_cloud() {
    if !in_loopback_namespace("cyclone_dds_publishes_the_walk_and_reads_the_cloud") {
        return;
    }
    let has_cyclone = Command::new("python3")
        .args(["-c", "import cyclonedds.domain"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_cyclone {
        skip(
            Need::Cyclone,
            "python3 cannot import cyclonedds (pip install cyclonedds)",
        );
        return;
    }
    let d = scratch("cyclone");
    let f = tiny_walk(&d);
    // the walk's messages as the Python peer reads them: topic, type, time, CDR bytes
    let dump = d.join("walk.jsonl");
    let mut lines = String::new();
    let bag = Bag::open(Path::new(&f.walk)).unwrap();
    for m in bag.messages().unwrap() {
        let m = m.unwrap();
        if m.topic().starts_with("/ground_truth") {
            continue;
        }
        let hex: String = m.data.iter().map(|b| format!("{b:02x}")).collect();
        lines.push_str(&format!(
            "{{\"topic\":\"{}\",\"type\":\"{}\",\"t\":{},\"cdr\":\"{hex}\"}}\n",
            m.topic(),
            m.schema(),
            m.log_time
        ));
    }
    std::fs::write(&dump, lines).unwrap();
    let want = run_clouds(&f, &d);
    let dom = domain(4);
    let (net, _cloud) = subscriber(&dom);
    let hd = net
        .reader("/hd/image", Image::SCHEMA, Qos::Reliable(10))
        .unwrap();
    let mut node = Proc::start(&strs(&node_args(&f, &["--queue", "1000"])), &dom);
    assert!(node.wait_for_line("stepp node", Duration::from_secs(30)));
    let mut peer = Command::new("timeout")
        .args(["120", "python3"])
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/cyclone_peer.py"))
        .arg(&dump)
        .arg(want.len().to_string())
        .env("ROS_DOMAIN_ID", &dom)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut hd_got = vec![];
    let t = Instant::now();
    while peer.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(130) {
        hd_got.extend(
            take_all(&hd, "/hd/image")
                .unwrap()
                .into_iter()
                .map(|r| r.data),
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = peer.wait_with_output().unwrap();
    let log =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    node.interrupt();
    let (ns, nlog) = node.wait(Duration::from_secs(5), "stepp node");
    assert!(out.status.success(), "cyclone peer:\n{log}\nnode:\n{nlog}");
    assert!(ns.success(), "{nlog}");
    // The peer checked fields, frame and point count; the stamps must be the images'.
    let stamps: Vec<u64> = log
        .lines()
        .filter_map(|l| l.strip_prefix("cloud "))
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    let want_stamps: Vec<u64> = want.iter().map(|w| w.0).collect();
    assert!(
        stamps.len() * 10 >= want.len() * 9,
        "the peer got {} of {} clouds:\n{log}",
        stamps.len(),
        want.len()
    );
    for s in &stamps {
        assert!(
            want_stamps.contains(s),
            "cloud stamped {s}, not an image's stamp"
        );
    }
    assert_eq!(hd_got.len(), 3, "HD frames from Cyclone:\n{log}");
    for (k, g) in hd_got.iter().enumerate() {
        let img = stepp::data::frames::decode_rgb(Image::SCHEMA, g, "hd")
            .unwrap()
            .0;
        assert_eq!((img.width, img.height), (1280, 720));
        let ok = img
            .data
            .iter()
            .enumerate()
            .all(|(i, &v)| v == ((i as u32).wrapping_mul(7) ^ k as u32) as u8);
        assert!(ok, "HD frame {k} changed on the way");
    }
}

/// A planner that joins after the walk has ended gets the newest costmap and grid_map at
/// once: the node publishes them reliable and transient-local, keep last 1 (what Nav2's
/// StaticLayer subscribes with). Cyclone DDS, subscribing the StaticLayer's way with its
/// own IDL types, receives both within seconds, stamped with the last frame's stamp, and
/// checks the GridMap's layers, column-major dims and every cell against the costmap;
/// volatile readers beside them get nothing old, so the durability is what does it.
#[test]
fn a_planner_joining_late_gets_the_newest_maps_at_once() {
    if !in_loopback_namespace("a_planner_joining_late_gets_the_newest_maps_at_once") {
        return;
    }
    if !cyclone() {
        return;
    }
    let d = scratch("latched");
    let f = tiny_walk(&d);
    let dom = domain(6);
    let (_net, clouds) = subscriber(&dom);
    let mut node = Proc::start(&strs(&node_args(&f, &["--queue", "1000"])), &dom);
    assert!(
        node.wait_for_line("stepp node", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let mut play = Proc::start(&["play", f.walk.as_str(), "--delay-s", "1.5"], &dom);
    // the walk ends; the node has published its last frame when the clouds stop coming
    let (mut stamps, mut last_new) = (vec![], Instant::now());
    let t = Instant::now();
    let mut played = None;
    while t.elapsed() < Duration::from_secs(90) {
        for m in take_all(&clouds, CLOUD_TOPIC).unwrap() {
            stamps.push(cloud_stamp(&m.data));
            last_new = Instant::now();
        }
        if played.is_none() && play.child.try_wait().unwrap().is_some() {
            played = Some(play.wait(Duration::from_secs(1), "stepp play"));
        }
        if played.is_some() && last_new.elapsed() > Duration::from_secs(3) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ps, plog) = played.expect("stepp play did not finish within 90 s");
    assert!(ps.success(), "play: {plog}");
    assert!(
        stamps.len() >= 20,
        "{} clouds:\n{}",
        stamps.len(),
        node.stderr()
    );
    let last = *stamps.iter().max().unwrap();
    assert!(
        node.child.try_wait().unwrap().is_none(),
        "the node keeps running"
    );
    // now the planner joins
    let out = cyclone_peer(&["maps"], &dom, Some(60)).output().unwrap();
    let log =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    node.interrupt();
    let (ns, nlog) = node.wait(Duration::from_secs(5), "stepp node");
    assert!(out.status.success(), "cyclone peer:\n{log}\nnode:\n{nlog}");
    assert!(ns.success(), "{nlog}");
    eprintln!("{log}");
    let line = |k: &str| -> Vec<u64> {
        log.lines()
            .find_map(|l| l.strip_prefix(k))
            .unwrap_or_else(|| panic!("no '{k}' line:\n{log}"))
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect()
    };
    let (costmap, grid_map) = (line("costmap "), line("grid_map "));
    assert_eq!(costmap[0], last, "the newest costmap, the last frame's");
    assert_eq!(&costmap[1..3], &[200, 200]);
    assert_eq!(grid_map[0], last, "the newest grid_map, the last frame's");
    assert_eq!(&grid_map[1..3], &[200, 200]);
    assert!(grid_map[4] > 0, "some cells known:\n{log}");
    for (what, ms) in [("costmap", costmap[3]), ("grid_map", grid_map[3])] {
        // latched: it arrives however late the reader joins; the bound only catches a
        // map that never comes (discovery included, on however busy a machine)
        assert!(
            ms < 30_000,
            "the {what} took {ms} ms to arrive (discovery included)"
        );
    }
    let volatile = line("volatile ");
    assert_eq!(
        &volatile[..2],
        &[0, 0],
        "a volatile reader gets nothing old"
    );
    assert!(
        volatile[2] >= 1 && volatile[3] >= 1,
        "the volatile readers matched the node's writers:\n{log}"
    );
}

/// The map writer (`Qos::LatestMap`) holds a bounded history: with nobody subscribed, 40
/// maps of a 200x200 window (320 kB) are all accepted at once, and after RustDDS's cache
/// cleaning (every 6 s) a late transient-local reader that keeps 100 gets at most
/// LATEST_MAP_HISTORY + 1 of them, the newest last; without the bound RustDDS keeps up to
/// 8192 whatever the KeepLast depth.
#[test]
fn the_map_writer_keeps_a_bounded_history() {
    if !in_loopback_namespace("the_map_writer_keeps_a_bounded_history") {
        return;
    }
    let dom: u16 = domain(7).parse().unwrap();
    let join = |name: &str| {
        Network::join(NetworkOptions {
            domain_id: dom,
            localhost_only: true,
            node_name: name.into(),
            namespace: "/".into(),
            ..Default::default()
        })
        .unwrap()
    };
    let a = join("maps_pub");
    let writer = a
        .writer("/bounded/grid_map", GRID_MAP_SCHEMA, Qos::LatestMap)
        .unwrap();
    let created = Instant::now();
    let grid = Grid::from_points(&[], glam::DVec3::ZERO, &CostmapConfig::default());
    let t0 = 1_700_000_000_000_000_000u64;
    let mut worst = Duration::ZERO;
    for k in 0..40 {
        let m = grid.grid_map(t0 + k, "odom");
        assert!(m.len() > 320_000);
        let t = Instant::now();
        let sent = publish(&writer, m, "/bounded/grid_map").unwrap();
        worst = worst.max(t.elapsed());
        assert!(sent, "map {k} dropped with nobody subscribed");
    }
    eprintln!("40 maps with no subscriber: slowest publish {worst:?}");
    // that a publish never waits is the writer's QoS (a max_blocking_time of zero: a unit
    // test in robot/network.rs); here only that none hung, on however busy a machine
    assert!(
        worst < Duration::from_secs(5),
        "a publish hung for {worst:?}"
    );
    // past the first cache cleaning
    std::thread::sleep(Duration::from_secs(8).saturating_sub(created.elapsed()));
    let b = join("maps_late");
    let reader = b
        .reader("/bounded/grid_map", GRID_MAP_SCHEMA, Qos::Latched)
        .unwrap();
    let (mut got, mut last_new) = (vec![], Instant::now());
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(15) {
        for m in take_all(&reader, "/bounded/grid_map").unwrap() {
            got.push(cloud_stamp(&m.data) - t0);
            last_new = Instant::now();
        }
        if !got.is_empty() && last_new.elapsed() > Duration::from_secs(2) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!("the late reader got maps {got:?}");
    assert!(!got.is_empty(), "the late reader got nothing");
    assert_eq!(got.last(), Some(&39), "the newest last");
    assert!(
        got.len() <= LATEST_MAP_HISTORY as usize + 1,
        "the writer kept {} maps: {got:?}",
        got.len()
    );
}

/// A planner that stops acknowledging (Cyclone DDS, SIGSTOPped) does not hold up the map
/// writer: once LATEST_MAP_HISTORY maps wait unacknowledged, each further map is dropped
/// at once (no wait, no error) instead of blocking the engine; resumed, the planner gets
/// the newest map again.
#[test]
fn a_stalled_planner_does_not_hold_up_the_map_writer() {
    if !in_loopback_namespace("a_stalled_planner_does_not_hold_up_the_map_writer") {
        return;
    }
    if !cyclone() {
        return;
    }
    let dom = domain(8);
    let net = Network::join(NetworkOptions {
        domain_id: dom.parse().unwrap(),
        localhost_only: true,
        node_name: "maps_pub".into(),
        namespace: "/".into(),
        ..Default::default()
    })
    .unwrap();
    let topic = "/stall/grid_map";
    let writer = net.writer(topic, GRID_MAP_SCHEMA, Qos::LatestMap).unwrap();
    // killed however the test ends: a stopped peer left behind would never exit
    struct Killed(Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut peer = Killed(cyclone_peer(&["hold", topic], &dom, None).spawn().unwrap());
    let got = Arc::new(Mutex::new(Vec::<u64>::new()));
    let (g, stdout) = (got.clone(), peer.0.stdout.take().unwrap());
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
            if let Some(v) = line.strip_prefix("got ") {
                g.lock().unwrap().push(v.trim().parse().unwrap());
            }
        }
    });
    let newest = |got: &Arc<Mutex<Vec<u64>>>| got.lock().unwrap().last().copied();
    let grid = Grid::from_points(&[], glam::DVec3::ZERO, &CostmapConfig::default());
    let t0 = 1_700_000_000_000_000_000u64;
    let mut k = 0;
    let t = Instant::now();
    while newest(&got).is_none() && t.elapsed() < Duration::from_secs(30) {
        publish(&writer, grid.grid_map(t0 + k, "odom"), topic).unwrap();
        k += 1;
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(newest(&got).is_some(), "the planner never got a map");
    // a planner that keeps up gets the newest map. How many of 60 at 30 Hz are dropped on
    // the way depends on how soon it acknowledges (RustDDS's heartbeats) against the
    // machine's load: said, not asserted (the rate is a benchmark's figure). What the
    // design promises: no publish waits (below, and the QoS unit test), every drop is
    // reported by `publish`, and a map that was sent reaches the planner.
    let (mut healthy_dropped, mut last_sent) = (0, None);
    for _ in 0..60 {
        let stamp = t0 + k;
        match publish(&writer, grid.grid_map(stamp, "odom"), topic).unwrap() {
            true => last_sent = Some(stamp),
            false => healthy_dropped += 1,
        }
        k += 1;
        std::thread::sleep(Duration::from_millis(33));
    }
    eprintln!("healthy planner: {healthy_dropped} of 60 maps dropped");
    let last_sent = last_sent.expect("every map dropped for a planner that keeps up");
    let t = Instant::now();
    while newest(&got).is_none_or(|n| n < last_sent) && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        newest(&got).is_some_and(|n| n >= last_sent),
        "the planner never got the newest map sent ({last_sent}); it has {:?}",
        newest(&got)
    );
    std::thread::sleep(Duration::from_millis(500)); // all acknowledged
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(peer.0.id() as i32, libc::SIGSTOP) };
    let (mut sent, mut dropped, mut worst) = (0, 0, Duration::ZERO);
    for _ in 0..60 {
        let t = Instant::now();
        match publish(&writer, grid.grid_map(t0 + k, "odom"), topic).unwrap() {
            true => sent += 1,
            false => dropped += 1,
        }
        worst = worst.max(t.elapsed());
        k += 1;
        std::thread::sleep(Duration::from_millis(33));
    }
    eprintln!("stalled planner: {sent} maps sent, {dropped} dropped, slowest publish {worst:?}");
    assert!(sent <= LATEST_MAP_HISTORY, "{sent} maps past the window");
    assert_eq!(sent + dropped, 60);
    // dropped at once, never waited for: the writer's QoS (robot/network.rs's unit test);
    // here only that no publish hung
    assert!(
        worst < Duration::from_secs(5),
        "a publish hung for {worst:?}"
    );
    // SAFETY: as above.
    unsafe { libc::kill(peer.0.id() as i32, libc::SIGCONT) };
    let resumed = t0 + k;
    let t = Instant::now();
    while newest(&got).is_none_or(|n| n < resumed) && t.elapsed() < Duration::from_secs(20) {
        publish(&writer, grid.grid_map(t0 + k, "odom"), topic).unwrap();
        k += 1;
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(peer);
    assert!(
        newest(&got).is_some_and(|n| n >= resumed),
        "the resumed planner got no new map in {:?}",
        t.elapsed()
    );
    eprintln!("the resumed planner had a new map after {:?}", t.elapsed());
}

/// `--foxglove`: a Foxglove WebSocket client sees the channels advertised with their ROS 2
/// schemas and receives the node's cost image (CDR) while a walk plays.
#[test]
fn a_foxglove_client_receives_the_cost_image() {
    if !in_loopback_namespace("a_foxglove_client_receives_the_cost_image") {
        return;
    }
    use tungstenite::Message;
    use tungstenite::client::IntoClientRequest;
    let d = scratch("foxglove");
    let f = tiny_walk(&d);
    let dom = domain(5);
    let node = Proc::start(
        &strs(&node_args(
            &f,
            &["--foxglove", "127.0.0.1:0", "--queue", "100"],
        )),
        &dom,
    );
    assert!(
        node.wait_for_line("live view for Foxglove on ws://", Duration::from_secs(30)),
        "{}",
        node.stderr()
    );
    let log = node.stderr();
    let url = log
        .lines()
        .find_map(|l| l.split_whitespace().find(|w| w.starts_with("ws://")))
        .unwrap()
        .to_string();
    let mut req = url.as_str().into_client_request().unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, _) = tungstenite::connect(req).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    }
    let _play = Proc::start(&["play", f.walk.as_str()], &dom);
    let t = Instant::now();
    let mut cost_channel = None;
    let mut got = None;
    while got.is_none() && t.elapsed() < Duration::from_secs(40) {
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => {
                continue;
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::TimedOut => {
                continue;
            }
            Err(e) => panic!("websocket: {e}"),
        };
        match msg {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    for c in v["channels"].as_array().unwrap() {
                        if c["topic"] == "/stepp/cost" {
                            assert_eq!(c["encoding"], "cdr");
                            assert_eq!(c["schemaName"], "sensor_msgs/msg/Image");
                            assert!(c["schema"].as_str().unwrap().contains("uint32 height"));
                            let id = c["id"].as_u64().unwrap();
                            cost_channel = Some(id);
                            let sub = serde_json::json!({"op": "subscribe",
                                "subscriptions": [{"id": 7, "channelId": id}]});
                            ws.send(Message::text(sub.to_string())).unwrap();
                        }
                    }
                }
            }
            Message::Binary(b) if b.first() == Some(&1) => {
                assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7);
                let stamp = u64::from_le_bytes(b[5..13].try_into().unwrap());
                let img = Image::decode(
                    &mut stepp::data::cdr::CdrReader::new(&b[13..], "foxglove").unwrap(),
                )
                .unwrap();
                got = Some((stamp, img));
            }
            _ => {}
        }
    }
    assert!(cost_channel.is_some(), "no /stepp/cost channel advertised");
    let (stamp, img) = got.expect("no cost message within 40 s");
    assert_eq!(
        (img.width, img.height, img.encoding.as_str()),
        (64, 48, "32FC1")
    );
    assert_eq!(stamp, img.header.stamp_ns, "logged at the image's stamp");
}

/// Bad settings fail before anything joins the network, naming what was wrong.
#[test]
fn bad_network_settings_fail_clearly() {
    let d = scratch("bad");
    let f = tiny_walk(&d);
    let run = |args: &[&str], env: &[(&str, &str)]| {
        let mut c = Command::new(exe());
        c.args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        let o = c.output().unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let walk = f.walk.as_str();
    let (code, err) = run(&["play", walk], &[("ROS_DOMAIN_ID", "999")]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("ROS_DOMAIN_ID='999' must be a whole number from 0 to 232"),
        "{err}"
    );
    let (code, err) = run(&["play", walk, "--topics", "/nope"], &[]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("has no topic /nope (it has: /camera/camera_info"),
        "{err}"
    );
    // refused by the argument parser (exit 2), before the bag is opened
    let (code, err) = run(&["play", walk, "--rate", "0"], &[]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("'--rate <RATE>'") && err.contains("0 is not a number > 0"),
        "{err}"
    );
    let mut a = node_args(&f, &[]);
    a.push("--namespace".into());
    a.push("no slash".into());
    let (code, err) = run(&strs(&a), &[("ROS_LOCALHOST_ONLY", "1")]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("node name 'stepp' in namespace 'no slash'"),
        "{err}"
    );
}

/// ROS 2 type names on DDS, both ways, and camera_info beside an image topic.
#[test]
fn ros_names_map_to_dds_and_back() {
    use stepp::robot::live::NodeOptions;
    use stepp::robot::network::{dds_type, ros_type};
    assert_eq!(
        dds_type("sensor_msgs/msg/Image").unwrap(),
        "sensor_msgs::msg::dds_::Image_"
    );
    assert_eq!(
        ros_type("nav_msgs::msg::dds_::Odometry_"),
        "nav_msgs/msg/Odometry"
    );
    assert!(dds_type("Image").is_err() && dds_type("a/srv/b/c").is_err());
    assert_eq!(
        NodeOptions::camera_info_beside("/camera/color/image_raw/compressed"),
        "/camera/color/camera_info"
    );
    assert_eq!(
        NodeOptions::camera_info_beside("/cam/image"),
        "/cam/camera_info"
    );
}

/// `stepp node --model none --adapt`: the node learns from the walk as it is played, every
/// frame's `/stepp/adapt` names the model its cost came from, the frames of the untrained
/// start have no cost (NaN) and the later ones have one, and the adapted model is saved on
/// exit.
#[test]
fn the_node_adapts_from_nothing_and_says_which_model_each_cost_came_from() {
    use stepp::data::messages::DiagnosticArray;
    use stepp::robot::writer::{ADAPT_TOPIC, COST_TOPIC};
    if !in_loopback_namespace(
        "the_node_adapts_from_nothing_and_says_which_model_each_cost_came_from",
    ) {
        return;
    }
    let d = scratch("adapt");
    let f = tiny_walk(&d);
    let saved = d.join("adapted.safetensors");
    let dom = domain(21);
    let (net, _clouds) = subscriber(&dom);
    let costs = net
        .reader(COST_TOPIC, Image::SCHEMA, Qos::Reliable(1000))
        .unwrap();
    let adapt = net
        .reader(ADAPT_TOPIC, DiagnosticArray::SCHEMA, Qos::Reliable(1000))
        .unwrap();
    let mut args = adapting_node_args(&f, &["--queue", "1000", "--frames", "30"]);
    let saved_s = saved.to_string_lossy().into_owned();
    args.extend(
        [
            "--holdout-frames",
            "1",
            "--steps-per-s",
            "200",
            "--update-s",
            "0.2",
            "--save-model",
            &saved_s,
        ]
        .map(String::from),
    );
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
    let (mut cost, mut diag) = (
        std::collections::BTreeMap::new(),
        std::collections::BTreeMap::new(),
    );
    let t = Instant::now();
    while (cost.len() < 30 || diag.len() < 30) && t.elapsed() < Duration::from_secs(90) {
        for m in take_all(&costs, COST_TOPIC).unwrap() {
            let mut r = stepp::data::cdr::CdrReader::new(&m.data, "cost").unwrap();
            let img = Image::decode(&mut r).unwrap();
            let nan = img
                .data
                .chunks_exact(4)
                .all(|b| f32::from_le_bytes(b.try_into().unwrap()).is_nan());
            cost.insert(img.header.stamp_ns, nan);
        }
        for m in take_all(&adapt, ADAPT_TOPIC).unwrap() {
            let mut r = stepp::data::cdr::CdrReader::new(&m.data, "adapt").unwrap();
            let a = DiagnosticArray::decode(&mut r).unwrap();
            let v: u64 = a.status[0]
                .values
                .iter()
                .find(|(k, _)| k == "frame_model_version")
                .unwrap()
                .1
                .parse()
                .unwrap();
            diag.insert(a.header.stamp_ns, v);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ps, plog) = play.wait(Duration::from_secs(30), "stepp play");
    assert!(ps.success(), "play: {plog}");
    let (ns, nlog) = node.wait(Duration::from_secs(20), "stepp node");
    assert!(ns.success(), "node: {nlog}");
    assert_eq!(cost.len(), 30, "node: {nlog}");
    assert_eq!(
        cost.keys().collect::<Vec<_>>(),
        diag.keys().collect::<Vec<_>>(),
        "one /stepp/adapt per cost image, same stamps"
    );
    for (t, nan) in &cost {
        assert_eq!(
            *nan,
            diag[t] == 0,
            "frame {t} of model {}: cost {}",
            diag[t],
            if *nan { "unknown" } else { "known" }
        );
    }
    let unknown = cost.values().filter(|n| **n).count();
    assert!(
        unknown > 0 && unknown < 30,
        "{unknown} of 30 frames unknown: the node must learn within the walk\n{nlog}"
    );
    assert!(nlog.contains("adaptation: "), "{nlog}");
    assert!(nlog.contains("adapted model -> "), "{nlog}");
    let m = stepp::autoencoder::Autoencoder::load(&saved).unwrap();
    assert!(
        m.extractor.unwrap()["online"]["rows_added"]
            .as_u64()
            .unwrap()
            > 0
    );
}
