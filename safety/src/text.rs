//! Text kept inline, without the heap: what a trip says is written in the control cycle, which
//! must not allocate (SPEC §4). A message longer than the capacity is cut at a character
//! boundary and ends in "…".

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt::{self, Write};

/// Bytes an [`InlineText`] holds: room for the longest configuration error a trip quotes, while a
/// trip still fits the recorder's 512-byte event slots.
pub const INLINE_TEXT_CAPACITY: usize = 440;

/// A UTF-8 text of at most [`INLINE_TEXT_CAPACITY`] bytes, stored inline (`Copy`).
#[derive(Clone, Copy)]
pub struct InlineText {
    len: u16,
    bytes: [u8; INLINE_TEXT_CAPACITY],
}

/// An [`InlineText`] from `format!`-style arguments, without allocating.
#[macro_export]
macro_rules! inline_text {
    ($($arg:tt)*) => {
        $crate::InlineText::format(format_args!($($arg)*))
    };
}

impl InlineText {
    pub const EMPTY: InlineText = InlineText { len: 0, bytes: [0; INLINE_TEXT_CAPACITY] };

    /// Write `args` (cut to the capacity).
    pub fn format(args: fmt::Arguments<'_>) -> Self {
        let mut text = Self::EMPTY;
        match args.as_str() {
            Some(literal) => {
                text.push_cut(literal);
            }
            // A cut ends the writing: `push_cut` has marked it.
            None => {
                let _ = text.write_fmt(args);
            }
        }
        text
    }

    pub fn as_str(&self) -> &str {
        // Only whole characters are ever copied in (`push_cut`).
        std::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or_default()
    }

    /// Append as much of `s` as fits (whole characters); false if some was cut.
    fn push_cut(&mut self, s: &str) -> bool {
        let start = self.len as usize;
        let room = INLINE_TEXT_CAPACITY - start;
        let mut end = s.len().min(room);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.bytes[start..start + end].copy_from_slice(&s.as_bytes()[..end]);
        self.len = (start + end) as u16;
        if end < s.len() {
            self.mark_cut();
            return false;
        }
        true
    }

    /// End a cut text in "…" (replacing whole characters at the end to make room).
    fn mark_cut(&mut self) {
        const ELLIPSIS: &str = "…";
        let mut keep = (self.len as usize).min(INLINE_TEXT_CAPACITY - ELLIPSIS.len());
        while !self.as_str_prefix(keep) {
            keep -= 1;
        }
        self.bytes[keep..keep + ELLIPSIS.len()].copy_from_slice(ELLIPSIS.as_bytes());
        self.len = (keep + ELLIPSIS.len()) as u16;
    }

    /// Whether the first `n` bytes end on a character boundary.
    fn as_str_prefix(&self, n: usize) -> bool {
        self.as_str().is_char_boundary(n)
    }
}

impl Write for InlineText {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        if self.push_cut(s) {
            Ok(())
        } else {
            Err(fmt::Error)
        }
    }
}

impl From<&str> for InlineText {
    fn from(s: &str) -> Self {
        let mut text = Self::EMPTY;
        text.push_cut(s);
        text
    }
}

impl std::ops::Deref for InlineText {
    type Target = str;

    fn deref(&self) -> &str {
        self.as_str()
    }
}

impl PartialEq for InlineText {
    fn eq(&self, other: &Self) -> bool {
        self.as_str() == other.as_str()
    }
}

impl Default for InlineText {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl fmt::Display for InlineText {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl fmt::Debug for InlineText {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl Serialize for InlineText {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for InlineText {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let text = std::borrow::Cow::<'de, str>::deserialize(deserializer)?;
        Ok(InlineText::from(text.as_ref()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_like_format_and_cuts_long_text_at_a_character() {
        let text = inline_text!("depth {:.1} µm over {:.1} µm", 212.34, 210.0);
        assert_eq!(text.as_str(), format!("depth {:.1} µm over {:.1} µm", 212.34, 210.0));
        let long = "µ".repeat(INLINE_TEXT_CAPACITY);
        let cut = inline_text!("{long}");
        assert!(cut.len() <= INLINE_TEXT_CAPACITY && cut.ends_with('…') && long.starts_with(cut.trim_end_matches('…')));
        assert_eq!(InlineText::from(long.as_str()), cut);
    }

    #[test]
    fn serialises_as_a_string() {
        let text = InlineText::from("heartbeat stale");
        let json = serde_json::to_string(&text).expect("serialise");
        assert_eq!(json, "\"heartbeat stale\"");
        assert_eq!(serde_json::from_str::<InlineText>(&json).expect("deserialise"), text);
    }
}
