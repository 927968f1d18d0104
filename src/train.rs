//! Training the paper variant on a paired speech + motion folder (our corpus, or a BEAT,
//! ZEGGS or Trinity folder): burn autodiff, random windows of at most 20 s, AdamW with linear
//! warm-up and gradient clipping, checkpoints that carry config, motion pipeline and optimiser
//! state, resume, a progress bar with loss and speed, and a loss-curve plot.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use persona_gestor_model::ModelError;
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, Waveform, load_wav};
use persona_gestor_model::ema::Ema;
use persona_gestor_model::extractor::LocalExtractor;
use persona_gestor_model::net::{Condition, LocalExtractorConfig, PersonaGestorConfig, PersonaGestorNet};
use persona_gestor_model::noise::{SeededNoise, Xoshiro};
use persona_gestor_model::sampler::Prediction;
use persona_gestor_motion::dataset::scan_dataset;
use persona_gestor_motion::{Bvh, MotionPipeline, PipelineConfig};
use serde::{Deserialize, Serialize};

use crate::plot::{Series, line_chart};

/// Training options. `persona-gestor train` has clap fill them: the `help` of each field is
/// its flag's text (`--velocity-loss` sets [`velocity`](Self::velocity); `--save-every 0`
/// reads as 1 and `--focus` is clamped to [0, 1]).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainOptions {
    /// Dataset root.
    #[arg(long, help = "Dataset root")]
    pub data: PathBuf,
    /// Checkpoint path (`<name>.safetensors`; `.json`, `.pipeline.json`, `.optim`, `.state.json`
    /// and `.loss.svg` are written beside it).
    #[arg(
        long,
        help = "Checkpoint to write (`<name>.safetensors`; config, pipeline, optimiser state, training \
                state and loss plot go beside it)"
    )]
    pub out: PathBuf,
    /// Network preset (`small`, `tiny`, `paper`).
    #[arg(long, default_value = "small", help = "Network preset")]
    pub preset: String,
    /// HF WavLM folder, for presets that use WavLM.
    #[arg(long, help = "HF WavLM folder (for WavLM presets)")]
    pub wavlm: Option<PathBuf>,
    /// Window length, seconds (at most 20).
    #[arg(long, default_value_t = 6.0, help = "Window length in seconds (≤ 20)")]
    pub window: f64,
    /// Windows per step.
    #[arg(long, default_value_t = 8, help = "Windows per step")]
    pub batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 2e-4, help = "Peak learning rate (AdamW)")]
    pub lr: f64,
    /// Warm-up steps (from 8e-5 × lr).
    #[arg(long, default_value_t = 200, help = "Linear warm-up steps")]
    pub warmup: usize,
    /// Gradient-norm clip.
    #[arg(long, default_value_t = 0.5, help = "Gradient-norm clip")]
    pub clip: f32,
    /// Stop after this many optimiser steps in total.
    #[arg(long, default_value_t = 10_000, help = "Total optimiser steps")]
    pub steps: usize,
    /// Or after this many minutes of this run.
    #[arg(long, help = "Stop this run after so many minutes (checkpoint saved; `--resume` continues)")]
    pub minutes: Option<f64>,
    /// Save every this many steps.
    #[arg(long, default_value_t = 200, value_parser = crate::cli_parse::parse_save_every, help = "Save every N steps")]
    pub save_every: usize,
    /// Append mirrored takes.
    #[arg(long, help = "Append mirrored takes")]
    pub mirror: bool,
    /// Continue from the checkpoint at `out`.
    #[arg(long, help = "Continue from `--out`")]
    pub resume: bool,
    /// Cosine decay of the learning rate after warm-up, down to this at `steps` (`None`:
    /// constant, as in the paper).
    #[arg(long, help = "Cosine-decay the learning rate to this by `--steps` (constant when absent)")]
    pub final_lr: Option<f64>,
    /// Weight each item's loss by min(SNR, γ) / SNR for an ε-network, min(SNR, γ) / (SNR + 1)
    /// for a v-network: the same weight on x̂₀'s error (`None`: unweighted, as in the paper).
    #[arg(long, help = "Min-SNR-γ loss weighting (unweighted MSE when absent)")]
    pub min_snr_gamma: Option<f64>,
    /// With a v-network, the least weight on x̂₀'s error (a loss weight of min(max(SNR,
    /// floor), γ) / (SNR + 1), see [`v_weight`](persona_gestor_model::schedule::NoiseSchedule::v_weight)); 1 keeps the noisy steps, where
    /// min-SNR-γ alone weighs them by SNR ≪ 1. Refused for an ε-network, whose x̂₀ at those
    /// steps is its error × 1/√SNR.
    #[arg(
        long,
        help = "With `--prediction v`: the least weight on x̂₀'s error (1: Salimans & Ho's truncated SNR, \
                which keeps the noisy steps that `--min-snr-gamma` alone weighs by SNR)"
    )]
    pub snr_floor: Option<f64>,
    /// What a new network predicts (`None`: ε, as in the paper). A resumed network keeps its
    /// own; naming another is refused.
    #[arg(
        long,
        value_parser = crate::cli_parse::parse_prediction,
        help = "What a new network predicts: `eps` (the paper's) or `v` (√ᾱ·ε − √(1−ᾱ)·x₀, whose unweighted \
                MSE weighs x̂₀'s error by SNR + 1, so the noisy steps count). A resume keeps the checkpoint's"
    )]
    pub prediction: Option<Prediction>,
    /// Share of steps drawn from the informative range (SNR ≥ [`INFORMATIVE_SNR`]) instead of
    /// uniformly; 0 is the paper's uniform draw. On the LDM schedule almost half the steps
    /// have SNR < 10⁻³, where ε ≈ x_t and the loss teaches next to nothing.
    #[arg(
        long,
        default_value_t = 0.0,
        value_parser = crate::cli_parse::parse_focus,
        help = "Share of steps drawn from the informative range (SNR ≥ 1e-3) rather than uniformly"
    )]
    pub focus: f64,
    /// Weight of the velocity term (see [`PersonaGestorNet::loss_with_velocity`]); 0 is the
    /// paper's plain ε-MSE.
    #[arg(
        long = "velocity-loss",
        value_name = "VELOCITY_LOSS",
        default_value_t = 0.0,
        help = "Weight of a loss on the residual's frame-to-frame differences (0: the paper's MSE)"
    )]
    pub velocity: f32,
    /// Keep an exponential moving average of the weights with this decay (e.g. 0.999) and save
    /// it as a second, complete checkpoint beside `out` ([`ema_path`]); `None`: no average.
    #[arg(
        long,
        help = "Also keep an exponential moving average of the weights with this decay (e.g. 0.999), saved \
                as a complete checkpoint `<out stem>.ema.safetensors`"
    )]
    pub ema: Option<f64>,
    /// Share of items trained without their audio (the whole condition z_l zeroed), so the
    /// network cannot lean on the audio alone and must read x_t; 0 (the paper's) never drops it.
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Share of items trained with their whole audio condition zeroed (0: never)"
    )]
    pub drop_condition: f64,
    /// Share of items trained without their audio but with their persona (z_l = DS(z_s), the
    /// style token alone), for guidance that keeps the style
    /// ([`Guidance::keep_style`](persona_gestor_model::sampler::Guidance)); drawn with the same
    /// coin as `drop_condition`, so the two shares add up.
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Share of items trained without their audio but with their persona's style token (for \
                `eval --guidance … --guidance-keep-style`; 0: never)"
    )]
    pub drop_audio: f64,
    /// The post-filter a new network's config names (`Some(None)`: none; `None`: the preset's,
    /// the spec's Savitzky–Golay 21/4). It does not change training; it is what `generate`, `bake`,
    /// `eval` and the plugin apply to the network's output. A resumed network keeps its own.
    // The inner `Option` is spelled out in full so that clap takes the flag for an optional one
    // whose value (`W,O` or `none`) is parsed into that `Option`, not for a flag whose value may
    // be left out.
    #[arg(
        long,
        value_parser = crate::cli_parse::parse_train_smoothing,
        help = "Post-filter a new network's config names: Savitzky–Golay `W,O` (e.g. 17,4) or `none` \
                (default: the spec's 21,4). It is what generate, bake, eval and the plugin apply"
    )]
    pub smoothing: Option<std::option::Option<(usize, usize)>>,
    /// Share of windows whose audio is degraded before the network hears it (a room, a band
    /// limit, noise, a level: [`crate::augment::degrade`]); 0 trains on the audio as it is.
    /// Drawn from its own random stream, so runs without it are unchanged.
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Share of windows whose audio is degraded first (a room, a band limit, noise, a level), so \
                the network learns to hear speech through a recording (0: never)"
    )]
    pub augment: f64,
    /// Start a new run (step 0, fresh optimiser) from this checkpoint's weights, config and
    /// motion pipeline instead of a fresh network (`--preset` is then ignored); with
    /// `front_end`, its token projection is widened to the new extractor's channels
    /// ([`PersonaGestorNet::widen_tokens`]).
    #[arg(
        long,
        conflicts_with = "resume",
        help = "Start a new run from this checkpoint's weights, config and motion pipeline (step 0, a fresh \
                optimiser) instead of a fresh `--preset` network"
    )]
    pub init: Option<PathBuf>,
    /// The local extractor of a new network (`None`: the preset's, or the `init` checkpoint's).
    // Spelled out in full so that clap takes it for a plain value with a default (`preset`,
    // which parses to `None`), not for an optional flag.
    #[arg(
        long,
        default_value = "preset",
        value_parser = crate::cli_parse::front_end_parser(),
        help = "The audio front end of the new network: `preset` (the preset's or the `--init` checkpoint's), \
                `prosody` (its 80 log-mel bands as they are, and five prosody channels after them) or `robust` \
                (the bands relative to the line, and the prosody channels); the last two widen an `--init` \
                network's token projection"
    )]
    pub front_end: std::option::Option<LocalExtractorConfig>,
    /// Seconds of the take's audio either side of a window that its condition is computed
    /// from (the window's frames are then cut out of it), so a window's edges hear what a
    /// line's frames hear at inference, where the condition covers the whole line; 0 gives
    /// each window only its own audio, and its kernel-201 down-sampler zeros for up to 2.5 s
    /// at both ends.
    #[arg(
        long,
        default_value_t = 0.0,
        help = "Seconds of the take's audio either side of each window that its condition hears (as a line's \
                frames hear their neighbours' audio at inference); 0: the window's own"
    )]
    pub audio_context: f64,
    /// Seed of windows, steps and noise.
    #[arg(long, default_value_t = 0, help = "Seed")]
    pub seed: u64,
}

