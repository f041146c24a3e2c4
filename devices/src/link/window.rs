//! The receivers' sequence-number window (docs/protocol.md, "What a receiver drops").

/// Per-sender acceptance of sequence numbers: strictly increasing, with a 64-wide window behind
/// the newest to tell a duplicate from a late (out-of-order) datagram and from a stale one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SeqWindow {
    newest: Option<u64>,
    /// Bit i: `newest - i` was seen.
    seen: u64,
}

/// What a sequence number is, relative to those already accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Newer than any so far: accept.
    Fresh,
    /// Seen before.
    Duplicate,
    /// Older than the newest but not seen: arrived out of order (dropped all the same).
    OutOfOrder,
    /// Older than the window.
    Stale,
}

impl SeqWindow {
    /// Classify `seq`; a `Fresh` one is recorded as the newest.
    pub fn check(&mut self, seq: u64) -> SeqVerdict {
        let Some(newest) = self.newest else {
            self.newest = Some(seq);
            self.seen = 1;
            return SeqVerdict::Fresh;
        };
        if seq > newest {
            let shift = seq - newest;
            self.seen = if shift >= 64 { 0 } else { self.seen << shift };
            self.seen |= 1;
            self.newest = Some(seq);
            return SeqVerdict::Fresh;
        }
        let back = newest - seq;
        if back >= 64 {
            return SeqVerdict::Stale;
        }
        if self.seen & (1 << back) != 0 {
            SeqVerdict::Duplicate
        } else {
            self.seen |= 1 << back;
            SeqVerdict::OutOfOrder
        }
    }
}
