//! Segment pooling: the mean backbone feature of each superpixel. CPU twin here; the GPU
//! kernels are `shaders/pooling*.wgsl`, recorded by `pooling_pass` into the engine's frame.

/// Label of the feature-grid cell (gx, gy): the label image sampled with nearest
/// sampling, source = floor(dst * in / out), as the authors' `F.interpolate(mode='nearest')`.
pub fn cell_segment(
    segments: &[u32],
    w: usize,
    h: usize,
    gw: usize,
    gh: usize,
    cell: usize,
) -> u32 {
    let (gy, gx) = (cell / gw, cell % gw);
    let sy = (gy * h / gh).min(h - 1);
    let sx = (gx * w / gw).min(w - 1);
    segments[sy * w + sx]
}

/// A segment label image (w x h), as the pooling reads it.
pub struct Labels<'a> {
    pub segments: &'a [u32],
    pub w: usize,
    pub h: usize,
}

/// Backbone features on their grid: gw x gh cells of `dim` values.
pub struct FeatureGrid<'a> {
    pub features: &'a [f32],
    pub gw: usize,
    pub gh: usize,
    pub dim: usize,
}

/// (means (capacity x dim), cell counts (capacity)). Absent segments: count 0, mean 0.
pub fn segment_means(labels: &Labels, grid: &FeatureGrid, capacity: usize) -> (Vec<f32>, Vec<u32>) {
    let Labels { segments, w, h } = *labels;
    let FeatureGrid {
        features,
        gw,
        gh,
        dim,
    } = *grid;
    let mut sums = vec![0.0f64; capacity * dim];
    let mut counts = vec![0u32; capacity];
    for cell in 0..gw * gh {
        let s = cell_segment(segments, w, h, gw, gh, cell) as usize;
        if s >= capacity {
            continue;
        }
        counts[s] += 1;
        for d in 0..dim {
            sums[s * dim + d] += features[cell * dim + d] as f64;
        }
    }
    let means = sums
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let n = counts[i / dim];
            if n > 0 { (v / n as f64) as f32 } else { 0.0 }
        })
        .collect();
    (means, counts)
}

use bytemuck::{Pod, Zeroable};

use crate::error::Result;
use crate::gpu::{Elem, Gpu, PipelineKey, Step};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PoolUniform {
    grid_w: u32,
    grid_h: u32,
    width: u32,
    height: u32,
    dim: u32,
    capacity: u32,
    count_index: u32,
    _pad: u32,
}

/// GPU pooling into `means` (capacity x dim) and `counts` (capacity).
pub struct PoolingPass {
    pub steps: Vec<Step>,
    pub means: wgpu::Buffer,
    pub counts: wgpu::Buffer,
    pub keep: Vec<wgpu::Buffer>,
}

/// Native float atomics where the adapter has them, else the compare-and-swap variant
/// (`STEPP_POOLING=cas` forces it, so both stay testable on one adapter).
pub fn pooling_shader(gpu: &Gpu) -> &'static str {
    let native = gpu.features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC);
    if native && std::env::var("STEPP_POOLING").as_deref() != Ok("cas") {
        "pooling_native"
    } else {
        "pooling"
    }
}

/// What the GPU pooling reads: the segment labels (w x h), the backbone features on their
/// grid (gw x gh cells of `dim`), and the frame's segment count at `count_index`.
pub struct PoolingInputs<'a> {
    pub segments: &'a wgpu::Buffer,
    pub label_size: (usize, usize),
    pub features: &'a wgpu::Buffer,
    pub grid: (usize, usize),
    pub dim: usize,
    pub seg_count: (&'a wgpu::Buffer, usize),
}

pub fn pooling_pass(
    gpu: &Gpu,
    shader: &'static str,
    inputs: &PoolingInputs,
    capacity: usize,
) -> Result<PoolingPass> {
    let PoolingInputs {
        segments,
        label_size: (w, h),
        features,
        grid: (gw, gh),
        dim,
        seg_count: (seg_count, count_index),
    } = *inputs;
    let key = |e: &'static str| PipelineKey::new(shader, Elem::F32, Elem::F32).entry(e);
    let uniform = gpu.uniform(
        "pooling params",
        &PoolUniform {
            grid_w: gw as u32,
            grid_h: gh as u32,
            width: w as u32,
            height: h as u32,
            dim: dim as u32,
            capacity: capacity as u32,
            count_index: count_index as u32,
            _pad: 0,
        },
    );
    let sums = gpu.storage_buffer("pooling sums", (capacity * dim * 4) as u64);
    let counts = gpu.storage_buffer("pooling counts", (capacity * 4) as u64);
    let means = gpu.storage_buffer("segment means", (capacity * dim * 4) as u64);
    let all = gpu.groups_1d((capacity * dim).max(gw * gh * dim) as u64, 64);
    let steps = vec![
        gpu.step_with(
            "pooling",
            gpu.pipeline(&key("clear"))?,
            &[(0, &uniform), (3, &sums), (4, &counts), (6, seg_count)],
            all,
        ),
        gpu.step_with(
            "pooling",
            gpu.pipeline(&key("accumulate"))?,
            &[
                (0, &uniform),
                (1, segments),
                (2, features),
                (3, &sums),
                (4, &counts),
            ],
            gpu.groups_1d((gw * gh * dim) as u64, 64),
        ),
        gpu.step_with(
            "pooling",
            gpu.pipeline(&key("finalize"))?,
            &[
                (0, &uniform),
                (3, &sums),
                (4, &counts),
                (5, &means),
                (6, seg_count),
            ],
            gpu.groups_1d((capacity * dim) as u64, 64),
        ),
    ];
    Ok(PoolingPass {
        steps,
        means,
        counts,
        keep: vec![uniform, sums],
    })
}
