//! `stepp._stepp`: the engine for Python. `Engine` opens a model exactly as the CLI does
//! (`stepp::Stepp::from_checkpoint`), `Engine.process` takes an (H, W, 3) uint8 NumPy
//! array and gives the cost image, the superpixels and their costs as NumPy arrays. The GIL
//! is released while the engine works, so Python threads run engines concurrently.

mod cli;

use std::path::PathBuf;

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use stepp::backend::BackendChoice;
use stepp::cost::Normalize;
use stepp::gpu::Precision;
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

/// A trained STEPP model on this machine's GPU (or CPU adapter), ready for frames.
///
/// Engine(model, weights=None, size=None, backend="auto", precision="f16",
///        segments=None, compactness=None, normalize=None, adapter=None)
///
/// model: the authors' .pth or a stepp .safetensors checkpoint, or a `stepp weights
///     fetch` name ("stepp-all").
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
    #[pyo3(signature = (model, weights=None, size=None, backend="auto", precision="f16",
                        segments=None, compactness=None, normalize=None, adapter=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: PathBuf,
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
        // opening compiles kernels and may tune them: seconds, without the GIL
        let inner = py
            .detach(|| Stepp::from_checkpoint(&model, &opts))
            .map_err(to_py)?;
        Ok(Engine { inner })
    }

    /// The cost of one photo: `rgb` is an (H, W, 3) uint8 array (any strides; a
    /// C-contiguous one is read in place, so do not write to it while this runs).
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
        // A C-contiguous array is the engine's layout already; any other is copied once.
        let owned;
        let data: &[u8] = match rgb.as_slice() {
            Ok(s) => s,
            Err(_) => {
                owned = rgb.as_array().iter().copied().collect::<Vec<u8>>();
                &owned
            }
        };
        let view = RgbView {
            width: w,
            height: h,
            data,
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

    /// Milliseconds of `Stepp::process` alone on `rgb` (C-contiguous), the GIL released:
    /// the Rust baseline the overhead benchmark (scripts/python_overhead.py) compares
    /// `process` with.
    fn _rust_process_ms(&self, py: Python<'_>, rgb: PyReadonlyArray3<u8>) -> PyResult<f64> {
        let shape = rgb.shape().to_vec();
        let data = rgb
            .as_slice()
            .map_err(|_| PyValueError::new_err("a C-contiguous array is needed here"))?;
        let view = RgbView {
            width: shape[1],
            height: shape[0],
            data,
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
    m.add_function(wrap_pyfunction!(cli::cli, m)?)?;
    m.add("__version__", cli::version())?;
    Ok(())
}
