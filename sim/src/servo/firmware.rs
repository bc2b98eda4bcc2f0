//! The controller firmware, as pure logic: packets in, packets out, `tick(now_s)` advances the
//! motion model. No I/O and no clock of its own (the link thread supplies both), so the protocol
//! behaviour is unit-tested here deterministically.

use firmware_protocol::{
    faults, flags, DecodeError, Identity, Message, MessageError, MoveDone, MoveResult, MoveTo,
    NakReason, Packet, Status, PROTOCOL_VERSION,
};

use super::motion::{backlash_follow, profile_step};

/// Axis and firmware parameters (what the firmware reports in IdentifyReply, plus the physics).
#[derive(Debug, Clone, PartialEq)]
pub struct AxisConfig {
    pub min_position_steps: i32,
    pub max_position_steps: i32,
    pub steps_per_mm: f32,
    pub max_speed_steps_per_s: u32,
    pub acceleration_steps_per_s2: u32,
    pub homing_speed_steps_per_s: u32,
    pub settle_time_ms: u16,
    /// Mechanical backlash between motor and lens carriage.
    pub backlash_steps: f64,
    /// Backlash the firmware compensates (equal to `backlash_steps` for a calibrated unit).
    pub backlash_compensation_steps: f64,
    /// How long motor and carriage must disagree before the firmware declares a stall.
    pub stall_detect_ms: u32,
    /// Where the lens carriage is at power-on, in homed coordinates (home switch at 0).
    pub initial_lens_position_steps: f64,
}

impl Default for AxisConfig {
    /// A plausible focus lens on a micro-stepped lead screw: 30 mm of travel at 400 steps/mm,
    /// 20 mm/s, 0.25 g-ish acceleration, 0.03 mm of backlash.
    fn default() -> Self {
        Self {
            min_position_steps: 0,
            max_position_steps: 12_000,
            steps_per_mm: 400.0,
            max_speed_steps_per_s: 8_000,
            acceleration_steps_per_s2: 40_000,
            homing_speed_steps_per_s: 4_000,
            settle_time_ms: 20,
            backlash_steps: 12.0,
            backlash_compensation_steps: 12.0,
            stall_detect_ms: 20,
            initial_lens_position_steps: 3_000.0,
        }
    }
}

/// Firmware identity knobs (a different schema hash emulates a firmware built from another
/// message table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FirmwareInfo {
    pub firmware_version: [u8; 3],
    pub schema_hash: u32,
}

impl Default for FirmwareInfo {
    fn default() -> Self {
        Self {
            firmware_version: [1, 2, 0],
            schema_hash: firmware_protocol::SCHEMA_HASH,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Idle,
    /// Moving towards `motor_target` on behalf of command `seq`; `stopping` after a Stop.
    Moving {
        seq: u8,
        stopping: bool,
    },
    /// Homing: `release` = first moving off an already active switch.
    Homing {
        seq: u8,
        release: bool,
    },
    /// At rest, waiting out the settle time before reporting `result`.
    Settling {
        seq: u8,
        until_s: f64,
        result: MoveResult,
    },
}

/// Counters the firmware keeps (the link adds its own).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FirmwareCounters {
    pub commands: u64,
    pub duplicates: u64,
    pub naks_sent: u64,
    pub bad_frames: u64,
    pub moves_completed: u64,
    pub stalls: u64,
}

/// The simulated controller firmware.
#[derive(Debug, Clone)]
pub struct Firmware {
    axis: AxisConfig,
    info: FirmwareInfo,
    boot_id: u32,
    // Firmware's view (its own counter frame, reset to 0 at boot).
    motor_count: f64,
    lens_estimate: f64,
    velocity: f64,
    motor_target: f64,
    speed_limit: f64,
    target_steps: i32,
    homed: bool,
    faults: u8,
    phase: Phase,
    move_seq: u8,
    last_result: Option<MoveResult>,
    // Physical truth, in homed coordinates (home switch at 0).
    motor_phys: f64,
    lens_phys: f64,
    stall_at_steps: Option<f64>,
    blocked_s: f64,
    last_tick_s: Option<f64>,
    /// Hold a reached motion in its settle phase (see [`Firmware::set_settle_hold`]).
    settle_hold: bool,
    /// Last mutating command and its reply, to answer retransmissions without re-executing.
    dup_cache: Option<(u8, Message, Packet)>,
    event_seq: u8,
    counters: FirmwareCounters,
}

impl Firmware {
    /// Powers the controller on. The lens carriage is where `axis.initial_lens_position_steps`
    /// says; the firmware does not know it (unhomed, counter 0).
    pub fn new(axis: AxisConfig, info: FirmwareInfo, boot_id: u32) -> Self {
        let lens = axis.initial_lens_position_steps;
        let mut fw = Self {
            axis,
            info,
            boot_id,
            motor_count: 0.0,
            lens_estimate: 0.0,
            velocity: 0.0,
            motor_target: 0.0,
            speed_limit: 0.0,
            target_steps: 0,
            homed: false,
            faults: 0,
            phase: Phase::Idle,
            move_seq: 0,
            last_result: None,
            motor_phys: lens,
            lens_phys: lens,
            stall_at_steps: None,
            blocked_s: 0.0,
            last_tick_s: None,
            settle_hold: false,
            dup_cache: None,
            event_seq: 0,
            counters: FirmwareCounters::default(),
        };
        fw.reboot(boot_id);
        fw
    }

