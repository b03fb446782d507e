//! The main job end to end, as a library call (`stepp demo` is a thin wrapper): a synthetic
//! walk, the training set from its first two thirds (future-path projection, features of the
//! walked superpixels), the autoencoder trained with a time-split validation, then the robot
//! pipeline on the held-out third, judged against the walk's ground truth: accuracy and IoU
//! at the best threshold, at the paper's fixed 0.35 and at the checkpoint's calibrated one,
//! the cost of each scene class, and one picture of held-out frames a person can read.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::autoencoder::Autoencoder;
use crate::cost::CostSettings;
use crate::data::bag::Bag;
use crate::data::cdr::CdrReader;
use crate::data::messages::Image;
use crate::data::path::{PathConfig, walk_paths};
use crate::data::synth::{CLASS_TOPIC, Class, SynthConfig, write_walk};
use crate::data::walk::{Walk, WalkOptions};
use crate::engine::{CostFrame, EngineConfig, Stepp};
use crate::error::{Error, Result};
use crate::features::VitWeights;
use crate::features::preprocess::RgbImage;
use crate::gpu::{Gpu, Precision};
use crate::progress::Report;
use crate::robot::pipeline::{Pipeline, RunConfig};
use crate::robot::runner::{RunOptions, run_bag};
use crate::segments::SlicParams;
use crate::training::dataset::{Dataset, extract_walk};
use crate::training::eval::{Evaluation, ThresholdResult, parse_thresholds};
use crate::training::train::{RowFrame, Split, TrainConfig, loss_plot, train};

#[derive(Clone, Debug)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub frames: usize,
    /// Backbone input side.
    pub size: usize,
    /// Seed of the synthetic scene.
    pub seed: u64,
    pub split: Split,
    pub calibration: crate::autoencoder::Calibration,
    pub epochs: usize,
    /// Who computes the backbone features (resolved from `--backend`).
    pub backend: crate::backend::BackendKind,
    /// Also run the whole walk with online adaptation from an untrained model
    /// (`demo --adapt`), beside the offline figures.
    pub adapt: bool,
}

/// The cost of one scene class on the held-out frames.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ClassCost {
    pub pixels: u64,
    pub mean_cost: f64,
    /// Share of its pixels below the paper's fixed threshold (traversable).
    pub traversable_at_fixed: f64,
}

/// What `summary.json` holds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DemoReport {
    pub weights: String,
    pub adapter: String,
    pub size: usize,
    pub segments: usize,
    pub frames: usize,
    pub seed: u64,
    pub train_frames: usize,
    pub rows: usize,
    pub architecture: String,
    pub split: &'static str,
    pub train_rows: usize,
    pub val_rows: usize,
    pub val_frames: usize,
    pub best_epoch: usize,
    pub best_val_loss: f64,
    /// Training loss at the best epoch, beside the validation loss.
    pub train_loss_at_best: f64,
    pub calibration_rule: &'static str,
    pub calibration_p95: f32,
    pub run_frames: usize,
    pub run_fps: f64,
    pub latency_p50_ms: f64,
    pub constant_accuracy: f64,
    pub best: ThresholdResult,
    pub fixed: ThresholdResult,
    pub calibrated: Option<ThresholdResult>,
    pub classes: std::collections::BTreeMap<&'static str, ClassCost>,
    /// Mean cost of the trail per held-out frame.
    pub trail_cost_per_frame: Vec<f64>,
    /// The last frame's costmap: (cells seen, mean cell cost 0-100) per ground-truth class.
    pub costmap_classes: std::collections::BTreeMap<&'static str, (usize, f64)>,
    /// `demo --adapt`: the same walk learnt online from nothing.
    pub adapt: Option<AdaptReport>,
}

