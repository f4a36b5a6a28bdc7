//! `octorm suite run --executor slurm` against a real one-node Slurm cluster started here:
//! munged, slurmctld and slurmd from Debian's packages (`scripts/deps.sh` installs them), with a
//! slurm.conf, munge key, state, spool and logs in a temporary directory (proctrack/linuxproc,
//! no cgroups, no accounting daemon; as root). A tiny toy suite of two runs is submitted as an
//! array; one task is cancelled with `scancel` mid-run, the other is sent the time limit's
//! USR1 (it checkpoints and requeues itself); `suite run` again resubmits only the cancelled
//! one; both resume from their checkpoints and finish; `suite status` shows them done with
//! their job ids. Every daemon started is stopped by pid, on failure too (a Drop guard).

mod common;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const DAEMONS: [&str; 3] = [
    "/usr/sbin/munged",
    "/usr/sbin/slurmctld",
    "/usr/sbin/slurmd",
];
const CLIENTS: [&str; 4] = ["sbatch", "scontrol", "squeue", "scancel"];

/// A one-node cluster; dropping it cancels its jobs and stops its daemons.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<(&'static str, Child)>,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let missing: Vec<&str> = DAEMONS
            .iter()
            .copied()
            .filter(|d| !Path::new(d).is_file())
            .chain(CLIENTS.iter().copied().filter(|c| !on_path(c)))
            .collect();
        assert!(
            missing.is_empty(),
            "Slurm is not installed here (missing {missing:?}): run scripts/deps.sh, which installs slurmctld, slurmd, slurm-client and munge"
        );
        // munged wants every directory above its socket searchable by all, and its key private.
        std::fs::create_dir_all(dir).unwrap();
        set_mode(dir, 0o755);
        if let Some(parent) = dir.parent() {
            set_mode(parent, 0o755);
        }
        for sub in ["munge", "state", "spool", "log"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
            set_mode(&dir.join(sub), 0o755);
        }
        let key = dir.join("munge/munge.key");
        let mut bytes = vec![0u8; 1024];
        std::io::Read::read_exact(
            &mut std::fs::File::open("/dev/urandom").unwrap(),
            &mut bytes,
        )
        .unwrap();
        std::fs::write(&key, bytes).unwrap();
        set_mode(&key, 0o400);
        let socket = dir.join("munge/munge.socket");
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .unwrap()
            .trim()
            .split('.')
            .next()
            .unwrap()
            .to_string();
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get().min(2));
        let (ctld_port, d_port) = (free_port(), free_port());
        let d = dir.display();
        let conf = dir.join("slurm.conf");
        std::fs::write(
            &conf,
            format!(
                "ClusterName=octormtest\nSlurmctldHost={host}(127.0.0.1)\nSlurmctldPort={ctld_port}\nSlurmdPort={d_port}\n\
                 SlurmUser=root\nSlurmdUser=root\nAuthType=auth/munge\nCredType=cred/munge\nAuthInfo=socket={socket}\n\
                 ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nJobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\nMpiDefault=none\nSchedulerType=sched/backfill\n\
                 SelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\nReturnToService=2\nKillWait=30\n\
                 StateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\nSlurmctldPidFile={d}/slurmctld.pid\n\
                 SlurmdPidFile={d}/slurmd.pid\nSlurmctldLogFile={d}/log/slurmctld.log\nSlurmdLogFile={d}/log/slurmd.log\n\
                 NodeName=octormnode NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN\n\
                 PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
                socket = socket.display(),
            ),
        )
        .unwrap();
        let mut cluster = Cluster {
            dir: dir.to_path_buf(),
            conf,
            daemons: Vec::new(),
        };
        let m = |name: &str| dir.join("munge").join(name).display().to_string();
        cluster.spawn(
            DAEMONS[0],
            &[
                "-F",
                "--socket",
                &m("munge.socket"),
                "--key-file",
                &m("munge.key"),
                "--pid-file",
                &m("munged.pid"),
                "--log-file",
                &m("munged.log"),
                "--seed-file",
                &m("munged.seed"),
            ],
        );
        wait_for(Duration::from_secs(20), "munged's socket", || {
            socket.exists()
        });
        cluster.spawn(DAEMONS[1], &["-D", "-i"]);
        cluster.spawn(DAEMONS[2], &["-D", "-N", "octormnode"]);
        wait_for(Duration::from_secs(60), "the node to be idle", || {
            cluster
                .client("sinfo", &["-h", "-o", "%T"])
                .stdout
                .starts_with(b"idle")
        });
        cluster
    }

    fn spawn(&mut self, program: &'static str, args: &[&str]) {
        let log = std::fs::File::create(self.dir.join("log").join(format!(
            "{}.out",
            Path::new(program).file_name().unwrap().to_string_lossy()
        )))
        .unwrap();
        let child = Command::new(program)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
        self.daemons.push((program, child));
    }

    fn client(&self, program: &str, args: &[&str]) -> Output {
        Command::new(program)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .output()
            .unwrap_or_else(|e| panic!("cannot run {program}: {e}"))
    }

    fn octorm(&self, cwd: &Path, args: &[&str]) -> common::Run {
        common::octorm_env(cwd, args, &[("SLURM_CONF", self.conf.to_str().unwrap())])
    }

    fn logs(&self) -> String {
        ["slurmctld.log", "slurmd.log"]
            .iter()
            .map(|l| {
                let text =
                    std::fs::read_to_string(self.dir.join("log").join(l)).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(15).collect();
                format!(
                    "--- {l}:\n{}",
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // Jobs first, so that no slurmstepd outlives its slurmd, then the daemons, newest first.
        let _ = self.client("scancel", &["--full", "-u", "root"]);
        let deadline = Instant::now() + Duration::from_secs(40);
        while Instant::now() < deadline && !self.client("squeue", &["-h"]).stdout.is_empty() {
            std::thread::sleep(Duration::from_millis(200));
        }
        while let Some((name, mut child)) = self.daemons.pop() {
            // SAFETY: kill(2) on a child we started and have not reaped.
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
            }
            let deadline = Instant::now() + Duration::from_secs(10);
            while child.try_wait().ok().flatten().is_none() {
                if Instant::now() > deadline {
                    eprintln!("{name} ignored SIGTERM; killing it");
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn on_path(name: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(name).is_file()))
}

fn set_mode(path: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_for(limit: Duration, what: &str, done: impl FnMut() -> bool) {
    wait_or(limit, what, done, String::new);
}

/// [`wait_for`], with what `why` says (the queue, the runs' states, the logs) on a timeout.
fn wait_or(limit: Duration, what: &str, mut done: impl FnMut() -> bool, why: impl Fn() -> String) {
    let deadline = Instant::now() + limit;
    while !done() {
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}\n{}",
            why()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_default())
        .unwrap_or(serde_json::Value::Null)
}

/// The tiny toy suite: two seeds of `steps` steps, a checkpoint every 300, one eval episode.
fn tiny_suite(dir: &Path, steps: u64) -> PathBuf {
    let sets: Vec<String> = common::TINY_TOY
        .iter()
        .filter(|a| **a != "--set")
        .map(|a| format!("  \"{a}\",\n"))
        .collect();
    let path = dir.join("tiny.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"tiny\"\ngames = [\"toy/catch.toml\"]\nseeds = [1, 2]\noverrides = [\n  \"train.total_steps={steps}\",\n  \"train.checkpoint_every=300\",\n{}]\n[eval]\nepisodes = 1\n",
            sets.concat()
        ),
    )
    .unwrap();
    path
}

#[test]
fn a_slurm_suite_survives_scancel_and_the_time_limit_signal() {
    let started = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&tmp.path().join("slurm"));
    let work = tmp.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let suite = tiny_suite(&work, 2400);
    let root = work.join("root");
    let run_args = [
        "suite",
        "run",
        suite.to_str().unwrap(),
        "--root",
        root.to_str().unwrap(),
        "--executor",
        "slurm",
        "--device",
        "flex",
        "--cpus-per-task",
        "1",
    ];
    let first = cluster.octorm(&work, &run_args);
    assert_eq!(
        first.code,
        0,
        "{}\n{}\n{}",
        first.stdout,
        first.stderr,
        cluster.logs()
    );
    let job = common::line_value(&first.stdout, "submitted array job ")
        .and_then(|l| l.split(':').next())
        .unwrap_or_else(|| panic!("{}", first.stdout))
        .to_string();
    assert!(
        first.stdout.contains("2 tasks (catch-s1, catch-s2)"),
        "{}",
        first.stdout
    );
    let script = std::fs::read_to_string(root.join("tiny.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0,1\n"), "{script}");

    // Both tasks past a checkpoint: scancel one, send the other the time limit's USR1.
    let runs = [root.join("runs/catch-s1"), root.join("runs/catch-s2")];
    wait_for(
        Duration::from_secs(120),
        "both runs' first checkpoint",
        || runs.iter().all(|r| r.join("checkpoints/latest").is_file()),
    );
    let cancel = cluster.client("scancel", &[&format!("{job}_1")]);
    assert!(cancel.status.success(), "{cancel:?}");
    let usr1 = cluster.client(
        "scancel",
        &["--batch", "--signal=USR1", &format!("{job}_0")],
    );
    assert!(usr1.status.success(), "{usr1:?}");
    wait_for(
        Duration::from_secs(60),
        "the cancelled task to stop",
        || json(&runs[1].join("state.json"))["state"] == "stopped",
    );
    wait_for(
        Duration::from_secs(60),
        "the signalled task to requeue",
        || {
            json(&runs[0].join("state.json"))["message"]
                .as_str()
                .is_some_and(|m| m.contains("requeued"))
        },
    );
    let stopped_at: Vec<u64> = runs
        .iter()
        .map(|r| {
            let latest = std::fs::read_to_string(r.join("checkpoints/latest")).unwrap();
            json(&r.join("checkpoints").join(latest.trim()).join("meta.json"))["env_steps"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert!(
        stopped_at.iter().all(|s| (300..2400).contains(s)),
        "{stopped_at:?}"
    );
    let status = cluster.octorm(&work, &["suite", "status", root.to_str().unwrap()]);
    assert!(status.stdout.contains("stopped"), "{}", status.stdout);
    // Slurm holds a requeued job back a while; let it start in 10 s. Not at once: slurmd
    // refuses to launch a job it killed moments before ("Job N already killed, do not launch
    // batch job") and the task ends with exit 1, lost; Slurm's own delay is there for that.
    let _ = cluster.client(
        "scontrol",
        &["update", &format!("jobid={job}_0"), "StartTime=now+10"],
    );

    // Again: the cancelled run is submitted, and the requeued one only if Slurm lost it.
    let second = cluster.octorm(&work, &run_args);
    assert_eq!(second.code, 0, "{}\n{}", second.stdout, second.stderr);
    let mut reruns = 0;
    if second.stdout.contains("2 tasks (catch-s1, catch-s2)") {
        reruns += 1;
    } else {
        assert!(
            second.stdout.contains("1 task (catch-s2)"),
            "{}",
            second.stdout
        );
    }
    let diagnose = || {
        let queue = cluster.client("squeue", &["--all", "-o", "%i %T %r %S %M"]);
        let mut text = format!("squeue:\n{}", String::from_utf8_lossy(&queue.stdout));
        for r in &runs {
            text.push_str(&format!(
                "\n{}: {}",
                r.display(),
                json(&r.join("state.json"))
            ));
        }
        if let Ok(dir) = std::fs::read_dir(root.join("slurm")) {
            for e in dir.flatten() {
                let log = std::fs::read_to_string(e.path()).unwrap_or_default();
                let tail: Vec<&str> = log.lines().rev().take(8).collect();
                text.push_str(&format!(
                    "\n--- {}:\n{}",
                    e.path().display(),
                    tail.join("\n")
                ));
            }
        }
        format!("{text}\n{}", cluster.logs())
    };
    // Should the requeued task still be lost (its state says queued, squeue has no such job),
    // `suite run` again resubmits what Slurm no longer has, as a user would, and the run
    // resumes from its checkpoint; the count is printed.
    let mut last_rerun = Instant::now();
    wait_or(
        Duration::from_secs(600),
        "every run to finish",
        || {
            let done = runs.iter().all(|r| r.join("eval.json").is_file())
                && runs
                    .iter()
                    .all(|r| json(&r.join("state.json"))["state"] == "done");
            if done {
                return true;
            }
            let queue = cluster.client("squeue", &["-h", "-o", "%i"]);
            let queued = String::from_utf8_lossy(&queue.stdout).to_string();
            let lost = queue.status.success()
                && runs.iter().any(|r| {
                    let st = json(&r.join("state.json"));
                    let waiting = st["state"] == "queued" || st["state"] == "running";
                    let id = st["job_id"].as_str().unwrap_or_default().to_string();
                    waiting && !queued.lines().any(|l| l.trim() == id)
                });
            if lost && last_rerun.elapsed() > Duration::from_secs(10) && reruns < 3 {
                let again = cluster.octorm(&work, &run_args);
                assert_eq!(again.code, 0, "{}\n{}", again.stdout, again.stderr);
                reruns += 1;
                last_rerun = Instant::now();
            }
            false
        },
        diagnose,
    );
    for (r, steps) in runs.iter().zip(&stopped_at) {
        let log = std::fs::read_to_string(r.join("train.log")).unwrap();
        assert!(log.contains(&format!("resume at step {steps}")), "{log}");
        assert_eq!(json(&r.join("eval.json"))["env_steps"], 2400);
    }
    if reruns == 0 {
        let out = std::fs::read_to_string(root.join(format!("slurm/{job}_0.out"))).unwrap();
        assert!(
            out.contains("restart 1") && out.contains("resuming from"),
            "{out}"
        );
    }
    let status = cluster.octorm(&work, &["suite", "status", root.to_str().unwrap()]);
    assert_eq!(status.code, 0);
    assert!(status.stdout.contains("2 done"), "{}", status.stdout);
    assert!(
        reruns > 0 || status.stdout.contains(&format!("{job}_0")),
        "{}",
        status.stdout
    );
    let third = cluster.octorm(&work, &run_args);
    assert!(
        third.stdout.contains("nothing to submit"),
        "{}",
        third.stdout
    );

    // A controller that does not answer: named, with how to check it.
    let dead = tmp.path().join("dead.conf");
    let conf = std::fs::read_to_string(&cluster.conf).unwrap();
    let port = free_port();
    let conf: String = conf
        .lines()
        .map(|l| {
            if l.starts_with("SlurmctldPort=") {
                format!("SlurmctldPort={port}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    std::fs::write(&dead, conf).unwrap();
    let r = common::octorm_env(
        &work,
        &[
            "suite",
            "run",
            suite.to_str().unwrap(),
            "--root",
            "other",
            "--executor",
            "slurm",
        ],
        &[("SLURM_CONF", dead.to_str().unwrap())],
    );
    assert_eq!(r.code, 1, "{}", r.stderr);
    assert!(
        r.stderr.contains("the Slurm controller does not answer"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("scontrol ping") && r.stderr.contains("sinfo"),
        "{}",
        r.stderr
    );
    assert!(!work.join("other").exists());
    drop(cluster);
    eprintln!(
        "slurm suite test: {:.1} s, {reruns} rerun(s) for a lost requeue",
        started.elapsed().as_secs_f64()
    );
}
