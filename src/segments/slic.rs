//! GPU SLIC and connectivity enforcement: host side. A plan per image size holds the
//! buffers and the recorded dispatches; a frame writes the RGB pixels and the seed
//! positions, replays the plan, and leaves the segment labels (and their count) on the GPU.

use std::sync::{Arc, Mutex};

use bytemuck::{Pod, Zeroable};

use super::SlicParams;
use super::cpu::{self, Center, LabTables};
use crate::error::{Error, Result};
use crate::gpu::{Elem, Gpu, PipelineKey, PlanCache, Step};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SlicUniform {
    width: u32,
    height: u32,
    clusters: u32,
    step: i32,
    bins_x: u32,
    bins_y: u32,
    _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CcUniform {
    width: u32,
    height: u32,
    min_size: u32,
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ScanUniform {
    n: u32,
    blocks: u32,
    _pad: [u32; 2],
}

pub struct SlicPlan {
    pub width: usize,
    pub height: usize,
    /// Packed RGB input, r | g << 8 | b << 16 per pixel.
    pub rgb: wgpu::Buffer,
    /// Segment label per pixel, 0..n-1 in raster order of each segment's first pixel.
    pub segments: wgpu::Buffer,
    /// [n] at index `count_index` of this buffer: the number of segments.
    pub count: wgpu::Buffer,
    pub count_index: usize,
    /// Raw SLIC labels before connectivity (for the twin tests).
    pub raw: wgpu::Buffer,
    seeds: Vec<Center>,
    centers: wgpu::Buffer,
    pub steps: Vec<Step>,
    /// Held from writing a frame to reading its labels (concurrent callers).
    pub busy: Mutex<()>,
    _keep: Vec<wgpu::Buffer>,
}

/// The connectivity steps and what they leave: labels 0..n-1 and the count n.
struct Connectivity {
    steps: Vec<Step>,
    segments: wgpu::Buffer,
    count: wgpu::Buffer,
    count_index: usize,
    keep: Vec<wgpu::Buffer>,
}

/// How SLIC's assignment step runs. All give the same labels (tested against the twin).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SlicKernel {
    /// A workgroup per centre walks its window with atomicMin (fast_slic's loop order).
    Window,
    /// gSLICr's shape: centres binned by position, each pixel scans the 3x3 neighbouring
    /// bins and writes its own winner, no atomics on pixels.
    Gather,
    /// On the host (`segments::native`): for CPU adapters, whose "GPU" is these cores.
    Native,
}

impl SlicKernel {
    pub const ALL: [SlicKernel; 3] = [SlicKernel::Window, SlicKernel::Gather, SlicKernel::Native];

    pub fn name(self) -> &'static str {
        match self {
            SlicKernel::Window => "window",
            SlicKernel::Gather => "gather",
            SlicKernel::Native => "native",
        }
    }

    /// `STEPP_SLIC=window|gather|native` overrides; otherwise the fastest on this adapter
    /// (`gpu::tuning`), else native on CPU adapters (lavapipe's window pass is several
    /// times slower than the host's) and gather on GPUs (a pixel per invocation, no
    /// contended atomics: gSLICr's design).
    pub fn for_adapter(gpu: &Gpu, side: Option<usize>) -> Result<SlicKernel> {
        gpu.pick(
            "STEPP_SLIC",
            (&Self::ALL, Self::name),
            ("slic", None, side),
            (SlicKernel::Native, SlicKernel::Gather),
        )
    }
}

pub struct GpuSlic {
    pub gpu: Arc<Gpu>,
    pub params: SlicParams,
    /// Window or Gather (Native is the engine's choice to skip the GPU plan's SLIC steps).
    pub kernel: SlicKernel,
    tables: wgpu::Buffer,
    plans: PlanCache<(usize, usize, usize), SlicPlan>,
}

/// Pack 8-bit RGB into one u32 per pixel (the layout the shaders read).
pub fn pack_rgb(rgb: &[u8]) -> Vec<u32> {
    rgb.chunks_exact(3)
        .map(|p| p[0] as u32 | (p[1] as u32) << 8 | (p[2] as u32) << 16)
        .collect()
}

impl GpuSlic {
    /// GPU SLIC with the adapter's assignment kernel; where that is native, the faster GPU
    /// kernel as tuned (else the window pass, which measured faster than the gather pass on
    /// lavapipe, the CPU adapter where native is chosen): this object always runs on the GPU.
    pub fn new(gpu: Arc<Gpu>, params: SlicParams) -> Result<GpuSlic> {
        Self::for_side(gpu, params, None)
    }

