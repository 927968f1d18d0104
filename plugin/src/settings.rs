//! Runtime tunables (a reflected resource) and per-character overrides (a component).

use bevy::prelude::*;
use persona_gestor_model::schedule::TimestepGrid;

/// Which timesteps a line's DDIM steps visit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
#[non_exhaustive]
pub enum StepGrid {
    /// The model's own grid for the step count ([`GestureGenerator::grid_for_steps`]): its
    /// few-step grid below 10 steps, the strided one from 10
    /// ([`TimestepGrid::for_steps`]). The bundled model's few-step grid is the strided one
    /// (at 4 steps FGD 0.10 against the truncated grid's 0.47 on its held-out lines); an
    /// ε-network's is the truncated one.
    ///
    /// [`GestureGenerator::grid_for_steps`]: persona_gestor_model::GestureGenerator::grid_for_steps
    #[default]
    Auto,
    /// From t = 999 in strides of 1000 / S ([`TimestepGrid::Strided`]).
    Strided,
    /// From t = 799 in strides of 800 / S ([`TimestepGrid::Truncated`]).
    Truncated,
}

impl StepGrid {
    /// The model's grid this names; `None` for [`StepGrid::Auto`] (the engine's model picks).
    pub fn resolve(self) -> Option<TimestepGrid> {
        match self {
            StepGrid::Auto => None,
            StepGrid::Strided => Some(TimestepGrid::Strided),
            StepGrid::Truncated => Some(TimestepGrid::Truncated),
        }
    }
}

/// How each line's noise seed is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Reflect)]
#[non_exhaustive]
pub enum SeedPolicy {
    /// Every line uses this seed: the same line always gestures the same way.
    Fixed(u64),
    /// A seed derived from the speaker entity and a per-speaker line counter: reproducible
    /// per session, different from line to line.
    PerLine,
}

/// Runtime settings of the gesture system (edit at any time; new jobs pick them up).
#[derive(Resource, Debug, Clone, PartialEq, Reflect)]
#[reflect(Resource)]
pub struct GestureSettings {
    /// DDIM steps per line (on [`GestureSettings::grid`]); 4 by default. The bundled model is
    /// sampled with classifier-free guidance against its persona without the audio (two
    /// network passes a step), and on 144 held-out lines its 4 steps on its own (strided)
    /// grid score as well as its 20 (FGD 0.013 ± 0.003 against 0.029 ± 0.005, two clips per
    /// line) at a fifth of the cost, every joint group's spread within 0.9–1.1. With
    /// η = 0, the step count a distilled student beside a checkpoint file
    /// (`EngineSource::Checkpoint`), or embedded beside the bundled one, was trained for runs
    /// on it (see
    /// [`persona_gestor_model::WithStudent`]). The bundled model's student takes 2 steps
    /// (guided too: 4 passes a line where the model's own 4 steps take 8), so `ddim_steps: 2`
    /// halves the cost of a line; see docs/model-card.md for how it scores. 0 counts
    /// as 1.
    pub ddim_steps: usize,
    /// Timesteps the DDIM steps visit (a distilled student keeps its own).
    pub grid: StepGrid,
    /// DDIM stochasticity η (0 = deterministic given the seed).
    pub eta: f64,
    /// Seed choice.
    pub seed_policy: SeedPolicy,
    /// Seconds to blend from the idle pose into the gesture.
    pub blend_in: f32,
    /// Seconds to blend back to idle after the line.
    pub blend_out: f32,
    /// Lines generating at once (the workers interleave their chunks, most urgent first); the
    /// rest queue.
    pub max_concurrent_jobs: usize,
    /// Pin planted feet with two-bone IK (baked into the clip in the worker task).
    pub foot_lock: bool,
    /// Move the character's `Transform` with the clip's root velocity and yaw rate.
    pub root_motion: bool,
    /// Height above the estimated floor under which a foot counts as planted, metres.
    pub contact_height: f32,
    /// Horizontal speed of a planted foot above which it skates, m/s.
    pub skate_speed: f32,
    /// Hold idle speakers in a relaxed standing pose (arms down, slight breathing sway) and blend
    /// lines from and to it. Bones your own animation drives are left to it either way.
    pub idle_pose: bool,
    /// Dialogue volume, as an amplitude factor (1 = as recorded).
    pub volume: f32,
    /// Frames of a streamed line's first chunk: what a player waits for before the character
    /// moves (20 fps: 10 frames = 0.5 s of motion).
    pub first_chunk_frames: usize,
    /// Largest chunk of a streamed line, frames (chunks double up to it).
    pub max_chunk_frames: usize,
    /// Steer the arms to rest through every pause of a second or more in a line's audio
    /// ([`SettlePauses`](persona_gestor_model::steering::SettlePauses): found from the audio's
    /// level against its own noise floor), so a character stops gesturing when nobody speaks,
    /// whatever the voice or the room. On by default: without it the bundled model keeps
    /// its hands moving in silence (see docs/real-voices.md).
    pub settle_pauses: bool,
}