    /// A controller reset: the lens stays where it physically is, everything else is forgotten.
    /// Returns the Booted event to send.
    pub fn reboot(&mut self, boot_id: u32) -> Packet {
        self.boot_id = boot_id;
        self.motor_count = 0.0;
        self.lens_estimate = 0.0;
        self.velocity = 0.0;
        self.motor_target = 0.0;
        self.target_steps = 0;
        self.homed = false;
        self.faults = 0;
        self.phase = Phase::Idle;
        self.move_seq = 0;
        self.last_result = None;
        self.blocked_s = 0.0;
        self.dup_cache = None;
        self.event_seq = 0;
        Packet {
            seq: self.next_event_seq(),
            message: Message::Booted { boot_id },
        }
    }

    fn next_event_seq(&mut self) -> u8 {
        let s = self.event_seq;
        self.event_seq = self.event_seq.wrapping_add(1);
        s
    }

    /// Where the lens carriage physically is (homed coordinates): what a camera would see.
    pub fn lens_position_steps(&self) -> f64 {
        self.lens_phys
    }

    pub fn boot_id(&self) -> u32 {
        self.boot_id
    }

    pub fn axis(&self) -> &AxisConfig {
        &self.axis
    }

    pub fn counters(&self) -> FirmwareCounters {
        self.counters
    }

    pub fn set_info(&mut self, info: FirmwareInfo) {
        self.info = info;
    }

    /// Jams the carriage when it reaches `position` (homed coordinates); `None` clears the jam.
    pub fn set_stall_at(&mut self, position: Option<i32>) {
        self.stall_at_steps = position.map(f64::from);
    }

    /// Whether time-driven work is pending (the link thread then ticks at 1 kHz).
    pub fn is_active(&self) -> bool {
        self.phase != Phase::Idle
    }

    fn position_steps(&self) -> i32 {
        self.lens_estimate.round() as i32
    }

    /// While set, a motion that reached its target stays in its settle phase (reported as
    /// moving) instead of completing. Not firmware behaviour: the simulated rig holds the lens
    /// there until its camera has rendered the new position, so rendering never runs on the
    /// camera's control thread (a real sensor exposes in milliseconds).
    pub fn set_settle_hold(&mut self, hold: bool) {
        self.settle_hold = hold;
    }

    /// Settling after a move that reached its target, past the settle time: what the hold
    /// applies to.
    pub fn reached_and_settled(&self, now_s: f64) -> bool {
        matches!(
            self.phase,
            Phase::Settling {
                until_s,
                result: MoveResult::Reached,
                ..
            } if now_s >= until_s
        )
    }