pub use crate::cli_parse::{Smoothing, parse_smoothing};

/// What survives between runs besides weights and optimiser.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimiser steps done.
    pub step: usize,
    /// (step, mean loss) every log interval.
    pub losses: Vec<(usize, f32)>,
    /// Wall seconds spent over all runs.
    pub seconds: f64,
    /// Updates folded into the weight average so far (0 when no run kept one).
    #[serde(default)]
    pub ema_updates: u64,
    /// Learning rate of the last optimiser step (`None` in states written before it was kept):
    /// what a resume should continue from.
    #[serde(default)]
    pub lr: Option<f64>,
}

/// Where `train --ema` writes the averaged checkpoint for `out`: `<stem>.ema.safetensors`,
/// with its own `.json` config and `.pipeline.json`, so every tool loads it like any other.
pub fn ema_path(out: &Path) -> PathBuf {
    with_ext(out, "ema.safetensors")
}

pub(crate) struct Take {
    /// Scaled features [frames, dim].
    pub(crate) features: Vec<f32>,
    pub(crate) frames: usize,
    /// 16 kHz audio.
    pub(crate) audio: Vec<f32>,
}

fn with_ext(p: &Path, ext: &str) -> PathBuf {
    p.with_extension(ext)
}

fn bad(msg: String) -> ModelError {
    ModelError::InvalidInput(msg)
}

