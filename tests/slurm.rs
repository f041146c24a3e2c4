//! Campaigns as Slurm job arrays: shards merged back equal the local run (every row: digest,
//! verdict, latencies, peaks), the merge refuses mixed or incomplete evidence and names the
//! shard, and a 3-task array on a real single-node Slurm cluster (munged, slurmctld and slurmd
//! started here on localhost) gives the local run's results.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};
use subretinal::report::inputs::CampaignResults;

/// A small surrogate campaign: nominal runs and detected faults in four phases, 9 runs.
const TINY_CAMPAIGN: &str = r#"
name = "tiny"
description = "3 nominal runs and 6 fault runs on the surrogate"

[[case]]
scenario = "nominal"
seed_count = 3
first_seed = 10

[[case]]
fault = "encoder.bias"
params = { motor = 1, bias_um = 80.0 }
trigger = "phase=insertion+3"
seeds = [1, 2]

[[case]]
fault = "motor.runaway"
trigger = "phase=rcm+6.5"
seeds = [3]

[[case]]
fault = "command.spike"
trigger = "phase=approach+3"
seeds = [4, 5]

[[case]]
fault = "link.loss"
trigger = "phase=hold+0.5"
seeds = [6]
"#;

const TINY_RUNS: usize = 9;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_subretinal"))
}

/// A fresh scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("subretinal-slurm-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

/// `subretinal ARGS` from the package root (so its commit is this checkout's), with `env`.
fn subretinal(args: &[&str], env: &[(&str, &Path)]) -> Output {
    let mut cmd = Command::new(bin());
    cmd.args(args).current_dir(env!("CARGO_MANIFEST_DIR"));
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("subretinal runs")
}

