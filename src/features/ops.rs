//! Host side of each backbone kernel: owns its pipeline key, its uniform block and its
//! dispatch size, and returns a recorded `Step`. The CPU twin of each lives in `cpu`.

use bytemuck::{Pod, Zeroable};

use super::cpu::Epilogue;
use crate::error::Result;
use crate::gpu::{Elem, Gpu, PipelineKey, Step};

/// Which matmul kernel to use; both are kept tested, the faster is picked per adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MatmulKernel {
    /// Register-blocked, no workgroup memory: fastest on CPU adapters such as lavapipe.
    Register,
    /// 64x64 tiles through workgroup memory: for real GPUs.
    Tiled,
}

impl MatmulKernel {
    /// `STEPP_MATMUL=register|tiled` overrides; otherwise by adapter type, as measured by
    /// `stepp bench` (README: lavapipe runs the register kernel faster).
    pub fn for_adapter(gpu: &Gpu) -> MatmulKernel {
        match std::env::var("STEPP_MATMUL").as_deref() {
            Ok("register") => MatmulKernel::Register,
            Ok("tiled") => MatmulKernel::Tiled,
            _ if gpu.is_cpu_adapter() => MatmulKernel::Register,
            _ => MatmulKernel::Tiled,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            MatmulKernel::Register => "register",
            MatmulKernel::Tiled => "tiled",
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    c_row_offset: u32,
}

pub struct MatmulShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub c_row_offset: usize,
}

impl MatmulShape {
    pub fn new(m: usize, n: usize, k: usize) -> MatmulShape {
        MatmulShape { m, n, k, c_row_offset: 0 }
    }
}

/// c = epilogue(a . b^T + bias); a, b, bias, gamma in `storage`, c in `output`.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    gpu: &Gpu,
    kernel: MatmulKernel,
    storage: Elem,
    output: Elem,
    epilogue: Epilogue,
    shape: MatmulShape,
    a: &wgpu::Buffer,
    b: &wgpu::Buffer,
    bias: &wgpu::Buffer,
    gamma: &wgpu::Buffer,
    c: &wgpu::Buffer,
) -> Result<Step> {
    matmul_capped(gpu, kernel, storage, output, epilogue, shape, a, b, bias, gamma, c, gpu.no_row_limit())
}

