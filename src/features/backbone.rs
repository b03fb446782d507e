//! The DINOv2 backbone on the GPU. Weights are uploaded once per precision; for each input
//! size a `Plan` holds every buffer and recorded dispatch (including the position
//! embeddings resized for that grid, computed once), so steady-state frames only write the
//! input, replay the plan and read the features: no new buffers, no new pipelines.
//!
//! A plan may carry a batch of images of one size: their token rows follow each other
//! through every row-wise layer (the LayerNorms and linear layers run once over all of
//! them, the weights read once), while what mixes tokens (attention) and what is per image
//! (patch embedding, the final norm) runs per image. Each image's features are those of
//! the image alone (tested, beside Meta's model and the CPU twin).

use std::sync::{Arc, Mutex};

use super::ops::{self, AttentionKernel, SplitScratch};
use super::vit::{LN_EPS, PATCH, VitConfig, VitWeights, check_input_size};
use crate::error::{Error, Result};
use crate::gpu::{Elem, Gpu, PlanCache, Precision, Step};
use crate::nn::Epilogue;
use crate::nn::matmul::{self, MatmulIo, MatmulKernel, MatmulOp, MatmulShape};

struct GpuLinear {
    weight: wgpu::Buffer,
    bias: wgpu::Buffer,
}

struct GpuBlock {
    norm1: (wgpu::Buffer, wgpu::Buffer),
    qkv: GpuLinear,
    proj: GpuLinear,
    ls1: wgpu::Buffer,
    norm2: (wgpu::Buffer, wgpu::Buffer),
    fc1: GpuLinear,
    fc2: GpuLinear,
    ls2: wgpu::Buffer,
}

/// The residual stream and the scratch buffers every block reuses.
struct Stream<'a> {
    x: &'a wgpu::Buffer,
    xn: &'a wgpu::Buffer,
    qkv: &'a wgpu::Buffer,
    att: &'a wgpu::Buffer,
    hidden: &'a wgpu::Buffer,
    tokens: usize,
    /// Images in the batch, and qkv rows per image (the tokens, padded to 4 for split
    /// attention, whose p v reads each image's padding rows as zeros).
    images: usize,
    qkv_rows: usize,
}

/// Every buffer and dispatch of one forward pass at one input size, over a batch of
/// `inputs.len()` images (one, but for frames due together).
pub struct Plan {
    pub height: usize,
    pub width: usize,
    pub grid_h: usize,
    pub grid_w: usize,
    /// Per image: (3, H, W) normalised f32 input.
    pub inputs: Vec<wgpu::Buffer>,
    /// Per image: (grid_h * grid_w, D) f32 patch features, row-major over the grid.
    pub features: Vec<wgpu::Buffer>,
    pub steps: Vec<Step>,
    /// Held from writing the input to reading the features (concurrent callers).
    pub busy: Mutex<()>,
    _keep: Vec<wgpu::Buffer>,
}

pub struct Backbone {
    pub gpu: Arc<Gpu>,
    pub config: VitConfig,
    pub precision: Precision,
    pub matmul: MatmulKernel,
    pub attention: AttentionKernel,
    cls: wgpu::Buffer,
    registers: wgpu::Buffer,
    pos_embed: wgpu::Buffer,
    patch: GpuLinear,
    blocks: Vec<GpuBlock>,
    norm: (wgpu::Buffer, wgpu::Buffer),
    dummy: wgpu::Buffer,
    /// By (height, width, images in the batch).
    plans: PlanCache<(usize, usize, usize), Plan>,
}

impl Backbone {
    pub fn new(gpu: Arc<Gpu>, weights: &VitWeights, precision: Precision) -> Result<Backbone> {
        Self::for_side(gpu, weights, precision, None)
    }

    /// A backbone with the kernels measured fastest for inputs of `side` (the engine's
    /// size; None: the default measurement's).
    pub fn for_side(
        gpu: Arc<Gpu>,
        weights: &VitWeights,
        precision: Precision,
        side: Option<usize>,
    ) -> Result<Backbone> {
        let precision = gpu.resolve_precision(precision);
        let (matmul, attention) = (
            MatmulKernel::for_adapter(&gpu, precision, side)?,
            AttentionKernel::for_adapter(&gpu, precision, side)?,
        );
        Self::with_kernels(gpu, weights, precision, matmul, attention)
    }