    pub fn status(&self) -> Status {
        let mut f = 0;
        if self.phase != Phase::Idle {
            f |= flags::MOVING;
        }
        if self.homed {
            f |= flags::HOMED;
        }
        if matches!(
            self.phase,
            Phase::Homing { .. }
                | Phase::Settling {
                    result: MoveResult::Homed,
                    ..
                }
        ) {
            f |= flags::HOMING;
        }
        Status {
            position_steps: self.position_steps(),
            target_steps: self.target_steps,
            flags: f,
            faults: self.faults,
            move_seq: self.move_seq,
            last_result: self.last_result,
            boot_id: self.boot_id,
        }
    }

    fn identity(&self) -> Identity {
        Identity {
            firmware_version: self.info.firmware_version,
            protocol_version: PROTOCOL_VERSION,
            schema_hash: self.info.schema_hash,
            boot_id: self.boot_id,
            min_position_steps: self.axis.min_position_steps,
            max_position_steps: self.axis.max_position_steps,
            steps_per_mm: self.axis.steps_per_mm,
            max_speed_steps_per_s: self.axis.max_speed_steps_per_s,
            acceleration_steps_per_s2: self.axis.acceleration_steps_per_s2,
            homing_speed_steps_per_s: self.axis.homing_speed_steps_per_s,
            settle_time_ms: self.axis.settle_time_ms,
        }
    }

    fn nak(&mut self, seq: u8, command_id: u8, reason: NakReason) -> Packet {
        self.counters.naks_sent += 1;
        Packet {
            seq,
            message: Message::Nak { command_id, reason },
        }
    }

    /// Answers a frame the decoder rejected. Corrupted frames get a BadCrc Nak (seq 0: the
    /// header cannot be trusted) so the host retransmits at once instead of waiting.
    pub fn handle_decode_error(&mut self, err: &DecodeError) -> Option<Packet> {
        self.counters.bad_frames += 1;
        Some(match *err {
            DecodeError::Overflow
            | DecodeError::Cobs
            | DecodeError::TooShort { .. }
            | DecodeError::BadCrc { .. } => self.nak(0, 0, NakReason::BadCrc),
            DecodeError::LengthMismatch { seq, msg_id } => {
                self.nak(seq, msg_id, NakReason::BadLength)
            }
            DecodeError::BadVersion { seq, msg_id, .. } => {
                self.nak(seq, msg_id, NakReason::BadVersion)
            }
            DecodeError::Message { seq, msg_id, error } => {
                let reason = match error {
                    MessageError::UnknownMessage => NakReason::UnknownMessage,
                    MessageError::BadLength { .. } => NakReason::BadLength,
                    MessageError::BadValue => NakReason::OutOfRange,
                };
                self.nak(seq, msg_id, reason)
            }
        })
    }

    /// Handles a decoded packet; returns the reply and the events it caused (the MoveDone of a
    /// superseded motion, the MoveDone of a move that had nothing to do), in wire order.
    pub fn handle_packet(&mut self, packet: Packet) -> (Option<Packet>, Vec<Packet>) {
        let Packet { seq, message } = packet;
        if !message.is_command() {
            return (
                Some(self.nak(seq, message.id(), NakReason::UnknownMessage)),
                Vec::new(),
            );
        }
        self.counters.commands += 1;
        if message.is_mutating() {
            if let Some((s, m, reply)) = &self.dup_cache {
                if *s == seq && *m == message {
                    self.counters.duplicates += 1;
                    return (Some(*reply), Vec::new());
                }
            }
        }
        let id = message.id();
        let ack = Packet {
            seq,
            message: Message::Ack { command_id: id },
        };
        let mut events = Vec::new();
        let reply = match message {
            Message::Identify => {
                // A new host session: forget the duplicate cache.
                self.dup_cache = None;
                Packet {
                    seq,
                    message: Message::IdentifyReply(self.identity()),
                }
            }
            Message::GetStatus => Packet {
                seq,
                message: Message::Status(self.status()),
            },
            Message::Home => {
                if !matches!(self.phase, Phase::Homing { .. }) {
                    events.extend(self.supersede());
                    self.start_homing(seq);
                }
                ack
            }
            Message::MoveTo(m) => match self.check_move(&m) {
                Err(reason) => self.nak(seq, id, reason),
                Ok(()) => {
                    events.extend(self.supersede());
                    events.extend(self.start_move(seq, m));
                    ack
                }
            },
            Message::Stop => {
                self.stop();
                ack
            }
            // Replies and events were rejected above.
            _ => self.nak(seq, id, NakReason::UnknownMessage),
        };
        if message.is_mutating() {
            self.dup_cache = Some((seq, message, reply));
        }
        (Some(reply), events)
    }

