//! The ROS 2 messages of a node's own plumbing, in CDR: rcl_interfaces' parameter
//! messages and service requests and replies, `Log` (`/rosout`), and rmw_dds_common's
//! `ParticipantEntitiesInfo` (`ros_discovery_info`), whose entity ids are 24 bytes on
//! Humble and 16 from Iron on (the one wire difference between the distributions).

use super::params::{Descriptor, Value};
use crate::data::cdr::{CdrReader, CdrWriter};
use crate::data::messages::write_time;
use crate::error::{Error, Result};

/// The distribution the node introduces itself as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Distro {
    Humble,
    Jazzy,
}

impl Distro {
    /// `--ros-distro`, else `ROS_DISTRO` (a sourced ROS sets it), else Jazzy. Iron, Kilted
    /// and Rolling share Jazzy's wire format.
    pub fn choose(flag: Option<&str>, env: Option<&str>) -> Result<Distro> {
        let (v, from) = match (flag, env.filter(|e| !e.is_empty())) {
            (Some(f), _) => (f, "--ros-distro"),
            (None, Some(e)) => (e, "ROS_DISTRO"),
            (None, None) => return Ok(Distro::Jazzy),
        };
        match v.to_ascii_lowercase().as_str() {
            "humble" => Ok(Distro::Humble),
            "iron" | "jazzy" | "kilted" | "rolling" => Ok(Distro::Jazzy),
            other => Err(Error::Config(format!(
                "{from}={other}: stepp speaks ROS 2 humble or jazzy (iron, kilted and rolling \
                 as jazzy)"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Distro::Humble => "humble",
            Distro::Jazzy => "jazzy",
        }
    }

    /// Bytes of an rmw entity id (`rmw_dds_common/msg/Gid`).
    pub fn gid_len(self) -> usize {
        match self {
            Distro::Humble => 24,
            Distro::Jazzy => 16,
        }
    }
}

pub const PARTICIPANT_ENTITIES_INFO: &str = "rmw_dds_common/msg/ParticipantEntitiesInfo";
pub const PARAMETER_EVENT: &str = "rcl_interfaces/msg/ParameterEvent";
pub const LOG: &str = "rcl_interfaces/msg/Log";

/// One node's entities (`NodeEntitiesInfo`), ids as DDS GUIDs (16 bytes).
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct NodeEntities {
    pub namespace: String,
    pub name: String,
    pub readers: Vec<[u8; 16]>,
    pub writers: Vec<[u8; 16]>,
}

fn gid(w: &mut CdrWriter, id: &[u8; 16], len: usize) {
    for i in 0..len {
        w.u8(id.get(i).copied().unwrap_or(0));
    }
}

/// `ParticipantEntitiesInfo` for a participant and its nodes, in `distro`'s format.
pub fn participant_entities_info(
    participant: &[u8; 16],
    nodes: &[NodeEntities],
    distro: Distro,
) -> Vec<u8> {
    let n = distro.gid_len();
    let mut w = CdrWriter::default();
    gid(&mut w, participant, n);
    w.u32(nodes.len() as u32);
    for node in nodes {
        w.string(&node.namespace).string(&node.name);
        for ids in [&node.readers, &node.writers] {
            w.u32(ids.len() as u32);
            for id in ids {
                gid(&mut w, id, n);
            }
        }
    }
    w.buf
}

/// Decode a `ParticipantEntitiesInfo` of `distro`'s format (ids cut to their first 16
/// bytes, which are the DDS GUID).
pub fn decode_participant_entities_info(
    data: &[u8],
    distro: Distro,
) -> Result<([u8; 16], Vec<NodeEntities>)> {
    let mut r = CdrReader::new(data, "ros_discovery_info")?;
    let n = distro.gid_len();
    let id = |r: &mut CdrReader| -> Result<[u8; 16]> {
        let mut g = [0u8; 16];
        for b in &mut g {
            *b = r.u8()?;
        }
        // Humble's 8 more bytes (zeros)
        for _ in 16..n {
            r.u8()?;
        }
        Ok(g)
    };
    let participant = id(&mut r)?;
    let k = r.seq_len(16)?;
    let mut nodes = vec![];
    for _ in 0..k {
        let (namespace, name) = (r.string()?, r.string()?);
        let mut lists = [vec![], vec![]];
        for l in &mut lists {
            let m = r.seq_len(n)?;
            for _ in 0..m {
                l.push(id(&mut r)?);
            }
        }
        let [readers, writers] = lists;
        nodes.push(NodeEntities {
            namespace,
            name,
            readers,
            writers,
        });
    }
    Ok((participant, nodes))
}

pub fn write_value(w: &mut CdrWriter, v: &Value) {
    w.u8(v.type_id());
    w.u8(v.as_bool().unwrap_or(false) as u8);
    w.i64(v.as_integer().unwrap_or(0));
    w.f64(match v {
        Value::Double(d) => *d,
        _ => 0.0,
    });
    w.string(v.as_str().unwrap_or(""));
    let empty: &[u8] = &[];
    w.bytes(match v {
        Value::ByteArray(b) => b,
        _ => empty,
    });
    match v {
        Value::BoolArray(b) => {
            w.u32(b.len() as u32);
            for &x in b {
                w.u8(x as u8);
            }
        }
        _ => {
            w.u32(0);
        }
    }
    match v {
        Value::IntegerArray(a) => {
            w.u32(a.len() as u32);
            for &x in a {
                w.i64(x);
            }
        }
        _ => {
            w.u32(0);
        }
    }
    match v {
        Value::DoubleArray(a) => w.f64_seq(a),
        _ => w.u32(0),
    };
    match v {
        Value::StringArray(a) => {
            w.u32(a.len() as u32);
            for s in a {
                w.string(s);
            }
        }
        _ => {
            w.u32(0);
        }
    }
}

pub fn read_value(r: &mut CdrReader) -> Result<Value> {
    let ty = r.u8()?;
    let b = r.u8()? != 0;
    let i = r.i64()?;
    let d = r.f64()?;
    let s = r.string()?;
    let bytes = r.bytes()?.to_vec();
    let n = r.seq_len(1)?;
    let bools = (0..n)
        .map(|_| r.u8().map(|x| x != 0))
        .collect::<Result<Vec<_>>>()?;
    let n = r.seq_len(8)?;
    let ints = (0..n).map(|_| r.i64()).collect::<Result<Vec<_>>>()?;
    let doubles = r.f64_seq()?;
    let n = r.seq_len(4)?;
    let strings = (0..n).map(|_| r.string()).collect::<Result<Vec<_>>>()?;
    Ok(match ty {
        0 => Value::NotSet,
        1 => Value::Bool(b),
        2 => Value::Integer(i),
        3 => Value::Double(d),
        4 => Value::String(s),
        5 => Value::ByteArray(bytes),
        6 => Value::BoolArray(bools),
        7 => Value::IntegerArray(ints),
        8 => Value::DoubleArray(doubles),
        9 => Value::StringArray(strings),
        t => return Err(r.error(&format!("parameter type {t} is not one of 0..9"))),
    })
}

pub fn write_parameter(w: &mut CdrWriter, name: &str, v: &Value) {
    w.string(name);
    write_value(w, v);
}

pub fn read_parameter(r: &mut CdrReader) -> Result<(String, Value)> {
    Ok((r.string()?, read_value(r)?))
}

pub fn write_descriptor(w: &mut CdrWriter, d: &Descriptor) {
    w.string(&d.name)
        .u8(d.ty)
        .string(&d.description)
        .string(&d.additional_constraints)
        .u8(d.read_only as u8)
        .u8(0); // dynamic_typing
    match d.float_range {
        Some((a, b, s)) => w.u32(1).f64(a).f64(b).f64(s),
        None => w.u32(0),
    };
    match d.integer_range {
        Some((a, b, s)) => w.u32(1).i64(a).i64(b).u64(s),
        None => w.u32(0),
    };
}

pub fn read_descriptor(r: &mut CdrReader) -> Result<Descriptor> {
    let name = r.string()?;
    let ty = r.u8()?;
    let (description, additional_constraints) = (r.string()?, r.string()?);
    let read_only = r.u8()? != 0;
    let _dynamic_typing = r.u8()?;
    let float_range = match r.seq_len(24)? {
        0 => None,
        _ => Some((r.f64()?, r.f64()?, r.f64()?)),
    };
    let integer_range = match r.seq_len(24)? {
        0 => None,
        _ => Some((r.i64()?, r.i64()?, r.u64()?)),
    };
    Ok(Descriptor {
        name,
        ty,
        description,
        additional_constraints,
        read_only,
        float_range,
        integer_range,
    })
}

/// `string[]`.
pub fn read_strings(r: &mut CdrReader) -> Result<Vec<String>> {
    let n = r.seq_len(4)?;
    (0..n).map(|_| r.string()).collect()
}

pub fn write_strings(w: &mut CdrWriter, v: &[String]) {
    w.u32(v.len() as u32);
    for s in v {
        w.string(s);
    }
}

/// `ParameterEvent`: `new` parameters (declared at the start) or `changed` ones.
pub fn parameter_event(
    stamp_ns: u64,
    node: &str,
    new: &[(&str, &Value)],
    changed: &[(&str, &Value)],
) -> Vec<u8> {
    let mut w = CdrWriter::default();
    write_time(&mut w, stamp_ns).string(node);
    for list in [new, changed] {
        w.u32(list.len() as u32);
        for (k, v) in list {
            write_parameter(&mut w, k, v);
        }
    }
    w.u32(0); // deleted
    w.buf
}

/// A decoded `ParameterEvent`: node, new and changed parameters.
pub type ParameterEvent = (String, Vec<(String, Value)>, Vec<(String, Value)>);

pub fn decode_parameter_event(data: &[u8]) -> Result<ParameterEvent> {
    let mut r = CdrReader::new(data, "parameter event")?;
    let (_s, _ns) = (r.i32()?, r.u32()?);
    let node = r.string()?;
    let mut lists = [vec![], vec![]];
    for l in &mut lists {
        let n = r.seq_len(8)?;
        for _ in 0..n {
            l.push(read_parameter(&mut r)?);
        }
    }
    let [new, changed] = lists;
    Ok((node, new, changed))
}

/// `rcl_interfaces/msg/Log`.
pub fn log_message(
    stamp_ns: u64,
    level: u8,
    name: &str,
    msg: &str,
    file: &str,
    function: &str,
    line: u32,
) -> Vec<u8> {
    let mut w = CdrWriter::default();
    write_time(&mut w, stamp_ns)
        .u8(level)
        .string(name)
        .string(msg)
        .string(file)
        .string(function)
        .u32(line);
    w.buf
}

/// A decoded `Log`: level, logger name, message.
pub fn decode_log(data: &[u8]) -> Result<(u8, String, String)> {
    let mut r = CdrReader::new(data, "rosout")?;
    let (_s, _ns) = (r.i32()?, r.u32()?);
    Ok((r.u8()?, r.string()?, r.string()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plumbing_messages_round_trip() {
        for v in [
            Value::NotSet,
            Value::Bool(true),
            Value::Integer(-3),
            Value::Double(0.25),
            Value::String("x".into()),
            Value::ByteArray(vec![1, 2]),
            Value::BoolArray(vec![true, false]),
            Value::IntegerArray(vec![1, 2]),
            Value::DoubleArray(vec![0.5]),
            Value::StringArray(vec!["a".into(), "bc".into()]),
        ] {
            let mut w = CdrWriter::default();
            write_parameter(&mut w, "p", &v);
            let mut r = CdrReader::new(&w.buf, "t").unwrap();
            assert_eq!(read_parameter(&mut r).unwrap(), ("p".to_string(), v));
        }
        let d = Descriptor {
            name: "threshold".into(),
            ty: 3,
            description: "d".into(),
            additional_constraints: "c".into(),
            read_only: false,
            float_range: Some((0.0, 1.0, 0.0)),
            integer_range: None,
        };
        let mut w = CdrWriter::default();
        write_descriptor(&mut w, &d);
        assert_eq!(
            read_descriptor(&mut CdrReader::new(&w.buf, "t").unwrap()).unwrap(),
            d
        );
        let node = NodeEntities {
            namespace: "/robot1".into(),
            name: "front_stepp".into(),
            readers: vec![[7; 16]],
            writers: vec![[8; 16], [9; 16]],
        };
        for (distro, len) in [(Distro::Humble, 24), (Distro::Jazzy, 16)] {
            let m = participant_entities_info(&[1; 16], std::slice::from_ref(&node), distro);
            assert_eq!(
                &m[4..4 + len],
                &{
                    let mut g = vec![1u8; 16];
                    g.resize(len, 0);
                    g
                }[..]
            );
            let (p, nodes) = decode_participant_entities_info(&m, distro).unwrap();
            assert_eq!((p, nodes), ([1; 16], vec![node.clone()]));
        }
        assert_eq!(Distro::choose(None, None).unwrap(), Distro::Jazzy);
        assert_eq!(
            Distro::choose(None, Some("humble")).unwrap(),
            Distro::Humble
        );
        assert_eq!(
            Distro::choose(Some("jazzy"), Some("humble")).unwrap(),
            Distro::Jazzy
        );
        assert!(
            Distro::choose(None, Some("foxy"))
                .unwrap_err()
                .to_string()
                .contains("ROS_DISTRO=foxy")
        );
    }
}
