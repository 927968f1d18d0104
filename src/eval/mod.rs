//! Evaluation (`persona-gestor eval`): generate motion for a folder of speech and compare it
//! with the teacher's motion for the same lines — FGD in the feature space of our autoencoder
//! and in raw space, BeatAlign (generated and teacher), foot-skate ratio, jerk against the
//! teacher, the persona accuracy of a classifier trained on teacher motion, and motion energy
//! against the teacher (per joint group, wrist speeds, static frames; smoothed and raw) — for
//! several sampler settings.

mod cues;
mod data;
mod options;
mod persona;
mod report;
mod run;
#[cfg(test)]
mod tests;

pub use crate::cli_parse::{Clamp, parse_clip, parse_eta, parse_grid, parse_guidance, parse_guided_steps, parse_steps};
pub use cues::{CueEvalPlan, CueRow, REACHED_DEGREES, cue_table, evaluate_cues};
pub use data::FGD_WINDOW;
pub(crate) use data::{load_lines, mean_sd, moving_channels, positions, select_channels, to_windows};
pub use options::{EvalArgs, EvalPlan, PostFilter, ddim, ddim_eta};
pub use persona::{CLASSIFIER_FEATURES, PersonaClassifier, style_vector};
pub(crate) use report::num;
pub use report::{plot, sampler_label, table};
pub use run::{EvalRow, SHEET_LINES, STILL_SPREAD, Sheet, evaluate};
