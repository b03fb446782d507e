//! Host side of each backbone kernel: owns its pipeline key, its uniform block and its
//! dispatch size, and returns a recorded `Step`. The CPU twin of each lives in `cpu`. The
//! matmul they build on is the networks' shared one (`nn::matmul`).

use bytemuck::{Pod, Zeroable};

use crate::error::Result;
use crate::gpu::{Elem, Gpu, PipelineKey, Precision, Step};
use crate::nn::matmul::{self, MatmulIo, MatmulKernel, MatmulOp, MatmulShape};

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

/// One LayerNorm: `rows` rows of `dim` values from row `in_row_offset` of x, in `storage`,
/// normalised into `output`.
#[derive(Clone, Copy, Debug)]
pub struct LayerNormOp {
    pub storage: Elem,
    pub output: Elem,
    pub rows: usize,
    pub dim: usize,
    pub in_row_offset: usize,
    pub eps: f32,
}

pub fn layernorm(
    gpu: &Gpu,
    op: LayerNormOp,
    x: &wgpu::Buffer,
    (weight, bias): (&wgpu::Buffer, &wgpu::Buffer),
    y: &wgpu::Buffer,
) -> Result<Step> {
    let LayerNormOp {
        storage,
        output,
        rows,
        dim,
        in_row_offset,
        eps,
    } = op;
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
    let groups = row_groups(rows);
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
    image_rows: u32,
}

/// Flash attention over one image's `tokens` rows of qkv.
pub fn attention(
    gpu: &Gpu,
    storage: Elem,
    tokens: usize,
    dim: usize,
    qkv: &wgpu::Buffer,
    out: &wgpu::Buffer,
) -> Result<Step> {
    attention_images(gpu, storage, (tokens, dim), 1, qkv, out)
}

/// Flash attention over `images` images in one dispatch (a batch: each image attends to
/// its own tokens only): image i's qkv rows start at row i * tokens, its output rows too.
pub fn attention_images(
    gpu: &Gpu,
    storage: Elem,
    (tokens, dim): (usize, usize),
    images: usize,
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
            image_rows: tokens as u32,
        },
    );
    let heads = (dim / super::vit::HEAD_DIM) as u32;
    Ok(gpu.step(
        "attention",
        pipeline,
        &[&params, qkv, out],
        [tokens.div_ceil(64) as u32, heads, images as u32],
    ))
}

/// Which attention kernel to use; all are kept tested, picked per adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum AttentionKernel {
    /// One pass, online softmax, no score matrix: for real GPUs.
    Flash,
    /// Per head: matmul, softmax, matmul through a T x T score buffer: for CPU adapters,
    /// where the matmul kernel is several times faster than the flash kernel.
    Split,
    /// Split attention whose q k^T and p v run on cooperative matrices (`MatmulKernel::Coop`,
    /// reading k and v where they lie in qkv), whatever the linear layers run on: only where
    /// the adapter has them, for f16 storage.
    Coop,
}

impl AttentionKernel {
    /// `STEPP_ATTENTION=flash|split|coop` overrides; otherwise the fastest on this adapter
    /// (`gpu::tuning`), else split on CPU adapters. `coop` is refused, naming what is
    /// missing, on an adapter without cooperative matrices, and gives way to the f32
    /// choice for f32 storage (`MatmulKernel::for_adapter` says why).
    pub fn for_adapter(
        gpu: &Gpu,
        precision: Precision,
        side: Option<usize>,
    ) -> Result<AttentionKernel> {
        let class = ("attention", Some(precision), side);
        let defaults = (AttentionKernel::Split, AttentionKernel::Flash);
        let k = gpu.pick(
            "STEPP_ATTENTION",
            (&Self::NAMED, Self::name),
            class,
            defaults,
        )?;
        if k != AttentionKernel::Coop {
            return Ok(k);
        }
        if let Some(why) = gpu.coop_missing() {
            return Err(crate::error::Error::Unavailable(format!(
                "STEPP_ATTENTION=coop: {why}"
            )));
        }
        if precision == Precision::F32 {
            matmul::coop_not_in_f32("STEPP_ATTENTION");
            return Ok(gpu.pick_measured((&Self::ALL, Self::name), class, defaults));
        }
        Ok(k)
    }
    /// The kernels that run everywhere (tests and benchmarks run each).
    pub const ALL: [AttentionKernel; 2] = [AttentionKernel::Split, AttentionKernel::Flash];
    /// Every kernel by name, `Coop` included (what `STEPP_ATTENTION` may name).
    pub const NAMED: [AttentionKernel; 3] = [
        AttentionKernel::Split,
        AttentionKernel::Flash,
        AttentionKernel::Coop,
    ];

