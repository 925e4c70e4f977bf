//! The outer frame of a model file (safetensors): an 8-byte little-endian header length, a JSON header,
//! then the tensor data. Checked before the safetensors parser sees the file, so that a damaged or
//! foreign file gets a message in terms of its bytes ("file ends at byte N, its header says M"), a
//! header with duplicate keys is rejected (the parser would keep the last one silently), and a file is
//! never read further than its header says it extends.

use crate::error::{format_error, Error, Result};
use crate::limits::{MAX_HEADER_BYTES, MAX_MODEL_BYTES};
use serde::de::{self, Deserializer, IgnoredAny, MapAccess, Visitor};
use std::collections::BTreeSet;
use std::fmt;
use std::io::Read;

/// Bytes of the length prefix.
const PREFIX: usize = 8;

/// Where the header ends and where the file must end, from its first bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Framing {
    pub header_end: usize,
    pub file_len: usize,
}

/// The header length the first 8 bytes announce, checked against the limit.
fn header_len(prefix: &[u8]) -> Result<usize> {
    let bytes: [u8; PREFIX] = prefix
        .get(..PREFIX)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| {
            format_error(format!(
            "file is {} bytes: too short for a safetensors header (an 8-byte length, then JSON)",
            prefix.len()
        ))
        })?;
    let n = u64::from_le_bytes(bytes);
    if n > MAX_HEADER_BYTES as u64 {
        return Err(format_error(format!(
            "safetensors header length {n} is more than {MAX_HEADER_BYTES} bytes: not a csflow model file"
        )));
    }
    Ok(n as usize)
}

/// The framing of a file from its first `8 + header length` bytes (more may follow).
pub fn parse(head: &[u8]) -> Result<Framing> {
    let n = header_len(head)?;
    let header_end = PREFIX + n;
    let header = head.get(PREFIX..header_end).ok_or_else(|| {
        format_error(format!(
            "file ends at byte {}, its 8-byte safetensors prefix says the header ends at byte {header_end}",
            head.len()
        ))
    })?;
    let data_len = data_len(header)?;
    let file_len = header_end
        .checked_add(data_len)
        .filter(|&len| len <= MAX_MODEL_BYTES)
        .ok_or_else(|| {
            format_error(format!(
                "safetensors header describes {data_len} bytes of tensor data: more than a model file may hold ({MAX_MODEL_BYTES} bytes)"
            ))
        })?;
    Ok(Framing {
        header_end,
        file_len,
    })
}

/// Checks that `bytes` is exactly one framed file.
pub fn check(bytes: &[u8]) -> Result<()> {
    if bytes.len() > MAX_MODEL_BYTES {
        return Err(too_large(bytes.len() as u64));
    }
    let framing = parse(bytes)?;
    match bytes.len().cmp(&framing.file_len) {
        std::cmp::Ordering::Less => Err(format_error(format!(
            "file ends at byte {}, its safetensors header says the tensor data ends at byte {} (truncated?)",
            bytes.len(),
            framing.file_len
        ))),
        std::cmp::Ordering::Greater => Err(format_error(format!(
            "file has {} bytes after the tensor data its safetensors header describes (which ends at byte {})",
            bytes.len() - framing.file_len,
            framing.file_len
        ))),
        std::cmp::Ordering::Equal => Ok(()),
    }
}

fn too_large(len: u64) -> Error {
    format_error(format!(
        "file is {len} bytes: more than a safetensors model file may hold ({MAX_MODEL_BYTES} bytes)"
    ))
}

/// Reads one framed file from `source`, never more than its header announces (plus one byte, to
/// notice trailing data), so that an endless or huge stream costs at most `MAX_MODEL_BYTES`.
/// `known_len` is the file's size when the source knows it (a regular file): checked before reading.
pub fn read(mut source: impl Read, known_len: Option<u64>) -> Result<Vec<u8>> {
    if let Some(len) = known_len.filter(|&len| len > MAX_MODEL_BYTES as u64) {
        return Err(too_large(len));
    }
    let io = |e: std::io::Error| Error::Io(format!("reading the model: {e}"));
    let mut bytes = Vec::new();
    (&mut source)
        .take(PREFIX as u64)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    let n = header_len(&bytes)?;
    (&mut source)
        .take(n as u64)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    let framing = parse(&bytes)?;
    let rest = (framing.file_len - framing.header_end) as u64 + 1;
    source.take(rest).read_to_end(&mut bytes).map_err(io)?;
    check(&bytes)?;
    Ok(bytes)
}

/// Bytes of tensor data the header describes (the largest end offset), with every JSON object of the
/// header checked for duplicate keys.
fn data_len(header: &[u8]) -> Result<usize> {
    let mut json = serde_json::Deserializer::from_slice(header);
    let end = json
        .deserialize_map(HeaderVisitor)
        .and_then(|end| json.end().map(|()| end))
        .map_err(|e| format_error(format!("the safetensors JSON header is invalid: {e}")))?;
    usize::try_from(end).map_err(|_| format_error(format!("tensor data offset {end} is too large")))
}

