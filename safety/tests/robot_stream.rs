//! SR-PLAUS and SR-TIMING on the robot's stream: implausible, frozen, lost, late and
//! late-but-plausible packets, and the state deadline's edge.

mod common;

use common::*;
use devices::kinematics::{A1, SLIDER};
use devices::{MotionMode, RobotState, RobotStatus};
use safety::{RequirementId, SafetyContext};

#[test]
fn implausible_encoders_trip() {
    let c = ctx(MotionMode::Hold, true);
    // NaN encoder: immediate.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    let mut bad = base_motors();
    bad[A1] = f64::NAN;
    let state = ls.state(bad);
    let s = wd.tick(ls.cycle, ls.time, &state, None, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));

    // A 40 µm jump in one packet (plausible_step is 30 µm).
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
    let mut jump = base_motors();
    jump[SLIDER] += 40e-6;
    let s = ls.tick(&mut wd, jump, MotionMode::Hold, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));

    // Lost packets: one is tolerated, four are not.
    for (lost, trips) in [(1u64, false), (4, true)] {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
        ls.seq += lost;
        let s = ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
        assert_eq!(s.tripped, trips, "lost {lost}");
    }

    // The robot reports a fault.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let mut state = ls.state(quantise(&base_motors()));
    state.status = RobotStatus::Fault;
    let s = wd.tick(0, 0.0, &state, None, &c);
    assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));
}

/// A robot adapter that reports its link lost trips SR-TIMING on that very packet, long before
/// the repeated state has aged past the state deadline.
#[test]
fn a_lost_robot_link_trips_timing_at_once() {
    let c = ctx(MotionMode::Rcm, true);
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let state = ls.state(quantise(&base_motors()));
    let period = 1e-3;
    assert!(wd.tick(0, 0.0, &state, None, &c).latched.is_none());
    let lost = RobotState { status: RobotStatus::LinkLost, ..state };
    let s = wd.tick(1, period, &lost, None, &c);
    let trip = s.latched.expect("tripped");
    assert_eq!(trip.requirement, RequirementId::Timing);
    assert!(trip.measured <= 1.5 * period && safety::Limits::builtin().safety.state_deadline > 3.0 * period, "tripped at {} s of state age", trip.measured);
}

#[test]
fn implausible_encoders_frozen_while_the_motor_is_commanded_trip() {
    let c = ctx(MotionMode::Insertion, true);
    let c = SafetyContext { target_depth: Some(200e-6), hand_eye: Some(hand_eye()), ..c };
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    wd.on_perception(&depth_result(1, 0.0, -100e-6, Some(350e-6)));
    let s0 = base_motors()[SLIDER];
    let frozen = quantise(&base_motors());
    // The slider is commanded forward at 0.05 mm/s; its encoder never changes.
    let mut tripped = None;
    for _ in 0..400 {
        let state = ls.state(frozen);
        let command = ls.command(with_slider(base_motors(), s0 + 0.05e-3 * ls.time), MotionMode::Insertion);
        if wd.tick(ls.cycle, ls.time, &state, Some(&command), &c).tripped {
            tripped = wd.latched_trip().cloned();
            break;
        }
        ls.advance();
    }
    let trip = tripped.expect("frozen encoder trips");
    assert_eq!(trip.requirement, RequirementId::Plaus, "{trip}");
    assert!(trip.message.contains("frozen"), "{}", trip.message);
    // 5 µm at 0.05 mm/s is 0.1 s: long before SR-TRACK's 50 µm.
    assert!((trip.time - 0.1).abs() < 0.005, "{trip}");

    // A stationary motor whose encoder does not change is normal.
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    for _ in 0..400 {
        ls.tick(&mut wd, base_motors(), MotionMode::Hold, &ctx(MotionMode::Hold, true));
    }
    assert!(wd.trips().is_empty(), "{:?}", wd.trips());
}

#[test]
fn late_robot_state_trips_timing() {
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let c = ctx(MotionMode::Hold, true);
    let state = ls.state(quantise(&base_motors()));
    // The same packet keeps being read while time moves on: the robot stream stopped.
    let mut tripped_at = None;
    for cycle in 0..100u64 {
        let time = cycle as f64 * DT;
        let s = wd.tick(cycle, time, &state, None, &c);
        if s.tripped {
            tripped_at = Some((cycle, s.latched.map(|t| t.requirement)));
            break;
        }
    }
    let (cycle, requirement) = tripped_at.expect("stale state trips");
    assert_eq!(requirement, Some(RequirementId::Timing));
    let deadline = limits().safety.state_deadline;
    assert_eq!(cycle, (deadline / DT).round() as u64 + 1, "first cycle with age > {} ms", deadline * 1e3);
}