    /// The kernels tuning times for `precision` here: `ALL`, and `Coop` for f16 storage
    /// where the adapter has cooperative matrices (never without them).
    pub fn candidates(gpu: &Gpu, precision: Precision) -> Vec<AttentionKernel> {
        let mut v = Self::ALL.to_vec();
        if precision == Precision::F16 && gpu.coop().is_some() {
            v.push(AttentionKernel::Coop);
        }
        v
    }

    pub fn name(self) -> &'static str {
        match self {
            AttentionKernel::Flash => "flash",
            AttentionKernel::Split => "split",
            AttentionKernel::Coop => "coop",
        }
    }

    /// Whether it runs as split attention (score buffer, softmax, two matmuls), and on
    /// which matmul: the linear layers' `matmul`, or the cooperative one.
    pub fn split_matmul(self, matmul: MatmulKernel) -> Option<MatmulKernel> {
        match self {
            AttentionKernel::Flash => None,
            AttentionKernel::Split => Some(matmul),
            AttentionKernel::Coop => Some(MatmulKernel::Coop),
        }
    }
}

/// Scratch buffers of split attention: one head's scores (T x stride, f32), its
/// probabilities (storage type) and the head operand read transposed (k^T for the outer
/// matmul kernel, v^T for the others).
pub struct SplitScratch {
    pub scores: wgpu::Buffer,
    pub probs: wgpu::Buffer,
    pub head_t: wgpu::Buffer,
    pub stride: usize,
}

