//! `stepp export-onnx`: the backbone as an ONNX graph (opset 17) with the position
//! embeddings resized for the input size baked in, exactly as the engine computes them.
//! Input `image` (1, 3, H, W) normalised float32; output `features` (1, D, H/14, W/14).
//! A batch of B images (frames due together) is the same graph with B in place of 1.

use std::path::Path;

use super::proto::{self, Attr, Msg, node, tensor, value_info};
use crate::error::Result;
use crate::features::cpu::resize_pos_embed;
use crate::features::vit::{HEAD_DIM, LN_EPS, PATCH, VitWeights, check_input_size};
use crate::gpu::Precision;

struct Graph {
    nodes: Vec<Msg>,
    inits: Vec<Msg>,
    /// f16: initializers stored as float16 and widened by a Cast before use.
    half: bool,
    count: usize,
}

impl Graph {
    fn name(&mut self, base: &str) -> String {
        self.count += 1;
        format!("{base}_{}", self.count)
    }
    fn op(&mut self, op: &str, inputs: &[&str], attrs: &[Attr]) -> String {
        let out = self.name(op);
        self.nodes.push(node(op, &out, inputs, &[&out], attrs));
        out
    }
    fn float(&mut self, base: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.name(base);
        let dims: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
        if self.half {
            let raw: Vec<u8> = data
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                .collect();
            self.inits.push(tensor(&name, &dims, proto::FLOAT16, &raw));
            self.op("Cast", &[&name], &[Attr::Int("to", proto::FLOAT)])
        } else {
            self.inits.push(tensor(
                &name,
                &dims,
                proto::FLOAT,
                bytemuck::cast_slice(data),
            ));
            name
        }
    }
    fn ints(&mut self, base: &str, v: &[i64]) -> String {
        let name = self.name(base);
        let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.inits
            .push(tensor(&name, &[v.len() as i64], proto::INT64, &raw));
        name
    }
    fn scalar_index(&mut self, i: i64) -> String {
        let name = self.name("index");
        self.inits
            .push(tensor(&name, &[], proto::INT64, &i.to_le_bytes()));
        name
    }
    fn scalar(&mut self, v: f32) -> String {
        let name = self.name("scalar");
        self.inits
            .push(tensor(&name, &[], proto::FLOAT, &v.to_le_bytes()));
        name
    }
    /// x . W^T + b for a PyTorch (out, in) weight.
    fn linear(&mut self, x: &str, w: &[f32], b: &[f32], out: usize, inp: usize) -> String {
        let mut t = vec![0.0f32; w.len()];
        for o in 0..out {
            for i in 0..inp {
                t[i * out + o] = w[o * inp + i];
            }
        }
        let wt = self.float("weight", &[inp, out], &t);
        let bias = self.float("bias", &[out], b);
        let mm = self.op("MatMul", &[x, &wt], &[]);
        self.op("Add", &[&mm, &bias], &[])
    }
    fn layernorm(&mut self, x: &str, w: &[f32], b: &[f32]) -> String {
        let (gw, gb) = (
            self.float("ln_weight", &[w.len()], w),
            self.float("ln_bias", &[b.len()], b),
        );
        self.op(
            "LayerNormalization",
            &[x, &gw, &gb],
            &[Attr::Int("axis", -1), Attr::Float("epsilon", LN_EPS)],
        )
    }
}

/// The ONNX model bytes for an input of h x w pixels.
/// The constants every block's nodes share (initializers made once).
struct BlockConstants {
    scale: String,
    half: String,
    one: String,
    sqrt2: String,
    qkv_shape: String,
    out_shape: String,
    index: [String; 3],
}

impl BlockConstants {
    fn new(g: &mut Graph, (b, t): (usize, usize), heads: usize, d: usize) -> BlockConstants {
        let b = b as i64;
        BlockConstants {
            scale: g.scalar(1.0 / (HEAD_DIM as f32).sqrt()),
            half: g.scalar(0.5),
            one: g.scalar(1.0),
            sqrt2: g.scalar(std::f32::consts::SQRT_2),
            qkv_shape: g.ints("shape", &[b, t as i64, 3, heads as i64, HEAD_DIM as i64]),
            out_shape: g.ints("shape", &[b, t as i64, d as i64]),
            index: [g.scalar_index(0), g.scalar_index(1), g.scalar_index(2)],
        }
    }
}

