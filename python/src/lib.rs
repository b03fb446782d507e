//! `stepp._stepp`: the engine for Python. `Engine` opens a model exactly as the CLI does
//! (`stepp::Stepp::from_checkpoint`), `Engine.process` takes an (H, W, 3) uint8 NumPy
//! array and gives the cost image, the superpixels and their costs as NumPy arrays. The GIL
//! is released while the engine works, so Python threads run engines concurrently.
//! The offline half calls the library functions `stepp extract` and `stepp train` call
//! (`training::extract::extract`, `training::train::TrainingSet`), also without the GIL,
//! their progress to a callback or Python's `logging`.

mod cli;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use stepp::backend::BackendChoice;
use stepp::cost::Normalize;
use stepp::data::path::Horizon;
use stepp::gpu::Precision;
use stepp::training::extract::{ExtractEvent, ExtractSettings};
use stepp::{Error, ErrorKind, Options, RgbView, Stepp, Weights};

/// A stepp error as the Python exception a caller expects: a missing file is
/// FileNotFoundError, bad data or settings ValueError, the GPU's troubles RuntimeError.
fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e.kind() {
        ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
        ErrorKind::Io => PyOSError::new_err(msg),
        ErrorKind::BadFile | ErrorKind::BadInput | ErrorKind::Config => PyValueError::new_err(msg),
        _ => PyRuntimeError::new_err(msg),
    }
}

fn parse<T: clap::ValueEnum>(what: &str, s: &str) -> PyResult<T> {
    T::from_str(s, true).map_err(|_| {
        let names: Vec<String> = T::value_variants()
            .iter()
            .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_string()))
            .collect();
        PyValueError::new_err(format!(
            "{what}={s:?}: expected one of {}",
            names.join(", ")
        ))
    })
}

/// The frame, copied out of the caller's array while the GIL is held. Reading it in place
/// after the GIL is released would race with any Python thread writing to the array (or
/// to another view of its memory: numpy's read-only borrow guards against Rust writers
/// only), on memory Rust takes as immutable. A C-contiguous array is one memcpy.
fn frame_copy(rgb: &PyReadonlyArray3<'_, u8>) -> Vec<u8> {
    match rgb.as_slice() {
        Ok(s) => s.to_vec(),
        Err(_) => rgb.as_array().iter().copied().collect(),
    }
}

/// `extrinsic=[x, y, z, qx, qy, qz, qw]`: the camera optical frame in the odometry child
/// frame (`stepp extract --extrinsic`).
fn pose(v: &[f64]) -> PyResult<stepp::data::geometry::Rigid> {
    let v: [f64; 7] = v.try_into().map_err(|_| {
        PyValueError::new_err(format!(
            "extrinsic needs 7 numbers (x y z qx qy qz qw), got {}",
            v.len()
        ))
    })?;
    stepp::data::geometry::Rigid::from_pose(&stepp::data::messages::Pose {
        position: [v[0], v[1], v[2]],
        orientation: [v[3], v[4], v[5], v[6]],
    })
    .map_err(to_py)
}

/// `intrinsics=[fx, fy, cx, cy, width, height]`: a pinhole camera instead of CameraInfo.
fn pinhole(v: &[f64]) -> PyResult<stepp::data::geometry::Camera> {
    let v: [f64; 6] = v.try_into().map_err(|_| {
        PyValueError::new_err(format!(
            "intrinsics needs 6 numbers (fx fy cx cy width height), got {}",
            v.len()
        ))
    })?;
    Ok(stepp::data::geometry::Camera {
        fx: v[0],
        fy: v[1],
        cx: v[2],
        cy: v[3],
        width: v[4] as u32,
        height: v[5] as u32,
        model: stepp::data::geometry::Distortion::None,
        d: vec![],
    })
}