fn ok(out: Output, what: &str) -> String {
    assert!(out.status.success(), "{what} failed: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn refused(out: Output, what: &str) -> String {
    assert!(!out.status.success(), "{what} should have been refused: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn results(dir: &Path) -> CampaignResults {
    let file = dir.join("results.json");
    serde_json::from_str(&std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()))).expect("results.json parses")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Run the tiny campaign locally into `dir/local`.
fn local_run(dir: &Path, campaign: &Path) -> CampaignResults {
    let out = dir.join("local");
    ok(subretinal(&["campaign", "--campaign", s(campaign), "--jobs", "2", "--out", s(&out)], &[]), "local campaign");
    let local = results(&out);
    assert_eq!(local.runs.len(), TINY_RUNS);
    assert!(local.runs.iter().all(|r| r.digest.as_ref().is_some_and(|d| d.len() >= 16)), "every row carries its run's digest");
    local
}

/// The merged results are the local run's: the same rows in the same order, from one campaign.
fn assert_same_answer(merged: &CampaignResults, local: &CampaignResults) {
    assert_eq!(merged.runs.len(), local.runs.len());
    for (k, (m, l)) in merged.runs.iter().zip(&local.runs).enumerate() {
        assert_eq!((&m.case_id, m.seed, &m.digest, m.verdict), (&l.case_id, l.seed, &l.digest, l.verdict), "row {k}");
        assert_eq!(m, l, "row {k}: every field");
    }
    assert_eq!(merged.header.campaign_identity, local.header.campaign_identity);
    assert_eq!(merged.header.commit, local.header.commit);
    assert_eq!(merged.header.campaign_runs, Some(TINY_RUNS));
    assert_eq!(merged.header.shard, None);
}

#[test]
fn shards_merge_into_the_local_run_and_mixed_evidence_is_refused() {
    let dir = scratch("merge");
    let campaign = dir.join("tiny.toml");
    std::fs::write(&campaign, TINY_CAMPAIGN).unwrap();
    let local = local_run(&dir, &campaign);
    let shard = |i: usize| dir.join(format!("shard-{i}"));
    for i in 0..3 {
        ok(subretinal(&["campaign", "--campaign", s(&campaign), "--shard", &format!("{i}/3"), "--jobs", "1", "--out", s(&shard(i))], &[]), "shard");
        let part = results(&shard(i));
        assert_eq!(part.header.shard.map(|s| (s.index, s.count)), Some((i, 3)));
        assert_eq!(part.runs.len(), 3);
    }
    let merged = dir.join("merged");
    ok(subretinal(&["campaign", "merge", s(&shard(2)), s(&shard(0)), s(&shard(1)), "--out", s(&merged)], &[]), "merge");
    let m = results(&merged);
    assert_same_answer(&m, &local);

    // The CSV reads back to the JSON's values, quotes and commas included.
    let mut csv = csv::Reader::from_path(merged.join("results.csv")).expect("results.csv");
    let headers = csv.headers().expect("header row").clone();
    let col = |name: &str| headers.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let records: Vec<csv::StringRecord> = csv.records().collect::<Result<_, _>>().expect("CSV parses");
    assert_eq!(records.len(), TINY_RUNS);
    for (rec, row) in records.iter().zip(&m.runs) {
        let params: serde_json::Value = serde_json::from_str(&rec[col("params")]).expect("params column is the JSON");
        assert_eq!(params, row.params);
        assert_eq!(&rec[col("reason")], row.reason.as_deref().unwrap_or(""));
        assert_eq!(Some(&rec[col("digest")]), row.digest.as_deref());
    }
    assert!(m.runs.iter().any(|r| r.params.to_string().contains(",\"")), "a params value holds quotes and commas");

    // Refusals, each naming the shard or folder at fault.
    let merge = |dirs: &[&Path]| {
        let mut args = vec!["campaign", "merge"];
        args.extend(dirs.iter().map(|d| s(d)));
        args.extend(["--out", s(&merged)]);
        subretinal(&args, &[])
    };
    let err = refused(merge(&[&shard(0), &shard(0), &shard(1), &shard(2)]), "a duplicated shard");
    assert!(err.contains("shard 0/3 given twice") && err.contains(s(&shard(0))), "{err}");
    let err = refused(merge(&[&shard(0), &shard(2)]), "a missing shard");
    assert!(err.contains("shard 1 of 3 missing"), "{err}");

    let other = dir.join("other.toml");
    std::fs::write(&other, TINY_CAMPAIGN.replace("seeds = [4, 5]", "seeds = [4, 7]")).unwrap();
    let other_shard = dir.join("other-shard-1");
    ok(subretinal(&["campaign", "--campaign", s(&other), "--shard", "1/3", "--jobs", "1", "--out", s(&other_shard)], &[]), "other campaign's shard");
    let err = refused(merge(&[&shard(0), &other_shard, &shard(2)]), "another campaign's shard");
    assert!(err.contains("campaign identity") && err.contains(s(&other_shard)), "{err}");

    let tampered = |name: &str, edit: &dyn Fn(&mut serde_json::Value)| {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(shard(1).join("results.json")).unwrap()).unwrap();
        edit(&mut v);
        std::fs::write(d.join("results.json"), v.to_string()).unwrap();
        d
    };
    let d = tampered("commit-1", &|v: &mut serde_json::Value| v["header"]["commit"] = "0123456789abcdef".into());
    let err = refused(merge(&[&shard(0), &d, &shard(2)]), "a shard of another commit");
    assert!(err.contains("commit 0123456789abcdef differs") && err.contains(s(&d)), "{err}");
    let d = tampered("schema-1", &|v: &mut serde_json::Value| v["schema_version"] = 99.into());
    let err = refused(merge(&[&shard(0), &d, &shard(2)]), "an unknown schema");
    assert!(err.contains("schema_version 99") && err.contains(s(&d)), "{err}");
    let d = tampered("short-1", &|v: &mut serde_json::Value| {
        v["runs"].as_array_mut().unwrap().pop();
    });
    let err = refused(merge(&[&shard(0), &d, &shard(2)]), "a shard short of a run");
    assert!(err.contains("holds 2 runs, the campaign gives it 3") && err.contains(s(&d)), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_changed_scenario_file_makes_another_campaign() {
    let dir = scratch("scenario");
    let scenario = dir.join("mine.toml");
    let nominal = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("specs/scenarios/nominal.toml")).unwrap();
    std::fs::write(&scenario, &nominal).unwrap();
    let campaign = dir.join("c.toml");
    std::fs::write(&campaign, format!("name = \"c\"\ndescription = \"2 runs on a scenario file\"\n[[case]]\nscenario = {:?}\nseeds = [1, 2]\n", s(&scenario)))
        .unwrap();
    let shard = |i: usize| dir.join(format!("shard-{i}"));
    let run_shard = |i: usize| ok(subretinal(&["campaign", "--campaign", s(&campaign), "--shard", &format!("{i}/2"), "--out", s(&shard(i))], &[]), "shard");
    run_shard(0);
    std::fs::write(&scenario, nominal.replace("target_depth_um = 200.0", "target_depth_um = 190.0")).unwrap();
    run_shard(1);
    let err =
        refused(subretinal(&["campaign", "merge", s(&shard(0)), s(&shard(1)), "--out", s(&dir.join("merged"))], &[]), "shards over two versions of a scenario");
    assert!(err.contains("campaign identity") && err.contains(s(&shard(1))), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dry_run_prints_a_shard_array_and_a_merge_that_waits_for_it() {
    let dir = scratch("dry");
    let campaign = dir.join("tiny.toml");
    std::fs::write(&campaign, TINY_CAMPAIGN).unwrap();
    let out = dir.join("cluster");
    let args = ["campaign", "--campaign", s(&campaign), "--slurm", "--tasks", "3", "--partition", "debug", "--time", "00:10:00", "--dry-run", "--out", s(&out)];
    let text = ok(subretinal(&args, &[]), "dry run");
    for expected in [
        "#SBATCH --array=0-2".to_string(),
        "#SBATCH --partition=debug".into(),
        "#SBATCH --time=00:10:00".into(),
        "--shard \"${SLURM_ARRAY_TASK_ID}/3\"".into(),
        format!("--campaign {}", s(&campaign)),
        format!("merge {0}/shard-0 {0}/shard-1 {0}/shard-2 --out {0}", s(&out)),
        "--dependency=afterok:<array job id> --kill-on-invalid-dep=yes".into(),
        s(&bin()).to_string(),
    ] {
        assert!(text.contains(&expected), "dry run lacks {expected:?}:\n{text}");
    }
    assert!(!out.exists(), "a dry run writes nothing");
    let bad = |flag: &str, value: &str, message: &str| {
        let mut a: Vec<&str> = args.iter().copied().filter(|a| *a != "--dry-run").collect();
        let at = a.iter().position(|x| *x == flag).unwrap() + 1;
        a[at] = value;
        a.push("--dry-run");
        let err = refused(subretinal(&a, &[]), flag);
        assert!(err.contains(message), "{flag} {value}: {err}");
    };
    bad("--tasks", "0", "--tasks 0: must be between 1 and the campaign's 9 runs");
    bad("--tasks", "10", "--tasks 10: must be between 1 and the campaign's 9 runs");
    bad("--time", "2h", "--time 2h: expected a Slurm time limit");
    bad("--partition", "a b", "--partition \"a b\"");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A single-node Slurm cluster on localhost in a scratch folder: its own munge key and socket,
/// `slurm.conf` and state, spool and log folders. Dropping it cancels its jobs and stops the
/// daemons.
struct LocalCluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<(&'static str, Child)>,
    jobs: Vec<String>,
}

/// Two free TCP ports on loopback for slurmctld and slurmd.
fn free_ports() -> (u16, u16) {
    let a = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    let b = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    (a.local_addr().unwrap().port(), b.local_addr().unwrap().port())
}

impl LocalCluster {
    fn start(dir: &Path) -> Result<Self, String> {
        for tool in ["munged", "slurmctld", "slurmd", "sbatch", "sinfo", "squeue", "scontrol"] {
            if Command::new("sh").args(["-c", &format!("command -v {tool}")]).output().map_or(true, |o| !o.status.success()) {
                return Err(format!("`{tool}` is not installed: apt-get install slurm-wlm munge (.ci/run does)"));
            }
        }
        for sub in ["state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(|e| format!("creating {}: {e}", dir.display()))?;
        }
        let mut cluster = LocalCluster { dir: dir.to_owned(), conf: dir.join("slurm.conf"), daemons: Vec::new(), jobs: Vec::new() };
        let key = dir.join("munge.key");
        let mut random = vec![0u8; 1024];
        std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom").map_err(|e| format!("/dev/urandom: {e}"))?, &mut random)
            .map_err(|e| format!("/dev/urandom: {e}"))?;
        std::fs::write(&key, &random).map_err(|e| format!("writing {}: {e}", key.display()))?;
        std::fs::set_permissions(&key, std::os::unix::fs::PermissionsExt::from_mode(0o400)).map_err(|e| format!("{}: {e}", key.display()))?;
        let socket = dir.join("munge.socket");
        let d = |name: &str| dir.join(name).display().to_string();
        cluster.spawn(
            "munged",
            Command::new("munged").args([
                "-F",
                "--force",
                &format!("--socket={}", socket.display()),
                &format!("--key-file={}", key.display()),
                &format!("--pid-file={}", d("munged.pid")),
                &format!("--log-file={}", d("log/munged.log")),
                &format!("--seed-file={}", d("munged.seed")),
            ]),
        )?;
        cluster.wait_for("munged's socket", Duration::from_secs(15), |_| socket.exists())?;
        let node = node_line()?;
        let (ctld_port, slurmd_port) = free_ports();
        let conf = format!(
            "ClusterName=subretinal-test\nSlurmctldHost=localhost\nSlurmctldPort={ctld_port}\nSlurmdPort={slurmd_port}\n\
             SlurmUser=root\nSlurmdUser=root\nAuthType=auth/munge\nCredType=cred/munge\nAuthInfo=socket={}\n\
             StateSaveLocation={}\nSlurmdSpoolDir={}\nSlurmctldPidFile={}\nSlurmdPidFile={}\n\
             SlurmctldLogFile={}\nSlurmdLogFile={}\n\
             ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSelectType=select/cons_tres\nSelectTypeParameters=CR_Core\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\nJobCompType=jobcomp/none\n\
             MpiDefault=none\nReturnToService=2\nSlurmdParameters=config_overrides\n\
             {node} NodeAddr=127.0.0.1 State=UNKNOWN\nPartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP\n",
            socket.display(),
            d("state"),
            d("spool"),
            d("slurmctld.pid"),
            d("slurmd.pid"),
            d("log/slurmctld.log"),
            d("log/slurmd.log"),
        );
        std::fs::write(&cluster.conf, conf).map_err(|e| format!("writing {}: {e}", cluster.conf.display()))?;
        let conf = cluster.conf.display().to_string();
        cluster.spawn("slurmctld", Command::new("slurmctld").args(["-D", "-c", "-f", &conf]))?;
        cluster.spawn("slurmd", Command::new("slurmd").args(["-D", "-N", "localhost", "-f", &conf]))?;
        let idle = |c: &Self| {
            c.command("sinfo").args(["-h", "-n", "localhost", "-o", "%t"]).output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "idle")
        };
        cluster.wait_for("the node to be idle in sinfo", Duration::from_secs(60), idle)?;
        Ok(cluster)
    }

    /// A Slurm client command that talks to this cluster.
    fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn spawn(&mut self, name: &'static str, cmd: &mut Command) -> Result<(), String> {
        let log = |suffix: &str| std::fs::File::create(self.dir.join("log").join(format!("{name}.{suffix}"))).map_err(|e| format!("{name} log: {e}"));
        let child = cmd
            .env("SLURM_CONF", &self.conf)
            .stdin(Stdio::null())
            .stdout(log("out")?)
            .stderr(log("err")?)
            .spawn()
            .map_err(|e| format!("starting {name}: {e}"))?;
        self.daemons.push((name, child));
        Ok(())
    }

    /// Wait (bounded) for `ready`; on timeout or a daemon's exit, the reason with the logs.
    fn wait_for(&mut self, what: &str, timeout: Duration, mut ready: impl FnMut(&Self) -> bool) -> Result<(), String> {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if ready(self) {
                return Ok(());
            }
            let exited = self.daemons.iter_mut().find_map(|(name, child)| child.try_wait().ok().flatten().map(|status| format!("{name} exited ({status})")));
            if let Some(exited) = exited {
                return Err(format!("{exited} while waiting for {what}\n{}", self.logs()));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
        Err(format!("timed out after {timeout:?} waiting for {what}\n{}", self.logs()))
    }

    /// The tail of every log in the cluster's log folder.
    fn logs(&self) -> String {
        let mut out = String::new();
        if let Ok(entries) = std::fs::read_dir(self.dir.join("log")) {
            for e in entries.flatten() {
                let text = std::fs::read_to_string(e.path()).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(15).collect();
                out.push_str(&format!("--- {}\n{}\n", e.path().display(), tail.into_iter().rev().collect::<Vec<_>>().join("\n")));
            }
        }
        out
    }

    /// Whether none of `jobs` is pending, running or completing any more.
    fn jobs_done(&self, jobs: &[String]) -> bool {
        self.command("squeue")
            .args(["-h", "-j", &jobs.join(",")])
            .output()
            .is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).trim().is_empty())
    }
}

impl Drop for LocalCluster {
    fn drop(&mut self) {
        if !self.jobs.is_empty() {
            let _ = self.command("scancel").args(&self.jobs).output();
        }
        for (_, child) in self.daemons.iter_mut().rev() {
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
            }
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(10) && matches!(child.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// This machine's node line (`slurmd -C`: CPUs, sockets, cores, threads, RealMemory) named
/// `localhost`.
fn node_line() -> Result<String, String> {
    let out = Command::new("slurmd").arg("-C").output().map_err(|e| format!("slurmd -C: {e}"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().find(|l| l.starts_with("NodeName=")).ok_or_else(|| format!("slurmd -C printed no node line: {text}"))?;
    let fields: Vec<&str> = line.split_whitespace().filter(|f| !f.starts_with("NodeName=")).collect();
    Ok(format!("NodeName=localhost {}", fields.join(" ")))
}

#[test]
fn a_three_task_array_on_a_local_slurm_cluster_gives_the_local_run() {
    let dir = scratch("cluster");
    let campaign = dir.join("tiny.toml");
    std::fs::write(&campaign, TINY_CAMPAIGN).unwrap();
    let local = local_run(&dir, &campaign);
    let mut cluster = LocalCluster::start(&dir.join("slurm")).unwrap_or_else(|reason| panic!("the local Slurm cluster did not start: {reason}"));
    let out = dir.join("cluster-out");
    let conf = cluster.conf.clone();
    let env = [("SLURM_CONF", conf.as_path())];
    let text = ok(subretinal(&["campaign", "--campaign", s(&campaign), "--slurm", "--tasks", "3", "--out", s(&out)], &env), "campaign --slurm");
    let job_after = |label: &str| text.split(label).nth(1).and_then(|t| t.split_whitespace().next()).map(str::to_string);
    let (array, merge) = (job_after("array job "), job_after("merge job "));
    let (Some(array), Some(merge)) = (array, merge) else { panic!("no job ids in: {text}") };
    cluster.jobs = vec![array.clone(), merge.clone()];
    let jobs = cluster.jobs.clone();
    let waited = cluster.wait_for("the array and the merge job to leave the queue", Duration::from_secs(300), |c| c.jobs_done(&jobs));
    waited.unwrap_or_else(|reason| panic!("{reason}\n{}", shard_logs(&out)));
    assert!(out.join("results.json").is_file(), "no merged results in {}\n{}\n{}", out.display(), shard_logs(&out), cluster.logs());
    let merged = results(&out);
    assert_same_answer(&merged, &local);
    for i in 0..3 {
        let part = results(&out.join(format!("shard-{i}")));
        assert!(part.header.command.contains(&format!("--shard {i}/3")), "{}", part.header.command);
        assert!(out.join("slurm").join(format!("shard-{i}.log")).is_file(), "shard {i} ran as an array task with its log");
    }
    let status = ok(subretinal(&["campaign", "status", s(&out)], &env), "campaign status");
    assert!(status.contains(&format!("array job {array} (3 tasks), merge job {merge}")), "{status}");
    assert_eq!(status.matches("COMPLETED").count(), 4, "three shard tasks and the merge job completed:\n{status}");
    assert!(status.contains("3 of 3 shards have results; merged into") && status.contains(&format!("{TINY_RUNS} of {TINY_RUNS} runs passed")), "{status}");
    drop(cluster);
    let _ = std::fs::remove_dir_all(&dir);
}

fn shard_logs(out: &Path) -> String {
    let mut text = String::new();
    for e in std::fs::read_dir(out.join("slurm")).into_iter().flatten().flatten() {
        if e.path().extension().is_some_and(|x| x == "log") {
            text.push_str(&format!("--- {}\n{}\n", e.path().display(), std::fs::read_to_string(e.path()).unwrap_or_default()));
        }
    }
    text
}
