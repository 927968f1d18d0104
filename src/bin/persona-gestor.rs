//! `persona-gestor`: command-line access to the model (generate, info).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use burn::tensor::Device;
use clap::{Parser, Subcommand};
use persona_gestor::model::audio::load_wav;
use persona_gestor::model::extractor::LocalExtractor;
use persona_gestor::model::net::{PersonaGestorConfig, PersonaGestorNet};
use persona_gestor::model::sampler::SamplerKind;
use persona_gestor::model::schedule::TimestepGrid;
use persona_gestor::model::{
    CancelToken, ChunkPlan, GestureFeatures, GestureGenerator, GestureModel, ModelError, SamplerOptions,
    SmoothedStream, open_generator_with_student,
};
use persona_gestor::motion::MotionPipeline;

/// The bundled demo checkpoint, relative to the repository.
const DEMO_CHECKPOINT: &str = "assets/demo/persona_gestor_demo.safetensors";

#[derive(Parser)]
#[command(name = "persona-gestor", version, about = "Speech-driven personalised gesture synthesis")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum VoicesCommand {
    /// Build a set: every source padded with its room tone, the seen espeak-ng lines padded
    /// with silence, and the degraded versions (made with sox) of the sources marked `degrade`.
    Build {
        /// The sources list (`assets/eval/voices.csv`).
        #[arg(long, default_value = "assets/eval/voices.csv")]
        sources: PathBuf,
        /// The folder `tools/fetch_voices.sh` fetched them into.
        #[arg(long)]
        root: PathBuf,
        /// A folder of WAVs in the voices a network trained on (default: `assets/lines`).
        #[arg(long, default_value = "assets/lines")]
        seen: PathBuf,
        /// Output folder (the clips and `set.csv`).
        #[arg(long)]
        out: PathBuf,
    },
    /// Score a checkpoint on a built set; prints the report, or writes it with its figures.
    Eval {
        /// Network weights (default: the bundled demo checkpoint).
        #[arg(long, default_value = DEMO_CHECKPOINT)]
        checkpoint: PathBuf,
        /// A corpus of teacher motion for the persona classifier and the FGD autoencoder.
        #[arg(long)]
        reference: PathBuf,
        /// The built set.
        #[arg(long)]
        set: PathBuf,
        /// DDIM step counts, a run each (the plugin runs 4; a student's count runs on it).
        #[arg(long, value_delimiter = ',', default_value = "4", value_parser = persona_gestor::eval::parse_steps)]
        steps: Vec<usize>,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write the report here (Markdown; figures beside it).
        #[arg(long)]
        report: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum Command {
    /// Generate gesture features for a speech file.
    Generate {
        /// Input WAV (any rate, depth, channel count).
        wav: PathBuf,
        /// Network weights: one of ours (`<name>.safetensors` with `<name>.json`, written by
        /// training) or the authors' released model (their Lightning `.ckpt`, or its
        /// safetensors export; see docs/released-checkpoints.md). Default: the bundled demo checkpoint.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Run an untrained network of this preset (tiny, small, paper) instead of a checkpoint:
        /// for smoke tests and timing only, the motion is meaningless.
        #[arg(long, conflicts_with = "checkpoint")]
        untrained: Option<String>,
        /// Gesture channels of an untrained network.
        #[arg(long, default_value_t = 75)]
        channels: usize,
        /// HF WavLM folder, for models that use WavLM.
        #[arg(long)]
        wavlm: Option<PathBuf>,
        /// DDIM steps (with η = 0, the count a distilled student beside the checkpoint was
        /// trained for runs on it; `PERSONA_GESTOR_STUDENT=off` turns that off). The bundled
        /// checkpoint's student takes 2 (guided, 4 passes), its own 4 steps take 8.
        #[arg(long, default_value_t = 20, value_parser = persona_gestor::eval::parse_steps)]
        steps: usize,
        /// DDIM timestep grid: when absent, the checkpoint's few-step grid below 10 steps
        /// (`few_step_grid` in its config; `truncated`, from t = 799, for configs without it) and
        /// `strided` from 10; also `linspace`, `uniform`. A distilled student always runs on its
        /// own grid.
        #[arg(long, value_parser = persona_gestor::eval::parse_grid)]
        grid: Option<TimestepGrid>,
        /// DDIM eta.
        #[arg(long, default_value_t = 0.0)]
        eta: f64,
        /// Use 1000-step DDPM instead of DDIM.
        #[arg(long)]
        ddpm: bool,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output: `.bvh` (decoded through the motion pipeline) or CSV of the normalised
        /// features (one frame per line); CSV on stdout when absent.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Fitted motion pipeline (JSON) for BVH output; defaults to `<checkpoint>.pipeline.json`.
        #[arg(long)]
        pipeline: Option<PathBuf>,
        /// Skip the Savitzky–Golay post-filter our checkpoints name in their config (the released models have none).
        #[arg(long)]
        no_smooth: bool,
        /// Generate in chunks as a game would (0.5 s first, then doubling up to 4 s), logging
        /// each chunk as it becomes final; the output is exactly the same as without it.
        #[arg(long)]
        stream: bool,
    },
    /// Bake a folder of WAVs (or a CSV / JSON list of lines) into animation clips (.glb, .bvh,
    /// optionally .csv) with one manifest.json; cached, and split across machines with --shard.
    Bake {
        /// A folder (every .wav below it) or a .csv / .json list of lines (path, speaker, seed,
        /// steps, persona). Not needed with --merge.
        input: Option<PathBuf>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Network weights (with `<name>.pipeline.json` beside them). Default: the bundled demo
        /// checkpoint.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// HF WavLM folder, for models that use WavLM.
        #[arg(long)]
        wavlm: Option<PathBuf>,
        /// Record sources relative to this folder (the game's asset folder); default: the input.
        #[arg(long)]
        asset_root: Option<PathBuf>,
        /// DDIM steps of lines that name none.
        #[arg(long, default_value_t = 20, value_parser = persona_gestor::eval::parse_steps)]
        steps: usize,
        /// DDIM eta.
        #[arg(long, default_value_t = 0.0)]
        eta: f64,
        /// Mixed into every line's seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write the normalised features as CSV.
        #[arg(long)]
        csv: bool,
        /// Bake only shard INDEX of COUNT (default: from JOB_COMPLETION_INDEX +
        /// PERSONA_GESTOR_SHARDS, or SLURM_ARRAY_TASK_ID + SLURM_ARRAY_TASK_COUNT, else all).
        #[arg(long)]
        shard: Option<String>,
        /// Lines generated together in one batch.
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// Batches generated at once, one thread each (default: one per core).
        #[arg(long)]
        jobs: Option<usize>,
        /// Join the shard manifests in --out into manifest.json and report missing or
        /// duplicate lines.
        #[arg(long)]
        merge: bool,
    },
    /// Check asset files with the loaders the game uses: WAV, BVH, checkpoint (.safetensors,
    /// .ckpt), motion pipeline, network config or bake manifest. Prints what each is, or the
    /// error that loading it gives; exits non-zero if any file fails.
    Inspect {
        /// The files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Generate the synthetic persona corpus (espeak-ng speech + procedural gestures, BEAT layout).
    Corpus {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// A text file of sentences, one per line (default: the built-in training bank).
        #[arg(long)]
        sentences: Option<PathBuf>,
        /// Use only the first N sentences.
        #[arg(long)]
        limit: Option<usize>,
        /// Base seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Session number in the file names: a second session into the same folder (other
        /// sentences, another seed) adds its takes beside the first's in `metadata.csv`.
        #[arg(long, default_value_t = 0)]
        session: u32,
        /// A voice pool (CSV `name,engine,persona`, e.g. `assets/train/voices.csv`): each take
        /// is spoken by one of its voices of the take's persona instead of the persona's own.
        #[arg(long)]
        voices: Option<PathBuf>,
        /// Takes of up to N sentences with silences between them (0.4 s to `--max-gap`), before
        /// and after.
        #[arg(long)]
        pauses: Option<usize>,
        /// Longest silence between two sentences of a take, seconds (with `--pauses`).
        #[arg(long, default_value_t = 5.0, requires = "pauses")]
        max_gap: f64,
        /// Share of `--pauses` takes whose every other sentence another persona's voice speaks.
        #[arg(long, default_value_t = 0.3, requires = "pauses")]
        turns: f64,
    },
    /// The procedural teacher's motion for any speech file (the reference a network trained on
    /// the corpus is scored against): a BVH at 60 fps on the canonical skeleton.
    Teach {
        /// Input WAV (any rate, depth, channel count).
        wav: PathBuf,
        /// Whose gesture style (one of the corpus's personas).
        #[arg(long, default_value = "mira")]
        persona: String,
        /// Seed of the teacher's choices (hands, amplitudes, steps).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output BVH.
        #[arg(long)]
        out: PathBuf,
    },
    /// The real-voice evaluation: build a set of recordings and their degraded versions, and
    /// score a checkpoint on it (hand speed in speech and in silence, settling in pauses, onset
    /// alignment against chance, FGD against the teacher, the persona picked).
    Voices {
        #[command(subcommand)]
        action: VoicesCommand,
    },
    /// Train the paper variant on a paired WAV + BVH folder (the corpus, BEAT, ZEGGS, Trinity).
    Train {
        /// Dataset root.
        #[arg(long)]
        data: PathBuf,
        /// Checkpoint to write (`<name>.safetensors`; config, pipeline, optimiser state, training
        /// state and loss plot go beside it).
        #[arg(long)]
        out: PathBuf,
        /// Network preset.
        #[arg(long, default_value = "small")]
        preset: String,
        /// HF WavLM folder (for WavLM presets).
        #[arg(long)]
        wavlm: Option<PathBuf>,
        /// Window length in seconds (≤ 20).
        #[arg(long, default_value_t = 6.0)]
        window: f64,
        /// Windows per step.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Peak learning rate (AdamW).
        #[arg(long, default_value_t = 2e-4)]
        lr: f64,
        /// Linear warm-up steps.
        #[arg(long, default_value_t = 200)]
        warmup: usize,
        /// Gradient-norm clip.
        #[arg(long, default_value_t = 0.5)]
        clip: f32,
        /// Total optimiser steps.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Stop this run after so many minutes (checkpoint saved; `--resume` continues).
        #[arg(long)]
        minutes: Option<f64>,
        /// Save every N steps.
        #[arg(long, default_value_t = 200)]
        save_every: usize,
        /// Append mirrored takes.
        #[arg(long)]
        mirror: bool,
        /// Continue from `--out`.
        #[arg(long)]
        resume: bool,
        /// Cosine-decay the learning rate to this by `--steps` (constant when absent).
        #[arg(long)]
        final_lr: Option<f64>,
        /// Min-SNR-γ loss weighting (unweighted MSE when absent).
        #[arg(long)]
        min_snr_gamma: Option<f64>,
        /// With `--prediction v`: the least weight on x̂₀'s error (1: Salimans & Ho's truncated
        /// SNR, which keeps the noisy steps that `--min-snr-gamma` alone weighs by SNR).
        #[arg(long)]
        snr_floor: Option<f64>,
        /// What a new network predicts: `eps` (the paper's) or `v` (√ᾱ·ε − √(1−ᾱ)·x₀, whose
        /// unweighted MSE weighs x̂₀'s error by SNR + 1, so the noisy steps count). A resume keeps
        /// the checkpoint's.
        #[arg(long, value_parser = persona_gestor::distill::parse_prediction)]
        prediction: Option<persona_gestor_model::sampler::Prediction>,
        /// Share of steps drawn from the informative range (SNR ≥ 1e-3) rather than uniformly.
        #[arg(long, default_value_t = 0.0)]
        focus: f64,
        /// Weight of a loss on the residual's frame-to-frame differences (0: the paper's MSE).
        #[arg(long, default_value_t = 0.0)]
        velocity_loss: f32,
        /// Also keep an exponential moving average of the weights with this decay (e.g. 0.999),
        /// saved as a complete checkpoint `<out stem>.ema.safetensors`.
        #[arg(long)]
        ema: Option<f64>,
        /// Share of items trained with their whole audio condition zeroed (0: never).
        #[arg(long, default_value_t = 0.0)]
        drop_condition: f64,
        /// Share of items trained without their audio but with their persona's style token
        /// (for `eval --guidance … --guidance-keep-style`; 0: never).
        #[arg(long, default_value_t = 0.0)]
        drop_audio: f64,
        /// Post-filter a new network's config names: Savitzky–Golay `W,O` (e.g. 17,4) or `none`
        /// (default: the spec's 21,4). It is what generate, bake, eval and the plugin apply.
        #[arg(long, value_parser = persona_gestor::train::parse_smoothing)]
        smoothing: Option<persona_gestor::train::Smoothing>,
        /// Share of windows whose audio is degraded first (a room, a band limit, noise, a
        /// level), so the network learns to hear speech through a recording (0: never).
        #[arg(long, default_value_t = 0.0)]
        augment: f64,
        /// Start a new run from this checkpoint's weights, config and motion pipeline (step 0,
        /// a fresh optimiser) instead of a fresh `--preset` network.
        #[arg(long, conflicts_with = "resume")]
        init: Option<PathBuf>,
        /// The audio front end of the new network: `preset` (the preset's or the `--init`
        /// checkpoint's), `prosody` (its 80 log-mel bands as they are, and five prosody
        /// channels after them) or `robust` (the bands relative to the line, and the prosody
        /// channels); the last two widen an `--init` network's token projection.
        #[arg(long, default_value = "preset", value_parser = ["preset", "prosody", "robust"])]
        front_end: String,
        /// Seconds of the take's audio either side of each window that its condition hears
        /// (as a line's frames hear their neighbours' audio at inference); 0: the window's own.
        #[arg(long, default_value_t = 0.0)]
        audio_context: f64,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Backend (`flex`, or `wgpu` with that feature).
        #[arg(long, default_value = "flex")]
        device: String,
    },
    /// Distil a checkpoint into a few-step student (written beside it as
    /// `<stem>.distilled.safetensors` unless `--out` says otherwise): a 1–4 step v-predicting
    /// one from teacher samples, or with `--progressive` one that halves the steps stage by
    /// stage, starting as the teacher itself.
    Distill {
        /// The teacher checkpoint.
        #[arg(long)]
        teacher: PathBuf,
        /// The dataset the teacher was trained on.
        #[arg(long)]
        data: PathBuf,
        /// Student checkpoint to write.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Teacher DDIM steps.
        #[arg(long, default_value_t = 25)]
        teacher_steps: usize,
        /// Teacher samples (windows) to distil from.
        #[arg(long, default_value_t = 1600)]
        pairs: usize,
        /// Window length in seconds (progressive stages: the longest; each batch is as long
        /// as its first take allows, from 2 s up to this).
        #[arg(long, default_value_t = 6.0)]
        window: f64,
        /// Windows per step.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Peak learning rate (AdamW; cosine decay to a twentieth by `--steps`).
        #[arg(long, default_value_t = 2e-4)]
        lr: f64,
        /// Linear warm-up steps.
        #[arg(long, default_value_t = 100)]
        warmup: usize,
        /// Gradient-norm clip.
        #[arg(long, default_value_t = 1.0)]
        clip: f32,
        /// Total optimiser steps.
        #[arg(long, default_value_t = 5000)]
        steps: usize,
        /// Stop this run after so many minutes (`--resume` continues).
        #[arg(long)]
        minutes: Option<f64>,
        /// Save every N steps.
        #[arg(long, default_value_t = 200)]
        save_every: usize,
        /// Continue from `--out`.
        #[arg(long)]
        resume: bool,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Progressive distillation: student step counts per stage, each half the last (e.g.
        /// 8,4 from `--teacher-steps 16`, on `--grid`); each stage's student is written as `<stem>.sN.safetensors`, the
        /// last at `--out`); `--steps` is per stage, `--minutes` in all. It does not `--resume`.
        #[arg(long, value_delimiter = ',')]
        progressive: Vec<usize>,
        /// Initial weights of a progressive run's first student, in their own parametrisation
        /// (ε or v; default the teacher's). Pair distillation always starts from the teacher.
        #[arg(long)]
        init: Option<PathBuf>,
        /// What the first progressive student predicts: `eps` or `v` (default: its init's). A
        /// v-student of an ε teacher starts with a stage at the teacher's own count, e.g.
        /// `--teacher-steps 16 --progressive 16,8,4 --prediction v`.
        #[arg(long, value_parser = persona_gestor::distill::parse_prediction)]
        prediction: Option<persona_gestor_model::sampler::Prediction>,
        /// Progressive stages: weight of the landing error's frame-to-frame differences (0:
        /// none), against jitter.
        #[arg(long, default_value_t = 0.0)]
        velocity_loss: f32,
        /// Progressive stages: EMA decay of each stage's student (e.g. 0.995); the average is
        /// written and teaches the next stage, the live weights go beside it as
        /// `<stem>.live.safetensors`.
        #[arg(long)]
        ema: Option<f64>,
        /// The teacher's classifier-free guidance weight (default: the teacher checkpoint's
        /// own; 1: none). The student learns the guided steps and runs one pass per step.
        #[arg(long, value_parser = persona_gestor::eval::parse_guidance)]
        guidance: Option<f64>,
        /// The grid of the teacher's and the student's steps, `strided` or `truncated` (both
        /// nest when halved; default: the teacher's few-step grid). The student runs on it.
        #[arg(long, value_parser = persona_gestor::eval::parse_grid)]
        grid: Option<TimestepGrid>,
        /// Progressive stages: train each jump after the first on where the student's own
        /// earlier jumps take the noised window (as when it samples), not on the data noised
        /// to that step.
        #[arg(long)]
        own_path: bool,
        /// Progressive stages: train only the parameters whose module path contains one of
        /// these, comma-separated (e.g. `modulation`); the rest keep the teacher's weights.
        #[arg(long, value_delimiter = ',')]
        train_only: Vec<String>,
        /// Progressive stages: draw the jumps uniformly and scale each one's loss by its own
        /// running mean, so that the low-noise jump trains as hard as the others.
        #[arg(long)]
        balance_jumps: bool,
        /// Progressive stages: the student keeps the teacher's guidance (two passes per step)
        /// and learns to halve its guided steps; without it the student folds the guidance
        /// into one pass.
        #[arg(long)]
        guided_student: bool,
    },
    /// Evaluate a checkpoint on held-out lines against the teacher (table and SVG plot).
    Eval {
        /// The checkpoint.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Corpus the persona classifier and FGD autoencoder learn from (teacher motion).
        #[arg(long)]
        reference: PathBuf,
        /// Folder of held-out lines with `metadata.csv` (`file,persona`) and the teacher's BVH
        /// beside each WAV.
        #[arg(long)]
        data: PathBuf,
        /// DDIM step counts to compare.
        #[arg(long, value_delimiter = ',', default_value = "5,10,20,50", value_parser = persona_gestor::eval::parse_steps)]
        steps: Vec<usize>,
        /// DDIM timestep grids to compare: `strided` (the default, diffusers' trailing: from
        /// t = 999 in strides of 1000/S), `truncated` (from t = 799 in strides of 800/S, the
        /// ε-networks' few-step grid), `linspace` (round(linspace(0, 999, S)), the spec's, whose last step
        /// is at t = 0) and `uniform`; rows of other grids than `strided` say so.
        #[arg(long, value_delimiter = ',', default_value = "strided", value_parser = persona_gestor::eval::parse_grid)]
        grid: Vec<TimestepGrid>,
        /// Also run 1000-step DDPM.
        #[arg(long)]
        ddpm: bool,
        /// DDIM's η for the checkpoint's DDIM rows (0: deterministic; 1: DDPM-like variance).
        #[arg(long, default_value_t = 0.0, value_parser = persona_gestor::eval::parse_eta)]
        eta: f64,
        /// Clamp of x̂₀ at every step, in standard deviations, or `none` (the plugin's is 6);
        /// rows with another clamp say so.
        #[arg(long, default_value = "6", value_parser = persona_gestor::eval::parse_clip)]
        clip: persona_gestor::eval::Clamp,
        /// Classifier-free guidance weight w (u + w·(c − u), a second pass per step) for the
        /// teacher's rows (default: the checkpoint's own, `guidance` in its config; 1: none);
        /// needs a checkpoint trained with `--drop-condition` (or `--drop-audio`, with
        /// `--guidance-keep-style`). `distilled-N` rows run as the student's config says.
        #[arg(long, value_parser = persona_gestor::eval::parse_guidance)]
        guidance: Option<f64>,
        /// Diffusion steps `LO,HI` (inclusive) that `--guidance` applies at (default: all);
        /// the others take the conditional pass alone.
        #[arg(long, value_parser = persona_gestor::eval::parse_guided_steps, requires = "guidance")]
        guidance_steps: Option<(usize, usize)>,
        /// Guide against the network without its audio but with its persona's style token (a
        /// checkpoint trained with `--drop-audio`) instead of without its whole condition.
        #[arg(long, requires = "guidance")]
        guidance_keep_style: bool,
        /// Student step counts to add as `distilled-N` rows (e.g. 1,2,4).
        #[arg(long, value_delimiter = ',')]
        distilled: Vec<usize>,
        /// The student (default: `<stem>.distilled.safetensors` beside the checkpoint).
        #[arg(long)]
        student: Option<PathBuf>,
        /// Where to write the report (`.md`; the plot goes beside it as `.svg`).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Post-filter of the generated features before scoring: `checkpoint` (its own, as the
        /// plugin applies it), `none`, or Savitzky–Golay `WINDOW,ORDER` (e.g. 11,4).
        #[arg(long, default_value = "checkpoint")]
        smooth: persona_gestor::eval::PostFilter,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Clips per held-out line, each from its own noise: FGD is scored per sample and given
        /// as mean ± sd (from one clip per line it moves by a quarter or more with the seed),
        /// the other metrics pool all clips.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
        samples: u64,
    },
    /// Noise held-out teacher motion to chosen steps and score the network's one-step x̂₀
    /// against it (error, slope and spread about each clip's mean): which noise levels a
    /// checkpoint gets right, in seconds, to compare recipes before sampling them.
    Denoise {
        /// The checkpoint (ε- or v-network).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Folder of lines with `metadata.csv` (`file,persona`) and the teacher's BVH beside
        /// each WAV.
        #[arg(long)]
        data: PathBuf,
        /// Steps to noise to.
        #[arg(long, value_delimiter = ',', default_value = "20,50,100,200,300,400,500,600,700,800,900")]
        levels: Vec<usize>,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write the procedural mannequin (the default character) as a skinned `.glb`.
    Mannequin {
        /// Output file.
        #[arg(long, default_value = "assets/characters/mannequin.glb")]
        out: PathBuf,
        /// Leave out the fingers.
        #[arg(long)]
        no_fingers: bool,
    },
    /// Print a preset's or checkpoint's configuration, size and cost per step.
    Info {
        /// Preset name.
        #[arg(long, default_value = "small")]
        preset: String,
        /// Or a checkpoint.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Gesture channels for a preset.
        #[arg(long, default_value_t = 75)]
        channels: usize,
        /// Seconds of audio to cost.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            log::error!("{e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), ModelError> {
    let device = Device::flex();
    match cli.command {
        Command::Generate {
            wav,
            checkpoint,
            untrained,
            channels,
            wavlm,
            steps,
            grid,
            eta,
            ddpm,
            seed,
            out,
            pipeline,
            no_smooth,
            stream,
        } => {
            let default_ckpt = (checkpoint.is_none() && untrained.is_none())
                .then(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(DEMO_CHECKPOINT));
            let pipeline = pipeline
                .or_else(|| checkpoint.as_ref().or(default_ckpt.as_ref()).map(|c| c.with_extension("pipeline.json")));
            let model: Box<dyn GestureGenerator> = match (checkpoint, untrained) {
                (Some(ckpt), _) => open_generator_with_student(&ckpt, wavlm.as_deref(), device)?,
                (None, Some(preset)) => {
                    log::warn!(
                        "untrained `{preset}` network: the output is noise-shaped, for smoke tests and timing only"
                    );
                    let cfg = PersonaGestorConfig::preset(&preset, channels)?;
                    let extractor = LocalExtractor::from_config(&cfg.local, wavlm.as_deref(), &device)?;
                    Box::new(GestureModel::new(PersonaGestorNet::new(cfg, &device)?, extractor, device))
                }
                (None, None) => {
                    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join(DEMO_CHECKPOINT);
                    if !demo.exists() {
                        return Err(ModelError::InvalidConfig(format!(
                            "no checkpoint given and no demo checkpoint at {}: pass --checkpoint, or --untrained small for a smoke run",
                            demo.display()
                        )));
                    }
                    open_generator_with_student(&demo, None, device)?
                }
            };
            let kind = if ddpm {
                SamplerKind::Ddpm
            } else {
                SamplerKind::Ddim { steps, eta, grid: grid.unwrap_or_else(|| model.grid_for_steps(steps)) }
            };
            let wave = load_wav(&wav)?;
            let start = std::time::Instant::now();
            let smoothing = model.default_smoothing().filter(|_| !no_smooth);
            let clip = if stream {
                generate_streamed(model.as_ref(), &wave, SamplerOptions::new(kind), seed, smoothing, start)?
            } else {
                let mut clip =
                    model.generate_cancellable(&wave, SamplerOptions::new(kind), seed, &CancelToken::new())?;
                if let Some((w, o)) = smoothing {
                    persona_gestor::motion::filter::savgol_smooth(&mut clip.data, clip.channels, w, o);
                }
                clip
            };
            log::info!(
                "{}: {:.2} s of audio → {} frames × {} channels in {:.2} s",
                wav.display(),
                wave.seconds(),
                clip.frames,
                clip.channels,
                start.elapsed().as_secs_f64()
            );
            clip.check_finite()?;
            match out {
                Some(p) if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("bvh")) => {
                    write_bvh(&clip, pipeline.as_deref(), &p)
                }
                other => write_csv(&clip, other.as_deref()),
            }
        }
        Command::Bake {
            input,
            out,
            checkpoint,
            wavlm,
            asset_root,
            steps,
            eta,
            seed,
            csv,
            shard,
            batch,
            jobs,
            merge,
        } => {
            if merge {
                let report = persona_gestor::bake::merge(&out).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
                log::info!(
                    "merged {} shard manifests: {} lines into {}",
                    report.shards,
                    report.lines,
                    out.join("manifest.json").display()
                );
                if !report.missing.is_empty() || !report.duplicates.is_empty() {
                    return Err(ModelError::InvalidInput(format!(
                        "{} missing lines {:?}, {} duplicated {:?}",
                        report.missing.len(),
                        report.missing,
                        report.duplicates.len(),
                        report.duplicates
                    )));
                }
                return Ok(());
            }
            let input = input
                .ok_or_else(|| ModelError::InvalidInput("bake needs an input folder or list (or --merge)".into()))?;
            let shard = match shard {
                Some(s) => persona_gestor::bake::shard::Shard::parse(&s),
                None => persona_gestor::bake::shard::Shard::from_env(|k| std::env::var(k).ok())
                    .map(|s| s.unwrap_or(persona_gestor::bake::shard::Shard::WHOLE)),
            }
            .map_err(ModelError::InvalidInput)?;
            let checkpoint = checkpoint.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(DEMO_CHECKPOINT));
            let opts = persona_gestor::bake::BakeOptions {
                input,
                out,
                checkpoint,
                wavlm,
                asset_root,
                steps,
                eta,
                seed,
                csv,
                shard,
                batch,
                jobs,
                progress: true,
            };
            let summary = persona_gestor::bake::run(&opts).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
            let rate = if summary.seconds > 0.0 { 60.0 * summary.done as f64 / summary.seconds } else { 0.0 };
            log::info!(
                "{} done, {} cached, {} failed{} ({:.1} lines/min, {:.1} s of motion per s); manifest {}",
                summary.done,
                summary.cached,
                summary.failed.len(),
                if shard.count > 1 { format!(", {} in other shards", summary.elsewhere) } else { String::new() },
                rate,
                summary.motion_seconds / summary.seconds.max(1e-9),
                summary.manifest.display()
            );
            for (id, why) in &summary.failed {
                log::error!("{id}: {why}");
            }
            if summary.failed.is_empty() {
                Ok(())
            } else {
                Err(ModelError::InvalidInput(format!("{} lines failed", summary.failed.len())))
            }
        }
        Command::Inspect { files } => {
            let mut so = std::io::stdout().lock();
            let mut failed = 0;
            for f in &files {
                let text = match persona_gestor::inspect::inspect(f) {
                    Ok(rows) => format!(
                        "{}: ok\n{}",
                        f.display(),
                        rows.iter().map(|(k, v)| format!("  {k}: {v}\n")).collect::<String>()
                    ),
                    Err(e) => {
                        failed += 1;
                        format!("{}: FAILED\n  {e}\n", f.display())
                    }
                };
                so.write_all(text.as_bytes()).map_err(|source| ModelError::Io { path: "stdout".into(), source })?;
            }
            if failed == 0 {
                Ok(())
            } else {
                Err(ModelError::InvalidInput(format!("{failed} of {} files failed", files.len())))
            }
        }
        Command::Corpus { out, sentences, limit, seed, session, voices, pauses, max_gap, turns } => {
            let mut lines: Vec<String> = match sentences {
                Some(p) => std::fs::read_to_string(&p)
                    .map_err(|source| ModelError::Io { path: p.clone(), source })?
                    .lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty())
                    .map(str::to_owned)
                    .collect(),
                None => persona_gestor::corpus::TEXT_BANK.iter().map(|s| (*s).to_owned()).collect(),
            };
            if let Some(n) = limit {
                lines.truncate(n);
            }
            let start = std::time::Instant::now();
            if !(max_gap.is_finite() && (0.4..=60.0).contains(&max_gap) && (0.0..=1.0).contains(&turns)) {
                return Err(ModelError::InvalidInput(format!(
                    "--max-gap must lie in [0.4, 60] s and --turns in [0, 1], got {max_gap} and {turns}"
                )));
            }
            let voices = match voices {
                Some(p) => persona_gestor::corpus::read_pool(&p)?,
                None => Vec::new(),
            };
            let pauses = pauses.map(|n| persona_gestor::corpus::PausePlan { max_sentences: n.max(1), max_gap, turns });
            let takes = persona_gestor::corpus::write_corpus(&persona_gestor::corpus::CorpusSpec {
                out: out.clone(),
                sentences: lines,
                seed,
                session,
                voices,
                pauses,
            })?;
            log::info!("wrote {} takes under {} in {:.1} s", takes.len(), out.display(), start.elapsed().as_secs_f64());
            Ok(())
        }
        Command::Teach { wav, persona, seed, out } => {
            let persona = persona_gestor::corpus::persona(&persona)?;
            let wave = load_wav(&wav)?;
            let bvh = persona_gestor::corpus::teach_wave(&wave, persona, seed);
            bvh.save(&out).map_err(|source| ModelError::Io { path: out.clone(), source })?;
            log::info!("{}: {:.2} s taught as {} into {}", wav.display(), wave.seconds(), persona.name, out.display());
            Ok(())
        }
        Command::Voices { action: VoicesCommand::Build { sources, root, seen, out } } => {
            let sources = persona_gestor::voices::build::read_sources(&sources)?;
            let clips = persona_gestor::voices::build::build(&sources, &root, Some(&seen), &out)?;
            log::info!("{} clips from {} sources in {}", clips.len(), sources.len(), out.display());
            Ok(())
        }
        Command::Voices { action: VoicesCommand::Eval { checkpoint, reference, set, steps, seed, report } } => {
            let device = Device::flex();
            let plan = persona_gestor::voices::report::VoiceEvalPlan { steps, seed };
            let runs = persona_gestor::voices::report::evaluate(&checkpoint, &reference, &set, &plan, &device)?;
            let stem = report
                .as_ref()
                .and_then(|p| p.file_stem())
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "real_voices".into());
            let header = format!(
                "# Real voices: {}\n\n`persona-gestor voices eval --checkpoint {} --reference {} --set {} --steps {}`\n",
                checkpoint.display(),
                checkpoint.display(),
                reference.display(),
                set.display(),
                plan.steps.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(",")
            );
            let (md, figures) = persona_gestor::voices::report::markdown(&runs, &stem, &header);
            match report {
                Some(p) => {
                    let dir = p.parent().map(Path::to_path_buf).unwrap_or_default();
                    if !dir.as_os_str().is_empty() {
                        std::fs::create_dir_all(&dir).map_err(|source| ModelError::Io { path: dir.clone(), source })?;
                    }
                    for (name, svg) in figures {
                        let f = dir.join(name);
                        std::fs::write(&f, svg).map_err(|source| ModelError::Io { path: f.clone(), source })?;
                    }
                    std::fs::write(&p, md).map_err(|source| ModelError::Io { path: p.clone(), source })?;
                }
                None => std::io::stdout()
                    .write_all(md.as_bytes())
                    .map_err(|source| ModelError::Io { path: "stdout".into(), source })?,
            }
            Ok(())
        }
        Command::Train {
            data,
            out,
            preset,
            wavlm,
            window,
            batch,
            lr,
            warmup,
            clip,
            steps,
            minutes,
            save_every,
            mirror,
            resume,
            final_lr,
            min_snr_gamma,
            snr_floor,
            prediction,
            focus,
            velocity_loss,
            ema,
            drop_condition,
            drop_audio,
            smoothing,
            augment,
            init,
            front_end,
            audio_context,
            seed,
            device: dev,
        } => {
            let device = persona_gestor::model::backend::device_by_name(&dev)?;
            let opts = persona_gestor::train::TrainOptions {
                data,
                out: out.clone(),
                preset,
                wavlm,
                window,
                batch,
                lr,
                warmup,
                clip,
                steps,
                minutes,
                save_every: save_every.max(1),
                mirror,
                resume,
                final_lr,
                min_snr_gamma,
                snr_floor,
                prediction,
                focus: focus.clamp(0.0, 1.0),
                velocity: velocity_loss,
                ema,
                drop_condition,
                drop_audio,
                seed,
                smoothing: smoothing.map(|s| s.0),
                augment,
                init,
                audio_context,
                front_end: match front_end.as_str() {
                    "robust" => Some(persona_gestor::model::mel::LogMelConfig::voice_robust(80)),
                    "prosody" => Some(persona_gestor::model::mel::LogMelConfig {
                        prosody: true,
                        ..persona_gestor::model::mel::LogMelConfig::new(80)
                    }),
                    _ => None,
                }
                .map(persona_gestor::model::net::LocalExtractorConfig::LogMel),
            };
            let state = persona_gestor::train::train(&opts, &device)?;
            log::info!(
                "{}: {} steps, {:.1} min in all, last loss {:.4}",
                out.display(),
                state.step,
                state.seconds / 60.0,
                state.losses.last().map_or(f32::NAN, |l| l.1)
            );
            Ok(())
        }
        Command::Distill {
            teacher,
            data,
            out,
            teacher_steps,
            pairs,
            window,
            batch,
            lr,
            warmup,
            clip,
            steps,
            minutes,
            save_every,
            resume,
            seed,
            progressive,
            init,
            prediction,
            velocity_loss,
            ema,
            guidance,
            grid,
            own_path,
            train_only,
            balance_jumps,
            guided_student,
        } => {
            let out = out.unwrap_or_else(|| persona_gestor::distill::student_path(&teacher));
            let opts = persona_gestor::distill::DistillOptions {
                teacher,
                data,
                out: out.clone(),
                teacher_steps,
                pairs,
                window,
                batch,
                lr,
                warmup,
                clip,
                steps,
                minutes,
                save_every,
                resume,
                seed,
                progressive,
                init,
                prediction,
                velocity: velocity_loss,
                ema,
                guidance,
                grid,
                own_path,
                train_only,
                balance_jumps,
                guided_student,
            };
            let state = if opts.progressive.is_empty() {
                persona_gestor::distill::distill(&opts, &device)?
            } else {
                persona_gestor::distill::distill_progressive(&opts, &device)?
            };
            log::info!(
                "{}: {} steps, {:.1} min in all, last loss {:.4}",
                out.display(),
                state.step,
                state.seconds / 60.0,
                state.losses.last().map_or(f32::NAN, |l| l.1)
            );
            Ok(())
        }
        Command::Eval {
            checkpoint,
            reference,
            data,
            steps,
            grid,
            ddpm,
            eta,
            clip,
            guidance,
            guidance_steps,
            guidance_keep_style,
            distilled,
            student,
            report,
            smooth,
            seed,
            samples,
        } => {
            let mut kinds: Vec<SamplerKind> = grid
                .iter()
                .flat_map(|&g| steps.iter().map(move |&s| persona_gestor::eval::ddim_eta(s, g, eta)))
                .collect();
            if ddpm {
                kinds.push(SamplerKind::Ddpm);
            }
            let plan = persona_gestor::eval::EvalPlan {
                samplers: kinds,
                distilled,
                student,
                clip_denoised: clip.0,
                guidance: guidance.map(|weight| persona_gestor_model::sampler::Guidance {
                    weight,
                    steps: guidance_steps.unwrap_or((0, usize::MAX)),
                    keep_style: guidance_keep_style,
                }),
                samples: samples as usize,
            };
            let (rows, sheets) =
                persona_gestor::eval::evaluate(&checkpoint, &reference, &data, &plan, smooth, seed, &device)?;
            let mut table = persona_gestor::eval::table(&rows);
            std::io::stdout()
                .lock()
                .write_all(table.as_bytes())
                .map_err(|source| ModelError::Io { path: "stdout".into(), source })?;
            if let Some(p) = report {
                // Contact sheets beside the report, linked from it.
                let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
                if !sheets.is_empty() {
                    table += "\nContact sheets (teacher, then each run; ten figures spread over the line, wrist paths in orange):\n\n";
                }
                for sheet in &sheets {
                    let file = format!("{stem}.sheet-{}.svg", sheet.name);
                    let path = p.with_file_name(&file);
                    std::fs::write(&path, &sheet.svg)
                        .map_err(|source| ModelError::Io { path: path.clone(), source })?;
                    table += &format!("![{}]({file})\n", sheet.name);
                }
                std::fs::write(&p, &table).map_err(|source| ModelError::Io { path: p.clone(), source })?;
                let svg = p.with_extension("svg");
                std::fs::write(&svg, persona_gestor::eval::plot(&rows))
                    .map_err(|source| ModelError::Io { path: svg, source })?;
            }
            Ok(())
        }
        Command::Denoise { checkpoint, data, levels, seed } => {
            let rows = persona_gestor::denoise::denoise_levels(&checkpoint, &data, &levels, seed, &device)?;
            let table = persona_gestor::denoise::level_table(&rows);
            std::io::stdout()
                .lock()
                .write_all(table.as_bytes())
                .map_err(|source| ModelError::Io { path: "stdout".into(), source })
        }
        Command::Mannequin { out, no_fingers } => {
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir).map_err(|source| ModelError::Io { path: dir.to_owned(), source })?;
            }
            let glb = persona_gestor::mannequin::mannequin_glb(!no_fingers);
            std::fs::write(&out, &glb).map_err(|source| ModelError::Io { path: out.clone(), source })?;
            log::info!("wrote {} ({} bytes)", out.display(), glb.len());
            Ok(())
        }
        Command::Info { preset, checkpoint, channels, seconds } => {
            let net = match checkpoint {
                Some(p) => PersonaGestorNet::load(&p, &device)?,
                None => PersonaGestorNet::new(PersonaGestorConfig::preset(&preset, channels)?, &device)?,
            };
            let cfg = net.config();
            let frames = cfg.frames_for_seconds(seconds);
            let tokens = persona_gestor::model::mel::LogMel::num_tokens((seconds * 16_000.0) as usize);
            let json = serde_json::to_string_pretty(cfg).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
            let mut so = std::io::stdout().lock();
            let text = format!(
                "{json}\nparameters: {}\nGFLOP per denoising step at {seconds} s ({frames} frames): {:.3}\nGFLOP of the audio condition (once per clip): {:.3}\n",
                net.parameter_count(),
                cfg.flops_per_step(frames) / 1e9,
                cfg.flops_condition(frames, tokens) / 1e9
            );
            so.write_all(text.as_bytes()).map_err(|source| ModelError::Io { path: "stdout".into(), source })
        }
    }
}