    /// A backbone with chosen kernels (tests and benches run every variant).
    pub fn with_kernels(
        gpu: Arc<Gpu>,
        weights: &VitWeights,
        precision: Precision,
        matmul: MatmulKernel,
        attention: AttentionKernel,
    ) -> Result<Backbone> {
        let s = precision.elem();
        let up = |label: &str, v: &[f32]| gpu.upload_elems(label, v, s);
        // Linear weights are (out, in); the kernels that read B as K x N get them transposed.
        let lin = |label: &str, l: &crate::nn::Linear| GpuLinear {
            weight: if matmul.b_is_k_by_n() {
                up(
                    label,
                    &matmul::transpose(&l.weight, l.out_features, l.in_features),
                )
            } else {
                up(label, &l.weight)
            },
            bias: up(label, &l.bias),
        };
        let blocks = weights
            .blocks
            .iter()
            .map(|b| GpuBlock {
                norm1: (up("norm1", &b.norm1.weight), up("norm1", &b.norm1.bias)),
                qkv: lin("qkv", &b.qkv),
                proj: lin("proj", &b.proj),
                ls1: up("ls1", &b.ls1),
                norm2: (up("norm2", &b.norm2.weight), up("norm2", &b.norm2.bias)),
                fc1: lin("fc1", &b.fc1),
                fc2: lin("fc2", &b.fc2),
                ls2: up("ls2", &b.ls2),
            })
            .collect();
        let backbone = Backbone {
            config: weights.config.clone(),
            precision,
            matmul,
            attention,
            cls: gpu.upload("cls_token", &weights.cls_token),
            registers: gpu.upload("register_tokens", &weights.register_tokens),
            pos_embed: gpu.upload("pos_embed", &weights.pos_embed),
            patch: lin("patch_embed", &weights.patch_embed),
            blocks,
            norm: (
                up("norm", &weights.norm.weight),
                up("norm", &weights.norm.bias),
            ),
            dummy: gpu.upload_elems("unused", &[0.0, 0.0], s),
            plans: PlanCache::new(crate::gpu::plans::PLANS_KEPT),
            gpu,
        };
        backbone.gpu.check("uploading the backbone weights")?;
        Ok(backbone)
    }

    /// The plan for an input size, built on first use.
    pub fn plan(&self, h: usize, w: usize) -> Result<Arc<Plan>> {
        self.plan_batch(h, w, 1)
    }

    /// The plan for `images` inputs of one size run as one batch, built on first use.
    pub fn plan_batch(&self, h: usize, w: usize, images: usize) -> Result<Arc<Plan>> {
        check_input_size(h, w)?;
        if images == 0 {
            return Err(Error::Input(
                "a backbone batch needs at least one image".into(),
            ));
        }
        self.plans
            .get_or_build(&(h, w, images), || self.build_plan(h, w, images))
    }

