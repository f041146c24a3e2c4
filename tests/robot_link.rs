//! The robot over a real link: `subretinal robot-server` in its own process on loopback, the
//! client adapter, and a proxy in between that drops, delays, reorders, duplicates, corrupts,
//! replays and forges datagrams at set rates (the catalogue's link.* faults). What is asserted
//! comes from the server's own counters and its executed-command log, the run's summary and its
//! recording — never from what the client believes it sent.

use devices::link::chaos::{ChaosAction, ChaosProxy, ChaosRates, FORGED_COMMAND_SEQ};
use devices::link::{ClientOptions, LinkClient, LinkKey, SessionMode};
use devices::{MotionMode, MotorCommand, MotorVector, RobotParams};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
mod common;

const BIN: &str = env!("CARGO_BIN_EXE_subretinal");

// The tests of this file run one at a time (`common::one_at_a_time`): two of them measure
// wall-clock reactions, which the others' thousands of loopback exchanges on the same two cores
// would delay.
use common::one_at_a_time;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-link-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn write_key(dir: &Path) -> PathBuf {
    let path = dir.join("link.key");
    std::fs::write(&path, LinkKey::generate_hex()).expect("key file");
    path
}

/// A `robot-server` process on an ephemeral loopback port.
struct Server {
    child: Child,
    addr: SocketAddr,
    stats: PathBuf,
    log: PathBuf,
}

impl Server {
    fn start(dir: &Path, key: &Path) -> Server {
        let (stats, log) = (dir.join("server-stats.json"), dir.join("commands.log"));
        let mut child = Command::new(BIN)
            .args(["robot-server", "--listen", "127.0.0.1:0", "--key"])
            .arg(key)
            .arg("--stats")
            .arg(&stats)
            .arg("--command-log")
            .arg(&log)
            .stderr(Stdio::piped())
            .spawn()
            .expect("robot-server starts");
        let mut stderr = BufReader::new(child.stderr.take().expect("stderr"));
        let mut line = String::new();
        stderr.read_line(&mut line).expect("the server announces its address");
        let addr = line.trim().rsplit(' ').next().and_then(|a| a.parse().ok()).unwrap_or_else(|| panic!("no address in {line:?}"));
        // Keep reading its stderr so that its last words never meet a closed pipe.
        std::thread::spawn(move || {
            for line in stderr.lines().map_while(Result::ok) {
                eprintln!("{line}");
            }
        });
        Server { child, addr, stats, log }
    }

    /// SIGTERM, then the counters it wrote.
    fn terminate(mut self) -> serde_json::Value {
        // SAFETY: signalling our own child process by its id.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let status = self.child.wait().expect("server exits");
        assert!(status.success(), "robot-server exit status {status}");
        serde_json::from_str(&std::fs::read_to_string(&self.stats).expect("stats written on SIGTERM")).expect("stats JSON")
    }
}

/// One executed command from the server's log.
#[derive(Debug, Clone, PartialEq)]
struct Executed {
    session: String,
    step_seq: u64,
    command_seq: u64,
    mode: String,
    setpoint: [f64; 5],
}

fn parse_log_line(line: &str) -> Executed {
    let f: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(f.len(), 10, "log line {line:?}");
    Executed {
        session: f[0].to_string(),
        step_seq: f[1].parse().expect("step seq"),
        command_seq: f[2].parse().expect("command seq"),
        mode: f[4].to_string(),
        setpoint: std::array::from_fn(|i| f[5 + i].parse().expect("setpoint")),
    }
}

/// Reads the lines a growing log file gained since the last call.
struct LogTail {
    file: Option<std::fs::File>,
    partial: String,
}

impl LogTail {
    fn new() -> Self {
        Self { file: None, partial: String::new() }
    }

    fn read(&mut self, path: &Path) -> Vec<String> {
        if self.file.is_none() {
            self.file = std::fs::File::open(path).ok();
        }
        let Some(file) = self.file.as_mut() else { return Vec::new() };
        let mut text = String::new();
        let _ = file.read_to_string(&mut text);
        self.partial.push_str(&text);
        let mut lines: Vec<String> = self.partial.split('\n').map(String::from).collect();
        self.partial = lines.pop().unwrap_or_default();
        lines
    }
}

fn catalogue_fault(id: &str) -> subretinal::campaign::faults::FaultDefinition {
    let def = subretinal::campaign::faults::FaultCatalogue::builtin().get(id).cloned().unwrap_or_else(|| panic!("{id} catalogued"));
    assert!(def.link, "{id} is a link fault");
    def
}