/// Traversable shares at the paper's fixed threshold over some frames.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Shares {
    pub frames: usize,
    /// Share of trail pixels below the threshold.
    pub trail: f64,
    /// Share of the other ground's pixels (grass, water, boxes, posts, trees; not the sky)
    /// below the threshold.
    pub off_trail: f64,
    /// Share of all pixels without a cost (no model trained yet).
    pub unknown: f64,
    pub classes: std::collections::BTreeMap<&'static str, ClassCost>,
}

/// `demo --adapt`: the whole walk through the robot pipeline with adaptation on, from an
/// untrained autoencoder; the first and last third beside the offline model's held-out
/// third (the same frames as the last third).
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdaptReport {
    pub frames: usize,
    pub first_third: Shares,
    pub last_third: Shares,
    /// The offline demo's model on the same frames as `last_third`.
    pub offline_last_third: Shares,
    pub status: crate::robot::adapt::AdaptStatus,
    /// The frame index at which each new model was first used.
    pub update_frames: Vec<usize>,
    /// Per frame: trail and off-trail traversable share (`adapt.png`).
    pub per_frame: Vec<(f64, f64)>,
}

/// Run the demo into `opts.out`; `log` gets one line per step.
pub fn run(
    gpu: Arc<Gpu>,
    weights: &Arc<VitWeights>,
    label: &str,
    opts: &DemoOptions,
    report: &mut dyn Report,
) -> Result<DemoReport> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let (size, frames) = (opts.size, opts.frames);
    let cells = (size / 14) * (size / 14);
    // about six feature cells per superpixel, as 400 superpixels on 50x50 cells in the paper
    let segments = (cells / 6).clamp(16, 400);
    let bag = out.join("walk.mcap");
    let t = std::time::Instant::now();
    let synth = SynthConfig {
        frames,
        seed: opts.seed,
        ..Default::default()
    };
    write_walk(&bag, &synth, |_| {})?;
    report.line(&format!(
        "1/4 synthesised {frames} frames (scene seed {}) -> {} ({:.1} s)",
        opts.seed,
        bag.display(),
        t.elapsed().as_secs_f64()
    ));
    let train_frames = frames * 2 / 3;
    let cfg = EngineConfig {
        size,
        precision: Precision::F16,
        slic: SlicParams {
            segments,
            ..Default::default()
        },
        cost: CostSettings::for_model(None, None)?,
        placement: crate::engine::Placement::default(),
    };
    let walk = Walk::open(&bag, &WalkOptions::default())?;

    // 2: the training set from the first two thirds.
    let extractor = serde_json::json!({"backbone": label, "size": size, "segments": segments});
    let engine = Stepp::features_only(
        gpu.clone(),
        crate::engine::BackboneSource::of(opts.backend, weights),
        cfg.clone(),
    )?;
    let selected: Vec<u64> = walk
        .image_stamps
        .iter()
        .take(train_frames)
        .copied()
        .collect();
    let ds = training_set(
        &engine,
        &walk,
        &selected,
        &out.join("dataset"),
        extractor.clone(),
        report,
    )?;
    drop(engine);
    report.line(&format!(
        "2/4 extracted {} walked-segment rows from the first {train_frames} frames",
        ds.rows.len()
    ));

    // 3: train, validating on the last frames of the training part.
    let (trained, train_loss_at_best) = train_and_save(&ds, extractor, opts, report)?;

    // 4: the robot pipeline on the held-out third, costs kept for evaluation.
    let model: &Autoencoder = &trained.model;
    let stats = model.stats.clone().expect("training records statistics");
    let mut run_cfg = cfg.clone();
    run_cfg.cost = CostSettings::for_model(Some(stats.clone()), None)?;
    let cost_settings = run_cfg.cost.clone();
    let engine = Stepp::with_backend(
        gpu.clone(),
        crate::engine::BackboneSource::of(opts.backend, weights),
        model,
        run_cfg,
    )?;
    let pipeline = Pipeline::new(engine, walk.camera.clone(), RunConfig::default());
    let run_out = out.join("run.mcap");
    let s = run_heldout(&bag, &run_out, pipeline.into(), &walk, train_frames, report)?;

    // Judge the held-out costs against the walk's ground truth, then draw them.
    let classes = ground_truth(&bag)?;
    let fixed = cost_settings.threshold();
    let calibrated = cost_settings.calibrated_threshold();
    let judged = judge(&bag, &classes, &s.costs, fixed, calibrated)?;
    let overlays = out.join("overlays");
    pictures(
        &walk,
        &classes,
        &s.costs,
        fixed,
        &overlays,
        &out.join("heldout.png"),
    )?;
    let costmap = match &s.last_costmap {
        Some((grid, base)) => costmap_picture(grid, *base, &synth, &out.join("costmap.png"))?,
        None => Default::default(),
    };
    let offline = (&walk, bag.as_path(), &classes, s.costs.as_slice());
    let adapt = opts
        .adapt
        .then(|| adapt_run(&gpu, weights, opts, &cfg, offline, report))
        .transpose()?;
    let ev = &judged.evaluation;
    let best = ev
        .best()
        .ok_or_else(|| Error::Input("no held-out frames".into()))?;
    let fixed_r = ev.at(fixed).expect("the fixed threshold is on the grid");
    let calibrated_r = calibrated.and_then(|c| ev.at(c));
    report.line(&format!(
        "4/4 ran the {} held-out frames -> {} ({:.2} frames/s, latency p50 {:.0} ms); overlays -> {}, strip -> {}",
        s.processed,
        run_out.display(),
        s.processed as f64 / s.wall_s,
        s.percentile(0.5),
        overlays.display(),
        out.join("heldout.png").display()
    ));
    let report = DemoReport {
        weights: label.to_string(),
        adapter: gpu.info.name.clone(),
        size,
        segments,
        frames,
        seed: opts.seed,
        train_frames,
        rows: ds.rows.len(),
        architecture: model.architecture(),
        split: opts.split.name(),
        train_rows: trained.train_rows,
        val_rows: trained.val_rows,
        val_frames: trained.split.val_frames,
        best_epoch: trained.best_epoch,
        best_val_loss: trained.best_val,
        train_loss_at_best,
        calibration_rule: stats.rule.name(),
        calibration_p95: stats.p95,
        run_frames: s.processed,
        run_fps: s.processed as f64 / s.wall_s,
        latency_p50_ms: s.percentile(0.5),
        constant_accuracy: ev.constant_accuracy(),
        best,
        fixed: fixed_r,
        calibrated: calibrated_r,
        classes: judged.classes,
        trail_cost_per_frame: judged.trail_cost_per_frame,
        costmap_classes: costmap,
        adapt,
    };
    crate::io::write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&report)
            .expect("report serialises")
            .as_bytes(),
    )?;
    Ok(report)
}

