//! The generic matmul every network runs on (the backbone's linear layers and attention,
//! the autoencoder, the benchmark): its kernel variants, its shape and the host op that
//! records one dispatch. Its CPU twin is `nn::cpu::matmul`.

use bytemuck::{Pod, Zeroable};

use super::Epilogue;
use crate::error::{Error, Result};
use crate::gpu::{Elem, Gpu, PipelineKey, Precision, Step};

/// Which matmul kernel to use; all are kept tested, the fastest is picked per adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MatmulKernel {
    /// Register-blocked dot products, no workgroup memory: the default on CPU adapters when
    /// nothing was measured (its B layout is the Linear weight's, like the tiled kernel's).
    Register,
    /// 64x64 tiles through workgroup memory: for real GPUs.
    Tiled,
    /// Outer-product form on B stored K x N (`b_is_k_by_n`), 12 x 16 outputs per
    /// invocation: the fastest on lavapipe.
    Outer,
    /// Cooperative matrices (tensor cores): f16 tiles of the adapter's shape, f32
    /// accumulation where offered; only where the adapter has them (`Gpu::coop`), and only
    /// for f16 storage. B in either layout; the Linear weights stay as stored (N x K).
    Coop,
}

impl MatmulKernel {
    /// `STEPP_MATMUL=outer|register|tiled|coop` overrides; otherwise the fastest on this
    /// adapter (`gpu::tuning`; on lavapipe the outer kernel), else by adapter type: register
    /// on CPU adapters (it shares the tiled kernel's B layout), tiled on GPUs.
    /// `side`: the input side it will run at (None: any, the default measurement's pick).
    /// `coop` on an adapter without cooperative matrices is an error naming what is
    /// missing; for f32 storage (which the f16 tiles cannot hold) it gives way to the f32
    /// choice, said once in the log.
    pub fn for_adapter(
        gpu: &Gpu,
        precision: Precision,
        side: Option<usize>,
    ) -> Result<MatmulKernel> {
        let class = ("matmul", Some(precision), side);
        let defaults = (MatmulKernel::Register, MatmulKernel::Tiled);
        let k = gpu.pick("STEPP_MATMUL", (&Self::NAMED, Self::name), class, defaults)?;
        if k != MatmulKernel::Coop {
            return Ok(k);
        }
        if let Some(why) = gpu.coop_missing() {
            return Err(Error::Unavailable(format!("STEPP_MATMUL=coop: {why}")));
        }
        if precision == Precision::F32 {
            coop_not_in_f32("STEPP_MATMUL");
            return Ok(gpu.pick_measured((&Self::ALL, Self::name), class, defaults));
        }
        Ok(k)
    }

    /// The kernels that run everywhere (tests and benchmarks run each).
    pub const ALL: [MatmulKernel; 3] = [
        MatmulKernel::Register,
        MatmulKernel::Tiled,
        MatmulKernel::Outer,
    ];
    /// Every kernel by name, `Coop` included (what `STEPP_MATMUL` may name).
    pub const NAMED: [MatmulKernel; 4] = [
        MatmulKernel::Register,
        MatmulKernel::Tiled,
        MatmulKernel::Outer,
        MatmulKernel::Coop,
    ];

    /// The kernels tuning times for `precision` here: `ALL`, and `Coop` for f16 storage
    /// where the adapter has cooperative matrices (never without them).
    pub fn candidates(gpu: &Gpu, precision: Precision) -> Vec<MatmulKernel> {
        let mut v = Self::ALL.to_vec();
        if precision == Precision::F16 && gpu.coop().is_some() {
            v.push(MatmulKernel::Coop);
        }
        v
    }

    pub fn name(self) -> &'static str {
        match self {
            MatmulKernel::Register => "register",
            MatmulKernel::Tiled => "tiled",
            MatmulKernel::Outer => "outer",
            MatmulKernel::Coop => "coop",
        }
    }

    /// Whether a dense B (a Linear weight) is uploaded K x N for this kernel (else N x K, as
    /// PyTorch stores it).
    pub fn b_is_k_by_n(self) -> bool {
        self == MatmulKernel::Outer
    }

    /// Whether this kernel can read B stored K x N (`k_by_n`) or N x K (`!k_by_n`).
    pub fn reads_b(self, k_by_n: bool) -> bool {
        match self {
            MatmulKernel::Outer => k_by_n,
            MatmulKernel::Register | MatmulKernel::Tiled => !k_by_n,
            MatmulKernel::Coop => true,
        }
    }
}

