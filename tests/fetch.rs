//! `stepp weights fetch` against a local HTTP server (loopback only, in the test): a
//! truncated transfer is resumed with HTTP Range, a corrupted or wrong-shape file is
//! refused and removed, an unreachable mirror fails clearly within a bounded time.

mod common;

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

const BACKBONE_PATH: &str = "/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth";

/// A tiny HTTP/1.1 file server: GET with optional `Range: bytes=N-`. `truncate` makes the
/// first response of each path stop halfway (Content-Length still the whole file).
struct Server {
    url: String,
    files: Arc<Mutex<HashMap<String, Vec<u8>>>>,
    requests: Arc<Mutex<Vec<String>>>,
}

fn serve(truncate: bool, silent: bool) -> Server {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", l.local_addr().unwrap());
    let files: Arc<Mutex<HashMap<String, Vec<u8>>>> = Arc::default();
    let requests: Arc<Mutex<Vec<String>>> = Arc::default();
    let (f, r) = (files.clone(), requests.clone());
    let served = Arc::new(AtomicUsize::new(0));
    std::thread::spawn(move || {
        for conn in l.incoming() {
            let Ok(mut s) = conn else { continue };
            let (f, r, served) = (f.clone(), r.clone(), served.clone());
            std::thread::spawn(move || {
                let mut rd = BufReader::new(s.try_clone().unwrap());
                let mut line = String::new();
                if rd.read_line(&mut line).is_err() {
                    return;
                }
                let path = line.split_whitespace().nth(1).unwrap_or("").to_string();
                let mut from = 0usize;
                loop {
                    let mut h = String::new();
                    if rd.read_line(&mut h).is_err() || h.trim().is_empty() {
                        break;
                    }
                    if let Some(v) = h.to_ascii_lowercase().strip_prefix("range: bytes=") {
                        from = v.trim().trim_end_matches('-').parse().unwrap_or(0);
                    }
                }
                r.lock().unwrap().push(format!("{path} from {from}"));
                if silent {
                    std::thread::sleep(Duration::from_secs(60));
                    return;
                }
                let Some(body) = f.lock().unwrap().get(&path).cloned() else {
                    let _ = s.write_all(
                        b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
                    );
                    return;
                };
                let part = &body[from.min(body.len())..];
                let head = if from > 0 {
                    format!(
                        "HTTP/1.1 206 Partial Content\r\nContent-Length: {}\r\nContent-Range: bytes {from}-{}/{}\r\nConnection: close\r\n\r\n",
                        part.len(),
                        body.len() - 1,
                        body.len()
                    )
                } else {
                    format!(
                        "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                        part.len()
                    )
                };
                let _ = s.write_all(head.as_bytes());
                let first = served.fetch_add(1, Ordering::SeqCst) == 0;
                let n = if truncate && first {
                    part.len() / 2
                } else {
                    part.len()
                };
                let _ = s.write_all(&part[..n]);
                let _ = s.flush();
            });
        }
    });
    Server {
        url,
        files,
        requests,
    }
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("stepp-fetch-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn stepp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stepp"))
        .args(args)
        .env_remove("STEPP_WEIGHTS_MIRROR")
        .env_remove("STEPP_WEIGHTS_DIR")
        .output()
        .unwrap()
}

/// `stepp weights fetch NAME --dir DIR --mirror MIRROR EXTRA...`
fn fetch(name: &str, dir: &str, mirror: &str, extra: &[&str]) -> Output {
    let mut a = vec!["weights", "fetch", name, "--dir", dir, "--mirror", mirror];
    a.extend_from_slice(extra);
    stepp(&a)
}

fn log(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout)
}

fn sha(b: &[u8]) -> String {
    Sha256::digest(b)
        .iter()
        .map(|x| format!("{x:02x}"))
        .collect()
}

