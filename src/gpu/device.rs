//! One headless device: adapter choice, the pipeline cache keyed by what a pipeline is,
//! counted buffer creation, recorded kernel sequences, timed polls, error capture and the
//! kernel tuning installed for it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::shaders::{self, CoopShape, Elem, Precision};
use super::sync::hold;
use super::tuning::Tuning;
use crate::error::{Error, Result};

/// What a compute pipeline is: shader, element types, entry point, override constants and,
/// for the cooperative-matrix kernels, the tile shape.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct PipelineKey {
    pub shader: &'static str,
    pub entry: &'static str,
    pub storage: Elem,
    pub output: Elem,
    pub constants: Vec<(&'static str, u32)>,
    pub coop: Option<CoopShape>,
}

impl PipelineKey {
    pub fn new(shader: &'static str, storage: Elem, output: Elem) -> Self {
        PipelineKey {
            shader,
            entry: "main",
            storage,
            output,
            constants: Vec::new(),
            coop: None,
        }
    }
    /// A kernel of `shaders::COOP_SHADERS`, on tiles of this shape.
    pub fn coop(mut self, shape: CoopShape) -> Self {
        self.coop = Some(shape);
        self
    }
    /// A shader file with several kernels: pick one by its entry point.
    pub fn entry(mut self, entry: &'static str) -> Self {
        self.entry = entry;
        self
    }
    pub fn with(mut self, name: &'static str, value: u32) -> Self {
        self.constants.push((name, value));
        self
    }
}

/// One recorded dispatch: a cached pipeline with its resources bound.
pub struct Step {
    pub label: &'static str,
    pub pipeline: Arc<wgpu::ComputePipeline>,
    pub bind_group: wgpu::BindGroup,
    pub groups: [u32; 3],
}

pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name; falls back to `STEPP_ADAPTER`.
    pub adapter: Option<String>,
    pub poll_timeout: Duration,
}

impl Default for GpuOptions {
    fn default() -> Self {
        GpuOptions {
            adapter: None,
            poll_timeout: Duration::from_secs(
                std::env::var("STEPP_POLL_TIMEOUT_S")
                    .ok()
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(300),
            ),
        }
    }
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    /// The cooperative-matrix shapes the kernels can run on this device, best first (empty
    /// without EXPERIMENTAL_COOPERATIVE_MATRIX); `coop_missing` says why when empty.
    coop: Vec<CoopShape>,
    /// What the adapter reported, for the reason.
    coop_reported: Vec<wgpu::CooperativeMatrixProperties>,
    /// Why the adapter's cooperative matrices were left off at device creation although it
    /// reports them (its driver refuses the feature, or the device could not be opened with
    /// them); None where nothing was left off.
    coop_off: Option<String>,
    /// The coop kernel checked against the plain one on this device (`check_coop`): Ok, or
    /// why it was refused (then `coop` is empty for everything after).
    coop_check: std::sync::OnceLock<std::result::Result<(), String>>,
    /// Fault injection for tests (`STEPP_FAULT_COOP=layout`, `fail_coop`): the coop kernel
    /// reads B in the other layout, as a driver that computes its tiles wrong would give
    /// wrong products, so that what tuning does with a wrong coop kernel can be tested.
    coop_fault: std::sync::atomic::AtomicBool,
    poll_timeout: Duration,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    pipelines: Mutex<HashMap<PipelineKey, Arc<wgpu::ComputePipeline>>>,
    readback: Mutex<HashMap<u64, Vec<wgpu::Buffer>>>,
    /// `run_timed`'s query set and resolve buffer, by number of timestamps.
    timestamps: Mutex<HashMap<u32, Arc<(wgpu::QuerySet, wgpu::Buffer)>>>,
    /// Everything this device has created, by kind (`allocations`).
    created: [AtomicU64; 4],
    no_row_limit: std::sync::OnceLock<wgpu::Buffer>,
    waits: AtomicU64,
    /// Fault injection for tests: `STEPP_FAULT_GPU_WAIT=N` makes the N-th GPU wait report a
    /// lost device (`N:timeout`: a timed-out wait), so that what a run does when the GPU
    /// fails mid-way can be tested.
    faults: Mutex<Vec<Fault>>,
    /// The kernel variants measured fastest here (`install_tuning`): not yet looked for,
    /// none (tuning off or failed), or the measurements.
    tuning: Mutex<Option<Option<Arc<Tuning>>>>,
}

