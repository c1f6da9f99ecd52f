//! An answer, printed: JSON, or indented `key value` lines.

use serde_json::Value;
use tribo_protocol::control::Response;

/// Prints `answer` as JSON (`--json`) or for a person.
pub(crate) fn print(answer: &Response, json: bool) {
    if json {
        println!("{}", answer.to_json());
    } else {
        let value = serde_json::to_value(answer).expect("answers are plain data");
        let mut out = String::new();
        human(&value, 0, &mut out);
        print!("{out}");
    }
}

fn human(value: &Value, indent: usize, out: &mut String) {
    if let Some(map) = value.as_object() {
        for (k, v) in map {
            if v.is_object() {
                out.push_str(&format!("{:indent$}{k}:\n", ""));
                human(v, indent + 2, out);
            } else {
                let text = match v {
                    Value::String(s) => s.clone(),
                    Value::Null => "-".to_owned(),
                    other => other.to_string(),
                };
                out.push_str(&format!("{:indent$}{k:<22} {}\n", "", text.trim_end()));
            }
        }
    }
}
