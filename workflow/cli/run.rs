//! `subretinal run`: a full autonomous procedure on the built-in simulator (SPEC §7): approach,
//! trocar registration, RCM, calibration, approved insertion to the target depth, hold, retract —
//! in deterministic simulated time by default, recorded to MCAP.

use crate::campaign::faults::{FaultCatalogue, FaultSpec};
use crate::cli::exit_status::ExitStatus;
use crate::control_core::engine::{Engine, NullSink, RecordSink};
use crate::control_core::procedure::{run_procedure_with, RunConfig, RunMode, RunSummary};
use crate::scenario::Scenario;
use anyhow::{Context, Result};
use devices::{EyeParams, RobotParams};
use safety::Limits;
use std::io::BufRead;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (default: the built-in specs/scenarios/nominal_image.toml, the nominal
    /// insertion on the image pipeline); a bare name picks a built-in scenario (nominal,
    /// nominal_image, thin_retina, thick_retina, microcannula, microcannula_image, needle_41g,
    /// needle_41g_image, deep_target, shallow_target, loop_15ms).
    #[arg(long)]
    pub scenario: Option<String>,
    /// Seed of the simulated eye, motors and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory for summary.json and run.mcap.
    #[arg(long, default_value = "out/run")]
    pub out: PathBuf,
    /// Pace the control loop by the wall clock on a dedicated thread instead of simulated time;
    /// the devices run as async tasks behind bounded channels, Ctrl-C aborts the procedure safely.
    #[arg(long)]
    pub realtime: bool,
    /// Run the devices as async tasks behind bounded channels on simulated time (the same digest
    /// as the default in-line lockstep run, slower: it exists to show that).
    #[arg(long, conflicts_with = "realtime")]
    pub orchestrated: bool,
    /// Ask the operator to approve the insertion (and to acknowledge trips).
    #[arg(long)]
    pub interactive: bool,
    /// Inject a fault: ID[:key=value,...]@t=SECONDS or @phase=NAME+SECONDS (repeatable).
    #[arg(long = "fault")]
    pub faults: Vec<String>,
    /// Do not write run.mcap.
    #[arg(long)]
    pub no_recording: bool,
    /// Record every OCT volume whole (zstd-compressed) beside its pictures, so that nothing
    /// perception saw is lost (`reperceive` runs the pipeline on them again).
    #[arg(long, conflicts_with = "no_recording")]
    pub record_volumes: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Serve the recording's channels live over the Foxglove WebSocket protocol while the run
    /// goes on (Foxglove: Open connection → Foxglove WebSocket → ws://HOST:PORT; the layout
    /// specs/foxglove-layout.json). A viewer that cannot keep up loses messages, never the run.
    #[arg(long, value_name = "HOST:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765", conflicts_with = "no_recording")]
    pub live: Option<String>,
    /// With --live: start the procedure only once a viewer has connected.
    #[arg(long, requires = "live")]
    pub live_wait: bool,
    /// Where the depth and needle estimates come from, overriding the scenario's `perception`:
    /// `image` renders OCT volumes and runs the perception pipeline; `surrogate` takes the
    /// simulator's truth plus a seeded error model (fast, for large campaigns).
    #[arg(long, value_enum)]
    pub perception: Option<PerceptionArg>,
    /// Drive the robot of a robot server (`subretinal robot-server`) over the wire protocol,
    /// udp://HOST:PORT, instead of the in-process simulator: stepped (one exchange per control
    /// cycle, deterministic) by default, on the wall clock with --realtime.
    #[arg(long, value_name = "udp://ADDR", requires = "key")]
    pub robot_link: Option<String>,
    /// The link's key file (hex; `subretinal robot-server --new-key FILE` writes one).
    #[arg(long, value_name = "FILE", requires = "robot_link")]
    pub key: Option<PathBuf>,
}