/// Progress of work running without the GIL, told to the caller: each event as a dict to
/// `callback`, or without one as a line to Python's logger `logger` (every 5 s, and every
/// `always` event). The GIL is taken for each event; a pending signal (Ctrl-C) or the
/// callback's exception is kept and stops the work, and `result` then raises it.
struct Reporter<'a> {
    callback: Option<&'a Py<PyAny>>,
    logger: &'static str,
    last: Option<Instant>,
    error: Option<PyErr>,
}

const LOG_EVERY: Duration = Duration::from_secs(5);

impl<'a> Reporter<'a> {
    fn new(callback: Option<&'a Py<PyAny>>, logger: &'static str) -> Self {
        Reporter {
            callback,
            logger,
            last: None,
            error: None,
        }
    }

    fn event(
        &mut self,
        always: bool,
        fill: impl FnOnce(&Bound<'_, PyDict>) -> PyResult<()>,
        line: impl FnOnce() -> String,
    ) -> stepp::Result<()> {
        let outcome = Python::attach(|py| -> PyResult<()> {
            py.check_signals()?;
            if let Some(cb) = self.callback {
                let d = PyDict::new(py);
                fill(&d)?;
                cb.call1(py, (d,))?;
            } else if always || self.last.is_none_or(|t| t.elapsed() >= LOG_EVERY) {
                self.last = Some(Instant::now());
                py.import("logging")?
                    .call_method1("getLogger", (self.logger,))?
                    .call_method1("info", (line(),))?;
            }
            Ok(())
        });
        outcome.map_err(|e| {
            self.error = Some(e);
            Error::Input("stopped by the Python caller".into())
        })
    }

    fn extract_event(&mut self, e: &ExtractEvent) -> stepp::Result<()> {
        match *e {
            ExtractEvent::Frame {
                bag,
                done,
                total,
                rows,
            } => self.event(
                false,
                |d| {
                    d.set_item("bag", bag)?;
                    d.set_item("frames_done", done)?;
                    d.set_item("frames_total", total)?;
                    d.set_item("rows", rows)
                },
                || format!("{bag}: {done}/{total} frames, {rows} rows"),
            ),
            ExtractEvent::Bag(b) => self.event(
                true,
                |d| {
                    fill_bag(d, b)?;
                    d.set_item("finished", true)
                },
                || {
                    format!(
                        "{}: {} rows ({} frames extracted now, {} outside the odometry's time range skipped)",
                        b.bag, b.rows, b.new_frames, b.outside_odometry
                    )
                },
            ),
        }
    }

    /// The work's result: the kept Python exception where the caller stopped it.
    fn result<T>(&mut self, r: stepp::Result<T>) -> PyResult<T> {
        match (r, self.error.take()) {
            (Err(_), Some(e)) => Err(e),
            (r, _) => r.map_err(to_py),
        }
    }
}

fn fill_bag(d: &Bound<'_, PyDict>, b: &stepp::training::extract::BagExtracted) -> PyResult<()> {
    d.set_item("bag", &b.bag)?;
    d.set_item("new_frames", b.new_frames)?;
    d.set_item("rows", b.rows)?;
    d.set_item("outside_odometry", b.outside_odometry)
}

fn bag_dict<'py>(
    py: Python<'py>,
    b: &stepp::training::extract::BagExtracted,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    fill_bag(&d, b)?;
    Ok(d)
}

