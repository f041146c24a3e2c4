//! The command-line tool's layer: every clap type and every `anyhow` error of the root package.
//! The libraries below it return typed errors; this layer adds the file, flag and context a
//! user needs and turns outcomes into exit codes.

pub mod report;