    /// `new` with the kernel measured fastest for images of `side` (the engine's size).
    pub fn for_side(gpu: Arc<Gpu>, params: SlicParams, side: Option<usize>) -> Result<GpuSlic> {
        let kernel = match SlicKernel::for_adapter(&gpu, side)? {
            SlicKernel::Native => match gpu.tuning().and_then(|t| {
                let m = t.at(side.unwrap_or(crate::gpu::tuning::DEFAULT_SIDE))?;
                Some(crate::gpu::tuning::fastest(
                    &m.timings_ms,
                    "slic",
                    &["window", "gather"],
                ))
            }) {
                Some("gather") => SlicKernel::Gather,
                _ => SlicKernel::Window,
            },
            k => k,
        };
        Self::with_kernel(gpu, params, kernel)
    }

    pub fn with_kernel(gpu: Arc<Gpu>, params: SlicParams, kernel: SlicKernel) -> Result<GpuSlic> {
        super::native::check_params(&params)?;
        if kernel == SlicKernel::Native {
            return Err(Error::Input(
                "GpuSlic runs SLIC on the GPU; native SLIC is segments::native::NativeSlic".into(),
            ));
        }
        let t = LabTables::new();
        let mut tables = t.gamma.clone();
        tables.extend_from_slice(&t.lab);
        tables.extend_from_slice(&t.matrix);
        Ok(GpuSlic {
            tables: gpu.upload("lab tables", &tables),
            gpu,
            params,
            kernel,
            plans: PlanCache::new(crate::gpu::plans::PLANS_KEPT),
        })
    }

    pub fn plan(&self, h: usize, w: usize) -> Result<Arc<SlicPlan>> {
        self.plan_slot(h, w, 0)
    }

    /// A plan of its own for frame `slot` of a batch (slot 0: the one `plan` gives), so
    /// that frames submitted together never share SLIC's buffers.
    pub fn plan_slot(&self, h: usize, w: usize, slot: usize) -> Result<Arc<SlicPlan>> {
        if h * w < self.params.segments || h < 2 || w < 2 {
            return Err(Error::Input(format!(
                "a {w}x{h} image is too small for {} superpixels",
                self.params.segments
            )));
        }
        self.plans.get_or_build(&(h, w, slot), || self.build(h, w))
    }