fn stat(stats: &serde_json::Value, key: &str) -> u64 {
    stats[key].as_u64().unwrap_or_else(|| panic!("stats has no {key}: {stats}"))
}

/// Through a proxy with every link fault at a few per cent in both directions, the server
/// executes only commands the client sent, each once and in order; its counters account for
/// every corrupted and forged datagram; the client drops every forged and corrupt report.
#[test]
fn no_forged_replayed_or_corrupt_command_is_ever_executed() {
    let _serial = one_at_a_time();
    let dir = scratch("chaos");
    let key_path = write_key(&dir);
    let server = Server::start(&dir, &key_path);
    // The catalogue's rates for its link faults; loss, delay and duplication at the same rate.
    let rate = |id: &str| catalogue_fault(id).params["rate"];
    let rates = ChaosRates::default()
        .with(ChaosAction::Drop, 0.03)
        .with(ChaosAction::Delay, 0.03)
        .with(ChaosAction::Reorder, rate("link.reorder"))
        .with(ChaosAction::Duplicate, 0.03)
        .with(ChaosAction::Corrupt, rate("link.corrupt"))
        .with(ChaosAction::Replay, rate("link.replay"))
        .with(ChaosAction::Forge, rate("link.forge"));
    let proxy = ChaosProxy::start(server.addr, rates, 11).expect("proxy starts");
    let key = LinkKey::load(&key_path).expect("key");
    let options = ClientOptions {
        mode: SessionMode::Stepped,
        reset_simulator: Some(1),
        reply_timeout: Duration::from_millis(5),
        lost_after_exchanges: RobotParams::builtin().link.lost_after_exchanges,
        degraded_timeout: Duration::from_millis(5),
        handshake_timeout: Duration::from_secs(5),
    };
    let mut client = LinkClient::connect(proxy.addr, &key, options).expect("session through the proxy");
    let home = RobotParams::builtin().home_motors();
    let mut sent = BTreeMap::new();
    let exchanges = 4000u64;
    for k in 1..=exchanges {
        let setpoint = home + MotorVector::repeat(k as f64 * 1e-8);
        let command = MotorCommand { seq: k, time: k as f64 * 1e-3, setpoint, mode: MotionMode::Rcm };
        sent.insert(k, setpoint);
        devices::robot::poll_ready(devices::Robot::send_command(&mut client, &command)).expect("ready").expect("queued");
        client.queue_advance(1e-3);
        let _ = client.exchange();
    }
    std::thread::sleep(Duration::from_millis(20));
    let (up, down) = proxy.stop();
    let log_path = server.log.clone();
    let stats = server.terminate();
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    let c = client.stats();
    println!("proxy to server {up:?}\nproxy to client {down:?}\nserver {stats}\nclient {c:?}");

    let executed: Vec<Executed> = log.lines().map(parse_log_line).collect();
    assert_eq!(executed.len() as u64, stat(&stats, "commands_executed"));
    assert!(executed.len() as u64 > exchanges * 8 / 10, "only {} of {exchanges} commands got through", executed.len());
    for pair in executed.windows(2) {
        assert!(pair[1].step_seq > pair[0].step_seq, "step {} executed after step {}", pair[1].step_seq, pair[0].step_seq);
        assert!(pair[1].command_seq > pair[0].command_seq, "command {} executed after {}", pair[1].command_seq, pair[0].command_seq);
    }
    for e in &executed {
        assert!(e.command_seq < FORGED_COMMAND_SEQ, "a forged command was executed: {e:?}");
        let expected = sent.get(&e.command_seq).unwrap_or_else(|| panic!("executed a command the client never sent: {e:?}"));
        assert_eq!(e.setpoint, <[f64; 5]>::from(*expected), "command {} executed with other setpoints than sent", e.command_seq);
    }
    // The counters account for what the proxy did to the server-bound traffic.
    assert_eq!(stat(&stats, "forged"), up.forged, "forged datagrams counted");
    assert_eq!(stat(&stats, "corrupt"), up.corrupted, "corrupted datagrams counted");
    let seq_drops = stat(&stats, "duplicate") + stat(&stats, "out_of_order") + stat(&stats, "stale");
    assert!(seq_drops >= up.duplicated + up.replayed, "{seq_drops} sequence drops for {} duplicates and {} replays", up.duplicated, up.replayed);
    assert!(up.forged > 50 && up.corrupted > 50 && up.replayed > 50 && up.reordered > 50, "the proxy injected too little: {up:?}");
    // And the client's for the reports.
    assert!(c.forged <= down.forged && c.forged + 5 >= down.forged, "client counted {} of {} forged reports", c.forged, down.forged);
    assert!(c.corrupt <= down.corrupted && c.corrupt + 5 >= down.corrupted, "client counted {} of {} corrupted reports", c.corrupt, down.corrupted);
    // An exchange is lost to a dropped, held-back, corrupted or forged datagram either way, or to
    // a reply later than the 5 ms timeout (delays are 0.5-3 ms, but a loaded machine adds its
    // own): the link recovers after each, so the losses stay within what was injected plus a
    // tenth of the exchanges.
    let injected = |i: &devices::link::chaos::Injected| i.dropped + i.reordered + i.corrupted + i.forged;
    let attributable = injected(&up) + injected(&down);
    assert!(
        c.replies_lost > 0 && c.replies_lost <= attributable + exchanges / 10,
        "{} lost exchanges for {attributable} injected losses in {exchanges}",
        c.replies_lost
    );
}