/// Parse `udp://HOST:PORT`.
pub fn parse_link_address(arg: &str) -> Result<std::net::SocketAddr> {
    use std::net::ToSocketAddrs;
    let rest = arg.strip_prefix("udp://").with_context(|| format!("--robot-link {arg}: expected udp://HOST:PORT"))?;
    rest.to_socket_addrs()
        .with_context(|| format!("--robot-link {arg}: cannot resolve {rest}"))?
        .next()
        .with_context(|| format!("--robot-link {arg}: {rest} resolves to no address"))
}

/// Open the session of `--robot-link`: stepped, or paced by the wall clock at `rate_hz`.
fn connect_link(arg: &str, key_file: &Path, seed: u64, wall_clock: bool, rate_hz: f64, robot: &RobotParams) -> Result<devices::link::LinkClient> {
    use devices::link::{ClientOptions, LinkClient, LinkKey, SessionMode};
    use std::time::Duration;
    let addr = parse_link_address(arg)?;
    let key = LinkKey::load(key_file).context("--key")?;
    let l = &robot.link;
    // On the wall clock a report later than most of a period is a lost one (as in-process).
    let wall_deadline = Duration::from_secs_f64(0.9 / rate_hz);
    let options = ClientOptions {
        mode: if wall_clock { SessionMode::WallClock } else { SessionMode::Stepped },
        reset_simulator: Some(seed),
        reply_timeout: if wall_clock { wall_deadline } else { Duration::from_secs_f64(l.stepped_reply_timeout_ms * 1e-3) },
        lost_after_exchanges: l.lost_after_exchanges,
        degraded_timeout: wall_deadline,
        handshake_timeout: Duration::from_secs_f64(l.handshake_timeout_ms * 1e-3),
    };
    Ok(LinkClient::connect(addr, &key, options)?)
}

/// The scenario `run` uses without `--scenario`: the nominal insertion on the image pipeline.
pub const DEFAULT_RUN_SCENARIO: &str = "nominal_image";

/// Resolve `--scenario`: a path to a TOML file, or a built-in name.
pub fn load_scenario(arg: Option<&str>) -> Result<(Scenario, String, String)> {
    let name = arg.unwrap_or("nominal");
    let path = Path::new(name);
    if path.exists() || name.ends_with(".toml") {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading scenario {}", path.display()))?;
        let scenario = Scenario::from_toml_str(path, &text)?;
        return Ok((scenario, path.display().to_string(), text));
    }
    let (scenario, text) = Scenario::builtin(name).with_context(|| format!("no scenario file or built-in scenario named {name:?}"))?;
    Ok((scenario, format!("specs/scenarios/{name}.toml"), text.to_string()))
}

/// Ask on the terminal and wait at most `timeout_s` of wall time for the answer; no answer in
/// time is a no (lockstep runs, whose simulated time stands still meanwhile).
fn ask(question: &str, timeout_s: f64) -> bool {
    println!("{question} [y/N, {timeout_s:.0} s]");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        if std::io::stdin().lock().read_line(&mut line).is_ok() {
            let _ = tx.send(line);
        }
    });
    // Polled in slices so that SIGINT/SIGTERM (the operator's abort) is a no at once.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(timeout_s.max(0.0));
    loop {
        let slice = deadline.saturating_duration_since(std::time::Instant::now()).min(std::time::Duration::from_millis(50));
        match rx.recv_timeout(slice) {
            Ok(line) => return matches!(line.trim(), "y" | "Y" | "yes"),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) if crate::recording::ctrlc_requested() => {
                println!("{}: taken as no", crate::recording::last_signal_name().unwrap_or("signal"));
                return false;
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) if std::time::Instant::now() < deadline => {}
            Err(_) => {
                println!("no answer within {timeout_s:.0} s: taken as no");
                return false;
            }
        }
    }
}

/// `run --perception`: where the estimates come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PerceptionArg {
    Image,
    Surrogate,
}

