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

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param, ParamGroup};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, Waveform};
use persona_gestor_model::ema::Ema;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::Condition;
use persona_gestor_model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::{SeededNoise, Xoshiro};
use persona_gestor_model::sampler::{Guidance, Prediction, SamplerKind};
use persona_gestor_model::schedule::TimestepGrid;
pub use persona_gestor_model::student_path;
use persona_gestor_model::{GestureModel, ModelError, SamplerOptions};
use persona_gestor_motion::MotionPipeline;

pub use crate::cli_parse::parse_prediction;
use crate::train::{Take, TrainState, load_data, save};

/// Step counts the student is trained for: their (trailing-grid) timesteps are drawn half the
/// time, the other half uniformly, so other counts still work.
pub const STUDENT_STEPS: [usize; 3] = [1, 2, 4];

/// Distillation options. `persona-gestor distill` has clap fill them: the `help` of each field
/// is its flag's text (`--velocity-loss` sets [`velocity`](Self::velocity)); `--out` is the
/// CLI's, which defaults to [`student_path`] of the teacher.
#[derive(Debug, Clone, clap::Args)]
pub struct DistillOptions {
    /// Teacher checkpoint (safetensors + config + pipeline beside it).
    #[arg(long, help = "The teacher checkpoint")]
    pub teacher: PathBuf,
    /// Dataset the teacher was trained on (windows and their audio come from it).
    #[arg(long, help = "The dataset the teacher was trained on")]
    pub data: PathBuf,
    /// Student checkpoint to write (the CLI's default: [`student_path`] of the teacher).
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
    fn grid(&self, teacher: &PersonaGestorConfig) -> TimestepGrid {
        self.grid.unwrap_or(teacher.few_step_grid)
    }
}

/// Teacher samples with what made them.
struct Pairs {
    frames: usize,
    dim: usize,
    /// Per pair: take index, first frame, noise seed.
    items: Vec<(usize, usize, u64)>,
    /// x̂₀* of every pair, [pairs × frames × dim].
    x0: Vec<f32>,
}

const PAIRS_MAGIC: &[u8; 8] = b"PGPAIRS1";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io { path: path.to_owned(), source }
}

impl Pairs {
    fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut buf = Vec::with_capacity(32 + self.items.len() * 24 + self.x0.len() * 4);
        buf.extend_from_slice(PAIRS_MAGIC);
        for v in [self.frames, self.dim, self.items.len()] {
            buf.extend_from_slice(&(v as u64).to_le_bytes());
        }
        for &(take, start, seed) in &self.items {
            buf.extend_from_slice(&(take as u64).to_le_bytes());
            buf.extend_from_slice(&(start as u64).to_le_bytes());
            buf.extend_from_slice(&seed.to_le_bytes());
        }
        self.x0.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes()));
        let mut f = std::fs::File::create(path).map_err(io_err(path))?;
        f.write_all(&buf).map_err(io_err(path))
    }

    fn load(path: &Path) -> Result<Self, ModelError> {
        let mut bytes = Vec::new();
        std::fs::File::open(path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io_err(path))?;
        let bad = |reason: &str| ModelError::BadFile { path: path.to_owned(), reason: reason.to_owned() };
        if bytes.len() < 32 || &bytes[..8] != PAIRS_MAGIC {
            return Err(bad("not a pairs file"));
        }
        let word = |i: usize| bytes.get(i..i + 8).map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])));
        let (Some(frames), Some(dim), Some(n)) = (word(8), word(16), word(24)) else {
            return Err(bad("truncated header"));
        };
        let (frames, dim, n) = (frames as usize, dim as usize, n as usize);
        let need = n
            .checked_mul(24)
            .and_then(|h| n.checked_mul(frames)?.checked_mul(dim)?.checked_mul(4)?.checked_add(h))
            .and_then(|b| b.checked_add(32));
        if need != Some(bytes.len()) {
            return Err(bad("size does not match its header"));
        }
        let items = (0..n).map(|i| {
            let o = 32 + i * 24;
            (word(o).unwrap_or(0) as usize, word(o + 8).unwrap_or(0) as usize, word(o + 16).unwrap_or(0))
        });
        let items: Vec<_> = items.collect();
        let x0 = bytes[32 + n * 24..].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok(Self { frames, dim, items, x0 })
    }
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

fn window_audio(take: &Take, start: usize, frames: usize, spf: usize) -> Result<Waveform, ModelError> {
    let a0 = (start * spf).min(take.audio.len());
    let a1 = ((start + frames) * spf).min(take.audio.len());
    Waveform::from_samples_16k(take.audio[a0..a1].to_vec())
}

