//! The robot over a real link: the wire protocol (docs/protocol.md), its keys, the robot server
//! that puts the simulated robot behind it, and the client adapter that implements
//! [`crate::Robot`] over UDP.
//!
//! Every datagram carries the protocol version, a session id, a strictly increasing sequence
//! number, its send time and an HMAC-SHA256 tag under a per-session key derived from the key
//! file (HKDF-SHA256 over both sides' nonces). Receivers drop and count what is corrupt, forged,
//! duplicated, out of order or stale; nothing unauthenticated or replayed is ever executed.

pub mod chaos;
pub mod client;
pub mod key;
pub mod protocol;
pub mod server;

pub use client::{ClientOptions, ClientStats, ConnectError, LinkClient};
pub use key::{KeyError, LinkKey, SessionKey};
pub use protocol::{DecodeError, SessionMode};
pub use server::{HoldEvent, HoldReason, RobotServer, ServerOptions, ServerStats};
