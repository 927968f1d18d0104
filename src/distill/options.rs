//! The options of a distillation run, as `persona-gestor distill` takes them.

use std::path::PathBuf;

use persona_gestor_model::net::PersonaGestorConfig;
use persona_gestor_model::sampler::Prediction;
use persona_gestor_model::schedule::TimestepGrid;

/// Distillation options. `persona-gestor distill` has clap fill them: the `help` of each field
/// is its flag's text (`--velocity-loss` sets [`velocity`](Self::velocity)); `--out` is the
/// CLI's, which defaults to [`student_path`](super::student_path) of the teacher.
#[derive(Debug, Clone, clap::Args)]
pub struct DistillOptions {
    /// Teacher checkpoint (safetensors + config + pipeline beside it).
    #[arg(long, help = "The teacher checkpoint")]
    pub teacher: PathBuf,
    /// Dataset the teacher was trained on (windows and their audio come from it).
    #[arg(long, help = "The dataset the teacher was trained on")]
    pub data: PathBuf,
    /// Student checkpoint to write (the CLI's default: [`student_path`](super::student_path) of
    /// the teacher).
    #[arg(skip)]
    pub out: PathBuf,
    /// Teacher sampler steps (DDIM on the linspace grid students use, η = 0).
    #[arg(long, default_value_t = 25, help = "Teacher DDIM steps")]
    pub teacher_steps: usize,
    /// Teacher samples to make.
    #[arg(long, default_value_t = 1600, help = "Teacher samples (windows) to distil from")]
    pub pairs: usize,
    /// Window length, seconds: pair distillation's windows; a progressive stage's longest (its
    /// batches are as long as their first take allows, from 2 s up to this).
    #[arg(
        long,
        default_value_t = 6.0,
        help = "Window length in seconds (progressive stages: the longest; each batch is as long as its first \
                take allows, from 2 s up to this)"
    )]
    pub window: f64,
    /// Windows per optimiser step.
    #[arg(long, default_value_t = 8, help = "Windows per step")]
    pub batch: usize,
    /// Peak learning rate (AdamW, after a linear warm-up; cosine decay to a twentieth at
    /// `steps`).
    #[arg(long, default_value_t = 2e-4, help = "Peak learning rate (AdamW; cosine decay to a twentieth by `--steps`)")]
    pub lr: f64,
    /// Warm-up steps.
    #[arg(long, default_value_t = 100, help = "Linear warm-up steps")]
    pub warmup: usize,
    /// Gradient-norm clip.
    #[arg(long, default_value_t = 1.0, help = "Gradient-norm clip")]
    pub clip: f32,
    /// Stop after this many optimiser steps in all.
    #[arg(long, default_value_t = 5000, help = "Total optimiser steps")]
    pub steps: usize,
    /// Or after this many minutes of this run.
    #[arg(long, help = "Stop this run after so many minutes (`--resume` continues)")]
    pub minutes: Option<f64>,
    /// Save every this many steps.
    #[arg(long, default_value_t = 200, help = "Save every N steps")]
    pub save_every: usize,
    /// Continue from the student at `out` (pairs are reused from `<out>.pairs`).
    #[arg(long, help = "Continue from `--out`")]
    pub resume: bool,
    /// Seed of windows, noise and steps.
    #[arg(long, default_value_t = 0, help = "Seed")]
    pub seed: u64,
    /// Progressive distillation instead of pairs: the student step counts of successive
    /// stages, each half the one before (e.g. 8, 4 from a 16-step teacher: on
    /// the student grid every other teacher step is a student's). Empty: pair distillation.
    #[arg(
        long,
        value_delimiter = ',',
        help = "Progressive distillation: student step counts per stage, each half the last (e.g. 8,4 from \
                `--teacher-steps 16`, on `--grid`); each stage's student is written as `<stem>.sN.safetensors`, \
                the last at `--out`); `--steps` is per stage, `--minutes` in all. It does not `--resume`"
    )]
    pub progressive: Vec<usize>,
    /// Initial weights of a progressive run's first student, in their own parametrisation (ε
    /// or v); default: the teacher's. Pair distillation always starts from the teacher's.
    #[arg(
        long,
        help = "Initial weights of a progressive run's first student, in their own parametrisation (ε or v; \
                default the teacher's). Pair distillation always starts from the teacher"
    )]
    pub init: Option<PathBuf>,
    /// What the first progressive student's output stands for (`None`: its init's). A v-student
    /// from ε weights should first take a stage at the teacher's own step count (e.g.
    /// `progressive: [16, 8, 4]` from 16): that stage only changes the parametrisation.
    #[arg(
        long,
        value_parser = crate::cli_parse::parse_prediction,
        help = "What the first progressive student predicts: `eps` or `v` (default: its init's). A v-student \
                of an ε teacher starts with a stage at the teacher's own count, e.g. `--teacher-steps 16 \
                --progressive 16,8,4 --prediction v`"
    )]
    pub prediction: Option<Prediction>,
    /// Progressive stages: weight of the landing error's frame-to-frame differences beside the
    /// error itself (0: none). A squared error on the landing point barely sees small
    /// high-frequency errors, which are what a player sees as jitter.
    #[arg(
        long = "velocity-loss",
        value_name = "VELOCITY_LOSS",
        default_value_t = 0.0,
        help = "Progressive stages: weight of the landing error's frame-to-frame differences (0: none), \
                against jitter"
    )]
    pub velocity: f32,
    /// Progressive stages: decay of an exponential moving average of each stage's student; the
    /// average is what the stage writes and what teaches the next stage (`None`: the live
    /// weights).
    #[arg(
        long,
        help = "Progressive stages: EMA decay of each stage's student (e.g. 0.995); the average is written and \
                teaches the next stage, the live weights go beside it as `<stem>.live.safetensors`"
    )]
    pub ema: Option<f64>,
    /// Classifier-free guidance weight of the teacher (`None`: the teacher checkpoint's own,
    /// [`PersonaGestorConfig::guidance`]). The student learns the guided jumps, so it runs one
    /// pass per step and its config carries no guidance (Meng et al. 2023, "On distillation of
    /// guided diffusion models"; one fixed weight here). Pair distillation samples its pairs
    /// with it; a progressive run's first stage guides its teacher's two steps. With
    /// [`guided_student`](Self::guided_student) every stage keeps it instead.
    #[arg(
        long,
        value_parser = crate::cli_parse::parse_guidance,
        help = "The teacher's classifier-free guidance weight (default: the teacher checkpoint's own; 1: \
                none). The student learns the guided steps and runs one pass per step"
    )]
    pub guidance: Option<f64>,
    /// The grid the teacher's steps and the student's run on (`None`: the teacher's own
    /// few-step grid, [`PersonaGestorConfig::few_step_grid`]); written into the student's
    /// config, which runs every request on it. Strided and truncated grids both nest when
    /// halved.
    #[arg(
        long,
        value_parser = crate::cli_parse::parse_grid,
        help = "The grid of the teacher's and the student's steps, `strided` or `truncated` (both nest when \
                halved; default: the teacher's few-step grid). The student runs on it"
    )]
    pub grid: Option<TimestepGrid>,
    /// Progressive stages: a jump after the first is trained on where the student's own
    /// earlier jumps take the noised window (as when it samples), not on the data noised to
    /// the jump's start; the teacher's target is taken from there too.
    #[arg(
        long,
        help = "Progressive stages: train each jump after the first on where the student's own earlier jumps \
                take the noised window (as when it samples), not on the data noised to that step"
    )]
    pub own_path: bool,
    /// Progressive stages: train only the parameters whose module path contains one of these
    /// (e.g. `modulation`: the AdaLN layers that turn step and condition into each block's
    /// scale, shift and gate); the rest keep the teacher's weights. Empty: all of them.
    #[arg(
        long,
        value_delimiter = ',',
        help = "Progressive stages: train only the parameters whose module path contains one of these, \
                comma-separated (e.g. `modulation`); the rest keep the teacher's weights"
    )]
    pub train_only: Vec<String>,
    /// Progressive stages: draw the jumps uniformly and divide each one's loss by a running
    /// mean of its own, so that every jump pulls as hard as the others. By default a jump's
    /// loss is its output error weighed by SNR, where the low-noise jump (which finishes the
    /// hands' detail) weighs least and is drawn least.
    #[arg(
        long,
        help = "Progressive stages: draw the jumps uniformly and scale each one's loss by its own running \
                mean, so that the low-noise jump trains as hard as the others"
    )]
    pub balance_jumps: bool,
    /// Progressive stages: the student keeps its teacher's guidance and runs both passes per
    /// step (with the audio, and without it), trained through their guided combination. It
    /// learns to halve the guided teacher's steps rather than to fold the guidance into one
    /// pass, which every one-pass student of the guided checkpoints did with a quarter of the
    /// hands' spread lost. Its config carries the guidance; it needs a guided teacher.
    #[arg(
        long,
        help = "Progressive stages: the student keeps the teacher's guidance (two passes per step) and learns \
                to halve its guided steps; without it the student folds the guidance into one pass"
    )]
    pub guided_student: bool,
}

impl DistillOptions {
    /// The grid of this run's teacher and student steps.
    pub(super) fn grid(&self, teacher: &PersonaGestorConfig) -> TimestepGrid {
        self.grid.unwrap_or(teacher.few_step_grid)
    }
}