/// Step 1: the teacher's samples of `opts.pairs` random windows (in batches of 8).
fn make_pairs(opts: &DistillOptions, teacher: &GestureModel, data: &Windows) -> Result<Pairs, ModelError> {
    let dim = teacher.net().config().motion_channels;
    let Windows { takes, long, frames, spf, .. } = data;
    let (frames, spf) = (*frames, *spf);
    if long.is_empty() {
        return Err(ModelError::InvalidInput(format!("no take is {frames} frames long with its audio")));
    }
    let mut rng = Xoshiro::new(opts.seed ^ 0xD157_111E);
    let guidance = teacher_guidance(opts.guidance, teacher.net().config())?;
    // Named even when unguided, so a weight of 1 overrides the checkpoint's own.
    let options = SamplerOptions {
        guidance: Some(guidance.unwrap_or(Guidance::new(1.0))),
        ..SamplerOptions::new(SamplerKind::Ddim {
            steps: opts.teacher_steps,
            eta: 0.0,
            grid: opts.grid(teacher.net().config()),
        })
    };
    let mut pairs =
        Pairs { frames, dim, items: Vec::with_capacity(opts.pairs), x0: Vec::with_capacity(opts.pairs * frames * dim) };
    let bar = indicatif::ProgressBar::new(opts.pairs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} teacher samples {per_sec} ETA {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    while pairs.items.len() < opts.pairs {
        let n = (opts.pairs - pairs.items.len()).min(8);
        let picks: Vec<(usize, usize, u64)> = (0..n)
            .map(|_| {
                let take = long[rng.below(long.len())];
                (take, rng.below(takes[take].frames - frames + 1), rng.next_u64())
            })
            .collect();
        let waves = picks
            .iter()
            .map(|&(take, start, _)| window_audio(&takes[take], start, frames, spf))
            .collect::<Result<Vec<_>, _>>()?;
        let items: Vec<(&Waveform, u64)> = waves.iter().zip(&picks).map(|(w, p)| (w, p.2)).collect();
        let out = teacher.generate_batch(&items, options, &mut |_| std::ops::ControlFlow::Continue(()))?;
        for (o, p) in out.iter().zip(&picks) {
            if o.frames != frames || o.data.len() != frames * dim {
                return Err(ModelError::InvalidInput(format!(
                    "teacher gave {} frames for a window of {frames}",
                    o.frames
                )));
            }
            o.check_finite()?;
            pairs.x0.extend_from_slice(&o.data);
            pairs.items.push(*p);
        }
        bar.set_position(pairs.items.len() as u64);
    }
    bar.finish();
    Ok(pairs)
}

/// The student's diffusion step for one draw: a timestep of a [`STUDENT_STEPS`] grid half the
/// time, else uniform over the schedule.
fn draw_student_step(rng: &mut Xoshiro, grid: TimestepGrid, n: usize) -> usize {
    if rng.uniform() < 0.5 {
        let grid = grid.timesteps(n, STUDENT_STEPS[rng.below(STUDENT_STEPS.len())]);
        grid[rng.below(grid.len())]
    } else {
        rng.below(n)
    }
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

/// Runs (or resumes) distillation. Returns the final state.
pub fn distill(opts: &DistillOptions, device: &Device) -> Result<TrainState, ModelError> {
    let teacher = GestureModel::load(&opts.teacher, None, device.clone())?;
    let tcfg = teacher.net().config().clone();
    if tcfg.prediction != Prediction::Eps {
        return Err(ModelError::InvalidInput(format!("{} is already a student", opts.teacher.display())));
    }
    let data = Windows::load(opts, &tcfg)?;
    let Windows { takes, frames, spf, .. } = &data;
    let (frames, spf) = (*frames, *spf);
    let pairs_path = opts.out.with_extension("pairs");
    let pairs = match Pairs::load(&pairs_path) {
        Ok(p)
            if p.frames == frames
                && p.dim == tcfg.motion_channels
                && p.items.len() >= opts.pairs
                && p.items.iter().all(|i| i.0 < takes.len()) =>
        {
            p
        }
        _ => {
            let started = Instant::now();
            let p = make_pairs(opts, &teacher, &data)?;
            log::info!(
                "{} teacher samples (DDIM-{}) in {:.0} s",
                p.items.len(),
                opts.teacher_steps,
                started.elapsed().as_secs_f64()
            );
            create_parent(&opts.out)?;
            p.save(&pairs_path)?;
            p
        }
    };
    drop(teacher);

    let ad = device.clone().autodiff();
    ad.seed(opts.seed);
    let state_path = opts.out.with_extension("state.json");
    let optim_path = opts.out.with_extension("optim");
    let (mut net, mut state) = if opts.resume {
        let text = std::fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
        let state: TrainState = serde_json::from_str(&text)
            .map_err(|e| ModelError::BadFile { path: state_path.clone(), reason: e.to_string() })?;
        (PersonaGestorNet::load(&opts.out, &ad)?, state)
    } else {
        // The teacher's weights under a v-predicting config without condition dropout (the
        // targets are the teacher's conditioned samples).
        let cfg = PersonaGestorConfig {
            prediction: Prediction::V,
            cond_dropout: 0.0,
            guidance: None,
            few_step_grid: opts.grid(&tcfg),
            ..tcfg.clone()
        };
        let json = serde_json::to_string(&cfg).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let bytes = std::fs::read(&opts.teacher).map_err(io_err(&opts.teacher))?;
        (PersonaGestorNet::from_bytes(bytes, &json, &opts.teacher.display().to_string(), &ad)?, TrainState::default())
    };
    if net.config().prediction != Prediction::V || net.config().motion_channels != tcfg.motion_channels {
        return Err(ModelError::InvalidInput(format!(
            "{} is not a student of {}",
            opts.out.display(),
            opts.teacher.display()
        )));
    }
    let extractor = LocalExtractor::from_config(&net.config().local, None, device)?;
    let schedule = net.schedule();
    let mut optim = AdamWConfig::new()
        .with_weight_decay(0.0)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(opts.clip)))
        .init();
    if opts.resume && optim_path.exists() {
        optim = optim
            .load(&optim_path)
            .map_err(|e| ModelError::BadFile { path: optim_path.clone(), reason: format!("{e:?}") })?;
    }
    let (b, d) = (opts.batch.max(1), tcfg.motion_channels);
    let mut rng = Xoshiro::new(opts.seed ^ (state.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5747);
    let started = Instant::now();
    let bar = indicatif::ProgressBar::new(opts.steps as u64);
    bar.set_position(state.step as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut acc, mut acc_n, mut run_steps) = (0.0f32, 0usize, 0usize);
    let title = "Distillation loss (weighted v MSE)";
    let per = frames * d;
    while state.step < opts.steps {
        if opts.minutes.is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0) {
            break;
        }
        let picks: Vec<usize> = (0..b).map(|_| rng.below(pairs.items.len())).collect();
        let mut x0 = Vec::with_capacity(b * per);
        let mut items = Vec::with_capacity(b);
        for &i in &picks {
            let (take, start, _) = pairs.items[i];
            x0.extend_from_slice(&pairs.x0[i * per..(i + 1) * per]);
            let tokens = extractor.tokens(&window_audio(&takes[take], start, frames, spf)?, device)?;
            items.push((Tensor::from_data(tokens.into_data(), &ad), frames));
        }
        let seeds: Vec<u64> = picks.iter().map(|&i| pairs.items[i].2).collect();
        // The very noise the teacher started from.
        let z = SeededNoise::new(&seeds, &vec![frames; b]).normal([b, frames, d], &ad);
        let x0 = Tensor::<3>::from_data(TensorData::new(x0, [b, frames, d]), &ad);
        let steps: Vec<usize> =
            (0..b).map(|_| draw_student_step(&mut rng, net.config().few_step_grid, schedule.len())).collect();
        let coefs: Vec<(f64, f64)> = steps.iter().map(|&t| schedule.q_sample_coefs(t)).collect();
        let col = |f: &dyn Fn(f64, f64) -> f64| {
            Tensor::<1>::from_data(
                TensorData::new(coefs.iter().map(|&(a, s)| f(a, s) as f32).collect::<Vec<_>>(), [b]),
                &ad,
            )
            .reshape([b, 1, 1])
        };
        let (sa, sb) = (col(&|a, _| a), col(&|_, s| s));
        let x_t = x0.clone() * sa.clone() + z.clone() * sb.clone();
        let v_target = z * sa - x0 * sb;
        let weight = col(&|a, s| (a * a).max(s * s));
        let cond = net.condition(items)?;
        let v = net.predict(x_t, &cond, &steps)?;
        let loss = ((v - v_target).powi_scalar(2) * weight).mean();
        let value = loss.clone().into_scalar::<f32>();
        if !value.is_finite() {
            return Err(ModelError::InvalidInput(format!("loss became {value} at step {}", state.step)));
        }
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let lr = lr_at(state.step, opts);
        net = optim.step(lr, net, grads);
        state.step += 1;
        run_steps += 1;
        acc += value;
        acc_n += 1;
        if state.step % 10 == 0 {
            state.losses.push((state.step, acc / acc_n as f32));
            let rate = run_steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!("loss {:.4}, {:.2} steps/s", acc / acc_n as f32, rate.min(1e6)));
            (acc, acc_n) = (0.0, 0);
        }
        bar.set_position(state.step as u64);
        if state.step % opts.save_every.max(1) == 0 {
            save(&net, &optim, &state, started, &opts.out, title)?;
        }
    }
    bar.finish();
    save(&net, &optim, &state, started, &opts.out, title)?;
    state.seconds += started.elapsed().as_secs_f64();
    Ok(state)
}