/// The line through the chunked sampler and the streaming post-filter, logging each chunk.
fn generate_streamed(
    model: &dyn GestureGenerator,
    wave: &persona_gestor::model::audio::Waveform,
    options: SamplerOptions,
    seed: u64,
    smoothing: Option<(usize, usize)>,
    start: std::time::Instant,
) -> Result<GestureFeatures, ModelError> {
    let channels = model.motion_channels();
    let mut stream = SmoothedStream::new(model.stream(wave, options, seed)?, channels, smoothing, ChunkPlan::default());
    let mut out = GestureFeatures { frames: 0, channels, fps: model.fps(), data: Vec::new() };
    let mut index = 0;
    while let Some(chunk) = stream.next_chunk(&mut |_| std::ops::ControlFlow::Continue(()))? {
        log::info!(
            "chunk {index}: frames {}..{} after {} ms",
            out.frames,
            out.frames + chunk.frames,
            start.elapsed().as_millis()
        );
        out.frames += chunk.frames;
        out.data.extend(chunk.data);
        index += 1;
    }
    Ok(out)
}

fn write_bvh(clip: &GestureFeatures, pipeline: Option<&Path>, out: &Path) -> Result<(), ModelError> {
    let pipe_path = pipeline
        .ok_or_else(|| ModelError::InvalidConfig("BVH output needs the motion pipeline: pass --pipeline".into()))?;
    let pipe = MotionPipeline::load(pipe_path).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
    if pipe.dim() != clip.channels {
        return Err(ModelError::InvalidConfig(format!(
            "pipeline has {} features, the model {}",
            pipe.dim(),
            clip.channels
        )));
    }
    let poses = pipe.inverse(&clip.data, Default::default()).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    pipe.to_bvh(&poses).save(out).map_err(|source| ModelError::Io { path: out.to_owned(), source })?;
    log::info!("wrote {} ({} frames at {} fps)", out.display(), poses.len(), pipe.config.fps);
    Ok(())
}

fn write_csv(clip: &GestureFeatures, out: Option<&Path>) -> Result<(), ModelError> {
    let mut text = String::with_capacity(clip.data.len() * 10);
    for f in 0..clip.frames {
        let row: Vec<String> = clip.frame(f).iter().map(|v| format!("{v:.6}")).collect();
        text.push_str(&row.join(","));
        text.push('\n');
    }
    match out {
        Some(p) => std::fs::write(p, text).map_err(|source| ModelError::Io { path: p.to_owned(), source }),
        None => std::io::stdout()
            .lock()
            .write_all(text.as_bytes())
            .map_err(|source| ModelError::Io { path: "stdout".into(), source }),
    }
}
