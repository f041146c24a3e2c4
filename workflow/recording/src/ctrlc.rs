//! SIGINT and SIGTERM: a safe abort of the run, then a finished recording — never half a file.
//!
//! The handler only counts signals in atomics (all a signal handler may safely do). The first
//! signal is the operator's abort: a run started with the workflow's `RunMode::abort_on_signal`
//! sees [`ctrlc_requested`] in its next control cycle and aborts (hold, retract when permitted),
//! then writes its summary and finishes the recording as usual. A second signal means "stop now":
//! the recorder's writer thread writes what is queued, finishes the MCAP file (summary section,
//! footer) and exits the process with 128 + the signal's number. Without a recorder the run's
//! own watcher exits on the second signal ([`exit_on_second_signal`]).

use std::sync::atomic::{AtomicI32, AtomicU32, Ordering};

static RECEIVED: AtomicU32 = AtomicU32::new(0);
static LAST_SIGNAL: AtomicI32 = AtomicI32::new(0);

/// Whether SIGINT or SIGTERM arrived since [`install_ctrlc_flush`].
pub fn ctrlc_requested() -> bool {
    RECEIVED.load(Ordering::SeqCst) >= 1
}

/// Whether a second SIGINT or SIGTERM arrived: finish the recording and exit at once.
pub fn second_signal() -> bool {
    RECEIVED.load(Ordering::SeqCst) >= 2
}

/// The name of the last signal received ("SIGINT", "SIGTERM"), or `None`.
pub fn last_signal_name() -> Option<&'static str> {
    #[cfg(unix)]
    {
        match LAST_SIGNAL.load(Ordering::SeqCst) {
            libc::SIGINT => Some("SIGINT"),
            libc::SIGTERM => Some("SIGTERM"),
            _ => None,
        }
    }
    #[cfg(not(unix))]
    {
        None
    }
}

/// The exit status of a process ended by the last signal: 128 + its number (130 for SIGINT).
pub fn signal_exit_status() -> i32 {
    128 + LAST_SIGNAL.load(Ordering::SeqCst).max(2)
}

#[cfg(unix)]
extern "C" fn on_signal(signal: libc::c_int) {
    LAST_SIGNAL.store(signal, Ordering::SeqCst);
    RECEIVED.fetch_add(1, Ordering::SeqCst);
}

/// Install the SIGINT/SIGTERM handler (idempotent). Signals are counted, not acted on: see the
/// module's documentation for what the first and the second one do.
#[cfg(unix)]
pub fn install_ctrlc_flush() -> super::Result<()> {
    // SAFETY: a zeroed sigaction is a valid initial value; the handler only touches atomics.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        action.sa_flags = libc::SA_RESTART;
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

/// A watcher thread that exits the process on the second signal, for runs without a recorder
/// (with one, the recorder's writer thread finishes the file first and exits itself).
pub fn exit_on_second_signal() {
    let _ = std::thread::Builder::new().name("signal-watch".into()).spawn(|| loop {
        if second_signal() {
            eprintln!("second {}: exiting now", last_signal_name().unwrap_or("signal"));
            std::process::exit(signal_exit_status());
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    });
}
