//! The records of an MCAP file, chunks decompressed, with every length bounded: no record, chunk
//! or decompressed chunk may claim more than [`record_limit`] of the file, so damaged or hostile
//! bytes give an error instead of a huge allocation, an overflow or a decompressor that never
//! ends. mcap's sans-io `LinearReader` (with its record-length limit) splits the file into
//! records and hands over chunks whole; a chunk is decompressed here in one bounded call into its
//! declared size, checked against its CRC, and its records read the same way.

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// The largest record or (decompressed) chunk a file of `file_len` bytes may hold: its own size,
/// and at least 64 MiB for a well-compressed chunk (the recorder's chunks are under 1 MiB).
pub fn record_limit(file_len: usize) -> usize {
    file_len.max(64 << 20)
}

/// Iterator over the records of `bytes` (a whole MCAP file, start magic included; the end magic
/// may be missing, as in a killed process's file). Ends at the first error.
pub struct BoundedRecords<'a> {
    bytes: &'a [u8],
    fed: usize,
    reader: LinearReader,
    limit: usize,
    /// The records of the chunk being read.
    pending: std::vec::IntoIter<Record<'static>>,
    failed: bool,
}

impl<'a> BoundedRecords<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        let limit = record_limit(bytes.len());
        let options = LinearReaderOptions::default().with_skip_end_magic(true).with_emit_chunks(true).with_record_length_limit(limit);
        Self { bytes, fed: 0, reader: LinearReader::new_with_options(options), limit, pending: Vec::new().into_iter(), failed: false }
    }
}

impl Iterator for BoundedRecords<'_> {
    type Item = mcap::McapResult<Record<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(record) = self.pending.next() {
                return Some(Ok(record));
            }
            if self.failed {
                return None;
            }
            let limit = self.limit;
            let result = next_record(&mut self.reader, self.bytes, &mut self.fed, |opcode, data| {
                if opcode == op::CHUNK {
                    open_chunk(data, limit).map(Some)
                } else {
                    parse_used(opcode, data).map(|r| r.map(|r| vec![r]))
                }
            });
            match result? {
                Ok(records) => self.pending = records.into_iter(),
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
    }
}

/// Feed `reader` from `bytes` until `handle` accepts a record (returns `Some`); `None` at the end.
fn next_record(
    reader: &mut LinearReader,
    bytes: &[u8],
    fed: &mut usize,
    mut handle: impl FnMut(u8, &[u8]) -> mcap::McapResult<Option<Vec<Record<'static>>>>,
) -> Option<mcap::McapResult<Vec<Record<'static>>>> {
    loop {
        match reader.next_event()? {
            Err(e) => return Some(Err(e)),
            Ok(LinearReadEvent::ReadRequest(wanted)) => {
                let remaining = &bytes[*fed..];
                let n = wanted.min(remaining.len());
                reader.insert(n).copy_from_slice(&remaining[..n]);
                reader.notify_read(n);
                *fed += n;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => match handle(opcode, data) {
                Ok(Some(records)) => return Some(Ok(records)),
                Ok(None) => {}
                Err(e) => return Some(Err(e)),
            },
        }
    }
}

/// A record the reader uses, parsed once its length prefixes are known to fit; `None` for the
/// others.
fn parse_used(opcode: u8, data: &[u8]) -> mcap::McapResult<Option<Record<'static>>> {
    if !READ_OPCODES.contains(&opcode) {
        return Ok(None);
    }
    if !lengths_fit(opcode, data) {
        // A length prefix reaching past the record: the record ends before what it claims.
        return Err(mcap::McapError::UnexpectedEof);
    }
    mcap::parse_record(opcode, data).map(|r| Some(r.into_owned()))
}

/// A chunk's records: its data decompressed in one call into at most `uncompressed_size` bytes
/// (itself at most `limit`), checked against the chunk's CRC, then read record by record.
fn open_chunk(data: &[u8], limit: usize) -> mcap::McapResult<Vec<Record<'static>>> {
    if !lengths_fit(op::CHUNK, data) {
        return Err(mcap::McapError::UnexpectedEof);
    }
    let Record::Chunk { header, data } = mcap::parse_record(op::CHUNK, data)? else {
        return Err(mcap::McapError::UnexpectedEoc);
    };
    let size = usize::try_from(header.uncompressed_size).ok().filter(|&n| n <= limit).ok_or(mcap::McapError::ChunkTooLarge(header.uncompressed_size))?;
    let decompressed = match header.compression.as_str() {
        "" => data.into_owned(),
        "zstd" => zstd::bulk::decompress(&data, size).map_err(mcap::McapError::Io)?,
        other => return Err(mcap::McapError::UnsupportedCompression(other.to_string())),
    };
    if decompressed.len() != size {
        return Err(mcap::McapError::UnexpectedEoc);
    }
    let calculated = crc32fast::hash(&decompressed);
    if header.uncompressed_crc != 0 && calculated != header.uncompressed_crc {
        return Err(mcap::McapError::BadChunkCrc { saved: header.uncompressed_crc, calculated });
    }
    let options = LinearReaderOptions::default().with_skip_start_magic(true).with_skip_end_magic(true).with_record_length_limit(size.max(1));
    let mut reader = LinearReader::new_with_options(options);
    let mut fed = 0;
    let mut out = Vec::new();
    while let Some(records) = next_record(&mut reader, &decompressed, &mut fed, |opcode, data| parse_used(opcode, data).map(|r| r.map(|r| vec![r]))) {
        out.extend(records?);
    }
    Ok(out)
}

