//! Ctrl-C (SIGINT) and SIGTERM: finish the recording instead of dying with half a file.
//!
//! The handler only sets an atomic flag (all a signal handler may safely do). The writer thread
//! polls it: it writes what is queued, finishes the MCAP file (summary, footer) and, unless
//! [`super::RecorderOptions::exit_on_ctrlc`] is false, exits the process with status 130. The run
//! loop may also poll [`ctrlc_requested`] to abort gracefully itself. The handler is installed
//! with `SA_RESETHAND`, so a second Ctrl-C kills the process the default way.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Whether SIGINT or SIGTERM arrived since [`install_ctrlc_flush`].
pub fn ctrlc_requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

#[cfg(unix)]
extern "C" fn on_signal(_signal: libc::c_int) {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Install the SIGINT/SIGTERM handler that makes running recorders flush and finish their file.
#[cfg(unix)]
pub fn install_ctrlc_flush() -> super::Result<()> {
    // SAFETY: a zeroed sigaction is a valid initial value; the handler only touches an atomic.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        action.sa_flags = libc::SA_RESETHAND | libc::SA_RESTART;
        libc::sigemptyset(&mut action.sa_mask);
        for signal in [libc::SIGINT, libc::SIGTERM] {
            if libc::sigaction(signal, &action, std::ptr::null_mut()) != 0 {
                return Err(super::RecordingError::Signal(std::io::Error::last_os_error()));
            }
        }
    }
    Ok(())
}

/// Without POSIX signals there is nothing to install; the file is still finished when the
/// handles drop.
#[cfg(not(unix))]
pub fn install_ctrlc_flush() -> super::Result<()> {
    Ok(())
}
