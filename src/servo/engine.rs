//! The protocol engine: one connected session over a [`Transport`]. Synchronous and single-
//! threaded (the driver thread owns it): stop-and-wait commands with bounded retransmission,
//! waiting for motions with status polling as the fallback for a lost MoveDone.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use firmware_protocol::{
    DecodeError, Frame, FrameDecoder, Identity, Message, MoveDone, MoveResult, MoveTo, NakReason,
    Packet, Status, PROTOCOL_VERSION, SCHEMA_HASH,
};

use super::transport::Transport;
use super::{bump, ControllerInfo, Counters, MoveReport, ServoConfig, ServoError};

/// What the engine may be asked to check between reads while a motion runs (a Stop request).
pub(crate) trait Interrupts {
    /// True when the caller wants the running motion stopped.
    fn stop_requested(&mut self) -> bool;
}

/// No interrupts (used at connect and homing during recovery).
pub(crate) struct NoInterrupts;

impl Interrupts for NoInterrupts {
    fn stop_requested(&mut self) -> bool {
        false
    }
}

/// Which kind of motion we are waiting for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MotionKind {
    Move { target_steps: i32 },
    Home,
}

pub(crate) struct Engine<T: Transport> {
    io: T,
    decoder: FrameDecoder,
    next_seq: u8,
    cfg: Arc<ServoConfig>,
    counters: Arc<Counters>,
    /// Events (MoveDone, Booted) that arrived while we waited for a reply.
    events: VecDeque<Packet>,
    identity: Option<Identity>,
    last_status: Option<Status>,
}

fn command_name(m: &Message) -> &'static str {
    match m {
        Message::Identify => "Identify",
        Message::Home => "Home",
        Message::MoveTo(_) => "MoveTo",
        Message::Stop => "Stop",
        Message::GetStatus => "GetStatus",
        _ => "a reply message",
    }
}

fn is_reply(m: &Message) -> bool {
    matches!(
        m,
        Message::IdentifyReply(_) | Message::Status(_) | Message::Ack { .. } | Message::Nak { .. }
    )
}

fn io_lost(e: std::io::Error) -> ServoError {
    ServoError::Disconnected(e.to_string())
}

impl<T: Transport> Engine<T> {
    /// Wraps an opened transport; `first_seq` should differ between sessions.
    pub(crate) fn new(
        io: T,
        cfg: Arc<ServoConfig>,
        counters: Arc<Counters>,
        first_seq: u8,
    ) -> Self {
        Self {
            io,
            decoder: FrameDecoder::new(),
            next_seq: first_seq,
            cfg,
            counters,
            events: VecDeque::new(),
            identity: None,
            last_status: None,
        }
    }

    pub(crate) fn identity(&self) -> Option<&Identity> {
        self.identity.as_ref()
    }

    pub(crate) fn last_status(&self) -> Option<&Status> {
        self.last_status.as_ref()
    }

    fn send(&mut self, seq: u8, message: &Message) -> Result<(), ServoError> {
        let frame = Frame::new(seq, message);
        self.io.write_all(frame.as_bytes()).map_err(io_lost)?;
        bump(&self.counters.frames_sent);
        Ok(())
    }

