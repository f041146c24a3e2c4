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
pub mod window;

pub use client::{ClientOptions, ClientStats, ConnectError, LinkClient};
pub use key::{KeyError, LinkKey, SessionKey};
pub use protocol::{DecodeError, SessionMode};
pub use server::{HoldEvent, HoldReason, RobotServer, ServerOptions, ServerStats};

/// Wait at most `timeout` for a datagram on `socket` (true: one is ready). `ppoll(2)` times out on
/// a high-resolution timer, to the microsecond; a socket's own receive timeout counts in scheduler
/// ticks (4–10 ms on common kernels), too coarse for a 10 ms command watchdog or a reply deadline
/// of 0.9 ms.
pub(crate) fn wait_for_datagram(socket: &std::net::UdpSocket, timeout: std::time::Duration) -> bool {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd { fd: socket.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    let limit = libc::timespec { tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t, tv_nsec: timeout.subsec_nanos() as libc::c_long };
    // SAFETY: one valid pollfd and a valid timespec for the duration of the call; no signal mask.
    unsafe { libc::ppoll(&mut fd, 1, &limit, std::ptr::null()) > 0 }
}
