//! The STEPP autoencoder (the paper's Sec. III-C): a stack of Linear layers with ReLU
//! between them, trained to reconstruct the features of walked-on segments, so that its
//! reconstruction error measures how unlike walked terrain a segment is.
//!
//! Checkpoints: the authors' PyTorch state dicts (`model.{0,2,..,14}.{weight,bias}`, checked
//! against the sha256 in weights/manifest.json when the file name is a known one) and the
//! project's own safetensors, which also records the architecture, the feature extractor
//! it was trained with and the training-error statistics.

pub mod gpu;
pub mod native;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sha2::Digest;

use crate::error::{Error, Result};
use crate::nn::Linear;
use crate::weights::{TensorMap, manifest, safetensors};

pub const FORMAT: &str = "stepp-autoencoder-v1";

/// Reconstruction-error statistics of walked terrain in frames the model did not train on
/// (the time-split validation frames), for the `calibrated` cost.
#[derive(Clone, Debug, PartialEq)]
pub struct ErrorStats {
    pub mean: f32,
    pub std: f32,
    pub p50: f32,
    pub p95: f32,
    pub count: usize,
    pub rule: Calibration,
}

/// How `calibrated` maps a reconstruction error to a cost.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Calibration {
    /// cost = 0.35 x error / p95, clamped to [0, 1]: the paper's threshold keeps 95% of
    /// held-out walked terrain traversable, and an error 2.9x that of typical walked terrain
    /// costs 1. Robust: one quantile of held-out errors, no assumption of a normal spread.
    P95,
    /// cost = (error - mean) / (3 std): stepp checkpoints written before the P95 rule
    /// (their metadata names no rule) keep the meaning they were written with.
    #[value(name = "mean+3std")]
    MeanThreeStd,
}

impl Calibration {
    pub fn name(self) -> &'static str {
        match self {
            Calibration::P95 => "p95",
            Calibration::MeanThreeStd => "mean+3std",
        }
    }
}

impl ErrorStats {
    pub fn from_errors(errors: &[f32]) -> ErrorStats {
        let n = errors.len().max(1) as f64;
        let mean = errors.iter().map(|&e| e as f64).sum::<f64>() / n;
        let var = errors
            .iter()
            .map(|&e| (e as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        let mut s = errors.to_vec();
        s.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let q = |f: f64| {
            s.get(((s.len() as f64 - 1.0) * f).round() as usize)
                .copied()
                .unwrap_or(0.0)
        };
        ErrorStats {
            mean: mean as f32,
            std: var.sqrt() as f32,
            p50: q(0.5),
            p95: q(0.95),
            count: errors.len(),
            rule: Calibration::P95,
        }
    }
}

#[derive(Clone, Debug)]
pub struct Autoencoder {
    pub layers: Vec<Linear>,
    pub source: PathBuf,
    pub stats: Option<ErrorStats>,
    /// How the training features were made (backbone, input size, precision), as JSON.
    pub extractor: Option<serde_json::Value>,
}

fn sha256_hex(bytes: &[u8]) -> String {
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl Autoencoder {
    /// The paper's architecture with given weights: 384-256-128-64-32-64-128-256-384.
    pub const PAPER_WIDTHS: [usize; 9] = [384, 256, 128, 64, 32, 64, 128, 256, 384];

    /// The paper's architecture with `dim`-wide features at both ends.
    pub fn paper_widths(dim: usize) -> Vec<usize> {
        let mut w = Self::PAPER_WIDTHS.to_vec();
        let n = w.len();
        w[0] = dim;
        w[n - 1] = dim;
        w
    }

    /// Seeded weights of any architecture (tests, benchmarks, examples).
    pub fn seeded(widths: &[usize]) -> Autoencoder {
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear {
                weight: crate::weights::seeded::tensor(
                    &format!("ae.{i}.weight"),
                    &[w[1], w[0]],
                    11,
                )
                .data,
                bias: crate::weights::seeded::tensor(&format!("ae.{i}.bias"), &[w[1]], 11).data,
                out_features: w[1],
                in_features: w[0],
            })
            .collect();
        Autoencoder {
            layers,
            source: "<seeded autoencoder>".into(),
            stats: None,
            extractor: None,
        }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].in_features
    }

    pub fn widths(&self) -> Vec<usize> {
        let mut w = vec![self.input_dim()];
        w.extend(self.layers.iter().map(|l| l.out_features));
        w
    }

    /// Whether this model may replace a running one of `widths` (`Stepp::set_model`): the
    /// same widths, whole layers, finite weights (a NaN would turn every cost into NaN).
    pub fn check_replaces(&self, widths: &[usize]) -> Result<()> {
        let whole = self.layers.iter().all(|l| {
            l.weight.len() == l.in_features * l.out_features && l.bias.len() == l.out_features
        });
        if !whole || self.widths() != widths {
            return Err(Error::Config(format!(
                "the new autoencoder is {}; the engine's is {}",
                self.architecture(),
                widths
                    .iter()
                    .map(|w| w.to_string())
                    .collect::<Vec<_>>()
                    .join("-")
            )));
        }
        if let Some(l) = self
            .layers
            .iter()
            .find(|l| l.weight.iter().chain(&l.bias).any(|v| !v.is_finite()))
        {
            return Err(Error::Input(format!(
                "the new autoencoder holds a non-finite weight (a {}x{} layer)",
                l.out_features, l.in_features
            )));
        }
        Ok(())
    }

    pub fn architecture(&self) -> String {
        self.widths()
            .iter()
            .map(|w| w.to_string())
            .collect::<Vec<_>>()
            .join("-")
    }

    pub fn load(path: &Path) -> Result<Autoencoder> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        // A known file name must have its published checksum, before anything is parsed.
        if let Some(name) = path.file_name().and_then(|n| n.to_str())
            && let Some(want) = manifest::known_sha256(name)
        {
            let got = sha256_hex(&bytes);
            if got != want {
                return Err(Error::format(
                    path,
                    format!(
                        "sha256 {got} differs from the published {want}: corrupt or altered download"
                    ),
                ));
            }
        }
        Self::parse(path, &bytes)
    }

