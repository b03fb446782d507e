//! What the live-network tests share: running a test in a private loopback-only network
//! namespace, child processes whose stderr is watched, the tiny walk's node and model
//! arguments, a cloud subscriber.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::{TinyWalk, gpu, namespaces};
use stepp::data::bag::Bag;
use stepp::robot::cloud::decode_pointcloud2;
use stepp::robot::network::{Network, NetworkOptions, Qos, RawReader};
use stepp::robot::writer::{CLOUD_TOPIC, POINTCLOUD2_SCHEMA};

pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_stepp")
}

pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("stepp-live-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// True inside the namespace; outside, re-runs test `name` in a fresh loopback-only
/// network namespace and asserts that it passed (false: the caller returns).
pub fn in_loopback_namespace(name: &str) -> bool {
    if std::env::var_os("STEPP_IN_NETNS").is_some() {
        return true;
    }
    if gpu().is_none() {
        return false;
    }
    if !namespaces() {
        return false;
    }
    let test = std::env::current_exe().unwrap();
    let out = Command::new("timeout")
        .args(["300", "unshare", "-n", "sh", "-c"])
        .arg("ip link set lo up && exec \"$0\" --exact \"$1\" --nocapture --test-threads 1")
        .arg(&test)
        .arg(name)
        .env("STEPP_IN_NETNS", "1")
        .output()
        .unwrap();
    let log =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{name} in a private network:\n{log}");
    assert!(
        log.contains("1 passed"),
        "{name} did not run in the namespace:\n{log}"
    );
    false
}

/// A domain of its own per test (the namespace already isolates; this keeps it so when
/// someone runs the inner test directly on a shared network).
pub fn domain(salt: u16) -> String {
    ((std::process::id() as u16)
        .wrapping_mul(31)
        .wrapping_add(salt)
        % 200
        + 10)
        .to_string()
}

/// A child process whose stderr lines are collected as they come.
pub struct Proc {
    pub child: Child,
    pub err: Arc<Mutex<String>>,
}

impl Proc {
    pub fn start(args: &[&str], domain: &str) -> Proc {
        Self::start_with_env(args, domain, &[])
    }

    pub fn start_with_env(args: &[&str], domain: &str, env: &[(&str, &str)]) -> Proc {
        let mut child = Command::new(exe())
            .args(args)
            .env("ROS_DOMAIN_ID", domain)
            .env("ROS_LOCALHOST_ONLY", "1")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let err = Arc::new(Mutex::new(String::new()));
        let (e, stderr) = (err.clone(), child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
                let mut g = e.lock().unwrap();
                g.push_str(&line);
                g.push('\n');
            }
        });
        Proc { child, err }
    }

    pub fn stderr(&self) -> String {
        self.err.lock().unwrap().clone()
    }

    pub fn wait_for_line(&self, needle: &str, limit: Duration) -> bool {
        let t = Instant::now();
        while t.elapsed() < limit {
            if self.stderr().contains(needle) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }

    /// Exit status within `limit`, else it is killed and the test fails.
    pub fn wait(&mut self, limit: Duration, what: &str) -> (std::process::ExitStatus, String) {
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                let mut out = String::new();
                if let Some(mut o) = self.child.stdout.take() {
                    use std::io::Read;
                    o.read_to_string(&mut out).unwrap();
                }
                std::thread::sleep(Duration::from_millis(50));
                return (s, out + &self.stderr());
            }
            if t.elapsed() > limit {
                let _ = self.child.kill();
                panic!("{what} did not exit within {limit:?}:\n{}", self.stderr());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn interrupt(&self) {
        self.signal(libc::SIGINT);
    }

    pub fn terminate(&self) {
        self.signal(libc::SIGTERM);
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn model_args(f: &TinyWalk) -> Vec<String> {
    [
        "--model",
        f.model.as_str(),
        "--weights",
        f.weights.as_str(),
        "--size",
        "56",
        "--segments",
        "12",
        "--precision",
        "f32",
    ]
    .map(String::from)
    .to_vec()
}

pub fn node_args(f: &TinyWalk, extra: &[&str]) -> Vec<String> {
    let mut a = vec!["node".to_string()];
    a.extend(model_args(f));
    a.extend(
        [
            "--image-topic",
            "/camera/image_raw",
            "--depth-topic",
            "/camera/depth/image_raw",
            "--odom-topic",
            "/odom",
            "--status-s",
            "1",
        ]
        .map(String::from),
    );
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// `node_args` for a node learning from nothing (`--model none --adapt`) on the tiny walk:
/// camera 1.6 m up, a 20-frame horizon (2 s ahead: a shorter future path falls below the
/// tiny walk's image), every frame giving rows, training from 2 rows.
pub fn adapting_node_args(f: &TinyWalk, extra: &[&str]) -> Vec<String> {
    let mut a = node_args(f, extra);
    let m = a.iter().position(|x| x == "--model").unwrap();
    a[m + 1] = "none".into();
    a.extend(
        [
            "--adapt",
            "--camera-height",
            "1.6",
            "--adapt-horizon-frames",
            "20",
            "--adapt-stride",
            "1",
            "--adapt-min-rows",
            "2",
        ]
        .map(String::from),
    );
    a
}

pub fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

/// (stamp, points) of every /stepp/cloud message `stepp run` writes for the walk.
pub fn run_clouds(f: &TinyWalk, d: &Path) -> Vec<(u64, Vec<[f32; 4]>)> {
    let out = d.join("run.mcap");
    let mut a = vec!["run".to_string(), "--bag".into(), f.walk.clone()];
    a.extend(model_args(f));
    a.extend(["--out".to_string(), out.to_str().unwrap().into()]);
    let o = Command::new(exe()).args(&a).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bag = Bag::open(&out).unwrap();
    bag.messages()
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.topic() == CLOUD_TOPIC)
        .map(|m| (m.log_time, decode_pointcloud2(&m.data).unwrap()))
        .collect()
}

pub fn subscriber(domain: &str) -> (Network, RawReader) {
    let net = Network::join(NetworkOptions {
        domain_id: domain.parse().unwrap(),
        localhost_only: true,
        node_name: "stepp_test".into(),
        namespace: "/".into(),
        ..Default::default()
    })
    .unwrap();
    let r = net
        .reader(CLOUD_TOPIC, POINTCLOUD2_SCHEMA, Qos::Reliable(1000))
        .unwrap();
    (net, r)
}

pub fn cloud_stamp(data: &[u8]) -> u64 {
    let mut r = stepp::data::cdr::CdrReader::new(data, "cloud").unwrap();
    stepp::data::messages::header(&mut r).unwrap().stamp_ns
}

/// Whether python3 has Cyclone DDS; where not, the calling test is recorded as skipped.
pub fn cyclone() -> bool {
    let has = Command::new("python3")
        .args(["-c", "import cyclonedds.domain"])
        .status()
        .is_ok_and(|s| s.success());
    if !has {
        super::skip(
            super::Need::Cyclone,
            "python3 cannot import cyclonedds (pip install cyclonedds)",
        );
    }
    has
}

/// `scripts/cyclone_peer.py` with `args`, on domain `dom`, killed after `limit_s` seconds
/// (None: python3 itself is the child, for signals; the script has its own deadline).
pub fn cyclone_peer(args: &[&str], dom: &str, limit_s: Option<u32>) -> Command {
    let mut c = match limit_s {
        Some(s) => {
            let mut c = Command::new("timeout");
            c.args([s.to_string().as_str(), "python3"]);
            c
        }
        None => Command::new("python3"),
    };
    c.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/cyclone_peer.py"))
        .args(args)
        .env("ROS_DOMAIN_ID", dom)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}
