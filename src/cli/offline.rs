//! The paper's offline half: synthetic walks, bag inspection, future-path projection, the
//! training set, training and evaluation.

use super::progress::Progress;
use super::{ModelArgs, WalkArgs, WeightsArgs};
use std::path::{Path, PathBuf};
use stepp::autoencoder::{Autoencoder, Calibration};
use stepp::backend::BackendChoice;
use stepp::data::bag::Bag;
use stepp::data::path::{Horizon, PathConfig};
use stepp::data::synth::SynthConfig;
use stepp::data::walk::Walk;
use stepp::engine::Want;
use stepp::features::preprocess::RgbImage;
use stepp::gpu::Precision;
use stepp::training::eval::{Evaluation, parse_thresholds};
use stepp::training::extract::{ExtractEvent, ExtractSettings, extract, extraction_engine};
use stepp::training::train::{Split, TrainConfig, TrainingSet};
use stepp::{Error, Result};

#[derive(clap::Args)]
pub struct SynthArgs {
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 64)]
    pub frames: usize,
    /// WIDTHxHEIGHT
    #[arg(long, default_value = "320x240")]
    pub size: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// aligned: depth from the colour camera (/camera/depth/image_raw); raw: a depth camera
    /// of its own, as a RealSense's (/camera/depth/image_rect_raw, 4/5 the size, wider view,
    /// 5 cm to the right, its CameraInfo on /camera/depth/camera_info, TF between them).
    #[arg(long, default_value = "aligned", value_parser = ["aligned", "raw"])]
    pub depth_camera: String,
    /// Bare flat ground: no boxes, posts or trees.
    #[arg(long)]
    pub flat: bool,
    /// Also a backward-looking camera (/rear/image_raw, /rear/depth/image_raw aligned,
    /// /rear/camera_info; frame rear_optical, 20 cm behind the base), for several cameras.
    #[arg(long)]
    pub rear_camera: bool,
}