impl PerceptionArg {
    pub fn mode(self) -> crate::scenario::PerceptionMode {
        match self {
            PerceptionArg::Image => crate::scenario::PerceptionMode::Image,
            PerceptionArg::Surrogate => crate::scenario::PerceptionMode::Surrogate,
        }
    }
}

/// The `run` subcommand.
pub fn run_cli(args: &RunArgs, robot: &RobotParams, limits: &Limits) -> Result<ExitStatus> {
    // SIGINT/SIGTERM from here on abort the procedure safely (see `recording::install_ctrlc_flush`).
    crate::recording::install_ctrlc_flush().context("installing the SIGINT/SIGTERM handler")?;
    let (mut scenario, scenario_path, mut scenario_text) = load_scenario(Some(args.scenario.as_deref().unwrap_or(DEFAULT_RUN_SCENARIO)))?;
    if let Some(perception) = args.perception {
        let mode = perception.mode();
        if mode != scenario.perception {
            scenario.perception = mode;
            scenario.validate(std::path::Path::new(&scenario_path)).with_context(|| format!("--perception {}", mode.name()))?;
            // The recording carries the scenario as run, so `replay --verify` re-runs this.
            scenario_text = toml::to_string(&scenario).context("serialising the scenario with --perception")?;
        }
    }
    let catalogue = FaultCatalogue::builtin();
    let faults = args.faults.iter().map(|f| FaultSpec::parse(f, &catalogue)).collect::<Result<Vec<_>, _>>().context("--fault")?;
    let config = RunConfig { scenario, scenario_path, robot: robot.clone(), limits: limits.clone(), eye: EyeParams::builtin(), seed: args.seed, faults };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let recording_path = args.out.join("run.mcap");
    let (live, tap) = match &args.live {
        Some(address) => {
            let (view, tap) = crate::live::LiveView::start(address, args.realtime.then_some(crate::control_core::realtime_layout::enter_background as fn()))?;
            println!("live view: {} (Foxglove: Open connection → Foxglove WebSocket; layout specs/foxglove-layout.json)", view.url());
            if args.live_wait {
                println!("waiting for a viewer to connect …");
                while !view.wait_for_client(std::time::Duration::from_millis(200)) {
                    if crate::recording::ctrlc_requested() {
                        anyhow::bail!("interrupted while waiting for a viewer");
                    }
                }
            }
            (Some(view), Some(tap))
        }
        None => (None, None),
    };
    let recorder = if args.no_recording {
        None
    } else {
        Some(crate::cli::recording_glue::start_live(&recording_path, &config, &scenario_text, !args.realtime, tap)?.with_volumes(args.record_volumes))
    };
    if recorder.is_none() {
        crate::recording::exit_on_second_signal();
    }
    let null = NullSink;
    let sink: &(dyn RecordSink + Sync) = match &recorder {
        Some(r) => r,
        None => &null,
    };
    let interactive = args.interactive;
    let approval_timeout = config.scenario.timeouts.approval_s;
    // Lockstep runs ask here (simulated time stands still); orchestrated runs ask through the
    // operator console while the control loop holds (see `phases::approve_insertion`).
    let mut approver = move |engine: &Engine| if interactive { ask(&crate::control_core::phases::approval_question(engine), approval_timeout) } else { true };
    let mut acknowledge = move |engine: &Engine| interactive && ask(&crate::control_core::phases::acknowledge_question(engine), approval_timeout);
    let network = match (&args.robot_link, &args.key) {
        (Some(link), Some(key)) => {
            let rate = config.scenario.control_rate_hz.unwrap_or(config.limits.control.rate_hz);
            Some(connect_link(link, key, args.seed, args.realtime, rate, robot)?.into())
        }
        _ => None,
    };
    let run = if args.realtime {
        crate::cli::realtime_run::run_paced(&config, sink, RunMode::realtime(interactive), &mut approver, &mut acknowledge, network)?
    } else {
        let mode = if args.orchestrated { RunMode::ORCHESTRATED } else { RunMode::LOCKSTEP }.with_abort_on_signal();
        run_procedure_with(&config, sink, &mut approver, &mut acknowledge, mode, network)?.summary
    };
    let mut summary: RunSummary = run;
    if let Some(recorder) = recorder {
        let (path, dropped) = crate::cli::recording_glue::finish(recorder, &summary)?;
        summary.recording = Some(path);
        summary.recording_dropped = dropped;
    }
    if let Some(view) = live {
        let stats = view.stop();
        println!("live view: {} messages served, {} dropped", stats.served, stats.dropped);
    }
    let path = args.out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?).with_context(|| format!("writing {}", path.display()))?;
    if let Some(recording) = &summary.recording {
        // The picture is drawn from the recording just written, as `replay --svg` would.
        let svg = args.out.join("summary.svg");
        let drawn = crate::recording::read_recording(Path::new(recording))
            .with_context(|| format!("reading {recording} back"))
            .and_then(|contents| write_summary_svg(&contents, &svg));
        if let Err(e) = drawn {
            eprintln!("warning: no summary plot: {e:#}");
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary, &path);
    }
    if !summary.faults_not_fired.is_empty() {
        eprintln!("error: {} requested fault(s) never fired: {}", summary.faults_not_fired.len(), summary.faults_not_fired.join(", "));
        return Ok(ExitStatus::Failed);
    }
    Ok(ExitStatus::of_run(&summary))
}

