//! The typed fault parameters: every catalogue entry builds, and a missing, unknown or
//! out-of-range parameter is refused at load or parse time with the fault, the field and the
//! range in the message.

use super::params::{ParamError, RangeRule};
use super::*;
use proptest::prelude::*;

fn catalogue_error(text: &str) -> FaultError {
    FaultCatalogue::from_toml_str(text).expect_err("the catalogue is refused")
}

fn spec_error(text: &str) -> FaultError {
    FaultSpec::parse(text, &FaultCatalogue::builtin()).expect_err("the spec is refused")
}

/// The text of `values` as the string-keyed map printed it.
fn map_text(values: &BTreeMap<String, f64>) -> String {
    values.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(",")
}

#[test]
fn every_catalogue_entry_builds_its_typed_defaults() {
    let catalogue = FaultCatalogue::builtin();
    for def in &catalogue.fault {
        let spec = FaultSpec::new(def.id.as_str(), BTreeMap::new(), Trigger::Time { t: 1.0 }, &catalogue).expect("the defaults build");
        assert_eq!(spec.params, def.defaults, "{}", def.id);
        assert_eq!(spec.params_text(), map_text(&def.params), "{}: the text of the typed values", def.id);
        let json = serde_json::to_value(&spec.params).expect("serialises");
        assert_eq!(json, serde_json::to_value(&def.params).expect("serialises"), "{}: the JSON of the typed values", def.id);
        let mut names = params::names(def.id).to_vec();
        names.sort_unstable();
        assert_eq!(def.params.keys().map(String::as_str).collect::<Vec<_>>(), names, "{}", def.id);
    }
}

#[test]
fn fields_read_the_values_of_their_names() {
    let catalogue = FaultCatalogue::builtin();
    let spec = FaultSpec::parse("encoder.bias:motor=3,bias_um=-250@t=2", &catalogue).expect("parses");
    assert_eq!(spec.params, FaultParams::EncoderBias(params::EncoderBias { motor: 3, bias_um: -250.0 }));
    assert_eq!(spec.params_text(), "bias_um=-250,motor=3");
    let spec = FaultSpec::parse("oct.noise:sigma=12.5@phase=insertion+1", &catalogue).expect("parses");
    assert_eq!(spec.params, FaultParams::OctNoise(params::OctNoise { sigma_grey: 12.5 }));
    let spec = FaultSpec::parse("calibration.outliers:count=7@phase=calibration", &catalogue).expect("parses");
    assert_eq!(spec.params, FaultParams::CalibrationOutliers(params::CalibrationOutliers { outlier_um: 200.0, count: 7 }));
}

#[test]
fn a_value_out_of_range_is_refused_naming_fault_field_and_range() {
    let error = spec_error("encoder.bias:bias_um=6000@t=1");
    let FaultError::Param { problem: ParamError::OutOfRange { field, violation, .. }, .. } = &error else { panic!("{error:?}") };
    assert_eq!((*field, violation.rule), ("bias_um", RangeRule::Bounds));
    let message = error.to_string();
    assert!(message.contains("encoder.bias") && message.contains("bias_um") && message.contains("[-5000, 5000]"), "{message}");
    let message = spec_error("encoder.freeze:motor=5@t=1").to_string();
    assert!(message.contains("motor") && message.contains("[0, 4]") && message.contains("a1, a2, b1, b2, s"), "{message}");
    let message = spec_error("calibration.outliers:count=2.5@phase=calibration+1").to_string();
    assert!(message.contains("count") && message.contains("whole number in [1, 50]"), "{message}");
    let message = spec_error("link.loss:duration_s=0@t=1").to_string();
    assert!(message.contains("duration_s") && message.contains("non-zero (in [0, 10])"), "{message}");
    let message = spec_error("eye.translate:dz_um=0@phase=insertion").to_string();
    assert!(message.contains("eye.translate") && message.contains("dx_um, dy_um, dz_um") && message.contains("non-zero"), "{message}");
}

#[test]
fn an_unknown_parameter_is_refused_at_parse_and_at_load() {
    let error = spec_error("encoder.bias:tilt_um=3@t=1");
    assert!(matches!(&error, FaultError::Param { problem: ParamError::Unknown { field, .. }, .. } if field == "tilt_um"), "{error:?}");
    let message = error.to_string();
    assert!(message.contains("encoder.bias") && message.contains("tilt_um") && message.contains("bias_um, motor"), "{message}");
    let message = spec_error("watchdog.kill:motor=1@t=1").to_string();
    assert!(message.contains("watchdog.kill") && message.contains("unknown parameter `motor`"), "{message}");
    let text = FAULTS_TOML.replacen("params = { motor = 0, bias_um = 100.0 }", "params = { motor = 0, bias_um = 100.0, tilt_um = 1.0 }", 1).replacen(
        "bias_um = { min = -5000.0, max = 5000.0, nonzero = true } }",
        "bias_um = { min = -5000.0, max = 5000.0, nonzero = true }, tilt_um = { min = 0.0, max = 1.0 } }",
        1,
    );
    let message = catalogue_error(&text).to_string();
    assert!(message.contains("specs/faults.toml") && message.contains("encoder.bias") && message.contains("unknown parameter `tilt_um`"), "{message}");
    let message = spec_error("encoder.bias:bias_um=x@t=1").to_string();
    assert!(message.contains("bias_um") && message.contains("not a number"), "{message}");
}

