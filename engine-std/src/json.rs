//! Small JSON helpers.

use std::path::Path;

use serde_json::Value;

use crate::error::{Error, Result};

/// An f32 as the shortest decimal that reads back as the same f32 (so
/// `0.3f32` is written `0.3`, not `0.30000001192092896`); null if not finite.
pub fn f32_value(v: f32) -> Value {
    if !v.is_finite() {
        return Value::Null;
    }
    format!("{v}").parse::<f64>().ok().and_then(serde_json::Number::from_f64).map_or(Value::Null, Value::Number)
}

/// An f64 (null if not finite).
pub fn f64_value(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

/// Write `v` pretty-printed, creating the parent folder.
pub fn write_pretty(path: &Path, v: &Value) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| Error::failed(format!("cannot create {}: {e}", parent.display())))?;
    }
    let mut text = serde_json::to_string_pretty(v).map_err(|e| Error::failed(format!("cannot serialize JSON: {e}")))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| Error::failed(format!("cannot write {}: {e}", path.display())))
}

/// Read and parse a JSON file.
pub fn read(path: &Path, what: &str) -> Result<Value> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::failed(format!("cannot read {what} {}: {e}", path.display())))?;
    serde_json::from_str(&text).map_err(|e| Error::failed(format!("{what} {}: not valid JSON: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_floats() {
        assert_eq!(f32_value(0.3).to_string(), "0.3");
        assert_eq!(f32_value(f32::NAN), Value::Null);
        let v = f32_value(0.123_456_79);
        assert_eq!(v.as_f64().map(|x| x as f32), Some(0.123_456_79));
    }
}