/// A dataset folder as committed (`Dataset::open`, which writes nothing: one still being
/// extracted may be read): a dict of `dim`, `extractor` (JSON text), `features` (float32
/// (N, dim)) and the rows' columns `bag` (a list), `stamp_ns` (uint64), `segment`,
/// `segment_pixels`, `path_pixels` (uint32). `stepp.Dataset` wraps it.
#[pyfunction]
fn _open_dataset(py: Python<'_>, path: PathBuf) -> PyResult<Py<PyAny>> {
    let ds = py
        .detach(|| stepp::training::dataset::Dataset::open(&path))
        .map_err(to_py)?;
    let n = ds.rows.len();
    let d = PyDict::new(py);
    d.set_item("dim", ds.dim)?;
    d.set_item("extractor", ds.extractor.to_string())?;
    d.set_item(
        "features",
        PyArray1::from_vec(py, ds.features).reshape([n, ds.dim])?,
    )?;
    let col = |f: fn(&stepp::training::dataset::Row) -> u32| -> Vec<u32> {
        ds.rows.iter().map(f).collect()
    };
    d.set_item(
        "stamp_ns",
        PyArray1::from_vec(py, ds.rows.iter().map(|r| r.stamp_ns).collect()),
    )?;
    d.set_item("segment", PyArray1::from_vec(py, col(|r| r.segment)))?;
    d.set_item(
        "segment_pixels",
        PyArray1::from_vec(py, col(|r| r.segment_pixels)),
    )?;
    d.set_item(
        "path_pixels",
        PyArray1::from_vec(py, col(|r| r.path_pixels)),
    )?;
    let bags: Vec<String> = ds.rows.into_iter().map(|r| r.bag).collect();
    d.set_item("bag", bags)?;
    Ok(d.into_any().unbind())
}

/// What `stepp train --dataset D... --out OUT` does (`TrainingSet::open`, then
/// `train_and_save`), the GIL released; `progress(event)` after every epoch (`epoch`,
/// `epochs`, `train_loss`, `val_loss` (None between validations), `eta_s`), else the logger
/// "stepp.train" every 5 s. Returns the summary (JSON text) `stepp train` prints.
#[pyfunction]
#[pyo3(signature = (datasets, out, *, epochs=200, seed=0, arch=None, val_every=5,
                    split="time", val_gap_frames=5, calibration="p95", progress=None))]
#[allow(clippy::too_many_arguments)]
fn _train(
    py: Python<'_>,
    datasets: Vec<PathBuf>,
    out: PathBuf,
    epochs: usize,
    seed: u64,
    arch: Option<Vec<usize>>,
    val_every: usize,
    split: &str,
    val_gap_frames: usize,
    calibration: &str,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    use stepp::training::train::{TrainConfig, TrainingSet};
    let split = parse("split", split)?;
    let calibration = parse("calibration", calibration)?;
    if val_every == 0 {
        return Err(PyValueError::new_err("val_every must be at least 1"));
    }
    let set = py.detach(|| TrainingSet::open(&datasets)).map_err(to_py)?;
    let cfg = TrainConfig {
        widths: arch.unwrap_or_else(|| stepp::autoencoder::Autoencoder::paper_widths(set.dim)),
        epochs,
        seed,
        val_every,
        split,
        gap_frames: val_gap_frames,
        calibration,
        ..Default::default()
    };
    log::info!(
        target: "stepp::train",
        "training {:?} on {} rows",
        cfg.widths,
        set.rows()
    );
    let mut report = Reporter::new(progress.as_ref(), "stepp.train");
    let summary = py.detach(|| {
        set.train_and_save(&out, &cfg, |e, eta| {
            let (epoch, train_loss, val_loss) = (e.epoch, e.train_loss, e.val_loss);
            report.event(
                false,
                |d| {
                    d.set_item("epoch", epoch)?;
                    d.set_item("epochs", epochs)?;
                    d.set_item("train_loss", train_loss)?;
                    d.set_item("val_loss", val_loss)?;
                    d.set_item("eta_s", eta)
                },
                || format!("epoch {epoch}/{epochs}: train {train_loss:.5}, ETA {eta:.0} s"),
            )
        })
    });
    Ok(report.result(summary)?.to_string())
}

