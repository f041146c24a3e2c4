//! The `--fault` spec parser (`FaultSpec::parse`, `ID[:key=value,...]@t=S` or
//! `@phase=NAME+S`) against the built-in catalogue on arbitrary text: a typed error or a spec,
//! never a panic; an accepted spec prints (`to_arg`) to text that parses back to itself.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;
use subretinal::campaign::faults::{FaultCatalogue, FaultSpec};

fuzz_target!(|data: &[u8]| {
    static CATALOGUE: OnceLock<FaultCatalogue> = OnceLock::new();
    let catalogue = CATALOGUE.get_or_init(FaultCatalogue::builtin);
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(spec) = FaultSpec::parse(text, catalogue) {
        let again = FaultSpec::parse(&spec.to_arg(), catalogue).expect("a spec's own text parses");
        assert_eq!(again, spec);
    }
});
