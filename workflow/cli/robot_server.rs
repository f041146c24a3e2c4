//! `subretinal robot-server`: the simulated robot in its own process behind the wire protocol
//! ([`devices::link::RobotServer`]), with its own command watchdog; counters to `--stats` (JSON)
//! on exit and on SIGTERM or SIGINT.

use anyhow::{Context, Result};
use devices::link::{LinkKey, RobotServer, ServerOptions, ServerStats};
use devices::RobotParams;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Debug, Clone, clap::Args)]
pub struct RobotServerArgs {
    /// Address to listen on, e.g. 127.0.0.1:7700.
    #[arg(long, required_unless_present = "new_key")]
    pub listen: Option<String>,
    /// The link's key file (hex, at least 32 bytes).
    #[arg(long, required_unless_present = "new_key")]
    pub key: Option<PathBuf>,
    /// Write the counters here as JSON on exit (also on SIGTERM/SIGINT).
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Append one line per executed command here: session, step sequence number, command
    /// sequence number, time, mode and the five setpoints (m).
    #[arg(long)]
    pub command_log: Option<PathBuf>,
    /// Leave the simulator's ground truth out of the state reports.
    #[arg(long)]
    pub no_truth: bool,
    /// Stop after this many seconds (default: run until SIGTERM).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Write a fresh random key file here and exit.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["listen", "key"])]
    pub new_key: Option<PathBuf>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

/// SIGTERM and SIGINT end the server loop (which then writes its stats) instead of the process.
fn install_stop_signals() -> Result<()> {
    // SAFETY: a zeroed sigaction is a valid initial value; the handler only stores an atomic.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::sigemptyset(&mut action.sa_mask);
        for signal in [libc::SIGINT, libc::SIGTERM] {
            if libc::sigaction(signal, &action, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error()).context("installing the SIGTERM handler");
            }
        }
    }
    Ok(())
}

fn write_stats(path: &Path, stats: &ServerStats) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(stats)?).with_context(|| format!("writing {}", path.display()))
}

/// The `robot-server` subcommand.
pub fn robot_server_cli(args: &RobotServerArgs, robot: &RobotParams) -> Result<()> {
    if let Some(path) = &args.new_key {
        if path.exists() {
            crate::bail_input!("--new-key {}: the file exists; refusing to overwrite a key", path.display());
        }
        std::fs::write(path, LinkKey::generate_hex()).with_context(|| format!("writing {}", path.display()))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).with_context(|| format!("chmod 600 {}", path.display()))?;
        }
        println!("wrote a new link key to {}", path.display());
        return Ok(());
    }
    let (Some(listen), Some(key_file)) = (&args.listen, &args.key) else { crate::bail_input!("--listen and --key are required") };
    let listen: std::net::SocketAddr = listen.parse().with_context(|| format!("--listen {listen}: expected HOST:PORT, e.g. 127.0.0.1:7700"))?;
    if let Some(s) = args.seconds {
        if !(s > 0.0 && s <= 86_400.0) {
            crate::bail_input!("--seconds {s}: must be in (0, 86400]");
        }
    }
    let key = LinkKey::load(key_file).context("--key")?;
    let log: Option<Box<dyn std::io::Write + Send>> = match &args.command_log {
        Some(path) => {
            let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
            Some(Box::new(std::io::BufWriter::new(file)))
        }
        None => None,
    };
    install_stop_signals()?;
    // The server is the robot's controller: its watchdog must act on time even on a loaded
    // host, so it runs real-time where permitted (it sleeps in its socket between datagrams).
    // (Set after the bind, so that the command log's writer thread stays an ordinary one.)
    let options = ServerOptions { params: robot.clone(), send_truth: !args.no_truth };
    let mut server = RobotServer::bind(listen, key, options, log).with_context(|| format!("binding {listen}"))?;
    let sched_fifo = crate::control_core::realtime::try_sched_fifo(70);
    eprintln!("robot-server: listening on {}", server.local_addr().map(|a| a.to_string()).unwrap_or_else(|_| listen.to_string()));
    server.stats.sched_fifo = sched_fifo;
    let deadline = args.seconds.map(|s| std::time::Instant::now() + std::time::Duration::from_secs_f64(s));
    let result = server.run(&STOP, deadline);
    if let Some(path) = &args.stats {
        write_stats(path, &server.stats)?;
    }
    result.context("robot-server: the socket failed")?;
    let s = &server.stats;
    eprintln!(
        "robot-server: {} sessions, {} steps, {} commands executed; dropped {} corrupt, {} forged, {} duplicate, {} out of order, {} stale; {} holds",
        s.sessions_opened,
        s.steps_accepted,
        s.commands_executed,
        s.corrupt,
        s.forged,
        s.duplicate,
        s.out_of_order,
        s.stale,
        s.holds.len()
    );
    Ok(())
}