/// How many of a module's float parameters take gradients, and how many it has.
fn trainable_params<M: Module>(module: &M) -> (usize, usize) {
    struct Count(usize, usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let n = param.shape().num_elements();
            self.1 += n;
            if param.is_require_grad() {
                self.0 += n;
            }
        }
    }
    let mut count = Count(0, 0);
    module.visit(&mut count);
    (count.0, count.1)
}

/// Writes a stage's student at `out`: the live weights, or their average when there is one
/// (the live weights then go beside it as `<stem>.live.safetensors`, for comparison).
fn save_stage(
    net: &PersonaGestorNet,
    average: Option<&Ema<PersonaGestorNet>>,
    optim: &burn::optim::ModuleOptimizer,
    state: &TrainState,
    started: Instant,
    out: &Path,
) -> Result<(), ModelError> {
    const TITLE: &str = "Progressive distillation loss (relative landing MSE)";
    let Some(average) = average else { return save(net, optim, state, started, out, TITLE) };
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    save(net, optim, state, started, &out.with_file_name(format!("{stem}.live.safetensors")), TITLE)?;
    average.shadow().save(out)
}

/// ᾱ below which a stage that turns an ε-teacher into a v-student takes the data's own landing
/// point as its target, not the teacher's: the teacher's x̂₀ there is its error ×σ/α > 10
/// (t ≥ 549 on the demo's schedule; clamped garbage near 799). On the demo, the teacher's
/// targets everywhere measured a loss of 3–5 (in units of v²) that did not fall in 400 steps;
/// the data's everywhere fell to 0.05 but sampled at 0.43 of the teacher's spread (FGD 7.8 at
/// 16 steps after 600 steps).
const CONVERT_FROM_DATA_BELOW: f64 = 0.01;

/// Mean squared landing error, plus `velocity` × the mean square of its frame-to-frame
/// differences: [B, T, D] → a scalar.
fn landing_loss(error: Tensor<3>, velocity: f32) -> Tensor<1> {
    let frames = error.dims()[1];
    let plain = error.clone().powi_scalar(2).mean();
    if velocity == 0.0 || frames < 2 {
        return plain;
    }
    let diff = error.clone().narrow(1, 1, frames - 1) - error.narrow(1, 0, frames - 1);
    plain + diff.powi_scalar(2).mean() * velocity
}

/// A teacher's guidance in a distillation step: the batch's condition without its audio (as
/// the sampler's unconditional pass sees it) and the guidance.
struct Guide {
    uncond: Condition,
    guidance: Guidance,
}

