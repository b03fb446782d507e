//! `stepp extract` as one library call, for the CLI and for embedders (the Python package,
//! its Ray workers): the features-only engine opened as the CLI opens it, the settings that
//! pick each bag's frames and footprints, and the extraction of bags into a resumable
//! dataset folder, with progress after every frame. The caller's progress callback may stop
//! the work (an `Err` from it is returned as is): what was committed stays, and the same
//! call later resumes from there.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::cost::CostSettings;
use crate::data::path::{Horizon, PathConfig};
use crate::data::walk::{Walk, WalkOptions};
use crate::engine::{BackboneSource, EngineConfig, ModelInfo, Stepp};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, GpuOptions};
use crate::model::{Options, load_weights};
use crate::segments::SlicParams;
use crate::training::dataset::{Dataset, extract_walk};

/// Which frames of each bag give rows, and the footprint that picks them (the CLI's
/// `--every`, `--skip`, `--limit`, `--horizon-*`, `--footprint` and the walk flags).
#[derive(Clone, Debug)]
pub struct ExtractSettings {
    pub walk: WalkOptions,
    /// Every K-th image.
    pub every: usize,
    /// Images left out at the start of each bag (after `every`).
    pub skip: usize,
    /// At most this many images of each bag (after `skip`).
    pub limit: Option<usize>,
    pub horizon: Horizon,
    /// Footprint width, m.
    pub footprint: f64,
}

impl Default for ExtractSettings {
    fn default() -> Self {
        ExtractSettings {
            walk: WalkOptions::default(),
            every: 1,
            skip: 0,
            limit: None,
            horizon: Horizon::Frames(40),
            footprint: 0.3,
        }
    }
}

/// What an extraction tells its caller as it goes.
pub enum ExtractEvent<'a> {
    /// One more frame of `bag` committed: `done` of the `total` it had left to do; the
    /// dataset now holds `rows` rows.
    Frame {
        bag: &'a str,
        done: usize,
        total: usize,
        rows: usize,
    },
    /// `bag` is finished.
    Bag(&'a BagExtracted),
}

/// One bag's part of an extraction.
#[derive(Clone, Debug, PartialEq)]
pub struct BagExtracted {
    /// The bag as given (its rows' `bag`).
    pub bag: String,
    /// Frames extracted now (0: all were done by an earlier run).
    pub new_frames: usize,
    /// The dataset's rows once this bag was done.
    pub rows: usize,
    /// Images outside the odometry's time range, skipped.
    pub outside_odometry: usize,
}

/// What `extract` did.
#[derive(Clone, Debug, PartialEq)]
pub struct Extracted {
    pub dataset: PathBuf,
    pub rows: usize,
    /// Rows added now (the rest were there from an earlier, interrupted run).
    pub new_rows: usize,
    pub bags: Vec<BagExtracted>,
}

/// The engine `stepp extract` runs: the backbone, SLIC and pooling, no autoencoder, with
/// `opts`' weights, size, superpixels, precision, backend and adapter (700, 400 and 15
/// where unset). Its `info().weights` names the backbone, and `info().backend` says which
/// backend runs it and why.
pub fn extraction_engine(opts: &Options) -> Result<Stepp> {
    let (w, label) = load_weights(&opts.weights)?;
    let config = EngineConfig {
        size: opts.size.unwrap_or(700),
        precision: opts.precision,
        slic: SlicParams {
            segments: opts.segments.unwrap_or(400),
            compactness: opts.compactness.unwrap_or(15.0),
            ..Default::default()
        },
        cost: CostSettings::for_model(None, None)?,
        placement: opts.placement,
    };
    let gpu = match &opts.gpu {
        Some(g) => g.clone(),
        None => Arc::new(Gpu::new(GpuOptions {
            adapter: opts.adapter.clone(),
            ..Default::default()
        })?),
    };
    crate::tune::ensure(&gpu);
    let (backend, why) = opts.backend.resolve(&gpu);
    let w = Arc::new(w);
    let architecture = format!(
        "features only: ViT dim {}, depth {}",
        w.config.embed_dim, w.config.depth
    );
    let mut engine = Stepp::features_only(gpu, BackboneSource::of(backend, &w), config)?;
    engine.info = Some(ModelInfo {
        model: PathBuf::from("none (features only)"),
        architecture,
        weights: label,
        backend: why,
    });
    Ok(engine)
}

/// The extractor settings a dataset records (and `train` puts into the checkpoint, where
/// inference takes them): the backbone, input size, precision run and superpixels.
pub fn extractor_settings(engine: &Stepp) -> serde_json::Value {
    let c = engine.config();
    serde_json::json!({
        "backbone": engine.info().map_or("", |i| i.weights.as_str()),
        "size": c.size, "precision": engine.precision().name(),
        "segments": c.slic.segments, "compactness": c.slic.compactness,
    })
}

/// Extract `bags` into the dataset folder `out` (made, or resumed: frames an earlier run
/// committed are not extracted again; a folder made with other extractor settings is
/// refused). Each bag is opened before anything is written for it, so a bag that cannot
/// be read leaves no new folder behind. `progress` hears of every frame and every bag.
pub fn extract(
    engine: &Stepp,
    bags: &[PathBuf],
    out: &Path,
    settings: &ExtractSettings,
    mut progress: impl FnMut(ExtractEvent) -> Result<()>,
) -> Result<Extracted> {
    if bags.is_empty() {
        return Err(Error::Config("no bags to extract".into()));
    }
    let extractor = extractor_settings(engine);
    let dim = engine.vit().embed_dim;
    let mut ds: Option<Dataset> = None;
    let mut resumed = 0;
    let mut done = vec![];
    for b in bags {
        let walk = Walk::open(b, &settings.walk)?;
        let cfg = PathConfig {
            horizon: settings.horizon,
            camera_height: walk.require_camera_height()?,
            footprint: settings.footprint,
            ..Default::default()
        };
        let paths = crate::data::path::walk_paths(&walk, &cfg)?;
        if ds.is_none() {
            let d = Dataset::open_or_create(out, dim, extractor.clone())?;
            resumed = d.rows.len();
            ds = Some(d);
        }
        let set = ds.as_mut().expect("made above");
        let name = b.display().to_string();
        let selected: Vec<u64> = walk
            .image_stamps
            .iter()
            .step_by(settings.every.max(1))
            .skip(settings.skip)
            .take(settings.limit.unwrap_or(usize::MAX))
            .copied()
            .collect();
        let mut new_frames = 0;
        extract_walk(
            engine,
            &walk,
            &paths,
            set,
            &name,
            &selected,
            |d, total, rows| {
                new_frames = d;
                progress(ExtractEvent::Frame {
                    bag: &name,
                    done: d,
                    total,
                    rows,
                })
            },
        )?;
        let bag = BagExtracted {
            bag: name,
            new_frames,
            rows: set.rows.len(),
            outside_odometry: walk.skipped,
        };
        progress(ExtractEvent::Bag(&bag))?;
        done.push(bag);
    }
    let ds = ds.expect("at least one bag");
    ds.write_npy()?;
    Ok(Extracted {
        dataset: out.to_path_buf(),
        rows: ds.rows.len(),
        new_rows: ds.rows.len() - resumed,
        bags: done,
    })
}
