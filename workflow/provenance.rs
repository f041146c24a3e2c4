//! Where a result comes from: the commit of the tree it was made in and the SHA-256 of its
//! inputs. One definition for the run summary, the campaign files and the evidence report, so
//! that they never disagree on a commit or on "-dirty".

use sha2::{Digest, Sha256};
use std::path::Path;
use std::process::Command;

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

#[cfg(test)]
mod tests {
    use super::*;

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