    fn check_move(&self, m: &MoveTo) -> Result<(), NakReason> {
        let homing = matches!(
            self.phase,
            Phase::Homing { .. }
                | Phase::Settling {
                    result: MoveResult::Homed,
                    ..
                }
        );
        if homing {
            return Err(NakReason::Busy);
        }
        if self.faults & faults::STALLED != 0 {
            return Err(NakReason::Stalled);
        }
        if !self.homed {
            return Err(NakReason::NotHomed);
        }
        if m.position_steps < self.axis.min_position_steps
            || m.position_steps > self.axis.max_position_steps
        {
            return Err(NakReason::OutOfRange);
        }
        Ok(())
    }

    /// Ends a running motion in favour of a new command; the old one reports Stopped.
    fn supersede(&mut self) -> Option<Packet> {
        match self.phase {
            Phase::Idle => None,
            // At rest already: the motion is over, only its settle time is cut short.
            Phase::Settling { seq, result, .. } => Some(self.complete(seq, result)),
            Phase::Moving { seq, .. } | Phase::Homing { seq, .. } => {
                self.last_result = Some(MoveResult::Stopped);
                self.phase = Phase::Idle;
                Some(self.move_done(seq, MoveResult::Stopped))
            }
        }
    }

    /// Ends a motion with `result` (after settling) and applies what the result implies.
    fn complete(&mut self, seq: u8, result: MoveResult) -> Packet {
        self.phase = Phase::Idle;
        self.last_result = Some(result);
        match result {
            MoveResult::Homed => {
                self.homed = true;
                self.faults = 0;
            }
            MoveResult::HomingFailed => self.faults |= faults::HOMING_FAILED,
            _ => {}
        }
        self.move_done(seq, result)
    }

    fn move_done(&mut self, move_seq: u8, result: MoveResult) -> Packet {
        self.counters.moves_completed += 1;
        Packet {
            seq: self.next_event_seq(),
            message: Message::MoveDone(MoveDone {
                move_seq,
                result,
                position_steps: self.position_steps(),
            }),
        }
    }

    fn start_move(&mut self, seq: u8, m: MoveTo) -> Option<Packet> {
        let target = f64::from(m.position_steps);
        self.target_steps = m.position_steps;
        self.move_seq = seq;
        let cap = f64::from(self.axis.max_speed_steps_per_s);
        self.speed_limit = match m.max_speed_steps_per_s {
            0 => cap,
            v => f64::from(v).min(cap),
        };
        // Backlash compensation: approaching from above, the motor must go `b` further.
        let b = self.axis.backlash_compensation_steps;
        self.motor_target = if target > self.lens_estimate {
            target
        } else if target < self.lens_estimate {
            target - b
        } else {
            self.motor_count
        };
        if self.motor_target == self.motor_count && self.velocity == 0.0 {
            // Already there: done at once, no settle needed.
            self.last_result = Some(MoveResult::Reached);
            return Some(self.move_done(seq, MoveResult::Reached));
        }
        self.phase = Phase::Moving {
            seq,
            stopping: false,
        };
        None
    }

