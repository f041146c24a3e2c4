//! The messages of chosen channels, in file order, through the same bounded record reader as
//! [`super::reader`] (a damaged file is an error at the damage, never an abort).

use super::bounded_records::BoundedRecords;
use super::{RecordingError, Result};
use mcap::records::Record;
use std::collections::HashMap;
use std::path::Path;

/// Call `visit(topic, log_time, body)` for every message on one of `topics`, in file order;
/// stops at the first error `visit` returns. A file that ends early is an error naming where.
pub fn visit_messages(path: &Path, topics: &[&str], mut visit: impl FnMut(&str, u64, &[u8]) -> Result<()>) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|source| RecordingError::File { action: "read", path: path.to_path_buf(), source })?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::NotARecording { path: path.to_path_buf() });
    }
    let mut channels: HashMap<u16, String> = HashMap::new();
    for record in BoundedRecords::new(&bytes) {
        match record.map_err(|e| RecordingError::Damaged(format!("{}: damaged or incomplete data: {e}", path.display())))? {
            Record::Channel(ch) if topics.contains(&ch.topic.as_str()) => {
                channels.insert(ch.id, ch.topic);
            }
            Record::Message { header, data } => {
                if let Some(topic) = channels.get(&header.channel_id) {
                    visit(topic, header.log_time, &data)?;
                }
            }
            Record::DataEnd(_) => break,
            _ => {}
        }
    }
    Ok(())
}