impl Guide {
    /// `guidance`'s unconditional condition for the batch `items` of `net`, beside `cond` (their
    /// conditional one).
    fn new(
        net: &PersonaGestorNet,
        items: Vec<(Tensor<3>, usize)>,
        cond: &Condition,
        guidance: Guidance,
    ) -> Result<Self, ModelError> {
        let uncond = if guidance.keep_style {
            net.condition_keeping_audio(items, &vec![false; cond.lengths.len()])?
        } else {
            Condition { features: cond.features.zeros_like(), lengths: cond.lengths.clone() }
        };
        Ok(Self { uncond, guidance })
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

/// One deterministic DDIM jump of `net` from `t` to `to` (`None`: to the clean sample), with
/// the sampler's x̂₀ clamp, on whole windows: [B, T, D] → [B, T, D]. With `guide`, x̂₀ is the
/// guided one, u + w·(c − u) of the two passes' (x̂₀ is linear in the network's output, so
/// this is the sampler's guided step).
fn ddim_jump(
    net: &PersonaGestorNet,
    x: Tensor<3>,
    cond: &Condition,
    guide: Option<&Guide>,
    t: usize,
    to: Option<usize>,
    clip: f32,
) -> Result<Tensor<3>, ModelError> {
    let schedule = net.schedule();
    let b = x.dims()[0];
    let ts = vec![t; b];
    let mut x0 = net.predict_x0(x.clone(), cond, &ts)?;
    if let Some(g) = guide.filter(|g| g.guidance.applies(t)) {
        let u = net.predict_x0(x.clone(), &g.uncond, &ts)?;
        x0 = u.clone() + (x0 - u) * (g.guidance.weight as f32);
    }
    let x0 = x0.clamp(-clip, clip);
    let (sa, sb) = schedule.q_sample_coefs(t);
    let Some(to) = to else { return Ok(x0) };
    let eps = (x - x0.clone() * (sa as f32)) * ((1.0 / sb) as f32);
    let (sa2, sb2) = schedule.q_sample_coefs(to);
    Ok(x0 * (sa2 as f32) + eps * (sb2 as f32))
}

/// Where the student's own first jumps (`before`, from the grid's first step) take the window
/// `x0` noised by `z` to that step: the input its next jump meets when it samples, rather than
/// the data noised to the same step. No gradient flows through it.
// Internal: the network, its condition and guide, the path and the window are all distinct inputs.
#[allow(clippy::too_many_arguments)]
fn own_path(
    net: &PersonaGestorNet,
    cond: &Condition,
    guide: Option<&Guide>,
    before: &[(usize, Option<usize>)],
    x0: Tensor<3>,
    z: Tensor<3>,
    clip: f32,
    ad: &Device,
) -> Result<Tensor<3>, ModelError> {
    let device = x0.device();
    let Some(&(first, _)) = before.first() else { return Ok(x0) };
    let (sa, sb) = net.schedule().q_sample_coefs(first);
    let mut x = Tensor::<3>::from_data((x0 * (sa as f32) + z * (sb as f32)).into_data(), ad);
    for &(t, to) in before {
        x = ddim_jump(net, x, cond, guide, t, to, clip)?.detach();
    }
    Ok(Tensor::<3>::from_data(x.into_data(), &device))
}

/// The grid a stage's student runs: `steps` trailing timesteps, each followed by the next (the
/// last by the clean sample).
fn jumps(grid: TimestepGrid, n: usize, steps: usize) -> Vec<(usize, Option<usize>)> {
    let g = grid.timesteps(n, steps);
    (0..g.len()).map(|k| (g[k], g.get(k + 1).copied())).collect()
}

/// Whether `s` student steps make every jump two of the `before` teacher steps' on
/// `grid` over `n` timesteps (the last student step's jump to the sample too).
fn halves(grid: TimestepGrid, n: usize, before: usize, s: usize) -> bool {
    let (g, h) = (grid.timesteps(n, s), grid.timesteps(n, before));
    s >= 1 && h.len() == 2 * g.len() && h.iter().step_by(2).eq(g.iter())
}

/// Whether a stage from `before` to `s` steps is one this runs: a halving, or a stage at the
/// same count (one teacher step per jump: a change of parametrisation, or more training).
fn stage_fits(grid: TimestepGrid, n: usize, before: usize, s: usize) -> bool {
    (s >= 1 && s == before) || halves(grid, n, before, s)
}

/// The loss weight of a student jump `t → to`: c²/max(α'², σ'²) with c = σ'α − α'σ, the
/// factor from an error in v to the landing point's error relative to its larger part
/// (signal or noise). `to = None` is the clean sample (α' = 1, σ' = 0).
fn landing_weight(schedule: &persona_gestor_model::schedule::NoiseSchedule, t: usize, to: Option<usize>) -> f64 {
    let (sa, sb) = schedule.q_sample_coefs(t);
    let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
    (sb2 * sa - sa2 * sb).powi(2) / (sa2 * sa2).max(sb2 * sb2)
}

/// The expected weight of a jump's squared output error: what the jump chances are drawn in
/// proportion to, and what [`landing_loss_scale`] turns into a factor on the landing error.
/// - **ε-students:** [`landing_weight`], the landing point's error relative to its larger part.
///   Near pure noise it is ~0 (there an ε-student's x̂₀ is its error ×1/α, and training on it
///   measured as jitter), so those jumps stay as the teacher made them.
/// - **v-students:** max(α², σ²), Salimans & Ho's truncated-SNR weight max(SNR, 1) on the x̂₀
///   error (x̂₀ = α·x − σ·v moves by σ·δv), nearly the same for every jump. The first jumps of
///   a few-step grid, 799 → 599 and 599 → 399 on the demo's, set most of what later steps
///   refine (α at 399 is 0.36), and here they are trained as much as the last.
fn jump_weight(
    prediction: Prediction,
    schedule: &persona_gestor_model::schedule::NoiseSchedule,
    t: usize,
    to: Option<usize>,
) -> f64 {
    match prediction {
        Prediction::Eps => landing_weight(schedule, t, to),
        Prediction::V => {
            let (sa, sb) = schedule.q_sample_coefs(t);
            (sa * sa).max(sb * sb)
        }
    }
}

/// The factor on a student jump's squared landing error (its DDIM step's point against the
/// teacher's) that makes it [`jump_weight`] × the squared error of the student's output.
/// A v-student's landing error is c·(v − v*), c = σ'α − α'σ; an ε-student's is c/α·(ε − ε*).
/// Both factors are finite wherever c ≠ 0 (every jump to a lower timestep).
fn landing_loss_scale(
    prediction: Prediction,
    schedule: &persona_gestor_model::schedule::NoiseSchedule,
    t: usize,
    to: Option<usize>,
) -> f64 {
    let (sa, sb) = schedule.q_sample_coefs(t);
    let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
    let c = sb2 * sa - sa2 * sb;
    let per_output = match prediction {
        Prediction::V => c,
        Prediction::Eps => c / sa,
    };
    jump_weight(prediction, schedule, t, to) / (per_output * per_output).max(f64::MIN_POSITIVE)
}

/// Sampling chances ∝ weight, with a floor of 1 % of the largest so that no jump goes untrained.
fn jump_chances(weights: &[f64]) -> Vec<f64> {
    let top = weights.iter().copied().fold(0.0, f64::max);
    let floored: Vec<f64> = weights.iter().map(|&w| w.max(0.01 * top).max(f64::MIN_POSITIVE)).collect();
    let sum: f64 = floored.iter().sum();
    floored.iter().map(|w| w / sum).collect()
}

/// The index `u ∈ (0, 1]` falls on in the cumulative `chances`.
fn pick(chances: &[f64], u: f64) -> usize {
    let mut acc = 0.0;
    for (i, c) in chances.iter().enumerate() {
        acc += c;
        if u <= acc {
            return i;
        }
    }
    chances.len().saturating_sub(1)
}

/// Shortest take a progressive stage draws, in frames (2 s at the demo's 20 fps).
const MIN_DRAW_FRAMES: usize = 40;

/// The training takes cut into windows of the teacher's context (pair distillation samples the
/// teacher on them; progressive stages draw real motion with its audio).
struct Windows {
    takes: Vec<Take>,
    /// Takes at least a window long, with their audio (pair distillation's windows).
    long: Vec<usize>,
    /// Takes a progressive stage draws: at least [`MIN_DRAW_FRAMES`] (or a window) long.
    drawable: Vec<usize>,
    frames: usize,
    /// Audio samples per frame.
    spf: usize,
}

/// One batch of windows: motion [B·T·D] and each window's audio tokens (for the student's
/// autodiff graph and for the teacher's plain one), `frames` long.
struct Drawn {
    frames: usize,
    x0: Vec<f32>,
    items: Vec<(Tensor<3>, usize)>,
    titems: Vec<(Tensor<3>, usize)>,
}

impl Windows {
    fn load(opts: &DistillOptions, tcfg: &PersonaGestorConfig) -> Result<Self, ModelError> {
        let pipeline = MotionPipeline::load(&opts.teacher.with_extension("pipeline.json"))
            .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        let (_, takes) = load_data(&opts.data, pipeline.config.mirror, Some(pipeline))?;
        let frames = ((opts.window.min(20.0) * tcfg.fps).round() as usize).clamp(4, tcfg.context_frames.max(4));
        let spf = (f64::from(MODEL_SAMPLE_RATE) / tcfg.fps).round() as usize;
        Self::new(takes, frames, spf)
    }

    /// `takes` in windows of up to `frames`, `spf` audio samples a frame.
    fn new(takes: Vec<Take>, frames: usize, spf: usize) -> Result<Self, ModelError> {
        let avail = |t: &Take| t.frames.min(t.audio.len() / spf.max(1));
        let long: Vec<usize> = (0..takes.len()).filter(|&i| avail(&takes[i]) >= frames).collect();
        let drawable: Vec<usize> =
            (0..takes.len()).filter(|&i| avail(&takes[i]) >= frames.min(MIN_DRAW_FRAMES)).collect();
        if drawable.is_empty() {
            return Err(ModelError::InvalidInput(format!(
                "no take is {} frames long with its audio",
                frames.min(MIN_DRAW_FRAMES)
            )));
        }
        Ok(Self { takes, long, drawable, frames, spf: spf.max(1) })
    }

    /// Frames of take `i` that have their audio.
    fn avail(&self, i: usize) -> usize {
        self.takes[i].frames.min(self.takes[i].audio.len() / self.spf)
    }

    /// A progressive stage's batch. It is as long as its first take allows, up to a window,
    /// and the rest are drawn from takes at least that long: most lines are shorter than the
    /// network's context, and fixed windows kept only the longest takes (16 of the 480 in
    /// `big` are 6 s long), which every student had been trained on alone.
    fn draw(
        &self,
        rng: &mut Xoshiro,
        b: usize,
        d: usize,
        extractor: &LocalExtractor,
        device: &Device,
        ad: &Device,
    ) -> Result<Drawn, ModelError> {
        let first = self.drawable[rng.below(self.drawable.len())];
        let frames = self.avail(first).min(self.frames);
        let fit: Vec<usize> = self.drawable.iter().copied().filter(|&i| self.avail(i) >= frames).collect();
        let mut x0 = Vec::with_capacity(b * frames * d);
        let (mut items, mut titems) = (Vec::with_capacity(b), Vec::with_capacity(b));
        for k in 0..b {
            let i = if k == 0 { first } else { fit[rng.below(fit.len())] };
            let take = &self.takes[i];
            let start = rng.below(self.avail(i) - frames + 1);
            x0.extend_from_slice(&take.features[start * d..(start + frames) * d]);
            let tokens = extractor.tokens(&window_audio(take, start, frames, self.spf)?, device)?;
            items.push((Tensor::from_data(tokens.clone().into_data(), ad), frames));
            titems.push((tokens, frames));
        }
        Ok(Drawn { frames, x0, items, titems })
    }
}

/// Runs progressive distillation: one stage per entry of `opts.progressive`, each from the
/// previous stage's student (the first from `opts.teacher` at `opts.teacher_steps`), each
/// stopping after `opts.steps` optimiser steps or `opts.minutes / stages` minutes. The last
/// stage's student is written to `opts.out`, earlier ones beside it as `<stem>.sN.safetensors`.
pub fn distill_progressive(opts: &DistillOptions, device: &Device) -> Result<TrainState, ModelError> {
    if opts.resume {
        return Err(ModelError::InvalidInput(
            "progressive distillation does not resume: its stages are short, rerun it".into(),
        ));
    }
    if !opts.velocity.is_finite() || opts.velocity < 0.0 {
        return Err(ModelError::InvalidInput(format!(
            "the velocity weight must be finite and non-negative, got {}",
            opts.velocity
        )));
    }
    if let Some(d) = opts.ema.filter(|d| !(0.0..1.0).contains(d)) {
        return Err(ModelError::InvalidInput(format!("the EMA decay must lie in [0, 1), got {d}")));
    }
    let tcfg = read_config(&opts.teacher)?;
    let data = Windows::load(opts, &tcfg)?;
    create_parent(&opts.out)?;
    let n = tcfg.diffusion_steps;
    let student_grid = opts.grid(&tcfg);
    let mut before = opts.teacher_steps;
    for &s in &opts.progressive {
        if !stage_fits(student_grid, n, before, s) {
            return Err(ModelError::InvalidInput(format!(
                "a stage from {before} to {s} steps neither halves the jumps nor keeps them (need S = S_before / 2 on the {student_grid:?} grid, or S = S_before)"
            )));
        }
        before = s;
    }
    let extractor = LocalExtractor::from_config(&tcfg.local, None, device)?;
    let (b, d) = (opts.batch.max(1), tcfg.motion_channels);
    let clip = persona_gestor_model::sampler::DEFAULT_CLIP as f32;
    let stem = opts.out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let mut teacher_path = opts.teacher.clone();
    let mut teacher_steps = opts.teacher_steps;
    let mut state = TrainState::default();
    let minutes = opts.minutes.map(|m| m / opts.progressive.len().max(1) as f64);
    for (stage, &steps) in opts.progressive.iter().enumerate() {
        let teacher = PersonaGestorNet::load(&teacher_path, device)?;
        let ad = device.clone().autodiff();
        ad.seed(opts.seed + stage as u64);
        let init =
            if stage == 0 { opts.init.clone().unwrap_or_else(|| opts.teacher.clone()) } else { teacher_path.clone() };
        // The student starts as its init in the init's own parametrisation: the teacher itself
        // (ε) by default, so the first stage begins at the teacher's DDIM, not from ε-weights
        // read as a v-network (which predict x̂₀ ≈ −x at high noise: FGD 26 after 300 steps).
        let init_cfg = read_config(&init)?;
        if init_cfg.motion_channels != tcfg.motion_channels {
            return Err(ModelError::InvalidInput(format!(
                "{} is not a student of {}",
                init.display(),
                opts.teacher.display()
            )));
        }
        let prediction = if stage == 0 { opts.prediction.unwrap_or(init_cfg.prediction) } else { init_cfg.prediction };
        // A stage at the teacher's count that changes ε into v learns v from the data where the
        // teacher's x̂₀ says nothing ([`CONVERT_FROM_DATA_BELOW`]), from the teacher elsewhere.
        let converting = steps == teacher_steps && prediction != teacher.config().prediction;
        if converting {
            log::info!(
                "stage {}: {:?} → {prediction:?} at {steps} steps: the data's landing as the target where ᾱ < {CONVERT_FROM_DATA_BELOW}, the teacher's elsewhere",
                stage + 1,
                teacher.config().prediction
            );
        }
        // The first stage's teacher guides as asked (or as its config says); a one-pass student
        // learns the guided jumps and carries no guidance, so later stages' teachers guide
        // only where the student keeps it (`guided_student`).
        let guidance = if stage == 0 {
            teacher_guidance(opts.guidance, teacher.config())?
        } else {
            teacher.config().guidance.filter(Guidance::is_active)
        };
        if opts.guided_student && guidance.is_none() {
            return Err(ModelError::InvalidInput(format!(
                "a guided student needs a guided teacher: {} has no guidance (give --guidance W)",
                teacher_path.display()
            )));
        }
        if let Some(g) = guidance {
            log::info!(
                "stage {}: the teacher guided at weight {} (t {:?}{}), the student {}",
                stage + 1,
                g.weight,
                g.steps,
                if g.keep_style { ", keeping style" } else { "" },
                if opts.guided_student { "too" } else { "in one pass" }
            );
        }
        let student_guidance = if opts.guided_student { guidance } else { None };
        let cfg = PersonaGestorConfig {
            cond_dropout: 0.0,
            student_steps: Some(steps),
            prediction,
            guidance: student_guidance,
            few_step_grid: student_grid,
            ..init_cfg
        };
        let json = serde_json::to_string(&cfg).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let bytes = std::fs::read(&init).map_err(io_err(&init))?;
        let mut net = PersonaGestorNet::from_bytes(bytes, &json, &init.display().to_string(), &ad)?;
        if !opts.train_only.is_empty() {
            net = net
                .set_require_grad(false)
                .set_require_grad_group(ParamGroup::from_any_predicates(opts.train_only.clone()), true);
            let (trained, all) = trainable_params(&net);
            if trained == 0 {
                return Err(ModelError::InvalidInput(format!(
                    "no parameter's path contains any of {:?}",
                    opts.train_only
                )));
            }
            log::info!(
                "stage {}: training {trained} of {all} parameters (paths containing {:?})",
                stage + 1,
                opts.train_only
            );
        }
        let schedule = net.schedule();
        let grid = jumps(student_grid, schedule.len(), steps);
        let teacher_grid = student_grid.timesteps(schedule.len(), teacher_steps);
        // Each jump's loss weight (the landing point's error relative to its larger part) and
        // the chance of training on it: near-pure-noise jumps weigh ~0 and would waste steps.
        let weights: Vec<f64> = grid.iter().map(|&(t, to)| jump_weight(prediction, &schedule, t, to)).collect();
        let chances = jump_chances(&weights);
        log::info!(
            "stage {}: jumps {grid:?}, weights {:?}",
            stage + 1,
            weights.iter().map(|w| format!("{w:.2e}")).collect::<Vec<_>>()
        );
        let mut average = opts.ema.map(|d| Ema::new(&net, d, 0)).transpose()?;
        // Per jump, the running mean of its unweighed loss (`balance_jumps`).
        let mut running: Vec<Option<f64>> = vec![None; grid.len()];
        let mut optim = AdamWConfig::new()
            .with_weight_decay(0.0)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(opts.clip)))
            .init();
        let mut rng = Xoshiro::new(opts.seed ^ 0x9D15_7111 ^ ((stage as u64) << 32));
        let out = if stage + 1 == opts.progressive.len() {
            opts.out.clone()
        } else {
            opts.out.with_file_name(format!("{stem}.s{steps}.safetensors"))
        };
        let started = Instant::now();
        let mut stage_state = TrainState::default();
        let (mut acc, mut acc_n) = (0.0f32, 0usize);
        log::info!("stage {}: {teacher_steps} → {steps} steps, teacher {}", stage + 1, teacher_path.display());
        while stage_state.step < opts.steps {
            if minutes.is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0) {
                break;
            }
            let Drawn { frames, x0, items, titems } = data.draw(&mut rng, b, d, &extractor, device, &ad)?;
            // One grid jump for the whole batch: the teacher's two steps are batched together.
            let j = if opts.balance_jumps {
                ((rng.uniform() * grid.len() as f64) as usize).min(grid.len() - 1)
            } else {
                pick(&chances, rng.uniform())
            };
            let (t, to) = grid[j];
            let k = teacher_grid
                .iter()
                .position(|&g| g == t)
                .ok_or_else(|| ModelError::InvalidInput(format!("t = {t} is not on the teacher's grid")))?;
            // On a halving grid every student jump has one teacher step inside it; at the same
            // count the teacher takes the student's jump in one step.
            let mid = if steps == teacher_steps {
                None
            } else {
                Some(
                    teacher_grid
                        .get(k + 1)
                        .copied()
                        .ok_or_else(|| ModelError::InvalidInput(format!("no teacher step follows t = {t}")))?,
                )
            };
            let seeds: Vec<u64> = (0..b).map(|_| rng.next_u64()).collect();
            let z = SeededNoise::new(&seeds, &vec![frames; b]).normal([b, frames, d], device);
            let x0 = Tensor::<3>::from_data(TensorData::new(x0, [b, frames, d]), device);
            let (sa, sb) = schedule.q_sample_coefs(t);
            let cond = net.condition(items.clone())?;
            // A guided student's own unconditional pass, with gradients through both.
            let sguide = student_guidance.map(|g| Guide::new(&net, items, &cond, g)).transpose()?;
            let x_t = if opts.own_path && j > 0 {
                own_path(&net, &cond, sguide.as_ref(), &grid[..j], x0.clone(), z.clone(), clip, &ad)?
            } else {
                x0.clone() * (sa as f32) + z.clone() * (sb as f32)
            };
            let target = if converting && sa * sa < CONVERT_FROM_DATA_BELOW {
                // The data's own landing: x₀ and the noise at `to`, a DDIM step with x̂₀ = x₀.
                let (sa2, sb2) = to.map_or((1.0, 0.0), |s| schedule.q_sample_coefs(s));
                x0 * (sa2 as f32) + z * (sb2 as f32)
            } else {
                let tcond = teacher.condition(titems.clone())?;
                let guide = guidance.map(|g| Guide::new(&teacher, titems, &tcond, g)).transpose()?;
                let guide = guide.as_ref();
                // The teacher's two steps t → mid → to (`to` the sample after the last), or its one.
                match mid {
                    Some(mid) => ddim_jump(
                        &teacher,
                        ddim_jump(&teacher, x_t.clone(), &tcond, guide, t, Some(mid), clip)?,
                        &tcond,
                        guide,
                        mid,
                        to,
                        clip,
                    )?,
                    None => ddim_jump(&teacher, x_t.clone(), &tcond, guide, t, to, clip)?,
                }
            };
            // The student's own DDIM step (its x̂₀ clamped as the sampler does), compared with the
            // teacher's two where they land ([`landing_loss_scale`]).
            let x_t = Tensor::<3>::from_data(x_t.into_data(), &ad);
            let target = Tensor::<3>::from_data(target.into_data(), &ad);
            let landing = ddim_jump(&net, x_t, &cond, sguide.as_ref(), t, to, clip)?;
            // Importance-sampled: 1 / (chance · jumps) keeps the mean loss that of uniform
            // sampling.
            let raw = landing_loss(landing - target, opts.velocity);
            let scale = if opts.balance_jumps {
                let value = raw.clone().into_scalar::<f32>() as f64;
                let mean = *running[j].get_or_insert(value);
                running[j] = Some(0.9 * mean + 0.1 * value);
                1.0 / mean.max(f64::MIN_POSITIVE)
            } else {
                landing_loss_scale(net.config().prediction, &schedule, t, to) / (chances[j] * grid.len() as f64)
            };
            let loss = raw * (scale as f32);
            let value = loss.clone().into_scalar::<f32>();
            if !value.is_finite() {
                return Err(ModelError::InvalidInput(format!(
                    "loss became {value} at stage {} step {}",
                    stage + 1,
                    stage_state.step
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(lr_at(stage_state.step, opts), net, grads);
            if let Some(a) = average.as_mut() {
                a.update(&net)?;
            }
            stage_state.step += 1;
            state.step += 1;
            acc += value;
            acc_n += 1;
            if stage_state.step % 10 == 0 {
                stage_state.losses.push((stage_state.step, acc / acc_n as f32));
                state.losses.push((state.step, acc / acc_n as f32));
                log::debug!("stage {} step {}: loss {:.4}", stage + 1, stage_state.step, acc / acc_n as f32);
                (acc, acc_n) = (0.0, 0);
            }
            if stage_state.step % opts.save_every.max(1) == 0 {
                save_stage(&net, average.as_ref(), &optim, &stage_state, started, &out)?;
            }
        }
        save_stage(&net, average.as_ref(), &optim, &stage_state, started, &out)?;
        state.seconds += started.elapsed().as_secs_f64();
        log::info!(
            "stage {}: {} steps in {:.1} min, last loss {:.4}",
            stage + 1,
            stage_state.step,
            started.elapsed().as_secs_f64() / 60.0,
            stage_state.losses.last().map_or(f32::NAN, |l| l.1)
        );
        teacher_path = out;
        teacher_steps = steps;
    }
    Ok(state)
}

#[cfg(test)]
mod tests {
    use persona_gestor_model::schedule::{BetaSchedule, NoiseSchedule, TimestepGrid};

    use persona_gestor_model::sampler::Prediction;

    use burn::tensor::{Tensor, TensorData};

    use super::{
        MIN_DRAW_FRAMES, Windows, halves, jump_chances, jump_weight, jumps, landing_loss, landing_loss_scale,
        landing_weight, pick, stage_fits,
    };

    #[test]
    fn batches_take_lines_shorter_than_a_window() {
        use crate::train::Take;
        use persona_gestor_model::extractor::LocalExtractor;
        use persona_gestor_model::net::PersonaGestorConfig;
        use persona_gestor_model::noise::Xoshiro;
        // Feature channels: the take's tag and the frame's index, so a window shows where it came from.
        let (spf, d) = (800, 2);
        let take = |frames: usize, tag: f32| Take {
            features: (0..frames).flat_map(|f| [tag, f as f32]).collect(),
            frames,
            audio: vec![0.01; frames * spf],
        };
        let w =
            Windows::new(vec![take(30, 0.0), take(50, 1.0), take(70, 2.0), take(200, 3.0)], 120, spf).expect("windows");
        assert_eq!(
            (w.long.clone(), w.drawable.clone()),
            (vec![3], vec![1, 2, 3]),
            "the 30-frame take is under {MIN_DRAW_FRAMES}"
        );
        let device = burn::tensor::Device::default();
        let extractor =
            LocalExtractor::from_config(&PersonaGestorConfig::demo(d).local, None, &device).expect("log-mel");
        let mut rng = Xoshiro::new(3);
        let mut lengths = std::collections::BTreeSet::new();
        for _ in 0..40 {
            let drawn = w.draw(&mut rng, 3, d, &extractor, &device, &device).expect("a batch");
            let f = drawn.frames;
            lengths.insert(f);
            assert_eq!((drawn.x0.len(), drawn.items.len()), (3 * f * d, 3));
            assert!(drawn.items.iter().all(|(_, n)| *n == f) && drawn.titems.len() == 3, "every window {f} frames");
            for window in drawn.x0.chunks(f * d) {
                let (tag, first) = (window[0], window[1] as usize);
                let len = [0, 50, 70, 200][tag as usize];
                assert!(tag >= 1.0 && first + f <= len, "inside a drawable take");
                assert!(
                    window.chunks(d).enumerate().all(|(k, v)| v[0] == tag && v[1] as usize == first + k),
                    "contiguous"
                );
            }
        }
        assert_eq!(lengths, [50, 70, 120].into(), "each batch as long as its first take allows, up to the window");
        assert!(Windows::new(vec![take(30, 0.0)], 120, spf).is_err(), "nothing to draw");
    }

    #[test]
    fn landing_errors_are_weighed_as_errors_of_the_students_output() {
        let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
        for (t, to) in [(999, Some(916)), (583, Some(500)), (250, Some(166)), (83, Some(0)), (0, None), (333, None)] {
            let ((a, b), (a2, b2)) = (s.q_sample_coefs(t), to.map_or((1.0, 0.0), |u| s.q_sample_coefs(u)));
            // The landing point x' = α'·x̂₀ + σ'·ε̂ moved by an output error δ, by hand.
            let x = 0.7;
            let land_v = |v: f64| a2 * (a * x - b * v) + b2 * (b * x + a * v);
            let land_eps = |e: f64| a2 * (x - b * e) / a + b2 * e;
            let (v, e, delta) = (0.3, -0.4, 1e-3);
            let dv = land_v(v + delta) - land_v(v);
            let de = land_eps(e + delta) - land_eps(e);
            // ε: the landing point's relative error; v: truncated SNR, max(α², σ²), by hand.
            let want_e = landing_weight(&s, t, to) * delta * delta;
            let want_v = (a * a).max(b * b) * delta * delta;
            assert!((jump_weight(Prediction::V, &s, t, to) * delta * delta - want_v).abs() <= 1e-12 * want_v);
            let got_v = landing_loss_scale(Prediction::V, &s, t, to) * dv * dv;
            let got_e = landing_loss_scale(Prediction::Eps, &s, t, to) * de * de;
            assert!((got_v - want_v).abs() <= 1e-6 * want_v, "v at {t} → {to:?}: {got_v} vs {want_v}");
            assert!((got_e - want_e).abs() <= 1e-6 * want_e.max(1e-30), "ε at {t} → {to:?}: {got_e} vs {want_e}");
        }
        // A v-student's jumps weigh within a factor of 2 of each other, from pure noise to the
        // sample; an ε-student's first jump of the 4-step grid under 1 % of its last (1.5e-3
        // against 0.28 on the demo's schedule).
        let g = super::jumps(TimestepGrid::Truncated, 1000, 4);
        let wv: Vec<f64> = g.iter().map(|&(t, to)| jump_weight(Prediction::V, &s, t, to)).collect();
        assert!(wv.iter().all(|&w| (0.5..=1.0).contains(&w)), "{wv:?}");
        let we: Vec<f64> = g.iter().map(|&(t, to)| jump_weight(Prediction::Eps, &s, t, to)).collect();
        assert!(we[0] < 1e-2 * we[3], "{we:?}");
        // An ε-student's raw landing error near pure noise is its output error ×1/α: weighed
        // raw, 999 → 916 would count ~10¹² times its v-weight.
        let (a, _) = s.q_sample_coefs(999);
        assert!(
            landing_loss_scale(Prediction::Eps, &s, 999, Some(916))
                < 1e-9 * landing_loss_scale(Prediction::V, &s, 999, Some(916))
        );
        assert!(a < 1e-6);
    }

    #[test]
    fn the_velocity_term_adds_the_mean_square_of_frame_differences() {
        let device = burn::tensor::Device::flex();
        // Two channels over three frames: errors (1, 0), (3, 0), (2, 4).
        let error =
            || Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0, 3.0, 0.0, 2.0, 4.0], [1, 3, 2]), &device);
        let plain = (1.0 + 9.0 + 4.0 + 16.0) / 6.0;
        // Differences (2, 0) and (−1, 4): mean square (4 + 0 + 1 + 16) / 4.
        let diffs = 21.0 / 4.0;
        let at = |w: f32| landing_loss(error(), w).into_scalar::<f32>();
        assert!((at(0.0) - plain).abs() < 1e-6, "{}", at(0.0));
        assert!((at(2.0) - (plain + 2.0 * diffs)).abs() < 1e-5, "{}", at(2.0));
        // One frame has no difference: the plain error alone.
        let one = Tensor::<3>::from_data(TensorData::new(vec![3.0f32], [1, 1, 1]), &device);
        assert!((landing_loss(one, 5.0).into_scalar::<f32>() - 9.0).abs() < 1e-6);
    }