    fn start_homing(&mut self, seq: u8) {
        self.move_seq = seq;
        self.target_steps = 0;
        self.homed = false;
        self.speed_limit = f64::from(self.axis.homing_speed_steps_per_s);
        let travel = f64::from(self.axis.max_position_steps - self.axis.min_position_steps).abs()
            + 2.0 * self.axis.backlash_steps
            + 100.0;
        let release = self.lens_phys <= 0.0;
        self.motor_target = if release {
            self.motor_count + travel
        } else {
            self.motor_count - travel
        };
        self.phase = Phase::Homing { seq, release };
    }

    fn stop(&mut self) {
        let seq = match self.phase {
            Phase::Moving { seq, .. } | Phase::Homing { seq, .. } => seq,
            Phase::Idle | Phase::Settling { .. } => return,
        };
        // Brake at full deceleration from here.
        let a = f64::from(self.axis.acceleration_steps_per_s2.max(1));
        let braking = self.velocity * self.velocity.abs() / (2.0 * a);
        self.motor_target = (self.motor_count + braking).round();
        self.target_steps = (self.lens_estimate + braking).round() as i32;
        self.phase = Phase::Moving {
            seq,
            stopping: true,
        };
    }

    /// Advances the motion model to `now_s` (seconds on the link's clock); returns the MoveDone
    /// event of a motion that ended.
    pub fn tick(&mut self, now_s: f64) -> Option<Packet> {
        let dt = match self.last_tick_s {
            Some(t) => (now_s - t).clamp(0.0, 0.05),
            None => 0.0,
        };
        self.last_tick_s = Some(now_s);
        match self.phase {
            Phase::Idle => None,
            Phase::Settling {
                seq,
                until_s,
                result,
            } => {
                if now_s < until_s || (self.settle_hold && result == MoveResult::Reached) {
                    return None;
                }
                Some(self.complete(seq, result))
            }
            Phase::Moving { seq, stopping } => {
                let blocked = self.integrate(dt);
                if let Some(ev) = self.check_stall(seq, blocked, dt) {
                    return Some(ev);
                }
                if self.arrived() {
                    let result = if stopping {
                        MoveResult::Stopped
                    } else {
                        MoveResult::Reached
                    };
                    self.settle(seq, now_s, result);
                }
                None
            }
            Phase::Homing { seq, release } => {
                let blocked = self.integrate(dt);
                if let Some(ev) = self.check_stall(seq, blocked, dt) {
                    return Some(ev);
                }
                if release && self.lens_phys > 0.0 {
                    // Off the switch: now seek it from above.
                    self.start_homing(seq);
                } else if !release && self.lens_phys <= 0.0 {
                    // The switch edge latches the position (an interrupt on real hardware).
                    self.lens_phys = 0.0;
                    self.motor_phys = -self.axis.backlash_steps;
                    self.lens_estimate = 0.0;
                    self.motor_count = -self.axis.backlash_compensation_steps;
                    self.motor_target = self.motor_count;
                    self.velocity = 0.0;
                    self.settle(seq, now_s, MoveResult::Homed);
                } else if self.arrived() {
                    self.settle(seq, now_s, MoveResult::HomingFailed);
                }
                None
            }
        }
    }

    fn arrived(&self) -> bool {
        self.motor_count == self.motor_target && self.velocity == 0.0
    }

    fn settle(&mut self, seq: u8, now_s: f64, result: MoveResult) {
        self.phase = Phase::Settling {
            seq,
            until_s: now_s + f64::from(self.axis.settle_time_ms) / 1000.0,
            result,
        };
    }

    /// Integrates the motor over `dt` and lets the carriage follow; returns whether the carriage
    /// is jammed against the stall point while the motor pushes it.
    fn integrate(&mut self, dt: f64) -> bool {
        let accel = f64::from(self.axis.acceleration_steps_per_s2.max(1));
        let (p, v) = profile_step(
            self.motor_count,
            self.velocity,
            self.motor_target,
            self.speed_limit.max(1.0),
            accel,
            dt,
        );
        let delta = p - self.motor_count;
        self.motor_count = p;
        self.velocity = v;
        self.lens_estimate = backlash_follow(
            self.lens_estimate,
            self.motor_count,
            self.axis.backlash_compensation_steps,
        );
        let b = self.axis.backlash_steps;
        let new_motor = self.motor_phys + delta;
        let new_lens = backlash_follow(self.lens_phys, new_motor, b);
        if let Some(x) = self.stall_at_steps {
            let at = (self.lens_phys - x).abs() < 1e-9;
            let crosses =
                (self.lens_phys - x) * (new_lens - x) < 0.0 || (new_lens - x).abs() < 1e-9;
            if (at && new_lens != self.lens_phys) || (!at && crosses) {
                self.lens_phys = x;
                let clamped = new_motor.clamp(x - b, x);
                self.motor_phys = clamped;
                return (clamped - new_motor).abs() > 1e-9;
            }
        }
        self.motor_phys = new_motor;
        self.lens_phys = new_lens;
        false
    }

