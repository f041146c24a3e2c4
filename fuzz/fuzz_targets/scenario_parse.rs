//! The scenario parser (`Scenario::from_toml_str`, TOML plus its structural validation) on
//! arbitrary text: a typed `ConfigError` naming the field or a valid scenario, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::path::Path;
use subretinal::scenario::Scenario;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let path = Path::new("fuzz/scenario.toml");
    if let Ok(scenario) = Scenario::from_toml_str(path, text) {
        scenario.validate(path).expect("a parsed scenario validates");
    }
});