/// The records a recording's reader uses; the others (indexes, attachments) are skipped
/// unparsed.
const READ_OPCODES: [u8; 6] = [op::SCHEMA, op::CHANNEL, op::MESSAGE, op::METADATA, op::DATA_END, op::STATISTICS];
use mcap::records::op;

/// Whether every length prefix inside a Schema, Channel, Metadata, Chunk or Statistics record
/// (strings, the schema's data, maps, the compression's name) fits in the record: mcap's parser reserves a claimed length before reading
/// it, so a damaged 4 GiB length must be refused here.
fn lengths_fit(opcode: u8, body: &[u8]) -> bool {
    let mut at = 0;
    match opcode {
        op::SCHEMA => skip(body, &mut at, 2) && string(body, &mut at) && string(body, &mut at) && string(body, &mut at),
        op::CHANNEL => skip(body, &mut at, 4) && string(body, &mut at) && string(body, &mut at) && string_map(body, &mut at),
        op::METADATA => string(body, &mut at) && string_map(body, &mut at),
        // Start and end times, uncompressed size and CRC, then the compression's name.
        op::CHUNK => skip(body, &mut at, 28) && string(body, &mut at),
        // The counts and times (42 bytes), then a map of (u16 channel, u64 count) entries.
        op::STATISTICS => skip(body, &mut at, 42) && fixed_map(body, &mut at, 10),
        _ => true,
    }
}

fn skip(body: &[u8], at: &mut usize, n: usize) -> bool {
    *at = at.saturating_add(n);
    *at <= body.len()
}

/// The u32 length prefix at `at`, if the record holds one there.
fn length_at(body: &[u8], at: usize) -> Option<usize> {
    body.get(at..at.saturating_add(4)).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
}

/// A u32 length and that many bytes (an MCAP string or byte array).
fn string(body: &[u8], at: &mut usize) -> bool {
    let Some(len) = length_at(body, *at) else { return false };
    skip(body, at, 4) && skip(body, at, len)
}

/// A u32 byte length and entries of `entry` bytes filling exactly that many bytes.
fn fixed_map(body: &[u8], at: &mut usize, entry: usize) -> bool {
    let Some(len) = length_at(body, *at) else { return false };
    len % entry == 0 && skip(body, at, 4) && skip(body, at, len)
}

/// A u32 byte length and string key/value pairs filling exactly that many bytes.
fn string_map(body: &[u8], at: &mut usize) -> bool {
    let Some(len) = length_at(body, *at) else { return false };
    if !skip(body, at, 4) {
        return false;
    }
    let Some(end) = at.checked_add(len).filter(|&e| e <= body.len()) else { return false };
    let map = &body[..end];
    while *at < end {
        if !(string(map, at) && string(map, at)) {
            return false;
        }
    }
    *at == end
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record that claims 2^64 − 1 bytes right after the magic is an error, not a panic.
    #[test]
    fn a_record_length_of_two_to_the_64_is_an_error() {
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.push(0x21);
        bytes.extend([0xff; 8]);
        let records: Vec<_> = BoundedRecords::new(&bytes).collect();
        assert!(records.last().is_some_and(|r| r.is_err()), "{records:?}");
    }

    /// A schema whose name claims 4 GiB is refused before mcap's parser reserves it.
    #[test]
    fn a_string_longer_than_its_record_is_refused() {
        let mut body = 1u16.to_le_bytes().to_vec();
        body.extend(u32::MAX.to_le_bytes());
        body.extend(b"abc");
        assert!(!lengths_fit(op::SCHEMA, &body));
        let mut ok = 1u16.to_le_bytes().to_vec();
        for s in [&b"name"[..], b"json", b"{}"] {
            ok.extend((s.len() as u32).to_le_bytes());
            ok.extend(s);
        }
        assert!(lengths_fit(op::SCHEMA, &ok));
    }
}
