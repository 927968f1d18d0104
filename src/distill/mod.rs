//! Few-step distillation (`persona-gestor distill`): a student that takes the teacher's DDIM
//! path in fewer steps.
//!
//! Two methods:
//! - **Pair distillation** (the default; a v-predicting student): the teacher (DDIM-
//!   `teacher_steps`, η = 0, the shipped x̂₀ clamp) samples many training windows, each from its
//!   own seeded noise z, and the student, initialised from the teacher, sees
//!   x_t = √ᾱ·x̂₀* + √(1−ᾱ)·z and learns v* = √ᾱ·z − √(1−ᾱ)·x̂₀*, weighted max(ᾱ, 1−ᾱ). One
//!   network serves 1, 2 and 4 steps, and the teacher runs once, before training. But it
//!   regresses to the mean where the teacher's sample depends on noise the student cannot see
//!   (a k-step staircase reads k frames of x_T ahead; the teacher's 25 steps read 25): on the
//!   demo model it kept about half the motion energy.
//! - **Progressive distillation** (`progressive`, Salimans & Ho 2022): stage by stage the
//!   student learns to take in one DDIM step the teacher's two, from real data noised to each
//!   of its grid steps; every stage's student is the next stage's teacher, and trailing grids
//!   with S − 1 = 24, 12, 6, 3 jumps nest, so each student step spans exactly two teacher
//!   steps. The loss is the student's landing point against the teacher's, relative to its
//!   larger part (signal or noise), weighed per output error (`landing_loss_scale`); jumps
//!   are drawn in proportion to that weight, since half of a trailing grid lies where
//!   ᾱ < 10⁻³ and a step there barely moves the sample.
//!
//! The first stage's student is its init in the init's own parametrisation: by default the
//! teacher itself (ε), so it starts exactly at the teacher's DDIM. An ε-network read as a
//! v-network (what this did before) predicts x̂₀ ≈ −x at high noise, and 300 stage steps from
//! there measured FGD 26. An ε-student cannot take one step from pure noise (its x̂₀ at
//! t = 999 divides its error by √ᾱ₉₉₉ ≈ 7e-7), so 1- and 2-step students are v-networks from
//! pair distillation; progressive chains from 25 steps end at 4.
//!
//! A progressive run can also make its first student a v-network (`prediction`): a first
//! stage at the teacher's own count then only changes the parametrisation (its targets:
//! `CONVERT_FROM_DATA_BELOW`), and v-students weigh every jump by Salimans & Ho's truncated
//! SNR (`jump_weight`). On the demo the converted network under-dispersed (0.43 of the
//! teacher's spread after 800 steps): see docs/research-log.md.

mod options;
mod pairs;
mod progressive;
#[cfg(test)]
mod tests;
mod windows;

use std::path::Path;

use persona_gestor_model::ModelError;
use persona_gestor_model::net::PersonaGestorConfig;
use persona_gestor_model::sampler::Guidance;
pub use persona_gestor_model::student_path;

pub use crate::cli_parse::parse_prediction;
pub use options::DistillOptions;
pub use pairs::{STUDENT_STEPS, distill};
pub use progressive::distill_progressive;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io { path: path.to_owned(), source }
}

/// The config saved beside a checkpoint's weights (`<stem>.json`), without loading the weights.
fn read_config(weights: &Path) -> Result<PersonaGestorConfig, ModelError> {
    let path = weights.with_extension("json");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    serde_json::from_str(&text).map_err(|e| ModelError::BadFile { path, reason: e.to_string() })
}

/// Creates the folder `out` is to be written in.
fn create_parent(out: &Path) -> Result<(), ModelError> {
    match out.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir).map_err(io_err(dir)),
        None => Ok(()),
    }
}

/// The guidance of a distillation's teacher: `weight` if given, else the checkpoint's own;
/// `None` where it would change nothing.
fn teacher_guidance(weight: Option<f64>, cfg: &PersonaGestorConfig) -> Result<Option<Guidance>, ModelError> {
    let g = match weight {
        Some(w) => Some(Guidance { weight: w, ..cfg.guidance.unwrap_or(Guidance::new(w)) }),
        None => cfg.guidance,
    };
    if let Some(g) = &g {
        g.check()?;
    }
    Ok(g.filter(Guidance::is_active))
}

/// Linear warm-up, then a cosine from `lr` down to `lr / 20` at `steps`.
fn lr_at(step: usize, opts: &DistillOptions) -> f64 {
    if step < opts.warmup {
        return opts.lr * (step + 1) as f64 / opts.warmup as f64;
    }
    let p = ((step - opts.warmup) as f64 / opts.steps.saturating_sub(opts.warmup).max(1) as f64).min(1.0);
    let end = opts.lr / 20.0;
    end + (opts.lr - end) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}
