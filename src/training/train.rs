//! Training the autoencoder (the paper's Sec. III-C) in Rust on the CPU: Adam (lr 1e-3),
//! batch 32, mean squared reconstruction error, validation every N epochs, early stopping
//! after 10 validations without improvement, best weights kept.
//!
//! Validation is split by time: the last 20% of each recording's frames are held out (and
//! the few frames just before them dropped), never rows of frames the model trains on.
//! Rows are superpixels, and neighbouring superpixels of one frame and of adjacent frames
//! are near-duplicates, so a random row split validates on terrain the model has seen: its
//! loss is optimistic, early stopping stops late, and statistics taken from it under-state
//! the errors that new frames of the same terrain give.
//! Deterministic for a seed. The CPU, not the GPU: at 283,936 parameters and batches of 32
//! a step is ~30 MFLOP, far below what makes GPU dispatch and readback pay off.

use crate::autoencoder::{Autoencoder, Calibration, ErrorStats};
use crate::error::{Error, Result};
use crate::nn::Linear;
use crate::weights::seeded::Rng;

#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub widths: Vec<usize>,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f32,
    pub seed: u64,
    pub val_every: usize,
    pub patience: usize,
    pub val_fraction: f64,
    pub split: Split,
    /// Time split: frames just before each held-out block that neither train nor validate
    /// (they see much of what the first held-out frames see).
    pub gap_frames: usize,
    /// The rule the checkpoint's `calibrated` cost follows (P95; the old rule for comparison).
    pub calibration: Calibration,
}

/// How rows are divided into training and validation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// Hold out the last frames of each recording (the default).
    Time,
    /// A seeded random split of rows (optimistic: kept for comparison).
    Rows,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Time => "time",
            Split::Rows => "rows",
        }
    }
}

/// The frame a training row came from: its recording (a bag within a dataset) and stamp.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RowFrame {
    pub recording: String,
    pub stamp_ns: u64,
}

/// Which rows validate and which train, and how many frames each side has.
#[derive(Clone, Debug, Default)]
pub struct RowSplit {
    pub val: Vec<usize>,
    pub train: Vec<usize>,
    /// Rows of gap frames, used for neither.
    pub dropped: usize,
    pub val_frames: usize,
    pub train_frames: usize,
}

/// Divide rows by `cfg.split`. The time split holds out, per recording, the last
/// `val_fraction` of its frames (at least one), dropping the `gap_frames` before them.
pub fn split_rows(frames: &[RowFrame], cfg: &TrainConfig) -> Result<RowSplit> {
    let n = frames.len();
    match cfg.split {
        Split::Rows => {
            let mut rng = Rng::new(cfg.seed ^ 0x5354_4550_5000);
            let mut idx: Vec<usize> = (0..n).collect();
            rng.shuffle(&mut idx);
            let n_val = ((n as f64 * cfg.val_fraction).round() as usize).clamp(1, n - 1);
            let distinct = |ids: &[usize]| {
                ids.iter()
                    .map(|&i| &frames[i])
                    .collect::<std::collections::BTreeSet<_>>()
                    .len()
            };
            Ok(RowSplit {
                val_frames: distinct(&idx[..n_val]),
                train_frames: distinct(&idx[n_val..]),
                val: idx[..n_val].to_vec(),
                train: idx[n_val..].to_vec(),
                dropped: 0,
            })
        }
        Split::Time => {
            use std::collections::{BTreeMap, BTreeSet};
            let mut by_recording: BTreeMap<&str, BTreeSet<u64>> = BTreeMap::new();
            for f in frames {
                by_recording
                    .entry(&f.recording)
                    .or_default()
                    .insert(f.stamp_ns);
            }
            // stamp -> 0 train, 1 gap, 2 validation, per recording
            let mut side: BTreeMap<(&str, u64), u8> = BTreeMap::new();
            let mut out = RowSplit::default();
            for (rec, stamps) in &by_recording {
                let m = stamps.len();
                if m < 2 {
                    continue; // a one-frame recording can only train
                }
                let k = ((m as f64 * cfg.val_fraction).round() as usize).clamp(1, m - 1);
                let gap = cfg.gap_frames.min(m - k - 1);
                for (j, &t) in stamps.iter().enumerate() {
                    let s = if j >= m - k {
                        2
                    } else if j >= m - k - gap {
                        1
                    } else {
                        0
                    };
                    side.insert((rec, t), s);
                }
                out.val_frames += k;
                out.train_frames += m - k - gap;
            }
            for (i, f) in frames.iter().enumerate() {
                match side
                    .get(&(f.recording.as_str(), f.stamp_ns))
                    .copied()
                    .unwrap_or(0)
                {
                    2 => out.val.push(i),
                    1 => out.dropped += 1,
                    _ => out.train.push(i),
                }
            }
            if out.val.is_empty() || out.train.is_empty() {
                return Err(Error::Input(format!(
                    "the time split needs recordings of at least 2 frames with walked rows on both sides                      ({} training, {} validation rows); extract more frames or use --split rows",
                    out.train.len(),
                    out.val.len()
                )));
            }
            Ok(out)
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            widths: Autoencoder::PAPER_WIDTHS.to_vec(),
            epochs: 200,
            batch: 32,
            lr: 1e-3,
            seed: 0,
            val_every: 5,
            patience: 10,
            val_fraction: 0.2,
            split: Split::Time,
            gap_frames: 5,
            calibration: Calibration::P95,
        }
    }
}

pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
}

pub struct Trained {
    pub model: Autoencoder,
    pub log: Vec<EpochLog>,
    pub best_epoch: usize,
    pub best_val: f64,
    pub train_rows: usize,
    pub val_rows: usize,
    pub split: RowSplit,
}

pub(super) struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    pub(super) fn new(n: usize) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
    fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f32, t: i32) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for i in 0..params.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grads[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grads[i] * grads[i];
            params[i] -= lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

/// y = x W^T + b for a batch (rows x in) -> (rows x out).
fn forward_layer(l: &Linear, x: &[f32], rows: usize, relu: bool) -> Vec<f32> {
    let mut y = vec![0.0; rows * l.out_features];
    crate::nn::cpu::matmul(
        x,
        &l.weight,
        &l.bias,
        &[],
        &mut y,
        &crate::nn::matmul::MatmulShape::new(rows, l.out_features, l.in_features),
        if relu {
            crate::nn::Epilogue::BiasRelu
        } else {
            crate::nn::Epilogue::Bias
        },
    );
    y
}

/// The loss curves: training loss (blue) and validation loss (red) per epoch, log scale.
pub fn loss_plot(log: &[EpochLog]) -> Result<crate::features::preprocess::RgbImage> {
    let train: Vec<(f64, f64)> = log.iter().map(|e| (e.epoch as f64, e.train_loss)).collect();
    let val: Vec<(f64, f64)> = log
        .iter()
        .filter_map(|e| Some((e.epoch as f64, e.val_loss?)))
        .collect();
    crate::pictures::line_plot(&crate::pictures::Plot {
        title: "autoencoder training",
        x_label: "epoch",
        y_label: "reconstruction loss (MSE)",
        log_y: true,
        series: vec![
            ("training", &train, [31, 119, 180]),
            ("validation (held-out frames)", &val, [214, 39, 40]),
        ],
    })
}

/// Mean squared error per row of x against its reconstruction.
pub fn batch_loss(model: &Autoencoder, x: &[f32], rows: usize) -> f64 {
    let e = model.reconstruction_error_cpu(x, rows);
    e.iter().map(|&v| v as f64).sum::<f64>() / rows.max(1) as f64
}

pub(super) fn init(widths: &[usize], rng: &mut Rng) -> Vec<Linear> {
    // PyTorch's nn.Linear default: U(-1/sqrt(in), 1/sqrt(in)) for weight and bias.
    widths
        .windows(2)
        .map(|w| {
            let bound = 1.0 / (w[0] as f32).sqrt();
            let mut u = || (rng.uniform() * 2.0 - 1.0) * bound;
            Linear {
                weight: (0..w[0] * w[1]).map(|_| u()).collect(),
                bias: (0..w[1]).map(|_| u()).collect(),
                out_features: w[1],
                in_features: w[0],
            }
        })
        .collect()
}

/// One Adam step on a batch `x` (rows x dim) of the MSE reconstruction loss; returns the
/// batch's summed per-row loss.
pub(super) fn adam_step(
    layers: &mut [Linear],
    opt: &mut [(Adam, Adam)],
    x: &[f32],
    lr: f32,
    step: i32,
) -> f64 {
    let dim = layers[0].in_features;
    let b = x.len() / dim;
    // forward, keeping every activation
    let mut acts = vec![x.to_vec()];
    for (i, l) in layers.iter().enumerate() {
        let y = forward_layer(l, acts.last().unwrap(), b, i + 1 < layers.len());
        acts.push(y);
    }
    let out = acts.last().unwrap();
    // d(mean over batch and dims of squared error)
    let scale = 2.0 / (b * dim) as f32;
    let mut grad: Vec<f32> = out.iter().zip(x).map(|(o, t)| scale * (o - t)).collect();
    let loss = out
        .iter()
        .zip(x)
        .map(|(o, t)| ((o - t) as f64).powi(2))
        .sum::<f64>()
        / dim as f64;
    for li in (0..layers.len()).rev() {
        let (gw, gb, mut gx) = layer_gradients(&layers[li], &acts[li], &grad, b);
        if li > 0 {
            // through the ReLU of the layer below
            for (g, a) in gx.iter_mut().zip(&acts[li]) {
                if *a <= 0.0 {
                    *g = 0.0;
                }
            }
        }
        let (ow, ob) = &mut opt[li];
        let l = &mut layers[li];
        ow.step(&mut l.weight, &gw, lr, step);
        ob.step(&mut l.bias, &gb, lr, step);
        grad = gx;
    }
    loss
}

/// Gradients of a linear layer y = x W^T + b given dL/dy: (dL/dW, dL/db, dL/dx).
fn layer_gradients(
    l: &Linear,
    input: &[f32],
    grad: &[f32],
    b: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (fi, fo) = (l.in_features, l.out_features);
    let mut gw = vec![0.0f32; fo * fi];
    let mut gb = vec![0.0f32; fo];
    let mut gx = vec![0.0f32; b * fi];
    for r in 0..b {
        let gr = &grad[r * fo..(r + 1) * fo];
        let xr = &input[r * fi..(r + 1) * fi];
        let gxr = &mut gx[r * fi..(r + 1) * fi];
        for o in 0..fo {
            let g = gr[o];
            if g == 0.0 {
                continue;
            }
            gb[o] += g;
            let wrow = &l.weight[o * fi..(o + 1) * fi];
            let gwrow = &mut gw[o * fi..(o + 1) * fi];
            for i in 0..fi {
                gwrow[i] += g * xr[i];
                gxr[i] += g * wrow[i];
            }
        }
    }
    (gw, gb, gx)
}

/// Train on `features` (rows x dim); `frames[i]` is where row i came from. `progress` after
/// every epoch, with the seconds left (an `Err` from it stops the training and is returned).
pub fn train(
    features: &[f32],
    dim: usize,
    frames: &[RowFrame],
    cfg: &TrainConfig,
    mut progress: impl FnMut(&EpochLog, f64) -> Result<()>,
) -> Result<Trained> {
    let n = features.len() / dim;
    if frames.len() != n {
        return Err(Error::Input(format!(
            "{n} training rows but {} frame records",
            frames.len()
        )));
    }
    if cfg.widths.first() != Some(&dim) || cfg.widths.last() != Some(&dim) {
        return Err(Error::Config(format!(
            "architecture {:?} must start and end at the feature width {dim}",
            cfg.widths
        )));
    }
    if n < 10 {
        return Err(Error::Input(format!(
            "{n} training rows are too few to train and validate on"
        )));
    }
    if let Some(i) = features.iter().position(|v| !v.is_finite()) {
        return Err(Error::Input(format!(
            "training row {} holds a non-finite feature",
            i / dim
        )));
    }
    let split = split_rows(frames, cfg)?;
    let mut rng = Rng::new(cfg.seed ^ 0x5354_4550_5000);
    let (val_idx, train_idx) = (split.val.as_slice(), split.train.as_slice());
    let gather = |ids: &[usize]| -> Vec<f32> {
        ids.iter()
            .flat_map(|&i| features[i * dim..(i + 1) * dim].iter().copied())
            .collect()
    };
    let val_x = gather(val_idx);
    let mut train_ids = train_idx.to_vec();
    let mut layers = init(&cfg.widths, &mut rng);
    let mut opt: Vec<(Adam, Adam)> = layers
        .iter()
        .map(|l| (Adam::new(l.weight.len()), Adam::new(l.bias.len())))
        .collect();
    let mut model = Autoencoder {
        layers: layers.clone(),
        source: "<training>".into(),
        stats: None,
        extractor: None,
    };
    let mut best = (f64::INFINITY, 0usize, layers.clone());
    let mut since_best = 0;
    let mut log = vec![];
    let mut step = 0i32;
    let start = std::time::Instant::now();
    for epoch in 1..=cfg.epochs {
        rng.shuffle(&mut train_ids);
        let mut epoch_loss = 0.0f64;
        for chunk in train_ids.chunks(cfg.batch) {
            step += 1;
            epoch_loss += adam_step(&mut layers, &mut opt, &gather(chunk), cfg.lr, step);
        }
        let train_loss = epoch_loss / train_ids.len() as f64;
        let val_loss = (epoch % cfg.val_every == 0 || epoch == cfg.epochs).then(|| {
            model.layers = layers.clone();
            batch_loss(&model, &val_x, val_idx.len())
        });
        let entry = EpochLog {
            epoch,
            train_loss,
            val_loss,
        };
        let eta = start.elapsed().as_secs_f64() / epoch as f64 * (cfg.epochs - epoch) as f64;
        progress(&entry, eta)?;
        if let Some(v) = val_loss {
            if v < best.0 {
                best = (v, epoch, layers.clone());
                since_best = 0;
            } else {
                since_best += 1;
            }
        }
        log.push(entry);
        if since_best >= cfg.patience {
            break;
        }
    }
    model.layers = best.2;
    // The statistics behind the `calibrated` cost come from the validation rows: walked
    // terrain in frames the model never trained on, which is what familiar terrain in a new
    // frame looks like (training rows' errors are optimistic).
    let errors = model.reconstruction_error_cpu(&val_x, val_idx.len());
    model.stats = Some(ErrorStats {
        rule: cfg.calibration,
        ..ErrorStats::from_errors(&errors)
    });
    Ok(Trained {
        model,
        log,
        best_epoch: best.1,
        best_val: best.0,
        train_rows: train_idx.len(),
        val_rows: val_idx.len(),
        split,
    })
}

/// The rows of one or several dataset folders, as `stepp train` trains on them: one
/// feature width, and one row order whatever folders the rows came in (by bag, stamp and
/// superpixel; a stable sort, so the same bag in two folders keeps the folders' order).
/// Per-bag folders then train exactly as one folder holding the same bags: the batches,
/// the time split and the model are the same.
pub struct TrainingSet {
    pub features: Vec<f32>,
    pub dim: usize,
    /// Where each row came from: the folder and bag (one recording for the split), stamp.
    pub frames: Vec<RowFrame>,
    /// The first folder's extractor settings (recorded in the checkpoint).
    pub extractor: serde_json::Value,
}

impl TrainingSet {
    /// Read the folders (`Dataset::open`: what is committed, so one still being extracted
    /// may be read). A folder of another feature width is refused; one extracted with
    /// other settings is trained on with a warning.
    pub fn open(datasets: &[std::path::PathBuf]) -> Result<TrainingSet> {
        use crate::training::dataset::Dataset;
        if datasets.is_empty() {
            return Err(Error::Config("no datasets to train on".into()));
        }
        let mut feats = vec![];
        let mut rows = vec![];
        let mut dim = 0;
        let mut extractor = serde_json::Value::Null;
        for d in datasets {
            let ds = Dataset::open(d)?;
            if dim != 0 && ds.dim != dim {
                return Err(Error::format(
                    d,
                    format!("holds {}-dim features, the others {dim}-dim", ds.dim),
                ));
            }
            dim = ds.dim;
            if extractor.is_null() {
                extractor = ds.extractor.clone();
            } else if extractor != ds.extractor {
                log::warn!(
                    "{} was extracted with other settings ({})",
                    d.display(),
                    ds.extractor
                );
            }
            feats.extend_from_slice(&ds.features);
            rows.extend(ds.rows.into_iter().map(|r| {
                // The same bag in two datasets is two recordings for the split.
                let frame = RowFrame {
                    recording: format!("{}#{}", d.display(), r.bag),
                    stamp_ns: r.stamp_ns,
                };
                (r.bag, r.stamp_ns, r.segment, frame)
            }));
        }
        let mut order: Vec<usize> = (0..rows.len()).collect();
        order.sort_by(|&a, &b| {
            let (x, y) = (&rows[a], &rows[b]);
            (&x.0, x.1, x.2).cmp(&(&y.0, y.1, y.2))
        });
        let features = if order.iter().enumerate().all(|(i, &o)| i == o) {
            feats
        } else {
            order
                .iter()
                .flat_map(|&i| feats[i * dim..(i + 1) * dim].iter().copied())
                .collect()
        };
        let frames = order.iter().map(|&i| rows[i].3.clone()).collect();
        Ok(TrainingSet {
            features,
            dim,
            frames,
            extractor,
        })
    }

    pub fn rows(&self) -> usize {
        self.frames.len()
    }

    /// Train (`train`), then write what `stepp train` writes: the checkpoint `out` (with
    /// the extractor settings), `out.loss.png` and `out.summary.json`; returns the summary.
    pub fn train_and_save(
        &self,
        out: &std::path::Path,
        cfg: &TrainConfig,
        progress: impl FnMut(&EpochLog, f64) -> Result<()>,
    ) -> Result<serde_json::Value> {
        let mut trained = train(&self.features, self.dim, &self.frames, cfg, progress)?;
        trained.model.extractor = Some(self.extractor.clone());
        trained.model.save(out)?;
        crate::pictures::save_png(&out.with_extension("loss.png"), &loss_plot(&trained.log)?)?;
        let st = trained
            .model
            .stats
            .clone()
            .expect("training sets the statistics");
        let summary = serde_json::json!({
            "model": out.display().to_string(), "architecture": trained.model.architecture(),
            "train_rows": trained.train_rows, "val_rows": trained.val_rows, "epochs_run": trained.log.len(),
            "best_epoch": trained.best_epoch, "best_val_loss": trained.best_val,
            "split": cfg.split.name(), "val_frames": trained.split.val_frames,
            "train_frames": trained.split.train_frames, "gap_rows": trained.split.dropped,
            "error_stats": {"mean": st.mean, "std": st.std, "p50": st.p50, "p95": st.p95, "rule": st.rule.name()},
        });
        crate::io::write_atomic(
            &out.with_extension("summary.json"),
            serde_json::to_string_pretty(&summary)
                .expect("JSON values print")
                .as_bytes(),
        )?;
        Ok(summary)
    }
}