fn print_summary(s: &RunSummary, path: &Path) {
    let um = |v: Option<f64>| v.map(|x| format!("{x:.1} um")).unwrap_or_else(|| "-".into());
    println!(
        "run {}: {} (final state {}), scenario {}, seed {}, perception: {}",
        if s.outcome == crate::control_core::procedure::Outcome::Done { "complete" } else { "ABORTED" },
        s.outcome,
        s.final_state,
        s.scenario,
        s.seed,
        s.perception
    );
    println!("  {:.2} s simulated ({} cycles) in {:.2} s wall", s.simulated_s, s.cycles, s.wall_s);
    println!("  allocations in the control cycles: {}", s.control_cycle_allocations);
    for p in &s.phases {
        println!("  {:<20} {:>8.3} s .. {:>8.3} s", p.name, p.start_s, p.end_s);
    }
    println!("  target depth         {:.1} um", s.target_depth_um);
    println!("  final depth          {} (estimate), {} (ground truth)", um(s.final_depth_um), um(s.true_final_depth_um));
    println!("  max d_rcm            {:.2} um", s.max_d_rcm_um);
    println!("  max tip speed        {:.3} mm/s", s.max_tip_speed_mm_s);
    if let Some(c) = &s.calibration {
        println!("  hand-eye residual    mean {:.2} um, max {:.2} um ({})", c.mean_error_um, c.max_error_um, if c.accepted { "accepted" } else { "rejected" });
    }
    if let Some(rt) = &s.realtime {
        let pair = |p: &crate::control_core::realtime::Percentiles| format!("p99.9 {:.1} us, max {:.1} us", p.p999_us, p.max_us);
        println!("  wake-up latency      {} ({} missed deadlines, {} lost periods)", pair(&rt.wake_up), rt.missed_deadlines, rt.lost_periods);
        println!("  heartbeat age        {} (timeout {:.0} us)", pair(&rt.heartbeat_age), rt.heartbeat_timeout_us);
        println!("  robot state age      {} (deadline {:.0} us)", pair(&rt.state_age), rt.state_deadline_us);
    }
    for f in &s.faults {
        println!("  fault                {f}");
    }
    for f in &s.faults_not_fired {
        println!("  fault NEVER FIRED    {f} (its trigger did not come before the run ended)");
    }
    for t in &s.trips {
        println!("  TRIP {:<10} t = {:.3} s: {}", t.requirement, t.t, t.message);
    }
    if let Some(r) = &s.abort_reason {
        println!("  abort reason         {r}");
    }
    if let Some(l) = &s.link {
        println!(
            "  robot link           {} exchanges, {} lost, {} late; dropped {} corrupt, {} forged, {} replayed or reordered; server held: {}",
            l.exchanges, l.replies_lost, l.replies_late, l.corrupt, l.forged, l.replayed_or_reordered, l.server_held
        );
    }
    if let Some(r) = &s.recording {
        println!("  recording            {r} ({} dropped)", s.recording_dropped);
    }
    println!("  summary              {}", path.display());
    println!("  digest               {}", s.digest);
}

