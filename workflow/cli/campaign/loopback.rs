//! Campaign runs over the robot link on loopback: a robot server on its own thread, a chaos
//! proxy in front of it, and the stepped client on the control thread. The catalogue's link
//! faults act on the proxy (`link.*`) and on the server (`server.kill`) through the run's
//! [`LinkFaultSwitches`]; after the run the server's executed-command log is audited, so a run
//! fails if one command ran that the client did not send, or one ran out of order.

use crate::control_core::orchestra::{LinkFaultSwitches, NetworkRobot};
use anyhow::{Context, Result};
use devices::link::chaos::{ChaosProxy, ChaosRates, CommandAudit};
use devices::link::{ClientOptions, LinkClient, LinkKey, RobotServer, ServerOptions, SessionMode};
use devices::RobotParams;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The executed-command log, kept in memory for the audit.
#[derive(Clone, Default)]
struct SharedLog(Arc<Mutex<Vec<u8>>>);

impl Write for SharedLog {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.0.lock().map_err(|_| std::io::Error::other("command log poisoned"))?.extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A robot server and a chaos proxy serving one campaign run.
pub struct LoopbackLink {
    server: std::thread::JoinHandle<(RobotServer, std::io::Result<()>)>,
    server_stop: Arc<AtomicBool>,
    proxy: ChaosProxy,
    log: SharedLog,
}

/// What the server's executed-command log says about a run.
#[derive(Debug, Clone)]
pub struct LinkRunReport {
    pub audit: CommandAudit,
}

impl LinkRunReport {
    /// Why the run fails on the link's evidence, if it does.
    pub fn failure(&self) -> Option<String> {
        let a = &self.audit;
        (!a.clean()).then(|| {
            format!(
                "the robot server executed {} forged and {} out-of-order commands ({} unreadable log lines)",
                a.forged_executed, a.out_of_order_executed, a.unreadable_lines
            )
        })
    }
}

impl LoopbackLink {
    /// Start the server and the proxy (no chaos until a fault switches it on) and open a
    /// stepped session through the proxy whose simulator starts from `seed`.
    pub fn start(robot: &RobotParams, seed: u64, rate_hz: f64) -> Result<(LoopbackLink, NetworkRobot)> {
        let key = LinkKey::from_bytes(&rand::random::<[u8; 32]>()).map_err(|e| anyhow::anyhow!("a random link key: {e}"))?;
        let log = SharedLog::default();
        let options = ServerOptions { params: robot.clone(), send_truth: true };
        let loopback = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
        let mut server = RobotServer::bind(loopback, key.clone(), options, Some(Box::new(log.clone()))).context("binding a loopback robot server")?;
        let addr = server.local_addr().context("the loopback server's address")?;
        let server_stop = Arc::new(AtomicBool::new(false));
        let stop = server_stop.clone();
        let server = std::thread::Builder::new()
            .name("robot-server".into())
            .spawn(move || {
                let result = server.run(&stop, None);
                (server, result)
            })
            .context("spawning the robot server thread")?;
        let proxy = ChaosProxy::start(addr, ChaosRates::default(), seed).context("starting the chaos proxy")?;
        let l = &robot.link;
        let client_options = ClientOptions {
            mode: SessionMode::Stepped,
            reset_simulator: Some(seed),
            reply_timeout: Duration::from_secs_f64(l.stepped_reply_timeout_ms * 1e-3),
            lost_after_exchanges: l.lost_after_exchanges,
            degraded_timeout: Duration::from_secs_f64(0.9 / rate_hz),
            handshake_timeout: Duration::from_secs_f64(l.handshake_timeout_ms * 1e-3),
        };
        let client = LinkClient::connect(proxy.addr, &key, client_options).context("opening the loopback robot link")?;
        let switches = LinkFaultSwitches { chaos: proxy.control.clone(), server_stop: server_stop.clone() };
        Ok((LoopbackLink { server, server_stop, proxy, log }, NetworkRobot::with_fault_switches(client, switches)))
    }

    /// Stop server and proxy; the audit of what the server executed.
    pub fn finish(self) -> Result<LinkRunReport> {
        self.server_stop.store(true, Ordering::SeqCst);
        self.proxy.stop();
        let (_, result) = self.server.join().map_err(|_| anyhow::anyhow!("the loopback robot server thread panicked"))?;
        result.context("the loopback robot server")?;
        let log = self.log.0.lock().map_err(|_| anyhow::anyhow!("command log poisoned"))?;
        let audit = CommandAudit::of_log(&String::from_utf8_lossy(&log));
        Ok(LinkRunReport { audit })
    }
}
