//! Reading recorded walks: ROS 2 bags in MCAP (chunked or not, zstd/lz4 chunks), with
//! topics found by their schema name. The file is memory-mapped, so multi-GB bags do not
//! have to fit in memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub struct Bag {
    pub path: PathBuf,
    map: Contents,
    /// The longest record a reader of this file may buffer: the file's length, or the
    /// largest (checked) uncompressed chunk.
    record_limit: usize,
}

/// A bag's bytes: memory-mapped from its file, or held in memory (tests, the fuzzer).
enum Contents {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Contents {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Contents::Mapped(m) => m,
            Contents::Owned(v) => v,
        }
    }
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
        Self::with_contents(path, Contents::Mapped(map))
    }

    /// A bag held in memory (`path` names it in errors).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Bag> {
        Self::with_contents(path, Contents::Owned(bytes))
    }

    fn with_contents(path: &Path, map: Contents) -> Result<Bag> {
        if map.len() < 8 || &map[..8] != b"\x89MCAP0\r\n" {
            return Err(Error::format(
                path,
                "not an MCAP file (bad magic); ROS 1 .bag and ROS 2 .db3 bags need converting to MCAP",
            ));
        }
        let largest_chunk = check_chunks(path, &map)?;
        Ok(Bag {
            path: path.to_path_buf(),
            record_limit: map.len().max(largest_chunk as usize),
            map,
        })
    }

    /// The mcap crate's message stream, with chunk CRCs checked and every record's length
    /// bounded (its own `MessageStream` leaves records inside chunks unbounded, so one
    /// corrupt length there reserved ~2^58 bytes: found by `stepp fuzz`).
    fn stream(&self) -> Result<RecordStream<'_>> {
        let options = mcap::sans_io::LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(self.record_limit);
        Ok(RecordStream {
            path: &self.path,
            buf: &self.map,
            reader: mcap::sans_io::LinearReader::new_with_options(options),
            channels: Default::default(),
            done: false,
        })
    }

    /// Every message in log-time order of the file.
    pub fn messages(&self) -> Result<impl Iterator<Item = Result<BagMessage<'_>>>> {
        let stream = self.stream()?;
        Ok(stream.map(move |m| {
            let m = m?;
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
        for m in self.stream()? {
            let m = m?;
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

/// Messages of an in-memory MCAP: the mcap crate's sans-io reader yields raw records, each is
/// checked by `check_record` before the crate parses it, and schemas and channels are linked
/// with the crate's `ChannelAccumulator`.
struct RecordStream<'a> {
    path: &'a Path,
    buf: &'a [u8],
    reader: mcap::sans_io::LinearReader,
    channels: mcap::read::ChannelAccumulator<'static>,
    done: bool,
}

impl Iterator for RecordStream<'_> {
    type Item = Result<mcap::Message<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::records::Record;
        let corrupt =
            |path: &Path, e: mcap::McapError| Error::format(path, format!("corrupt MCAP: {e}"));
        while !self.done {
            let event = match self.reader.next_event()? {
                Ok(e) => e,
                Err(e) => {
                    self.done = true;
                    return Some(Err(corrupt(self.path, e)));
                }
            };
            let (opcode, data) = match event {
                mcap::sans_io::LinearReadEvent::ReadRequest(need) => {
                    let n = need.min(self.buf.len());
                    self.reader.insert(n).copy_from_slice(&self.buf[..n]);
                    self.reader.notify_read(n);
                    self.buf = &self.buf[n..];
                    continue;
                }
                mcap::sans_io::LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            if let Err(len) = check_record(opcode, data) {
                self.done = true;
                return Some(Err(Error::format(
                    self.path,
                    format!(
                        "corrupt MCAP: a record (opcode 0x{opcode:02x}, {} bytes) holds a field of {len} bytes that does not fit in it",
                        data.len()
                    ),
                )));
            }
            let linked = match mcap::parse_record(opcode, data) {
                Err(e) => Err(e),
                Ok(Record::Schema { header, data }) => self
                    .channels
                    .add_schema(header, std::borrow::Cow::Owned(data.into_owned()))
                    .map(|_| None),
                Ok(Record::Channel(c)) => self.channels.add_channel(c).map(|_| None),
                Ok(Record::Message { header, data }) => {
                    match self.channels.get(header.channel_id) {
                        Some(channel) => Ok(Some(mcap::Message {
                            channel,
                            sequence: header.sequence,
                            log_time: header.log_time,
                            publish_time: header.publish_time,
                            data: std::borrow::Cow::Owned(data.into_owned()),
                        })),
                        None => Err(mcap::McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        )),
                    }
                }
                // The summary only repeats what the data section said.
                Ok(Record::DataEnd(_)) => {
                    self.done = true;
                    Ok(None)
                }
                Ok(_) => Ok(None),
            };
            match linked {
                Ok(Some(m)) => return Some(Ok(m)),
                Ok(None) => {}
                Err(e) => {
                    self.done = true;
                    return Some(Err(corrupt(self.path, e)));
                }
            }
        }
        None
    }
}

/// Every length prefix inside a record (strings, byte arrays, maps) must fit in the record,
/// before the mcap crate parses it: its parser reserves a string's stated length (up to 4 GiB)
/// before reading it (found by `stepp fuzz`). Returns the offending length on failure.
fn check_record(opcode: u8, d: &[u8]) -> std::result::Result<(), usize> {
    #[derive(Clone, Copy)]
    enum F {
        Fixed(usize),
        Str,
        Bytes32,
        Bytes64,
        /// A map or array: u32 byte length, then that many bytes.
        Map,
    }
    use F::*;
    let layout: &[F] = match opcode {
        0x01 => &[Str, Str],                                 // header
        0x03 => &[Fixed(2), Str, Str, Bytes32],              // schema
        0x04 => &[Fixed(4), Str, Str, Map],                  // channel
        0x06 => &[Fixed(28), Str, Bytes64],                  // chunk
        0x07 => &[Fixed(2), Map],                            // message index
        0x08 => &[Fixed(32), Map, Fixed(8), Str, Fixed(16)], // chunk index
        0x09 => &[Fixed(16), Str, Str, Bytes64, Fixed(4)],   // attachment
        0x0A => &[Fixed(40), Str, Str],                      // attachment index
        0x0B => &[Fixed(34), Map],                           // statistics
        0x0C => &[Str, Map],                                 // metadata
        0x0D => &[Fixed(16), Str],                           // metadata index
        _ => &[],
    };
    let mut p = 0usize;
    for f in layout {
        let (head, len) = match *f {
            Fixed(n) => (n, 0),
            Str | Bytes32 | Map => {
                let b = d.get(p..p + 4).ok_or(p)?;
                (4, u32::from_le_bytes(b.try_into().unwrap()) as usize)
            }
            Bytes64 => {
                let b = d.get(p..p + 8).ok_or(p)?;
                let n = u64::from_le_bytes(b.try_into().unwrap());
                (8, usize::try_from(n).map_err(|_| usize::MAX)?)
            }
        };
        let end = p
            .checked_add(head)
            .and_then(|e| e.checked_add(len))
            .filter(|&e| e <= d.len())
            .ok_or(len)?;
        if let Map = f {
            // map<string, string>: each key and value a u32-prefixed string inside the map
            if opcode == 0x04 || opcode == 0x0C {
                let mut q = p + 4;
                while q < end {
                    for _ in 0..2 {
                        let n = d.get(q..q + 4).ok_or(q)?;
                        let n = u32::from_le_bytes(n.try_into().unwrap()) as usize;
                        q = q.checked_add(4 + n).filter(|&e| e <= end).ok_or(n)?;
                    }
                }
            }
        }
        p = end;
    }
    Ok(())
}

/// The most one chunk may decompress to. rosbag2 writes chunks of ~1 MB and no message a
/// robot records comes near this; the mcap crate reserves a chunk's stated size before
/// decompressing, so without this bound a 1 KB file could ask for 2^60 bytes.
pub const MAX_CHUNK_BYTES: u64 = 512 << 20;
/// zstd's best ratio (an RLE block: 4 bytes for 128 KiB); lz4's is far lower.
const MAX_CHUNK_RATIO: u64 = 32_768;

/// Walk the top-level records (opcode, u64 length, body) and check each Chunk's stated
/// uncompressed size against what its compressed bytes can expand to. Framing errors are
/// left to the mcap crate, which reports them.
/// Returns the largest uncompressed chunk size.
fn check_chunks(path: &Path, b: &[u8]) -> Result<u64> {
    let mut largest = 0u64;
    let u64_at =
        |p: usize| -> Option<u64> { Some(u64::from_le_bytes(b.get(p..p + 8)?.try_into().ok()?)) };
    let u32_at =
        |p: usize| -> Option<u32> { Some(u32::from_le_bytes(b.get(p..p + 4)?.try_into().ok()?)) };
    let mut p = 8usize;
    while let (Some(&op), Some(len)) = (b.get(p), u64_at(p + 1)) {
        let body = p + 9;
        // A record running past the file's end is still checked: the mcap crate streams
        // what it holds before it reports the truncation.
        let end = usize::try_from(len)
            .ok()
            .and_then(|l| body.checked_add(l))
            .unwrap_or(usize::MAX);
        match op {
            0x02 => break, // footer
            0x06 => {
                // start time, end time, uncompressed size, crc, compression, records
                let (Some(size), Some(clen)) = (u64_at(body + 16), u32_at(body + 28)) else {
                    break;
                };
                let compression = b.get(body + 32..body + 32 + clen as usize).unwrap_or(&[]);
                let records = body as u64 + 32 + clen as u64;
                let compressed = u64_at(records as usize).unwrap_or(0);
                // What the file can actually hold of the records, however long they claim to be.
                let held = compressed.min((b.len() as u64).saturating_sub(records + 8));
                let most = if compression.is_empty() {
                    held
                } else {
                    held.saturating_mul(MAX_CHUNK_RATIO).min(MAX_CHUNK_BYTES)
                };
                largest = largest.max(size);
                if compression.is_empty() {
                    // An uncompressed chunk's records must tile it exactly (the mcap crate
                    // subtracts each record's length from what is left, unchecked).
                    check_chunk_records(path, b, records as usize + 8, compressed)?;
                }
                if size > most {
                    return Err(Error::format(
                        path,
                        format!(
                            "corrupt MCAP: the chunk at byte {p} states {size} bytes uncompressed, more than its {compressed} bytes of {} records can hold (at most {most})",
                            if compression.is_empty() {
                                "uncompressed".into()
                            } else {
                                String::from_utf8_lossy(compression)
                            }
                        ),
                    ));
                }
            }
            _ => {}
        }
        if end >= b.len() {
            break;
        }
        p = end;
    }
    Ok(largest)
}

fn check_chunk_records(path: &Path, b: &[u8], start: usize, len: u64) -> Result<()> {
    // The chunk may claim to run past the file's end (the mcap crate reports that, but only
    // after streaming the records before it), so its records are checked up to the file's end.
    let Some(end) = usize::try_from(len).ok().and_then(|l| start.checked_add(l)) else {
        return Err(Error::format(
            path,
            format!("corrupt MCAP: a chunk at byte {start} states {len} bytes of records"),
        ));
    };
    let mut q = start;
    while q < end && q + 9 <= b.len() {
        let rec = b
            .get(q + 1..q + 9)
            .map(|l| u64::from_le_bytes(l.try_into().unwrap()))
            .and_then(|l| usize::try_from(l).ok())
            .and_then(|l| l.checked_add(q + 9));
        match rec {
            Some(next) if next <= end => q = next,
            _ => {
                return Err(Error::format(
                    path,
                    format!(
                        "corrupt MCAP: a record at byte {q} runs past the end of its chunk (byte {end})"
                    ),
                ));
            }
        }
    }
    Ok(())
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