/// A trained STEPP model on this machine's GPU (or CPU adapter), ready for frames.
///
/// Engine(model=None, weights=None, size=None, backend="auto", precision="f16",
///        segments=None, compactness=None, normalize=None, adapter=None)
///
/// model: the authors' .pth or a stepp .safetensors checkpoint, or a `stepp weights
///     fetch` name ("stepp-all"); None: the backbone alone, opened as `stepp extract`
///     opens it (size 700, 400 superpixels, compactness 15 unless given), for `extract`
///     (`process` needs a model).
/// weights: DINOv2 weights (.pth, .safetensors or a folder); None looks them up as the
///     CLI does (STEPP_WEIGHTS, STEPP_WEIGHTS_DIR, weights/); "seeded" for seeded random
///     ViT-S/14 weights (the features then mean nothing).
/// size, segments, compactness: None takes what the checkpoint recorded (else 700, 400,
///     15, the paper's).
/// backend: "auto" (the fastest here), "wgpu", "onnx" or "cpu".
#[pyclass(frozen, module = "stepp")]
struct Engine {
    inner: Stepp,
}

/// One frame's results.
#[pyclass(frozen, module = "stepp", name = "Result")]
struct FrameResult {
    /// float32 (H, W): the cost at every pixel of the photo (below `threshold`: traversable).
    #[pyo3(get)]
    cost: Py<PyAny>,
    /// int32 (S, S): the superpixel of every pixel of the engine's square input.
    #[pyo3(get)]
    segments: Py<PyAny>,
    /// float32 (n,): each superpixel's cost.
    #[pyo3(get)]
    segment_costs: Py<PyAny>,
    /// float32 (n,): each superpixel's reconstruction error (before normalisation).
    #[pyo3(get)]
    segment_errors: Py<PyAny>,
    /// Milliseconds the engine took (the GIL released), for measuring the call's overhead.
    #[pyo3(get)]
    engine_ms: f64,
}

