//! `stepp node` as ROS 2 tools and launch files expect a node: rcl's arguments exactly as
//! launch_ros writes them, parameters from flags, `-p` and params files, the namespaced
//! private output names, outputs in the odometry's own frame (or map_frame), the graph
//! (`ros_discovery_info`), `/parameter_events`, `/rosout`, `/diagnostics`, and the
//! parameter services as rmw_fastrtps's and rmw_cyclonedds's clients call them. The peer
//! is Cyclone DDS (pip), in a loopback-only network namespace, as in tests/live.rs.

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::live::*;
use common::*;
use ros2_client::dds::rustdds::{SampleIdentity, SequenceNumber, WriteOptionsBuilder};
use stepp::data::cdr::{CdrReader, CdrWriter};
use stepp::data::messages::TfMessage;
use stepp::robot::network::{Network, Qos, RawCdr, RawReader, RawWriter, take_all, track_matches};
use stepp::robot::ros::interfaces::{read_value, write_parameter, write_strings};
use stepp::robot::ros::params::Value;

/// What `stepp node` prints for `--print-params-file` with these arguments.
fn resolved(args: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(exe()).args(args).output().unwrap();
    let text =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    (o.status.code(), text)
}

/// The value a printed params file gives `name`.
fn value_in(file: &str, name: &str) -> String {
    let key = format!("    {name}: ");
    let line = file
        .lines()
        .find(|l| l.starts_with(&key))
        .unwrap_or_else(|| panic!("no {name} in:\n{file}"));
    line[key.len()..]
        .split(" #")
        .next()
        .unwrap()
        .trim()
        .to_string()
}

/// launch_ros's command line for `Node(package='stepp', executable='stepp',
/// arguments=['node'], name='front_stepp', namespace='robot1', parameters=['stepp.yaml',
/// {...}], remappings=[...])`: `-r __node`, `-r __ns`, the params file, the dict's params
/// file (named after the node), then the remappings.
fn launch_ros_argv(
    stepp_yaml: &str,
    dict_file: &str,
    extra: &[&str],
    remaps: &[&str],
) -> Vec<String> {
    let mut a: Vec<String> = vec!["node".into()];
    a.extend(extra.iter().map(|s| s.to_string()));
    a.extend(
        [
            "--ros-args",
            "-r",
            "__node:=front_stepp",
            "-r",
            "__ns:=/robot1",
            "--params-file",
            stepp_yaml,
            "--params-file",
            dict_file,
        ]
        .map(String::from),
    );
    for r in remaps {
        a.extend(["-r".to_string(), r.to_string()]);
    }
    a
}