    fn build_plan(&self, h: usize, w: usize, images: usize) -> Result<Plan> {
        let gpu = &*self.gpu;
        let cfg = &self.config;
        let s = self.precision.elem();
        let d = cfg.embed_dim;
        let (gh, gw) = (h / PATCH, w / PATCH);
        let n = gh * gw;
        let t = cfg.tokens(h, w);
        let hid = cfg.mlp_hidden;
        let k_patch = 3 * PATCH * PATCH;
        let binding_limit = gpu.limits.max_storage_buffer_binding_size;
        let largest = (images * t * hid) as u64 * s.bytes();
        if largest > binding_limit {
            return Err(Error::Input(format!(
                "{images} input(s) of {h}x{w} need a {largest}-byte MLP buffer; adapter '{}' binds at most {binding_limit}",
                gpu.info.name
            )));
        }
        let inputs: Vec<wgpu::Buffer> = (0..images)
            .map(|_| gpu.storage_buffer("input image", (3 * h * w) as u64 * 4))
            .collect();
        let features: Vec<wgpu::Buffer> = (0..images)
            .map(|_| gpu.storage_buffer("patch features", (n * d) as u64 * 4))
            .collect();
        // (one image's columns at a time: the patch embedding runs image by image)
        let cols = gpu.storage_buffer("patch columns", (n * k_patch) as u64 * s.bytes());
        let x = gpu.storage_buffer("residual stream", (images * t * d) as u64 * 4);
        let xn = gpu.storage_buffer("normed", (images * t * d) as u64 * s.bytes());
        // Split attention reads each image's qkv rows padded to 4, the padding left zero
        // (its p v reads v over them); flash attention reads them as they follow each other.
        let split_attention = self.attention.split_matmul(self.matmul).is_some()
            && SplitScratch::score_bytes(t) <= binding_limit;
        let qkv_rows = if split_attention {
            SplitScratch::qkv_rows(t)
        } else {
            t
        };
        let qkv = gpu.storage_buffer(
            "qkv",
            (images * SplitScratch::qkv_rows(t) * 3 * d) as u64 * s.bytes(),
        );
        let att = gpu.storage_buffer("attention", (images * t * d) as u64 * s.bytes());
        let hidden = gpu.storage_buffer("mlp hidden", (images * t * hid) as u64 * s.bytes());

        // Position embeddings for this grid: resized once here, kept with the plan.
        let m = cfg.pos_grid;
        let pos = if gh == m && gw == m {
            None // Meta's model uses its embeddings untouched at the training grid
        } else {
            let pos = gpu.storage_buffer("resized pos embed", ((1 + n) * d) as u64 * 4);
            let step = ops::resize_pos_embed(gpu, d, m, gh, gw, &self.pos_embed, &pos)?;
            gpu.run("resizing position embeddings", &[step])?;
            Some(pos)
        };
        let pos_ref = pos.as_ref().unwrap_or(&self.pos_embed);

        let prefix = 1 + cfg.registers;
        // Split attention needs one head's T x T scores in one binding; else flash.
        let split = split_attention.then(|| SplitScratch::new(gpu, s, t));
        let mut steps = vec![];
        for (i, input) in inputs.iter().enumerate() {
            // image i's patch rows go after its class and register tokens
            let patch = MatmulShape::new(n, d, k_patch).row_offset(i * t + prefix);
            steps.push(ops::patch_columns(gpu, s, h, w, input, &cols)?);
            steps.push(self.linear(
                (Epilogue::Bias, Elem::F32),
                patch,
                (&cols, &x),
                &self.patch,
                None,
                "patch matmul",
            )?);
        }
        steps.push(ops::embed_tokens_images(
            gpu,
            (t, d, cfg.registers),
            images,
            (&self.cls, &self.registers, pos_ref),
            &x,
        )?);
        let stream = Stream {
            x: &x,
            xn: &xn,
            qkv: &qkv,
            att: &att,
            hidden: &hidden,
            tokens: t,
            images,
            qkv_rows,
        };
        for b in &self.blocks {
            steps.extend(self.block_steps(b, &stream, split.as_ref())?);
        }
        // Final norm straight into f32 features, skipping the class and register tokens.
        for (i, f) in features.iter().enumerate() {
            steps.push(ops::layernorm(
                gpu,
                ops::LayerNormOp {
                    storage: s,
                    output: Elem::F32,
                    rows: n,
                    dim: d,
                    in_row_offset: i * t + prefix,
                    eps: LN_EPS,
                },
                &x,
                (&self.norm.0, &self.norm.1),
                f,
            )?);
        }
        let mut keep = vec![cols, x, xn, qkv, att, hidden];
        keep.extend(pos);
        keep.extend(
            split
                .into_iter()
                .flat_map(|sc| [sc.scores, sc.probs, sc.head_t]),
        );
        gpu.check("building the backbone plan")?;
        Ok(Plan {
            height: h,
            width: w,
            grid_h: gh,
            grid_w: gw,
            inputs,
            features,
            steps,
            busy: Mutex::new(()),
            _keep: keep,
        })
    }

    /// One pre-norm transformer block: x += ls1 * proj(attention(norm1(x))), then
    /// x += ls2 * fc2(gelu(fc1(norm2(x)))), LayerScale and the residual fused in the epilogues.
    fn block_steps(
        &self,
        b: &GpuBlock,
        st: &Stream,
        split: Option<&SplitScratch>,
    ) -> Result<Vec<Step>> {
        let gpu = &*self.gpu;
        let s = self.precision.elem();
        let (t, d, hid) = (st.tokens, self.config.embed_dim, self.config.mlp_hidden);
        // the row-wise layers run over every image's rows at once
        let rows = st.images * t;
        let norm = |(w, bias): &(wgpu::Buffer, wgpu::Buffer)| {
            let op = ops::LayerNormOp {
                storage: s,
                output: s,
                rows,
                dim: d,
                in_row_offset: 0,
                eps: LN_EPS,
            };
            ops::layernorm(gpu, op, st.x, (w, bias), st.xn)
        };
        let mut steps = vec![norm(&b.norm1)?];
        // qkv: one product over every row where the images' rows follow each other in
        // qkv, else one per image into its padded rows
        let qkv_products = if st.qkv_rows == t {
            vec![MatmulShape::new(rows, 3 * d, d)]
        } else {
            (0..st.images)
                .map(|i| MatmulShape {
                    a_off: i * t * d,
                    ..MatmulShape::new(t, 3 * d, d).row_offset(i * st.qkv_rows)
                })
                .collect()
        };
        for shape in qkv_products {
            steps.push(self.linear(
                (Epilogue::Bias, s),
                shape,
                (st.xn, st.qkv),
                &b.qkv,
                None,
                "qkv",
            )?);
        }
        match split {
            Some(scratch) => {
                for image in 0..st.images {
                    steps.extend(ops::attention_split_image(
                        gpu,
                        (
                            self.attention
                                .split_matmul(self.matmul)
                                .unwrap_or(self.matmul),
                            ops::fixed_subgroup(gpu),
                        ),
                        s,
                        (t, d),
                        image,
                        (st.qkv, st.att),
                        scratch,
                    )?)
                }
            }
            None => steps.push(ops::attention_images(
                gpu,
                s,
                (t, d),
                st.images,
                st.qkv,
                st.att,
            )?),
        }
        let (td, thd, tdh) = (
            MatmulShape::new(rows, d, d),
            MatmulShape::new(rows, hid, d),
            MatmulShape::new(rows, d, hid),
        );
        steps.extend([
            self.linear(
                (Epilogue::Residual, Elem::F32),
                td,
                (st.att, st.x),
                &b.proj,
                Some(&b.ls1),
                "proj",
            )?,
            norm(&b.norm2)?,
            self.linear(
                (Epilogue::BiasGelu, s),
                thd,
                (st.xn, st.hidden),
                &b.fc1,
                None,
                "fc1 + gelu",
            )?,
            self.linear(
                (Epilogue::Residual, Elem::F32),
                tdh,
                (st.hidden, st.x),
                &b.fc2,
                Some(&b.ls2),
                "fc2",
            )?,
        ]);
        Ok(steps)
    }

