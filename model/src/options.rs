//! How a loaded model runs: the CPU kernels or burn's operations, f32 or bf16 step weights,
//! with or without its distilled student. A type, so a game or tool says it in code; the
//! library reads no environment variable itself, and the binaries turn `PERSONA_GESTOR_*`
//! into one with [`ModelOptions::from_env`] at their edge.

use crate::gemm::WeightPrecision;

/// How a loaded model runs ([`open_generator`](crate::open_generator),
/// [`GestureModel::with_options`](crate::GestureModel::with_options)).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelOptions {
    /// Our networks run on the CPU kernels on the CPU backend (`false`: burn's operations, for
    /// comparisons or to rule the kernels out when chasing a problem; they differ by rounding).
    pub cpu_kernels: bool,
    /// The CPU kernels' step weights (bf16: half the bytes a step streams; an opt-in).
    pub weights: WeightPrecision,
    /// A checkpoint runs with the distilled student beside it, where it has one.
    pub student: bool,
}

impl Default for ModelOptions {
    fn default() -> Self {
        Self { cpu_kernels: true, weights: WeightPrecision::F32, student: true }
    }
}

impl ModelOptions {
    /// `off` or `0` turns the CPU kernels off.
    pub const CPU_KERNELS_VAR: &str = "PERSONA_GESTOR_CPU_KERNELS";
    /// `bf16` or `f32`.
    pub const WEIGHTS_VAR: &str = "PERSONA_GESTOR_WEIGHTS";
    /// `off` or `0` leaves students out.
    pub const STUDENT_VAR: &str = "PERSONA_GESTOR_STUDENT";

    /// The defaults, changed by whichever of [`CPU_KERNELS_VAR`](Self::CPU_KERNELS_VAR),
    /// [`WEIGHTS_VAR`](Self::WEIGHTS_VAR) and [`STUDENT_VAR`](Self::STUDENT_VAR) `var` gives.
    /// A value it does not know keeps the default and is returned as a warning to show.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> (Self, Vec<String>) {
        let mut options = Self::default();
        let mut warnings = Vec::new();
        let mut switch = |name: &str, field: &mut bool| match var(name) {
            None => {}
            Some(v) if v.eq_ignore_ascii_case("off") || v == "0" => *field = false,
            Some(v) if v.is_empty() || v.eq_ignore_ascii_case("on") || v == "1" => *field = true,
            Some(v) => warnings.push(format!("{name}={v:?} is neither on nor off: it stays {}", on_off(*field))),
        };
        switch(Self::CPU_KERNELS_VAR, &mut options.cpu_kernels);
        switch(Self::STUDENT_VAR, &mut options.student);
        match var(Self::WEIGHTS_VAR) {
            None => {}
            Some(v) if v.eq_ignore_ascii_case("bf16") => options.weights = WeightPrecision::Bf16,
            Some(v) if v.is_empty() || v.eq_ignore_ascii_case("f32") => options.weights = WeightPrecision::F32,
            Some(v) => {
                warnings.push(format!("{}={v:?} is neither bf16 nor f32: the weights stay f32", Self::WEIGHTS_VAR))
            }
        }
        (options, warnings)
    }

    /// [`from_vars`](Self::from_vars) on the process's environment, each warning logged. For
    /// a binary's `main` (the library never calls it).
    pub fn from_env() -> Self {
        let (options, warnings) = Self::from_vars(|name| std::env::var(name).ok());
        for w in warnings {
            log::warn!("{w}");
        }
        options
    }
}

fn on_off(on: bool) -> &'static str {
    if on { "on" } else { "off" }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(pairs: &[(&str, &str)]) -> (ModelOptions, Vec<String>) {
        ModelOptions::from_vars(|k| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| (*v).to_owned()))
    }

    #[test]
    fn the_variables_become_options_and_unknown_values_warn() {
        assert_eq!(parse(&[]), (ModelOptions::default(), vec![]));
        let (o, w) = parse(&[
            ("PERSONA_GESTOR_CPU_KERNELS", "OFF"),
            ("PERSONA_GESTOR_WEIGHTS", "BF16"),
            ("PERSONA_GESTOR_STUDENT", "0"),
        ]);
        assert_eq!(o, ModelOptions { cpu_kernels: false, weights: WeightPrecision::Bf16, student: false });
        assert!(w.is_empty(), "{w:?}");
        let (o, w) = parse(&[("PERSONA_GESTOR_WEIGHTS", "fp8"), ("PERSONA_GESTOR_STUDENT", "maybe")]);
        assert_eq!(o, ModelOptions::default());
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(w.iter().any(|m| m.contains("fp8")) && w.iter().any(|m| m.contains("maybe")), "{w:?}");
    }
}
