//! `weights/manifest.json`: the weight files stepp knows, and the default lookup.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub const MANIFEST: &str = include_str!("../../weights/manifest.json");

fn manifest() -> serde_json::Value {
    serde_json::from_str(MANIFEST).expect("weights/manifest.json is valid JSON (tested)")
}

/// Folders searched for weights: $STEPP_WEIGHTS_DIR, ./weights, then the source tree's.
pub fn search_dirs() -> Vec<PathBuf> {
    let mut dirs = vec![];
    if let Ok(d) = std::env::var("STEPP_WEIGHTS_DIR") {
        dirs.push(PathBuf::from(d));
    }
    dirs.push(PathBuf::from("weights"));
    dirs.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("weights"));
    dirs
}

/// The DINOv2 weights to use: `explicit`, else $STEPP_WEIGHTS, else the first manifest
/// backbone present in a search folder; none -> an error saying where to download one.
pub fn backbone_path(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        if !p.exists() {
            return Err(Error::io(
                p,
                std::io::Error::new(std::io::ErrorKind::NotFound, "weights file not found"),
            ));
        }
        return Ok(p.to_path_buf());
    }
    if let Ok(p) = std::env::var("STEPP_WEIGHTS") {
        return backbone_path(Some(Path::new(&p)));
    }
    let m = manifest();
    let entries = m["backbones"].as_array().cloned().unwrap_or_default();
    for dir in search_dirs() {
        for e in &entries {
            let p = dir.join(e["file"].as_str().unwrap_or_default());
            if p.exists() {
                return Ok(p);
            }
        }
    }
    let hints: Vec<String> = entries
        .iter()
        .map(|e| {
            format!(
                "{} from {}",
                e["file"].as_str().unwrap_or(""),
                e["url"].as_str().unwrap_or("")
            )
        })
        .collect();
    Err(Error::Input(format!(
        "no DINOv2 weights found in {:?}; `stepp weights fetch dinov2_vits14` downloads the paper's (or get one of: {}); or pass --weights PATH, or --seeded-weights to run with seeded random weights",
        search_dirs(),
        hints.join("; ")
    )))
}

/// Known sha256 of an autoencoder checkpoint file name, if the manifest lists it.
pub fn known_sha256(file_name: &str) -> Option<String> {
    manifest()["autoencoders"]
        .as_array()?
        .iter()
        .find(|e| e["file"].as_str() == Some(file_name))
        .and_then(|e| e["sha256"].as_str().map(|s| s.to_string()))
}

/// What a manifest entry holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Backbone,
    Autoencoder,
}

impl Kind {
    pub fn what(self) -> &'static str {
        match self {
            Kind::Backbone => "DINOv2 backbone weights",
            Kind::Autoencoder => "a STEPP autoencoder checkpoint",
        }
    }
}

/// One file to download: from `url` to `file` (relative to the weights folder).
#[derive(Clone, Debug)]
pub struct Download {
    pub url: String,
    pub file: String,
}

/// A manifest entry: a backbone or an autoencoder, the files it is made of (the first is
/// the one the loader opens) and, where known, the first file's sha256.
#[derive(Clone, Debug)]
pub struct Entry {
    pub name: String,
    pub kind: Kind,
    pub download: Vec<Download>,
    pub sha256: Option<String>,
    pub size_mib: Option<f64>,
}

/// Every entry of the manifest, backbones first.
pub fn entries() -> Vec<Entry> {
    let m = manifest();
    let mut out = vec![];
    for (key, kind) in [
        ("backbones", Kind::Backbone),
        ("autoencoders", Kind::Autoencoder),
    ] {
        for e in m[key].as_array().cloned().unwrap_or_default() {
            let download = e["download"]
                .as_array()
                .cloned()
                .unwrap_or_default()
                .iter()
                .map(|d| Download {
                    url: d["url"].as_str().unwrap_or_default().to_string(),
                    file: d["file"].as_str().unwrap_or_default().to_string(),
                })
                .collect();
            out.push(Entry {
                name: e["name"].as_str().unwrap_or_default().to_string(),
                kind,
                download,
                sha256: e["sha256"].as_str().map(String::from),
                size_mib: e["size_mib"].as_f64(),
            });
        }
    }
    out
}

/// The entries named, or an error listing the known names.
pub fn find(names: &[String]) -> Result<Vec<Entry>> {
    let all = entries();
    names
        .iter()
        .map(|n| {
            all.iter().find(|e| &e.name == n).cloned().ok_or_else(|| {
                let known: Vec<&str> = all.iter().map(|e| e.name.as_str()).collect();
                Error::Input(format!(
                    "no weights named '{n}' in the manifest (known: {})",
                    known.join(", ")
                ))
            })
        })
        .collect()
}

/// What `stepp weights fetch` gets with no names: the paper's backbone and the authors'
/// checkpoint trained on all their data.
pub const DEFAULT_FETCH: [&str; 2] = ["dinov2_vits14", "stepp-all"];

/// Where fetched weights go: `explicit` (`--dir`), else $STEPP_WEIGHTS_DIR, else `weights/`.
pub fn fetch_dir(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("STEPP_WEIGHTS_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("weights"))
}

/// The first folder of `search_dirs` holding all of an entry's files, if any.
pub fn present(entry: &Entry) -> Option<PathBuf> {
    search_dirs()
        .into_iter()
        .find(|d| entry.download.iter().all(|f| d.join(&f.file).exists()))
}