/// An injected GPU failure (tests of what a run does when the GPU fails): the `at`-th wait
/// (and every later one, `onwards`) fails with `kind`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Fault {
    at: u64,
    onwards: bool,
    kind: FaultKind,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum FaultKind {
    /// The device is lost (nothing later can succeed).
    Lost,
    /// The wait times out (a hung device).
    Timeout,
    /// This wait's work failed, as a validation error does; later ones may succeed.
    Error,
}

impl Fault {
    /// `STEPP_FAULT_GPU_WAIT`: comma-separated `N[:lost|timeout|error]`, `N+...` for the N-th
    /// wait and every later one; anything else is ignored.
    fn parse_all(spec: &str) -> Vec<Fault> {
        spec.split(',')
            .filter_map(|item| {
                let (n, kind) = item.trim().split_once(':').unwrap_or((item.trim(), "lost"));
                let (n, onwards) = match n.strip_suffix('+') {
                    Some(n) => (n, true),
                    None => (n, false),
                };
                let kind = match kind {
                    "lost" => FaultKind::Lost,
                    "timeout" => FaultKind::Timeout,
                    "error" => FaultKind::Error,
                    _ => return None,
                };
                Some(Fault {
                    at: n.parse().ok()?,
                    onwards,
                    kind,
                })
            })
            .collect()
    }

    fn hits(&self, wait: u64) -> bool {
        wait == self.at || (self.onwards && wait > self.at)
    }
}

/// Counts of what a device has created, by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Allocations {
    pub buffers: u64,
    pub pipelines: u64,
    pub bind_groups: u64,
    pub query_sets: u64,
}

#[derive(Clone, Copy)]
enum Created {
    Buffer,
    Pipeline,
    BindGroup,
    QuerySet,
}

/// What an adapter offers of the cooperative matrices: the shapes the kernels can run (what
/// device creation asks the feature for), what it reported, and why they are off where it
/// reported some.
struct Coop {
    shapes: Vec<CoopShape>,
    reported: Vec<wgpu::CooperativeMatrixProperties>,
    off: Option<String>,
}

const COOP_FEATURE: wgpu::Features = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;

impl Coop {
    /// The cooperative matrices to ask for: where the adapter reports the feature (what it
    /// reports counts only with it), with f16 (their tiles' inputs) and subgroups (the
    /// kernel splits its tiles between the subgroups of a workgroup), and where the driver
    /// really enables them.
    fn offered(adapter: &wgpu::Adapter, features: wgpu::Features) -> Coop {
        let reported = if adapter.features().contains(COOP_FEATURE) {
            adapter.cooperative_matrix_properties()
        } else {
            vec![]
        };
        let needed = wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        let shapes = if features.contains(needed) {
            CoopShape::usable(&reported)
        } else {
            vec![]
        };
        if shapes.is_empty() {
            return Coop {
                shapes,
                reported,
                off: None,
            };
        }
        match driver_enables_coop(adapter) {
            Ok(()) => Coop {
                shapes,
                reported,
                off: None,
            },
            Err(why) => Coop {
                shapes: vec![],
                reported,
                off: Some(why),
            },
        }
    }
}

/// What an adapter's cooperative matrices give the kernels, without opening it (`stepp
/// adapters`): the shapes they take, best first, or why there are none although the adapter
/// reports some (its driver refuses the feature); empty where it reports none.
pub fn coop_offered(adapter: &wgpu::Adapter) -> std::result::Result<Vec<CoopShape>, String> {
    let c = Coop::offered(adapter, adapter.features());
    match c.off {
        Some(why) => Err(why),
        None => Ok(c.shapes),
    }
}

/// Whether the driver enables the cooperative-matrix feature it lists shapes for. wgpu
/// reports EXPERIMENTAL_COOPERATIVE_MATRIX from the shapes alone, but a driver may list
/// shapes and refuse the feature (arm64 lavapipe, whose llvmpipe vectors are 128 bits:
/// `cooperativeMatrix = false`); asking for it there fails device creation, inside wgpu-hal,
/// with a panic. Vulkan says so in VkPhysicalDeviceCooperativeMatrixFeaturesKHR; the other
/// backends' reports are taken as they are.
fn driver_enables_coop(adapter: &wgpu::Adapter) -> std::result::Result<(), String> {
    use wgpu::hal::vulkan::Adapter as VkAdapter;
    // SAFETY: only reads the physical device's features through the adapter's own instance;
    // nothing is created, destroyed or kept.
    let Some(hal) = (unsafe { adapter.as_hal::<wgpu::hal::api::Vulkan>() }) else {
        return Ok(());
    };
    let hal: &VkAdapter = &hal;
    let shared = hal.shared_instance();
    if shared.instance_api_version() < ash::vk::API_VERSION_1_1 {
        return Err(
            "its Vulkan instance is 1.0, where the cooperative-matrix feature cannot be \
                    queried"
                .into(),
        );
    }
    let mut coop = ash::vk::PhysicalDeviceCooperativeMatrixFeaturesKHR::default();
    let mut all = ash::vk::PhysicalDeviceFeatures2::default().push_next(&mut coop);
    // SAFETY: a valid physical device of this instance, and a chain of structures Vulkan
    // defines for this query.
    unsafe {
        shared
            .raw_instance()
            .get_physical_device_features2(hal.raw_physical_device(), &mut all)
    };
    if coop.cooperative_matrix == ash::vk::TRUE {
        Ok(())
    } else {
        Err(
            "its driver lists cooperative-matrix shapes but does not enable the feature \
             (VK_KHR_cooperative_matrix's cooperativeMatrix is false)"
                .into(),
        )
    }
}