/// The robot behind the server, stepped, gives the in-process lockstep run's digest: one
/// exchange per cycle carries exactly what the engine told the simulator, in order, including
/// the simulated hardware's faults.
#[test]
fn stepped_run_over_the_link_gives_the_lockstep_digest() {
    let _serial = one_at_a_time();
    let dir = scratch("digest");
    let key_path = write_key(&dir);
    let server = Server::start(&dir, &key_path);
    let key = LinkKey::load(&key_path).expect("key");
    for faults in [&[][..], &["encoder.bias@phase=insertion+1.0"][..]] {
        let config = common::builtin_config("nominal", 2, faults);
        let link = &config.robot.link;
        let options = ClientOptions {
            mode: SessionMode::Stepped,
            reset_simulator: Some(config.seed),
            reply_timeout: Duration::from_secs_f64(link.stepped_reply_timeout_ms * 1e-3),
            lost_after_exchanges: link.lost_after_exchanges,
            degraded_timeout: Duration::from_millis(1),
            handshake_timeout: Duration::from_secs(5),
        };
        let client = LinkClient::connect(server.addr, &key, options).expect("session");
        let sink = subretinal::control_core::engine::NullSink;
        let mode = subretinal::control_core::procedure::RunMode::LOCKSTEP;
        let linked = subretinal::control_core::procedure::run_procedure_with(&config, &sink, &mut |_| true, &mut |_| false, mode, Some(client.into()))
            .expect("linked run")
            .summary;
        let local = subretinal::control_core::procedure::run_quiet(&config).expect("lockstep run");
        let l = linked.link.expect("link stats in the summary");
        println!(
            "{faults:?}: {} over the link in {:.1} s wall ({} exchanges, {} lost), digest {}",
            linked.outcome, linked.wall_s, l.exchanges, l.replies_lost, linked.digest
        );
        assert_eq!(l.replies_lost, 0);
        assert_eq!(linked.outcome, local.outcome);
        assert_eq!(linked.digest, local.digest, "with faults {faults:?}");
        assert_eq!(linked.cycles, local.cycles);
        assert_eq!(
            linked.trips.iter().map(|t| (&t.requirement, t.cycle)).collect::<Vec<_>>(),
            local.trips.iter().map(|t| (&t.requirement, t.cycle)).collect::<Vec<_>>()
        );
    }
    let stats = server.terminate();
    assert_eq!(stat(&stats, "sessions_opened"), 2);
    assert_eq!(stat(&stats, "forged") + stat(&stats, "corrupt"), 0);
}