/// One packet that arrives several periods after the previous one (a stalled reader) may carry
/// the encoders' motion over that time: one plausible step per period by its time stamp, the
/// same as lost packets by sequence number; a jump beyond that still trips.
#[test]
fn a_late_packet_may_carry_the_motion_of_the_periods_it_spans() {
    let c = ctx(MotionMode::Hold, true);
    let step = limits().safety.plausible_step;
    for (late_periods, jump, trips) in [(5u64, 4.5 * step, false), (5, 5.5 * step, true), (1, 1.5 * step, true)] {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
        for _ in 1..late_periods {
            ls.advance();
        }
        let mut moved = base_motors();
        moved[SLIDER] += jump;
        let state = ls.state(quantise(&moved));
        let s = wd.tick(ls.cycle, ls.time, &state, None, &c);
        let plaus = s.latched.map(|t| t.requirement) == Some(RequirementId::Plaus);
        assert_eq!(plaus, trips, "{late_periods} periods late, {:.1} um: {:?}", jump * 1e6, s.latched);
    }
}

/// Robot packets exactly the state deadline apart (in control time, a sum of periods) meet it;
/// one period more trips SR-TIMING.
#[test]
fn packets_exactly_the_state_deadline_apart_meet_it() {
    let c = ctx(MotionMode::Hold, true);
    let deadline_periods = (limits().safety.state_deadline / DT).round() as u64;
    for (gap, trips) in [(deadline_periods, false), (deadline_periods + 1, true)] {
        let mut wd = watchdog();
        let mut ls = Lockstep::new();
        ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c);
        // Accumulate the time as the engine does: one period at a time.
        let mut time = ls.time;
        for _ in 1..gap {
            time += DT;
        }
        ls.cycle += gap - 1;
        ls.time = time;
        let state = ls.state(quantise(&base_motors()));
        let s = wd.tick(ls.cycle, ls.time, &state, None, &c);
        let timing = s.latched.as_ref().map(|t| t.requirement) == Some(RequirementId::Timing);
        assert_eq!(timing, trips, "packets {gap} periods apart: {:?}", s.latched);
    }
}

/// One cycle whose packet carries the drives' travel: the encoders read `encoders` (quantised),
/// the command holds them.
fn tick_with_drive(
    ls: &mut Lockstep,
    wd: &mut safety::Watchdog,
    encoders: devices::kinematics::MotorVector,
    drive: devices::kinematics::MotorVector,
    c: &SafetyContext,
) -> safety::WatchdogStatus {
    let state = RobotState { drive_travel: Some(drive), ..ls.state(quantise(&encoders)) };
    let command = ls.command(encoders, c.granted_mode);
    let status = wd.tick(ls.cycle, ls.time, &state, Some(&command), c);
    ls.advance();
    status
}

/// A drive that steps while its encoder reads bit-identical — a frozen reading under a PID that
/// drives on, or a stalled carriage — trips SR-PLAUS once it has issued more than
/// `drive_frozen_travel`, though no setpoint moves.
#[test]
fn a_drive_stepping_under_a_still_encoder_trips_plausibility() {
    let c = ctx(MotionMode::Hold, true);
    let limit = safety::Limits::builtin().safety.drive_frozen_travel;
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let mut drive = base_motors();
    let mut tripped_at = None;
    for cycle in 0..100 {
        drive[SLIDER] += 0.1e-6;
        let s = tick_with_drive(&mut ls, &mut wd, base_motors(), drive, &c);
        if s.tripped {
            assert_eq!(s.latched.map(|t| t.requirement), Some(RequirementId::Plaus));
            tripped_at = Some(cycle);
            break;
        }
    }
    // The first packet is the reference; the drive then issues 0.1 µm per packet.
    let issued_at_trip = tripped_at.expect("tripped") as f64 * 0.1e-6;
    assert!(issued_at_trip > limit && issued_at_trip <= limit + 0.2e-6, "tripped after {issued_at_trip} m issued");
}

/// A drive that dithers about a holding position (±1 stick-slip step) while the encoder stands
/// still, and a drive whose encoder follows it, never trip; nor does a robot without drive data.
#[test]
fn a_dithering_or_followed_drive_does_not_trip() {
    let c = ctx(MotionMode::Hold, true);
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    for cycle in 0..20_000 {
        let mut drive = base_motors();
        drive[A1] += if cycle % 2 == 0 { 20e-9 } else { -20e-9 };
        let s = tick_with_drive(&mut ls, &mut wd, base_motors(), drive, &c);
        assert!(!s.tripped, "dither tripped at cycle {cycle}: {:?}", s.latched);
    }
    let free = ctx(MotionMode::Free, false);
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    let mut motors = base_motors();
    for cycle in 0..2_000 {
        motors[A1] += 0.05e-6;
        let s = tick_with_drive(&mut ls, &mut wd, motors, motors, &free);
        assert!(!s.tripped, "a followed drive tripped at cycle {cycle}: {:?}", s.latched);
    }
    let mut wd = watchdog();
    let mut ls = Lockstep::new();
    for _ in 0..100 {
        assert!(!ls.tick(&mut wd, base_motors(), MotionMode::Hold, &c).tripped);
    }
}