/// `subretinal replay FILE [--verify]`.
pub fn replay_cli(file: &Path, verify: bool, svg: Option<&Path>, robot: &RobotParams, limits: &Limits) -> Result<ExitStatus> {
    let contents = crate::recording::read_recording(file).with_context(|| format!("reading {}", file.display()))?;
    print!("{}", crate::recording::replay_text(&contents));
    if let Some(svg) = svg {
        write_summary_svg(&contents, svg)?;
        println!("summary plot: {}", svg.display());
    }
    if !verify {
        return Ok(ExitStatus::Done);
    }
    let summary = contents.summary.as_ref().with_context(|| format!("{}: no summary message to verify against (was the run interrupted?)", file.display()))?;
    let recorded_digest = summary.get("digest").and_then(|d| d.as_str()).context("the summary has no digest")?.to_string();
    let seed = summary.get("seed").and_then(|s| s.as_u64()).context("the summary has no seed")?;
    let faults: Vec<String> =
        summary.get("faults").and_then(|f| f.as_array()).map(|a| a.iter().filter_map(|x| x.as_str().map(String::from)).collect()).unwrap_or_default();
    let run_meta = contents.metadata.get("run").context("the recording has no run metadata")?;
    let scenario = crate::recorded_config::recorded_scenario(&contents)?.context("the run metadata has no scenario")?;
    let scenario_name = run_meta.get("scenario_name").cloned().unwrap_or_else(|| "recorded".into());
    let catalogue = FaultCatalogue::builtin();
    let faults = faults.iter().map(|f| FaultSpec::parse(f, &catalogue)).collect::<Result<Vec<_>, _>>()?;
    // The run is re-run with the robot and limits it was recorded with, not this invocation's.
    let recorded_robot = crate::recorded_config::recorded_robot(&contents)?.unwrap_or_else(|| robot.clone());
    let recorded_limits = crate::recorded_config::recorded_limits(&contents)?.unwrap_or_else(|| limits.clone());
    if &recorded_robot != robot || &recorded_limits != limits {
        println!("verify: re-running with the robot parameters and limits stored in the recording (they differ from this invocation's)");
    }
    let config = RunConfig {
        scenario,
        scenario_path: format!("specs/scenarios/{scenario_name}.toml"),
        robot: recorded_robot,
        limits: recorded_limits,
        eye: EyeParams::builtin(),
        seed,
        faults,
    };
    let rerun = crate::control_core::procedure::run_quiet(&config)?;
    if rerun.digest == recorded_digest {
        println!("verify: OK, the re-run of scenario {scenario_name} seed {seed} gives the recorded digest {recorded_digest}");
        Ok(ExitStatus::Done)
    } else {
        println!("verify: MISMATCH, recorded digest {recorded_digest}, re-run digest {}", rerun.digest);
        Ok(ExitStatus::Failed)
    }
}

/// Draw `contents` as the summary plot into `path`.
fn write_summary_svg(contents: &crate::recording::RecordingContents, path: &Path) -> Result<()> {
    let svg = crate::summary_plot::summary_svg(contents)?;
    std::fs::write(path, svg).with_context(|| format!("writing {}", path.display()))
}
