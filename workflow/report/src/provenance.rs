//! Where a result comes from: the commit of the tree it was made in and the SHA-256 of its
//! inputs. One definition for the run summary, the campaign files and the evidence report, so
//! that they never disagree on a commit or on "-dirty".

use sha2::{Digest, Sha256};
use std::path::Path;
use std::process::Command;
use std::time::{SystemTime, UNIX_EPOCH};

/// Why the commit could not be told.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{repo}: git {args}: {reason}")]
pub struct GitError {
    pub repo: String,
    pub args: String,
    pub reason: String,
}

/// SHA-256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

/// `git rev-parse HEAD` in `repo`, with `-dirty` appended when a tracked file differs from it
/// (`git status --porcelain --untracked-files=no`): results of a modified tree are not results
/// of the commit. Untracked files do not count — a build only sees them through a tracked file
/// that names them, and that file then shows as modified.
pub fn commit_of(repo: &Path) -> Result<String, GitError> {
    let git = |args: &[&str]| -> Result<String, GitError> {
        let error = |reason: String| GitError { repo: repo.display().to_string(), args: args.join(" "), reason };
        let out = Command::new("git").args(args).current_dir(repo).output().map_err(|e| error(format!("cannot run git: {e}")))?;
        if !out.status.success() {
            return Err(error(String::from_utf8_lossy(&out.stderr).trim().to_string()));
        }
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let head = git(&["rev-parse", "HEAD"])?.trim().to_owned();
    let dirty = !git(&["status", "--porcelain", "--untracked-files=no"])?.trim().is_empty();
    Ok(if dirty { format!("{head}-dirty") } else { head })
}

/// The commit of `repo` as the run summaries name theirs ([`commit_of`]), as a report error.
pub fn current_commit(repo: &Path) -> Result<String, crate::ReportError> {
    commit_of(repo).map_err(|e| crate::ReportError::Io { path: repo.to_owned(), reason: e.to_string() })
}

/// Current UTC time as RFC 3339 (seconds), without a date-time dependency.
pub fn now_rfc3339() -> String {
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil-from-days (H. Hinnant), valid for the Unix era.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// The commit of the tree in the working directory ([`commit_of`]), or "unknown" outside a git
/// checkout. Cached: it is asked once per process.
pub fn commit_id() -> String {
    static COMMIT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    COMMIT.get_or_init(|| commit_of(Path::new(".")).unwrap_or_else(|_| "unknown".to_string())).clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamp_is_rfc3339_utc() {
        let t = now_rfc3339();
        assert_eq!(t.len(), 20, "{t}");
        assert!(t.ends_with('Z') && &t[4..5] == "-" && &t[10..11] == "T", "{t}");
        assert!(t.as_str() >= "2024-01-01T00:00:00Z");
    }

    #[test]
    fn sha256_of_a_known_input() {
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn outside_a_checkout_the_commit_is_an_error_naming_the_folder() {
        let dir = std::env::temp_dir().join(format!("provenance-no-git-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let error = commit_of(&dir).expect_err("no checkout");
        assert!(error.to_string().contains(&dir.display().to_string()), "{error}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