/// The held-out costs against the ground truth: the evaluation over thresholds (the grid,
/// the fixed and the calibrated one), each class's cost, the trail's cost per frame.
struct Judged {
    evaluation: Evaluation,
    classes: std::collections::BTreeMap<&'static str, ClassCost>,
    trail_cost_per_frame: Vec<f64>,
}

fn judge(
    bag: &Path,
    classes: &HashMap<u64, Vec<u8>>,
    costs: &[(u64, CostFrame)],
    fixed: f32,
    calibrated: Option<f32>,
) -> Result<Judged> {
    let mut grid = parse_thresholds("0:1:0.05").map_err(Error::Config)?;
    grid.push(fixed);
    grid.extend(calibrated);
    let mut ev = Evaluation::new(grid);
    let mut per_class: HashMap<u8, (u64, f64, u64)> = HashMap::new();
    let mut trail_cost_per_frame = vec![];
    for (stamp, cost) in costs {
        let class = classes.get(stamp).ok_or_else(|| {
            Error::format(bag, format!("no ground-truth class image at stamp {stamp}"))
        })?;
        let traversable: Vec<bool> = class.iter().map(|&c| c == Class::Trail as u8).collect();
        ev.add(&cost.cost, &traversable);
        let (mut trail_sum, mut trail_n) = (0.0, 0u64);
        for (&c, &v) in class.iter().zip(&cost.cost) {
            let e = per_class.entry(c).or_default();
            e.0 += 1;
            e.1 += v as f64;
            e.2 += (v < fixed) as u64;
            if c == Class::Trail as u8 {
                trail_sum += v as f64;
                trail_n += 1;
            }
        }
        trail_cost_per_frame.push(trail_sum / trail_n.max(1) as f64);
    }
    let classes = per_class
        .iter()
        .filter_map(|(&c, &(n, sum, below))| {
            Some((
                Class::from_u8(c)?.name(),
                ClassCost {
                    pixels: n,
                    mean_cost: sum / n.max(1) as f64,
                    traversable_at_fixed: below as f64 / n.max(1) as f64,
                },
            ))
        })
        .collect();
    Ok(Judged {
        evaluation: ev,
        classes,
        trail_cost_per_frame,
    })
}