impl SplitScratch {
    pub fn new(gpu: &Gpu, storage: Elem, tokens: usize) -> SplitScratch {
        let stride = tokens.next_multiple_of(4);
        SplitScratch {
            scores: gpu.storage_buffer("attention scores", (tokens * stride * 4) as u64),
            probs: gpu.storage_buffer(
                "attention probabilities",
                (tokens * stride) as u64 * storage.bytes(),
            ),
            head_t: gpu.storage_buffer(
                "attention k^T or v^T",
                (64 * stride) as u64 * storage.bytes(),
            ),
            stride,
        }
    }
    /// Rows of the qkv buffer that split attention reads: the tokens rounded up to 4, so
    /// that p v can read v over K = stride keys (the padding rows must stay zero).
    pub fn qkv_rows(tokens: usize) -> usize {
        tokens.next_multiple_of(4)
    }
    /// Bytes of the score buffer, to check against the adapter's binding limit.
    pub fn score_bytes(tokens: usize) -> u64 {
        (tokens * tokens.next_multiple_of(4) * 4) as u64
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SplitParams {
    tokens: u32,
    dim: u32,
    head: u32,
    stride: u32,
    /// Where the image's rows start in qkv (elements): image i of a batch.
    qkv_offset: u32,
    _pad: [u32; 3],
}

/// The subgroup size when the adapter has subgroup operations and a single subgroup size:
/// split attention's softmax then runs one subgroup per row.
pub fn fixed_subgroup(gpu: &Gpu) -> Option<u32> {
    let (lo, hi) = (gpu.info.subgroup_min_size, gpu.info.subgroup_max_size);
    (gpu.features.contains(wgpu::Features::SUBGROUP) && lo == hi && lo >= 4).then_some(lo)
}

/// `n` workgroups for the kernels that number them w.x + 65535 w.y (one per row).
fn row_groups(n: usize) -> [u32; 3] {
    if n <= 65535 {
        [n as u32, 1, 1]
    } else {
        [65535, n.div_ceil(65535) as u32, 1]
    }
}

/// Split attention: the steps for every head, with the matmul kernel and the softmax's
/// subgroup size (`fixed_subgroup`; None: a workgroup of 64 per row), writing heads side by
/// side into `out`. `qkv` must hold `SplitScratch::qkv_rows(tokens)` rows, the padding zero:
/// the outer kernel's p v reads v straight from it, K rounded up to 4.
pub fn attention_split(
    gpu: &Gpu,
    kernels: (MatmulKernel, Option<u32>),
    storage: Elem,
    (tokens, dim): (usize, usize),
    qkv: &wgpu::Buffer,
    out: &wgpu::Buffer,
    scratch: &SplitScratch,
) -> Result<Vec<Step>> {
    attention_split_image(gpu, kernels, storage, (tokens, dim), 0, (qkv, out), scratch)
}

/// `attention_split` of image `image` of a batch: its qkv rows start at row
/// `image * SplitScratch::qkv_rows(tokens)` (each image's padding rows zero), its output
/// rows at `image * tokens`. The scratch is reused image after image (dispatches in order).
pub fn attention_split_image(
    gpu: &Gpu,
    (kernel, subgroup): (MatmulKernel, Option<u32>),
    storage: Elem,
    (tokens, dim): (usize, usize),
    image: usize,
    (qkv, out): (&wgpu::Buffer, &wgpu::Buffer),
    scratch: &SplitScratch,
) -> Result<Vec<Step>> {
    let hd = super::vit::HEAD_DIM;
    let stride = scratch.stride;
    let qkv_base = image * SplitScratch::qkv_rows(tokens) * 3 * dim;
    let out_base = image * tokens * dim;
    let qkv_bytes =
        ((image + 1) * SplitScratch::qkv_rows(tokens) * 3 * dim) as u64 * storage.bytes();
    if qkv.size() < qkv_bytes {
        return Err(crate::error::Error::Input(format!(
            "split attention over {tokens} tokens needs a qkv buffer of {} rows ({qkv_bytes} bytes, \
             the rows past the last token zero), got {} bytes",
            SplitScratch::qkv_rows(tokens),
            qkv.size()
        )));
    }
    let key = |e: &'static str| PipelineKey::new("attention_split", storage, storage).entry(e);
    // k as it lies in qkv is B = k_h^T stored N x K, v is B = v_h stored K x N. A kernel
    // that cannot read a layout gets that head transposed first: the outer kernel (K x N
    // only) k, the register and tiled kernels (N x K only) v; the cooperative kernel reads
    // both in place. (The outer kernel's lanes go along the rows for p v, N being a head's
    // 64 columns; see `matmul`.)
    let k_in_place = kernel.reads_b(false);
    let v_in_place = kernel.reads_b(true);
    // One subgroup per score row with `subgroup` (`fixed_subgroup`), SOFTMAX_ROWS rows per
    // workgroup; else a workgroup of 64 per row.
    let (softmax, rows_per_group) = match subgroup {
        Some(sg) => (
            gpu.pipeline(
                &PipelineKey::new("softmax_subgroup", storage, storage)
                    .entry("softmax_rows_subgroup")
                    .with("SUBGROUP", sg)
                    .with("ROWS", SOFTMAX_ROWS as u32),
            )?,
            SOFTMAX_ROWS,
        ),
        None => (gpu.pipeline(&key("softmax_rows"))?, 1),
    };
    let transpose = match (k_in_place, v_in_place) {
        (true, true) => None,
        _ => {
            Some(gpu.pipeline(&key("transpose_head").with("PART", if k_in_place { 2 } else { 1 }))?)
        }
    };
    // Workgroup w takes rows from (w.x + 65535 w.y) * rows_per_group (see the shader).
    let softmax_groups = row_groups(tokens.div_ceil(rows_per_group));
    let mut steps = vec![];
    for head in 0..dim / hd {
        let params = gpu.uniform(
            "split attention params",
            &SplitParams {
                tokens: tokens as u32,
                dim: dim as u32,
                head: head as u32,
                stride: stride as u32,
                qkv_offset: qkv_base as u32,
                _pad: [0; 3],
            },
        );
        let transposed = |label| {
            gpu.step_with(
                label,
                transpose
                    .clone()
                    .expect("a transposing kernel has the pipeline"),
                &[(0, &params), (2, qkv), (3, &scratch.head_t)],
                gpu.groups_1d((hd * stride) as u64, 64),
            )
        };
        let io = |a, b, c| MatmulIo {
            a,
            b,
            bias: qkv,
            gamma: qkv,
            c,
        };
        // scores = q_h k_h^T / sqrt(64), in f32
        let (ldb, b_off) = if k_in_place {
            (3 * dim, qkv_base + dim + head * hd)
        } else {
            steps.push(transposed("attention k^T"));
            (stride, 0)
        };
        let qk = MatmulShape {
            lda: 3 * dim,
            ldb,
            ldc: stride,
            a_off: qkv_base + head * hd,
            b_off,
            alpha: 1.0 / (hd as f32).sqrt(),
            has_bias: false,
            b_k_by_n: !k_in_place,
            ..MatmulShape::new(tokens, tokens, hd)
        };
        let k_operand = if k_in_place { qkv } else { &scratch.head_t };
        let mut s = matmul::matmul(
            gpu,
            MatmulOp {
                kernel,
                storage,
                output: Elem::F32,
                epilogue: crate::nn::Epilogue::Bias,
                shape: qk,
            },
            &io(qkv, k_operand, &scratch.scores),
        )?;
        s.label = "attention q k^T";
        steps.push(s);
        steps.push(gpu.step_with(
            "attention softmax",
            softmax.clone(),
            &[(0, &params), (1, &scratch.scores), (4, &scratch.probs)],
            softmax_groups,
        ));
        // out[:, h*64..] = p v_h, over K = stride keys (probabilities zero past the last)
        let (ldb, b_off, v_operand) = if v_in_place {
            (3 * dim, qkv_base + 2 * dim + head * hd, qkv)
        } else {
            steps.push(transposed("attention v^T"));
            (stride, 0, &scratch.head_t)
        };
        let pv = MatmulShape {
            lda: stride,
            ldb,
            ldc: dim,
            b_off,
            c_off: out_base + head * hd,
            has_bias: false,
            b_k_by_n: v_in_place,
            ..MatmulShape::new(tokens, hd, stride)
        };
        let mut s = matmul::matmul(
            gpu,
            MatmulOp {
                kernel,
                storage,
                output: storage,
                epilogue: crate::nn::Epilogue::Bias,
                shape: pv,
            },
            &io(&scratch.probs, v_operand, out),
        )?;
        s.label = "attention p v";
        steps.push(s);
    }
    Ok(steps)
}

/// Score rows per workgroup of the subgroup softmax: fewer, longer workgroups, which
/// measured faster than one row each at 700 on lavapipe (the figures: the book's
/// Performance chapter, "Figures behind the code's choices").
const SOFTMAX_ROWS: usize = 4;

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
    images: u32,
}

/// The token sequence: class token, register tokens, then the patch tokens, each with its
/// position embedding, for (tokens, dim, registers).
pub fn embed_tokens(
    gpu: &Gpu,
    shape: (usize, usize, usize),
    cls: &wgpu::Buffer,
    reg: &wgpu::Buffer,
    pos: &wgpu::Buffer,
    x: &wgpu::Buffer,
) -> Result<Step> {
    embed_tokens_images(gpu, shape, 1, (cls, reg, pos), x)
}

/// `embed_tokens` for `images` images whose token rows follow each other in x.
pub fn embed_tokens_images(
    gpu: &Gpu,
    (tokens, dim, registers): (usize, usize, usize),
    images: usize,
    (cls, reg, pos): (&wgpu::Buffer, &wgpu::Buffer, &wgpu::Buffer),
    x: &wgpu::Buffer,
) -> Result<Step> {
    let pipeline = gpu.pipeline(&PipelineKey::new("embed_tokens", Elem::F32, Elem::F32))?;
    let params = gpu.uniform(
        "embed params",
        &EmbedParams {
            tokens: tokens as u32,
            dim: dim as u32,
            registers: registers as u32,
            images: images as u32,
        },
    );
    let groups = gpu.groups_1d((images * tokens * dim) as u64, 64);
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