    #[test]
    fn student_grids_nest_in_their_teachers() {
        // Every student jump t → to spans exactly two teacher jumps: t and to are on the
        // teacher's grid with one teacher step between them, the last jump to the sample too;
        // on the truncated grid and on the strided one.
        for grid in [TimestepGrid::Truncated, TimestepGrid::Strided] {
            for (teacher, student) in [(16, 8), (8, 4), (4, 2), (2, 1), (10, 5)] {
                assert!(halves(grid, 1000, teacher, student), "{grid:?} {teacher} → {student}");
                let t = jumps(grid, 1000, teacher);
                for (from, to) in jumps(grid, 1000, student) {
                    let k = t.iter().position(|&(a, _)| a == from).expect("on the teacher's grid");
                    assert_eq!(t[k + 1].1, to, "{grid:?} {teacher} → {student}: {from} → {to:?}");
                }
            }
            for (teacher, student) in [(25, 13), (16, 4), (9, 4), (8, 8), (2, 0), (0, 0)] {
                assert!(!halves(grid, 1000, teacher, student), "{grid:?} {teacher} → {student} is no halving");
            }
            // A stage also runs at its teacher's count (one teacher step per jump), never at 0.
            assert!(stage_fits(grid, 1000, 16, 16) && stage_fits(grid, 1000, 16, 8) && stage_fits(grid, 1000, 1, 1));
            assert!(!stage_fits(grid, 1000, 16, 4) && !stage_fits(grid, 1000, 0, 0) && !stage_fits(grid, 1000, 8, 3));
        }
        // The strided grid's 4-step student starts at pure noise, the truncated one's below it.
        assert_eq!(jumps(TimestepGrid::Strided, 1000, 2), vec![(999, Some(499)), (499, None)]);
        assert_eq!(jumps(TimestepGrid::Truncated, 1000, 2), vec![(799, Some(399)), (399, None)]);
        // The trailing (linspace) grid does not halve: 8 steps end at t = 0, 4 do too but skip 571.
        assert!(!halves(TimestepGrid::Trailing, 1000, 8, 4));
    }

