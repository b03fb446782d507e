//! ROS 2 CDR (OMG XCDR1 plain) decoding and encoding for the handful of message types the
//! pipeline reads and writes: a 4-byte encapsulation header (big or little endian), then
//! fields aligned to their own size relative to the start of the payload.

use crate::error::{Error, Result};

pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    little: bool,
    /// What is being decoded, for errors: "topic /camera/image (sensor_msgs/msg/Image)".
    what: &'a str,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8], what: &'a str) -> Result<CdrReader<'a>> {
        if data.len() < 4 {
            return Err(Error::Input(format!(
                "{what}: CDR message shorter than its 4-byte header"
            )));
        }
        let little = match (data[0], data[1]) {
            (0, 0) => false,
            (0, 1) => true,
            (a, b) => {
                return Err(Error::Input(format!(
                    "{what}: unsupported CDR encapsulation 0x{a:02x}{b:02x} (expected plain CDR, 0x0000 or 0x0001)"
                )));
            }
        };
        Ok(CdrReader {
            data: &data[4..],
            pos: 0,
            little,
            what,
        })
    }

    /// An error naming the message and the byte where decoding stood.
    pub fn error(&self, msg: &str) -> Error {
        self.err(msg)
    }

    fn err(&self, msg: &str) -> Error {
        Error::Input(format!(
            "{}: {msg} at byte {} of {}",
            self.what,
            self.pos + 4,
            self.data.len() + 4
        ))
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.next_multiple_of(n);
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| self.err("message ends early"))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N);
        let mut b: [u8; N] = self.take(N)?.try_into().unwrap();
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.fixed::<4>()?))
    }
    pub fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.fixed::<4>()?))
    }
    pub fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(self.fixed::<4>()?))
    }
    pub fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.fixed::<8>()?))
    }
    pub fn i64(&mut self) -> Result<i64> {
        Ok(i64::from_le_bytes(self.fixed::<8>()?))
    }
    pub fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.fixed::<8>()?))
    }

    pub fn string(&mut self) -> Result<String> {
        let n = self.u32()? as usize;
        if n == 0 {
            return Ok(String::new());
        }
        let b = self.take(n)?;
        let b = b.strip_suffix(&[0]).unwrap_or(b);
        String::from_utf8(b.to_vec()).map_err(|_| self.err("string is not UTF-8"))
    }

    /// A sequence<uint8> (image data): borrowed, no copy.
    pub fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }

    pub fn f64_seq(&mut self) -> Result<Vec<f64>> {
        let n = self.seq_len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn f64_array<const N: usize>(&mut self) -> Result<[f64; N]> {
        let mut a = [0.0; N];
        for v in &mut a {
            *v = self.f64()?;
        }
        Ok(a)
    }

    /// A sequence's length, checked against what the rest of the message can hold when each
    /// element takes at least `min_bytes`, so that a hostile count cannot reserve more than
    /// the message's own size.
    pub fn seq_len(&mut self, min_bytes: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        let left = self.data.len() - self.pos.min(self.data.len());
        if n > left / min_bytes.max(1) {
            return Err(self.err(&format!(
                "sequence of {n} elements of at least {min_bytes} bytes exceeds the message"
            )));
        }
        Ok(n)
    }
}

/// Little-endian CDR writer (what ROS 2 publishes by default).
pub struct CdrWriter {
    pub buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        CdrWriter {
            buf: vec![0, 1, 0, 0],
        }
    }
}

impl CdrWriter {
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    pub fn u16(&mut self, v: u16) -> &mut Self {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn i64(&mut self, v: i64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
        self
    }
    pub fn f32_seq(&mut self, v: &[f32]) -> &mut Self {
        self.u32(v.len() as u32);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
        self
    }
    pub fn f64_seq(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
        self
    }
    pub fn f64_array(&mut self, v: &[f64]) -> &mut Self {
        for &x in v {
            self.f64(x);
        }
        self
    }
}