/// A flag beats `-p`, which beats the params files; among files the node's full name,
/// `/**` and `/**/name` are matched as rcl matches them; unknown parameters, bad ROS
/// arguments and wrong types fail naming what was wrong; config/stepp.yaml is every
/// parameter with its default (what `--print-params-file` prints with nothing given).
#[test]
fn parameters_come_from_flags_then_p_rules_then_params_files() {
    let d = scratch("params");
    let yaml = d.join("stepp.yaml");
    std::fs::write(
        &yaml,
        "/**:\n  ros__parameters:\n    threshold: 0.1\n    queue: 3\n    overlay: true\n    \
         image_topic: /camera/color/image_raw\n    intrinsics: [100.0, 100.0, 32.0, 24.0, 64.0, 48.0]\n\
         /**/front_stepp:\n  ros__parameters:\n    wait_ms: 250\n\
         /robot1/other:\n  ros__parameters:\n    status_s: 9.0\n",
    )
    .unwrap();
    // launch_ros's file for the dict: named after the node's full name
    let dict = d.join("launch_params_x");
    std::fs::write(
        &dict,
        "/robot1/front_stepp:\n  ros__parameters:\n    queue: 4\n    use_sim_time: true\n",
    )
    .unwrap();
    let (y, l) = (yaml.to_str().unwrap(), dict.to_str().unwrap());
    let argv = launch_ros_argv(
        y,
        l,
        &["--print-params-file", "--threshold", "0.9"],
        &["/camera/color/image_raw:=/front/color/image_raw"],
    );
    let mut with_p = argv.clone();
    with_p.extend(["-p".into(), "queue:=7".into()]);
    let (code, out) = resolved(&strs(&with_p));
    assert_eq!(code, Some(0), "{out}");
    assert_eq!(value_in(&out, "threshold"), "0.9", "the flag wins");
    assert_eq!(value_in(&out, "queue"), "7", "-p beats the files");
    assert_eq!(
        value_in(&out, "use_sim_time"),
        "true",
        "the node's full name"
    );
    assert_eq!(value_in(&out, "wait_ms"), "250.0", "/**/front_stepp");
    assert_eq!(value_in(&out, "overlay"), "true", "/**");
    assert_eq!(
        value_in(&out, "status_s"),
        "5.0",
        "another node's entry is not ours"
    );
    assert_eq!(
        value_in(&out, "intrinsics"),
        "\"100 100 32 24 64 48\"",
        "a list for a flag of numbers"
    );
    // a list parameter (one camera per entry)
    assert_eq!(
        value_in(&out, "image_topic"),
        "[\"/camera/color/image_raw\"]"
    );
    let (_, out) = resolved(&strs(&argv));
    assert_eq!(
        value_in(&out, "queue"),
        "4",
        "the dict's file comes later than stepp.yaml"
    );
    // rejected, naming what
    std::fs::write(
        d.join("typo.yaml"),
        "/**:\n  ros__parameters:\n    thresold: 0.3\n",
    )
    .unwrap();
    let typo = d.join("typo.yaml");
    for (args, says) in [
        (
            vec![
                "node",
                "--ros-args",
                "--params-file",
                typo.to_str().unwrap(),
            ],
            "stepp node has no parameter 'thresold'",
        ),
        (
            vec!["node", "--ros-args", "--foo"],
            "'--foo' is not a ROS argument",
        ),
        (
            vec!["node", "--ros-args", "-p", "queue:=many"],
            "parameter queue (from -p queue) is string",
        ),
        (vec!["node", "--ros-args", "-p", "queue:=-1"], "--queue"),
        (
            vec!["run", "--ros-args", "-r", "a:=b"],
            "--ros-args is for `stepp node` and `stepp play`",
        ),
    ] {
        let mut a = args.clone();
        a.insert(1, "--print-params-file");
        if args[0] == "run" {
            a.remove(1);
        }
        let (code, out) = resolved(&a);
        assert_ne!(code, Some(0), "{args:?}: {out}");
        assert!(out.contains(says), "{args:?}: {out}");
    }
    // the shipped params file: every parameter, its default, a comment
    let (code, defaults) = resolved(&["node", "--print-params-file"]);
    assert_eq!(code, Some(0), "{defaults}");
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/stepp.yaml"))
            .unwrap();
    assert_eq!(
        shipped, defaults,
        "config/stepp.yaml is stale: `stepp node --print-params-file > config/stepp.yaml`"
    );
    for p in [
        "image_topic",
        "model",
        "threshold",
        "overlay",
        "status_s",
        "adapt",
        "map_frame",
        "use_sim_time",
        "queue",
    ] {
        let line = shipped
            .lines()
            .find(|l| l.starts_with(&format!("    {p}: ")))
            .unwrap();
        assert!(line.contains(" # "), "{line}");
    }
}

/// The walk with its odometry in a frame of its own ("slam", so that nothing can pass by
/// assuming `odom`), a ground frame (REP 120's base_footprint, under base_link) and a
/// `map` with the odometry's frame 10 m along its x in it.
fn walk_in_its_own_frames(f: &TinyWalk, d: &Path) -> String {
    let out = d.join("walk-slam.mcap");
    let (from, to) = (b"\x05\x00\x00\x00odom\x00", b"\x05\x00\x00\x00slam\x00");
    copy_bag(Path::new(&f.walk), &out, |topic, data| {
        if topic == "/tf_static" {
            let mut tf = TfMessage::decode(&mut CdrReader::new(data, "tf").unwrap()).unwrap();
            let mut add = |parent: &str, child: &str, x: f64| {
                let mut t = tf.transforms[0].clone();
                t.header.frame_id = parent.into();
                t.child_frame_id = child.into();
                t.transform.position = [x, 0.0, 0.0];
                t.transform.orientation = [0.0, 0.0, 0.0, 1.0];
                tf.transforms.push(t);
            };
            add("base_footprint", "base_link", 0.0);
            add("map", "slam", 10.0);
            return Some(tf.encode());
        }
        let mut v = data.to_vec();
        if let Some(i) = v.windows(from.len()).position(|w| w == from) {
            v[i..i + to.len()].copy_from_slice(to);
        }
        Some(v)
    });
    out.to_string_lossy().into_owned()
}

