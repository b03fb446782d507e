//! Just enough protobuf to write an ONNX model: varints, length-delimited fields, and the
//! handful of ONNX messages (onnx.proto3 field numbers) a vision transformer needs.

/// One protobuf message under construction.
#[derive(Default, Clone)]
pub struct Msg(pub Vec<u8>);

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

impl Msg {
    fn key(&mut self, field: u32, wire: u8) {
        varint(&mut self.0, ((field as u64) << 3) | wire as u64);
    }
    pub fn int(&mut self, field: u32, v: i64) -> &mut Self {
        self.key(field, 0);
        varint(&mut self.0, v as u64);
        self
    }
    pub fn float(&mut self, field: u32, v: f32) -> &mut Self {
        self.key(field, 5);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn bytes(&mut self, field: u32, b: &[u8]) -> &mut Self {
        self.key(field, 2);
        varint(&mut self.0, b.len() as u64);
        self.0.extend_from_slice(b);
        self
    }
    pub fn str(&mut self, field: u32, s: &str) -> &mut Self {
        self.bytes(field, s.as_bytes())
    }
    pub fn msg(&mut self, field: u32, m: &Msg) -> &mut Self {
        self.bytes(field, &m.0)
    }
}

pub const FLOAT: i64 = 1;
pub const INT64: i64 = 7;
pub const FLOAT16: i64 = 10;

/// TensorProto with raw little-endian data.
pub fn tensor(name: &str, dims: &[i64], data_type: i64, raw: &[u8]) -> Msg {
    let mut t = Msg::default();
    for &d in dims {
        t.int(1, d);
    }
    t.int(2, data_type);
    t.str(8, name);
    t.bytes(9, raw);
    t
}

/// ValueInfoProto of a tensor with a fixed shape.
pub fn value_info(name: &str, elem: i64, dims: &[i64]) -> Msg {
    let mut shape = Msg::default();
    for &d in dims {
        let mut dim = Msg::default();
        dim.int(1, d);
        shape.msg(1, &dim);
    }
    let mut tensor_type = Msg::default();
    tensor_type.int(1, elem).msg(2, &shape);
    let mut ty = Msg::default();
    ty.msg(1, &tensor_type);
    let mut v = Msg::default();
    v.str(1, name).msg(2, &ty);
    v
}

pub enum Attr<'a> {
    Int(&'a str, i64),
    Float(&'a str, f32),
    Ints(&'a str, &'a [i64]),
}

fn attribute(a: &Attr) -> Msg {
    let mut m = Msg::default();
    match a {
        Attr::Int(n, v) => {
            m.str(1, n).int(3, *v).int(20, 2);
        }
        Attr::Float(n, v) => {
            m.str(1, n).float(2, *v).int(20, 1);
        }
        Attr::Ints(n, vs) => {
            m.str(1, n);
            for v in vs.iter() {
                m.int(8, *v);
            }
            m.int(20, 7);
        }
    }
    m
}

pub fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str], attrs: &[Attr]) -> Msg {
    let mut n = Msg::default();
    for i in inputs {
        n.str(1, i);
    }
    for o in outputs {
        n.str(2, o);
    }
    n.str(3, name).str(4, op);
    for a in attrs {
        n.msg(5, &attribute(a));
    }
    n
}