/// Open the device with `features`, and with the cooperative matrices where `coop` has
/// shapes. Where asking for those fails (an error, or a panic inside wgpu, as a driver
/// refusing a feature it reported gives), the device opens again without them and that is
/// said once. Opening never panics: a failure is an error naming the adapter.
fn open(
    adapter: &wgpu::Adapter,
    info: &wgpu::AdapterInfo,
    features: wgpu::Features,
    limits: &wgpu::Limits,
    mut coop: Coop,
) -> Result<(wgpu::Device, wgpu::Queue, wgpu::Features, Coop)> {
    if let Some(why) = &coop.off {
        said_once(log::Level::Info, &info.name, why);
    }
    if !coop.shapes.is_empty() {
        match request(adapter, features | COOP_FEATURE, limits, true) {
            Ok((device, queue)) => return Ok((device, queue, features | COOP_FEATURE, coop)),
            Err(why) => {
                let why = format!(
                    "the device could not be opened with them ({why}); opened without them"
                );
                said_once(log::Level::Warn, &info.name, &why);
                coop.shapes.clear();
                coop.off = Some(why);
            }
        }
    }
    let (device, queue) =
        request(adapter, features, limits, false).map_err(|reason| Error::Device {
            adapter: info.name.clone(),
            reason,
        })?;
    Ok((device, queue, features, coop))
}

/// One `request_device`, its panics caught (wgpu-hal panics where a driver refuses a
/// feature it reported) and given as the error.
fn request(
    adapter: &wgpu::Adapter,
    features: wgpu::Features,
    limits: &wgpu::Limits,
    experimental: bool,
) -> std::result::Result<(wgpu::Device, wgpu::Queue), String> {
    let experimental_features = if experimental {
        // SAFETY: wgpu's terms for experimental features (bugs reported, possible UB in
        // them); the kernels that use them are tested against their twins on lavapipe, and
        // checked against the plain kernel on each adapter before tuning may pick them.
        unsafe { wgpu::ExperimentalFeatures::enabled() }
    } else {
        wgpu::ExperimentalFeatures::disabled()
    };
    let desc = wgpu::DeviceDescriptor {
        label: Some("stepp"),
        required_features: features,
        required_limits: limits.clone(),
        experimental_features,
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    };
    let opened = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        pollster::block_on(adapter.request_device(&desc))
    }));
    match opened {
        Ok(r) => r.map_err(|e| e.to_string()),
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic inside wgpu".into())),
    }
}

/// Log why an adapter's cooperative matrices are off, once per adapter and process (every
/// engine and test opens its own device).
fn said_once(level: log::Level, adapter: &str, why: &str) {
    static SAID: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let mut said = hold(&SAID);
    if said.iter().any(|a| a == adapter) {
        return;
    }
    said.push(adapter.to_string());
    log::log!(
        level,
        "adapter '{adapter}': cooperative matrices off: {why}"
    );
}

/// A staging buffer's pending map (`Gpu::start_map`, then `Gpu::finish_map`).
pub struct Mapping(std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>);