/// An rmw_fastrtps client: DDS-RPC's enhanced mapping, the request's related-sample-identity
/// naming the client's reply reader, the reply found by its own.
struct FastClient {
    w: RawWriter,
    r: RawReader,
    matched: Mutex<std::collections::HashSet<ros2_client::dds::rustdds::GUID>>,
}

impl FastClient {
    fn new(net: &Network, node: &str, service: &str, kind: &str) -> FastClient {
        let ty = |h: &str| format!("rcl_interfaces::srv::dds_::{kind}_{h}_");
        FastClient {
            w: net
                .dds_writer(
                    &format!("rq{node}/{service}Request"),
                    &ty("Request"),
                    Qos::Reliable(10),
                )
                .unwrap(),
            r: net
                .dds_reader(
                    &format!("rr{node}/{service}Reply"),
                    &ty("Response"),
                    Qos::Reliable(10),
                )
                .unwrap(),
            matched: Mutex::new(Default::default()),
        }
    }

    fn call(&self, body: CdrWriter) -> Vec<u8> {
        let t = Instant::now();
        let mut matched = self.matched.lock().unwrap();
        loop {
            track_matches(&self.w, &mut matched);
            if !matched.is_empty() {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "the service never matched"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        drop(matched);
        let me = SampleIdentity {
            writer_guid: self.r.guid(),
            sequence_number: SequenceNumber::UNKNOWN,
        };
        let opts = WriteOptionsBuilder::new()
            .related_sample_identity(me)
            .build();
        let sent = self
            .w
            .write_with_options(RawCdr(body.buf.into()), opts)
            .unwrap();
        let want = SampleIdentity {
            writer_guid: self.r.guid(),
            sequence_number: sent.sequence_number,
        };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            for m in take_all(&self.r, "reply").unwrap() {
                if m.related == Some(want) {
                    return m.data;
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("no reply naming the request within 10 s");
    }
}

/// The fastrtps-mapped calls: get, a live set, a refused set.
fn call_as_fastrtps(net: &Network, node: &str) -> Vec<String> {
    let mut said = vec![];
    let get = FastClient::new(net, node, "get_parameters", "GetParameters");
    let set = FastClient::new(net, node, "set_parameters", "SetParameters");
    let mut w = CdrWriter::default();
    write_strings(&mut w, &["queue".into(), "image_topic".into()]);
    let reply = get.call(w);
    let mut r = CdrReader::new(&reply, "get").unwrap();
    let n = r.u32().unwrap();
    let vals: Vec<Value> = (0..n).map(|_| read_value(&mut r).unwrap()).collect();
    said.push(format!("get {vals:?}"));
    for (name, v) in [
        ("threshold", Value::Double(0.5)),
        ("size", Value::Integer(1)),
    ] {
        let mut w = CdrWriter::default();
        w.u32(1);
        write_parameter(&mut w, name, &v);
        let reply = set.call(w);
        let mut r = CdrReader::new(&reply, "set").unwrap();
        let _n = r.u32().unwrap();
        let (ok, why) = (r.u8().unwrap(), r.string().unwrap());
        said.push(format!("set {name} {ok} {why}"));
    }
    let mut w = CdrWriter::default();
    write_strings(&mut w, &["threshold".into()]);
    let reply = get.call(w);
    let mut r = CdrReader::new(&reply, "get").unwrap();
    let _n = r.u32().unwrap();
    said.push(format!("get threshold {:?}", read_value(&mut r).unwrap()));
    said
}

/// Lines a child prints on stdout, collected as they come.
fn collect_stdout(child: &mut std::process::Child) -> Arc<Mutex<Vec<String>>> {
    let lines = Arc::new(Mutex::new(vec![]));
    let (l, out) = (lines.clone(), child.stdout.take().unwrap());
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(|l| l.ok()) {
            l.lock().unwrap().push(line);
        }
    });
    lines
}

fn wait_for(lines: &Arc<Mutex<Vec<String>>>, what: &str, limit: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < limit {
        if lines.lock().unwrap().iter().any(|l| l.contains(what)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// The node started with launch_ros's argv (name, namespace, a params file, the dict's
/// params file, remappings; `/tf` remapped into the namespace) and a second one with
/// `--map-frame map`, one walk played into both: what ROS 2 tools would see of it.
#[test]
fn a_node_started_the_way_launch_ros_starts_it_is_a_ros_2_citizen() {
    if !in_loopback_namespace("a_node_started_the_way_launch_ros_starts_it_is_a_ros_2_citizen")
        || !cyclone()
    {
        return;
    }
    let d = scratch("citizen");
    let f = tiny_walk(&d);
    let walk = walk_in_its_own_frames(&f, &d);
    let yaml = d.join("stepp.yaml");
    std::fs::write(
        &yaml,
        format!(
            "/**:\n  ros__parameters:\n    model: {}\n    weights: {}\n    size: 56\n    segments: 12\n    \
             precision: f32\n    image_topic: /camera/color/image_raw\n    depth_topic: /camera/depth/image_raw\n    \
             odom_topic: /odom\n    threshold: 0.4\n    status_s: 1.0\n",
            f.model, f.weights
        ),
    )
    .unwrap();
    let dict = d.join("launch_params_x");
    std::fs::write(
        &dict,
        "/robot1/front_stepp:\n  ros__parameters:\n    use_sim_time: false\n    queue: 1000\n    frames: 30\n",
    )
    .unwrap();
    let dom = domain(41);
    let mut peer = cyclone_peer(
        &["citizen", "/robot1/front_stepp", "jazzy", "60", "30"],
        &dom,
        Some(90),
    )
    .spawn()
    .unwrap();
    let peer_out = collect_stdout(&mut peer);
    assert!(
        wait_for(&peer_out, "ready", Duration::from_secs(20)),
        "the peer did not start"
    );
    let remaps = [
        "/camera/color/image_raw:=/front/color/image_raw",
        "/camera/color/camera_info:=/front/color/camera_info",
        "/tf:=tf",
        "/tf_static:=tf_static",
    ];
    let argv = launch_ros_argv(yaml.to_str().unwrap(), dict.to_str().unwrap(), &[], &remaps);
    let mut node = Proc::start(&strs(&argv), &dom);
    // a second node beside it, in the map frame, named on the command line
    let mut a = node_args(
        &f,
        &[
            "--queue",
            "1000",
            "--frames",
            "30",
            "--map-frame",
            "map",
            "--node-name",
            "mapped",
        ],
    );
    a.extend(
        [
            "--ros-args",
            "-r",
            "/tf:=/robot1/tf",
            "-r",
            "/tf_static:=/robot1/tf_static",
            "-r",
            "/camera/image_raw:=/front/color/image_raw",
            "-r",
            "/camera/camera_info:=/front/color/camera_info",
        ]
        .map(String::from),
    );
    let mut mapped = Proc::start(&strs(&a), &dom);
    for p in [&node, &mapped] {
        assert!(
            p.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            p.stderr()
        );
    }
    let (net, _) = subscriber(&dom);
    let mapped_cloud = net
        .reader(
            "/mapped/cloud",
            stepp::robot::writer::POINTCLOUD2_SCHEMA,
            Qos::Reliable(1000),
        )
        .unwrap();
    let ours_cloud = net
        .reader(
            "/robot1/front_stepp/cloud",
            stepp::robot::writer::POINTCLOUD2_SCHEMA,
            Qos::Reliable(1000),
        )
        .unwrap();
    // the start's parameters first (they go out once the peer has matched), then sets
    assert!(
        wait_for(&peer_out, "event new", Duration::from_secs(15)),
        "no /parameter_events"
    );
    let fast = call_as_fastrtps(&net, "/robot1/front_stepp");
    let mut play = Proc::start(
        &[
            "play",
            &walk,
            "--rate",
            "0.5",
            "--delay-s",
            "1.5",
            "--ros-args",
            "-r",
            "/camera/image_raw:=/front/color/image_raw",
            "-r",
            "/camera/camera_info:=/front/color/camera_info",
            "-r",
            "/tf:=/robot1/tf",
            "-r",
            "/tf_static:=/robot1/tf_static",
        ],
        &dom,
    );
    let (mut ours, mut theirs) = (
        std::collections::BTreeMap::new(),
        std::collections::BTreeMap::new(),
    );
    let t = Instant::now();
    while (ours.len() < 30 || theirs.len() < 30) && t.elapsed() < Duration::from_secs(90) {
        for (r, into) in [(&ours_cloud, &mut ours), (&mapped_cloud, &mut theirs)] {
            for m in take_all(r, "cloud").unwrap() {
                let mut c = CdrReader::new(&m.data, "cloud").unwrap();
                let h = stepp::data::messages::header(&mut c).unwrap();
                let pts = stepp::robot::cloud::decode_pointcloud2(&m.data).unwrap();
                into.insert(h.stamp_ns, (h.frame_id, pts));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ps, plog) = play.wait(Duration::from_secs(30), "stepp play");
    assert!(ps.success(), "play: {plog}");
    let (ns, nlog) = node.wait(Duration::from_secs(20), "the launched node");
    assert!(
        ns.success() && nlog.contains("30 frames published"),
        "{nlog}"
    );
    let (ms, mlog) = mapped.wait(Duration::from_secs(20), "the mapped node");
    assert!(ms.success(), "{mlog}");
    let pout = peer.wait_with_output().unwrap();
    let said = peer_out.lock().unwrap().join("\n") + "\n" + &String::from_utf8_lossy(&pout.stderr);
    assert!(pout.status.success(), "peer:\n{said}\nnode:\n{nlog}");
    let has = |s: &str| said.lines().any(|l| l.starts_with(s));
    // the names and frames
    assert_eq!(ours.len(), 30, "{nlog}");
    for (t, (frame, pts)) in &ours {
        assert_eq!(frame, "slam", "the odometry's own frame at {t}");
        let (mframe, mpts) = &theirs[t];
        assert_eq!(mframe, "map");
        assert_eq!(pts.len(), mpts.len());
        for (a, b) in pts.iter().zip(mpts) {
            assert!(
                (b[0] - a[0] - 10.0).abs() < 1e-3 && (b[1] - a[1]).abs() < 1e-3,
                "{a:?} in map: {b:?}"
            );
        }
    }
    for want in [
        "cloud slam ",
        "costmap slam ",
        "grid_map slam ",
        "cost camera_optical ",
        "camera_info camera_optical ",
    ] {
        assert!(has(want), "{want}:\n{said}");
    }
    let stamps = |kind: &str| -> std::collections::BTreeSet<u64> {
        said.lines()
            .filter_map(|l| l.strip_prefix(kind))
            .filter_map(|l| l.split_whitespace().nth(1)?.parse().ok())
            .collect()
    };
    assert_eq!(
        stamps("cost "),
        stamps("camera_info "),
        "camera_info beside each cost image"
    );
    // the graph: the node, its endpoints as DDS discovered them
    for topic in [
        "cloud",
        "cost",
        "costmap",
        "grid_map",
        "camera_info",
        "overlay",
    ] {
        assert!(
            has(&format!("discovery writer rt/robot1/front_stepp/{topic}")),
            "{topic}:\n{said}"
        );
    }
    assert!(
        has("discovery writer rt/parameter_events") && has("discovery writer rt/diagnostics"),
        "{said}"
    );
    // parameters: the start's values, sets by both mappings, read-only refused
    for want in [
        "event new threshold=0.4",
        "event new queue=1000",
        "event new image_topic=['/camera/color/image_raw']",
        "event new use_sim_time=False",
        "list ",
        "get 1000 False ['/camera/color/image_raw'] False",
        "describe threshold type=3 read_only=False",
        "describe size type=2 read_only=True",
        "set True",
        "set False parameter 'size' is read-only",
        "event changed overlay=True",
        "event changed threshold=0.5",
        "rosout 20 robot1.front_stepp stepp node '/robot1/front_stepp'",
        "diag ",
    ] {
        assert!(has(want), "{want}:\n{said}");
    }
    assert_eq!(
        fast,
        vec![
            "get [Integer(1000), StringArray([\"/camera/color/image_raw\"])]".to_string(),
            "set threshold 1 ".into(),
            format!(
                "set size 0 parameter 'size' is {}",
                stepp::robot::ros::params::READ_ONLY_WHY
            ),
            "get threshold Double(0.5)".into(),
        ]
    );
    // OK while frames flow, WARN before the first and after the last
    let diag = said
        .lines()
        .find(|l| l.starts_with("diag 0 front_stepp: traversability") && l.contains("input rate"))
        .unwrap_or_else(|| panic!("no OK status while the walk played:\n{said}"));
    assert!(
        has("diag 1 front_stepp: traversability | no camera frames"),
        "{said}"
    );
    for key in [
        "input rate /front/color/image_raw (Hz)",
        "processed rate (Hz)",
        "dropped (engine busy)",
        "lost in DDS",
        "latency p50 (ms)",
        "latency p95 (ms)",
        "adaptation",
    ] {
        assert!(diag.contains(key), "{key}: {diag}");
    }
    // the overlay switched on over the service: from the next frame, not before
    let overlays = stamps("overlay ");
    let clouds: Vec<u64> = ours.keys().copied().collect();
    assert!(
        !overlays.is_empty() && overlays.len() < clouds.len(),
        "{} overlays of {} frames",
        overlays.len(),
        clouds.len()
    );
    assert!(!overlays.contains(&clouds[0]), "the first frames had none");
    let first = *overlays.iter().next().unwrap();
    assert!(
        clouds
            .iter()
            .filter(|c| **c >= first)
            .all(|c| overlays.contains(c)),
        "every frame after the set has one"
    );
}

/// ROS_DISTRO=humble (or `--ros-distro humble`, which beats ROS_DISTRO): the same binary
/// lists the node with Humble's 24-byte entity ids; an unknown distribution is refused by
/// name.
#[test]
fn humble_or_jazzy_is_chosen_at_run_time() {
    if !in_loopback_namespace("humble_or_jazzy_is_chosen_at_run_time") || !cyclone() {
        return;
    }
    let d = scratch("distro");
    let f = tiny_walk_of(&d, 4);
    let dom = domain(43);
    // (Jazzy, the default, is what the citizen test above decodes)
    for (env, flag, distro) in [
        ("humble", None, "humble"),
        ("jazzy", Some("humble"), "humble"),
    ] {
        let mut peer = cyclone_peer(&["citizen", "/stepp_play", distro, "6"], &dom, Some(30))
            .spawn()
            .unwrap();
        let out = collect_stdout(&mut peer);
        assert!(wait_for(&out, "ready", Duration::from_secs(20)));
        let mut args = vec!["play", f.walk.as_str(), "--loop", "--delay-s", "0"];
        if let Some(fl) = flag {
            args.extend(["--ros-distro", fl]);
        }
        let play = Proc::start_with_env(&args, &dom, &[("ROS_DISTRO", env)]);
        let o = peer.wait_with_output().unwrap();
        play.interrupt();
        let said = out.lock().unwrap().join("\n") + &String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.success(),
            "{env} {flag:?}:\n{said}\n{}",
            play.stderr()
        );
        let line = said
            .lines()
            .find(|l| l.starts_with("discovery 0 readers"))
            .unwrap_or_else(|| panic!("{said}"));
        let writers: usize = line.split_whitespace().nth(3).unwrap().parse().unwrap();
        assert!(
            writers >= 5,
            "play's writers and ros_discovery_info's: {line}"
        );
    }
    let (code, err) = resolved(&["play", f.walk.as_str(), "--ros-distro", "foxy"]);
    assert_eq!(code, Some(1));
    assert!(err.contains("--ros-distro=foxy"), "{err}");
}

/// `--adapt` without `--camera-height`: the height comes from TF, base_footprint to the
/// camera (REP 120), and the node learns; without that TF it says what it waits for.
#[test]
fn adaptation_takes_the_ground_from_tf() {
    if !in_loopback_namespace("adaptation_takes_the_ground_from_tf") {
        return;
    }
    let d = scratch("ground");
    let f = tiny_walk_of(&d, 12);
    let walk = walk_in_its_own_frames(&f, &d);
    let dom = domain(45);
    let mut args = adapting_node_args(&f, &["--queue", "1000", "--frames", "12"]);
    let i = args.iter().position(|a| a == "--camera-height").unwrap();
    args.drain(i..i + 2);
    let mut node = Proc::start(&strs(&args), &dom);
    let mut blind = adapting_node_args(&f, &["--ground-frame", "nowhere", "--node-name", "blind"]);
    let i = blind.iter().position(|a| a == "--camera-height").unwrap();
    blind.drain(i..i + 2);
    let blind = Proc::start(&strs(&blind), &dom);
    for p in [&node, &blind] {
        assert!(
            p.wait_for_line("stepp node", Duration::from_secs(30)),
            "{}",
            p.stderr()
        );
    }
    let mut play = Proc::start(&["play", &walk, "--rate", "0.5", "--delay-s", "1.5"], &dom);
    let (ps, plog) = play.wait(Duration::from_secs(30), "stepp play");
    assert!(ps.success(), "{plog}");
    let (ns, nlog) = node.wait(Duration::from_secs(30), "stepp node");
    assert!(
        ns.success() && nlog.contains("12 frames published"),
        "{nlog}"
    );
    assert!(
        nlog.contains(
            "the camera ('camera_optical') is 1.600 m above the ground ('base_footprint', from TF)"
        ),
        "{nlog}"
    );
    assert!(
        blind.wait_for_line(
            "waiting: no TF from 'nowhere' to the camera's frame 'camera_optical'",
            Duration::from_secs(5)
        ),
        "{}",
        blind.stderr()
    );
    blind.interrupt();
}

/// The checkout is a ROS 2 package: colcon (colcon-core, colcon-ros-cargo from PyPI)
/// discovers it as `ament_cargo`, and `colcon build` (colcon-ros-cargo running
/// cargo-ament-build) installs lib/stepp/stepp, the ament index entry, package.xml, the
/// launch file and the params file, and the setup scripts that `source` needs.
#[test]
fn the_checkout_is_a_ros_2_package() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let xml = std::fs::read_to_string(repo.join("package.xml")).unwrap();
    assert!(
        xml.contains("<name>stepp</name>") && xml.contains("<build_type>ament_cargo</build_type>")
    );
    let launch = std::fs::read_to_string(repo.join("launch/stepp.launch.py")).unwrap();
    for arg in [
        "\"name\"",
        "\"namespace\"",
        "\"params_file\"",
        "\"image_topic\"",
        "\"depth_topic\"",
    ] {
        assert!(
            launch.contains(&format!("DeclareLaunchArgument(\n            {arg}"))
                || launch.contains(&format!("DeclareLaunchArgument({arg}")),
            "{arg}"
        );
    }
    let colcon = std::env::var("STEPP_COLCON").unwrap_or_else(|_| "colcon".into());
    let ament_build = Command::new("cargo")
        .args(["ament-build", "--help"])
        .output();
    let has = Command::new(&colcon)
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
        && ament_build.is_ok_and(|o| o.status.success());
    if !has {
        skip(
            Need::Colcon,
            "colcon (colcon-core, colcon-ros-cargo) or cargo-ament-build is not installed",
        );
        return;
    }
    let ws = scratch("colcon");
    std::os::unix::fs::symlink(repo, ws.join("stepp")).unwrap();
    let o = Command::new(&colcon)
        .args(["list", "--base-paths"])
        .arg(&ws)
        .current_dir(&ws)
        .output()
        .unwrap();
    let listed = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && listed.contains("stepp") && listed.contains("ament_cargo)"),
        "{listed}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // `colcon build` as a user runs it, with one stand-in: `cargo build` (a full build of
    // stepp takes 20 minutes on this machine) copies this suite's binary where cargo would
    // put it; every other cargo command, cargo-ament-build included, is the real one
    let shim = ws.join("shim");
    std::fs::create_dir_all(&shim).unwrap();
    let real = String::from_utf8(
        Command::new("sh")
            .args(["-c", "command -v cargo"])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    std::fs::write(
        shim.join("cargo"),
        format!(
            "#!/bin/sh\nif [ \"$1\" = build ]; then\n  t=target; prev=\n  for a in \"$@\"; do [ \"$prev\" = --target-dir ] && t=$a; prev=$a; done\n  \
             mkdir -p \"$t/debug\" && exec cp {} \"$t/debug/stepp\"\nfi\nexec {} \"$@\"\n",
            exe(),
            real.trim()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(shim.join("cargo"), std::fs::Permissions::from_mode(0o755)).unwrap();
    let path = format!(
        "{}:{}",
        shim.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let o = Command::new(&colcon)
        .args(["build", "--base-paths"])
        .arg(&ws)
        .arg("--build-base")
        .arg(ws.join("build"))
        .arg("--install-base")
        .arg(ws.join("install"))
        .args(["--event-handlers", "console_direct-"])
        .current_dir(&ws)
        .env("PATH", path)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && log.contains("Finished <<< stepp"),
        "colcon build:\n{log}"
    );
    let install = ws.join("install/stepp");
    for p in [
        "lib/stepp/stepp",
        "share/ament_index/resource_index/packages/stepp",
        "share/stepp/package.xml",
        "share/stepp/launch/stepp.launch.py",
        "share/stepp/config/stepp.yaml",
        "../setup.sh",
    ] {
        assert!(install.join(p).is_file(), "{p} not installed");
    }
    let o = Command::new(install.join("lib/stepp/stepp"))
        .args(["node", "--help"])
        .output()
        .unwrap();
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("--map-frame"));
}
