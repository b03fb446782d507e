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
        "no DINOv2 weights found in {:?}; download one of: {}; or pass --weights PATH, or --seeded-weights to run with seeded random weights",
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