impl Default for GestureSettings {
    fn default() -> Self {
        Self {
            ddim_steps: 4,
            grid: StepGrid::Auto,
            eta: 0.0,
            seed_policy: SeedPolicy::PerLine,
            blend_in: 0.3,
            blend_out: 0.5,
            max_concurrent_jobs: 16,
            foot_lock: false,
            root_motion: true,
            contact_height: 0.05,
            skate_speed: 0.5,
            idle_pose: true,
            volume: 1.0,
            first_chunk_frames: 10,
            max_chunk_frames: 80,
            settle_pauses: true,
        }
    }
}

/// Per-character overrides of [`GestureSettings`]; `None` keeps the global value.
#[derive(Component, Debug, Clone, Default, PartialEq, Reflect)]
#[reflect(Component)]
pub struct GestureOverrides {
    /// DDIM steps.
    pub ddim_steps: Option<usize>,
    /// Timestep grid.
    pub grid: Option<StepGrid>,
    /// η.
    pub eta: Option<f64>,
    /// Fixed seed for this character.
    pub seed: Option<u64>,
    /// Foot lock.
    pub foot_lock: Option<bool>,
    /// Root motion.
    pub root_motion: Option<bool>,
}

/// Settings after applying a character's overrides.
#[derive(Debug, Clone, PartialEq)]
pub struct EffectiveSettings {
    /// DDIM steps.
    pub ddim_steps: usize,
    /// The model's timestep grid for those steps (`None`: the model's own).
    pub grid: Option<TimestepGrid>,
    /// η.
    pub eta: f64,
    /// Fixed seed, if any.
    pub seed: Option<u64>,
    /// Foot lock.
    pub foot_lock: bool,
    /// Root motion.
    pub root_motion: bool,
}

impl GestureSettings {
    /// Applies `overrides`.
    pub fn effective(&self, overrides: Option<&GestureOverrides>) -> EffectiveSettings {
        let o = overrides.cloned().unwrap_or_default();
        let ddim_steps = o.ddim_steps.unwrap_or(self.ddim_steps).max(1);
        EffectiveSettings {
            ddim_steps,
            grid: o.grid.unwrap_or(self.grid).resolve(),
            eta: o.eta.unwrap_or(self.eta),
            seed: o.seed.or(match self.seed_policy {
                SeedPolicy::Fixed(s) => Some(s),
                SeedPolicy::PerLine => None,
            }),
            foot_lock: o.foot_lock.unwrap_or(self.foot_lock),
            root_motion: o.root_motion.unwrap_or(self.root_motion),
        }
    }

    /// How lines are cut into chunks.
    pub fn chunk_plan(&self) -> persona_gestor_model::ChunkPlan {
        persona_gestor_model::ChunkPlan {
            first: self.first_chunk_frames.max(1),
            max: self.max_chunk_frames.max(self.first_chunk_frames).max(1),
        }
    }
}

/// Logs an error at start-up when `plugin` was added without the base plugin of the group
/// (`PersonaGestorPlugin`), which inserts these settings and registers the messages.
pub(crate) fn check_base(app: &App, plugin: &str) {
    if !app.world().contains_resource::<GestureSettings>() {
        log::error!(
            "{plugin} needs PersonaGestorPlugin (the base of PersonaGestorPlugins, with the settings and messages): its systems will fail"
        );
    }
}