    /// Reads until `deadline` or until at least one frame completed; returns the results.
    fn read_frames(
        &mut self,
        deadline: Instant,
    ) -> Result<Vec<Result<Packet, DecodeError>>, ServoError> {
        let mut buf = [0u8; 256];
        let mut out = Vec::new();
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(out);
            }
            let n = self.io.read(&mut buf, deadline - now).map_err(io_lost)?;
            let decoder = &mut self.decoder;
            decoder.feed(&buf[..n], |r| out.push(r));
            if !out.is_empty() {
                return Ok(out);
            }
        }
    }

    /// Sends a command and waits for its reply. Each of at most `max_attempts` attempts
    /// transmits and waits `reply_timeout`; a BadCrc Nak ends the attempt at once. A corrupted
    /// incoming frame (possibly our reply) triggers one immediate extra transmission per attempt,
    /// so a burst of garbage cannot use up the whole budget in microseconds. Events seen
    /// meanwhile are queued.
    fn transact(&mut self, message: Message) -> Result<Message, ServoError> {
        let seq = self.next_seq;
        self.next_seq = self.next_seq.wrapping_add(1);
        let name = command_name(&message);
        for attempt in 1..=self.cfg.max_attempts {
            if attempt > 1 {
                bump(&self.counters.retransmissions);
            }
            self.send(seq, &message)?;
            let mut deadline = Instant::now() + self.cfg.reply_timeout;
            let mut early_retransmit_used = false;
            'wait: loop {
                let frames = self.read_frames(deadline)?;
                if frames.is_empty() {
                    bump(&self.counters.reply_timeouts);
                    break 'wait;
                }
                let mut corrupted = false;
                for r in frames {
                    match r {
                        Ok(p) => {
                            bump(&self.counters.frames_received);
                            if !is_reply(&p.message) {
                                self.events.push_back(p);
                            } else if let Message::Nak {
                                reason: NakReason::BadCrc,
                                ..
                            } = p.message
                            {
                                // The controller saw our frame damaged: next attempt now.
                                bump(&self.counters.bad_crc_naks);
                                break 'wait;
                            } else if p.seq == seq {
                                return Ok(p.message);
                            } else {
                                bump(&self.counters.stale_replies);
                            }
                        }
                        Err(DecodeError::BadVersion { version, .. }) => {
                            return Err(ServoError::ProtocolVersion {
                                host: PROTOCOL_VERSION,
                                firmware: version,
                            });
                        }
                        Err(e) => {
                            if !e.is_corruption() {
                                tracing::debug!(error = %e, "ignoring malformed frame");
                            }
                            bump(&self.counters.crc_errors);
                            corrupted = true;
                        }
                    }
                }
                if corrupted && !early_retransmit_used {
                    // It may have been our reply: ask again now (the controller answers a
                    // duplicate from its cache, so this is harmless).
                    early_retransmit_used = true;
                    bump(&self.counters.retransmissions);
                    self.send(seq, &message)?;
                    deadline = Instant::now() + self.cfg.reply_timeout;
                }
            }
        }
        Err(ServoError::NoReply {
            command: name,
            attempts: self.cfg.max_attempts,
            timeout_ms: self.cfg.reply_timeout.as_millis() as u64,
        })
    }

    /// Identify, check versions and the schema hash, validate the axis parameters.
    pub(crate) fn handshake(&mut self) -> Result<ControllerInfo, ServoError> {
        self.events.clear();
        let identity = match self.transact(Message::Identify)? {
            Message::IdentifyReply(i) => i,
            other => return Err(unexpected("Identify", &other)),
        };
        if identity.protocol_version != PROTOCOL_VERSION {
            return Err(ServoError::ProtocolVersion {
                host: PROTOCOL_VERSION,
                firmware: identity.protocol_version,
            });
        }
        if identity.schema_hash != SCHEMA_HASH {
            return Err(ServoError::SchemaMismatch {
                host: SCHEMA_HASH,
                firmware: identity.schema_hash,
            });
        }
        if identity.min_position_steps > identity.max_position_steps
            || !(identity.steps_per_mm.is_finite() && identity.steps_per_mm > 0.0)
            || identity.max_speed_steps_per_s == 0
            || identity.acceleration_steps_per_s2 == 0
            || identity.homing_speed_steps_per_s == 0
        {
            return Err(ServoError::BadIdentity(format!("{identity:?}")));
        }
        self.identity = Some(identity);
        // A Booted event from before this session is not news.
        self.events
            .retain(|p| !matches!(p.message, Message::Booted { .. }));
        Ok(identity)
    }

    fn boot_id(&self) -> u32 {
        self.identity.map_or(0, |i| i.boot_id)
    }

    /// GetStatus; detects a controller reset by its boot id.
    pub(crate) fn status(&mut self) -> Result<Status, ServoError> {
        let status = match self.transact(Message::GetStatus)? {
            Message::Status(s) => s,
            other => return Err(unexpected("GetStatus", &other)),
        };
        self.last_status = Some(status);
        if self.identity.is_some() && status.boot_id != self.boot_id() {
            return Err(ServoError::ControllerReset {
                old_boot_id: self.boot_id(),
                new_boot_id: status.boot_id,
            });
        }
        Ok(status)
    }

    /// Stop (best effort on the way out of a failed wait as well).
    pub(crate) fn stop(&mut self) -> Result<(), ServoError> {
        match self.transact(Message::Stop)? {
            Message::Ack { .. } => Ok(()),
            other => Err(unexpected("Stop", &other)),
        }
    }

    fn identity_or_err(&self) -> Result<Identity, ServoError> {
        self.identity.ok_or_else(|| ServoError::Protocol {
            command: "MoveTo",
            detail: "no Identify before motion".into(),
        })
    }

    /// Homes and waits for completion.
    pub(crate) fn home(&mut self, intr: &mut dyn Interrupts) -> Result<MoveReport, ServoError> {
        let id = self.identity_or_err()?;
        let start = Instant::now();
        let retx0 = self
            .counters
            .retransmissions
            .load(std::sync::atomic::Ordering::Relaxed);
        let seq = self.next_seq;
        match self.transact(Message::Home)? {
            Message::Ack { .. } => {}
            Message::Nak { reason, .. } => return Err(nak_error("Home", reason, 0, &id)),
            other => return Err(unexpected("Home", &other)),
        }
        // Worst case: release the switch and cross the whole range at homing speed.
        let range = f64::from(id.max_position_steps) - f64::from(id.min_position_steps);
        let predicted_s = 2.0 * range / f64::from(id.homing_speed_steps_per_s)
            + 2.0 * f64::from(id.homing_speed_steps_per_s)
                / f64::from(id.acceleration_steps_per_s2)
            + f64::from(id.settle_time_ms) / 1000.0;
        let done = self.wait_motion(seq, MotionKind::Home, predicted_s, intr)?;
        bump(&self.counters.homes);
        Ok(self.report(done.position_steps, 0, start, retx0))
    }

    fn report(&self, position: i32, target: i32, start: Instant, retx0: u64) -> MoveReport {
        let retx = self
            .counters
            .retransmissions
            .load(std::sync::atomic::Ordering::Relaxed);
        MoveReport {
            target_steps: target,
            lens_position_steps: position,
            elapsed: start.elapsed(),
            retransmissions: retx - retx0,
        }
    }

    /// Moves to an absolute position and waits for MoveDone.
    pub(crate) fn move_to(
        &mut self,
        target_steps: i32,
        max_speed_steps_per_s: u32,
        from_steps: Option<i32>,
        intr: &mut dyn Interrupts,
    ) -> Result<MoveReport, ServoError> {
        let id = self.identity_or_err()?;
        if target_steps < id.min_position_steps || target_steps > id.max_position_steps {
            return Err(ServoError::OutOfRange {
                position_steps: target_steps,
                min_steps: id.min_position_steps,
                max_steps: id.max_position_steps,
            });
        }
        let start = Instant::now();
        let retx0 = self
            .counters
            .retransmissions
            .load(std::sync::atomic::Ordering::Relaxed);
        let seq = self.next_seq;
        let cmd = Message::MoveTo(MoveTo {
            position_steps: target_steps,
            max_speed_steps_per_s,
        });
        match self.transact(cmd)? {
            Message::Ack { .. } => {}
            Message::Nak { reason, .. } => {
                return Err(nak_error("MoveTo", reason, target_steps, &id))
            }
            other => return Err(unexpected("MoveTo", &other)),
        }
        let speed = match max_speed_steps_per_s {
            0 => id.max_speed_steps_per_s,
            v => v.min(id.max_speed_steps_per_s),
        };
        // Unknown start: assume the longest move.
        let distance = match from_steps {
            Some(p) => (f64::from(target_steps) - f64::from(p)).abs(),
            None => f64::from(id.max_position_steps) - f64::from(id.min_position_steps),
        };
        let predicted_s = move_time_s(
            distance,
            f64::from(speed),
            f64::from(id.acceleration_steps_per_s2),
        ) + f64::from(id.settle_time_ms) / 1000.0;
        let done = self.wait_motion(seq, MotionKind::Move { target_steps }, predicted_s, intr)?;
        Ok(self.report(done.position_steps, target_steps, start, retx0))
    }

    /// Waits for the MoveDone of command `seq`, polling status every `status_poll_interval`
    /// (and at once after a corrupted frame, which may have been the MoveDone).
    fn wait_motion(
        &mut self,
        seq: u8,
        kind: MotionKind,
        predicted_s: f64,
        intr: &mut dyn Interrupts,
    ) -> Result<MoveDone, ServoError> {
        let timeout = Duration::from_secs_f64(predicted_s.max(0.0) * self.cfg.move_timeout_factor)
            + self.cfg.move_timeout_margin;
        let deadline = Instant::now() + timeout;
        let mut next_poll = Instant::now() + self.cfg.status_poll_interval;
        let mut stop_sent = false;
        loop {
            while let Some(p) = self.events.pop_front() {
                match p.message {
                    Message::MoveDone(d) if d.move_seq == seq => return self.finish(d, kind),
                    Message::Booted { boot_id } if boot_id != self.boot_id() => {
                        return Err(ServoError::ControllerReset {
                            old_boot_id: self.boot_id(),
                            new_boot_id: boot_id,
                        })
                    }
                    _ => bump(&self.counters.stale_replies),
                }
            }
            if !stop_sent && intr.stop_requested() {
                self.stop()?;
                stop_sent = true;
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                // Do not leave the motor running after giving up on it.
                if let Err(e) = self.stop() {
                    tracing::warn!(error = %e, "Stop after a move timeout failed");
                }
                return Err(ServoError::MoveTimeout {
                    target_steps: match kind {
                        MotionKind::Move { target_steps } => target_steps,
                        MotionKind::Home => 0,
                    },
                    timeout_ms: timeout.as_millis() as u64,
                    last_position_steps: self.last_status.map(|s| s.position_steps),
                });
            }
            if now >= next_poll {
                bump(&self.counters.status_polls);
                let s = self.status()?;
                next_poll = Instant::now() + self.cfg.status_poll_interval;
                if !s.moving() && s.move_seq == seq {
                    if let Some(result) = s.last_result {
                        let d = MoveDone {
                            move_seq: seq,
                            result,
                            position_steps: s.position_steps,
                        };
                        return self.finish(d, kind);
                    }
                }
                if !s.moving() && s.move_seq != seq {
                    return Err(ServoError::Protocol {
                        command: command_name(&match kind {
                            MotionKind::Home => Message::Home,
                            MotionKind::Move { .. } => Message::MoveTo(MoveTo {
                                position_steps: 0,
                                max_speed_steps_per_s: 0,
                            }),
                        }),
                        detail: format!(
                            "controller is idle and reports motion {} as its last, not {seq}",
                            s.move_seq
                        ),
                    });
                }
                continue;
            }
            for r in self.read_frames(deadline.min(next_poll))? {
                match r {
                    Ok(p) => {
                        bump(&self.counters.frames_received);
                        if is_reply(&p.message) {
                            bump(&self.counters.stale_replies);
                        } else {
                            self.events.push_back(p);
                        }
                    }
                    Err(_) => {
                        bump(&self.counters.crc_errors);
                        next_poll = Instant::now();
                    }
                }
            }
        }
    }

    fn finish(&mut self, d: MoveDone, kind: MotionKind) -> Result<MoveDone, ServoError> {
        match (d.result, kind) {
            (MoveResult::Reached, MotionKind::Move { target_steps }) => {
                if d.position_steps == target_steps {
                    Ok(d)
                } else {
                    Err(ServoError::Protocol {
                        command: "MoveTo",
                        detail: format!(
                            "MoveDone says reached at {} but the target was {target_steps}",
                            d.position_steps
                        ),
                    })
                }
            }
            (MoveResult::Homed, MotionKind::Home) => Ok(d),
            (MoveResult::Stalled, _) => Err(ServoError::Stalled {
                position_steps: d.position_steps,
            }),
            (MoveResult::Stopped, kind) => Err(ServoError::Stopped {
                position_steps: d.position_steps,
                target_steps: match kind {
                    MotionKind::Move { target_steps } => target_steps,
                    MotionKind::Home => 0,
                },
            }),
            (MoveResult::HomingFailed, _) => Err(ServoError::HomingFailed),
            (result, _) => Err(ServoError::Protocol {
                command: "MoveTo",
                detail: format!("motion ended with {result:?}, which does not fit the command"),
            }),
        }
    }

    /// Reads what arrived while idle; returns a reset error for a Booted event.
    pub(crate) fn drain_idle(&mut self) -> Result<(), ServoError> {
        let frames = self.read_frames(Instant::now() + Duration::from_millis(1))?;
        for r in frames {
            match r {
                Ok(p) => self.events.push_back(p),
                Err(_) => bump(&self.counters.crc_errors),
            }
        }
        while let Some(p) = self.events.pop_front() {
            if let Message::Booted { boot_id } = p.message {
                if boot_id != self.boot_id() {
                    return Err(ServoError::ControllerReset {
                        old_boot_id: self.boot_id(),
                        new_boot_id: boot_id,
                    });
                }
            }
        }
        Ok(())
    }
}

fn unexpected(command: &'static str, got: &Message) -> ServoError {
    ServoError::Protocol {
        command,
        detail: format!("got {got:?}"),
    }
}

fn nak_error(command: &'static str, reason: NakReason, target: i32, id: &Identity) -> ServoError {
    match reason {
        NakReason::OutOfRange => ServoError::OutOfRange {
            position_steps: target,
            min_steps: id.min_position_steps,
            max_steps: id.max_position_steps,
        },
        NakReason::NotHomed => ServoError::NotHomed,
        NakReason::Stalled => ServoError::StallLatched,
        NakReason::Busy => ServoError::Busy,
        reason => ServoError::Refused { command, reason },
    }
}

/// Rest-to-rest trapezoidal move time (accelerate, cruise, decelerate).
pub(crate) fn move_time_s(distance: f64, max_speed: f64, accel: f64) -> f64 {
    let d = distance.abs();
    let d_ramp = max_speed * max_speed / accel;
    if d >= d_ramp {
        2.0 * max_speed / accel + (d - d_ramp) / max_speed
    } else {
        2.0 * (d / accel).sqrt()
    }
}