#[test]
fn a_missing_parameter_or_range_is_refused_when_the_catalogue_loads() {
    let text = FAULTS_TOML.replacen("params = { motor = 0, bias_um = 100.0 }", "params = { motor = 0 }", 1).replacen(
        "motor = { min = 0, max = 4, integer = true }, bias_um = { min = -5000.0, max = 5000.0, nonzero = true } }",
        "motor = { min = 0, max = 4, integer = true } }",
        1,
    );
    let error = catalogue_error(&text);
    let expected = FaultError::Catalogue {
        file: "specs/faults.toml".into(),
        problem: CatalogueError::Param { id: FaultKind::EncoderBias, problem: ParamError::Missing { field: "bias_um" } },
    };
    assert_eq!(error, expected);
    let message = error.to_string();
    assert!(message.contains("specs/faults.toml") && message.contains("encoder.bias") && message.contains("bias_um"), "{message}");

    let no_range = FAULTS_TOML.replacen(", bias_um = { min = -5000.0, max = 5000.0, nonzero = true } }", " }", 1);
    let message = catalogue_error(&no_range).to_string();
    assert!(message.contains("encoder.bias") && message.contains("`bias_um` has no entry in `ranges`"), "{message}");
    let fractional_motor = FAULTS_TOML.replacen("motor = { min = 0, max = 4, integer = true }", "motor = { min = 0, max = 4 }", 1);
    let message = catalogue_error(&fractional_motor).to_string();
    assert!(message.contains("encoder.bias") && message.contains("`motor` is a whole number"), "{message}");
    // A motor index past the robot's five motors would index out of its motor vector when the
    // fault fires: the range itself is refused.
    let sixth_motor = FAULTS_TOML.replacen("motor = { min = 0, max = 4, integer = true }", "motor = { min = 0, max = 5, integer = true }", 1);
    let error = catalogue_error(&sixth_motor);
    assert!(matches!(error, FaultError::Catalogue { problem: CatalogueError::Param { problem: ParamError::MotorRange { last: 4, .. }, .. }, .. }), "{error}");
}

#[test]
fn a_default_out_of_range_is_refused_naming_the_file() {
    let text = FAULTS_TOML.replacen("params = { motor = 0, bias_um = 100.0 }", "params = { motor = 0, bias_um = 9000.0 }", 1);
    let message = catalogue_error(&text).to_string();
    assert!(message.starts_with("specs/faults.toml: fault `encoder.bias`: parameter `bias_um` = 9000: must be in [-5000, 5000]"), "{message}");
    let dir = std::env::temp_dir().join(format!("subretinal-faults-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch directory");
    let path = dir.join("faults.toml");
    std::fs::write(&path, text).expect("write the catalogue");
    let message = load_catalogue(&path).expect_err("refused").to_string();
    assert!(message.starts_with(&format!("{}: fault `encoder.bias`: parameter `bias_um`", path.display())), "{message}");
    std::fs::remove_dir_all(&dir).expect("clean up");
}

/// Every parameter of every fault, with a value in its range or out of it.
fn field_and_value() -> impl Strategy<Value = (FaultKind, &'static str, f64, bool)> {
    let catalogue = FaultCatalogue::builtin();
    let fields: Vec<(FaultKind, &'static str, ParamRange)> =
        catalogue.fault.iter().flat_map(|def| params::names(def.id).iter().map(move |name| (def.id, *name, def.ranges[*name]))).collect();
    (prop::sample::select(fields), 0.0..1.0f64, any::<bool>()).prop_map(|((kind, name, range), fraction, inside)| {
        let span = range.max - range.min;
        let value = if inside { range.min + fraction * span } else { range.max + 1.0 + fraction * span };
        let value = if range.integer { value.round() } else { value };
        (kind, name, value, inside)
    })
}

proptest! {
    /// A value in its range builds (unless zero where zero is refused) and reads back by name; a
    /// value above its range is refused with the field and the range in the message.
    #[test]
    fn values_in_range_build_and_values_above_it_are_refused((kind, name, value, inside) in field_and_value()) {
        let catalogue = FaultCatalogue::builtin();
        let def = catalogue.definition(kind).expect("catalogued");
        let overrides = BTreeMap::from([(name.to_string(), value)]);
        let result = FaultSpec::new(kind.as_str(), overrides, Trigger::Time { t: 0.0 }, &catalogue);
        let range = def.ranges[name];
        if inside && !(range.nonzero && value == 0.0) {
            if let Ok(spec) = &result {
                prop_assert_eq!(spec.params.values()[name], value);
            } else {
                // Only the all-zero rule may refuse a value inside its range.
                prop_assert!(matches!(&result, Err(FaultError::Param { problem: ParamError::AllZero { .. }, .. })), "{:?}", result);
            }
        } else if !inside {
            let message = result.expect_err("out of range").to_string();
            let range_text = format!("[{}, {}]", range.min, range.max);
            prop_assert!(message.contains(kind.as_str()) && message.contains(name) && message.contains(&range_text), "{}", message);
        }
    }
}