    fn check_stall(&mut self, seq: u8, blocked: bool, dt: f64) -> Option<Packet> {
        if !blocked {
            self.blocked_s = 0.0;
            return None;
        }
        self.blocked_s += dt;
        if self.blocked_s * 1000.0 < f64::from(self.axis.stall_detect_ms) {
            return None;
        }
        self.blocked_s = 0.0;
        self.velocity = 0.0;
        self.motor_target = self.motor_count;
        self.homed = false;
        self.faults |= faults::STALLED;
        self.phase = Phase::Idle;
        self.last_result = Some(MoveResult::Stalled);
        self.counters.stalls += 1;
        Some(self.move_done(seq, MoveResult::Stalled))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fw() -> Firmware {
        Firmware::new(AxisConfig::default(), FirmwareInfo::default(), 0xB007)
    }

    fn cmd(fw: &mut Firmware, seq: u8, message: Message) -> Message {
        let (reply, _) = fw.handle_packet(Packet { seq, message });
        let reply = reply.expect("every command is answered");
        assert_eq!(reply.seq, seq, "replies echo the command seq");
        reply.message
    }

    /// Ticks at 1 kHz until an event comes out (or `max_s` passes).
    fn run_until_event(fw: &mut Firmware, t: &mut f64, max_s: f64) -> Option<MoveDone> {
        let end = *t + max_s;
        while *t < end {
            *t += 0.001;
            if let Some(Packet {
                message: Message::MoveDone(d),
                ..
            }) = fw.tick(*t)
            {
                return Some(d);
            }
        }
        None
    }

    fn move_to(position_steps: i32) -> Message {
        Message::MoveTo(MoveTo {
            position_steps,
            max_speed_steps_per_s: 0,
        })
    }

    fn homed_fw(t: &mut f64) -> Firmware {
        let mut f = fw();
        assert_eq!(
            cmd(&mut f, 1, Message::Home),
            Message::Ack { command_id: 2 }
        );
        let done = run_until_event(&mut f, t, 5.0).expect("homing ends");
        assert_eq!(done.result, MoveResult::Homed);
        assert_eq!(done.move_seq, 1);
        assert_eq!(done.position_steps, 0);
        f
    }

    #[test]
    fn a_held_settle_keeps_the_move_open_until_released() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        f.set_settle_hold(true);
        assert_eq!(
            cmd(&mut f, 9, move_to(2000)),
            Message::Ack { command_id: 3 }
        );
        // Held: arrived and settled, but no MoveDone, and the status says moving.
        assert!(run_until_event(&mut f, &mut t, 3.0).is_none());
        assert!(f.reached_and_settled(t));
        assert!(f.status().moving());
        assert!((f.lens_position_steps() - 2000.0).abs() < 1e-6);
        f.set_settle_hold(false);
        let d = run_until_event(&mut f, &mut t, 0.01).expect("released");
        assert_eq!((d.move_seq, d.result), (9, MoveResult::Reached));
        assert!(!f.status().moving());
        // Homing is never held.
        f.set_settle_hold(true);
        cmd(&mut f, 10, Message::Home);
        let d = run_until_event(&mut f, &mut t, 5.0).expect("homing is not held");
        assert_eq!(d.result, MoveResult::Homed);
    }

