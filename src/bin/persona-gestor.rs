//! `persona-gestor`: command-line access to the model, its data and its training.
//!
//! - `generate`: gesture features for one speech file, as CSV or (through the motion pipeline) BVH.
//! - `bake`: a folder of WAVs, or a CSV / JSON list of lines, baked into animation clips (.glb,
//!   .bvh, optionally .csv) with one manifest, cached and shardable across machines.
//! - `inspect`: asset files checked with the loaders the game uses.
//! - `corpus`: the synthetic persona corpus (espeak-ng speech and procedural gestures).
//! - `teach`: the procedural teacher's BVH for any speech file.
//! - `voices build`: a real-voice evaluation set (recordings, seen voices, degraded versions).
//! - `voices eval`: a checkpoint scored on a built real-voice set.
//! - `train`: the paper variant trained on a paired WAV + BVH folder.
//! - `distill`: a few-step student distilled from a checkpoint (pairs or progressive).
//! - `eval`: a checkpoint evaluated on held-out lines against the teacher (table, plot, sheets).
//! - `denoise`: the network's one-step x̂₀ scored at chosen noise levels.
//! - `mannequin`: the procedural mannequin written as a skinned `.glb`.
//! - `info`: a preset's or checkpoint's configuration, size and cost per step.
//!
//! The option structs of `train`, `distill` and `eval` are the library's
//! ([`TrainOptions`](persona_gestor::train::TrainOptions),
//! [`DistillOptions`](persona_gestor::distill::DistillOptions),
//! [`EvalArgs`](persona_gestor::eval::EvalArgs)), filled by clap; the value parsers are in
//! [`persona_gestor::cli_parse`].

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
    ChunkPlan, GestureFeatures, GestureGenerator, GestureModel, ModelError, ModelOptions, SamplerOptions,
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
enum CuesCommand {
    /// Score a checkpoint's cues; prints the report, or writes it with a contact sheet.
    Eval {
        /// Network weights (default: the bundled demo checkpoint).
        #[arg(long, default_value = DEMO_CHECKPOINT)]
        checkpoint: PathBuf,
        /// A corpus of teacher motion for the FGD autoencoder.
        #[arg(long)]
        reference: PathBuf,
        /// Held-out lines (a corpus folder: WAV + BVH + metadata.csv).
        #[arg(long)]
        data: PathBuf,
        /// DDIM steps (the plugin's 4).
        #[arg(long, default_value_t = 4, value_parser = persona_gestor::cli_parse::parse_steps)]
        steps: usize,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// At most this many lines.
        #[arg(long, default_value_t = 1000)]
        lines: usize,
        /// Write the report here (Markdown; the contact sheet beside it).
        #[arg(long)]
        report: Option<PathBuf>,
    },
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
        #[arg(long, value_delimiter = ',', default_value = "4", value_parser = persona_gestor::cli_parse::parse_steps)]
        steps: Vec<usize>,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write the report here (Markdown; figures beside it).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Steer the arms to rest in every pause of a clip's own audio (pause settling).
        #[arg(long)]
        settle_pauses: bool,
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
        #[arg(long, default_value_t = 20, value_parser = persona_gestor::cli_parse::parse_steps)]
        steps: usize,
        /// DDIM timestep grid: when absent, the checkpoint's few-step grid below 10 steps
        /// (`few_step_grid` in its config; `truncated`, from t = 799, for configs without it) and
        /// `strided` from 10; also `linspace`, `uniform`. A distilled student always runs on its
        /// own grid.
        #[arg(long, value_parser = persona_gestor::cli_parse::parse_grid)]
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
        /// A script cue, `NAME@SECONDS[:OPTION]...` (repeat for more): point, shrug, nod,
        /// head_shake, open_palms, wave, count, beat, rest; options left / right / both,
        /// hold=S, ease=S, intensity=X, count=N, target=X,Y,Z; `@wN` for word N of the
        /// sidecar's timings. E.g. `--cue point@1.2:right --cue nod@w3`. Added to the cues of
        /// `LINE.cues.json` beside the WAV, if there is one.
        #[arg(long = "cue", value_parser = parse_cue)]
        cues: Vec<persona_gestor::motion::cue::Cue>,
        /// Leave the arms to the model in pauses (by default they are steered to rest through
        /// every pause of a second or more, as the plugin does).
        #[arg(long)]
        no_settle: bool,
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
        #[arg(long, default_value_t = 20, value_parser = persona_gestor::cli_parse::parse_steps)]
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
        /// PERSONA_GESTOR_SHARDS, or a Slurm range array's task id, count, min and step, else all).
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
        /// Leave the arms to the model in pauses (by default they are steered to rest, as the
        /// plugin does).
        #[arg(long)]
        no_settle: bool,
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
    /// Script cues scored on held-out lines: every cue of the vocabulary on every line, in both
    /// steering modes, against the line without it (pose error at the apex, timing, jerk in
    /// the ease windows, FGD and BeatAlign of the frames outside the cue's window).
    Cues {
        #[command(subcommand)]
        action: CuesCommand,
    },
    /// Train the paper variant on a paired WAV + BVH folder (the corpus, BEAT, ZEGGS, Trinity).
    Train {
        #[command(flatten)]
        opts: Box<persona_gestor::train::TrainOptions>,
        /// Backend (`flex`, or `wgpu` with that feature).
        #[arg(long, default_value = "flex")]
        device: String,
    },
    /// Distil a checkpoint into a few-step student (written beside it as
    /// `<stem>.distilled.safetensors` unless `--out` says otherwise): a 1–4 step v-predicting
    /// one from teacher samples, or with `--progressive` one that halves the steps stage by
    /// stage, starting as the teacher itself.
    Distill {
        #[command(flatten)]
        opts: Box<persona_gestor::distill::DistillOptions>,
        /// Student checkpoint to write.
        // Listed after `--data`, as before: the flattened flags are numbered in order (teacher 0,
        // data 1, teacher-steps 2, …) and flags of one number sort by name.
        #[arg(long, display_order = 2)]
        out: Option<PathBuf>,
    },
    /// Evaluate a checkpoint on held-out lines against the teacher (table and SVG plot).
    Eval {
        #[command(flatten)]
        args: persona_gestor::eval::EvalArgs,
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
    // The one place the PERSONA_GESTOR_* switches are read: they become typed options here.
    let model_options = ModelOptions::from_env();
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
            cues,
            no_settle,
        } => {
            let default_ckpt = (checkpoint.is_none() && untrained.is_none())
                .then(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(DEMO_CHECKPOINT));
            let pipeline = pipeline
                .or_else(|| checkpoint.as_ref().or(default_ckpt.as_ref()).map(|c| c.with_extension("pipeline.json")));
            let model: Box<dyn GestureGenerator> = match (checkpoint, untrained) {
                (Some(ckpt), _) => open_generator_with_student(&ckpt, wavlm.as_deref(), device, &model_options)?,
                (None, Some(preset)) => {
                    log::warn!(
                        "untrained `{preset}` network: the output is noise-shaped, for smoke tests and timing only"
                    );
                    let cfg = PersonaGestorConfig::preset(&preset, channels)?;
                    let extractor = LocalExtractor::from_config(&cfg.local, wavlm.as_deref(), &device)?;
                    Box::new(
                        GestureModel::new(PersonaGestorNet::new(cfg, &device)?, extractor, device)
                            .with_options(&model_options),
                    )
                }
                (None, None) => {
                    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join(DEMO_CHECKPOINT);
                    if !demo.exists() {
                        return Err(ModelError::InvalidConfig(format!(
                            "no checkpoint given and no demo checkpoint at {}: pass --checkpoint, or --untrained small for a smoke run",
                            demo.display()
                        )));
                    }
                    open_generator_with_student(&demo, None, device, &model_options)?
                }
            };
            let kind = if ddpm {
                SamplerKind::Ddpm
            } else {
                SamplerKind::Ddim { steps, eta, grid: grid.unwrap_or_else(|| model.grid_for_steps(steps)) }
            };
            let wave = load_wav(&wav)?;
            let script = persona_gestor::line_cues::line_script(&wav, &cues)?;
            let pipe = match &pipeline {
                Some(p) if p.exists() => {
                    Some(MotionPipeline::load(p).map_err(|e| ModelError::InvalidConfig(e.to_string()))?)
                }
                _ => None,
            };
            let steer =
                persona_gestor::line_cues::line_steer(model.as_ref(), pipe.as_ref(), &wave, &script, !no_settle)?;
            let start = std::time::Instant::now();
            let smoothing = model.default_smoothing().filter(|_| !no_smooth);
            let clip = if stream {
                generate_streamed(model.as_ref(), &wave, SamplerOptions::new(kind), seed, &steer, smoothing, start)?
            } else {
                let mut clip = model.generate_steered(&wave, SamplerOptions::new(kind), seed, &steer, &mut |_| {
                    std::ops::ControlFlow::Continue(())
                })?;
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
            no_settle,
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
                model: model_options,
                settle_pauses: !no_settle,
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
        Command::Cues { action: CuesCommand::Eval { checkpoint, reference, data, steps, seed, lines, report } } => {
            let plan = persona_gestor::eval::CueEvalPlan { steps, seed, lines, model: model_options };
            let (rows, sheet) =
                persona_gestor::eval::evaluate_cues(&checkpoint, &reference, &data, &plan, &Device::flex())?;
            let mut md = format!(
                "# Script cues: {}\n\n`persona-gestor cues eval --checkpoint {} --reference {} --data {} --steps {steps}`\n\n",
                checkpoint.display(),
                checkpoint.display(),
                reference.display(),
                data.display()
            );
            md += &persona_gestor::eval::cue_table(&rows);
            match report {
                Some(path) => {
                    let svg = path.with_extension("sheet.svg");
                    if !sheet.is_empty() {
                        std::fs::write(&svg, sheet).map_err(|source| ModelError::Io { path: svg.clone(), source })?;
                        let name = svg.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                        md +=
                            &format!("\nA point on a held-out line (teacher, without the cue, with it): ![]({name})\n");
                    }
                    std::fs::write(&path, md).map_err(|source| ModelError::Io { path: path.clone(), source })?;
                }
                None => std::io::stdout()
                    .write_all(md.as_bytes())
                    .map_err(|source| ModelError::Io { path: "stdout".into(), source })?,
            }
            Ok(())
        }
        Command::Voices { action: VoicesCommand::Build { sources, root, seen, out } } => {
            let sources = persona_gestor::voices::build::read_sources(&sources)?;
            let clips = persona_gestor::voices::build::build(&sources, &root, Some(&seen), &out)?;
            log::info!("{} clips from {} sources in {}", clips.len(), sources.len(), out.display());
            Ok(())
        }
        Command::Voices {
            action: VoicesCommand::Eval { checkpoint, reference, set, steps, seed, report, settle_pauses },
        } => {
            let device = Device::flex();
            let settle = settle_pauses.then(persona_gestor::model::steering::SettlePauses::default);
            let plan = persona_gestor::voices::report::VoiceEvalPlan { steps, seed, model: model_options, settle };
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
        Command::Train { opts, device: dev } => {
            let device = persona_gestor::model::backend::device_by_name(&dev)?;
            let state = persona_gestor::train::train(&opts, &device)?;
            log::info!(
                "{}: {} steps, {:.1} min in all, last loss {:.4}",
                opts.out.display(),
                state.step,
                state.seconds / 60.0,
                state.losses.last().map_or(f32::NAN, |l| l.1)
            );
            Ok(())
        }
        Command::Distill { mut opts, out } => {
            opts.out = out.unwrap_or_else(|| persona_gestor::distill::student_path(&opts.teacher));
            let state = if opts.progressive.is_empty() {
                persona_gestor::distill::distill(&opts, &device)?
            } else {
                persona_gestor::distill::distill_progressive(&opts, &device)?
            };
            log::info!(
                "{}: {} steps, {:.1} min in all, last loss {:.4}",
                opts.out.display(),
                state.step,
                state.seconds / 60.0,
                state.losses.last().map_or(f32::NAN, |l| l.1)
            );
            Ok(())
        }
        Command::Eval { args } => {
            let plan = args.plan(model_options);
            let (rows, sheets) = persona_gestor::eval::evaluate(
                &args.checkpoint,
                &args.reference,
                &args.data,
                &plan,
                args.smooth,
                args.seed,
                &device,
            )?;
            let mut table = persona_gestor::eval::table(&rows);
            std::io::stdout()
                .lock()
                .write_all(table.as_bytes())
                .map_err(|source| ModelError::Io { path: "stdout".into(), source })?;
            if let Some(p) = args.report {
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
    steer: &persona_gestor::model::steering::Steer,
    smoothing: Option<(usize, usize)>,
    start: std::time::Instant,
) -> Result<GestureFeatures, ModelError> {
    let channels = model.motion_channels();
    let mut stream = SmoothedStream::new(
        model.stream_steered(wave, options, seed, steer)?,
        channels,
        smoothing,
        ChunkPlan::default(),
    );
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

fn parse_cue(text: &str) -> Result<persona_gestor::motion::cue::Cue, String> {
    persona_gestor::motion::cue::Cue::parse(text).map_err(|e| e.to_string())
}
