use serde::{Deserialize, Serialize};

/// A bounded box of `f32`, gymnasium's `Box` space for one flat vector. Bounds may be infinite
/// (MuJoCo observations are unbounded); JSON has no infinity, so files spell those `"inf"` and
/// `"-inf"`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpace {
    #[serde(with = "bounds")]
    pub low: Vec<f32>,
    #[serde(with = "bounds")]
    pub high: Vec<f32>,
}

mod bounds {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Bound {
        Finite(f32),
        Infinite(String),
    }

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<Bound> = v
            .iter()
            .map(|&x| match x {
                f32::INFINITY => Bound::Infinite("inf".into()),
                f32::NEG_INFINITY => Bound::Infinite("-inf".into()),
                x => Bound::Finite(x),
            })
            .collect();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        Vec::<Bound>::deserialize(d)?
            .into_iter()
            .map(|b| match b {
                Bound::Finite(x) if x.is_nan() => Err(serde::de::Error::custom("a bound is NaN")),
                Bound::Finite(x) => Ok(x),
                Bound::Infinite(s) if s == "inf" => Ok(f32::INFINITY),
                Bound::Infinite(s) if s == "-inf" => Ok(f32::NEG_INFINITY),
                Bound::Infinite(s) => Err(serde::de::Error::custom(format!(
                    "a bound is a number, \"inf\" or \"-inf\", not {s:?}"
                ))),
            })
            .collect()
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SpaceError {
    #[error("expected a vector of length {expected}, got {got}")]
    WrongLength { expected: usize, got: usize },
    #[error("element {index} is not finite ({value})")]
    NotFinite { index: usize, value: f32 },
}

impl BoxSpace {
    /// The same bounds in every dimension.
    pub fn uniform(dim: usize, low: f32, high: f32) -> Self {
        Self {
            low: vec![low; dim],
            high: vec![high; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Checks length and finiteness; bounds are not enforced (envs clip, as gymnasium does).
    pub fn validate(&self, x: &[f32]) -> Result<(), SpaceError> {
        if x.len() != self.dim() {
            return Err(SpaceError::WrongLength {
                expected: self.dim(),
                got: x.len(),
            });
        }
        match x.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(SpaceError::NotFinite {
                index,
                value: x[index],
            }),
            None => Ok(()),
        }
    }

    /// Maps `u` in [-1, 1] (a tanh-squashed policy output) affinely onto the box.
    pub fn from_unit(&self, u: &[f32], out: &mut [f32]) {
        for (((o, &u), &lo), &hi) in out.iter_mut().zip(u).zip(&self.low).zip(&self.high) {
            *o = lo + (u.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
    }

    /// The inverse of [`BoxSpace::from_unit`].
    pub fn to_unit(&self, x: &[f32], out: &mut [f32]) {
        for (((o, &x), &lo), &hi) in out.iter_mut().zip(x).zip(&self.low).zip(&self.high) {
            *o = (2.0 * (x - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn infinite_bounds_round_trip_through_json() {
        let s = BoxSpace {
            low: vec![f32::NEG_INFINITY, -1.5],
            high: vec![f32::INFINITY, 2.0],
        };
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(text, r#"{"low":["-inf",-1.5],"high":["inf",2.0]}"#);
        assert_eq!(serde_json::from_str::<BoxSpace>(&text).unwrap(), s);
        let err = serde_json::from_str::<BoxSpace>(r#"{"low":["huge"],"high":[1]}"#).unwrap_err();
        assert!(err.to_string().contains("huge"), "{err}");
    }

    #[test]
    fn validate_rejects_wrong_length_and_nan() {
        let s = BoxSpace::uniform(2, -1.0, 1.0);
        assert_eq!(
            s.validate(&[0.0]),
            Err(SpaceError::WrongLength {
                expected: 2,
                got: 1
            })
        );
        assert!(matches!(
            s.validate(&[0.0, f32::NAN]),
            Err(SpaceError::NotFinite { index: 1, .. })
        ));
        assert_eq!(s.validate(&[5.0, -5.0]), Ok(()));
    }

    #[test]
    fn unit_mapping_round_trips() {
        let s = BoxSpace {
            low: vec![-2.0, 0.0],
            high: vec![2.0, 10.0],
        };
        let mut x = [0.0; 2];
        s.from_unit(&[0.5, -1.0], &mut x);
        assert_eq!(x, [1.0, 0.0]);
        let mut u = [0.0; 2];
        s.to_unit(&x, &mut u);
        assert_eq!(u, [0.5, -1.0]);
    }
}