    #[test]
    fn refuses_moves_before_homing() {
        let mut f = fw();
        assert_eq!(
            cmd(&mut f, 5, move_to(100)),
            Message::Nak {
                command_id: 3,
                reason: NakReason::NotHomed
            }
        );
        assert!(!f.status().homed());
    }

    #[test]
    fn homing_finds_the_switch_and_takes_the_expected_time() {
        let mut t = 0.0;
        let f = homed_fw(&mut t);
        assert_eq!(f.lens_position_steps(), 0.0);
        let s = f.status();
        assert!(s.homed() && !s.moving() && s.faults == 0);
        // 3000 steps at 4000 steps/s plus ramps and 20 ms settle: about 0.87 s.
        assert!(t > 0.8 && t < 1.0, "homing took {t} s");
    }

    #[test]
    fn moves_reach_the_target_with_backlash_compensated_both_ways() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        for (i, target) in [5000, 1000, 1001, 12_000, 0, 7777].into_iter().enumerate() {
            let seq = 10 + i as u8;
            assert_eq!(
                cmd(&mut f, seq, move_to(target)),
                Message::Ack { command_id: 3 }
            );
            let d = run_until_event(&mut f, &mut t, 5.0).expect("move ends");
            assert_eq!(d.move_seq, seq);
            assert_eq!(d.result, MoveResult::Reached);
            assert_eq!(d.position_steps, target);
            assert!(
                (f.lens_position_steps() - f64::from(target)).abs() < 1e-6,
                "lens at {} for target {target}",
                f.lens_position_steps()
            );
        }
    }

    #[test]
    fn without_compensation_the_lens_lags_by_the_backlash_after_reversal() {
        let axis = AxisConfig {
            backlash_compensation_steps: 0.0,
            ..AxisConfig::default()
        };
        let mut f = Firmware::new(axis, FirmwareInfo::default(), 1);
        let mut t = 0.0;
        cmd(&mut f, 1, Message::Home);
        run_until_event(&mut f, &mut t, 5.0).unwrap();
        // Homing ends on a negative approach; the first positive move must take up the slack.
        cmd(&mut f, 2, move_to(5000));
        let d = run_until_event(&mut f, &mut t, 5.0).unwrap();
        assert_eq!(d.position_steps, 5000, "the firmware believes it is there");
        assert!(
            (f.lens_position_steps() - 4988.0).abs() < 1e-6,
            "but the lens lags"
        );
        cmd(&mut f, 3, move_to(4000));
        run_until_event(&mut f, &mut t, 5.0).unwrap();
        assert!((f.lens_position_steps() - 4000.0).abs() < 1e-6);
    }

