//! Value parsers of the command line (`persona-gestor`): each turns one flag's text into its
//! value, or into the message clap prints after `invalid value '…' for '--flag'`. The option
//! structs that clap fills ([`TrainOptions`](crate::train::TrainOptions),
//! [`DistillOptions`](crate::distill::DistillOptions), [`EvalArgs`](crate::eval::EvalArgs))
//! name them in their `value_parser`s; the modules they were first written for re-export them.

use clap::builder::{PossibleValuesParser, TypedValueParser};
use persona_gestor_model::mel::LogMelConfig;
use persona_gestor_model::net::LocalExtractorConfig;
use persona_gestor_model::sampler::{Guidance, Prediction};
use persona_gestor_model::schedule::TimestepGrid;

use crate::eval::PostFilter;

/// Parses a DDIM step count: a whole number of at least 1.
pub fn parse_steps(v: &str) -> Result<usize, String> {
    match v.parse::<usize>() {
        Ok(0) => Err("0 DDIM steps: a sampler needs at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("{v:?} is not a step count: {e}")),
    }
}

/// Parses a grid name: `strided` (the default), `linspace` (alias `trailing`), `uniform`,
/// `truncated`.
pub fn parse_grid(name: &str) -> Result<TimestepGrid, String> {
    match name {
        "strided" => Ok(TimestepGrid::Strided),
        "linspace" | "trailing" => Ok(TimestepGrid::Trailing),
        "uniform" => Ok(TimestepGrid::Uniform),
        "truncated" => Ok(TimestepGrid::Truncated),
        other => Err(format!("unknown grid {other:?} (strided, linspace, uniform, truncated)")),
    }
}

/// Parses DDIM's η: a number in [0, 1].
pub fn parse_eta(v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(e) if (0.0..=1.0).contains(&e) => Ok(e),
        Ok(e) => Err(format!("η {e}: DDIM's stochasticity lies in [0, 1]")),
        Err(e) => Err(format!("{v:?} is not an η: {e}")),
    }
}

/// An x̂₀ clamp in standard deviations; `None` samples unclipped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clamp(pub Option<f64>);

/// Parses an x̂₀ clamp: a positive number of standard deviations, or `none` for unclipped.
pub fn parse_clip(v: &str) -> Result<Clamp, String> {
    if v == "none" {
        return Ok(Clamp(None));
    }
    match v.parse::<f64>() {
        Ok(c) if c.is_finite() && c > 0.0 => Ok(Clamp(Some(c))),
        Ok(c) => Err(format!("clip {c}: the clamp must be a positive number of standard deviations (or `none`)")),
        Err(e) => Err(format!("{v:?} is not a clamp: {e}")),
    }
}

/// Parses a classifier-free guidance weight: a finite number of at least 0 (1 is none), by
/// the sampler's own rule ([`Guidance::check`]).
pub fn parse_guidance(v: &str) -> Result<f64, String> {
    let w = v.parse::<f64>().map_err(|e| format!("{v:?} is not a guidance weight: {e}"))?;
    Guidance::new(w).check().map_err(|e| e.to_string())?;
    Ok(w)
}

/// Parses the diffusion steps guidance applies at: `LO,HI` (inclusive, LO ≤ HI).
pub fn parse_guided_steps(v: &str) -> Result<(usize, usize), String> {
    let parts: Vec<&str> = v.split(',').collect();
    let [lo, hi] = parts.as_slice() else {
        return Err(format!("{v:?}: give the guided steps as LO,HI"));
    };
    let step = |s: &str| s.trim().parse::<usize>().map_err(|e| format!("{s:?} is not a diffusion step: {e}"));
    let (lo, hi) = (step(lo)?, step(hi)?);
    if lo > hi {
        return Err(format!("guided steps {lo},{hi}: the first must not exceed the second"));
    }
    Ok((lo, hi))
}

/// Parses what a network or student predicts: `eps` (alias `epsilon`) or `v`.
pub fn parse_prediction(name: &str) -> Result<Prediction, String> {
    match name {
        "eps" | "epsilon" => Ok(Prediction::Eps),
        "v" => Ok(Prediction::V),
        other => Err(format!("unknown prediction {other:?} (eps, v)")),
    }
}

/// A post-filter named on the command line: Savitzky–Golay (window, order), or `None` for none.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Smoothing(pub Option<(usize, usize)>);

