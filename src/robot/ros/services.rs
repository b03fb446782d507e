//! The rcl_interfaces parameter services `ros2 param list/get/set/describe` call, served
//! over raw DDS for the two ROS 2 request mappings that share one topic:
//!
//! - rmw_fastrtps (the default RMW; DDS-RPC's enhanced mapping): the request is the plain
//!   message, and its RTPS related-sample-identity carries the client's reply reader; the
//!   reply names the request (that reader and the request's sequence number) in its own
//!   related-sample-identity, as rmw_fastrtps's `__rmw_take_request`/`__rmw_send_response`
//!   do.
//! - rmw_cyclonedds: a 16-byte header (the client's id and a sequence number) in front of
//!   the message, echoed in front of the reply.
//!
//! They are told apart per request: every rmw_fastrtps request (Galactic on) carries a
//! related-sample-identity, rmw_cyclonedds never sends one. Connext's basic mapping (a
//! header with an instance name) is not served.

use std::collections::{HashSet, VecDeque};
use std::time::{Duration, Instant};

use ros2_client::dds::rustdds;
use rustdds::{GUID, SampleIdentity, SequenceNumber};

use super::interfaces::{
    read_parameter, read_strings, write_descriptor, write_strings, write_value,
};
use super::params::{Parameters, Value};
use crate::data::cdr::{CdrReader, CdrWriter};
use crate::error::Result;
use crate::robot::network::{
    Network, Qos, RawReader, RawWriter, publish, publish_related, take_all, track_matches,
};

/// The services, by their names under the node (`~/get_parameters`) and types.
pub const SERVICES: [(&str, &str); 6] = [
    ("describe_parameters", "DescribeParameters"),
    ("get_parameters", "GetParameters"),
    ("get_parameter_types", "GetParameterTypes"),
    ("list_parameters", "ListParameters"),
    ("set_parameters", "SetParameters"),
    ("set_parameters_atomically", "SetParametersAtomically"),
];

/// Which mapping a request came in, and so how its reply is addressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mapping {
    /// rmw_fastrtps: the reply's related-sample-identity.
    Enhanced(SampleIdentity),
    /// rmw_cyclonedds: the header echoed in front of the reply.
    Cyclone([u8; 16]),
}

/// A request's message (its own CDR, encapsulation header first) and how to answer it.
pub struct Request {
    pub mapping: Mapping,
    pub payload: Vec<u8>,
}

/// Tell a taken request's mapping and strip the Cyclone header. None: too short to be
/// either (counted by the caller).
pub fn classify(
    data: &[u8],
    writer: GUID,
    sequence: i64,
    related: Option<SampleIdentity>,
) -> Option<Request> {
    if let Some(rsi) = related {
        // rmw_fastrtps: reply to the reader named in the request (its writer when none)
        let reader = if rsi.writer_guid == GUID::GUID_UNKNOWN {
            writer
        } else {
            rsi.writer_guid
        };
        return Some(Request {
            mapping: Mapping::Enhanced(SampleIdentity {
                writer_guid: reader,
                sequence_number: SequenceNumber::from(sequence),
            }),
            payload: data.to_vec(),
        });
    }
    if data.len() < 20 {
        return None;
    }
    let header: [u8; 16] = data[4..20].try_into().unwrap();
    let mut payload = data[..4].to_vec();
    payload.extend_from_slice(&data[20..]);
    Some(Request {
        mapping: Mapping::Cyclone(header),
        payload,
    })
}

/// One service: its request reader and reply writer, and replies waiting for their
/// client's reader to be matched (rmw_fastrtps names it; a reply sent before discovery
/// matched it would be lost, so it waits, as rmw_fastrtps's server does).
struct Service {
    kind: &'static str,
    request_topic: String,
    reader: RawReader,
    writer: RawWriter,
    /// The client reply readers the reply writer is matched with.
    matched: HashSet<GUID>,
    waiting: VecDeque<(Instant, SampleIdentity, Vec<u8>)>,
}

/// How long a reply waits for its client's reader to be matched.
const MATCH_WAIT: Duration = Duration::from_secs(3);

/// What a served set changed (for `/parameter_events`).
pub type Changed = Vec<(String, Value)>;

pub struct ParameterServices {
    services: Vec<Service>,
    /// Requests answered, by mapping (enhanced, cyclone), and refused as undecodable.
    pub served: [usize; 2],
    pub bad: usize,
}

impl ParameterServices {
    pub fn open(net: &Network) -> Result<ParameterServices> {
        let mut services = vec![];
        for (name, kind) in SERVICES {
            let resolved = net.resolve(&format!("~/{name}"))?;
            let ty = |half: &str| format!("rcl_interfaces::srv::dds_::{kind}_{half}_");
            let request_topic = format!("rq{resolved}Request");
            services.push(Service {
                kind,
                reader: net.dds_reader(&request_topic, &ty("Request"), Qos::Reliable(10))?,
                writer: net.dds_writer(
                    &format!("rr{resolved}Reply"),
                    &ty("Response"),
                    Qos::Reliable(10),
                )?,
                request_topic,
                matched: HashSet::new(),
                waiting: VecDeque::new(),
            });
        }
        Ok(ParameterServices {
            services,
            served: [0, 0],
            bad: 0,
        })
    }