    /// c = epilogue(a . W^T + bias) for one of the model's linear layers, labelled for
    /// the profile; `gamma` scales the residual epilogue (LayerScale).
    fn linear(
        &self,
        (epilogue, output): (Epilogue, Elem),
        shape: MatmulShape,
        (a, c): (&wgpu::Buffer, &wgpu::Buffer),
        layer: &GpuLinear,
        gamma: Option<&wgpu::Buffer>,
        label: &'static str,
    ) -> Result<Step> {
        // the weight's layout is the kernel's (uploaded transposed for K x N readers)
        let shape = shape.dense_b_for(self.matmul);
        let op = MatmulOp {
            kernel: self.matmul,
            storage: self.precision.elem(),
            output,
            epilogue,
            shape,
        };
        let io = MatmulIo {
            a,
            b: &layer.weight,
            bias: &layer.bias,
            gamma: gamma.unwrap_or(&self.dummy),
            c,
        };
        let mut step = matmul::matmul(&self.gpu, op, &io)?;
        step.label = label;
        Ok(step)
    }

    /// Write a normalised (3, h, w) image into the plan's input buffer (its first image's).
    pub fn write_input(&self, plan: &Plan, image: &[f32]) -> Result<()> {
        self.write_input_at(plan, 0, image)
    }

    /// Write a normalised (3, h, w) image as image `index` of the plan's batch.
    pub fn write_input_at(&self, plan: &Plan, index: usize, image: &[f32]) -> Result<()> {
        if image.len() != 3 * plan.height * plan.width {
            return Err(Error::Input(format!(
                "backbone input has {} values, expected 3x{}x{} = {}",
                image.len(),
                plan.height,
                plan.width,
                3 * plan.height * plan.width
            )));
        }
        if let Some(i) = image.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "backbone input holds a non-finite value at index {i}"
            )));
        }
        let input = plan.inputs.get(index).ok_or_else(|| {
            Error::Input(format!(
                "image {index} of a backbone batch of {}",
                plan.inputs.len()
            ))
        })?;
        self.gpu
            .queue
            .write_buffer(input, 0, bytemuck::cast_slice(image));
        Ok(())
    }

    /// (grid_h * grid_w, D) features of a normalised (3, h, w) image, read back to the host.
    pub fn features(&self, image: &[f32], h: usize, w: usize) -> Result<Vec<f32>> {
        Ok(self.features_batch(&[image], h, w)?.remove(0))
    }

    /// The features of each of several normalised (3, h, w) images, run as one batch.
    pub fn features_batch(&self, images: &[&[f32]], h: usize, w: usize) -> Result<Vec<Vec<f32>>> {
        let plan = self.plan_batch(h, w, images.len())?;
        let _held = crate::gpu::hold(&plan.busy);
        for (i, image) in images.iter().enumerate() {
            self.write_input_at(&plan, i, image)?;
        }
        self.gpu.run("backbone forward", &plan.steps)?;
        plan.features
            .iter()
            .map(|f| {
                self.gpu.read::<f32>(
                    f,
                    (plan.grid_h * plan.grid_w * self.config.embed_dim) as u64 * 4,
                )
            })
            .collect()
    }

    /// Per-kernel GPU times of one forward (None without timestamp queries).
    pub fn profile(
        &self,
        image: &[f32],
        h: usize,
        w: usize,
    ) -> Result<Option<Vec<(&'static str, f64)>>> {
        let plan = self.plan(h, w)?;
        let _held = crate::gpu::hold(&plan.busy);
        self.write_input(&plan, image)?;
        self.gpu.run_timed("backbone forward", &plan.steps)
    }
}