    /// A checkpoint from bytes (either layout; `path` names it in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Autoencoder> {
        let map = TensorMap::parse(path, bytes)?;
        let mut ae = if map.tensors.contains_key("layers.0.weight") {
            Self::from_prefix(&map, "layers.")?
        } else if map.tensors.contains_key("model.0.weight") {
            Self::from_prefix(&map, "model.")?
        } else {
            return Err(Error::format(
                path,
                "not a STEPP autoencoder: no 'model.0.weight' (authors' layout) or 'layers.0.weight' (stepp's)",
            ));
        };
        if !bytes.starts_with(b"PK\x03\x04") {
            let meta = metadata(path, bytes)?;
            let num =
                |v: &serde_json::Value, k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0);
            if let Some(s) = meta.get("error_stats") {
                let v: serde_json::Value = serde_json::from_str(s).map_err(|e| {
                    Error::format(path, format!("error_stats metadata is not JSON: {e}"))
                })?;
                let rule = match v.get("rule").and_then(|r| r.as_str()) {
                    None | Some("mean+3std") => Calibration::MeanThreeStd,
                    Some("p95") => Calibration::P95,
                    Some(other) => {
                        return Err(Error::format(
                            path,
                            format!("error_stats rule '{other}' is not p95 or mean+3std"),
                        ));
                    }
                };
                let stats = ErrorStats {
                    mean: num(&v, "mean") as f32,
                    std: num(&v, "std") as f32,
                    p50: num(&v, "p50") as f32,
                    p95: num(&v, "p95") as f32,
                    count: num(&v, "count") as usize,
                    rule,
                };
                let vals = [stats.mean, stats.std, stats.p50, stats.p95];
                if vals.iter().any(|x| !x.is_finite() || *x < 0.0) {
                    return Err(Error::format(
                        path,
                        format!("error_stats metadata {vals:?} are not non-negative finite errors"),
                    ));
                }
                ae.stats = Some(stats);
            }
            if let Some(s) = meta.get("extractor") {
                ae.extractor = serde_json::from_str(s).ok();
            }
        }
        Ok(ae)
    }

    /// Linear layers `<prefix><i>.weight` in index order; consecutive widths must chain and
    /// the output must be as wide as the input.
    fn from_prefix(map: &TensorMap, prefix: &str) -> Result<Autoencoder> {
        let mut idx: Vec<usize> = map
            .tensors
            .keys()
            .filter_map(|k| {
                k.strip_prefix(prefix)?
                    .strip_suffix(".weight")?
                    .parse()
                    .ok()
            })
            .collect();
        idx.sort();
        let mut layers: Vec<Linear> = vec![];
        for i in idx {
            let wname = format!("{prefix}{i}.weight");
            let w = map.get(&wname)?;
            if w.shape.len() != 2 {
                return Err(Error::tensor(
                    &map.path,
                    &wname,
                    format!("has shape {:?}, expected (out, in)", w.shape),
                ));
            }
            let (out, inp) = (w.shape[0], w.shape[1]);
            if out == 0 || inp == 0 {
                // every kernel divides by a layer's width: refused here, where it is read
                return Err(Error::tensor(
                    &map.path,
                    &wname,
                    format!(
                        "has shape {:?}: a layer needs at least one feature in and one out",
                        w.shape
                    ),
                ));
            }
            if let Some(prev) = layers.last()
                && prev.out_features != inp
            {
                return Err(Error::tensor(
                    &map.path,
                    &wname,
                    format!(
                        "has shape {:?}, expected ({out}, {}) to follow the previous layer",
                        w.shape, prev.out_features
                    ),
                ));
            }
            let w = map.expect(&wname, &[out, inp])?;
            let b = map.expect(&format!("{prefix}{i}.bias"), &[out])?;
            layers.push(Linear {
                weight: w.data.clone(),
                bias: b.data.clone(),
                out_features: out,
                in_features: inp,
            });
        }
        let first = layers.first().map(|l| l.in_features).unwrap_or(0);
        let last = layers.last().map(|l| l.out_features).unwrap_or(0);
        if layers.is_empty() || first != last {
            return Err(Error::format(
                &map.path,
                format!(
                    "autoencoder layers map {first} features to {last}; a reconstruction must map them to the same width"
                ),
            ));
        }
        Ok(Autoencoder {
            layers,
            source: map.path.clone(),
            stats: None,
            extractor: None,
        })
    }

    /// Write the project's checkpoint (safetensors + metadata), atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let names: Vec<(String, String)> = (0..self.layers.len())
            .map(|i| (format!("layers.{i}.weight"), format!("layers.{i}.bias")))
            .collect();
        let shapes: Vec<([usize; 2], [usize; 1])> = self
            .layers
            .iter()
            .map(|l| ([l.out_features, l.in_features], [l.out_features]))
            .collect();
        let mut tensors: Vec<(&str, &[usize], &[f32])> = vec![];
        for ((l, (wn, bn)), (ws, bs)) in self.layers.iter().zip(&names).zip(&shapes) {
            tensors.push((wn, ws, &l.weight));
            tensors.push((bn, bs, &l.bias));
        }
        let mut meta = vec![
            ("format", FORMAT.to_string()),
            ("architecture", self.architecture()),
            ("activation", "relu".to_string()),
        ];
        if let Some(s) = &self.stats {
            meta.push((
                "error_stats",
                serde_json::json!({"mean": s.mean, "std": s.std, "p50": s.p50, "p95": s.p95, "count": s.count, "rule": s.rule.name()}).to_string(),
            ));
        }
        if let Some(e) = &self.extractor {
            meta.push(("extractor", e.to_string()));
        }
        safetensors::save(path, &tensors, &meta)
    }

    /// CPU twin: reconstructions of `rows` feature vectors.
    pub fn forward_cpu(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut h = x.to_vec();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let mut out = vec![0.0; rows * l.out_features];
            let epi = if i == last {
                crate::nn::Epilogue::Bias
            } else {
                crate::nn::Epilogue::BiasRelu
            };
            crate::nn::cpu::matmul(
                &h,
                &l.weight,
                &l.bias,
                &[],
                &mut out,
                &crate::nn::matmul::MatmulShape::new(rows, l.out_features, l.in_features),
                epi,
            );
            h = out;
        }
        h
    }

    /// Mean squared reconstruction error per row (the paper's traversability cost, before
    /// normalisation).
    pub fn reconstruction_error_cpu(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let d = self.input_dim();
        let y = self.forward_cpu(x, rows);
        (0..rows)
            .map(|r| {
                let s: f64 = (0..d)
                    .map(|i| ((x[r * d + i] - y[r * d + i]) as f64).powi(2))
                    .sum();
                (s / d as f64) as f32
            })
            .collect()
    }
}

/// safetensors `__metadata__` as a map.
fn metadata(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, String>> {
    let header = safetensors::header_json(path, bytes)?;
    Ok(header
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default())
}