#[pymethods]
impl Engine {
    #[new]
    #[pyo3(signature = (model=None, weights=None, size=None, backend="auto", precision="f16",
                        segments=None, compactness=None, normalize=None, adapter=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: Option<PathBuf>,
        weights: Option<PathBuf>,
        size: Option<usize>,
        backend: &str,
        precision: &str,
        segments: Option<usize>,
        compactness: Option<f32>,
        normalize: Option<&str>,
        adapter: Option<String>,
    ) -> PyResult<Engine> {
        let opts = Options {
            weights: match weights {
                None => Weights::Lookup,
                Some(p) if p.as_os_str() == "seeded" => Weights::Seeded,
                Some(p) => Weights::Path(p),
            },
            size,
            segments,
            compactness,
            precision: parse::<Precision>("precision", precision)?,
            normalize: normalize
                .map(|n| parse::<Normalize>("normalize", n))
                .transpose()?,
            backend: parse::<BackendChoice>("backend", backend)?,
            adapter,
            ..Default::default()
        };
        if model.is_none() && opts.normalize.is_some() {
            return Err(PyValueError::new_err(
                "normalize needs a model (an engine without one extracts features only)",
            ));
        }
        // opening compiles kernels and may tune them: seconds, without the GIL
        let inner = py
            .detach(|| match &model {
                Some(m) => Stepp::from_checkpoint(m, &opts),
                None => stepp::training::extract::extraction_engine(&opts),
            })
            .map_err(to_py)?;
        Ok(Engine { inner })
    }

    /// What `stepp extract --bag BAG... --out OUT` does, with this engine's backbone, size,
    /// superpixels and precision: the features of the superpixels each future footprint
    /// touches, appended frame by frame to the dataset folder `out` (made, or resumed: the
    /// frames an earlier, interrupted call committed are not extracted again). `bag`: one
    /// bag or a list. The settings are `stepp extract`'s flags. `progress(event)` gets a
    /// dict after every frame (`bag`, `frames_done`, `frames_total`, `rows`) and after every
    /// bag (`bag`, `finished`: True, `new_frames`, `rows`, `outside_odometry`); without
    /// one, progress goes to the logger "stepp.extract" every 5 s and once per bag. An
    /// exception from the callback, or Ctrl-C, stops the extraction (what was committed
    /// stays). The GIL is released while frames are extracted. Returns a dict: `dataset`,
    /// `rows`, `new_rows`, `bags` (one dict per bag, as its `finished` event).
    #[pyo3(signature = (bag, out, *, progress=None, every=1, skip=0, limit=None,
                        horizon_frames=40, horizon_m=None, footprint=0.3, image_topic=None,
                        camera_info_topic=None, odom_topic=None, camera_height=None,
                        extrinsic=None, intrinsics=None))]
    #[allow(clippy::too_many_arguments)]
    fn extract(
        &self,
        py: Python<'_>,
        bag: &Bound<'_, PyAny>,
        out: PathBuf,
        progress: Option<Py<PyAny>>,
        every: usize,
        skip: usize,
        limit: Option<usize>,
        horizon_frames: usize,
        horizon_m: Option<f64>,
        footprint: f64,
        image_topic: Option<String>,
        camera_info_topic: Option<String>,
        odom_topic: Option<String>,
        camera_height: Option<f64>,
        extrinsic: Option<Vec<f64>>,
        intrinsics: Option<Vec<f64>>,
    ) -> PyResult<Py<PyAny>> {
        let bags: Vec<PathBuf> = match bag.extract::<PathBuf>() {
            Ok(b) => vec![b],
            Err(_) => bag
                .extract()
                .map_err(|_| PyValueError::new_err("bag must be a path or a list of paths"))?,
        };
        let settings = ExtractSettings {
            walk: stepp::data::walk::WalkOptions {
                image_topic,
                camera_info_topic,
                odom_topic,
                extrinsic: extrinsic.map(|v| pose(&v)).transpose()?,
                camera_height,
                intrinsics: intrinsics.map(|v| pinhole(&v)).transpose()?,
            },
            every,
            skip,
            limit,
            horizon: horizon_m.map_or(Horizon::Frames(horizon_frames), Horizon::Metres),
            footprint,
        };
        let engine = &self.inner;
        let mut report = Reporter::new(progress.as_ref(), "stepp.extract");
        let done = py.detach(|| {
            stepp::training::extract::extract(engine, &bags, &out, &settings, |e| {
                report.extract_event(&e)
            })
        });
        let done = report.result(done)?;
        let d = PyDict::new(py);
        d.set_item("dataset", done.dataset.display().to_string())?;
        d.set_item("rows", done.rows)?;
        d.set_item("new_rows", done.new_rows)?;
        let bags: PyResult<Vec<Bound<'_, PyDict>>> =
            done.bags.iter().map(|b| bag_dict(py, b)).collect();
        d.set_item("bags", bags?)?;
        Ok(d.into_any().unbind())
    }

    /// The extractor settings a dataset made by `extract` records (JSON text): the
    /// backbone, size, precision and superpixels.
    #[getter]
    fn _extractor_json(&self) -> String {
        stepp::training::extract::extractor_settings(&self.inner).to_string()
    }

    /// The cost of one photo: `rgb` is an (H, W, 3) uint8 array of any strides. It is
    /// copied in before the GIL is released, so the result is that of the array as it
    /// was at the call, whatever other threads write to it meanwhile.
    fn process(&self, py: Python<'_>, rgb: &Bound<'_, PyAny>) -> PyResult<FrameResult> {
        let arr = rgb.cast::<numpy::PyUntypedArray>().map_err(|_| {
            PyValueError::new_err(format!(
                "rgb must be a numpy.ndarray of uint8, shape (H, W, 3); got {}",
                rgb.get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            ))
        })?;
        let dtype = arr.dtype().to_string();
        let shape = arr.shape().to_vec();
        let rgb: PyReadonlyArray3<u8> = rgb.extract().map_err(|_| {
            PyValueError::new_err(format!(
                "rgb must be uint8 of shape (H, W, 3); got dtype {dtype}, shape {shape:?}"
            ))
        })?;
        let [h, w, c] = [shape[0], shape[1], shape[2]];
        if c != 3 || h == 0 || w == 0 {
            return Err(PyValueError::new_err(format!(
                "rgb must be (H, W, 3) with H, W > 0; got shape {shape:?}"
            )));
        }
        let data = frame_copy(&rgb);
        let view = RgbView {
            width: w,
            height: h,
            data: &data,
        };
        let engine = &self.inner;
        let t = std::time::Instant::now();
        let (frame, details) = py
            .detach(|| engine.process_view_with_segments(view))
            .map_err(to_py)?;
        let engine_ms = t.elapsed().as_secs_f64() * 1e3;
        let costs =
            stepp::cost::segment_costs(&details.errors, &details.cells, &engine.cost_settings());
        let s = engine.config().size;
        let labels: Vec<i32> = details.labels.iter().map(|&l| l as i32).collect();
        Ok(FrameResult {
            cost: PyArray1::from_vec(py, frame.cost)
                .reshape([frame.height, frame.width])?
                .into_any()
                .unbind(),
            segments: PyArray1::from_vec(py, labels)
                .reshape([s, s])?
                .into_any()
                .unbind(),
            segment_costs: PyArray1::from_vec(py, costs).into_any().unbind(),
            segment_errors: PyArray1::from_vec(py, details.errors).into_any().unbind(),
            engine_ms,
        })
    }

    /// Milliseconds of `Stepp::process` alone on `rgb`, the GIL released:
    /// the Rust baseline the overhead benchmark (scripts/python_overhead.py) compares
    /// `process` with.
    fn _rust_process_ms(&self, py: Python<'_>, rgb: PyReadonlyArray3<u8>) -> PyResult<f64> {
        let shape = rgb.shape().to_vec();
        // copied as `process` copies it (outside the time measured: the engine alone)
        let data = frame_copy(&rgb);
        let view = RgbView {
            width: shape[1],
            height: shape[0],
            data: &data,
        };
        let engine = &self.inner;
        py.detach(|| {
            let t = std::time::Instant::now();
            engine
                .process_view(view)
                .map(|_| t.elapsed().as_secs_f64() * 1e3)
        })
        .map_err(to_py)
    }

    /// The cost below which terrain is traversable (the paper's 0.35 in the default mode).
    #[getter]
    fn threshold(&self) -> f32 {
        self.inner.config().cost.threshold()
    }

    /// The engine's square input side.
    #[getter]
    fn size(&self) -> usize {
        self.inner.config().size
    }

    /// What the engine runs: model, architecture, weights, backend (and why).
    #[getter]
    fn info(&self) -> std::collections::BTreeMap<&'static str, String> {
        let mut m = std::collections::BTreeMap::new();
        if let Some(i) = self.inner.info() {
            m.insert("model", i.model.display().to_string());
            m.insert("architecture", i.architecture.clone());
            m.insert("weights", i.weights.clone());
            m.insert("backend", i.backend.clone());
        }
        m.insert("adapter", self.inner.gpu().describe());
        m
    }

    fn __repr__(&self) -> String {
        match self.inner.info() {
            Some(i) => format!(
                "stepp.Engine(model={:?}, size={}, {})",
                i.model.display().to_string(),
                self.inner.config().size,
                i.backend
            ),
            None => "stepp.Engine()".into(),
        }
    }
}

/// A PNG or JPEG photo as an (H, W, 3) uint8 array, decoded as the `stepp` command line
/// decodes it (so `Engine.process(read_image(p))` gives `stepp infer --image p`'s numbers).
#[pyfunction]
fn read_image(py: Python<'_>, path: PathBuf) -> PyResult<Py<PyAny>> {
    let img = stepp::RgbImage::open(&path).map_err(to_py)?;
    Ok(PyArray1::from_vec(py, img.data)
        .reshape([img.height, img.width, 3])?
        .into_any()
        .unbind())
}

#[pymodule]
fn _stepp(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // stepp's log records go to Python's logging (logger "stepp..."), the `stepp`
    // command's to stderr as the binary prints them
    cli::install_logger();
    m.add_class::<Engine>()?;
    m.add_class::<FrameResult>()?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(_open_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(_train, m)?)?;
    m.add_function(wrap_pyfunction!(cli::cli, m)?)?;
    m.add("__version__", cli::version())?;
    Ok(())
}