/// `STEPP_MATMUL=coop` or `STEPP_ATTENTION=coop` met an f32 kernel: said once per process.
pub fn coop_not_in_f32(var: &str) {
    static SAID: std::sync::Once = std::sync::Once::new();
    SAID.call_once(|| {
        log::info!(
            "{var}=coop: the cooperative-matrix kernels take f16 storage; f32 matmuls \
             (the autoencoder, an f32 backbone) keep their own choice"
        )
    });
}

/// (rows x cols) row-major -> (cols x rows): a Linear weight (out x in) for the kernels
/// that read B as K x N.
pub fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; v.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = v[r * cols + c];
        }
    }
    t
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    c_row_offset: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    a_off: u32,
    b_off: u32,
    c_off: u32,
    alpha: f32,
    has_bias: u32,
}

/// C[c_off + (row + c_row_offset) * ldc + col] = epilogue(alpha * sum_k A[a_off + row*lda + k]
/// * B[b_off + col*ldb + k] (+ bias[col])). Dense products use `new`; attention slices heads.
#[derive(Clone, Debug)]
pub struct MatmulShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub c_row_offset: usize,
    pub lda: usize,
    pub ldb: usize,
    pub ldc: usize,
    pub a_off: usize,
    pub b_off: usize,
    pub c_off: usize,
    pub alpha: f32,
    pub has_bias: bool,
    /// B is stored K x N (row k: every column's weight for input k), else N x K; the
    /// kernel must read that layout (`MatmulKernel::reads_b`).
    pub b_k_by_n: bool,
}

impl MatmulShape {
    pub fn new(m: usize, n: usize, k: usize) -> MatmulShape {
        MatmulShape {
            m,
            n,
            k,
            c_row_offset: 0,
            lda: k,
            ldb: k,
            ldc: n,
            a_off: 0,
            b_off: 0,
            c_off: 0,
            alpha: 1.0,
            has_bias: true,
            b_k_by_n: false,
        }
    }
    /// A dense product whose B is laid out for `kernel`: ldb = N when it reads K x N.
    pub fn dense_for(kernel: MatmulKernel, m: usize, n: usize, k: usize) -> MatmulShape {
        Self::new(m, n, k).dense_b_for(kernel)
    }
    /// This shape with a dense B laid out for `kernel` (ldb = N when it reads K x N).
    pub fn dense_b_for(mut self, kernel: MatmulKernel) -> MatmulShape {
        if kernel.b_is_k_by_n() {
            self.ldb = self.n;
            self.b_k_by_n = true;
        }
        self
    }
    pub fn row_offset(mut self, rows: usize) -> MatmulShape {
        self.c_row_offset = rows;
        self
    }
    /// Whether the vec4 register kernel can read it: K, strides and offsets multiples of 4.
    fn vec4_aligned(&self) -> bool {
        [self.k, self.lda, self.ldb, self.a_off, self.b_off]
            .iter()
            .all(|v| v % 4 == 0)
    }
}

/// How one matmul runs: the kernel, the element types (a, b, bias, gamma in `storage`, c in
/// `output`), the fused epilogue and the shape.
#[derive(Clone, Debug)]
pub struct MatmulOp {
    pub kernel: MatmulKernel,
    pub storage: Elem,
    pub output: Elem,
    pub epilogue: Epilogue,
    pub shape: MatmulShape,
}

/// What one matmul reads and writes: c = epilogue(a . b^T + bias), gamma scaling the
/// residual epilogue (any buffer where unused).
pub struct MatmulIo<'a> {
    pub a: &'a wgpu::Buffer,
    pub b: &'a wgpu::Buffer,
    pub bias: &'a wgpu::Buffer,
    pub gamma: &'a wgpu::Buffer,
    pub c: &'a wgpu::Buffer,
}