/// `kill -9` of the server during the insertion: the client reports the link lost after
/// `link.lost_after_exchanges` exchanges without a report (specs/robot.toml, 3), the watchdog
/// trips on SR-TIMING at once, and the run ends aborted with a complete summary.json and
/// recording.
#[test]
fn server_killed_mid_insertion_client_trips_and_aborts_cleanly() {
    let _serial = one_at_a_time();
    let dir = scratch("server-kill");
    let key_path = write_key(&dir);
    let mut server = Server::start(&dir, &key_path);
    let out = dir.join("run");
    let mut client = Command::new(BIN)
        .args(["run", "--scenario", "nominal", "--seed", "3", "--robot-link"])
        .arg(format!("udp://{}", server.addr))
        .arg("--key")
        .arg(&key_path)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .spawn()
        .expect("client run starts");
    let mut tail = LogTail::new();
    let started = Instant::now();
    let mut insertion_commands = 0;
    while insertion_commands < 300 {
        assert!(started.elapsed() < Duration::from_secs(120), "the run never reached the insertion");
        assert!(client.try_wait().expect("client").is_none(), "the client ended before the insertion");
        insertion_commands += tail.read(&server.log).iter().filter(|l| parse_log_line(l).mode == "insertion").count();
        std::thread::sleep(Duration::from_millis(5));
    }
    server.child.kill().expect("kill -9 the server");
    server.child.wait().expect("reaped");
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(status) = client.try_wait().expect("client") {
            break status;
        }
        assert!(Instant::now() < deadline, "the client did not finish after the server died");
        std::thread::sleep(Duration::from_millis(20));
    };
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary.json")).expect("JSON");
    // The documented exit status of the ending: 3 aborted safely, 4 e-stop (README).
    let expected = if summary["final_state"] == "estop" { 4 } else { 3 };
    assert_eq!(status.code(), Some(expected), "client exit {status}, final state {}", summary["final_state"]);
    println!("{}", serde_json::to_string_pretty(&summary["trips"]).unwrap_or_default());
    assert_eq!(summary["outcome"], "aborted");
    assert_eq!(summary["safe_state_reached"], true);
    let def = catalogue_fault("server.kill");
    let trip = &summary["trips"][0];
    assert_eq!(trip["requirement"], def.detected_by[0].as_str(), "first trip {trip}");
    let limits = safety::Limits::builtin();
    let period = 1.0 / limits.control.rate_hz;
    let age = trip["measured"].as_f64().expect("measured state age");
    let cycles = (age / period).round() as u64;
    // The client reports the link lost after this many exchanges without a report.
    let bound = u64::from(RobotParams::builtin().link.lost_after_exchanges);
    println!("tripped {cycles} cycles ({:.1} ms) after the last state report (bound {bound} cycles, catalogue {} ms)", age * 1e3, def.max_latency_ms);
    assert!(cycles <= bound, "SR-TIMING tripped {cycles} cycles after the last report, bound {bound}");
    assert!(trip["message"].as_str().is_some_and(|m| m.contains("link lost")), "tripped on the lost link: {trip}");
    assert!(age * 1e3 <= def.max_latency_ms + 1e-6, "{:.2} ms after the last report, catalogue allows {} ms", age * 1e3, def.max_latency_ms);
    assert!(summary["link"]["replies_lost"].as_u64().expect("link stats") >= cycles);
    let recording = subretinal::recording::read_recording(&out.join("run.mcap")).expect("recording readable");
    assert!(recording.is_complete(), "recording truncated: {:?}", recording.truncated);
    assert_eq!(recording.summary.as_ref().expect("summary in the recording")["outcome"], "aborted");
    assert!(recording.trips.iter().any(|t| t.requirement.as_str() == "SR-TIMING"));
}

/// `kill -9` of a wall-clock client: the server's own watchdog holds the motors within its
/// command timeout (specs/robot.toml) plus its 1 ms wait, and reports the hold.
#[test]
fn client_killed_server_holds_within_its_timeout() {
    let _serial = one_at_a_time();
    let dir = scratch("client-kill");
    let key_path = write_key(&dir);
    let server = Server::start(&dir, &key_path);
    let mut client = Command::new(BIN)
        .args(["run", "--scenario", "nominal", "--realtime", "--no-recording", "--robot-link"])
        .arg(format!("udp://{}", server.addr))
        .arg("--key")
        .arg(&key_path)
        .arg("--out")
        .arg(dir.join("run"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("client.stderr")).expect("client's stderr file"))
        .stdin(Stdio::null())
        .spawn()
        .expect("client run starts");
    let mut tail = LogTail::new();
    let started = Instant::now();
    let mut executed = 0;
    // A second of commands (or the whole run, should the wall-clock client end sooner).
    while executed < 1000 && started.elapsed() < Duration::from_secs(30) && client.try_wait().expect("client").is_none() {
        executed += tail.read(&server.log).len();
        std::thread::sleep(Duration::from_millis(10));
    }
    if executed < 100 {
        let status = client.try_wait().ok().flatten();
        let stderr = std::fs::read_to_string(dir.join("client.stderr")).unwrap_or_default();
        panic!("only {executed} commands executed; the client ended by itself ({status:?}):\n{stderr}");
    }
    let _ = client.kill();
    client.wait().expect("reaped");
    std::thread::sleep(Duration::from_millis(100));
    let stats = server.terminate();
    let holds = stats["holds"].as_array().expect("holds");
    println!("holds {holds:?}");
    assert_eq!(holds.len(), 1, "one hold: {holds:?}");
    assert_eq!(holds[0]["reason"], "command_timeout");
    let timeout = RobotParams::builtin().link.command_timeout_ms;
    let silence = holds[0]["silence_ms"].as_f64().expect("silence");
    // The server waits for datagrams with a 1 ms ppoll and checks its watchdog after each wait:
    // on the quiet 2-vCPU development machine the hold comes 0.3-0.4 ms after the timeout; the
    // allowance of one more timeout is for a loaded one.
    assert!(silence > timeout && silence <= 2.0 * timeout, "held after {silence:.2} ms of silence (timeout {timeout} ms)");
}