/// `matmul` whose M is further capped at run time by `rows[0]`, a GPU-side count.
#[allow(clippy::too_many_arguments)]
pub fn matmul_capped(
    gpu: &Gpu,
    kernel: MatmulKernel,
    storage: Elem,
    output: Elem,
    epilogue: Epilogue,
    shape: MatmulShape,
    a: &wgpu::Buffer,
    b: &wgpu::Buffer,
    bias: &wgpu::Buffer,
    gamma: &wgpu::Buffer,
    c: &wgpu::Buffer,
    rows: &wgpu::Buffer,
) -> Result<Step> {
    // The register kernel reads K as vec4; other K fall back to the tiled kernel.
    let kernel = if shape.k % 4 != 0 {
        MatmulKernel::Tiled
    } else {
        kernel
    };
    let (shader, groups) = match kernel {
        // 16x4 invocations of 16 rows x 4 columns each: 64 x 256 per workgroup
        MatmulKernel::Register => (
            "matmul_reg",
            [shape.n.div_ceil(64) as u32, shape.m.div_ceil(64) as u32, 1],
        ),
        MatmulKernel::Tiled => (
            "matmul_tiled",
            [shape.n.div_ceil(64) as u32, shape.m.div_ceil(64) as u32, 1],
        ),
    };
    let key = PipelineKey::new(shader, storage, output).with("EPILOGUE", epilogue.code());
    let pipeline = gpu.pipeline(&key)?;
    let params = gpu.uniform(
        "matmul params",
        &MatmulParams {
            m: shape.m as u32,
            n: shape.n as u32,
            k: shape.k as u32,
            c_row_offset: shape.c_row_offset as u32,
        },
    );
    Ok(gpu.step("matmul", pipeline, &[&params, a, b, bias, gamma, c, rows], groups))
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LayerNormParams {
    rows: u32,
    dim: u32,
    in_row_offset: u32,
    out_row_offset: u32,
    eps: f32,
    _pad: [u32; 3],
}

#[allow(clippy::too_many_arguments)]
pub fn layernorm(
    gpu: &Gpu,
    storage: Elem,
    output: Elem,
    rows: usize,
    dim: usize,
    in_row_offset: usize,
    eps: f32,
    x: &wgpu::Buffer,
    weight: &wgpu::Buffer,
    bias: &wgpu::Buffer,
    y: &wgpu::Buffer,
) -> Result<Step> {
    let pipeline = gpu.pipeline(&PipelineKey::new("layernorm", storage, output))?;
    let params = gpu.uniform(
        "layernorm params",
        &LayerNormParams {
            rows: rows as u32,
            dim: dim as u32,
            in_row_offset: in_row_offset as u32,
            out_row_offset: 0,
            eps,
            _pad: [0; 3],
        },
    );
    let groups = if rows <= 65535 {
        [rows as u32, 1, 1]
    } else {
        [65535, rows.div_ceil(65535) as u32, 1]
    };
    Ok(gpu.step(
        "layernorm",
        pipeline,
        &[&params, x, weight, bias, y],
        groups,
    ))
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct AttentionParams {
    tokens: u32,
    dim: u32,
    scale: f32,
    _pad: u32,
}

pub fn attention(
    gpu: &Gpu,
    storage: Elem,
    tokens: usize,
    dim: usize,
    qkv: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Step> {
    let pipeline = gpu.pipeline(&PipelineKey::new("attention", storage, storage))?;
    let params = gpu.uniform(
        "attention params",
        &AttentionParams {
            tokens: tokens as u32,
            dim: dim as u32,
            scale: 1.0 / (super::vit::HEAD_DIM as f32).sqrt(),
            _pad: 0,
        },
    );
    let heads = (dim / super::vit::HEAD_DIM) as u32;
    Ok(gpu.step(
        "attention",
        pipeline,
        &[&params, qkv, out],
        [tokens.div_ceil(64) as u32, heads, 1],
    ))
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PatchParams {
    height: u32,
    width: u32,
    patch: u32,
    grid_w: u32,
    patches: u32,
    _pad: [u32; 3],
}

pub fn patch_columns(
    gpu: &Gpu,
    storage: Elem,
    h: usize,
    w: usize,
    image: &wgpu::Buffer,
    cols: &wgpu::Buffer,
) -> Result<Step> {
    let p = super::vit::PATCH;
    let pipeline = gpu.pipeline(&PipelineKey::new("patch_embed", storage, storage))?;
    let patches = (h / p) * (w / p);
    let params = gpu.uniform(
        "patch params",
        &PatchParams {
            height: h as u32,
            width: w as u32,
            patch: p as u32,
            grid_w: (w / p) as u32,
            patches: patches as u32,
            _pad: [0; 3],
        },
    );
    let groups = gpu.groups_1d((patches * 3 * p * p) as u64, 64);
    Ok(gpu.step("patch columns", pipeline, &[&params, image, cols], groups))
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EmbedParams {
    tokens: u32,
    dim: u32,
    registers: u32,
    _pad: u32,
}

#[allow(clippy::too_many_arguments)]
pub fn embed_tokens(
    gpu: &Gpu,
    tokens: usize,
    dim: usize,
    registers: usize,
    cls: &wgpu::Buffer,
    reg: &wgpu::Buffer,
    pos: &wgpu::Buffer,
    x: &wgpu::Buffer,
) -> Result<Step> {
    let pipeline = gpu.pipeline(&PipelineKey::new("embed_tokens", Elem::F32, Elem::F32))?;
    let params = gpu.uniform(
        "embed params",
        &EmbedParams {
            tokens: tokens as u32,
            dim: dim as u32,
            registers: registers as u32,
            _pad: 0,
        },
    );
    let groups = gpu.groups_1d((tokens * dim) as u64, 64);
    Ok(gpu.step(
        "embed tokens",
        pipeline,
        &[&params, cls, reg, pos, x],
        groups,
    ))
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct PosParams {
    dim: u32,
    src_grid: u32,
    grid_h: u32,
    grid_w: u32,
    inv_scale_h: f32,
    inv_scale_w: f32,
    _pad: [u32; 2],
}

#[allow(clippy::too_many_arguments)]
pub fn resize_pos_embed(
    gpu: &Gpu,
    dim: usize,
    m: usize,
    gh: usize,
    gw: usize,
    src: &wgpu::Buffer,
    dst: &wgpu::Buffer,
) -> Result<Step> {
    let pipeline = gpu.pipeline(&PipelineKey::new("pos_embed", Elem::F32, Elem::F32))?;
    let inv = |g: usize| (1.0 / super::cpu::pos_embed_scale(g, m)) as f32;
    let params = gpu.uniform(
        "pos params",
        &PosParams {
            dim: dim as u32,
            src_grid: m as u32,
            grid_h: gh as u32,
            grid_w: gw as u32,
            inv_scale_h: inv(gh),
            inv_scale_w: inv(gw),
            _pad: [0; 2],
        },
    );
    let groups = gpu.groups_1d(((1 + gh * gw) * dim) as u64, 64);
    Ok(gpu.step("resize pos embed", pipeline, &[&params, src, dst], groups))
}