/// Loads every pair, fits (or reuses) the motion pipeline and returns features with audio.
pub(crate) fn load_data(
    data: &Path,
    mirror: bool,
    pipeline: Option<MotionPipeline>,
) -> Result<(MotionPipeline, Vec<Take>), ModelError> {
    let ds = scan_dataset(data).map_err(|e| bad(e.to_string()))?;
    if !ds.unpaired.is_empty() {
        log::warn!("{} files without a partner are skipped", ds.unpaired.len());
    }
    let mut bvhs = Vec::new();
    let mut waves = Vec::new();
    for t in &ds.takes {
        match (Bvh::load(&t.bvh), load_wav(&t.wav)) {
            (Ok(b), Ok(w)) => {
                bvhs.push(b);
                waves.push(w);
            }
            (Err(e), _) => log::warn!("skipping {}: {e}", t.bvh.display()),
            (_, Err(e)) => log::warn!("skipping {}: {e}", t.wav.display()),
        }
    }
    if bvhs.is_empty() {
        return Err(bad(format!("no usable take under {}", data.display())));
    }
    let pipeline = match pipeline {
        Some(p) => p,
        None => {
            let refs: Vec<&Bvh> = bvhs.iter().collect();
            MotionPipeline::fit(PipelineConfig { mirror, ..PipelineConfig::default() }, &refs)
                .map_err(|e| bad(e.to_string()))?
        }
    };
    let mut takes = Vec::new();
    for (b, w) in bvhs.iter().zip(&waves) {
        for clip in pipeline.transform(b).map_err(|e| bad(e.to_string()))? {
            // Align: as many frames as both the motion and the audio cover.
            let audio_frames = (w.seconds() * pipeline.config.fps).floor() as usize;
            let frames = clip.frames.min(audio_frames);
            if frames < 4 {
                continue;
            }
            takes.push(Take {
                features: clip.data[..frames * pipeline.dim()].to_vec(),
                frames,
                audio: w.samples().to_vec(),
            });
        }
    }
    Ok((pipeline, takes))
}