/// Remembers the keys of one JSON object, failing on the second use of one.
#[derive(Default)]
struct Keys(BTreeSet<String>);

impl Keys {
    fn insert<E: de::Error>(&mut self, key: String, what: &str) -> std::result::Result<String, E> {
        if self.0.insert(key.clone()) {
            Ok(key)
        } else {
            Err(E::custom(format!("duplicate key {key:?} in {what}")))
        }
    }
}

/// The header object: tensor name → entry, and an optional `__metadata__` object.
struct HeaderVisitor;

impl<'de> Visitor<'de> for HeaderVisitor {
    type Value = u64;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a safetensors header object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> std::result::Result<u64, A::Error> {
        let mut keys = Keys::default();
        let mut end = 0u64;
        while let Some(key) = map.next_key::<String>()? {
            let key = keys.insert(key, "the header")?;
            if key == "__metadata__" {
                map.next_value_seed(ObjectSeed("__metadata__"))?;
            } else {
                let tensor = map.next_value_seed(TensorSeed(&key))?;
                end = end.max(tensor);
            }
        }
        Ok(end)
    }
}

/// A JSON object whose keys must be distinct (its values are not looked at).
struct ObjectSeed<'k>(&'k str);

impl<'de> de::DeserializeSeed<'de> for ObjectSeed<'_> {
    type Value = ();
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> std::result::Result<(), D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for ObjectSeed<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "an object for {}", self.0)
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> std::result::Result<(), A::Error> {
        let mut keys = Keys::default();
        while let Some(key) = map.next_key::<String>()? {
            keys.insert(key, self.0)?;
            map.next_value::<IgnoredAny>()?;
        }
        Ok(())
    }
}

/// A tensor entry: distinct keys, and the end of its `data_offsets`.
struct TensorSeed<'k>(&'k str);

impl<'de> de::DeserializeSeed<'de> for TensorSeed<'_> {
    type Value = u64;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> std::result::Result<u64, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for TensorSeed<'_> {
    type Value = u64;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "an object for tensor `{}`", self.0)
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> std::result::Result<u64, A::Error> {
        let what = format!("tensor `{}`", self.0);
        let mut keys = Keys::default();
        let mut end = None;
        while let Some(key) = map.next_key::<String>()? {
            if keys.insert(key, &what)? == "data_offsets" {
                let [_, stop]: [u64; 2] = map.next_value()?;
                end = Some(stop);
            } else {
                map.next_value::<IgnoredAny>()?;
            }
        }
        end.ok_or_else(|| de::Error::custom(format!("{what} has no data_offsets")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(header: &str, data: usize) -> Vec<u8> {
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.resize(bytes.len() + data, 0);
        bytes
    }

    const ONE: &str = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;

    #[test]
    fn a_well_framed_file_passes() {
        check(&file(ONE, 8)).unwrap();
        let f = file(ONE, 8);
        assert_eq!(read(&f[..], None).unwrap(), f);
    }

    #[test]
    fn truncation_and_trailing_bytes_are_stated_in_bytes() {
        let short = check(&file(ONE, 5)).unwrap_err().to_string();
        assert!(
            short.contains("file ends at byte 67") && short.contains("ends at byte 70"),
            "{short}"
        );
        let long = check(&file(ONE, 9)).unwrap_err().to_string();
        assert!(long.contains("1 bytes after the tensor data"), "{long}");
        let head = check(&file(ONE, 0)[..20]).unwrap_err().to_string();
        assert!(head.contains("file ends at byte 20"), "{head}");
        let tiny = check(&[1, 2, 3]).unwrap_err().to_string();
        assert!(tiny.contains("file is 3 bytes"), "{tiny}");
    }

    #[test]
    fn duplicate_keys_are_rejected_at_every_level() {
        let twice = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
        let inner = r#"{"a":{"dtype":"F32","dtype":"F16","shape":[2],"data_offsets":[0,8]}}"#;
        let meta = r#"{"__metadata__":{"x":"1","x":"2"},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
        for header in [twice, inner, meta] {
            let e = check(&file(header, 8)).unwrap_err().to_string();
            assert!(e.contains("duplicate key"), "{e}");
        }
    }

    #[test]
    fn huge_announced_sizes_are_refused_before_reading() {
        let mut endless = std::io::repeat(0);
        // An all-zero stream announces an empty header, which is not JSON: refused after 8 bytes.
        let e = read(&mut endless, None).unwrap_err().to_string();
        assert!(e.contains("JSON header"), "{e}");
        let mut big = (u64::MAX).to_le_bytes().to_vec();
        big.extend_from_slice(b"{}");
        let e = read(&big[..], None).unwrap_err().to_string();
        assert!(e.contains("header length"), "{e}");
        let e = read(&[][..], Some(1 << 40)).unwrap_err().to_string();
        assert!(e.contains("may hold"), "{e}");
        let huge = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,1000000000000]}}"#;
        let e = read(&file(huge, 0)[..], None).unwrap_err().to_string();
        assert!(e.contains("may hold"), "{e}");
    }
}
