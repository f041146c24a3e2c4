//! Keys of the robot link: the shared secret in the key file, and the per-session keys derived
//! from it with HKDF-SHA256 (RFC 5869).
//!
//! Why HKDF over both nonces: each session gets a fresh key even when one side's randomness is
//! weak, a datagram recorded in one session fails the tag check in every other (no cross-session
//! replay), and the key file's secret itself never tags session traffic. HMAC-SHA256 is the MAC
//! (RFC 2104, the `hmac` and `sha2` crates): well studied, fast enough for 1 kHz (about 1 µs a
//! datagram), and free of the nonce-reuse pitfalls of GCM or Poly1305 under a shared key.

use hmac::{Hmac, Mac as _};
use sha2::Sha256;
use std::path::Path;

type HmacSha256 = Hmac<Sha256>;

/// Shortest secret a key file may hold (bytes): HMAC-SHA256's full strength.
pub const MIN_KEY_LEN: usize = 32;
const MAX_KEY_LEN: usize = 1024;

/// Why a key file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("{path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}: the key must be hex digits (two per byte), {MIN_KEY_LEN} to {MAX_KEY_LEN} bytes; {reason}")]
    Format { path: String, reason: String },
}

/// The shared secret of a key file.
#[derive(Clone)]
pub struct LinkKey {
    secret: Vec<u8>,
}

impl std::fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LinkKey({} bytes)", self.secret.len())
    }
}

impl LinkKey {
    /// Read a key file: hex digits, whitespace ignored, `#` comments to the end of a line.
    pub fn load(path: &Path) -> Result<Self, KeyError> {
        let text = std::fs::read_to_string(path).map_err(|source| KeyError::Read { path: path.display().to_string(), source })?;
        Self::from_hex(&text).map_err(|reason| KeyError::Format { path: path.display().to_string(), reason })
    }

    /// Parse the key file's text.
    pub fn from_hex(text: &str) -> Result<Self, String> {
        let digits: Vec<u8> = text.lines().flat_map(|l| l.split('#').next().unwrap_or("").bytes()).filter(|b| !b.is_ascii_whitespace()).collect();
        if digits.len() % 2 != 0 {
            return Err(format!("found {} hex digits, an odd number", digits.len()));
        }
        let mut secret = Vec::with_capacity(digits.len() / 2);
        for pair in digits.chunks(2) {
            let hex = |b: u8| (b as char).to_digit(16).ok_or_else(|| format!("`{}` is not a hex digit", b as char));
            secret.push((hex(pair[0])? * 16 + hex(pair[1])?) as u8);
        }
        Self::from_bytes(&secret)
    }

    pub fn from_bytes(secret: &[u8]) -> Result<Self, String> {
        if !(MIN_KEY_LEN..=MAX_KEY_LEN).contains(&secret.len()) {
            return Err(format!("found {} bytes", secret.len()));
        }
        Ok(Self { secret: secret.to_vec() })
    }

    /// A fresh random key as key-file text (operating system randomness).
    pub fn generate_hex() -> String {
        let bytes: [u8; 32] = rand::random();
        bytes.iter().map(|b| format!("{b:02x}")).collect::<String>() + "\n"
    }

    /// The key that tags session requests (hellos), before any session exists.
    pub fn hello_key(&self) -> SessionKey {
        SessionKey::new(hkdf(&[], &self.secret, &[b"subretinal link v1 hello"]))
    }

    /// The key of session `session` opened with these nonces.
    pub fn derive_session(&self, session: u64, client_nonce: &[u8; 16], server_nonce: &[u8; 16]) -> SessionKey {
        let mut salt = [0u8; 32];
        salt[..16].copy_from_slice(client_nonce);
        salt[16..].copy_from_slice(server_nonce);
        SessionKey::new(hkdf(&salt, &self.secret, &[b"subretinal link v1 session", &session.to_le_bytes()]))
    }
}

/// HKDF-SHA256 (RFC 5869) for one 32-byte output block: extract, then expand `info`.
fn hkdf(salt: &[u8], ikm: &[u8], info: &[&[u8]]) -> [u8; 32] {
    let mut extract = HmacSha256::new_from_slice(if salt.is_empty() { &[0u8; 32] } else { salt }).expect("HMAC takes any key length");
    extract.update(ikm);
    let prk = extract.finalize().into_bytes();
    let mut expand = HmacSha256::new_from_slice(&prk).expect("HMAC takes any key length");
    for part in info {
        expand.update(part);
    }
    expand.update(&[1]);
    expand.finalize().into_bytes().into()
}

/// A MAC key: tags and verifies datagrams (HMAC-SHA256, no allocation).
#[derive(Clone)]
pub struct SessionKey {
    mac: HmacSha256,
}

impl std::fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SessionKey(..)")
    }
}

/// Tagging and verification (implemented by [`SessionKey`]).
pub trait Mac {
    fn tag(&self, bytes: &[u8]) -> [u8; 32];
    /// Constant-time comparison of `tag` with the tag of `bytes`.
    fn verify(&self, bytes: &[u8], tag: &[u8]) -> bool;
}

impl SessionKey {
    fn new(key: [u8; 32]) -> Self {
        Self { mac: HmacSha256::new_from_slice(&key).expect("HMAC takes any key length") }
    }
}

impl Mac for SessionKey {
    fn tag(&self, bytes: &[u8]) -> [u8; 32] {
        let mut mac = self.mac.clone();
        mac.update(bytes);
        mac.finalize().into_bytes().into()
    }

    fn verify(&self, bytes: &[u8], tag: &[u8]) -> bool {
        let mut mac = self.mac.clone();
        mac.update(bytes);
        mac.verify_slice(tag).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RFC 5869 test case 1 (first 32 bytes of the OKM).
    #[test]
    fn hkdf_matches_rfc5869() {
        let ikm = [0x0bu8; 22];
        let salt: Vec<u8> = (0u8..=0x0c).collect();
        let info: Vec<u8> = (0xf0u8..=0xf9).collect();
        let okm = hkdf(&salt, &ikm, &[&info]);
        let hex: String = okm.iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, "3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf");
    }

    #[test]
    fn key_file_text_is_checked() {
        assert!(LinkKey::from_hex(&"ab".repeat(32)).is_ok());
        assert!(LinkKey::from_hex(&format!("# lab key\n{}\n{}", "0f".repeat(16), "e1".repeat(16))).is_ok());
        assert!(LinkKey::from_hex(&"ab".repeat(31)).unwrap_err().contains("31 bytes"));
        assert!(LinkKey::from_hex("abc").unwrap_err().contains("odd"));
        assert!(LinkKey::from_hex(&"zz".repeat(32)).unwrap_err().contains("not a hex digit"));
    }

    #[test]
    fn sessions_get_distinct_keys() {
        let key = LinkKey::from_bytes(&[3; 32]).unwrap();
        let a = key.derive_session(1, &[1; 16], &[2; 16]).tag(b"x");
        let b = key.derive_session(2, &[1; 16], &[2; 16]).tag(b"x");
        let c = key.derive_session(1, &[1; 16], &[3; 16]).tag(b"x");
        assert!(a != b && a != c && b != c);
        assert_ne!(key.hello_key().tag(b"x"), a);
    }
}