/// Lowest SNR of the steps that [`TrainOptions::focus`] favours.
pub const INFORMATIVE_SNR: f64 = 1e-3;

fn lr_at(step: usize, opts: &TrainOptions) -> f64 {
    if opts.warmup > 0 && step < opts.warmup {
        return opts.lr * (8e-5 + (1.0 - 8e-5) * step as f64 / opts.warmup as f64);
    }
    match opts.final_lr {
        Some(end) if opts.steps > opts.warmup => {
            let p = ((step - opts.warmup) as f64 / (opts.steps - opts.warmup) as f64).min(1.0);
            end + (opts.lr - end) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
        }
        _ => opts.lr,
    }
}

/// One training step index: from the informative range with probability `focus`, else uniform.
fn draw_step(rng: &mut Xoshiro, n: usize, informative: usize, focus: f64) -> usize {
    if focus > 0.0 && informative > 0 && rng.uniform() < focus { rng.below(informative) } else { rng.below(n) }
}

/// Runs (or resumes) training. Returns the final state.
pub fn train(opts: &TrainOptions, device: &Device) -> Result<TrainState, ModelError> {
    // Refused before minutes of data loading, not at the first step.
    if !opts.velocity.is_finite() || opts.velocity < 0.0 {
        return Err(bad(format!("--velocity-loss must be finite and non-negative, got {}", opts.velocity)));
    }
    if let Some(f) =
        opts.snr_floor.filter(|f| !(f.is_finite() && *f > 0.0 && opts.min_snr_gamma.is_none_or(|g| *f <= g)))
    {
        return Err(bad(format!("--snr-floor must be positive, finite and at most --min-snr-gamma, got {f}")));
    }
    if !(0.0..1.0).contains(&opts.drop_condition) {
        return Err(bad(format!("--drop-condition must lie in [0, 1), got {}", opts.drop_condition)));
    }
    if !(0.0..1.0).contains(&opts.drop_audio) || opts.drop_condition + opts.drop_audio >= 1.0 {
        return Err(bad(format!(
            "--drop-audio must lie in [0, 1) and leave some items their audio beside --drop-condition, got {} and {}",
            opts.drop_audio, opts.drop_condition
        )));
    }
    if let Some(d) = opts.ema.filter(|d| !(0.0..1.0).contains(d)) {
        return Err(bad(format!("--ema must lie in [0, 1), got {d}")));
    }
    if !(opts.audio_context.is_finite() && (0.0..=20.0).contains(&opts.audio_context)) {
        return Err(bad(format!("--audio-context must lie in [0, 20] s, got {}", opts.audio_context)));
    }
    if !(0.0..=1.0).contains(&opts.augment) {
        return Err(bad(format!("--augment must lie in [0, 1], got {}", opts.augment)));
    }
    if opts.resume && (opts.init.is_some() || opts.front_end.is_some()) {
        return Err(bad("--resume continues a run as it was: it takes neither --init nor --front-end".into()));
    }
    let ad = device.clone().autodiff();
    ad.seed(opts.seed);
    let pipe_path = with_ext(&opts.out, "pipeline.json");
    let state_path = with_ext(&opts.out, "state.json");
    let optim_path = with_ext(&opts.out, "optim");
    let (resumed, mut state, pipeline) = if opts.resume {
        let net = PersonaGestorNet::load(&opts.out, &ad)?;
        let text = std::fs::read_to_string(&state_path)
            .map_err(|source| ModelError::Io { path: state_path.clone(), source })?;
        let state: TrainState = serde_json::from_str(&text)
            .map_err(|e| ModelError::BadFile { path: state_path.clone(), reason: e.to_string() })?;
        let pipeline = MotionPipeline::load(&pipe_path).map_err(|e| bad(e.to_string()))?;
        (Some(net), state, Some(pipeline))
    } else if let Some(init) = &opts.init {
        let mut net = PersonaGestorNet::load(init, &ad)?;
        if let Some(local) = opts.front_end.clone().filter(|l| *l != net.config().local) {
            net = net.widen_tokens(local)?;
        }
        let pipeline = MotionPipeline::load(&init.with_extension("pipeline.json")).map_err(|e| bad(e.to_string()))?;
        (Some(net), TrainState::default(), Some(pipeline))
    } else {
        (None, TrainState::default(), None)
    };
    let (pipeline, takes) = load_data(&opts.data, opts.mirror, pipeline)?;
    log::info!(
        "{} windows-worth of takes ({} s of motion), {} feature channels",
        takes.len(),
        takes.iter().map(|t| t.frames).sum::<usize>() as f64 / pipeline.config.fps,
        pipeline.dim()
    );
    let fps = pipeline.config.fps;
    let window = ((opts.window.min(20.0) * fps).round() as usize).max(4);
    // A new network attends over at most its training window: it never sees a longer past.
    let mut net = match resumed {
        Some(n) => n,
        None => {
            let mut preset = PersonaGestorConfig::preset(&opts.preset, pipeline.dim())?;
            if let Some(local) = opts.front_end.clone() {
                preset.local = local;
            }
            let smoothing = opts.smoothing.unwrap_or(preset.smoothing);
            PersonaGestorNet::new_seeded(
                PersonaGestorConfig {
                    context_frames: window,
                    prediction: opts.prediction.unwrap_or_default(),
                    smoothing,
                    ..preset
                },
                &ad,
                opts.seed,
            )?
        }
    };
    if let Some(s) = opts.smoothing.filter(|&s| s != net.config().smoothing) {
        return Err(bad(format!(
            "{} is post-filtered by {:?}; a resumed network keeps its own (edit its .json to change it, not {s:?})",
            opts.out.display(),
            net.config().smoothing
        )));
    }
    if let Some(p) = opts.prediction.filter(|&p| p != net.config().prediction) {
        return Err(bad(format!(
            "{} predicts {:?}; it cannot be resumed as a {p:?}-network",
            opts.out.display(),
            net.config().prediction
        )));
    }
    if opts.snr_floor.is_some() && net.config().prediction != Prediction::V {
        return Err(bad(
            "--snr-floor needs a v-network (--prediction v): an ε-network's x̂₀ at low SNR is its error × 1/√SNR".into(),
        ));
    }
    if net.config().motion_channels != pipeline.dim() {
        return Err(bad(format!(
            "checkpoint has {} channels, the data {}",
            net.config().motion_channels,
            pipeline.dim()
        )));
    }
    if let Some(dir) = opts.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io { path: dir.to_owned(), source })?;
    }
    pipeline.save(&pipe_path).map_err(|e| bad(e.to_string()))?;
    let extractor = LocalExtractor::from_config(&net.config().local, opts.wavlm.as_deref(), device)?;
    let schedule = net.schedule();
    let informative = (0..schedule.len()).take_while(|&t| schedule.snr(t) >= INFORMATIVE_SNR).count();
    let prediction = net.config().prediction;
    log::info!("the network predicts {prediction:?}");
    let mut ema = match opts.ema {
        None => None,
        Some(decay) => {
            let path = ema_path(&opts.out);
            Some(if opts.resume && path.exists() {
                let shadow = PersonaGestorNet::load(&path, device)?;
                if shadow.config() != net.config() {
                    return Err(bad(format!("{} was averaged for another network config", path.display())));
                }
                Ema::resume(shadow, decay, state.ema_updates)?
            } else {
                // The warm-up is there to forget a fresh initialisation; weights resumed after
                // N steps count as N updates, so a trained checkpoint starts at the full decay.
                Ema::new(&net, decay, state.step as u64)?
            })
        }
    };
    // Resuming a trained network well above the rate it ended on undoes training: the demo
    // checkpoint (its recipe decays to 2e-5), resumed at 8.5e-5, went from FGD 0.086 to 3.6
    // in 250 steps (at 2e-5 it held 0.092 for 250 steps; its live weights still swung later).
    if let Some(last) = state.lr.filter(|_| state.step < opts.steps) {
        let next = lr_at(state.step, opts);
        if next > 2.0 * last {
            log::warn!(
                "resuming at learning rate {next:.3e}, {:.1}× the {last:.3e} this checkpoint's last step used: expect its quality to drop before it recovers",
                next / last
            );
        }
    }
    let mut optim = AdamWConfig::new()
        .with_weight_decay(0.01)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(opts.clip)))
        .init();
    if opts.resume && optim_path.exists() {
        optim = optim
            .load(&optim_path)
            .map_err(|e| ModelError::BadFile { path: optim_path.clone(), reason: format!("{e:?}") })?;
    }
    let spf = (f64::from(MODEL_SAMPLE_RATE) / fps).round() as usize;
    let margin = (opts.audio_context * fps).round() as usize;
    let d = pipeline.dim();
    let mut rng = Xoshiro::new(opts.seed ^ (state.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let started = Instant::now();
    let bar = indicatif::ProgressBar::new(opts.steps as u64);
    bar.set_position(state.step as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut acc, mut acc_n) = (0.0f32, 0usize);
    let log_every = 10;
    while state.step < opts.steps {
        if opts.minutes.is_some_and(|m| started.elapsed().as_secs_f64() > m * 60.0) {
            break;
        }
        // A batch of random windows (whole takes when shorter), each with its audio.
        let mut items = Vec::with_capacity(opts.batch);
        let mut x0 = vec![0.0f32; opts.batch * window * d];
        let mut lengths = Vec::with_capacity(opts.batch);
        let mut offsets = Vec::with_capacity(opts.batch);
        // Degradations draw from their own stream (one per step), so `--augment 0` runs are
        // the runs of before it, and an augmented run is as deterministic.
        let mut room = Xoshiro::new(opts.seed ^ 0xA0D1_0AE6 ^ (state.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        for b in 0..opts.batch {
            let take = &takes[rng.below(takes.len())];
            let len = take.frames.min(window);
            let start = rng.below(take.frames - len + 1);
            x0[b * window * d..(b * window + len) * d].copy_from_slice(&take.features[start * d..(start + len) * d]);
            // The audio around the window too (`audio_context`), whole frames of it.
            let (f0, f1) = (start.saturating_sub(margin), (start + len + margin).min(take.frames));
            let a0 = (f0 * spf).min(take.audio.len());
            let a1 = (f1 * spf).min(take.audio.len());
            let audio = &take.audio[a0..a1];
            let wave = if opts.augment > 0.0 && room.uniform() < opts.augment {
                // Babble from two other takes, which may be this one: it is speech either way.
                let others: Vec<&[f32]> = (0..2).map(|_| takes[room.below(takes.len())].audio.as_slice()).collect();
                Waveform::from_samples_16k(crate::augment::degrade(audio, &others, &mut room).0)?
            } else {
                Waveform::from_samples_16k(audio.to_vec())?
            };
            let tokens = extractor.tokens(&wave, device)?;
            items.push((Tensor::from_data(tokens.into_data(), &ad), f1 - f0));
            offsets.push(start - f0);
            lengths.push(len);
        }
        let max = *lengths.iter().max().unwrap_or(&window);
        let x0 = Tensor::<3>::from_data(TensorData::new(x0, [opts.batch, window, d]), &ad).narrow(1, 0, max);
        // Its own stream, so windows, steps and noise are those of the same run without drops.
        let mut coin = Xoshiro::new(opts.seed ^ 0xD209_C0DE ^ (state.step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let draws: Vec<f64> = (0..opts.batch).map(|_| coin.uniform()).collect();
        let keep_audio: Vec<bool> =
            draws.iter().map(|&u| !(opts.drop_condition..opts.drop_condition + opts.drop_audio).contains(&u)).collect();
        let mut cond = net.condition_keeping_audio(items, &keep_audio)?;
        if margin > 0 {
            cond = crop_condition(cond, &offsets, &lengths);
        }
        if opts.drop_condition > 0.0 {
            let keep: Vec<f32> = draws.iter().map(|&u| if u < opts.drop_condition { 0.0 } else { 1.0 }).collect();
            cond.features = cond.features
                * Tensor::<1>::from_data(TensorData::new(keep, [opts.batch]), &ad).reshape([opts.batch, 1, 1]);
        }
        let steps: Vec<usize> =
            (0..opts.batch).map(|_| draw_step(&mut rng, schedule.len(), informative, opts.focus)).collect();
        let weights: Vec<f32> = steps
            .iter()
            .map(|&t| {
                (match prediction {
                    Prediction::Eps => opts.min_snr_gamma.map_or(1.0, |g| schedule.min_snr_weight(t, g)),
                    Prediction::V => schedule.v_weight(t, opts.snr_floor, opts.min_snr_gamma),
                }) as f32
            })
            .collect();
        let seeds: Vec<u64> = (0..opts.batch).map(|_| rng.next_u64()).collect();
        let noise = SeededNoise::new(&seeds, &lengths).normal([opts.batch, max, d], &ad);
        let loss = net.loss_with_velocity(x0, &cond, &steps, noise, &schedule, &weights, opts.velocity)?;
        let value = loss.clone().into_scalar::<f32>();
        if !value.is_finite() {
            return Err(bad(format!("loss became {value} at step {}", state.step)));
        }
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let lr = lr_at(state.step, opts);
        net = optim.step(lr, net, grads);
        state.lr = Some(lr);
        if let Some(e) = ema.as_mut() {
            e.update(&net)?;
            state.ema_updates = e.updates();
        }
        state.step += 1;
        acc += value;
        acc_n += 1;
        if state.step % log_every == 0 {
            state.losses.push((state.step, acc / acc_n as f32));
            let rate = acc_n as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!("loss {:.4}, {:.2} steps/s", acc / acc_n as f32, rate.min(1e6)));
            (acc, acc_n) = (0.0, 0);
        }
        bar.set_position(state.step as u64);
        if state.step % opts.save_every == 0 {
            save_ema(ema.as_ref(), &pipeline, &opts.out)?;
            save(&net, &optim, &state, started, &opts.out, TITLE)?;
        }
    }
    bar.finish();
    save_ema(ema.as_ref(), &pipeline, &opts.out)?;
    save(&net, &optim, &state, started, &opts.out, TITLE)?;
    state.seconds += started.elapsed().as_secs_f64();
    Ok(state)
}

/// Each item's frames `offsets[b]..offsets[b] + lengths[b]` of a condition computed over a
/// wider span, zero-padded to the longest again.
fn crop_condition(cond: Condition, offsets: &[usize], lengths: &[usize]) -> Condition {
    let max = lengths.iter().copied().max().unwrap_or(0);
    let [_, _, h] = cond.features.dims();
    let items = (0..lengths.len())
        .map(|b| {
            let item = cond.features.clone().narrow(0, b, 1).narrow(1, offsets[b], lengths[b]);
            if lengths[b] < max { item.pad((0, 0, 0, max - lengths[b]), 0.0) } else { item }
        })
        .collect::<Vec<_>>();
    debug_assert!(items.iter().all(|t| t.dims()[2] == h));
    Condition { features: Tensor::cat(items, 0), lengths: lengths.to_vec() }
}

/// Writes the averaged network with its config and a copy of the motion pipeline.
fn save_ema(ema: Option<&Ema<PersonaGestorNet>>, pipeline: &MotionPipeline, out: &Path) -> Result<(), ModelError> {
    let Some(ema) = ema else { return Ok(()) };
    let path = ema_path(out);
    ema.shadow().save(&path)?;
    pipeline.save(&path.with_extension("pipeline.json")).map_err(|e| bad(e.to_string()))
}

const TITLE: &str = "Training loss (epsilon MSE)";

/// Writes the network (with its config), the optimiser state, the training state and the loss
/// plot (titled `title`) beside `out`.
pub(crate) fn save(
    net: &PersonaGestorNet,
    optim: &burn::optim::ModuleOptimizer,
    state: &TrainState,
    started: Instant,
    out: &Path,
    title: &str,
) -> Result<(), ModelError> {
    net.save(out)?;
    let optim_path = with_ext(out, "optim");
    optim.save(&optim_path).map_err(|e| ModelError::BadFile { path: optim_path, reason: format!("{e:?}") })?;
    let mut s = state.clone();
    s.seconds += started.elapsed().as_secs_f64();
    let state_path = with_ext(out, "state.json");
    let json = serde_json::to_string(&s).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
    std::fs::write(&state_path, json).map_err(|source| ModelError::Io { path: state_path, source })?;
    let svg = line_chart(
        title,
        "step",
        "loss",
        &[Series { label: "train".into(), points: s.losses.iter().map(|&(x, y)| (x as f64, f64::from(y))).collect() }],
        true,
    );
    let svg_path = with_ext(out, "loss.svg");
    std::fs::write(&svg_path, svg).map_err(|source| ModelError::Io { path: svg_path, source })
}
