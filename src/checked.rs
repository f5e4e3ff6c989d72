//! Numbers checked as they are read from files (serde `deserialize_with` functions).
//!
//! A rig, a truth file or a session record with NaN or an infinity in it would otherwise load
//! and turn every result computed from it into NaN (or a time stamp in the year 2554). The
//! check runs inside the deserialiser, so the format's own error carries the position: toml
//! names the line and column and shows the line, whose key is the one at fault.

use serde::{Deserialize, Deserializer, de::Error};

/// Whether a deserialiser's error message is one of these checks' (they all start so).
pub fn is_value_check(message: &str) -> bool {
    message.starts_with("must be") || message.starts_with("every element must be")
}

/// The key whose value starts at byte `at` of a TOML source (`key = value`, inline tables
/// too), and the value's line (1-based): for messages about a value a check refused.
pub fn toml_key_at(src: &str, at: usize) -> Option<(String, usize)> {
    let before = src.get(..at)?;
    let line = before.matches('\n').count() + 1;
    let (head, _) = before.rsplit_once('=')?;
    let key = head
        .trim_end()
        .rsplit(|c: char| c.is_whitespace() || matches!(c, '{' | ',' | '[' | '.'))
        .next()?
        .trim_matches('"');
    (!key.is_empty()).then(|| (key.to_string(), line))
}

/// Any finite number.
pub fn finite<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(D::Error::custom(format!(
            "must be a finite number, got {v}"
        )))
    }
}

/// An array of finite numbers (a translation, a quaternion, distortion coefficients).
pub fn finite_array<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de> + AsRef<[f64]>,
{
    let v = T::deserialize(d)?;
    match v.as_ref().iter().position(|x| !x.is_finite()) {
        None => Ok(v),
        Some(i) => Err(D::Error::custom(format!(
            "every element must be a finite number, element {} is {}",
            i + 1,
            v.as_ref()[i]
        ))),
    }
}

/// A finite number above zero.
pub fn positive<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(D::Error::custom(format!(
            "must be a positive number, got {v}"
        )))
    }
}

/// A finite number of at least zero (an error, a latency).
pub fn non_negative<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(D::Error::custom(format!(
            "must be a finite number of at least 0, got {v}"
        )))
    }
}

/// An optional [`positive`] number.
pub fn positive_opt<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    positive(d).map(Some)
}

/// An optional [`non_negative`] number.
pub fn non_negative_opt<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    non_negative(d).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    struct Sample {
        #[serde(deserialize_with = "finite")]
        a: f64,
        #[serde(deserialize_with = "finite_array")]
        b: [f64; 3],
        #[serde(default, deserialize_with = "non_negative_opt")]
        c: Option<f64>,
    }

    #[test]
    fn keys_of_values() {
        let src = "a = 1\n[t]\npose = { x = [1, 2], y = 3 }\n";
        let at = src.find("[1").unwrap();
        assert_eq!(toml_key_at(src, at), Some(("x".into(), 3)));
        let at = src.find("3 }").unwrap();
        assert_eq!(toml_key_at(src, at), Some(("y".into(), 3)));
        assert_eq!(toml_key_at(src, 4), Some(("a".into(), 1)));
        assert_eq!(toml_key_at(src, 0), None);
    }

    #[test]
    fn non_finite_numbers_are_refused_with_their_line() {
        let ok: Sample = toml::from_str("a = 1.5\nb = [1, 2, 3]\n").unwrap();
        assert_eq!((ok.a, ok.b, ok.c), (1.5, [1.0, 2.0, 3.0], None));
        for (src, line, words) in [
            ("a = nan\nb = [1, 2, 3]\n", 1, "finite"),
            ("a = 1\nb = [1, inf, 3]\n", 2, "element 2 is inf"),
            ("a = 1\nb = [1, 2, 3]\nc = -0.5\n", 3, "at least 0"),
            ("a = 1\nb = [1, 2, 3]\nc = nan\n", 3, "got NaN"),
        ] {
            let msg = toml::from_str::<Sample>(src).unwrap_err().to_string();
            assert!(msg.contains(&format!("line {line}")), "{msg}");
            assert!(msg.contains(words), "{msg}");
        }
    }
}