impl SynthArgs {
    pub fn run(self, _adapter: &Option<String>) -> Result<()> {
        let SynthArgs {
            out,
            frames,
            size,
            seed,
            depth_camera,
            flat,
            rear_camera,
        } = self;
        let (w, h) = size
            .split_once('x')
            .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
            .ok_or_else(|| Error::Config(format!("--size {size}: expected WIDTHxHEIGHT")))?;
        let cfg = SynthConfig {
            frames,
            width: w,
            height: h,
            seed,
            depth: match depth_camera.as_str() {
                "raw" => stepp::data::synth::SynthDepth::Raw,
                _ => stepp::data::synth::SynthDepth::Aligned,
            },
            flat,
            rear: rear_camera,
            ..Default::default()
        };
        let t = std::time::Instant::now();
        let mut bar = Progress::new("synth: frames", Some(frames as u64), false, false);
        stepp::data::synth::write_walk(&out, &cfg, |f| bar.set(f as u64, Some(frames as u64)))?;
        bar.finish();
        eprintln!(
            "wrote {} ({frames} frames {w}x{h} in {:.1} s)",
            out.display(),
            t.elapsed().as_secs_f64()
        );
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct InspectArgs {
    pub bag: PathBuf,
}

impl InspectArgs {
    pub fn run(self, _adapter: &Option<String>) -> Result<()> {
        let InspectArgs { bag } = self;
        let b = Bag::open(&bag)?;
        let topics = b.topics()?;
        if topics.is_empty() {
            println!("{}: no messages", bag.display());
        }
        let (t0, t1) = topics.iter().fold((u64::MAX, 0), |(a, c), t| {
            (a.min(t.first_ns), c.max(t.last_ns))
        });
        println!(
            "{:<32} {:<34} {:>8} {:>9}",
            "topic", "type", "count", "rate Hz"
        );
        for t in &topics {
            println!(
                "{:<32} {:<34} {:>8} {:>9.2}",
                t.topic,
                t.schema,
                t.count,
                t.rate_hz()
            );
        }
        if !topics.is_empty() {
            println!(
                "time range: {:.3} s to {:.3} s ({:.2} s)",
                t0 as f64 * 1e-9,
                t1 as f64 * 1e-9,
                (t1 - t0) as f64 * 1e-9
            );
        }
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct PathArgs {
    #[arg(long)]
    pub bag: PathBuf,
    #[command(flatten)]
    pub walk: WalkArgs,
    /// Future poses at the next N image stamps (the paper: 40)...
    #[arg(long, default_value_t = 40)]
    pub horizon_frames: usize,
    /// ...or along the next D metres walked instead.
    #[arg(long)]
    pub horizon_m: Option<f64>,
    /// Footprint width in metres (0: points only).
    #[arg(long, default_value_t = 0.3)]
    pub footprint: f64,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub preview_dir: Option<PathBuf>,
}

impl PathArgs {
    pub fn run(self, _adapter: &Option<String>) -> Result<()> {
        let PathArgs {
            bag,
            walk,
            horizon_frames,
            horizon_m,
            footprint,
            out,
            preview_dir,
        } = self;
        let w = Walk::open(&bag, &walk.options()?)?;
        let cfg = PathConfig {
            horizon: horizon_m
                .map(Horizon::Metres)
                .unwrap_or(Horizon::Frames(horizon_frames)),
            camera_height: w.require_camera_height()?,
            footprint,
            ..Default::default()
        };
        let paths = stepp::data::path::walk_paths(&w, &cfg)?;
        if let Some(dir) = &preview_dir {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            w.for_each_image(1, |i, t, img| {
                if let Some(p) = paths.iter().find(|p| p.stamp_ns == t) {
                    let pic = stepp::pictures::path_preview(&img, &p.points, &p.pixels);
                    stepp::pictures::save_png(&dir.join(format!("{i:05}_{t}.png")), &pic)?;
                }
                Ok(())
            })?;
        }
        let json = serde_json::json!({
            "frames": paths.iter().map(|p| serde_json::json!({"stamp_ns": p.stamp_ns, "points": p.points, "pixels": p.pixels})).collect::<Vec<_>>()
        });
        stepp::io::write_atomic(&out, json.to_string().as_bytes())?;
        let (h, from) = w.camera_height.expect("required above");
        eprintln!(
            "{} frames ({} outside the odometry's time range skipped), camera height {h:.2} m ({from}) -> {}",
            paths.len(),
            w.skipped,
            out.display()
        );
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct ExtractArgs {
    /// One or more bags (repeat --bag).
    #[arg(long, required = true)]
    pub bag: Vec<PathBuf>,
    #[command(flatten)]
    pub walk: WalkArgs,
    #[command(flatten)]
    pub weights: WeightsArgs,
    #[arg(long, default_value_t = 700)]
    pub size: usize,
    #[arg(long, default_value = "f16")]
    pub precision: Precision,
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// Use every K-th image.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    #[arg(long, default_value_t = 400)]
    pub segments: usize,
    #[arg(long, default_value_t = 15.0)]
    pub compactness: f32,
    #[arg(long, default_value_t = 40)]
    pub horizon_frames: usize,
    #[arg(long)]
    pub horizon_m: Option<f64>,
    #[arg(long, default_value_t = 0.3)]
    pub footprint: f64,
    /// Skip this many images at the start of each bag.
    #[arg(long, default_value_t = 0)]
    pub skip: usize,
    /// Use at most this many images of each bag (after --skip).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Dataset folder (resumable: an interrupted run continues).
    #[arg(long)]
    pub out: PathBuf,
}

impl ExtractArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let ExtractArgs {
            bag,
            walk,
            weights,
            size,
            precision,
            backend,
            every,
            segments,
            compactness,
            horizon_frames,
            horizon_m,
            footprint,
            skip,
            limit,
            out,
        } = self;
        let opts = stepp::Options {
            weights: weights.weights(),
            size: Some(size),
            segments: Some(segments),
            compactness: Some(compactness),
            precision,
            backend,
            adapter: adapter.clone(),
            ..Default::default()
        };
        let engine = extraction_engine(&opts)?;
        eprintln!("{}", engine.info().map_or("", |i| i.backend.as_str()));
        let settings = ExtractSettings {
            walk: walk.options()?,
            every,
            skip,
            limit,
            horizon: horizon_m
                .map(Horizon::Metres)
                .unwrap_or(Horizon::Frames(horizon_frames)),
            footprint,
        };
        let mut bar: Option<Progress> = None;
        let done = extract(&engine, &bag, &out, &settings, |event| {
            match event {
                ExtractEvent::Frame {
                    bag, done, total, ..
                } => {
                    let bar = bar.get_or_insert_with(|| {
                        Progress::new(&format!("{bag}: frames"), Some(total as u64), false, false)
                    });
                    bar.set(done as u64, Some(total as u64));
                }
                ExtractEvent::Bag(b) => {
                    if let Some(bar) = bar.take() {
                        bar.finish();
                    }
                    eprintln!("{}: {} rows", b.bag, b.rows);
                    if b.outside_odometry > 0 {
                        eprintln!(
                            "{}: {} images outside the odometry's time range skipped",
                            b.bag, b.outside_odometry
                        );
                    }
                }
            }
            Ok(())
        })?;
        eprintln!(
            "dataset {}: {} rows ({} new)",
            out.display(),
            done.rows,
            done.new_rows
        );
        Ok(())
    }
}

#[derive(clap::Args)]
pub struct TrainArgs {
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 200)]
    pub epochs: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Layer widths, e.g. 384-256-128-64-32-64-128-256-384 (the paper's, the default).
    #[arg(long)]
    pub arch: Option<String>,
    #[arg(long, default_value_t = 5)]
    pub val_every: usize,
    /// Validation: time (the last 20% of each bag's frames, the default) or rows (a random
    /// 20% of rows: near-duplicates of training rows, so an optimistic loss).
    #[arg(long, default_value = "time")]
    pub split: Split,
    /// Time split: frames before each held-out block used for neither side.
    #[arg(long, default_value_t = 5)]
    pub val_gap_frames: usize,
    /// Calibration rule recorded in the checkpoint: p95 or mean+3std (for comparison).
    #[arg(long, default_value = "p95")]
    pub calibration: Calibration,
}

impl TrainArgs {
    pub fn run(self, _adapter: &Option<String>) -> Result<()> {
        let TrainArgs {
            dataset,
            out,
            epochs,
            seed,
            arch,
            val_every,
            split,
            val_gap_frames,
            calibration,
        } = self;
        let set = TrainingSet::open(&dataset)?;
        let widths = match &arch {
            Some(a) => parse_arch(a)?,
            None => Autoencoder::paper_widths(set.dim),
        };
        let cfg = TrainConfig {
            widths,
            epochs,
            seed,
            val_every,
            split,
            gap_frames: val_gap_frames,
            calibration,
            ..Default::default()
        };
        eprintln!(
            "training {} on {} rows",
            cfg.widths
                .iter()
                .map(|w| w.to_string())
                .collect::<Vec<_>>()
                .join("-"),
            set.rows()
        );
        let mut bar = Progress::new("train: epochs", Some(epochs as u64), false, false);
        let summary = set.train_and_save(&out, &cfg, |e, _eta| {
            bar.set(e.epoch as u64, Some(epochs as u64));
            if let Some(v) = e.val_loss {
                bar.note(&format!(
                    "epoch {}/{epochs}: train {:.5}, validation {v:.5}",
                    e.epoch, e.train_loss
                ));
            }
            Ok(())
        })?;
        bar.finish();
        println!("{}", serde_json::to_string_pretty(&summary).unwrap());
        eprintln!(
            "loss curve (blue train, red validation, log scale): {}",
            out.with_extension("loss.png").display()
        );
        Ok(())
    }
}

/// `--arch 384-256-384`: the autoencoder's layer widths.
pub fn parse_arch(a: &str) -> Result<Vec<usize>> {
    a.split('-')
        .map(|x| x.parse::<usize>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|_| Error::Config(format!("--arch {a}: expected widths like 384-256-384")))
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub m: ModelArgs,
    /// Images folder (with --labels: PNG masks of the same names, non-zero = traversable)...
    #[arg(long, requires = "labels")]
    pub images: Option<PathBuf>,
    #[arg(long)]
    pub labels: Option<PathBuf>,
    /// ...or a bag whose frames carry masks on --mask-topic.
    #[arg(long, conflicts_with = "images")]
    pub bag: Option<PathBuf>,
    #[arg(long, default_value = "/ground_truth/traversable")]
    pub mask_topic: String,
    #[command(flatten)]
    pub walk: WalkArgs,
    #[arg(long, default_value_t = 0)]
    pub skip: usize,
    #[arg(long)]
    pub limit: Option<usize>,
    #[arg(long, default_value = "0:1:0.05")]
    pub thresholds: String,
    /// Accuracy-vs-threshold plot.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl EvalArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let EvalArgs {
            m,
            images,
            labels,
            bag,
            mask_topic,
            walk,
            skip,
            limit,
            thresholds,
            plot,
            json,
        } = self;
        let engine = m.engine(adapter, |_| {})?;
        let label = engine.info().map_or(String::new(), |i| i.weights.clone());
        // The grid, plus the thresholds a robot would run with: the paper's fixed one and
        // the checkpoint's calibrated one.
        let fixed = engine.config().cost.threshold();
        let calibrated = engine.config().cost.calibrated_threshold();
        let mut grid = parse_thresholds(&thresholds).map_err(Error::Config)?;
        grid.push(fixed);
        grid.extend(calibrated);
        let mut ev = Evaluation::new(grid);
        let mut add = |img: &RgbImage, mask: &[bool]| -> Result<()> {
            let f = engine.process(img, Want::COST)?.cost.expect("asked for");
            ev.add(&f.cost, mask);
            Ok(())
        };
        let range = (skip, limit.unwrap_or(usize::MAX));
        match (&images, &labels, &bag) {
            (Some(idir), Some(ldir), _) => labelled_folder(idir, ldir, range, &mut add)?,
            (_, _, Some(b)) => labelled_bag(b, &walk, &mask_topic, range, &mut add)?,
            _ => return Err(Error::Config("give --images and --labels, or --bag".into())),
        }
        let results = ev.results();
        println!("weights: {label}; {} frames", ev.frames);
        println!(
            "{:>9} {:>9} {:>9} {:>9} {:>9}",
            "threshold", "accuracy", "IoU", "precision", "recall"
        );
        for r in &results {
            println!(
                "{:>9.2} {:>9.4} {:>9.4} {:>9.4} {:>9.4}",
                r.threshold, r.accuracy, r.iou, r.precision, r.recall
            );
        }
        let best = ev
            .best()
            .ok_or_else(|| Error::Input("no thresholds".into()))?;
        let at_fixed = ev.at(fixed).expect("the fixed threshold is on the grid");
        let at_calibrated = calibrated.and_then(|c| ev.at(c));
        println!(
            "at the paper's fixed threshold {:.2}: accuracy {:.4}, IoU {:.4}",
            at_fixed.threshold, at_fixed.accuracy, at_fixed.iou
        );
        if let Some(c) = &at_calibrated {
            println!(
                "at the checkpoint's calibrated threshold {:.2} (95% of its held-out walked terrain below): accuracy {:.4}, IoU {:.4}",
                c.threshold, c.accuracy, c.iou
            );
        }
        println!(
            "best threshold {:.2} (chosen on these labels): accuracy {:.4} (constant predictor {:.4}), IoU {:.4}",
            best.threshold,
            best.accuracy,
            ev.constant_accuracy(),
            best.iou
        );
        if let Some(p) = plot {
            let acc: Vec<(f64, f64)> = results
                .iter()
                .map(|r| (r.threshold as f64, r.accuracy))
                .collect();
            let iou: Vec<(f64, f64)> = results
                .iter()
                .map(|r| (r.threshold as f64, r.iou))
                .collect();
            stepp::pictures::save_png(
                &p,
                &stepp::pictures::line_plot(&stepp::pictures::Plot {
                    title: "traversability against the labels, by threshold",
                    x_label: "cost threshold",
                    y_label: "score",
                    log_y: false,
                    series: vec![
                        ("accuracy", &acc, [31, 119, 180]),
                        ("IoU", &iou, [44, 160, 44]),
                    ],
                })?,
            )?;
        }
        if let Some(j) = json {
            let v = serde_json::json!({
                "frames": ev.frames, "constant_accuracy": ev.constant_accuracy(),
                "best": best, "fixed": at_fixed, "calibrated": at_calibrated,
                "thresholds": results.iter().map(|r| serde_json::json!({"threshold": r.threshold, "accuracy": r.accuracy, "iou": r.iou, "precision": r.precision, "recall": r.recall})).collect::<Vec<_>>(),
            });
            stepp::io::write_atomic(&j, serde_json::to_string_pretty(&v).unwrap().as_bytes())?;
        }
        Ok(())
    }
}

/// Image files of `idir` (sorted, `(skip, limit)`) and their masks `ldir/<stem>.png` (any
/// non-zero channel = traversable), to `add`.
fn labelled_folder(
    idir: &Path,
    ldir: &Path,
    (skip, limit): (usize, usize),
    add: &mut dyn FnMut(&RgbImage, &[bool]) -> Result<()>,
) -> Result<()> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(idir)
        .map_err(|e| Error::io(idir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    for f in files.iter().skip(skip).take(limit) {
        let img = RgbImage::open(f)?;
        let stem = f
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let lp = ldir.join(format!("{stem}.png"));
        let lab = RgbImage::open(&lp)?;
        if (lab.width, lab.height) != (img.width, img.height) {
            return Err(Error::format(
                &lp,
                format!(
                    "mask is {}x{}, its image {}x{}",
                    lab.width, lab.height, img.width, img.height
                ),
            ));
        }
        let mask: Vec<bool> = lab
            .data
            .chunks_exact(3)
            .map(|p| p.iter().any(|&v| v > 0))
            .collect();
        add(&img, &mask)?;
    }
    Ok(())
}

/// A bag's images (`(skip, limit)`) and the masks on `mask_topic` with the same stamps.
fn labelled_bag(
    b: &Path,
    walk: &WalkArgs,
    mask_topic: &str,
    (skip, limit): (usize, usize),
    add: &mut dyn FnMut(&RgbImage, &[bool]) -> Result<()>,
) -> Result<()> {
    let wk = Walk::open(b, &walk.options()?)?;
    let mut masks = std::collections::HashMap::new();
    for m in Bag::open(b)?.messages()? {
        let m = m?;
        if m.topic() == mask_topic {
            let what = format!("{}: {}", b.display(), m.describe());
            let (img, h) = stepp::data::frames::decode_rgb(m.schema(), &m.data, &what)?;
            let mask: Vec<bool> = img.data.chunks_exact(3).map(|p| p[0] > 0).collect();
            masks.insert(h.stamp_ns, mask);
        }
    }
    if masks.is_empty() {
        return Err(Error::format(b, format!("has no masks on {mask_topic}")));
    }
    let keep: std::collections::HashSet<u64> = wk
        .image_stamps
        .iter()
        .skip(skip)
        .take(limit)
        .copied()
        .collect();
    wk.for_each_image(1, |_, t, img| {
        if let (true, Some(mask)) = (keep.contains(&t), masks.get(&t)) {
            add(&img, mask)?;
        }
        Ok(())
    })
}
