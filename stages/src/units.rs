//! Physical units of the quantities sagnac handles, and conversions between units of one kind.
//!
//! A unit is parsed from the text in a column's `unit` metadata. Conversions across kinds
//! (an angle to a rate, a temperature to a time) are refused: they are always a mistake in a
//! pipeline, never something to guess.

use std::fmt;

/// What a unit measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Angle,
    /// Angular rate.
    Rate,
    Time,
    Velocity,
    Temperature,
    /// Raw counter pulses (an angle only once a pulse weight is known).
    Pulse,
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Kind::Angle => "an angle",
            Kind::Rate => "an angular rate",
            Kind::Time => "a time",
            Kind::Velocity => "a velocity",
            Kind::Temperature => "a temperature",
            Kind::Pulse => "pulse counts",
        })
    }
}

/// A unit: its kind and its size in the kind's SI unit (rad, rad/s, s, m/s, degC, pulse).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unit {
    pub name: &'static str,
    pub kind: Kind,
    pub si: f64,
}

const DEG: f64 = std::f64::consts::PI / 180.0;
const ARCSEC: f64 = DEG / 3600.0;

const UNITS: &[Unit] = &[
    Unit {
        name: "rad",
        kind: Kind::Angle,
        si: 1.0,
    },
    Unit {
        name: "mrad",
        kind: Kind::Angle,
        si: 1e-3,
    },
    Unit {
        name: "urad",
        kind: Kind::Angle,
        si: 1e-6,
    },
    Unit {
        name: "deg",
        kind: Kind::Angle,
        si: DEG,
    },
    Unit {
        name: "arcmin",
        kind: Kind::Angle,
        si: DEG / 60.0,
    },
    Unit {
        name: "arcsec",
        kind: Kind::Angle,
        si: ARCSEC,
    },
    Unit {
        name: "rad/s",
        kind: Kind::Rate,
        si: 1.0,
    },
    Unit {
        name: "deg/s",
        kind: Kind::Rate,
        si: DEG,
    },
    Unit {
        name: "deg/h",
        kind: Kind::Rate,
        si: DEG / 3600.0,
    },
    Unit {
        name: "arcsec/s",
        kind: Kind::Rate,
        si: ARCSEC,
    },
    Unit {
        name: "s",
        kind: Kind::Time,
        si: 1.0,
    },
    Unit {
        name: "ms",
        kind: Kind::Time,
        si: 1e-3,
    },
    Unit {
        name: "min",
        kind: Kind::Time,
        si: 60.0,
    },
    Unit {
        name: "h",
        kind: Kind::Time,
        si: 3600.0,
    },
    Unit {
        name: "m/s",
        kind: Kind::Velocity,
        si: 1.0,
    },
    Unit {
        name: "mm/s",
        kind: Kind::Velocity,
        si: 1e-3,
    },
    Unit {
        name: "degC",
        kind: Kind::Temperature,
        si: 1.0,
    },
    Unit {
        name: "pulse",
        kind: Kind::Pulse,
        si: 1.0,
    },
];

/// Alternative spellings users write.
const ALIASES: &[(&str, &str)] = &[
    ("°", "deg"),
    ("°/s", "deg/s"),
    ("°/h", "deg/h"),
    ("dph", "deg/h"),
    ("dps", "deg/s"),
    ("″", "arcsec"),
    ("\"", "arcsec"),
    ("pulses", "pulse"),
    ("counts", "pulse"),
    ("°C", "degC"),
    ("C", "degC"),
    ("sec", "s"),
];

impl Unit {
    /// Parses a unit name (`deg/h`, `rad/s`, `arcsec`, aliases such as `°/h`).
    pub fn parse(text: &str) -> Option<Unit> {
        let t = text.trim();
        let t = ALIASES.iter().find(|(a, _)| *a == t).map_or(t, |(_, n)| *n);
        UNITS.iter().copied().find(|u| u.name == t)
    }

    /// The known unit names of one kind, for error messages.
    pub fn names_of(kind: Kind) -> Vec<&'static str> {
        UNITS
            .iter()
            .filter(|u| u.kind == kind)
            .map(|u| u.name)
            .collect()
    }

    /// The rate unit whose angle part is this angle unit (`deg` -> `deg/s`).
    pub fn per_second(self) -> Option<Unit> {
        let name = match self.name {
            "rad" => "rad/s",
            "deg" => "deg/s",
            "arcsec" => "arcsec/s",
            _ => return None,
        };
        Unit::parse(name)
    }
}

/// A refused conversion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UnitError {
    #[error("unknown unit `{0}`")]
    Unknown(String),
    #[error("cannot convert `{from}` ({from_kind}) to `{to}` ({to_kind})")]
    Incompatible {
        from: String,
        from_kind: Kind,
        to: String,
        to_kind: Kind,
    },
}

/// Factor `f` such that a value in `from` times `f` is the value in `to`.
pub fn factor(from: &str, to: &str) -> Result<f64, UnitError> {
    let a = Unit::parse(from).ok_or_else(|| UnitError::Unknown(from.to_owned()))?;
    let b = Unit::parse(to).ok_or_else(|| UnitError::Unknown(to.to_owned()))?;
    if a.kind != b.kind {
        return Err(UnitError::Incompatible {
            from: from.to_owned(),
            from_kind: a.kind,
            to: to.to_owned(),
            to_kind: b.kind,
        });
    }
    Ok(a.si / b.si)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_within_a_kind() {
        assert!((factor("deg/s", "deg/h").unwrap() - 3600.0).abs() < 1e-9);
        assert!((factor("arcsec", "deg").unwrap() - 1.0 / 3600.0).abs() < 1e-15);
        assert!((factor("deg/h", "rad/s").unwrap() - 4.848_136_811e-6).abs() < 1e-14);
        assert_eq!(factor("°/h", "deg/h").unwrap(), 1.0);
        assert!((factor("h", "s").unwrap() - 3600.0).abs() < 1e-12);
    }

    #[test]
    fn nonsense_conversions_are_refused() {
        assert!(matches!(
            factor("deg", "deg/h"),
            Err(UnitError::Incompatible { .. })
        ));
        assert!(matches!(
            factor("degC", "s"),
            Err(UnitError::Incompatible { .. })
        ));
        assert!(matches!(
            factor("pulse", "deg/h"),
            Err(UnitError::Incompatible { .. })
        ));
        assert!(matches!(
            factor("furlong", "m/s"),
            Err(UnitError::Unknown(_))
        ));
    }

    #[test]
    fn angle_units_know_their_rate() {
        assert_eq!(
            Unit::parse("deg").unwrap().per_second().unwrap().name,
            "deg/s"
        );
        assert!(Unit::names_of(Kind::Rate).contains(&"deg/h"));
    }
}