/// c = epilogue(a . b^T + bias).
pub fn matmul(gpu: &Gpu, op: MatmulOp, io: &MatmulIo) -> Result<Step> {
    matmul_capped(gpu, op, io, gpu.no_row_limit())
}

/// `matmul` whose M is further capped at run time by `rows[0]`, a GPU-side count.
pub fn matmul_capped(gpu: &Gpu, op: MatmulOp, io: &MatmulIo, rows: &wgpu::Buffer) -> Result<Step> {
    let MatmulOp {
        kernel,
        storage,
        output,
        epilogue,
        shape,
    } = op;
    let MatmulIo {
        a,
        b,
        bias,
        gamma,
        c,
    } = *io;
    if !kernel.reads_b(shape.b_k_by_n) {
        return Err(Error::Input(format!(
            "the {} matmul kernel cannot read B stored {}, got {shape:?}",
            kernel.name(),
            if shape.b_k_by_n { "K x N" } else { "N x K" }
        )));
    }
    if kernel == MatmulKernel::Coop {
        let coop = gpu
            .coop()
            .ok_or_else(|| Error::Unavailable(gpu.coop_missing().unwrap_or_default()))?;
        let run = CoopRun::default();
        return coop_step(
            gpu,
            (storage, output, epilogue, &shape),
            io,
            rows,
            (coop, run),
        );
    }
    // The register kernel reads K as vec4; other shapes fall back to the tiled kernel. The
    // outer kernel's B is laid out for it alone, so there is nothing to fall back to.
    if kernel == MatmulKernel::Outer
        && !(shape.vec4_aligned() && shape.ldb >= shape.n.next_multiple_of(4))
    {
        return Err(Error::Input(format!(
            "the outer matmul kernel needs K, strides and offsets in multiples of 4, got {shape:?}"
        )));
    }
    let kernel = if shape.vec4_aligned() || kernel == MatmulKernel::Outer {
        kernel
    } else {
        MatmulKernel::Tiled
    };
    // The outer kernel's lanes go along the rows when N is narrower than one 8-lane group
    // of 16-column invocations (lavapipe's SIMD width; a warp on real GPUs is wider still):
    // with so few columns the lanes would idle. Measured faster so for attention's p v
    // (N = 64), and slower for wide products, where the column layout stays (the figures:
    // the book's Performance chapter, "Figures behind the code's choices").
    let row_lanes = kernel == MatmulKernel::Outer && shape.n < 8 * 16;
    let (shader, groups) = match kernel {
        // 16x4 invocations of 16 rows x 4 columns each: a 64 x 64 tile per workgroup
        MatmulKernel::Register => (
            "matmul_reg",
            [shape.n.div_ceil(64) as u32, shape.m.div_ceil(64) as u32, 1],
        ),
        MatmulKernel::Tiled => (
            "matmul_tiled",
            [shape.n.div_ceil(64) as u32, shape.m.div_ceil(64) as u32, 1],
        ),
        // 32x1 invocations of 12 rows x 16 columns: 12 rows x 512 columns per workgroup,
        // or 384 rows x 16 columns with the lanes along the rows
        MatmulKernel::Outer if row_lanes => (
            "matmul_outer",
            [shape.m.div_ceil(384) as u32, shape.n.div_ceil(16) as u32, 1],
        ),
        MatmulKernel::Outer => (
            "matmul_outer",
            [shape.n.div_ceil(512) as u32, shape.m.div_ceil(12) as u32, 1],
        ),
        MatmulKernel::Coop => unreachable!("taken by coop_step above"),
    };
    let mut key = PipelineKey::new(shader, storage, output).with("EPILOGUE", epilogue.code());
    if kernel == MatmulKernel::Outer {
        key = key.with("ROW_LANES", row_lanes as u32);
    }
    let pipeline = gpu.pipeline(&key)?;
    Ok(gpu.step(
        "matmul",
        pipeline,
        &[&params(gpu, &shape), a, b, bias, gamma, c, rows],
        groups,
    ))
}