    fn build(&self, h: usize, w: usize) -> Result<SlicPlan> {
        let gpu = &*self.gpu;
        let n = h * w;
        let k = self.params.segments;
        let s = self.params.step(h, w);
        let key = |entry: &'static str| PipelineKey::new("slic", Elem::F32, Elem::F32).entry(entry);
        // Centre bins of S x S pixels (the gather kernel's).
        let (bins_x, bins_y) = ((w - 1) / s as usize + 1, (h - 1) / s as usize + 1);
        let nb = bins_x * bins_y;
        let bytes = |count: usize| (count * 4) as u64;

        let uniform = gpu.uniform(
            "slic params",
            &SlicUniform {
                width: w as u32,
                height: h as u32,
                clusters: k as u32,
                step: s,
                bins_x: bins_x as u32,
                bins_y: bins_y as u32,
                _pad: [0; 2],
            },
        );
        let rgb = gpu.storage_buffer("slic rgb", bytes(n));
        let lab = gpu.storage_buffer("slic lab", bytes(n));
        let centers =
            gpu.storage_buffer("slic centers", (k * std::mem::size_of::<Center>()) as u64);
        let spatial = gpu.upload(
            "slic spatial",
            &cpu::spatial_table(s, self.params.compactness),
        );
        let best = gpu.storage_buffer("slic best", bytes(n));
        let sums = gpu.storage_buffer("slic sums", bytes(k * 6));
        let raw = gpu.storage_buffer("slic raw labels", bytes(n));
        let pixels = gpu.groups_1d(n as u64, 64);
        let clear_groups = gpu.groups_1d(n.max(k * 6) as u64, 64);
        let cluster_groups = [k.div_ceil(64) as u32, 1, 1];
        let assign_groups = if k <= 65535 {
            [k as u32, 1, 1]
        } else {
            [65535, k.div_ceil(65535) as u32, 1]
        };

        let st = |entry: &'static str, b: &[(u32, &wgpu::Buffer)], g: [u32; 3]| -> Result<Step> {
            Ok(gpu.step_with(entry, gpu.pipeline(&key(entry))?, b, g))
        };
        let mut steps = vec![
            st(
                "to_lab",
                &[(0, &uniform), (1, &rgb), (2, &self.tables), (3, &lab)],
                pixels,
            )?,
            st(
                "seed_colors",
                &[(0, &uniform), (3, &lab), (4, &centers)],
                cluster_groups,
            )?,
        ];
        let clear = st(
            "clear_best",
            &[(0, &uniform), (6, &best), (7, &sums)],
            clear_groups,
        )?;
        let bins = gpu.storage_buffer("slic centre bins", bytes(2 * nb + 1 + 2 * k));
        let assign: Vec<Step> = match self.kernel {
            SlicKernel::Gather => vec![
                st(
                    "bin_centers",
                    &[(0, &uniform), (4, &centers), (9, &bins)],
                    [1, 1, 1],
                )?,
                st(
                    "assign_gather",
                    &[
                        (0, &uniform),
                        (3, &lab),
                        (4, &centers),
                        (5, &spatial),
                        (6, &best),
                        (9, &bins),
                    ],
                    pixels,
                )?,
            ],
            _ => vec![st(
                "assign",
                &[
                    (0, &uniform),
                    (3, &lab),
                    (4, &centers),
                    (5, &spatial),
                    (6, &best),
                ],
                assign_groups,
            )?],
        };
        let accumulate = st(
            "accumulate",
            &[(0, &uniform), (3, &lab), (6, &best), (7, &sums)],
            pixels,
        )?;
        let update = st(
            "update_centers",
            &[(0, &uniform), (4, &centers), (7, &sums)],
            cluster_groups,
        )?;
        // Steps are records of bind groups and pipelines; repeating one re-runs it.
        let again = |s: &Step| Step {
            label: s.label,
            pipeline: s.pipeline.clone(),
            bind_group: s.bind_group.clone(),
            groups: s.groups,
        };
        for _ in 0..self.params.iterations {
            steps.push(again(&clear));
            steps.extend(assign.iter().map(again));
            steps.extend([again(&accumulate), again(&update)]);
        }
        steps.push(again(&clear));
        steps.extend(assign.iter().map(again));
        steps.push(st(
            "write_labels",
            &[(0, &uniform), (6, &best), (8, &raw)],
            pixels,
        )?);

        let conn = self.connectivity(h, w, &raw)?;
        steps.extend(conn.steps);
        gpu.check("building the SLIC plan")?;