    #[test]
    fn retransmitted_move_is_answered_from_the_cache_not_re_executed() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        let first = cmd(&mut f, 42, move_to(2000));
        run_until_event(&mut f, &mut t, 5.0).unwrap();
        // The host did not see the Ack and retransmits after the move finished.
        let again = cmd(&mut f, 42, move_to(2000));
        assert_eq!(first, again);
        assert_eq!(f.counters().duplicates, 1);
        assert!(
            !f.status().moving(),
            "a duplicate must not start a new motion"
        );
        assert!(run_until_event(&mut f, &mut t, 0.2).is_none());
        // Same seq, other payload: a new command, executed.
        cmd(&mut f, 42, move_to(2500));
        assert_eq!(
            run_until_event(&mut f, &mut t, 5.0).unwrap().position_steps,
            2500
        );
        // Identify starts a new session and clears the cache.
        cmd(&mut f, 43, move_to(100));
        run_until_event(&mut f, &mut t, 5.0).unwrap();
        cmd(&mut f, 44, Message::Identify);
        cmd(&mut f, 43, move_to(100));
        assert_eq!(f.counters().duplicates, 1);
    }

    #[test]
    fn soft_limits_and_wrong_direction_messages_are_refused() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        for bad in [-1, 12_001, i32::MIN, i32::MAX] {
            assert_eq!(
                cmd(&mut f, 7, move_to(bad)),
                Message::Nak {
                    command_id: 3,
                    reason: NakReason::OutOfRange
                }
            );
        }
        assert_eq!(
            cmd(&mut f, 8, Message::Ack { command_id: 1 }),
            Message::Nak {
                command_id: firmware_protocol::message::id::ACK,
                reason: NakReason::UnknownMessage
            }
        );
    }

    #[test]
    fn stall_latches_a_fault_and_loses_homing() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        f.set_stall_at(Some(3000));
        cmd(&mut f, 2, move_to(6000));
        let d = run_until_event(&mut f, &mut t, 5.0).unwrap();
        assert_eq!(d.result, MoveResult::Stalled);
        assert_eq!(f.lens_position_steps(), 3000.0);
        let s = f.status();
        assert!(s.stalled() && !s.homed());
        assert_eq!(
            cmd(&mut f, 3, move_to(100)),
            Message::Nak {
                command_id: 3,
                reason: NakReason::Stalled
            }
        );
        f.set_stall_at(None);
        cmd(&mut f, 4, Message::Home);
        assert_eq!(
            run_until_event(&mut f, &mut t, 5.0).unwrap().result,
            MoveResult::Homed
        );
        assert!(!f.status().stalled());
    }

    #[test]
    fn a_move_during_the_settle_time_completes_the_previous_one_as_reached() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        cmd(&mut f, 2, move_to(300));
        // Run until at rest (settling), without letting the settle time pass.
        while f.status().position_steps != 300 || f.velocity != 0.0 {
            t += 0.001;
            assert!(f.tick(t).is_none());
        }
        let (reply, events) = f.handle_packet(Packet {
            seq: 3,
            message: move_to(300),
        });
        assert_eq!(reply.unwrap().message, Message::Ack { command_id: 3 });
        let done: Vec<MoveDone> = events
            .iter()
            .map(|p| match p.message {
                Message::MoveDone(d) => d,
                ref other => panic!("unexpected {other:?}"),
            })
            .collect();
        assert_eq!(done.len(), 2, "both motions report");
        assert_eq!((done[0].move_seq, done[0].result), (2, MoveResult::Reached));
        assert_eq!((done[1].move_seq, done[1].result), (3, MoveResult::Reached));
    }

    #[test]
    fn stop_brakes_early() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        cmd(&mut f, 2, move_to(12_000));
        for _ in 0..300 {
            t += 0.001;
            assert!(f.tick(t).is_none());
        }
        cmd(&mut f, 3, Message::Stop);
        let d = run_until_event(&mut f, &mut t, 5.0).unwrap();
        assert_eq!((d.move_seq, d.result), (2, MoveResult::Stopped));
        assert!(
            d.position_steps > 500 && d.position_steps < 4000,
            "{}",
            d.position_steps
        );
    }

    #[test]
    fn reboot_forgets_homing_but_not_the_lens() {
        let mut t = 0.0;
        let mut f = homed_fw(&mut t);
        cmd(&mut f, 2, move_to(4000));
        run_until_event(&mut f, &mut t, 5.0).unwrap();
        let booted = f.reboot(0xABCD);
        assert_eq!(booted.message, Message::Booted { boot_id: 0xABCD });
        assert_eq!(f.lens_position_steps(), 4000.0);
        let s = f.status();
        assert!(!s.homed());
        assert_eq!((s.position_steps, s.boot_id), (0, 0xABCD));
        cmd(&mut f, 3, Message::Home);
        assert_eq!(
            run_until_event(&mut f, &mut t, 5.0).unwrap().result,
            MoveResult::Homed
        );
        assert_eq!(f.lens_position_steps(), 0.0);
    }

    #[test]
    fn corrupted_frames_get_a_bad_crc_nak() {
        let mut f = fw();
        let nak = f
            .handle_decode_error(&DecodeError::BadCrc {
                expected: 1,
                got: 2,
            })
            .unwrap();
        assert_eq!(
            nak.message,
            Message::Nak {
                command_id: 0,
                reason: NakReason::BadCrc
            }
        );
        assert_eq!(f.counters().bad_frames, 1);
    }
}
