//! Scans made before, played back in order: a folder of NIfTI volumes, or acquisitions handed in
//! one at a time as a recording is decoded. A replay ignores what a request asks for (the pattern was chosen when the
//! scan was made) and reports each scan's own metadata.

use super::{Acquisition, OctDevice, OctDeviceError, ScanMetadata, ScanRequest};
use nalgebra::Isometry3;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};

/// Where the played scans come from.
enum Source {
    /// Handed in one by one as a reader decodes them (a recording's volumes), so that only the
    /// scan being played is held.
    Feed(Receiver<Acquisition>),
    /// NIfTI files, read one per request.
    Files(VecDeque<PathBuf>),
}

/// Plays back recorded or real scans as an OCT device.
pub struct ReplayOct {
    source: Source,
    played: usize,
}

/// The scan sidecar of a replayed NIfTI volume `NAME.nii` or `NAME.nii.gz`: `NAME.scan.json`, a
/// [`ScanMetadata`] (optional; without it the volume is taken as scanned in frame O, numbered by
/// its place in the replay).
pub fn scan_sidecar_path(volume: &Path) -> PathBuf {
    let name = volume.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = nifti_stem(&name).unwrap_or(&name);
    volume.with_file_name(format!("{stem}.scan.json"))
}

/// Whether `path` names a NIfTI volume (`*.nii`, `*.nii.gz`).
pub fn is_nifti(path: &Path) -> bool {
    path.file_name().is_some_and(|n| nifti_stem(&n.to_string_lossy()).is_some())
}

/// `NAME` of `NAME.nii` / `NAME.nii.gz`; `None` for any other file.
fn nifti_stem(name: &str) -> Option<&str> {
    name.strip_suffix(".nii.gz").or_else(|| name.strip_suffix(".nii"))
}

impl ReplayOct {
    /// A replay played as its feed hands it scans (at most `capacity` waiting); a request with
    /// nothing fed is refused as exhausted.
    pub fn fed(capacity: usize) -> (SyncSender<Acquisition>, Self) {
        let (feed, scans) = sync_channel(capacity.max(1));
        (feed, Self { source: Source::Feed(scans), played: 0 })
    }

    /// Play the `*.nii` and `*.nii.gz` volumes of `folder` in file-name order, each with its
    /// volume sidecar (`perception::io`) and its optional scan sidecar ([`scan_sidecar_path`]).
    pub fn from_folder(folder: &Path) -> Result<Self, OctDeviceError> {
        let refuse = |message: String| OctDeviceError::Replay { file: folder.to_path_buf(), message };
        let entries = std::fs::read_dir(folder).map_err(|e| refuse(e.to_string()))?;
        let mut files = Vec::new();
        for entry in entries {
            let path = entry.map_err(|e| refuse(e.to_string()))?.path();
            if is_nifti(&path) {
                files.push(path);
            }
        }
        if files.is_empty() {
            return Err(refuse("no *.nii or *.nii.gz volumes in the folder".into()));
        }
        files.sort();
        Ok(Self { source: Source::Files(files.into()), played: 0 })
    }

    /// Scans still to play, where known ahead (not for a fed replay).
    pub fn scans_left(&self) -> Option<usize> {
        match &self.source {
            Source::Files(queue) => Some(queue.len()),
            Source::Feed(_) => None,
        }
    }

    /// The file the next request plays (a folder replay only).
    pub fn next_file(&self) -> Option<&Path> {
        match &self.source {
            Source::Files(queue) => queue.front().map(PathBuf::as_path),
            Source::Feed(_) => None,
        }
    }
}

/// The acquisition of one NIfTI volume and its sidecars, the `played`-th of its replay.
fn read_scan_file(path: &Path, played: usize) -> Result<Acquisition, OctDeviceError> {
    let refuse = |file: &Path, message: String| OctDeviceError::Replay { file: file.to_path_buf(), message };
    let volume = perception::io::read_nifti(path).map_err(|e| refuse(path, e.to_string()))?;
    let side = scan_sidecar_path(path);
    let scan = match std::fs::read_to_string(&side) {
        Ok(text) => serde_json::from_str::<ScanMetadata>(&text).map_err(|e| refuse(&side, format!("not a scan sidecar: {e}")))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => ScanMetadata {
            sequence: played as u64 + 1,
            started_at: volume.meta.acquired_at - volume.meta.acquisition_time,
            ended_at: volume.meta.acquired_at,
            scan_range: volume.meta.scan_range,
            pattern_in_o: Isometry3::identity(),
            distortion: volume.meta.distortion,
        },
        Err(e) => return Err(refuse(&side, e.to_string())),
    };
    Ok(Acquisition::new(volume, scan).0)
}

impl OctDevice for ReplayOct {
    fn acquire(&mut self, _request: &ScanRequest) -> Result<Acquisition, OctDeviceError> {
        let acquisition = match &mut self.source {
            Source::Feed(scans) => scans.try_recv().ok(),
            Source::Files(queue) => match queue.pop_front() {
                Some(path) => Some(read_scan_file(&path, self.played)?),
                None => None,
            },
        };
        let acquisition = acquisition.ok_or(OctDeviceError::Exhausted { played: self.played })?;
        self.played += 1;
        Ok(acquisition)
    }
}
