//! The `onnx` backend: ONNX Runtime, loaded at run time from an existing shared library
//! (no binary download): `ORT_DYLIB_PATH`, or the one inside a pip `onnxruntime` install,
//! found by asking `python3` where the package lives.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use crate::error::{Error, Result};
use crate::features::vit::{PATCH, VitWeights};
use crate::gpu::Precision;

const HOW: &str = "install ONNX Runtime with `pip install onnxruntime` (or onnxruntime-gpu), \
                   or set ORT_DYLIB_PATH to libonnxruntime.so";

fn ort_err(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Input(format!("ONNX Runtime {what}: {e}"))
}

/// libonnxruntime from ORT_DYLIB_PATH or the python `onnxruntime` package.
pub fn find_library() -> Result<PathBuf> {
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH") {
        let p = PathBuf::from(p);
        return if p.exists() {
            Ok(p)
        } else {
            Err(Error::Unavailable(format!(
                "ORT_DYLIB_PATH={} does not exist; {HOW}",
                p.display()
            )))
        };
    }
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .output();
    let dir = match out {
        Ok(o) if o.status.success() => {
            PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()).join("capi")
        }
        _ => {
            return Err(Error::Unavailable(format!(
                "no ONNX Runtime library found (python3 cannot import onnxruntime); {HOW}"
            )));
        }
    };
    let mut libs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| Error::io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with("libonnxruntime.so")
                    || n == "libonnxruntime.dylib"
                    || n == "onnxruntime.dll"
            })
        })
        .collect();
    libs.sort();
    libs.pop().ok_or_else(|| {
        Error::Unavailable(format!("{} holds no libonnxruntime; {HOW}", dir.display()))
    })
}

struct Runtime {
    library: PathBuf,
    env: ort::environment::Environment,
}

static RUNTIME: OnceLock<std::result::Result<Runtime, String>> = OnceLock::new();

fn runtime() -> Result<&'static Runtime> {
    RUNTIME
        .get_or_init(|| {
            let library = find_library().map_err(|e| e.to_string())?;
            let env = ort::init_from(&library)
                .map_err(|e| format!("cannot load {}: {e}", library.display()))?
                .with_name("stepp")
                .build()
                .map_err(|e| {
                    format!("cannot start ONNX Runtime from {}: {e}", library.display())
                })?;
            Ok(Runtime { library, env })
        })
        .as_ref()
        .map_err(|e| Error::Unavailable(e.clone()))
}

/// The ONNX Runtime version, read from the library's file name (libonnxruntime.so.1.32.0).
pub fn version() -> Result<String> {
    let lib = &runtime()?.library;
    let name = lib.file_name().and_then(|n| n.to_str()).unwrap_or("");
    Ok(name.trim_start_matches("libonnxruntime.so.").to_string())
}

pub struct OrtBackbone {
    session: Mutex<ort::session::Session>,
    pub height: usize,
    pub width: usize,
    /// Images per run (the graph's batch dimension).
    pub batch: usize,
    pub dim: usize,
    pub threads: usize,
    pub provider: String,
}

impl OrtBackbone {
    /// Export the backbone for h x w and open it in ONNX Runtime.
    pub fn new(
        weights: &VitWeights,
        h: usize,
        w: usize,
        precision: Precision,
        threads: usize,
    ) -> Result<OrtBackbone> {
        Self::batched(weights, (h, w), precision, threads, 1)
    }

    /// `new` for `batch` inputs of h x w per run.
    pub fn batched(
        weights: &VitWeights,
        (h, w): (usize, usize),
        precision: Precision,
        threads: usize,
        batch: usize,
    ) -> Result<OrtBackbone> {
        let model = super::export::backbone_model_batch(weights, (h, w), precision, batch)?;
        let mut b = Self::from_model(&model, weights.config.embed_dim, h, w, threads)?;
        b.batch = batch;
        Ok(b)
    }

    pub fn from_model(
        model: &[u8],
        dim: usize,
        h: usize,
        w: usize,
        threads: usize,
    ) -> Result<OrtBackbone> {
        let rt = runtime()?;
        // TensorRT, then CUDA, when the library has them; STEPP_ORT_PROVIDER=cpu|cuda limits it.
        use ort::ep::ExecutionProvider;
        let limit = std::env::var("STEPP_ORT_PROVIDER").unwrap_or_default();
        let trt = limit.is_empty() && ort::ep::TensorRT::is_available().unwrap_or(false);
        let cuda = limit != "cpu" && ort::ep::CUDA::is_available().unwrap_or(false);
        let mut providers = vec![];
        if trt {
            providers.push(ort::ep::TensorRT::default().build());
        }
        if cuda {
            providers.push(ort::ep::CUDA::default().build());
        }
        let mut builder =
            ort::session::Session::builder(&rt.env).map_err(|e| ort_err("session", e))?;
        if !providers.is_empty() {
            builder = builder
                .with_execution_providers(providers)
                .map_err(|e| ort_err("GPU provider", e))?;
        }
        // No spinning: ORT's idle worker threads otherwise busy-wait after each run and take
        // the cores from the stages that follow it (native SLIC beside them measured several
        // times slower: the book's Performance chapter).
        let session = builder
            .with_intra_threads(threads)
            .map_err(|e| ort_err("threads", e))?
            .with_intra_op_spinning(false)
            .map_err(|e| ort_err("threads", e))?
            .commit_from_memory(model)
            .map_err(|e| ort_err("cannot load the exported model", e))?;
        Ok(OrtBackbone {
            session: Mutex::new(session),
            height: h,
            width: w,
            batch: 1,
            dim,
            threads,
            provider: match (trt, cuda) {
                (true, _) => "TensorRT".into(),
                (false, true) => "CUDA".into(),
                _ => "CPU".into(),
            },
        })
    }

    /// (grid_h * grid_w, D) features of a normalised (3, h, w) input, like the engine's.
    pub fn features(&self, image: &[f32]) -> Result<Vec<f32>> {
        Ok(self.features_batch(&[image])?.remove(0))
    }

    /// The features of each of `self.batch` inputs, in one run.
    pub fn features_batch(&self, images: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let (h, w) = (self.height, self.width);
        if images.len() != self.batch {
            return Err(Error::Input(format!(
                "this ONNX backbone runs {} image(s) at a time, got {}",
                self.batch,
                images.len()
            )));
        }
        let mut all = Vec::with_capacity(images.len() * 3 * h * w);
        for image in images {
            if image.len() != 3 * h * w {
                return Err(Error::Input(format!(
                    "ONNX backbone input has {} values, expected 3x{h}x{w}",
                    image.len()
                )));
            }
            all.extend_from_slice(image);
        }
        let input = ort::value::Tensor::from_array(([images.len(), 3, h, w], all))
            .map_err(|e| ort_err("input", e))?;
        let mut session = crate::gpu::hold(&self.session);
        let outputs = session
            .run(ort::inputs!["image" => input])
            .map_err(|e| ort_err("run", e))?;
        let (_, data) = outputs["features"]
            .try_extract_tensor::<f32>()
            .map_err(|e| ort_err("output", e))?;
        // (B, D, gh, gw) -> B x (gh * gw, D)
        let n = (h / PATCH) * (w / PATCH);
        let d = self.dim;
        Ok(data
            .chunks_exact(n * d)
            .map(|image| {
                let mut out = vec![0.0; n * d];
                for c in 0..d {
                    for p in 0..n {
                        out[p * d + c] = image[c * n + p];
                    }
                }
                out
            })
            .collect())
    }
}

pub fn library_path() -> Result<&'static Path> {
    Ok(&runtime()?.library)
}