    /// Answer every waiting request; returns the parameters sets changed.
    pub fn spin(&mut self, params: &mut Parameters) -> Changed {
        let mut changed = vec![];
        for s in &mut self.services {
            retry_waiting(s);
            let taken = match take_all(&s.reader, &s.request_topic) {
                Ok(t) => t,
                Err(e) => {
                    log::warn!("stepp node: {e}");
                    continue;
                }
            };
            for m in taken {
                let Some(req) = classify(&m.data, m.writer, m.sequence, m.related) else {
                    self.bad += 1;
                    continue;
                };
                let mut w = CdrWriter::default();
                if let Mapping::Cyclone(h) = req.mapping {
                    w.buf.extend_from_slice(&h);
                }
                let answered = CdrReader::new(&req.payload, s.kind)
                    .and_then(|mut r| answer(s.kind, &mut r, &mut w, params, &mut changed));
                if let Err(e) = answered {
                    self.bad += 1;
                    log::warn!("stepp node: a {} request could not be read: {e}", s.kind);
                    continue;
                }
                match req.mapping {
                    Mapping::Enhanced(id) => {
                        self.served[0] += 1;
                        s.waiting.push_back((Instant::now(), id, w.buf));
                        retry_waiting(s);
                    }
                    Mapping::Cyclone(_) => {
                        self.served[1] += 1;
                        if let Err(e) = publish(&s.writer, w.buf, s.kind) {
                            log::warn!("stepp node: replying to {}: {e}", s.kind);
                        }
                    }
                }
            }
        }
        changed
    }
}

/// Send the replies whose client reader the reply writer has matched; drop those that
/// waited longer than `MATCH_WAIT`.
fn retry_waiting(s: &mut Service) {
    track_matches(&s.writer, &mut s.matched);
    if s.waiting.is_empty() {
        return;
    }
    let matched = &s.matched;
    let mut keep = VecDeque::new();
    while let Some((t, id, data)) = s.waiting.pop_front() {
        // an id that is the request writer's (an old client) cannot be waited for
        let reader = id.writer_guid.entity_id.entity_kind.is_reader();
        if !reader || matched.contains(&id.writer_guid) {
            if let Err(e) = publish_related(&s.writer, data, id, s.kind) {
                log::warn!("stepp node: replying to {}: {e}", s.kind);
            }
        } else if t.elapsed() < MATCH_WAIT {
            keep.push_back((t, id, data));
        } else {
            log::warn!(
                "stepp node: a {} client's reply reader never matched within {MATCH_WAIT:?}: \
                 its reply is dropped",
                s.kind
            );
        }
    }
    s.waiting = keep;
}

fn read_parameters(r: &mut CdrReader) -> Result<Vec<(String, Value)>> {
    let n = r.seq_len(8)?;
    (0..n).map(|_| read_parameter(r)).collect()
}

/// Read one request of `kind` and write its response into `w`.
fn answer(
    kind: &str,
    r: &mut CdrReader,
    w: &mut CdrWriter,
    params: &mut Parameters,
    changed: &mut Changed,
) -> Result<()> {
    // rclcpp answers a get or describe that names an undeclared parameter with an empty
    // list (it catches ParameterNotDeclaredException); so does stepp
    let all_declared = |names: &[String], p: &Parameters| names.iter().all(|n| p.get(n).is_some());
    match kind {
        "DescribeParameters" | "GetParameters" | "GetParameterTypes" => {
            let names = read_strings(r)?;
            let ok = all_declared(&names, params);
            let found: Vec<_> = names
                .iter()
                .filter_map(|n| params.get(n))
                .filter(|_| ok)
                .collect();
            w.u32(found.len() as u32);
            for d in found {
                match kind {
                    "DescribeParameters" => write_descriptor(w, &d.descriptor),
                    "GetParameters" => write_value(w, &d.value),
                    _ => {
                        w.u8(d.descriptor.ty);
                    }
                }
            }
        }
        "ListParameters" => {
            let prefixes = read_strings(r)?;
            let depth = r.u64()?;
            let (names, deeper) = params.list(&prefixes, depth);
            write_strings(w, &names);
            write_strings(w, &deeper);
        }
        "SetParameters" => {
            let ps = read_parameters(r)?;
            w.u32(ps.len() as u32);
            for (name, v) in ps {
                let result = params.set(&name, &v);
                result_message(w, &result);
                if let Ok(v) = result {
                    changed.push((name, v));
                }
            }
        }
        "SetParametersAtomically" => {
            let ps = read_parameters(r)?;
            let refused = ps.iter().find_map(|(n, v)| params.check(n, v).err());
            let result = match refused {
                Some(why) => Err(why),
                None => {
                    for (name, v) in ps {
                        if let Ok(v) = params.set(&name, &v) {
                            changed.push((name, v));
                        }
                    }
                    Ok(Value::NotSet)
                }
            };
            result_message(w, &result);
        }
        _ => unreachable!("SERVICES lists every kind"),
    }
    Ok(())
}

fn result_message(w: &mut CdrWriter, r: &std::result::Result<Value, String>) {
    match r {
        Ok(_) => w.u8(1).string(""),
        Err(why) => w.u8(0).string(why),
    };
}