impl Graph {
    /// One pre-norm block: x + ls1 * proj(attention(norm1(x))), then the MLP likewise.
    fn block(
        &mut self,
        x: &str,
        b: &crate::features::vit::Block,
        k: &BlockConstants,
        (d, hidden): (usize, usize),
    ) -> String {
        let g = self;
        let xn = g.layernorm(x, &b.norm1.weight, &b.norm1.bias);
        let qkv = g.linear(&xn, &b.qkv.weight, &b.qkv.bias, 3 * d, d);
        let qkv = g.op("Reshape", &[&qkv, &k.qkv_shape], &[]);
        let qkv = g.op(
            "Transpose",
            &[&qkv],
            &[Attr::Ints("perm", &[2, 0, 3, 1, 4])],
        );
        let [q, kk, v] = k
            .index
            .each_ref()
            .map(|i| g.op("Gather", &[&qkv, i], &[Attr::Int("axis", 0)]));
        let kt = g.op("Transpose", &[&kk], &[Attr::Ints("perm", &[0, 1, 3, 2])]);
        let s = g.op("MatMul", &[&q, &kt], &[]);
        let s = g.op("Mul", &[&s, &k.scale], &[]);
        let p = g.op("Softmax", &[&s], &[Attr::Int("axis", -1)]);
        let o = g.op("MatMul", &[&p, &v], &[]);
        let o = g.op("Transpose", &[&o], &[Attr::Ints("perm", &[0, 2, 1, 3])]);
        let o = g.op("Reshape", &[&o, &k.out_shape], &[]);
        let o = g.linear(&o, &b.proj.weight, &b.proj.bias, d, d);
        let ls1 = g.float("ls1", &[d], &b.ls1);
        let o = g.op("Mul", &[&o, &ls1], &[]);
        let x = g.op("Add", &[x, &o], &[]);
        let xn = g.layernorm(&x, &b.norm2.weight, &b.norm2.bias);
        let hdn = g.linear(&xn, &b.fc1.weight, &b.fc1.bias, hidden, d);
        // exact GELU: 0.5 x (1 + erf(x / sqrt 2))
        let e = g.op("Div", &[&hdn, &k.sqrt2], &[]);
        let e = g.op("Erf", &[&e], &[]);
        let e = g.op("Add", &[&e, &k.one], &[]);
        let hh = g.op("Mul", &[&hdn, &k.half], &[]);
        let gelu = g.op("Mul", &[&hh, &e], &[]);
        let f = g.linear(&gelu, &b.fc2.weight, &b.fc2.bias, d, hidden);
        let ls2 = g.float("ls2", &[d], &b.ls2);
        let f = g.op("Mul", &[&f, &ls2], &[]);
        g.op("Add", &[&x, &f], &[])
    }
}

pub fn backbone_model(
    wts: &VitWeights,
    h: usize,
    w: usize,
    precision: Precision,
) -> Result<Vec<u8>> {
    backbone_model_batch(wts, (h, w), precision, 1)
}

