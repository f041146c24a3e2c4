//! The records of an MCAP file, chunks decompressed, with every length bounded: no record, chunk
//! or decompressed chunk may claim more than [`record_limit`] of the file, so damaged or hostile
//! bytes give an error instead of a huge allocation, an overflow or a decompressor that never
//! ends. Built on mcap's sans-io `LinearReader` with its record-length limit and chunk CRCs
//! checked before a chunk's records are read.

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
    failed: bool,
}

impl<'a> BoundedRecords<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        let options =
            LinearReaderOptions::default().with_skip_end_magic(true).with_prevalidate_chunk_crcs(true).with_record_length_limit(record_limit(bytes.len()));
        Self { bytes, fed: 0, reader: LinearReader::new_with_options(options), failed: false }
    }
}

impl Iterator for BoundedRecords<'_> {
    type Item = mcap::McapResult<Record<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            let event = match self.reader.next_event()? {
                Ok(event) => event,
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            };
            match event {
                LinearReadEvent::ReadRequest(wanted) => {
                    let remaining = &self.bytes[self.fed..];
                    let n = wanted.min(remaining.len());
                    self.reader.insert(n).copy_from_slice(&remaining[..n]);
                    self.reader.notify_read(n);
                    self.fed += n;
                }
                LinearReadEvent::Record { data, opcode } => {
                    if !READ_OPCODES.contains(&opcode) {
                        continue;
                    }
                    if !lengths_fit(opcode, data) {
                        self.failed = true;
                        return Some(Err(mcap::McapError::RecordTooShort { opcode, len: data.len() as u64, expected: data.len() as u64 + 1 }));
                    }
                    let parsed = mcap::parse_record(opcode, data).map(Record::into_owned);
                    self.failed = parsed.is_err();
                    return Some(parsed);
                }
            }
        }
    }
}

/// The records a recording's reader uses; the others (indexes, statistics, attachments) are
/// skipped unparsed.
const READ_OPCODES: [u8; 5] = [op::SCHEMA, op::CHANNEL, op::MESSAGE, op::METADATA, op::DATA_END];
use mcap::records::op;

/// Whether every length prefix inside a Schema, Channel or Metadata record (strings, the schema's
/// data, string maps) fits in the record: mcap's parser reserves a claimed length before reading
/// it, so a damaged 4 GiB length must be refused here.
fn lengths_fit(opcode: u8, body: &[u8]) -> bool {
    let mut at = 0;
    match opcode {
        op::SCHEMA => skip(body, &mut at, 2) && string(body, &mut at) && string(body, &mut at) && string(body, &mut at),
        op::CHANNEL => skip(body, &mut at, 4) && string(body, &mut at) && string(body, &mut at) && string_map(body, &mut at),
        op::METADATA => string(body, &mut at) && string_map(body, &mut at),
        _ => true,
    }
}

fn skip(body: &[u8], at: &mut usize, n: usize) -> bool {
    *at = at.saturating_add(n);
    *at <= body.len()
}

/// A u32 length and that many bytes (an MCAP string or byte array).
fn string(body: &[u8], at: &mut usize) -> bool {
    let Some(len) = body.get(*at..at.saturating_add(4)).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize) else { return false };
    skip(body, at, 4) && skip(body, at, len)
}

/// A u32 byte length and string key/value pairs filling exactly that many bytes.
fn string_map(body: &[u8], at: &mut usize) -> bool {
    let Some(len) = body.get(*at..at.saturating_add(4)).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize) else { return false };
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
