//! The engine's safety side when something trips: the watchdog's new trips logged, recorded and
//! kept, the supervisor told, and the e-stop when retracting is not safe.

use super::*;

impl Engine<'_> {
    /// The watchdog's trips since the last it reported: logged, recorded and kept; then the
    /// e-stop unless every trip permits the retract, and the supervisor told.
    pub(super) fn on_new_trips(&mut self) {
        for index in self.trips.len()..self.watchdog.trips().len() {
            let trip = self.watchdog.trips()[index];
            self.log_trip(TripEntry {
                requirement: trip.requirement,
                cycle: trip.cycle,
                t: trip.time,
                measured: trip.measured,
                limit: trip.limit,
                message: trip.message,
            });
        }
        let motion_allowed = self.watchdog.trips().iter().all(|t| t.requirement.permits_retract());
        if !motion_allowed {
            self.emergency_stop();
        }
        self.dispatch(Event::SafetyTrip { motion_allowed }, "safety trip");
    }

    /// A trip found by the workflow's own checks (SR-CAL at calibration, SR-CONFIG at load):
    /// latched in the watchdog and recorded like any other.
    pub fn raise_trip(&mut self, requirement: RequirementId, measured: f64, limit: f64, message: &str) {
        let message = InlineText::from(message);
        self.watchdog.raise(safety::Trip { requirement, cycle: self.cycle, time: self.time, measured, limit, message });
        self.log_trip(TripEntry { requirement, cycle: self.cycle, t: self.time, measured, limit, message });
    }

    /// Log, record and keep one trip.
    pub(super) fn log_trip(&mut self, entry: TripEntry) {
        self.log.log(LogEvent::Trip { t: entry.t, requirement: entry.requirement, message: entry.message });
        self.sink.record(RecordEvent::Trip(TripRecord {
            t: entry.t,
            cycle: entry.cycle,
            requirement: entry.requirement,
            measured: entry.measured,
            limit: entry.limit,
            message: entry.message,
        }));
        self.trips.push(entry);
    }

    /// E-stop: the robot adapter cuts the motor drive (a held setpoint is not enough when the
    /// robot's own sensing is in doubt: a frozen encoder or a sign flip keeps its PID driving).
    pub fn emergency_stop(&mut self) {
        if !self.estopped {
            self.estopped = true;
            self.robot.stop();
            self.log.log(LogEvent::EmergencyStop { t: self.time });
        }
    }
}