/// The ONNX model bytes for a batch of `batch` inputs of h x w pixels.
pub fn backbone_model_batch(
    wts: &VitWeights,
    (h, w): (usize, usize),
    precision: Precision,
    batch: usize,
) -> Result<Vec<u8>> {
    check_input_size(h, w)?;
    let bt = batch as i64;
    let c = &wts.config;
    let (d, r) = (c.embed_dim, c.registers);
    let (gh, gw) = (h / PATCH, w / PATCH);
    let n = gh * gw;
    let t = 1 + r + n;
    let heads = c.heads;
    let mut g = Graph {
        nodes: vec![],
        inits: vec![],
        half: precision == Precision::F16,
        count: 0,
    };

    // Patch embedding: the 14x14 stride-14 convolution, then tokens [class, registers, patches].
    let conv_w = g.float(
        "patch_weight",
        &[d, 3, PATCH, PATCH],
        &wts.patch_embed.weight,
    );
    let conv_b = g.float("patch_bias", &[d], &wts.patch_embed.bias);
    let conv = g.op(
        "Conv",
        &["image", &conv_w, &conv_b],
        &[
            Attr::Ints("kernel_shape", &[PATCH as i64, PATCH as i64]),
            Attr::Ints("strides", &[PATCH as i64, PATCH as i64]),
        ],
    );
    let shape = g.ints("shape", &[bt, d as i64, n as i64]);
    let flat = g.op("Reshape", &[&conv, &shape], &[]);
    let patches = g.op("Transpose", &[&flat], &[Attr::Ints("perm", &[0, 2, 1])]);
    let pos = resize_pos_embed(&wts.pos_embed, c.pos_grid, d, gh, gw);
    let pos_patches = g.float("pos_embed", &[1, n, d], &pos[d..]);
    let patches = g.op("Add", &[&patches, &pos_patches], &[]);
    let cls: Vec<f32> = wts
        .cls_token
        .iter()
        .zip(&pos[..d])
        .map(|(a, b)| a + b)
        .collect();
    let mut cls = g.float("cls_token", &[1, 1, d], &cls);
    // (one class token and one set of registers, repeated for every image of a batch)
    let per_image = |g: &mut Graph, x: String, rows: usize| {
        if batch == 1 {
            return x;
        }
        let shape = g.ints("shape", &[bt, rows as i64, d as i64]);
        g.op("Expand", &[&x, &shape], &[])
    };
    cls = per_image(&mut g, cls, 1);
    let mut parts = vec![cls];
    if r > 0 {
        let reg = g.float("register_tokens", &[1, r, d], &wts.register_tokens);
        parts.push(per_image(&mut g, reg, r));
    }
    parts.push(patches);
    let refs: Vec<&str> = parts.iter().map(|s| s.as_str()).collect();
    let mut x = g.op("Concat", &refs, &[Attr::Int("axis", 1)]);

    let k = BlockConstants::new(&mut g, (batch, t), heads, d);
    for b in &wts.blocks {
        x = g.block(&x, b, &k, (d, c.mlp_hidden));
    }
    let xn = g.layernorm(&x, &wts.norm.weight, &wts.norm.bias);
    let (starts, ends, axes) = (
        g.ints("starts", &[1 + r as i64]),
        g.ints("ends", &[t as i64]),
        g.ints("axes", &[1]),
    );
    let p = g.op("Slice", &[&xn, &starts, &ends, &axes], &[]);
    let p = g.op("Transpose", &[&p], &[Attr::Ints("perm", &[0, 2, 1])]);
    let fshape = g.ints("shape", &[bt, d as i64, gh as i64, gw as i64]);
    let last = g.nodes.len();
    g.nodes.push(node(
        "Reshape",
        "features",
        &[&p, &fshape],
        &["features"],
        &[],
    ));
    debug_assert_eq!(g.nodes.len(), last + 1);

    let mut graph = Msg::default();
    for nd in &g.nodes {
        graph.msg(1, nd);
    }
    graph.str(2, "dinov2_backbone");
    for i in &g.inits {
        graph.msg(5, i);
    }
    graph.msg(
        11,
        &value_info("image", proto::FLOAT, &[bt, 3, h as i64, w as i64]),
    );
    graph.msg(
        12,
        &value_info(
            "features",
            proto::FLOAT,
            &[bt, d as i64, gh as i64, gw as i64],
        ),
    );
    let mut opset = Msg::default();
    opset.str(1, "").int(2, 17);
    let mut model = Msg::default();
    model
        .int(1, 8)
        .str(2, "stepp")
        .str(3, env!("CARGO_PKG_VERSION"))
        .msg(8, &opset)
        .msg(7, &graph);
    Ok(model.0)
}

pub fn write(
    path: &Path,
    wts: &VitWeights,
    h: usize,
    w: usize,
    precision: Precision,
) -> Result<()> {
    crate::io::write_atomic(path, &backbone_model(wts, h, w, precision)?)
}
