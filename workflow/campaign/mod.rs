//! Fault injection and its campaigns (SPEC §9): the fault catalogue, `--fault` specs, their
//! typed parameters, triggers and effects (`faults`), campaign files and their planned runs (`plan`),
//! the trigger offsets drawn per run (`triggers`), the referee that reads the hard bounds from
//! the recorded ground truth (`bounds`), and the verdict of a run against the catalogue's
//! expectation and those bounds (`judge`). Running a campaign (threads, files, Slurm, the
//! loopback link) is the command's (`cli::campaign`).

pub mod bounds;
pub mod faults;
pub mod judge;
pub mod plan;
pub mod triggers;