/// Every held-out overlay with the ground-truth trail outlined in green (`overlays/`), and
/// one strip of six of them beside their camera images (`strip`).
fn pictures(
    walk: &Walk,
    classes: &HashMap<u64, Vec<u8>>,
    costs: &[(u64, CostFrame)],
    threshold: f32,
    overlays: &Path,
    strip: &Path,
) -> Result<()> {
    let _ = std::fs::remove_dir_all(overlays);
    std::fs::create_dir_all(overlays).map_err(|e| Error::io(overlays, e))?;
    let by_stamp: HashMap<u64, &[f32]> =
        costs.iter().map(|(t, c)| (*t, c.cost.as_slice())).collect();
    let pick: Vec<u64> = {
        let n = costs.len().min(6);
        (0..n)
            .map(|i| costs[i * costs.len() / n.max(1)].0)
            .collect()
    };
    let mut rows = vec![];
    walk.for_each_image(1, |_, t, rgb| {
        let (Some(cost), Some(class)) = (by_stamp.get(&t), classes.get(&t)) else {
            return Ok(());
        };
        let trail: Vec<bool> = class.iter().map(|&c| c == Class::Trail as u8).collect();
        let green = [0, 230, 0];
        let overlay = crate::pictures::outline(
            &crate::pictures::cost_overlay(&rgb, cost, threshold),
            &trail,
            green,
        );
        crate::pictures::save_png(&overlays.join(format!("{t}.png")), &overlay)?;
        if pick.contains(&t) {
            let camera = crate::pictures::outline(&rgb, &trail, green);
            rows.push(crate::pictures::side_by_side(&[&camera, &overlay], 4));
        }
        Ok(())
    })?;
    crate::pictures::save_png(
        strip,
        &crate::pictures::stacked(&rows.iter().collect::<Vec<_>>(), 4),
    )
}

/// Step 3: train on the training set (validating on its last frames), save the checkpoint
/// and its loss plot; returns the result and the training loss at the best epoch.
fn train_and_save(
    ds: &Dataset,
    extractor: serde_json::Value,
    opts: &DemoOptions,
    report: &mut dyn Report,
) -> Result<(crate::training::train::Trained, f64)> {
    let out = &opts.out;
    let mut trained = train_model(ds, opts)?;
    trained.model.extractor = Some(extractor);
    let model_path = out.join("model.safetensors");
    trained.model.save(&model_path)?;
    crate::pictures::save_png(&out.join("loss.png"), &loss_plot(&trained.log)?)?;
    let train_loss_at_best = trained
        .log
        .iter()
        .find(|e| e.epoch == trained.best_epoch)
        .map(|e| e.train_loss)
        .unwrap_or(f64::NAN);
    report.line(&format!(
        "3/4 trained {} with a {} split ({} training rows, {} validation rows from {} held-out frames): \
         best validation loss {:.4} at epoch {} (training loss {:.4}) -> {}",
        trained.model.architecture(),
        opts.split.name(),
        trained.train_rows,
        trained.val_rows,
        trained.split.val_frames,
        trained.best_val,
        trained.best_epoch,
        train_loss_at_best,
        model_path.display()
    ));
    Ok((trained, train_loss_at_best))
}

