//! The training set (the paper's Sec. III-B): for each image of a walk, the superpixels
//! that the future path's footprint touches, and their mean backbone features. Same
//! preprocessing, backbone, SLIC and pooling as inference (`Stepp::segment_features`).
//!
//! On disk a dataset is a folder, appended frame by frame so an interrupted extraction
//! continues where it stopped without duplicating rows:
//! - `features.f32`: rows of `dim` little-endian float32;
//! - `rows.jsonl`: one JSON object per row (bag, stamp_ns, segment, segment_pixels, path_pixels);
//! - `meta.json`: dim, the feature-extractor settings, and the frames done per bag.
//!
//! `features.npy` (N, dim) is written next to them at the end for other tools.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::data::path::FramePath;
use crate::engine::SegmentFeatures;
use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    pub bag: String,
    pub stamp_ns: u64,
    pub segment: u32,
    pub segment_pixels: u32,
    pub path_pixels: u32,
}

pub struct Dataset {
    pub dir: PathBuf,
    pub dim: usize,
    pub extractor: serde_json::Value,
    pub rows: Vec<Row>,
    pub features: Vec<f32>,
    done: BTreeMap<String, BTreeSet<u64>>,
}

fn meta_path(dir: &Path) -> PathBuf {
    dir.join("meta.json")
}

