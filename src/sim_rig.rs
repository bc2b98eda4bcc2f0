//! The simulated rig (`focusd-sim rig`: the servo firmware on a pseudo-terminal and a GigE
//! Vision camera rendering the scene) as a child process: started, waited for, driven through
//! its stdin control channel, and stopped. One harness for `focusd demo` and the tests.
//! Not a pipeline stage: it runs a program, nothing more.

use std::ffi::OsString;
use std::io::{BufRead, BufReader, Write};
use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;
use thiserror::Error;

/// Why the rig did not start or did not answer.
#[derive(Debug, Error)]
pub enum SimRigError {
    #[error("starting {binary}: {source} (build the workspace: cargo build --workspace)")]
    Spawn {
        binary: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the simulated rig ended before saying it was ready")]
    Ended,
    #[error("the simulated rig said nothing within {0:?}")]
    Timeout(Duration),
    #[error("the simulated rig's control channel: {0}")]
    Channel(#[source] std::io::Error),
    #[error("the simulated rig answered {line:?} with {reply}")]
    Refused { line: String, reply: Value },
    #[error("the simulated rig said {0:?}, which is not JSON")]
    NotJson(String),
}

/// What to start: `focusd-sim rig --scene SCENE --camera-ip IP [--servo-link LINK]
/// --exit-on-eof ARGS…`.
#[derive(Debug, Clone)]
pub struct RigOptions {
    /// The `focusd-sim` binary.
    pub binary: PathBuf,
    pub scene: PathBuf,
    pub camera_ip: Ipv4Addr,
    /// Where the servo's pty link goes (absent: the rig's default).
    pub servo_link: Option<PathBuf>,
    /// Further arguments (`--sensor`, `--samples`, `--render-cache`, …).
    pub args: Vec<OsString>,
    /// Run the rig in its own process group, so a Ctrl-C at the terminal does not reach it:
    /// it then ends by EOF on its control channel, removing an address it added.
    pub own_process_group: bool,
    /// How long to wait for its `ready` line (the first render of a big scene takes a while).
    pub ready_timeout: Duration,
}

impl RigOptions {
    pub fn new(binary: impl Into<PathBuf>, scene: impl Into<PathBuf>, camera_ip: Ipv4Addr) -> Self {
        RigOptions {
            binary: binary.into(),
            scene: scene.into(),
            camera_ip,
            servo_link: None,
            args: Vec::new(),
            own_process_group: false,
            ready_timeout: Duration::from_secs(120),
        }
    }

    /// Add arguments.
    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    pub fn servo_link(mut self, link: impl Into<PathBuf>) -> Self {
        self.servo_link = Some(link.into());
        self
    }
}

/// `focusd-sim` beside `exe` (cargo's target dir, or an install), else on `PATH`.
pub fn sim_binary_beside(exe: &Path) -> PathBuf {
    exe.parent()
        .map(|d| d.join("focusd-sim"))
        .filter(|p| p.is_file())
        .unwrap_or_else(|| PathBuf::from("focusd-sim"))
}

/// A running rig. Dropped: its control channel closes (it exits by itself, removing an address
/// it added), and it is killed if it has not within five seconds.
pub struct SimRig {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: mpsc::Receiver<String>,
    ready: Value,
    camera_ip: Ipv4Addr,
    servo_link: Option<PathBuf>,
}

impl SimRig {
    /// Start the rig and wait for its `ready` line.
    pub fn start(opts: &RigOptions) -> Result<SimRig, SimRigError> {
        let mut cmd = Command::new(&opts.binary);
        cmd.arg("rig")
            .arg("--scene")
            .arg(&opts.scene)
            .arg("--camera-ip")
            .arg(opts.camera_ip.to_string())
            .arg("--exit-on-eof");
        if let Some(link) = &opts.servo_link {
            cmd.arg("--servo-link").arg(link);
        }
        cmd.args(&opts.args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped());
        if opts.own_process_group {
            std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        }
        let mut child = cmd.spawn().map_err(|source| SimRigError::Spawn {
            binary: opts.binary.clone(),
            source,
        })?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take();
        let (tx, lines) = mpsc::channel();
        if let Some(stdout) = stdout {
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        let mut rig = SimRig {
            child,
            stdin,
            lines,
            ready: Value::Null,
            camera_ip: opts.camera_ip,
            servo_link: opts.servo_link.clone(),
        };
        let until = Instant::now() + opts.ready_timeout;
        loop {
            let left = until.saturating_duration_since(Instant::now());
            match rig.read(left) {
                Ok(v) if v["event"] == "ready" => {
                    rig.ready = v;
                    return Ok(rig);
                }
                // A line before `ready` that is not the protocol's: not ours to judge.
                Ok(_) | Err(SimRigError::NotJson(_)) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// The rig's `ready` line: the lens and sensor it simulates, the scene's focus range.
    pub fn ready(&self) -> &Value {
        &self.ready
    }

    pub fn camera_ip(&self) -> Ipv4Addr {
        self.camera_ip
    }

    pub fn servo_link(&self) -> Option<&Path> {
        self.servo_link.as_deref()
    }

    /// The next line the rig prints, as JSON.
    pub fn read(&mut self, timeout: Duration) -> Result<Value, SimRigError> {
        let line = self.lines.recv_timeout(timeout).map_err(|e| match e {
            mpsc::RecvTimeoutError::Timeout => SimRigError::Timeout(timeout),
            mpsc::RecvTimeoutError::Disconnected => SimRigError::Ended,
        })?;
        serde_json::from_str(&line).map_err(|_| SimRigError::NotJson(line))
    }

    /// Send one control line and read its answer, which must say `"ok": true`.
    pub fn command(&mut self, line: &str) -> Result<Value, SimRigError> {
        let stdin = self.stdin.as_mut().ok_or(SimRigError::Ended)?;
        writeln!(stdin, "{line}")
            .and_then(|()| stdin.flush())
            .map_err(SimRigError::Channel)?;
        let reply = self.read(Duration::from_secs(60))?;
        if reply["ok"] == true {
            Ok(reply)
        } else {
            Err(SimRigError::Refused {
                line: line.to_string(),
                reply,
            })
        }
    }

    /// `focusd serve`'s settings for this rig (`FOCUSD__…` variables): its servo link, its
    /// camera, and the lens the rig simulates.
    pub fn daemon_env(&self) -> Vec<(String, String)> {
        let mut env = vec![(
            "FOCUSD__CAMERA__DEVICE".to_string(),
            self.camera_ip.to_string(),
        )];
        if let Some(link) = &self.servo_link {
            env.push((
                "FOCUSD__SERVO__PORT".to_string(),
                link.display().to_string(),
            ));
        }
        for (key, var) in [
            ("pixel_pitch_um", "FOCUSD__CAMERA__PIXEL_PITCH_UM"),
            ("focal_length_mm", "FOCUSD__CAMERA__FOCAL_LENGTH_MM"),
            ("f_number", "FOCUSD__CAMERA__F_NUMBER"),
        ] {
            if let Some(v) = self.ready[key].as_f64() {
                env.push((var.to_string(), v.to_string()));
            }
        }
        env
    }

    /// Its exit status, if it has exited.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Kill it now (a rig that dies under the daemon).
    pub fn kill(&mut self) {
        // It may have exited already: then there is nothing to kill.
        self.child.kill().ok();
        self.child.wait().ok();
    }
}

impl Drop for SimRig {
    fn drop(&mut self) {
        // EOF on the control channel: the rig exits by itself, removing what it set up.
        self.stdin = None;
        let until = Instant::now() + Duration::from_secs(5);
        while Instant::now() < until {
            if self.exited().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.kill();
    }
}
