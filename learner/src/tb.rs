//! A TensorBoard event-file writer for scalars: TFRecord framing (length,
//! masked CRC-32C of the length, the serialized `Event` protobuf, masked
//! CRC-32C of the data) around `Event { wall_time, step, summary { value {
//! tag, simple_value } } }`, prost-derived messages with TensorFlow's field
//! numbers. TensorBoard's own reader accepts these files
//! (scripts/check_tensorboard.py, run by .ci/run).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use cmappo_common::crc32c::masked;

#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<fs::File>,
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The messages of tensorflow/core/util/event.proto and
/// tensorflow/core/framework/summary.proto that a scalar needs, with their
/// field numbers (prost-derived, no `protoc`).
mod proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(string, optional, tag = "3")]
        pub file_version: Option<String>,
        #[prost(message, optional, tag = "5")]
        pub summary: Option<Summary>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(float, optional, tag = "2")]
        pub simple_value: Option<f32>,
    }
}

/// The protobuf of an `Event` carrying `scalars` at `step`.
pub fn scalar_event(wall_time: f64, step: i64, scalars: &[(&str, f32)]) -> Vec<u8> {
    let value = scalars
        .iter()
        .map(|&(tag, v)| proto::Value {
            tag: tag.to_string(),
            simple_value: Some(v),
        })
        .collect();
    prost::Message::encode_to_vec(&proto::Event {
        wall_time,
        step,
        file_version: None,
        summary: Some(proto::Summary { value }),
    })
}

/// The first event of every file: `file_version = "brain.Event:2"`.
fn version_event(wall_time: f64) -> Vec<u8> {
    prost::Message::encode_to_vec(&proto::Event {
        wall_time,
        step: 0,
        file_version: Some("brain.Event:2".to_string()),
        summary: None,
    })
}

/// One TFRecord.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut r = Vec::with_capacity(data.len() + 16);
    r.extend_from_slice(&len);
    r.extend_from_slice(&masked(&len).to_le_bytes());
    r.extend_from_slice(data);
    r.extend_from_slice(&masked(data).to_le_bytes());
    r
}

impl EventWriter {
    /// A new `events.out.tfevents.<time>.<host>.<pid>.<n>` file in `dir`
    /// (TensorFlow's naming; `n` makes two sessions in the same second
    /// distinct files).
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        fs::create_dir_all(dir)?;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "cmappo".into());
        let t = now();
        let mut n = 0u32;
        let (path, file) = loop {
            let path = dir.join(format!(
                "events.out.tfevents.{}.{}.{}.{n}",
                t as u64,
                host,
                std::process::id()
            ));
            match fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (path, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(e),
            }
        };
        let mut out = BufWriter::new(file);
        out.write_all(&record(&version_event(t)))?;
        out.flush()?;
        Ok(Self { path, out })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends scalars at `step` (non-finite values are skipped).
    pub fn scalars(&mut self, step: i64, scalars: &[(&str, f32)]) -> std::io::Result<()> {
        let finite: Vec<(&str, f32)> = scalars
            .iter()
            .copied()
            .filter(|(_, v)| v.is_finite())
            .collect();
        self.out
            .write_all(&record(&scalar_event(now(), step, &finite)))?;
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The protobuf bytes of one scalar, checked by hand against the proto
    /// definitions (tensorflow/core/util/event.proto, summary.proto).
    #[test]
    fn event_encoding() {
        let e = scalar_event(1.5, 3, &[("kl", 0.25)]);
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 3, 0x2a, 11, 0x0a, 9, 0x0a, 2, b'k', b'l', 0x15]);
        want.extend_from_slice(&0.25f32.to_le_bytes());
        assert_eq!(e, want);
        // A step of 300 is the varint ac 02.
        let e = scalar_event(1.5, 300, &[]);
        assert_eq!(&e[9..12], &[0x10, 0xac, 0x02]);
        // The version event: wall_time, then field 3 "brain.Event:2".
        let v = version_event(1.5);
        assert_eq!(&v[9..11], &[0x1a, 13]);
        assert_eq!(&v[11..], b"brain.Event:2");
    }

    #[test]
    fn records_frame_the_data() {
        let r = record(b"abc");
        assert_eq!(&r[..8], &3u64.to_le_bytes());
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
    }
}