/// `specs/campaigns/link.toml` plans every catalogued link fault, and all its runs go over the
/// link.
#[test]
fn the_link_campaign_covers_every_link_fault_over_the_link() {
    let _serial = one_at_a_time();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("specs/campaigns/link.toml");
    let text = std::fs::read_to_string(&path).expect("link.toml");
    let catalogue = subretinal::campaign::faults::FaultCatalogue::builtin();
    let runs = subretinal::campaign::plan::CampaignFile::parse(&path, &text).expect("parses").expand(&path, &catalogue).expect("expands");
    assert!(runs.iter().all(|r| r.robot_link), "every run over the link");
    for def in catalogue.fault.iter().filter(|d| d.link) {
        assert!(runs.iter().any(|r| r.fault.as_ref().is_some_and(|f| f.id == def.id)), "{} is in the link campaign", def.id);
    }
    assert!(runs.iter().any(|r| r.fault.is_none()), "fault-free runs over the link");
}

/// Campaign runs over the loopback link: forged datagrams during the insertion are refused by
/// the tag (the client counts them; the server executes only the client's commands, in order)
/// and the run completes; a server that dies in the insertion is caught by SR-TIMING within the
/// catalogue's latency (the link declared lost after `link.lost_after_exchanges` exchanges) and
/// the run ends in a safe state.
#[test]
fn campaign_runs_over_the_link_refuse_forgeries_and_catch_a_dead_server() {
    let _serial = one_at_a_time();
    let catalogue = subretinal::campaign::faults::FaultCatalogue::builtin();
    let base = common::builtin_config("nominal", 4, &[]);
    let twins = subretinal::cli::campaign::TwinTrajectories::default();
    let planned = |spec: &str| subretinal::campaign::plan::PlannedRun {
        case_id: spec.into(),
        scenario: None,
        fault: Some(subretinal::campaign::faults::FaultSpec::parse(spec, &catalogue).expect("fault spec")),
        seed: 4,
        expect: None,
        robot_link: true,
    };
    let runs = [planned("link.forge:rate=0.2@phase=insertion+2"), planned("server.kill@phase=insertion+3")];
    let results: Vec<_> = std::thread::scope(|s| {
        let handles: Vec<_> = runs.iter().map(|run| s.spawn(|| subretinal::cli::campaign::execute(run, &base, &catalogue, &twins))).collect();
        handles.into_iter().map(|h| h.join().expect("no panic").expect("run executes")).collect()
    });
    let (forged, forged_judgement) = &results[0];
    println!("forge: {:?} {forged_judgement:?}", forged.link);
    assert!(forged_judgement.pass, "forged datagrams: {forged_judgement:?}");
    assert_eq!(forged.outcome, subretinal::control_core::procedure::Outcome::Done);
    assert!(forged.link.expect("link stats").forged > 20, "the client refused the forged reports");
    let (killed, killed_judgement) = &results[1];
    println!("kill: {:?}", killed.trips.first());
    assert!(killed_judgement.pass, "dead server: {killed_judgement:?}");
    assert_eq!(killed_judgement.detecting_requirement.map(|r| r.as_str()), Some("SR-TIMING"));
    let lost_after = f64::from(RobotParams::builtin().link.lost_after_exchanges);
    assert!(killed_judgement.latency_ms.expect("latency") <= lost_after + 1e-6, "{killed_judgement:?}");
    assert_eq!(killed.outcome, subretinal::control_core::procedure::Outcome::Aborted);
    assert!(killed_judgement.safe_state_reached);
}
