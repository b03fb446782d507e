//! Reading recorded walks: ROS 2 bags in MCAP (chunked or not, zstd/lz4 chunks), with
//! topics found by their schema name. The file is memory-mapped, so multi-GB bags do not
//! have to fit in memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub struct Bag {
    pub path: PathBuf,
    map: memmap2::Mmap,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TopicInfo {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub count: u64,
    pub first_ns: u64,
    pub last_ns: u64,
}

impl TopicInfo {
    pub fn rate_hz(&self) -> f64 {
        if self.count < 2 || self.last_ns <= self.first_ns {
            return 0.0;
        }
        (self.count - 1) as f64 / ((self.last_ns - self.first_ns) as f64 * 1e-9)
    }
}

/// One message: its channel (topic, schema), log time and CDR payload.
pub struct BagMessage<'a> {
    channel: std::sync::Arc<mcap::Channel<'a>>,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: std::borrow::Cow<'a, [u8]>,
}

impl BagMessage<'_> {
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }
    pub fn schema(&self) -> &str {
        self.channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("")
    }
    pub fn channel_id(&self) -> u16 {
        self.channel.id
    }
    pub fn message_encoding(&self) -> &str {
        &self.channel.message_encoding
    }
    /// The schema as stored (name, encoding, definition), to copy a channel verbatim.
    pub fn schema_parts(&self) -> (&str, &str, &[u8]) {
        match &self.channel.schema {
            Some(s) => (&s.name, &s.encoding, &s.data),
            None => ("", "", &[]),
        }
    }
    /// "topic /camera (sensor_msgs/msg/Image)", for errors.
    pub fn describe(&self) -> String {
        format!("topic {} ({})", self.topic(), self.schema())
    }
}

impl Bag {
    pub fn open(path: &Path) -> Result<Bag> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // Safety: the mapping is read-only; a bag modified while we read it gives garbage
        // (caught by the MCAP parser's checks), not undefined behaviour in safe code paths.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        if map.len() < 8 || &map[..8] != b"\x89MCAP0\r\n" {
            return Err(Error::format(
                path,
                "not an MCAP file (bad magic); ROS 1 .bag and ROS 2 .db3 bags need converting to MCAP",
            ));
        }
        Ok(Bag {
            path: path.to_path_buf(),
            map,
        })
    }

    fn err(&self, e: mcap::McapError) -> Error {
        Error::format(&self.path, format!("corrupt MCAP: {e}"))
    }

    /// Every message in log-time order of the file.
    pub fn messages(&self) -> Result<impl Iterator<Item = Result<BagMessage<'_>>>> {
        let stream = mcap::MessageStream::new_with_options(
            &self.map,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| self.err(e))?;
        Ok(stream.map(move |m| {
            let m = m.map_err(|e| Error::format(&self.path, format!("corrupt MCAP: {e}")))?;
            Ok(BagMessage {
                channel: m.channel,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data,
            })
        }))
    }

    /// Topics with their schema, encoding, message count and time range (one pass).
    pub fn topics(&self) -> Result<Vec<TopicInfo>> {
        let mut t: BTreeMap<String, TopicInfo> = BTreeMap::new();
        let stream = mcap::MessageStream::new_with_options(
            &self.map,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| self.err(e))?;
        for m in stream {
            let m = m.map_err(|e| self.err(e))?;
            let e = t
                .entry(m.channel.topic.clone())
                .or_insert_with(|| TopicInfo {
                    topic: m.channel.topic.clone(),
                    schema: m
                        .channel
                        .schema
                        .as_ref()
                        .map(|s| s.name.clone())
                        .unwrap_or_default(),
                    encoding: m.channel.message_encoding.clone(),
                    count: 0,
                    first_ns: u64::MAX,
                    last_ns: 0,
                });
            e.count += 1;
            e.first_ns = e.first_ns.min(m.log_time);
            e.last_ns = e.last_ns.max(m.log_time);
        }
        Ok(t.into_values().collect())
    }

    /// The first message on a topic.
    pub fn first_message(&self, topic: &str) -> Result<Option<BagMessage<'_>>> {
        for m in self.messages()? {
            let m = m?;
            if m.topic() == topic {
                return Ok(Some(m));
            }
        }
        Ok(None)
    }

    /// The topic to read: `explicit` if given (it must exist), else the only topic whose
    /// schema is one of `schemas`; none or several -> an error listing the candidates.
    pub fn find_topic(
        &self,
        topics: &[TopicInfo],
        schemas: &[&str],
        explicit: Option<&str>,
        what: &str,
        flag: &str,
    ) -> Result<TopicInfo> {
        if let Some(name) = explicit {
            return topics
                .iter()
                .find(|t| t.topic == name)
                .cloned()
                .ok_or_else(|| {
                    Error::format(
                        &self.path,
                        format!(
                            "has no topic '{name}' (given by {flag}); topics: {}",
                            list(topics)
                        ),
                    )
                });
        }
        let found: Vec<&TopicInfo> = topics
            .iter()
            .filter(|t| schemas.contains(&t.schema.as_str()))
            .collect();
        match found.as_slice() {
            [one] => Ok((*one).clone()),
            [] => Err(Error::format(
                &self.path,
                format!(
                    "has no {what} topic (schema {}); topics: {}; name one with {flag}",
                    schemas.join(" or "),
                    list(topics)
                ),
            )),
            many => Err(Error::format(
                &self.path,
                format!(
                    "has several {what} topics ({}); choose one with {flag}",
                    many.iter()
                        .map(|t| t.topic.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
        }
    }
}

fn list(topics: &[TopicInfo]) -> String {
    if topics.is_empty() {
        return "(none: the bag is empty)".into();
    }
    topics
        .iter()
        .map(|t| format!("{} ({})", t.topic, t.schema))
        .collect::<Vec<_>>()
        .join(", ")
}