/// The uniform block every matmul kernel reads (`matmul_common.wgsl`).
fn params(gpu: &Gpu, shape: &MatmulShape) -> wgpu::Buffer {
    gpu.uniform(
        "matmul params",
        &MatmulParams {
            m: shape.m as u32,
            n: shape.n as u32,
            k: shape.k as u32,
            c_row_offset: shape.c_row_offset as u32,
            lda: shape.lda as u32,
            ldb: shape.ldb as u32,
            ldc: shape.ldc as u32,
            a_off: shape.a_off as u32,
            b_off: shape.b_off as u32,
            c_off: shape.c_off as u32,
            alpha: shape.alpha,
            has_bias: shape.has_bias as u32,
        },
    )
}

/// The cooperative-matrix kernel (`matmul_coop.wgsl`) on tiles of `coop`: a workgroup of
/// the adapter's largest subgroup size per 2 x 2 tiles of C. The element types are the other
/// kernels' (f32 storage is read into f16 tiles, which is why tuning offers it for f16
/// storage only).
pub fn matmul_coop(
    gpu: &Gpu,
    op: MatmulOp,
    io: &MatmulIo,
    coop: crate::gpu::CoopShape,
) -> Result<Step> {
    matmul_coop_with(gpu, op, io, coop, CoopRun::default())
}

/// How a coop kernel runs (tests): workgroups of `subgroups` times the adapter's largest
/// subgroup size, as the driver of an adapter whose subgroups come smaller than its largest
/// makes them; `count_stores`: C receives how many accumulator tiles each workgroup
/// stored instead of the product (4 when each is stored by one subgroup).
#[derive(Clone, Copy, Debug)]
pub struct CoopRun {
    pub subgroups: u32,
    pub count_stores: bool,
}

impl Default for CoopRun {
    fn default() -> Self {
        CoopRun {
            subgroups: 1,
            count_stores: false,
        }
    }
}

/// `matmul_coop`, run as `run` says.
pub fn matmul_coop_with(
    gpu: &Gpu,
    op: MatmulOp,
    io: &MatmulIo,
    coop: crate::gpu::CoopShape,
    run: CoopRun,
) -> Result<Step> {
    if op.kernel != MatmulKernel::Coop || !gpu.coop_shapes().contains(&coop) {
        return Err(Error::Input(format!(
            "matmul_coop runs the coop kernel on a shape this adapter has ({}), got {:?} on {}",
            gpu.coop_shapes()
                .iter()
                .map(|c| c.describe())
                .collect::<Vec<_>>()
                .join(", "),
            op.kernel,
            coop.describe()
        )));
    }
    let MatmulOp {
        storage,
        output,
        epilogue,
        shape,
        ..
    } = op;
    coop_step(
        gpu,
        (storage, output, epilogue, &shape),
        io,
        gpu.no_row_limit(),
        (coop, run),
    )
}

fn coop_step(
    gpu: &Gpu,
    (storage, output, epilogue, shape): (Elem, Elem, Epilogue, &MatmulShape),
    io: &MatmulIo,
    rows: &wgpu::Buffer,
    (coop, run): (crate::gpu::CoopShape, CoopRun),
) -> Result<Step> {
    // the injected fault (tests): B read in the other layout, wrong products
    let b_kn = shape.b_k_by_n != gpu.coop_fault();
    let key = PipelineKey::new("matmul_coop", storage, output)
        .coop(coop)
        .with("EPILOGUE", epilogue.code())
        .with("B_KN", b_kn as u32)
        .with("WG", gpu.coop_invocations() * run.subgroups.max(1))
        .with("COUNT_STORES", run.count_stores as u32);
    let pipeline = gpu.pipeline(&key)?;
    // a workgroup's block of C: 2 x 2 tiles
    let block = 2 * coop.size as usize;
    let groups = [
        shape.n.div_ceil(block) as u32,
        shape.m.div_ceil(block) as u32,
        1,
    ];
    let MatmulIo {
        a,
        b,
        bias,
        gamma,
        c,
    } = *io;
    Ok(gpu.step(
        "matmul",
        pipeline,
        &[&params(gpu, shape), a, b, bias, gamma, c, rows],
        groups,
    ))
}