/// The autoencoder (paper widths) trained on a dataset with the demo's split and rule.
fn train_model(ds: &Dataset, opts: &DemoOptions) -> Result<crate::training::train::Trained> {
    let row_frames: Vec<RowFrame> = ds
        .rows
        .iter()
        .map(|r| RowFrame {
            recording: r.bag.clone(),
            stamp_ns: r.stamp_ns,
        })
        .collect();
    let cfg = TrainConfig {
        epochs: opts.epochs,
        split: opts.split,
        calibration: opts.calibration,
        widths: Autoencoder::paper_widths(ds.dim),
        ..Default::default()
    };
    train(&ds.features, ds.dim, &row_frames, &cfg, |_, _| Ok(()))
}

/// `costmap.png`: the last frame's costmap beside the scene's ground truth for the same
/// window (trail tan, grass green, water blue, box grey, post and tree brown; the base in
/// black), three pixels per cell; returns each class's cells seen and mean cell cost.
fn costmap_picture(
    grid: &crate::robot::costmap::Grid,
    base: glam::DVec3,
    synth: &SynthConfig,
    path: &Path,
) -> Result<std::collections::BTreeMap<&'static str, (usize, f64)>> {
    let truth = crate::data::synth::ground_class(synth);
    let cost = grid.picture(Some(base));
    let (w, h) = (cost.width, cost.height);
    let mut classes: std::collections::BTreeMap<&'static str, (usize, f64)> = Default::default();
    let mut gt = vec![0u8; w * h * 3];
    for j in 0..grid.height {
        for i in 0..grid.width {
            let (x, y) = grid.centre(i, j);
            let c = truth(x, y);
            let colour = match c {
                Class::Trail => [200, 160, 100],
                Class::Grass => [60, 140, 50],
                Class::Water => [40, 80, 200],
                Class::Box => [150, 150, 160],
                _ => [110, 70, 30],
            };
            let row = h - 1 - j as usize;
            let k = (row * w + i as usize) * 3;
            gt[k..k + 3].copy_from_slice(&colour);
            let v = grid.data[(j * grid.width + i) as usize];
            if v >= 0 {
                let e = classes.entry(c.name()).or_default();
                e.1 += v as f64;
                e.0 += 1;
            }
        }
    }
    for e in classes.values_mut() {
        e.1 /= e.0.max(1) as f64;
    }
    // side by side with a white gap, each cell 3x3 pixels
    let (s, gap) = (3usize, 6usize);
    let (pw, ph) = (2 * w * s + gap, h * s);
    let mut pic = vec![255u8; pw * ph * 3];
    for y in 0..ph {
        for x in 0..w * s {
            let src = ((y / s) * w + x / s) * 3;
            let a = (y * pw + x) * 3;
            pic[a..a + 3].copy_from_slice(&cost.data[src..src + 3]);
            let b = (y * pw + w * s + gap + x) * 3;
            pic[b..b + 3].copy_from_slice(&gt[src..src + 3]);
        }
    }
    crate::pictures::save_png(
        path,
        &RgbImage {
            width: pw,
            height: ph,
            data: pic,
        },
    )?;
    Ok(classes)
}

/// The robot pipeline on the frames after the first `skip`, with the input copied through
/// and overlays, the cost images kept for judging.
fn run_heldout(
    bag: &Path,
    out: &Path,
    pipeline: Arc<Pipeline>,
    walk: &Walk,
    skip: usize,
    report: &mut dyn Report,
) -> Result<crate::robot::runner::RunSummary> {
    let opts = RunOptions {
        depth_topic: None,
        copy_input: true,
        overlay: true,
        realtime: false,
        skip_frames: skip,
        keep_costs: true,
        failure_limit: crate::robot::pipeline::DEFAULT_FAILURE_LIMIT,
        ..Default::default()
    };
    let s = run_bag(bag, out, pipeline, walk, &opts, |done, total| {
        report.progress("   run: frames", done as u64, Some(total as u64));
    })?;
    report.finish("   run: frames");
    Ok(s)
}