/// Parses `train --smoothing`: `W,O` (Savitzky–Golay window and order) or `none`.
pub fn parse_smoothing(v: &str) -> Result<Smoothing, String> {
    let parsed = v.parse::<PostFilter>().map_err(|e| format!("{e} (train takes WINDOW,ORDER or none)"))?;
    match parsed {
        PostFilter::SavGol(w, o) => Ok(Smoothing(Some((w, o)))),
        PostFilter::Raw => Ok(Smoothing(None)),
        PostFilter::Checkpoint => Err(format!("{v:?}: name a filter (`W,O`) or `none`")),
    }
}

/// [`parse_smoothing`] as [`TrainOptions::smoothing`](crate::train::TrainOptions::smoothing)
/// holds a named filter: `Some((window, order))`, or `None` for `none`.
pub fn parse_train_smoothing(v: &str) -> Result<Option<(usize, usize)>, String> {
    parse_smoothing(v).map(|s| s.0)
}

/// The names `train --front-end` takes.
pub const FRONT_ENDS: [&str; 3] = ["preset", "prosody", "robust"];

/// The local extractor a `train --front-end` name stands for: `prosody` (80 log-mel bands as
/// they are, and the prosody channels after them), `robust` (the bands relative to the line,
/// [`LogMelConfig::voice_robust`], and the prosody channels), or `None` for `preset` (the
/// preset's, or the `--init` checkpoint's).
pub fn front_end(name: &str) -> Option<LocalExtractorConfig> {
    match name {
        "robust" => Some(LogMelConfig::voice_robust(80)),
        "prosody" => Some(LogMelConfig { prosody: true, ..LogMelConfig::new(80) }),
        _ => None,
    }
    .map(LocalExtractorConfig::LogMel)
}

/// The parser of `train --front-end`: one of [`FRONT_ENDS`] (clap lists them in the help and
/// in its error), turned into its extractor by [`front_end`].
pub fn front_end_parser() -> impl TypedValueParser<Value = Option<LocalExtractorConfig>> {
    PossibleValuesParser::new(FRONT_ENDS).map(|name| front_end(&name))
}

/// Parses `train --save-every`: a whole number, 0 read as 1 (save every step).
pub fn parse_save_every(v: &str) -> Result<usize, String> {
    v.parse::<usize>().map(|n| n.max(1)).map_err(|e| e.to_string())
}

/// Parses `train --focus`: a number, clamped to the share [0, 1].
pub fn parse_focus(v: &str) -> Result<f64, String> {
    v.parse::<f64>().map(|f| f.clamp(0.0, 1.0)).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamps_guidance_and_eta_parse_or_refuse() {
        assert_eq!(parse_clip("none"), Ok(Clamp(None)));
        assert_eq!(parse_clip("1.5"), Ok(Clamp(Some(1.5))));
        for bad in ["0", "-1", "NaN", "inf", "x"] {
            assert!(parse_clip(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_guidance("2"), Ok(2.0));
        assert_eq!(parse_guided_steps("0,600"), Ok((0, 600)));
        for bad in ["600,0", "5", "a,b", "1,2,3", "-1,4"] {
            assert!(parse_guided_steps(bad).is_err(), "{bad}");
        }
        for bad in ["-1", "NaN", "inf", "x"] {
            assert!(parse_guidance(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_eta("0.3"), Ok(0.3));
        for bad in ["-0.1", "1.5", "NaN", "x"] {
            assert!(parse_eta(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn train_flags_parse_as_the_options_hold_them() {
        assert_eq!(parse_train_smoothing("17,4"), Ok(Some((17, 4))));
        assert_eq!(parse_train_smoothing("none"), Ok(None));
        assert!(parse_train_smoothing("checkpoint").is_err());
        assert_eq!(front_end("preset"), None);
        assert!(matches!(front_end("prosody"), Some(LocalExtractorConfig::LogMel(m)) if m.prosody));
        assert_eq!(front_end("robust"), Some(LocalExtractorConfig::LogMel(LogMelConfig::voice_robust(80))));
        assert_eq!(parse_save_every("0"), Ok(1));
        assert_eq!(parse_save_every("200"), Ok(200));
        assert!(parse_save_every("x").is_err());
        assert_eq!(parse_focus("2"), Ok(1.0));
        assert_eq!(parse_focus("-1"), Ok(0.0));
        assert_eq!(parse_focus("0.25"), Ok(0.25));
        assert_eq!(parse_steps("4"), Ok(4));
        assert!(parse_steps("0").is_err());
        assert_eq!(parse_grid("trailing"), Ok(TimestepGrid::Trailing));
        assert_eq!(parse_prediction("epsilon"), Ok(Prediction::Eps));
    }
}