impl Gpu {
    pub fn new(opts: GpuOptions) -> Result<Gpu> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12,
            flags: wgpu::InstanceFlags::empty(),
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let available = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("'{}' ({:?}, {:?})", i.name, i.backend, i.device_type)
            })
            .collect::<Vec<_>>()
            .join(", ");
        let wanted = opts
            .adapter
            .or_else(|| std::env::var("STEPP_ADAPTER").ok())
            .filter(|s| !s.is_empty());
        let rank = |t: wgpu::DeviceType| match t {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        let adapter = match &wanted {
            Some(name) => adapters.into_iter().find(|a| {
                a.get_info()
                    .name
                    .to_lowercase()
                    .contains(&name.to_lowercase())
            }),
            None => adapters
                .into_iter()
                .min_by_key(|a| rank(a.get_info().device_type)),
        };
        let Some(adapter) = adapter else {
            return Err(Error::NoAdapter {
                detail: wanted
                    .map(|n| format!(" matching '{n}'"))
                    .unwrap_or_default(),
                available: if available.is_empty() {
                    "(none)".into()
                } else {
                    available
                },
            });
        };
        let info = adapter.get_info();
        let optional = wgpu::Features::SHADER_F16
            | wgpu::Features::SUBGROUP
            | wgpu::Features::SHADER_FLOAT32_ATOMIC
            | wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS;
        let features = adapter.features() & optional;
        let coop = Coop::offered(&adapter, features);
        // The WebGPU defaults (128 MiB bindings, 16 KiB workgroup memory) are lower than what
        // real adapters offer; ask for everything the adapter has.
        let limits = adapter.limits();
        let (device, queue, features, coop) = open(&adapter, &info, features, &limits, coop)?;
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            hold(&sink).push(e.to_string());
        }));
        let lost = Arc::new(Mutex::new(None));
        let lost_sink = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if reason != wgpu::DeviceLostReason::Destroyed {
                *hold(&lost_sink) = Some(format!("{reason:?}: {msg}"));
            }
        });
        Ok(Gpu {
            device,
            queue,
            info,
            features,
            limits,
            coop: coop.shapes,
            coop_reported: coop.reported,
            coop_off: coop.off,
            coop_check: std::sync::OnceLock::new(),
            coop_fault: std::sync::atomic::AtomicBool::new(
                std::env::var("STEPP_FAULT_COOP").as_deref() == Ok("layout"),
            ),
            poll_timeout: opts.poll_timeout,
            waits: AtomicU64::new(0),
            faults: Mutex::new(
                std::env::var("STEPP_FAULT_GPU_WAIT")
                    .map(|v| Fault::parse_all(&v))
                    .unwrap_or_default(),
            ),
            errors,
            lost,
            pipelines: Mutex::new(HashMap::new()),
            readback: Mutex::new(HashMap::new()),
            timestamps: Mutex::new(HashMap::new()),
            created: Default::default(),
            no_row_limit: std::sync::OnceLock::new(),
            tuning: Mutex::new(None),
        })
    }

    /// Record this adapter's tuning (or that there is none) for the kernels to read. A
    /// later record (a new input side measured) replaces it for plans built afterwards.
    pub fn install_tuning(&self, t: Option<Tuning>) -> Option<Arc<Tuning>> {
        let t = t.map(Arc::new);
        *hold(&self.tuning) = Some(t.clone());
        t
    }

    /// This adapter's installed tuning, if one was measured or read (`crate::tune::ensure`).
    pub fn tuning(&self) -> Option<Arc<Tuning>> {
        hold(&self.tuning).clone().flatten()
    }

    /// Whether tuning was looked for already (measured, read, or found off).
    pub fn tuning_settled(&self) -> bool {
        hold(&self.tuning).is_some()
    }

    /// What names this adapter's measurements in the tuning cache.
    pub fn tuning_key(&self) -> String {
        super::tuning::key(&self.info)
    }

    /// The variant of a kernel class to run: the one `var` names (an error if it names
    /// none), else the one measured fastest here for `class` at `precision` for inputs of
    /// `side` (the nearest side measured), else the default for this kind of adapter
    /// (`on_cpu` on CPU adapters, `on_gpu` elsewhere).
    pub fn pick<K: Copy>(
        &self,
        var: &str,
        (all, name): (&[K], fn(K) -> &'static str),
        (class, precision, side): (&str, Option<Precision>, Option<usize>),
        (on_cpu, on_gpu): (K, K),
    ) -> Result<K> {
        let t = self.tuning();
        let tuned = t.as_ref().and_then(|t| t.choice(class, precision, side));
        let default = if self.is_cpu_adapter() {
            on_cpu
        } else {
            on_gpu
        };
        super::tuning::variant(var, all, name, tuned, default)
    }

    /// `pick` without the override variable: the variant measured fastest, else the
    /// default for this kind of adapter (for a class the variable's choice cannot serve).
    pub fn pick_measured<K: Copy>(
        &self,
        (all, name): (&[K], fn(K) -> &'static str),
        (class, precision, side): (&str, Option<Precision>, Option<usize>),
        (on_cpu, on_gpu): (K, K),
    ) -> K {
        let t = self.tuning();
        let tuned = t.as_ref().and_then(|t| t.choice(class, precision, side));
        let default = if self.is_cpu_adapter() {
            on_cpu
        } else {
            on_gpu
        };
        tuned
            .and_then(|want| all.iter().copied().find(|&k| name(k) == want))
            .unwrap_or(default)
    }

    /// A one-element buffer holding u32::MAX: "no run-time cap" for kernels that take one.
    pub fn no_row_limit(&self) -> &wgpu::Buffer {
        self.no_row_limit
            .get_or_init(|| self.upload("no row limit", &[u32::MAX]))
    }

    /// The cooperative-matrix shape the kernels take here (the best `coop_shapes`), if any.
    pub fn coop(&self) -> Option<CoopShape> {
        self.coop_shapes().first().copied()
    }

    /// Every cooperative-matrix shape the kernels can run here, best first (none once the
    /// coop kernel was refused on this device, `check_coop`).
    pub fn coop_shapes(&self) -> &[CoopShape] {
        match self.coop_check.get() {
            Some(Err(_)) => &[],
            _ => &self.coop,
        }
    }

    /// The coop kernel's check against the plain kernel on this device: `check` runs once,
    /// the first time (tuning calls this before it may time a coop kernel); an Err refuses
    /// the cooperative matrices here (`coop` none, `coop_missing` saying why), said once.
    pub fn check_coop(
        &self,
        check: impl FnOnce() -> std::result::Result<(), String>,
    ) -> std::result::Result<(), String> {
        self.coop_check
            .get_or_init(|| {
                let verdict = check();
                if let Err(why) = &verdict {
                    log::warn!(
                        "adapter '{}': cooperative matrices off: {why}",
                        self.info.name
                    );
                }
                verdict
            })
            .clone()
    }

    /// Fault injection for tests (as `STEPP_FAULT_COOP=layout`): the coop kernel reads B in
    /// the other layout from now on, so it computes wrong products.
    pub fn fail_coop(&self) {
        self.coop_fault.store(true, Ordering::Relaxed);
    }

    /// Whether `fail_coop` (or `STEPP_FAULT_COOP`) is in force.
    pub fn coop_fault(&self) -> bool {
        self.coop_fault.load(Ordering::Relaxed)
    }

    /// Why the cooperative-matrix kernels cannot run here, naming what is missing (None:
    /// they can).
    pub fn coop_missing(&self) -> Option<String> {
        if !self.coop_shapes().is_empty() {
            return None;
        }
        let name = &self.info.name;
        Some(if let Some(Err(why)) = self.coop_check.get() {
            format!("adapter '{name}': {why}")
        } else if let Some(why) = &self.coop_off {
            format!(
                "adapter '{name}' reports cooperative matrices ({}), but {why}",
                CoopShape::list_reported(&self.coop_reported)
            )
        } else if !self.has_f16() {
            format!("adapter '{name}' has no SHADER_F16, which the cooperative-matrix tiles take")
        } else if !self.features.contains(wgpu::Features::SUBGROUP) {
            format!(
                "adapter '{name}' has no SUBGROUP, which the cooperative-matrix kernel splits \
                 its tiles by"
            )
        } else if self.coop_reported.is_empty() {
            format!(
                "adapter '{name}' has no cooperative matrices (wgpu's \
                 EXPERIMENTAL_COOPERATIVE_MATRIX feature: Vulkan's VK_KHR_cooperative_matrix, \
                 e.g. Mesa 26's lavapipe or NVIDIA's driver)"
            )
        } else {
            format!(
                "adapter '{name}' has cooperative matrices of no shape the kernels take \
                 (8x8x8 or 16x16x16, f16 inputs; it reports {})",
                CoopShape::list_reported(&self.coop_reported)
            )
        })
    }

    /// Invocations of a cooperative-matrix workgroup: one whole subgroup at the adapter's
    /// largest subgroup size. Where the driver runs a smaller one, it fills the workgroup
    /// evenly (sizes are powers of two), never partly, and the kernel shares the tiles
    /// between those subgroups.
    pub fn coop_invocations(&self) -> u32 {
        self.info.subgroup_max_size.clamp(1, 128)
    }

    pub fn has_f16(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_F16)
    }

    pub fn is_cpu_adapter(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The precision actually used for a request: f16 needs SHADER_F16.
    pub fn resolve_precision(&self, wanted: Precision) -> Precision {
        if wanted == Precision::F16 && !self.has_f16() {
            log::warn!(
                "adapter '{}' has no SHADER_F16; running in f32",
                self.info.name
            );
            return Precision::F32;
        }
        wanted
    }

    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?}, driver {} {})",
            self.info.name,
            self.info.backend,
            self.info.device_type,
            self.info.driver,
            self.info.driver_info
        )
    }

    /// GPU waits so far (what `STEPP_FAULT_GPU_WAIT` and `fail_wait` count).
    pub fn waits(&self) -> u64 {
        self.waits.load(Ordering::Relaxed)
    }

    /// Fault injection for tests of failure handling, as `STEPP_FAULT_GPU_WAIT` from the
    /// environment: the `after`-th GPU wait from now reports a lost device (a timed-out wait
    /// with `timeout`).
    pub fn fail_wait(&self, after: u64, timeout: bool) {
        let kind = if timeout {
            FaultKind::Timeout
        } else {
            FaultKind::Lost
        };
        hold(&self.faults).push(Fault {
            at: self.waits() + after,
            onwards: false,
            kind,
        });
    }

    /// What this device has created so far: the steady-state tests watch that frames after
    /// the first create nothing.
    pub fn allocations(&self) -> Allocations {
        let n = |k: Created| self.created[k as usize].load(Ordering::Relaxed);
        Allocations {
            buffers: n(Created::Buffer),
            pipelines: n(Created::Pipeline),
            bind_groups: n(Created::BindGroup),
            query_sets: n(Created::QuerySet),
        }
    }

    fn count(&self, k: Created) {
        self.created[k as usize].fetch_add(1, Ordering::Relaxed);
    }

    /// Errors reported by wgpu since the last check, or device loss, as one error.
    pub fn check(&self, stage: &str) -> Result<()> {
        if let Some(msg) = hold(&self.lost).clone() {
            return Err(Error::DeviceLost(msg));
        }
        let mut errs = hold(&self.errors);
        if !errs.is_empty() {
            let message = errs.join("; ");
            errs.clear();
            return Err(Error::Gpu {
                stage: stage.to_string(),
                message,
            });
        }
        Ok(())
    }

    pub fn pipeline(&self, key: &PipelineKey) -> Result<Arc<wgpu::ComputePipeline>> {
        if let Some(p) = hold(&self.pipelines).get(key) {
            return Ok(p.clone());
        }
        let source = shaders::assemble_coop(key.shader, key.storage, key.output, key.coop)?;
        // Validate with naga first so a shader error names the shader, not a later dispatch.
        shaders::validate(key.shader, &source)?;
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(key.shader),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        let constants: Vec<(&str, f64)> =
            key.constants.iter().map(|(n, v)| (*n, *v as f64)).collect();
        self.count(Created::Pipeline);
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(key.shader),
                layout: None,
                module: &module,
                entry_point: Some(key.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        self.check(&format!(
            "creating pipeline '{}::{}'",
            key.shader, key.entry
        ))?;
        let pipeline = Arc::new(pipeline);
        self.pipelines
            .lock()
            .unwrap()
            .insert(key.clone(), pipeline.clone());
        Ok(pipeline)
    }

    pub fn storage_buffer(&self, label: &str, size: u64) -> wgpu::Buffer {
        self.count(Created::Buffer);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: size.max(4).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        })
    }

    pub fn upload<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.storage_buffer(label, bytes.len() as u64);
        if !bytes.is_empty() {
            let padded = bytes.len().next_multiple_of(4);
            if padded == bytes.len() {
                self.queue.write_buffer(&buf, 0, bytes);
            } else {
                let mut v = bytes.to_vec();
                v.resize(padded, 0);
                self.queue.write_buffer(&buf, 0, &v);
            }
        }
        buf
    }

    /// Upload f32 values stored as the given element type.
    pub fn upload_elems(&self, label: &str, data: &[f32], elem: Elem) -> wgpu::Buffer {
        match elem {
            Elem::F32 => self.upload(label, data),
            Elem::F16 => {
                let h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
                self.upload(label, &h)
            }
        }
    }

    pub fn uniform<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.count(Created::Buffer);
        let bytes = bytemuck::bytes_of(value);
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.len().next_multiple_of(16) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.queue.write_buffer(&buf, 0, bytes);
        buf
    }

    /// A step binding `buffers` to bindings 0..n of group 0, in order.
    pub fn step(
        &self,
        label: &'static str,
        pipeline: Arc<wgpu::ComputePipeline>,
        buffers: &[&wgpu::Buffer],
        groups: [u32; 3],
    ) -> Step {
        let bindings: Vec<(u32, &wgpu::Buffer)> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| (i as u32, *b))
            .collect();
        self.step_with(label, pipeline, &bindings, groups)
    }

    /// A step binding buffers to the given binding numbers: for shader files with several
    /// entry points, each of which uses only some of the bindings.
    pub fn step_with(
        &self,
        label: &'static str,
        pipeline: Arc<wgpu::ComputePipeline>,
        bindings: &[(u32, &wgpu::Buffer)],
        groups: [u32; 3],
    ) -> Step {
        let layout = pipeline.get_bind_group_layout(0);
        let entries: Vec<wgpu::BindGroupEntry> = bindings
            .iter()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: *i,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.count(Created::BindGroup);
        let bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &layout,
            entries: &entries,
        });
        Step {
            label,
            pipeline,
            bind_group,
            groups,
        }
    }

    /// Workgroup counts for `n` invocations in workgroups of `wg`, split over x and y so
    /// no dimension exceeds the adapter's limit. Shaders index `gid.x + gid.y * nwg.x * wg`.
    pub fn groups_1d(&self, n: u64, wg: u64) -> [u32; 3] {
        let total = n.div_ceil(wg).max(1);
        let max = self.limits.max_compute_workgroups_per_dimension as u64;
        if total <= max {
            [total as u32, 1, 1]
        } else {
            [max as u32, total.div_ceil(max) as u32, 1]
        }
    }

    /// Record steps into an encoder (one compute pass), to chain stages in one submission.
    pub fn encode_into(&self, encoder: &mut wgpu::CommandEncoder, steps: &[Step]) {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("stepp"),
            timestamp_writes: None,
        });
        for s in steps {
            pass.set_pipeline(&s.pipeline);
            pass.set_bind_group(0, &s.bind_group, &[]);
            pass.dispatch_workgroups(s.groups[0], s.groups[1], s.groups[2]);
        }
    }

    /// Run recorded steps and wait for them.
    pub fn run(&self, stage: &str, steps: &[Step]) -> Result<()> {
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(stage) });
        self.encode_into(&mut encoder, steps);
        let idx = self.queue.submit([encoder.finish()]);
        self.wait(stage, Some(idx))
    }

    pub fn wait(&self, stage: &str, idx: Option<wgpu::SubmissionIndex>) -> Result<()> {
        let n = self.waits.fetch_add(1, Ordering::Relaxed) + 1;
        let fault = hold(&self.faults)
            .iter()
            .find(|f| f.hits(n))
            .map(|f| f.kind);
        let injected = || format!("{stage} (injected by STEPP_FAULT_GPU_WAIT at wait {n})");
        match fault {
            Some(FaultKind::Lost) => {
                return Err(Error::DeviceLost(format!("during {}", injected())));
            }
            Some(FaultKind::Timeout) => {
                return Err(Error::Timeout {
                    stage: injected(),
                    seconds: self.poll_timeout.as_secs(),
                });
            }
            Some(FaultKind::Error) => {
                return Err(Error::Gpu {
                    stage: injected(),
                    message: "an injected error (the frame's work failed, the device did not)"
                        .into(),
                });
            }
            None => {}
        }
        let r = self.device.poll(wgpu::PollType::Wait {
            submission_index: idx,
            timeout: Some(self.poll_timeout),
        });
        match r {
            Ok(_) => self.check(stage),
            Err(wgpu::PollError::Timeout) => Err(Error::Timeout {
                stage: stage.to_string(),
                seconds: self.poll_timeout.as_secs(),
            }),
            Err(e) => {
                self.check(stage)?;
                Err(Error::Gpu {
                    stage: stage.to_string(),
                    message: e.to_string(),
                })
            }
        }
    }

    /// Run steps with a timestamp around each dispatch; returns (label, milliseconds).
    /// None when the adapter has no timestamp queries.
    pub fn run_timed(
        &self,
        stage: &str,
        steps: &[Step],
    ) -> Result<Option<Vec<(&'static str, f64)>>> {
        // Pass-boundary timestamps need only TIMESTAMP_QUERY.
        if !self.features.contains(wgpu::Features::TIMESTAMP_QUERY) || steps.is_empty() {
            self.run(stage, steps)?;
            return Ok(None);
        }
        let count = (steps.len() * 2) as u32;
        // One query set and resolve buffer per number of steps, kept: profiled frames after
        // the first allocate nothing, like unprofiled ones.
        let timestamps = {
            let mut cache = hold(&self.timestamps);
            cache
                .entry(count)
                .or_insert_with(|| {
                    self.count(Created::QuerySet);
                    let set = self.device.create_query_set(&wgpu::QuerySetDescriptor {
                        label: Some("timestamps"),
                        ty: wgpu::QueryType::Timestamp,
                        count,
                    });
                    self.count(Created::Buffer);
                    let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("timestamps"),
                        size: count as u64 * 8,
                        usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                        mapped_at_creation: false,
                    });
                    Arc::new((set, resolve))
                })
                .clone()
        };
        let (set, resolve) = &*timestamps;
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(stage) });
        for (i, s) in steps.iter().enumerate() {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(s.label),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: set,
                    beginning_of_pass_write_index: Some(2 * i as u32),
                    end_of_pass_write_index: Some(2 * i as u32 + 1),
                }),
            });
            pass.set_pipeline(&s.pipeline);
            pass.set_bind_group(0, &s.bind_group, &[]);
            pass.dispatch_workgroups(s.groups[0], s.groups[1], s.groups[2]);
        }
        encoder.resolve_query_set(set, 0..count, resolve, 0);
        let idx = self.queue.submit([encoder.finish()]);
        self.wait(stage, Some(idx))?;
        let raw: Vec<u64> = self.read(resolve, count as u64 * 8)?;
        let period = self.queue.get_timestamp_period() as f64;
        Ok(Some(
            steps
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let ns = raw[2 * i + 1].saturating_sub(raw[2 * i]) as f64 * period;
                    (s.label, ns / 1e6)
                })
                .collect(),
        ))
    }

    /// A host-readable buffer for results coming back (counted like every other buffer).
    pub fn readback_buffer(&self, label: &str, size: u64) -> wgpu::Buffer {
        self.count(Created::Buffer);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Start mapping `staging` for reading; it maps once the submissions using it finish.
    pub fn start_map(staging: &wgpu::Buffer) -> Mapping {
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        Mapping(rx)
    }

    /// Wait for `submission` and the mapping of `staging`, copy its first `bytes` out and
    /// unmap it.
    pub fn finish_map<T: bytemuck::Pod>(
        &self,
        staging: &wgpu::Buffer,
        mapping: Mapping,
        submission: wgpu::SubmissionIndex,
        bytes: u64,
        stage: &str,
    ) -> Result<Vec<T>> {
        self.wait(stage, Some(submission))?;
        match mapping.0.recv_timeout(Duration::from_secs(1)) {
            Ok(Ok(())) => {}
            _ => {
                return Err(Error::Gpu {
                    stage: stage.into(),
                    message: "buffer could not be mapped".into(),
                });
            }
        }
        let out = {
            let view = staging.get_mapped_range(..).map_err(|e| Error::Gpu {
                stage: stage.into(),
                message: e.to_string(),
            })?;
            let n = bytes as usize / std::mem::size_of::<T>();
            bytemuck::cast_slice::<u8, T>(&view[..n * std::mem::size_of::<T>()]).to_vec()
        };
        staging.unmap();
        Ok(out)
    }

    /// Copy `bytes` from a buffer back to the host through a pooled staging buffer.
    pub fn read<T: bytemuck::Pod>(&self, src: &wgpu::Buffer, bytes: u64) -> Result<Vec<T>> {
        let size = bytes.next_multiple_of(4);
        let staging = {
            let mut pool = hold(&self.readback);
            pool.get_mut(&size).and_then(|v| v.pop())
        };
        let staging = staging.unwrap_or_else(|| self.readback_buffer("readback", size));
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        encoder.copy_buffer_to_buffer(src, 0, &staging, 0, size);
        let idx = self.queue.submit([encoder.finish()]);
        let mapping = Self::start_map(&staging);
        let out = self.finish_map(&staging, mapping, idx, bytes, "reading results back")?;
        self.readback
            .lock()
            .unwrap()
            .entry(size)
            .or_default()
            .push(staging);
        Ok(out)
    }

    /// Read a buffer of `n` elements of type `elem` as f32.
    pub fn read_elems(&self, src: &wgpu::Buffer, n: usize, elem: Elem) -> Result<Vec<f32>> {
        match elem {
            Elem::F32 => self.read::<f32>(src, n as u64 * 4),
            Elem::F16 => {
                let bytes = (n as u64 * 2).next_multiple_of(4);
                let raw: Vec<u16> = self.read(src, bytes)?;
                Ok(raw[..n]
                    .iter()
                    .map(|&b| half::f16::from_bits(b).to_f32())
                    .collect())
            }
        }
    }
}