impl Dataset {
    /// Open an existing dataset folder to append to, repairing it first (the rows of an
    /// interrupted append dropped from the files), or start a new one.
    pub fn open_or_create(dir: &Path, dim: usize, extractor: serde_json::Value) -> Result<Dataset> {
        if meta_path(dir).exists() {
            let ds = Self::open(dir)?;
            if ds.dim != dim || ds.extractor != extractor {
                return Err(Error::format(
                    dir,
                    format!(
                        "holds {}-dim features made with {}; this extraction makes {dim}-dim ones with {extractor}: use another --out",
                        ds.dim, ds.extractor
                    ),
                ));
            }
            ds.rewrite_files()?;
            return Ok(ds);
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let ds = Dataset {
            dir: dir.to_path_buf(),
            dim,
            extractor,
            rows: vec![],
            features: vec![],
            done: BTreeMap::new(),
        };
        ds.write_meta()?;
        std::fs::write(dir.join("features.f32"), b"").map_err(|e| Error::io(dir, e))?;
        std::fs::write(dir.join("rows.jsonl"), b"").map_err(|e| Error::io(dir, e))?;
        Ok(ds)
    }

    /// Read a dataset as committed: rows of frames not marked done (an interrupted append,
    /// or one another process is making now) are left out. It writes nothing, so it may read
    /// beside a running extraction (a reader that repaired the files replaced them under the
    /// writer's appends, which then went to the old files: found by the killed-extraction
    /// test, whose poll for the first rows raced the extractor).
    pub fn open(dir: &Path) -> Result<Dataset> {
        let mp = meta_path(dir);
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&mp).map_err(|e| Error::io(&mp, e))?)
                .map_err(|e| Error::format(&mp, format!("not JSON: {e}")))?;
        let dim = meta["dim"]
            .as_u64()
            .filter(|d| (1..=65_536).contains(d))
            .ok_or_else(|| Error::format(&mp, "no feature width 'dim' between 1 and 65536"))?
            as usize;
        let mut done: BTreeMap<String, BTreeSet<u64>> = BTreeMap::new();
        if let Some(d) = meta["frames_done"].as_object() {
            for (bag, stamps) in d {
                done.insert(
                    bag.clone(),
                    stamps
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|v| v.as_u64())
                        .collect(),
                );
            }
        }
        let rp = dir.join("rows.jsonl");
        let text = std::fs::read_to_string(&rp).map_err(|e| Error::io(&rp, e))?;
        let mut rows = vec![];
        for line in text.lines() {
            let v: serde_json::Value = match serde_json::from_str(line) {
                Ok(v) => v,
                Err(_) => break, // a half-written last line
            };
            let row = Row {
                bag: v["bag"].as_str().unwrap_or_default().to_string(),
                stamp_ns: v["stamp_ns"].as_u64().unwrap_or(0),
                segment: v["segment"].as_u64().unwrap_or(0) as u32,
                segment_pixels: v["segment_pixels"].as_u64().unwrap_or(0) as u32,
                path_pixels: v["path_pixels"].as_u64().unwrap_or(0) as u32,
            };
            if !done
                .get(&row.bag)
                .is_some_and(|s| s.contains(&row.stamp_ns))
            {
                break; // rows of an unfinished frame, and nothing after them, are dropped
            }
            rows.push(row);
        }
        let fp = dir.join("features.f32");
        let bytes = std::fs::read(&fp).map_err(|e| Error::io(&fp, e))?;
        let need = rows
            .len()
            .checked_mul(dim)
            .and_then(|n| n.checked_mul(4))
            .ok_or_else(|| Error::format(&mp, format!("dim {dim} is not a feature width")))?;
        if bytes.len() < need {
            return Err(Error::format(
                &fp,
                format!(
                    "holds {} bytes, its {} rows need {need}",
                    bytes.len(),
                    rows.len()
                ),
            ));
        }
        let features: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes[..need]);
        let ds = Dataset {
            dir: dir.to_path_buf(),
            dim,
            extractor: meta["extractor"].clone(),
            rows,
            features,
            done,
        };
        Ok(ds)
    }

    fn rewrite_files(&self) -> Result<()> {
        let mut lines = String::new();
        for r in &self.rows {
            lines.push_str(&row_json(r));
            lines.push('\n');
        }
        crate::io::write_atomic(&self.dir.join("rows.jsonl"), lines.as_bytes())?;
        crate::io::write_atomic(
            &self.dir.join("features.f32"),
            bytemuck::cast_slice(&self.features),
        )
    }

    fn write_meta(&self) -> Result<()> {
        let done: serde_json::Map<String, serde_json::Value> = self
            .done
            .iter()
            .map(|(b, s)| (b.clone(), serde_json::json!(s.iter().collect::<Vec<_>>())))
            .collect();
        let meta = serde_json::json!({"format": "stepp-dataset-v1", "dim": self.dim, "extractor": self.extractor, "rows": self.rows.len(), "frames_done": done});
        crate::io::write_atomic(
            &meta_path(&self.dir),
            serde_json::to_string_pretty(&meta).unwrap().as_bytes(),
        )
    }

    pub fn is_done(&self, bag: &str, stamp: u64) -> bool {
        self.done.get(bag).is_some_and(|s| s.contains(&stamp))
    }

    /// Append one frame's rows: features, then row records, then mark the frame done.
    pub fn append_frame(
        &mut self,
        bag: &str,
        stamp: u64,
        rows: Vec<Row>,
        features: &[f32],
    ) -> Result<()> {
        let open = |name: &str| {
            let p = self.dir.join(name);
            std::fs::OpenOptions::new()
                .append(true)
                .open(&p)
                .map_err(|e| Error::io(&p, e))
        };
        let mut f = open("features.f32")?;
        f.write_all(bytemuck::cast_slice(features))
            .map_err(|e| Error::io(&self.dir, e))?;
        f.sync_data().map_err(|e| Error::io(&self.dir, e))?;
        let mut r = open("rows.jsonl")?;
        for row in &rows {
            writeln!(r, "{}", row_json(row)).map_err(|e| Error::io(&self.dir, e))?;
        }
        r.sync_data().map_err(|e| Error::io(&self.dir, e))?;
        self.features.extend_from_slice(features);
        self.rows.extend(rows);
        self.done.entry(bag.to_string()).or_default().insert(stamp);
        self.write_meta()
    }

    /// `features.npy` (N, dim) beside the append files.
    pub fn write_npy(&self) -> Result<()> {
        crate::npy::write_f32(
            &self.dir.join("features.npy"),
            &[self.rows.len(), self.dim],
            &self.features,
        )
    }
}