/// The training set (`dir`, made afresh): features of the superpixels the future path of
/// each `selected` frame touches, through the engine's own feature path.
fn training_set(
    engine: &Stepp,
    walk: &Walk,
    selected: &[u64],
    dir: &Path,
    extractor: serde_json::Value,
    report: &mut dyn Report,
) -> Result<Dataset> {
    let _ = std::fs::remove_dir_all(dir);
    let mut ds = Dataset::open_or_create(dir, engine.vit().embed_dim, extractor)?;
    let paths = walk_paths(
        walk,
        &PathConfig {
            camera_height: walk.require_camera_height()?,
            ..Default::default()
        },
    )?;
    extract_walk(
        engine,
        walk,
        &paths,
        &mut ds,
        "walk.mcap",
        selected,
        |done, total, _| {
            report.progress("   extract: frames", done as u64, Some(total as u64));
            Ok(())
        },
    )?;
    report.finish("   extract: frames");
    Ok(ds)
}

/// Traversable shares at `fixed` over `costs`, per class and trail against the rest of
/// the ground.
fn shares(
    bag: &Path,
    classes: &HashMap<u64, Vec<u8>>,
    costs: &[(u64, CostFrame)],
    fixed: f32,
) -> Result<Shares> {
    let judged = judge(bag, classes, costs, fixed, None)?;
    let (mut off_below, mut off_n) = (0.0, 0u64);
    for (name, c) in &judged.classes {
        if *name != Class::Trail.name() && *name != Class::Sky.name() {
            off_below += c.traversable_at_fixed * c.pixels as f64;
            off_n += c.pixels;
        }
    }
    let all: usize = costs.iter().map(|(_, c)| c.cost.len()).sum();
    let unknown: usize = costs
        .iter()
        .map(|(_, c)| c.cost.iter().filter(|v| v.is_nan()).count())
        .sum();
    Ok(Shares {
        frames: costs.len(),
        trail: judged
            .classes
            .get(Class::Trail.name())
            .map_or(0.0, |c| c.traversable_at_fixed),
        off_trail: off_below / off_n.max(1) as f64,
        unknown: unknown as f64 / all.max(1) as f64,
        classes: judged.classes,
    })
}

/// The offline part's walk, bag, ground truth and held-out costs.
type Offline<'a> = (
    &'a Walk,
    &'a Path,
    &'a HashMap<u64, Vec<u8>>,
    &'a [(u64, CostFrame)],
);

