//! serde_json writes a non-finite float as `null`; these read such a `null` back as NaN, so a
//! report with a metric that had no data (an R² over constant targets, a speed error where
//! nothing stayed up) can be read again. Use with `#[serde(deserialize_with = "...")]`.

use serde::{Deserialize, Deserializer};

pub fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

pub fn vec<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Ok(Vec::<Option<f64>>::deserialize(d)?
        .into_iter()
        .map(|v| v.unwrap_or(f64::NAN))
        .collect())
}

#[cfg(test)]
mod tests {
    #[derive(serde::Serialize, serde::Deserialize)]
    struct M {
        #[serde(deserialize_with = "super::f64")]
        x: f64,
        #[serde(deserialize_with = "super::vec")]
        v: Vec<f64>,
    }

    #[test]
    fn non_finite_values_written_as_null_read_back_as_nan() {
        let json = serde_json::to_string(&M {
            x: f64::NAN,
            v: vec![1.5, f64::INFINITY],
        })
        .unwrap();
        assert_eq!(json, r#"{"x":null,"v":[1.5,null]}"#);
        let m: M = serde_json::from_str(&json).unwrap();
        assert!(m.x.is_nan() && m.v[0] == 1.5 && m.v[1].is_nan());
        // A number of the wrong type is still an error.
        assert!(serde_json::from_str::<M>(r#"{"x":"1","v":[]}"#).is_err());
    }
}