        Ok(SlicPlan {
            width: w,
            height: h,
            rgb,
            segments: conn.segments,
            count: conn.count,
            count_index: conn.count_index,
            raw,
            seeds: cpu::seed_positions(h, w, k),
            centers,
            steps,
            busy: Mutex::new(()),
            _keep: [vec![uniform, lab, spatial, best, sums, bins], conn.keep].concat(),
        })
    }

    /// fast_slic's connectivity on the raw labels: union-find components, small ones joined
    /// to a neighbour, kept segments numbered in raster order by a prefix sum.
    fn connectivity(&self, h: usize, w: usize, raw: &wgpu::Buffer) -> Result<Connectivity> {
        let gpu = &*self.gpu;
        let n = h * w;
        let bytes = |count: usize| (count * 4) as u64;
        let pixels = gpu.groups_1d(n as u64, 64);
        let cc_key = |entry: &'static str| {
            PipelineKey::new("connectivity", Elem::F32, Elem::F32).entry(entry)
        };
        let scan_key =
            |entry: &'static str| PipelineKey::new("scan", Elem::F32, Elem::F32).entry(entry);
        let mut steps = vec![];
        let ccu = gpu.uniform(
            "connectivity params",
            &CcUniform {
                width: w as u32,
                height: h as u32,
                min_size: self.params.min_size(h, w),
                _pad: 0,
            },
        );
        let parent = gpu.storage_buffer("cc parent", bytes(n));
        let size = gpu.storage_buffer("cc size", bytes(n));
        let kept_root = gpu.storage_buffer("cc kept root", bytes(n));
        let kept_flag = gpu.storage_buffer("cc kept flag", bytes(n));
        let rank = gpu.storage_buffer("cc rank", bytes(n));
        let segments = gpu.storage_buffer("segments", bytes(n));
        let cc = |entry: &'static str, b: &[(u32, &wgpu::Buffer)]| -> Result<Step> {
            Ok(gpu.step_with(entry, gpu.pipeline(&cc_key(entry))?, b, pixels))
        };
        steps.push(cc("init", &[(0, &ccu), (2, &parent), (3, &size)])?);
        steps.push(cc("merge", &[(0, &ccu), (1, raw), (2, &parent)])?);
        steps.push(cc("flatten", &[(0, &ccu), (2, &parent), (3, &size)])?);
        steps.push(cc(
            "resolve",
            &[
                (0, &ccu),
                (2, &parent),
                (3, &size),
                (4, &kept_root),
                (5, &kept_flag),
            ],
        )?);
        let blocks = n.div_ceil(1024);
        let scu = gpu.uniform(
            "scan params",
            &ScanUniform {
                n: n as u32,
                blocks: blocks as u32,
                _pad: [0; 2],
            },
        );
        let block_sums = gpu.storage_buffer("scan blocks", bytes(blocks + 1));
        let block_groups = if blocks <= 65535 {
            [blocks as u32, 1, 1]
        } else {
            [65535, blocks.div_ceil(65535) as u32, 1]
        };
        let sc = |entry: &'static str, b: &[(u32, &wgpu::Buffer)], g: [u32; 3]| -> Result<Step> {
            Ok(gpu.step_with(entry, gpu.pipeline(&scan_key(entry))?, b, g))
        };
        steps.push(sc(
            "scan_blocks",
            &[(0, &scu), (1, &kept_flag), (2, &rank), (3, &block_sums)],
            block_groups,
        )?);
        steps.push(sc(
            "scan_totals",
            &[(0, &scu), (3, &block_sums)],
            [1, 1, 1],
        )?);
        steps.push(sc(
            "add_offsets",
            &[(0, &scu), (2, &rank), (3, &block_sums)],
            block_groups,
        )?);
        steps.push(cc(
            "relabel",
            &[(0, &ccu), (4, &kept_root), (6, &rank), (7, &segments)],
        )?);
        Ok(Connectivity {
            steps,
            segments,
            count: block_sums,
            count_index: blocks,
            keep: vec![ccu, parent, size, kept_root, kept_flag, rank, scu],
        })
    }

    /// Write one frame's 8-bit RGB pixels (H*W*3) and reset the seeds.
    pub fn write_frame(&self, plan: &SlicPlan, rgb: &[u8]) -> Result<()> {
        if rgb.len() != plan.width * plan.height * 3 {
            return Err(Error::Input(format!(
                "SLIC input has {} bytes, expected {}x{}x3",
                rgb.len(),
                plan.width,
                plan.height
            )));
        }
        let q = &self.gpu.queue;
        q.write_buffer(&plan.rgb, 0, bytemuck::cast_slice(&pack_rgb(rgb)));
        q.write_buffer(&plan.centers, 0, bytemuck::cast_slice(&plan.seeds));
        Ok(())
    }

    /// Reset the seeds only: the frame's pixels were written on the GPU (preprocessing).
    pub fn write_seeds(&self, plan: &SlicPlan) {
        self.gpu
            .queue
            .write_buffer(&plan.centers, 0, bytemuck::cast_slice(&plan.seeds));
    }

    /// Segment labels (H*W, 0..n-1) and n, read back to the host.
    pub fn segment(&self, rgb: &[u8], h: usize, w: usize) -> Result<(Vec<u32>, u32)> {
        let plan = self.plan(h, w)?;
        let _held = crate::gpu::hold(&plan.busy);
        self.write_frame(&plan, rgb)?;
        self.gpu.run("SLIC", &plan.steps)?;
        let labels = self.gpu.read::<u32>(&plan.segments, (h * w * 4) as u64)?;
        let count = self
            .gpu
            .read::<u32>(&plan.count, ((plan.count_index + 1) * 4) as u64)?[plan.count_index];
        Ok((labels, count))
    }

    /// Raw SLIC labels of the last run of `plan`, before connectivity.
    pub fn raw_labels(&self, plan: &SlicPlan) -> Result<Vec<u32>> {
        self.gpu
            .read::<u32>(&plan.raw, (plan.width * plan.height * 4) as u64)
    }
}