/// `demo --adapt`: the whole walk with online adaptation from an untrained autoencoder
/// (nothing trained offline), judged on its first and last third beside the offline
/// model's held-out third, with `adapt/adapt.png` and `adapt/run.mcap`.
fn adapt_run(
    gpu: &Arc<Gpu>,
    weights: &Arc<VitWeights>,
    opts: &DemoOptions,
    cfg: &EngineConfig,
    (walk, bag, classes, offline_costs): Offline,
    report: &mut dyn Report,
) -> Result<AdaptReport> {
    use crate::robot::adapt::{AdaptConfig, Adaptation, Pace};
    let dir = opts.out.join("adapt");
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let seed = opts.seed;
    let untrained = crate::training::online::OnlineTrainer::fresh(&Autoencoder::PAPER_WIDTHS, seed);
    let engine = Stepp::with_backend(
        gpu.clone(),
        crate::engine::BackboneSource::of(opts.backend, weights),
        &untrained,
        cfg.clone(),
    )?;
    // In step with the frames (reproducible); every frame gives rows and few are held out,
    // since a demo walk is short.
    let acfg = AdaptConfig {
        path: PathConfig {
            camera_height: walk.require_camera_height()?,
            // 25 frames (3 m at the walk's 1.2 m/s) rather than the offline 40: online, a
            // frame gives rows only once its horizon is walked, so learning starts sooner
            horizon: crate::data::path::Horizon::Frames(25),
            ..Default::default()
        },
        replay: crate::training::online::ReplayConfig {
            holdout_frames: 4,
            // ~16 frames of a demo walk's rows: the whole walk's would keep the first,
            // nearly untrained models' errors in the sample
            calibration_rows: 40,
            ..Default::default()
        },
        frame_stride: 1,
        min_rows: 16,
        pace: Pace::Frames {
            // few steps per frame: a short walk's rows are few, and more steps overfit
            // them, letting off-trail terrain through (the book's Online adaptation chapter
            // has the figures for 40 a frame)
            steps: 4,
            update_frames: 2,
        },
        seed,
        ..Default::default()
    };
    let extractor = serde_json::json!({"size": cfg.size, "segments": cfg.slic.segments});
    let a = Adaptation::new(acfg, walk.camera.clone(), &untrained, true, extractor)?;
    let pipeline = Arc::new(
        Pipeline::new(engine, walk.camera.clone(), RunConfig::default()).with_adaptation(a),
    );
    let run_out = dir.join("run.mcap");
    let s = run_heldout(bag, &run_out, pipeline, walk, 0, report)?;
    let fixed = CostSettings::for_model(None, None)?.threshold();
    let n = s.costs.len();
    let first = shares(bag, classes, &s.costs[..n / 3], fixed)?;
    let last_from = n - n / 3;
    let last = shares(bag, classes, &s.costs[last_from..], fixed)?;
    // the offline model's frames that are the adaptive run's last third
    let wanted: std::collections::HashSet<u64> = s.costs[last_from..].iter().map(|c| c.0).collect();
    let offline: Vec<(u64, CostFrame)> = offline_costs
        .iter()
        .filter(|c| wanted.contains(&c.0))
        .cloned()
        .collect();
    let offline_last = shares(bag, classes, &offline, fixed)?;
    let mut per_frame = vec![];
    let mut update_frames = vec![];
    for (i, c) in s.costs.iter().enumerate() {
        let one = shares(bag, classes, std::slice::from_ref(c), fixed)?;
        per_frame.push((one.trail, one.off_trail));
        if i > 0 && c.1.model != s.costs[i - 1].1.model {
            update_frames.push(i);
        }
    }
    let status = s.adapt.clone().unwrap_or_default();
    crate::pictures::save_png(&dir.join("adapt.png"), &adapt_plot(&per_frame, &s.costs)?)?;
    report.line(&format!(
        "adapt: the whole walk ({n} frames) learnt online from an untrained model: {} models, {} rows -> {}",
        status.updates,
        status.rows_added,
        dir.join("adapt.png").display()
    ));
    Ok(AdaptReport {
        frames: n,
        first_third: first,
        last_third: last,
        offline_last_third: offline_last,
        status,
        update_frames,
        per_frame,
    })
}

/// Trail and off-trail traversable share per frame over the walk, with the model version
/// (scaled to 0-1) stepping up at each update.
fn adapt_plot(per_frame: &[(f64, f64)], costs: &[(u64, CostFrame)]) -> Result<RgbImage> {
    let trail: Vec<(f64, f64)> = per_frame
        .iter()
        .enumerate()
        .map(|(i, p)| (i as f64, p.0))
        .collect();
    let off: Vec<(f64, f64)> = per_frame
        .iter()
        .enumerate()
        .map(|(i, p)| (i as f64, p.1))
        .collect();
    let top = costs.iter().map(|c| c.1.model).max().unwrap_or(0).max(1) as f64;
    let version: Vec<(f64, f64)> = costs
        .iter()
        .enumerate()
        .map(|(i, c)| (i as f64, c.1.model as f64 / top))
        .collect();
    crate::pictures::line_plot(&crate::pictures::Plot {
        title: "online adaptation: traversable at the paper's 0.35",
        x_label: "frame",
        y_label: "share of pixels",
        log_y: false,
        series: vec![
            ("trail", &trail, [44, 160, 44]),
            ("off trail", &off, [214, 39, 40]),
            ("model version (steps = updates)", &version, [120, 120, 120]),
        ],
    })
}