/// Every file left under `d`, staging folder included.
fn files_under(d: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(d).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn a_truncated_transfer_is_resumed_and_the_file_checked() {
    let weights = std::fs::read(common::fixture("backbone/tiny_reg/model.pth")).unwrap();
    let srv = serve(true, false);
    srv.files
        .lock()
        .unwrap()
        .insert(BACKBONE_PATH.into(), weights.clone());
    let d = scratch("resume");
    let dir = d.to_str().unwrap();
    let o = fetch("dinov2_vits14", dir, &srv.url, &[]);
    assert!(o.status.success(), "{}", log(&o));
    let got = std::fs::read(d.join("dinov2_vits14_pretrain.pth")).unwrap();
    assert!(
        got == weights,
        "the fetched file differs from the served one"
    );
    let text = log(&o);
    assert!(
        text.contains(&format!("sha256 {}", sha(&weights))),
        "{text}"
    );
    assert!(text.contains("resuming"), "{text}");
    let reqs = srv.requests.lock().unwrap().clone();
    assert_eq!(
        reqs.len(),
        2,
        "one truncated request, one resumed: {reqs:?}"
    );
    assert_eq!(
        reqs[1],
        format!("{BACKBONE_PATH} from {}", weights.len() / 2)
    );
    assert_eq!(
        files_under(&d),
        vec![d.join("dinov2_vits14_pretrain.pth")],
        "nothing else left"
    );
    // fetched again: present, checked, not downloaded
    let o = fetch("dinov2_vits14", dir, &srv.url, &[]);
    assert!(
        o.status.success() && log(&o).contains("already present, checked"),
        "{}",
        log(&o)
    );
    assert_eq!(srv.requests.lock().unwrap().len(), 2);
}

#[test]
fn a_corrupted_or_wrong_shape_file_is_refused_and_removed() {
    let srv = serve(false, false);
    // a checkpoint where backbone weights belong: the backbone loader refuses it
    let d = scratch("wrong");
    let model = d.join("ae.safetensors");
    stepp::autoencoder::Autoencoder::seeded(&[64, 32, 64])
        .save(&model)
        .unwrap();
    srv.files
        .lock()
        .unwrap()
        .insert(BACKBONE_PATH.into(), std::fs::read(&model).unwrap());
    std::fs::remove_file(&model).unwrap();
    let dir = d.to_str().unwrap();
    let o = fetch("dinov2_vits14", dir, &srv.url, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", log(&o));
    assert!(
        log(&o).contains("dinov2_vits14: refused and removed: dinov2_vits14_pretrain.pth does not load as DINOv2 backbone weights"),
        "{}",
        log(&o)
    );
    assert!(
        files_under(&d).is_empty(),
        "left behind: {:?}",
        files_under(&d)
    );
    // a pinned checkpoint with one byte flipped: the sha256 refuses it
    let Some(real) =
        common::upstream_checkpoint("all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth")
    else {
        eprintln!("skipping the sha256 half: ../shared/weights/stepp-upstream is absent");
        return;
    };
    let mut bytes = std::fs::read(real).unwrap();
    let path = "/RPL-CS-UCL/STEPP-Code/raw/3f1fe26/checkpoints/all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth";
    srv.files.lock().unwrap().insert(path.into(), bytes.clone());
    let o = fetch("stepp-all", dir, &srv.url, &[]);
    assert!(
        o.status.success(),
        "the real checkpoint matches its pin: {}",
        log(&o)
    );
    std::fs::remove_dir_all(&d).unwrap();
    std::fs::create_dir_all(&d).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    srv.files.lock().unwrap().insert(path.into(), bytes);
    let o = fetch("stepp-all", dir, &srv.url, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        log(&o).contains("the manifest pins dced8595"),
        "{}",
        log(&o)
    );
    assert!(
        files_under(&d).is_empty(),
        "left behind: {:?}",
        files_under(&d)
    );
}

#[test]
fn an_unreachable_or_silent_mirror_fails_clearly_in_bounded_time() {
    let d = scratch("unreachable");
    let dir = d.to_str().unwrap();
    // nothing listens on a port we just closed
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mirror = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    let o = fetch("dinov2_vits14", dir, &mirror, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        log(&o).contains(&format!("downloading {mirror}{BACKBONE_PATH}")),
        "{}",
        log(&o)
    );
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "took {:?}",
        t.elapsed()
    );
    // a server that accepts and never answers: the response timeout ends each attempt
    let srv = serve(false, true);
    let t = Instant::now();
    let o = fetch("dinov2_vits14", dir, &srv.url, &["--timeout-s", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", log(&o));
    assert!(log(&o).contains("attempt 3"), "{}", log(&o));
    assert!(
        t.elapsed() < Duration::from_secs(15),
        "took {:?}",
        t.elapsed()
    );
    assert!(
        files_under(&d)
            .iter()
            .all(|p| !p.ends_with("dinov2_vits14_pretrain.pth"))
    );
}

#[test]
fn the_list_says_what_is_known_present_and_missing() {
    let o = stepp(&["weights", "list"]);
    assert!(o.status.success(), "{}", log(&o));
    let text = log(&o);
    for name in ["dinov2_vits14", "dinov2-small", "stepp-all", "stepp-unreal"] {
        assert!(text.contains(name), "{name} missing from:\n{text}");
    }
    assert!(text.contains("pinned") && (text.contains("missing") || text.contains("yes")));
    let o = stepp(&["weights", "fetch", "no-such-weights"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        log(&o)
            .contains("no weights named 'no-such-weights' in the manifest (known: dinov2_vits14")
    );
}
