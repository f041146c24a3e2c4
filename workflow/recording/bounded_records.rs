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
                    let parsed = mcap::parse_record(opcode, data).map(Record::into_owned);
                    self.failed = parsed.is_err();
                    return Some(parsed);
                }
            }
        }
    }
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
}