/// Ground-truth class images of a synthetic walk, by stamp.
fn ground_truth(bag: &Path) -> Result<HashMap<u64, Vec<u8>>> {
    let mut out = HashMap::new();
    for m in Bag::open(bag)?.messages()? {
        let m = m?;
        if m.topic() == CLASS_TOPIC {
            let what = format!("{}: {}", bag.display(), m.describe());
            let img = Image::decode(&mut CdrReader::new(&m.data, &what)?)?;
            if img.encoding != "mono8" || img.data.len() != (img.width * img.height) as usize {
                return Err(Error::Input(format!(
                    "{what}: expected a packed mono8 class image"
                )));
            }
            out.insert(img.header.stamp_ns, img.data);
        }
    }
    Ok(out)
}

impl DemoReport {
    /// The lines `stepp demo` prints at the end.
    pub fn summary_lines(&self) -> Vec<String> {
        let mut v = vec![format!(
            "held-out frames against the synthetic ground truth (trail = traversable): at the paper's fixed threshold {:.2}: accuracy {:.3}, IoU {:.3}{}; best threshold {:.2} (chosen on these labels): accuracy {:.3}, IoU {:.3}; a constant predictor gets {:.3}",
            self.fixed.threshold,
            self.fixed.accuracy,
            self.fixed.iou,
            self.calibrated
                .as_ref()
                .filter(|c| (c.threshold - self.fixed.threshold).abs() > 1e-6)
                .map(|c| format!(
                    "; at the calibrated threshold {:.2}: accuracy {:.3}, IoU {:.3}",
                    c.threshold, c.accuracy, c.iou
                ))
                .unwrap_or_default(),
            self.best.threshold,
            self.best.accuracy,
            self.best.iou,
            self.constant_accuracy
        )];
        let mut classes: Vec<_> = self.classes.iter().collect();
        classes.sort_by(|a, b| a.1.mean_cost.total_cmp(&b.1.mean_cost));
        v.push(format!(
            "cost by class (mean; share traversable at {:.2}): {}",
            self.fixed.threshold,
            classes
                .iter()
                .map(|(n, c)| format!(
                    "{n} {:.2} ({:.0}%)",
                    c.mean_cost,
                    100.0 * c.traversable_at_fixed
                ))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        if let Some(a) = &self.adapt {
            let pct = |s: &Shares| {
                format!(
                    "trail {:.0}%, off trail {:.0}% traversable, {:.0}% unknown ({} frames)",
                    100.0 * s.trail,
                    100.0 * s.off_trail,
                    100.0 * s.unknown,
                    s.frames
                )
            };
            v.push(format!(
                "online adaptation from nothing, at {:.2}: first third {}; last third {}; the offline model on the same last-third frames {}; {} models from {} rows",
                self.fixed.threshold,
                pct(&a.first_third),
                pct(&a.last_third),
                pct(&a.offline_last_third),
                a.status.updates,
                a.status.rows_added
            ));
        }
        let mut cells: Vec<_> = self.costmap_classes.iter().collect();
        cells.sort_by(|a, b| a.1.1.total_cmp(&b.1.1));
        v.push(format!(
            "last costmap (/stepp/costmap, costmap.png), mean cell cost 0-100 by ground-truth class (cells seen): {}",
            cells
                .iter()
                .map(|(n, (k, c))| format!("{n} {c:.0} ({k})"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        v
    }
}