    #[test]
    fn landing_weights_follow_the_signal_to_noise_ratio() {
        let s = NoiseSchedule::new(BetaSchedule::LDM, 1000);
        // Into the clean sample: c = −σ, max(α'², σ'²) = 1, so the weight is 1 − ᾱ.
        let (_, sb) = s.q_sample_coefs(250);
        assert!((landing_weight(&s, 250, None) - sb * sb).abs() < 1e-12);
        // By hand at 500 → 250: α, σ from ᾱ₅₀₀, α', σ' from ᾱ₂₅₀.
        let ((a, b), (a2, b2)) = (s.q_sample_coefs(500), s.q_sample_coefs(250));
        let c = b2 * a - a2 * b;
        assert!((landing_weight(&s, 500, Some(250)) - c * c / (a2 * a2).max(b2 * b2)).abs() < 1e-12);
        // Pure noise moves the landing point by ~α' only: nearly weightless.
        assert!(landing_weight(&s, 999, Some(916)) < 1e-8);
        assert!(landing_weight(&s, 500, Some(250)) > 1e-2);
    }

    #[test]
    fn chances_are_proportional_with_a_floor_and_pick_inverts_them() {
        let c = jump_chances(&[0.0, 1.0, 3.0]);
        assert!((c.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((c[2] / c[1] - 3.0).abs() < 1e-12);
        assert!((c[0] / c[2] - 0.01).abs() < 1e-12, "the floor: 1 % of the largest");
        assert_eq!(pick(&c, 1e-9), 0);
        assert_eq!(pick(&c, c[0] + 0.5 * c[1]), 1);
        assert_eq!(pick(&c, 1.0), 2);
    }

    /// The teacher's guided jumps that distillation trains on, chained over the grid from
    /// the sampler's own x_T, are the sampler's guided DDIM: a student that matched them
    /// would sample what the teacher samples. (The bundled network guides keeping the style:
    /// both unconditional passes must take the audio out the same way.)
    #[test]
    fn guided_teacher_jumps_chain_into_the_samplers_guided_ddim() {
        use super::{Guide, ddim_jump};
        use persona_gestor_model::audio::load_wav;
        use persona_gestor_model::extractor::LocalExtractor;
        use persona_gestor_model::noise::SeededNoise;
        use persona_gestor_model::sampler::SamplerKind;
        use persona_gestor_model::{CancelToken, GestureModel, SamplerOptions};
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let device = burn::tensor::Device::flex();
        let model = GestureModel::load(&root.join("assets/demo/persona_gestor_demo.safetensors"), None, device.clone())
            .unwrap();
        let wave = load_wav(root.join("assets/lines/greeting.wav")).unwrap();
        let net = model.net();
        let cfg = net.config().clone();
        let guidance = cfg.guidance.unwrap();
        let grid = cfg.few_step_grid;
        let seed = 11;
        let clip = persona_gestor_model::sampler::DEFAULT_CLIP;
        let options = SamplerOptions {
            kind: SamplerKind::Ddim { steps: 4, eta: 0.0, grid },
            clip_denoised: Some(clip),
            guidance: None,
        };
        let sampled = model.generate(&wave, options, seed, &CancelToken::new()).unwrap();
        let frames = sampled.frames;
        let d = cfg.motion_channels;
        let extractor = LocalExtractor::from_config(&cfg.local, None, &device).unwrap();
        let tokens = extractor.tokens(&wave, &device).unwrap();
        let items = vec![(tokens, frames)];
        let cond = net.condition(items.clone()).unwrap();
        let guide = Guide::new(net, items, &cond, guidance).unwrap();
        let mut x = SeededNoise::new(&[seed], &[frames]).normal([1, frames, d], &device);
        for (t, to) in jumps(grid, cfg.diffusion_steps, 4) {
            x = ddim_jump(net, x, &cond, Some(&guide), t, to, clip as f32).unwrap();
        }
        let chained = x.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
        // NaN-aware: a NaN anywhere must fail the bound (f32::max would drop it).
        let nan_max = |m: f32, v: f32| if m.is_nan() || v.is_nan() { f32::NAN } else { m.max(v) };
        let worst = chained.iter().zip(&sampled.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, nan_max);
        let scale = sampled.data.iter().map(|v| v.abs()).fold(0.0f32, nan_max);
        assert!(
            worst < 1e-3 * scale.max(1.0),
            "chained jumps differ from the sampler by {worst} (values up to {scale})"
        );
    }
}