fn row_json(r: &Row) -> String {
    serde_json::json!({"bag": r.bag, "stamp_ns": r.stamp_ns, "segment": r.segment, "segment_pixels": r.segment_pixels, "path_pixels": r.path_pixels}).to_string()
}

/// The segments a footprint touches: (segment, path pixels in it), for present segments.
/// Path pixels are at camera resolution; labels at the SLIC resolution (nearest mapping).
pub fn walked_segments(
    seg: &SegmentFeatures,
    path: &FramePath,
    cam_w: usize,
    cam_h: usize,
) -> Vec<(u32, u32)> {
    let s = seg.size;
    let mut hits: BTreeMap<u32, u32> = BTreeMap::new();
    let pixels: Vec<[u32; 2]> = if path.pixels.is_empty() {
        path.points
            .iter()
            .map(|p| [p[0] as u32, p[1] as u32])
            .collect()
    } else {
        path.pixels.clone()
    };
    for p in pixels {
        let sx = (p[0] as usize * s / cam_w).min(s - 1);
        let sy = (p[1] as usize * s / cam_h).min(s - 1);
        let l = seg.labels[sy * s + sx];
        if (l as usize) < seg.count && seg.cells[l as usize] > 0 {
            *hits.entry(l).or_default() += 1;
        }
    }
    hits.into_iter().collect()
}

/// A walked superpixel of one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Walked {
    pub segment: u32,
    pub segment_pixels: u32,
    /// Footprint pixels in it.
    pub path_pixels: u32,
}

/// One frame's training rows: the superpixels its footprint touches and their mean
/// features (rows x dim). `stepp extract` and online adaptation both take rows this way.
pub fn walked_rows(
    seg: &SegmentFeatures,
    path: &FramePath,
    cam_w: usize,
    cam_h: usize,
) -> (Vec<Walked>, Vec<f32>) {
    let mut rows = vec![];
    let mut feats = vec![];
    for (s_id, hits) in walked_segments(seg, path, cam_w, cam_h) {
        rows.push(Walked {
            segment: s_id,
            segment_pixels: seg.labels.iter().filter(|&&l| l == s_id).count() as u32,
            path_pixels: hits,
        });
        feats.extend_from_slice(&seg.means[s_id as usize * seg.dim..(s_id as usize + 1) * seg.dim]);
    }
    (rows, feats)
}

/// Extract one walk into `ds`: for each selected image not yet done, the segment features
/// of the superpixels its footprint touches. `progress(done, total, rows)` after each frame
/// (an `Err` from it stops the extraction there, the frames so far committed).
pub fn extract_walk(
    engine: &crate::engine::Stepp,
    walk: &crate::data::walk::Walk,
    paths: &[FramePath],
    ds: &mut Dataset,
    bag_name: &str,
    selected: &[u64],
    mut progress: impl FnMut(usize, usize, usize) -> Result<()>,
) -> Result<()> {
    let todo: std::collections::HashSet<u64> = selected
        .iter()
        .copied()
        .filter(|&t| !ds.is_done(bag_name, t))
        .collect();
    let total = todo.len();
    let mut done = 0;
    walk.for_each_image(1, |_, t, img| {
        if !todo.contains(&t) {
            return Ok(());
        }
        let seg = engine.segment_features(&img)?;
        let path = paths
            .iter()
            .find(|p| p.stamp_ns == t)
            .cloned()
            .unwrap_or_default();
        let (walked, feats) = walked_rows(&seg, &path, img.width, img.height);
        let rows = walked
            .into_iter()
            .map(|w| Row {
                bag: bag_name.to_string(),
                stamp_ns: t,
                segment: w.segment,
                segment_pixels: w.segment_pixels,
                path_pixels: w.path_pixels,
            })
            .collect();
        ds.append_frame(bag_name, t, rows, &feats)?;
        done += 1;
        progress(done, total, ds.rows.len())
    })
}
