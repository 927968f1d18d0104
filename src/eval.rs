//! Evaluation (`persona-gestor eval`): generate motion for a folder of speech and compare it
//! with the teacher's motion for the same lines — FGD in the feature space of our autoencoder
//! and in raw space, BeatAlign (generated and teacher), foot-skate ratio, jerk against the
//! teacher, the persona accuracy of a classifier trained on teacher motion, and motion energy
//! against the teacher (per joint group, wrist speeds, static frames; smoothed and raw) — for
//! several sampler settings.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::Device;
use persona_gestor_model::audio::{Waveform, load_wav};
use persona_gestor_model::fgd::{FgdConfig, FgdEvaluator};
use persona_gestor_model::sampler::{DEFAULT_CLIP, Guidance, SamplerKind};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::{
    CancelToken, GestureGenerator, GestureModel, ModelError, SamplerOptions, open_generator, student_path,
};
use persona_gestor_motion::contact::{ContactConfig, SkateReport, find_legs, skate_report};
use persona_gestor_motion::energy::{Energy, JointGroup, energy, static_fraction, wasserstein1, wrist_speeds};
use persona_gestor_motion::metrics::{average_jerk, beat_align, frechet_distance, motion_beats, windows};
use persona_gestor_motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{Bvh, MotionClip, MotionPipeline};

pub use crate::cli_parse::{Clamp, parse_clip, parse_eta, parse_grid, parse_guidance, parse_guided_steps, parse_steps};
use crate::plot::{Series, line_chart};
use crate::sheet::{SheetRow, contact_sheet};

/// Frames per FGD window (3 s at 20 fps).
pub const FGD_WINDOW: usize = 60;

/// One evaluated line.
pub(crate) struct Line {
    pub(crate) wav: PathBuf,
    pub(crate) persona: String,
    pub(crate) audio: Waveform,
    /// Teacher features at 20 fps (scaled).
    pub(crate) teacher: Vec<f32>,
}

/// Metrics of one sampler setting.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalRow {
    /// Label, e.g. `DDIM-20`.
    pub sampler: String,
    /// The post-filter's energy ratios on the teacher's own clips (spread, speed per group;
    /// `None` without a filter): what the energy columns can reach at most.
    pub filter_ceiling: Option<[(f64, f64); 4]>,
    /// FGD in the autoencoder's feature space (the mean over samples, each scored alone).
    pub fgd_feature: f64,
    /// Standard deviation of `fgd_feature` over the samples (0 with one sample).
    pub fgd_feature_sd: f64,
    /// FGD on raw feature windows.
    pub fgd_raw: f64,
    /// BeatAlign of the generated motion.
    pub beat_align: f64,
    /// BeatAlign of the teacher's motion.
    pub beat_align_teacher: f64,
    /// Foot-skate ratio.
    pub skate: f64,
    /// Mean speed of the planted feet, m/s (see [`SkateReport::skate_speed`]).
    pub skate_speed: f64,
    /// Average jerk, generated (m/s³).
    pub jerk: f64,
    /// Average jerk, teacher.
    pub jerk_teacher: f64,
    /// Persona accuracy of the classifier on generated motion.
    pub persona_accuracy: f64,
    /// The same classifier on the teacher's motion of the held-out lines (its ceiling).
    pub persona_accuracy_teacher: f64,
    /// Per [`JointGroup::ALL`]: generated over teacher, (spread about the clip mean, mean
    /// speed), each the mean over lines.
    pub energy_ratio: [(f64, f64); 4],
    /// The same ratios before the post-filter (raw network output).
    pub energy_ratio_raw: [(f64, f64); 4],
    /// Per group, the teacher's mean (spread m, speed m/s): where it is below
    /// [`STILL_SPREAD`] (planted feet) a ratio says nothing and the table gives absolute values.
    pub energy_teacher: [(f64, f64); 4],
    /// The generated means behind [`energy_ratio`](Self::energy_ratio), same units.
    pub energy_generated: [(f64, f64); 4],
    /// Wasserstein-1 between generated and teacher per-frame speeds of the faster wrist (m/s).
    pub wrist_speed_w1: f64,
    /// Frames whose faster wrist moves below 2 cm/s, generated.
    pub static_fraction: f64,
    /// The same share in the teacher's motion.
    pub static_fraction_teacher: f64,
    /// Average jerk before the post-filter (m/s³).
    pub jerk_raw: f64,
    /// The Savitzky–Golay (window, order) applied before scoring, `None` for raw output.
    pub post_filter: Option<(usize, usize)>,
    /// Wall seconds to generate all lines.
    pub seconds: f64,
}

/// Energy of each joint group of one clip, in [`JointGroup::ALL`] order.
fn group_energy(pos: &[Vec<Vec3>], groups: &[Vec<usize>; 4]) -> [Energy; 4] {
    std::array::from_fn(|g| energy(pos, &groups[g], 20.0))
}

/// A group whose teacher spread is below this (m) is still in the teacher's motion (the
/// corpus plants its feet): its energy is reported in millimetres, not as a ratio.
pub const STILL_SPREAD: f64 = 0.002;

/// Mean over lines of each group's (spread, speed).
fn energy_means(v: &[[Energy; 4]]) -> [(f64, f64); 4] {
    let mean = |g: usize, f: fn(&Energy) -> f64| v.iter().map(|e| f(&e[g])).sum::<f64>() / v.len().max(1) as f64;
    std::array::from_fn(|g| (mean(g, |e| e.spread), mean(g, |e| e.speed)))
}

/// Mean over lines of generated / mean over lines of teacher, per group and measure.
fn energy_ratios(generated: &[[Energy; 4]], teacher: &[[Energy; 4]]) -> [(f64, f64); 4] {
    let mean = |v: &[[Energy; 4]], g: usize, f: fn(&Energy) -> f64| {
        v.iter().map(|e| f(&e[g])).sum::<f64>() / v.len().max(1) as f64
    };
    std::array::from_fn(|g| {
        (
            mean(generated, g, |e| e.spread) / mean(teacher, g, |e| e.spread),
            mean(generated, g, |e| e.speed) / mean(teacher, g, |e| e.speed),
        )
    })
}

fn read_csv(path: &Path) -> Result<Vec<(PathBuf, String)>, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
    let dir = path.parent().unwrap_or(Path::new("."));
    Ok(text
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(','))
        .map(|(f, p)| (dir.join(f.trim()), p.trim().to_owned()))
        .collect())
}

/// Per-clip style vector: mean and standard deviation of every feature channel.
pub fn style_vector(data: &[f32], dim: usize) -> Vec<f64> {
    let frames = (data.len() / dim).max(1);
    let mut out = Vec::with_capacity(2 * dim);
    for k in 0..dim {
        let v: Vec<f64> = data.chunks(dim).map(|r| f64::from(r[k])).collect();
        let m = v.iter().sum::<f64>() / frames as f64;
        out.push(m);
        out.push((v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / frames as f64).sqrt());
    }
    out
}

/// Style features the persona classifier keeps (the most discriminative ones on the teacher).
pub const CLASSIFIER_FEATURES: usize = 16;

/// Smallest within-persona standard deviation a style feature is credited with, in the
/// feature's own units (each channel has unit variance over the training frames).
const CLASSIFIER_FLOOR: f64 = 0.1;

/// Nearest-centroid persona classifier on style vectors, restricted to the
/// [`CLASSIFIER_FEATURES`] features with the highest Fisher ratio (between-persona over pooled
/// within-persona variance) on its training motion, each scaled by its pooled within-persona
/// standard deviation, floored at `CLASSIFIER_FLOOR`.
///
/// Why the floor and the selection: the synthetic teacher holds some style features exactly
/// constant (a persona's lean does not vary within a clip, so its spread is ~1e-5 σ). Without a
/// floor such a feature dominates every distance and the clip lands on whichever centroid is
/// largest there, whatever its style; most other features do not depend on the persona at all.
#[derive(Debug, Clone)]
pub struct PersonaClassifier {
    centroids: BTreeMap<String, Vec<f64>>,
    /// Kept feature indices.
    features: Vec<usize>,
    /// Scale of each kept feature.
    scale: Vec<f64>,
}

impl PersonaClassifier {
    /// Fits on (style vector, persona) pairs.
    pub fn fit(samples: &[(Vec<f64>, String)]) -> Self {
        let d = samples.first().map_or(0, |s| s.0.len());
        let n = samples.len().max(1) as f64;
        let mut sums: BTreeMap<String, (Vec<f64>, usize)> = BTreeMap::new();
        for (v, p) in samples {
            let e = sums.entry(p.clone()).or_insert_with(|| (vec![0.0; d], 0));
            e.0.iter_mut().zip(v).for_each(|(a, b)| *a += b);
            e.1 += 1;
        }
        let means: BTreeMap<String, Vec<f64>> =
            sums.into_iter().map(|(p, (s, c))| (p, s.iter().map(|x| x / c as f64).collect())).collect();
        let mean: Vec<f64> = (0..d).map(|k| samples.iter().map(|s| s.0[k]).sum::<f64>() / n).collect();
        let within: Vec<f64> =
            (0..d).map(|k| samples.iter().map(|(v, p)| (v[k] - means[p][k]).powi(2)).sum::<f64>() / n).collect();
        let total: Vec<f64> =
            (0..d).map(|k| samples.iter().map(|(v, _)| (v[k] - mean[k]).powi(2)).sum::<f64>() / n).collect();
        let floor = CLASSIFIER_FLOOR * CLASSIFIER_FLOOR;
        let fisher: Vec<f64> = (0..d).map(|k| (total[k] - within[k]).max(0.0) / within[k].max(floor)).collect();
        let mut features: Vec<usize> = (0..d).collect();
        features.sort_by(|&a, &b| fisher[b].total_cmp(&fisher[a]));
        features.truncate(CLASSIFIER_FEATURES);
        let scale = features.iter().map(|&k| within[k].max(floor).sqrt()).collect();
        let centroids = means.into_iter().map(|(p, m)| (p, features.iter().map(|&k| m[k]).collect())).collect();
        Self { centroids, features, scale }
    }

    /// The nearest persona.
    pub fn predict(&self, v: &[f64]) -> String {
        self.centroids
            .iter()
            .map(|(p, c)| {
                (
                    p,
                    self.features
                        .iter()
                        .zip(c)
                        .zip(&self.scale)
                        .map(|((&k, m), s)| ((v[k] - m) / s).powi(2))
                        .sum::<f64>(),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or_else(String::new, |(p, _)| p.clone())
    }
}

pub(crate) fn positions(pipe: &MotionPipeline, data: &[f32]) -> Result<Vec<Vec<Vec3>>, ModelError> {
    let clip = MotionClip::from_features(pipe, data).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let poses = clip.to_poses(Default::default());
    Ok(poses.iter().map(|p| pipe.skeleton.forward_kinematics(p).positions).collect())
}

/// The lines listed in `dir/metadata.csv`, each with its audio and its teacher's features.
pub(crate) fn load_lines(dir: &Path, pipe: &MotionPipeline) -> Result<Vec<Line>, ModelError> {
    let mut lines = Vec::new();
    for (wav, persona) in read_csv(&dir.join("metadata.csv"))? {
        let audio = load_wav(&wav)?;
        let bvh = Bvh::load(&wav.with_extension("bvh")).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        let clip = pipe.transform(&bvh).map_err(|e| ModelError::InvalidInput(e.to_string()))?.remove(0);
        lines.push(Line { wav, persona, audio, teacher: clip.data });
    }
    if lines.is_empty() {
        return Err(ModelError::InvalidInput(format!("{} lists no line", dir.join("metadata.csv").display())));
    }
    Ok(lines)
}

/// What to evaluate: the checkpoint's own samplers, and its distilled student at some step
/// counts.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The checkpoint's samplers (rows `DDIM-N`, `DDPM-1000`).
    pub samplers: Vec<SamplerKind>,
    /// Student step counts (rows `distilled-N`).
    pub distilled: Vec<usize>,
    /// The student (default: [`student_path`] of the checkpoint).
    pub student: Option<PathBuf>,
    /// x̂₀ clamp of every run ([`SamplerOptions::clip_denoised`]); rows whose clamp is not the
    /// plugin's [`DEFAULT_CLIP`] say so.
    pub clip_denoised: Option<f64>,
    /// Classifier-free guidance of the teacher's runs ([`SamplerOptions::guidance`]; `None`:
    /// the checkpoint's own, as the plugin samples); rows with one named say so. Students'
    /// rows run as their config says.
    pub guidance: Option<Guidance>,
    /// Clips generated per held-out line, each from its own noise (at least 1). FGD from one
    /// clip of each of 36 lines moves by a quarter or more with the seed (the demo's DDIM-20:
    /// 0.086 to 0.165 over seeds 0–3, 0.203 ± 0.078 over 4 samples). FGD is scored per
    /// sample (one clip per line, as many as the teacher's: pooling them measured higher,
    /// 0.215, a bias of the unequal sample counts) and averaged; every other metric pools the
    /// clips of all samples.
    pub samples: usize,
}

impl Default for EvalPlan {
    fn default() -> Self {
        Self {
            samplers: Vec::new(),
            distilled: Vec::new(),
            student: None,
            clip_denoised: Some(DEFAULT_CLIP),
            guidance: None,
            samples: 1,
        }
    }
}

/// The post-filter generated clips get before they are scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PostFilter {
    /// The checkpoint's own ([`GestureGenerator::default_smoothing`]), as the plugin, `generate`
    /// and `bake` apply it.
    #[default]
    Checkpoint,
    /// None: the network's raw output.
    Raw,
    /// Savitzky–Golay of (window, order).
    SavGol(usize, usize),
}

impl std::str::FromStr for PostFilter {
    type Err = String;

    /// `checkpoint`, `none`, or `WINDOW,ORDER` (see [`savgol_problem`](persona_gestor_motion::filter::savgol_problem)).
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "checkpoint" => Ok(Self::Checkpoint),
            "none" | "raw" => Ok(Self::Raw),
            other => {
                let parts: Vec<&str> = other.split(',').map(str::trim).collect();
                let [Ok(window), Ok(order)] = parts.iter().map(|p| p.parse::<usize>()).collect::<Vec<_>>()[..] else {
                    return Err(format!("`{other}` is not `checkpoint`, `none` or WINDOW,ORDER (e.g. 11,4)"));
                };
                persona_gestor_motion::filter::savgol_problem(window, order)
                    .map_or(Ok(Self::SavGol(window, order)), Err)
            }
        }
    }
}

/// The flags of `persona-gestor eval` (clap fills it; the help texts are its fields' docs):
/// what to score against what, and the samplers, which [`plan`](Self::plan) turns into an
/// [`EvalPlan`].
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The checkpoint.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Corpus the persona classifier and FGD autoencoder learn from (teacher motion).
    #[arg(long)]
    pub reference: PathBuf,
    /// Folder of held-out lines with `metadata.csv` (`file,persona`) and the teacher's BVH
    /// beside each WAV.
    #[arg(long)]
    pub data: PathBuf,
    /// DDIM step counts to compare.
    #[arg(long, value_delimiter = ',', default_value = "5,10,20,50", value_parser = crate::cli_parse::parse_steps)]
    pub steps: Vec<usize>,
    /// DDIM timestep grids to compare: `strided` (the default, diffusers' trailing: from
    /// t = 999 in strides of 1000/S), `truncated` (from t = 799 in strides of 800/S, the
    /// ε-networks' few-step grid), `linspace` (round(linspace(0, 999, S)), the spec's, whose last step
    /// is at t = 0) and `uniform`; rows of other grids than `strided` say so.
    #[arg(long, value_delimiter = ',', default_value = "strided", value_parser = crate::cli_parse::parse_grid)]
    pub grid: Vec<TimestepGrid>,
    /// Also run 1000-step DDPM.
    #[arg(long)]
    pub ddpm: bool,
    /// DDIM's η for the checkpoint's DDIM rows (0: deterministic; 1: DDPM-like variance).
    #[arg(long, default_value_t = 0.0, value_parser = crate::cli_parse::parse_eta)]
    pub eta: f64,
    /// Clamp of x̂₀ at every step, in standard deviations, or `none` (the plugin's is 6);
    /// rows with another clamp say so.
    #[arg(long, default_value = "6", value_parser = crate::cli_parse::parse_clip)]
    pub clip: Clamp,
    /// Classifier-free guidance weight w (u + w·(c − u), a second pass per step) for the
    /// teacher's rows (default: the checkpoint's own, `guidance` in its config; 1: none);
    /// needs a checkpoint trained with `--drop-condition` (or `--drop-audio`, with
    /// `--guidance-keep-style`). `distilled-N` rows run as the student's config says.
    #[arg(long, value_parser = crate::cli_parse::parse_guidance)]
    pub guidance: Option<f64>,
    /// Diffusion steps `LO,HI` (inclusive) that `--guidance` applies at (default: all);
    /// the others take the conditional pass alone.
    #[arg(long, value_parser = crate::cli_parse::parse_guided_steps, requires = "guidance")]
    pub guidance_steps: Option<(usize, usize)>,
    /// Guide against the network without its audio but with its persona's style token (a
    /// checkpoint trained with `--drop-audio`) instead of without its whole condition.
    #[arg(long, requires = "guidance")]
    pub guidance_keep_style: bool,
    /// Student step counts to add as `distilled-N` rows (e.g. 1,2,4).
    #[arg(long, value_delimiter = ',')]
    pub distilled: Vec<usize>,
    /// The student (default: `<stem>.distilled.safetensors` beside the checkpoint).
    #[arg(long)]
    pub student: Option<PathBuf>,
    /// Where to write the report (`.md`; the plot goes beside it as `.svg`).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Post-filter of the generated features before scoring: `checkpoint` (its own, as the
    /// plugin applies it), `none`, or Savitzky–Golay `WINDOW,ORDER` (e.g. 11,4).
    #[arg(long, default_value = "checkpoint")]
    pub smooth: PostFilter,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Clips per held-out line, each from its own noise: FGD is scored per sample and given
    /// as mean ± sd (from one clip per line it moves by a quarter or more with the seed),
    /// the other metrics pool all clips.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub samples: u64,
}

impl EvalArgs {
    /// The plan these flags ask for: DDIM at every step count on every grid (grid by grid), then
    /// DDPM with `--ddpm`; the students, clamp, guidance and samples as named.
    pub fn plan(&self) -> EvalPlan {
        let mut samplers: Vec<SamplerKind> =
            self.grid.iter().flat_map(|&g| self.steps.iter().map(move |&s| ddim_eta(s, g, self.eta))).collect();
        if self.ddpm {
            samplers.push(SamplerKind::Ddpm);
        }
        EvalPlan {
            samplers,
            distilled: self.distilled.clone(),
            student: self.student.clone(),
            clip_denoised: self.clip.0,
            guidance: self.guidance.map(|weight| Guidance {
                weight,
                steps: self.guidance_steps.unwrap_or((0, usize::MAX)),
                keep_style: self.guidance_keep_style,
            }),
            samples: self.samples as usize,
        }
    }
}

/// Lines of the held-out set drawn as contact sheets (the first of each of this many personas).
pub const SHEET_LINES: usize = 3;

/// Stick figures per sheet row, spread evenly over the line.
const SHEET_COLUMNS: usize = 10;

/// A contact sheet of one held-out line.
#[derive(Debug, Clone)]
pub struct Sheet {
    /// The line's file stem.
    pub name: String,
    /// The SVG.
    pub svg: String,
}

/// Runs the evaluation. `reference` is a corpus (with metadata.csv) of teacher motion that the
/// classifier and the FGD autoencoder are trained on; `heldout` holds the lines to generate.
/// Returns a row per run and [`SHEET_LINES`] contact sheets (teacher and every run).
pub fn evaluate(
    checkpoint: &Path,
    reference: &Path,
    heldout: &Path,
    plan: &EvalPlan,
    filter: PostFilter,
    seed: u64,
    device: &Device,
) -> Result<(Vec<EvalRow>, Vec<Sheet>), ModelError> {
    let model = open_generator(checkpoint, None, device.clone())?;
    let student = if plan.distilled.is_empty() {
        None
    } else {
        let path = plan.student.clone().unwrap_or_else(|| student_path(checkpoint));
        if !path.exists() {
            return Err(ModelError::InvalidInput(format!(
                "`distilled` rows need a student: there is none at {} (make one with `persona-gestor distill`, or name it with --student)",
                path.display()
            )));
        }
        let student = GestureModel::load(&path, None, device.clone())?;
        if student.net().config().motion_channels != model.motion_channels() {
            return Err(ModelError::InvalidInput(format!(
                "{} is not a distilled student of {}",
                path.display(),
                checkpoint.display()
            )));
        }
        Some(student)
    };
    let smooth = match filter {
        PostFilter::Checkpoint => model.default_smoothing(),
        PostFilter::Raw => None,
        PostFilter::SavGol(w, o) => Some((w, o)),
    };
    log::info!("post-filter: {}", filter_label(smooth));
    let clip = plan.clip_denoised;
    // `--guidance` is the teacher's: a student runs as its config says (one that learnt a
    // guided teacher carries no guidance of its own).
    let mut runs: Vec<(String, &dyn GestureGenerator, SamplerKind, Option<Guidance>)> = plan
        .samplers
        .iter()
        .map(|k| (run_label(sampler_label(k), clip, plan.guidance), model.as_ref(), *k, plan.guidance))
        .collect();
    if let Some(s) = &student {
        runs.extend(plan.distilled.iter().map(|&n| {
            (
                run_label(format!("distilled-{n}"), clip, None),
                s as &dyn GestureGenerator,
                ddim(n, s.net().config().few_step_grid),
                None,
            )
        }));
    }
    let pipe = MotionPipeline::load(&checkpoint.with_extension("pipeline.json"))
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let dim = pipe.dim();
    let refs = load_lines(reference, &pipe)?;
    let lines = load_lines(heldout, &pipe)?;
    let classifier = PersonaClassifier::fit(
        &refs.iter().map(|l| (style_vector(&l.teacher, dim), l.persona.clone())).collect::<Vec<_>>(),
    );
    let keep = moving_channels(refs.iter().map(|l| l.teacher.as_slice()), dim);
    if keep.is_empty() {
        return Err(ModelError::InvalidInput(format!(
            "no feature channel moves in the reference {}: FGD has nothing to compare",
            reference.display()
        )));
    }
    if keep.len() < dim {
        let names = pipe.feature_names();
        log::info!(
            "FGD leaves out {} feature channels that do not move in the reference: {:?}",
            dim - keep.len(),
            (0..dim).filter(|c| !keep.contains(c)).map(|c| names[c]).collect::<Vec<_>>()
        );
    }
    let fgd_dim = keep.len();
    let ref_windows: Vec<Vec<f32>> = refs
        .iter()
        .flat_map(|l| {
            windows(
                &select_channels(&l.teacher, dim, &keep).iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
                fgd_dim,
                FGD_WINDOW,
                FGD_WINDOW / 2,
            )
        })
        .map(|w| w.iter().map(|&v| v as f32).collect())
        .collect();
    let (fgd_net, _) =
        FgdEvaluator::train(FgdConfig { epochs: 20, ..FgdConfig::new(FGD_WINDOW, fgd_dim) }, &ref_windows, device)?;
    let teacher_windows: Vec<Vec<f32>> =
        lines.iter().flat_map(|l| to_windows(&select_channels(&l.teacher, dim, &keep), fgd_dim)).collect();
    let teacher_raw = to_f64(&teacher_windows);
    let onsets: Vec<Vec<f64>> =
        lines.iter().map(|l| detect_onsets(l.audio.samples(), 16_000, &OnsetConfig::default())).collect();
    let teacher_pos: Vec<Vec<Vec<Vec3>>> =
        lines.iter().map(|l| positions(&pipe, &l.teacher)).collect::<Result<_, _>>()?;
    let legs = find_legs(&pipe.skeleton);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let ba_teacher = mean(
        &teacher_pos.iter().zip(&onsets).map(|(p, o)| beat_align(o, &motion_beats(p, 20.0), 0.15)).collect::<Vec<_>>(),
    );
    let jerk_teacher = mean(&teacher_pos.iter().map(|p| average_jerk(p, 20.0)).collect::<Vec<_>>());
    let names = pipe.feature_names();
    log::debug!(
        "persona classifier features: {}",
        classifier
            .features
            .iter()
            .map(|&k| format!("{}.{}", names[k / 2], if k % 2 == 0 { "mean" } else { "std" }))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let groups: [Vec<usize>; 4] = JointGroup::ALL.map(|g| g.joints(&pipe.skeleton));
    let wrists: Vec<usize> = ["LeftHand", "RightHand"].iter().filter_map(|n| pipe.skeleton.index(n)).collect();
    let teacher_energy: Vec<[Energy; 4]> = teacher_pos.iter().map(|p| group_energy(p, &groups)).collect();
    // What the post-filter alone leaves of the teacher's own motion: the most the energy
    // columns can show for a network that made the teacher's clips exactly.
    let filter_ceiling = match smooth {
        None => None,
        Some((w, o)) => {
            let filtered: Vec<[Energy; 4]> = lines
                .iter()
                .map(|l| {
                    let mut d = l.teacher.clone();
                    persona_gestor_motion::filter::savgol_smooth(&mut d, dim, w, o);
                    positions(&pipe, &d).map(|p| group_energy(&p, &groups))
                })
                .collect::<Result<_, _>>()?;
            Some(energy_ratios(&filtered, &teacher_energy))
        }
    };
    let teacher_speeds: Vec<f64> = teacher_pos.iter().flat_map(|p| wrist_speeds(p, &wrists, 20.0)).collect();
    let acc_teacher = lines.iter().filter(|l| classifier.predict(&style_vector(&l.teacher, dim)) == l.persona).count()
        as f64
        / lines.len() as f64;
    let mut sheet_lines: Vec<usize> = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        if sheet_lines.len() < SHEET_LINES && !sheet_lines.iter().any(|&j| lines[j].persona == l.persona) {
            sheet_lines.push(i);
        }
    }
    let mut sheet_rows: Vec<Vec<SheetRow>> = sheet_lines
        .iter()
        .map(|&i| vec![SheetRow { label: "teacher".into(), frames: teacher_pos[i].clone() }])
        .collect();
    let mut rows = Vec::new();
    for (label, model, kind, guidance) in &runs {
        let start = std::time::Instant::now();
        let mut gen_windows: Vec<Vec<Vec<f32>>> = vec![Vec::new(); plan.samples.max(1)];
        let (mut ba, mut sk, mut sk_speed, mut jk, mut correct) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), 0usize);
        let (mut gen_energy, mut raw_energy, mut speeds, mut jk_raw) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (k, i, line_seed) in sample_seeds(seed, plan.samples, lines.len()) {
            let l = &lines[i];
            let mut g = model.generate_cancellable(
                &l.audio,
                SamplerOptions { kind: *kind, clip_denoised: clip, guidance: *guidance },
                line_seed,
                &CancelToken::new(),
            )?;
            let raw_pos = positions(&pipe, &g.data)?;
            raw_energy.push(group_energy(&raw_pos, &groups));
            jk_raw.push(average_jerk(&raw_pos, 20.0));
            if let Some((w, o)) = smooth {
                persona_gestor_motion::filter::savgol_smooth(&mut g.data, dim, w, o);
            }
            gen_windows[k].extend(to_windows(&select_channels(&g.data, dim, &keep), fgd_dim));
            let pos = positions(&pipe, &g.data)?;
            if let Some(row) = sheet_lines.iter().position(|&j| j == i).filter(|_| k == 0) {
                sheet_rows[row].push(SheetRow { label: label.clone(), frames: pos.clone() });
            }
            ba.push(beat_align(&onsets[i], &motion_beats(&pos, 20.0), 0.15));
            jk.push(average_jerk(&pos, 20.0));
            gen_energy.push(group_energy(&pos, &groups));
            speeds.extend(wrist_speeds(&pos, &wrists, 20.0));
            if let Some(legs) = &legs {
                let clip =
                    MotionClip::from_features(&pipe, &g.data).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
                let report = skate_report(
                    &pipe.skeleton,
                    &clip.to_poses(Default::default()),
                    legs,
                    20.0,
                    &ContactConfig::default(),
                );
                sk.push(report.ratio);
                sk_speed.push(planted_speed(&report));
            }
            let guess = classifier.predict(&style_vector(&g.data, dim));
            correct += usize::from(guess == l.persona);
            log::info!("{label}: {} generated, classified as {guess}", l.wav.display());
        }
        let seconds = start.elapsed().as_secs_f64();
        let fgd: Vec<f64> = gen_windows.iter().map(|g| fgd_net.fgd(&teacher_windows, g).unwrap_or(f64::NAN)).collect();
        let fgd_raw: Vec<f64> =
            gen_windows.iter().map(|g| frechet_distance(&teacher_raw, &to_f64(g)).unwrap_or(f64::NAN)).collect();
        let (fgd_feature, fgd_feature_sd) = mean_sd(&fgd);
        rows.push(EvalRow {
            sampler: label.clone(),
            fgd_feature,
            fgd_feature_sd,
            fgd_raw: mean_sd(&fgd_raw).0,
            beat_align: mean(&ba),
            beat_align_teacher: ba_teacher,
            skate: mean(&sk),
            skate_speed: mean(&sk_speed),
            jerk: mean(&jk),
            jerk_teacher,
            persona_accuracy: correct as f64 / (lines.len() * plan.samples.max(1)) as f64,
            persona_accuracy_teacher: acc_teacher,
            energy_ratio: energy_ratios(&gen_energy, &teacher_energy),
            energy_ratio_raw: energy_ratios(&raw_energy, &teacher_energy),
            energy_teacher: energy_means(&teacher_energy),
            energy_generated: energy_means(&gen_energy),
            wrist_speed_w1: wasserstein1(&speeds, &teacher_speeds),
            static_fraction: static_fraction(&speeds),
            static_fraction_teacher: static_fraction(&teacher_speeds),
            jerk_raw: mean(&jk_raw),
            post_filter: smooth,
            filter_ceiling,
            seconds,
        });
    }
    let sheets = sheet_lines
        .iter()
        .zip(&sheet_rows)
        .map(|(&i, r)| {
            let name = lines[i]
                .wav
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| format!("line-{i}"));
            let title = format!(
                "{name} ({}): stick figures from the front, wrist paths since the previous column",
                lines[i].persona
            );
            Sheet { svg: contact_sheet(&title, &pipe.skeleton, r, 20.0, SHEET_COLUMNS), name }
        })
        .collect();
    Ok((rows, sheets))
}

/// Mean and (sample) standard deviation; the deviation is 0 for fewer than two values.
pub(crate) fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    let sd = if v.len() < 2 { 0.0 } else { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() };
    (mean, sd)
}

/// The clips of a run: (sample k, line i, seed), sample k of line i seeded `seed + k·lines + i`,
/// so sample 0 is what one sample per line gives and no two clips share noise.
fn sample_seeds(seed: u64, samples: usize, lines: usize) -> Vec<(usize, usize, u64)> {
    (0..samples.max(1))
        .flat_map(|k| (0..lines).map(move |i| (k, i, seed.wrapping_add((k * lines + i) as u64))))
        .collect()
}

/// Mean horizontal speed of the planted feet over the frames with a foot down (m/s): the skate
/// ratio only counts frames above GMD's 0.5 m/s, so slow sliding shows only here.
fn planted_speed(report: &SkateReport) -> f64 {
    let planted: Vec<f64> =
        report.contact.iter().zip(&report.skate_speed).filter(|(c, _)| c[0] || c[1]).map(|(_, &v)| v).collect();
    planted.iter().sum::<f64>() / planted.len().max(1) as f64
}

/// Standard deviation (in the checkpoint's standardised features, 1 over its training data)
/// below which a channel does not move in the reference.
const STILL_CHANNEL: f64 = 1e-3;

/// The feature channels FGD compares: those that move in the reference clips. A checkpoint fit
/// on other data can keep a channel the reference never moves (root velocity, where only its
/// own training takes step); divided by the reference's ~0 spread it swamps the distance (FGD
/// 4e7 measured, against 1.2e3 on the raw windows).
pub(crate) fn moving_channels<'a>(clips: impl Iterator<Item = &'a [f32]>, dim: usize) -> Vec<usize> {
    let (mut n, mut sum, mut sq) = (0usize, vec![0.0f64; dim], vec![0.0f64; dim]);
    for clip in clips {
        for frame in clip.chunks_exact(dim) {
            n += 1;
            for (c, &v) in frame.iter().enumerate() {
                sum[c] += f64::from(v);
                sq[c] += f64::from(v) * f64::from(v);
            }
        }
    }
    let n = n.max(1) as f64;
    (0..dim).filter(|&c| (sq[c] / n - (sum[c] / n).powi(2)).max(0.0).sqrt() > STILL_CHANNEL).collect()
}

/// Frames [T·dim] reduced to the channels `keep`: [T·keep.len()].
pub(crate) fn select_channels(data: &[f32], dim: usize, keep: &[usize]) -> Vec<f32> {
    if keep.len() == dim {
        return data.to_vec();
    }
    data.chunks_exact(dim).flat_map(|f| keep.iter().map(move |&c| f[c])).collect()
}

/// Windows in f64, for the raw-feature Fréchet distance.
fn to_f64(windows: &[Vec<f32>]) -> Vec<Vec<f64>> {
    windows.iter().map(|w| w.iter().map(|&v| f64::from(v)).collect()).collect()
}

pub(crate) fn to_windows(data: &[f32], dim: usize) -> Vec<Vec<f32>> {
    let w = FGD_WINDOW * dim;
    data.chunks(w).filter(|c| c.len() == w).map(<[f32]>::to_vec).collect()
}

/// `DDIM-20` (the default grid, η = 0), `DDIM-20 (linspace)`, `DDIM-20 (η 0.5)`, `DDPM-1000`.
pub fn sampler_label(k: &SamplerKind) -> String {
    match *k {
        SamplerKind::Ddpm => "DDPM-1000".into(),
        SamplerKind::Ddim { steps, grid, eta } => {
            let grid = match grid {
                TimestepGrid::Strided => None,
                TimestepGrid::Trailing => Some("linspace"),
                TimestepGrid::Uniform => Some("uniform"),
                TimestepGrid::Truncated => Some("truncated"),
            };
            let eta = (eta != 0.0).then(|| format!("η {eta}"));
            let notes: Vec<String> = grid.map(String::from).into_iter().chain(eta).collect();
            if notes.is_empty() { format!("DDIM-{steps}") } else { format!("DDIM-{steps} ({})", notes.join(", ")) }
        }
    }
}

/// A run's label with what differs from the plugin's sampling: `DDIM-20 [clip ±1]`,
/// `DDIM-20 [unclipped]`, `DDIM-20 [guidance 2]`, `DDIM-20 [guidance 2 at t 0–600]`,
/// `DDIM-20 [unguided]` (a weight of 1 named, which turns a checkpoint's own guidance off).
/// Guidance that is not named is the checkpoint's own, which the plugin samples with too.
fn run_label(label: String, clip: Option<f64>, guidance: Option<Guidance>) -> String {
    let clip = match clip {
        Some(c) if c == DEFAULT_CLIP => None,
        Some(c) => Some(format!("clip ±{c}")),
        None => Some("unclipped".to_owned()),
    };
    let guidance = guidance.map(|g| {
        if !g.is_active() {
            return "unguided".to_owned();
        }
        let style = if g.keep_style { " keeping style" } else { "" };
        match g.steps {
            (0, usize::MAX) => format!("guidance {}{style}", g.weight),
            (lo, hi) => format!("guidance {}{style} at t {lo}–{hi}", g.weight),
        }
    });
    let notes: Vec<String> = clip.into_iter().chain(guidance).collect();
    if notes.is_empty() { label } else { format!("{label} [{}]", notes.join(", ")) }
}

/// DDIM at `steps` on `grid` (η = 0).
pub fn ddim(steps: usize, grid: TimestepGrid) -> SamplerKind {
    ddim_eta(steps, grid, 0.0)
}

/// DDIM at `steps` on `grid` with stochasticity η (0: deterministic, 1: DDPM-like variance).
pub fn ddim_eta(steps: usize, grid: TimestepGrid, eta: f64) -> SamplerKind {
    SamplerKind::Ddim { steps, eta, grid }
}

/// How a report names a post-filter.
fn filter_label(smooth: Option<(usize, usize)>) -> String {
    smooth.map_or_else(|| "none (raw network output)".into(), |(w, o)| format!("Savitzky–Golay, window {w}, order {o}"))
}

/// A markdown table of the rows, then a second one of motion energy against the teacher,
/// under a line naming the post-filter.
pub fn table(rows: &[EvalRow]) -> String {
    let mut s = rows.first().map_or_else(String::new, |r| format!("Post-filter: {}.\n\n", filter_label(r.post_filter)));
    s += &quality_table(rows);
    s += "\nMotion energy against the teacher (1.00 = the teacher's): spread of positions about the clip mean / mean speed, per joint group, after the post-filter and (raw) before it; wrist-speed distance is Wasserstein-1 between per-frame speeds of the faster wrist; static frames have that wrist below 2 cm/s. A group the teacher holds still (spread under 2 mm: the planted feet) is given in millimetres instead.\n\n";
    if let Some(c) = rows.first().and_then(|r| r.filter_ceiling) {
        let groups: Vec<String> = JointGroup::ALL
            .iter()
            .zip(&c)
            .zip(&rows[0].energy_teacher)
            .filter(|(_, t)| t.0 >= STILL_SPREAD)
            .map(|((g, r), _)| format!("{} {:.2} / {:.2}", g.label(), r.0, r.1))
            .collect();
        s += &format!(
            "The post-filter alone, on the teacher's own clips, leaves spread / speed {}: the most a network can show here.\n\n",
            groups.join(", ")
        );
    }
    s += "| sampler |";
    for g in JointGroup::ALL {
        s += &format!(" {} energy, spread / speed (raw) |", g.label());
    }
    s += " wrist speed W1 m/s | static frames (teacher) | jerk raw m/s³ |\n| --- |";
    s += &" ---: |".repeat(JointGroup::ALL.len() + 3);
    s += "\n";
    for r in rows {
        s += &format!("| {} |", r.sampler);
        for g in 0..JointGroup::ALL.len() {
            let (e, raw, t, abs) =
                (r.energy_ratio[g], r.energy_ratio_raw[g], r.energy_teacher[g], r.energy_generated[g]);
            if t.0 < STILL_SPREAD {
                s += &format!(
                    " {:.1} mm / {:.1} mm/s (teacher {:.1} / {:.1}) |",
                    1e3 * abs.0,
                    1e3 * abs.1,
                    1e3 * t.0,
                    1e3 * t.1
                );
            } else {
                s += &format!(" {:.2} / {:.2} ({:.2} / {:.2}) |", e.0, e.1, raw.0, raw.1);
            }
        }
        s += &format!(
            " {:.3} | {:.0}% ({:.0}%) | {:.1} |\n",
            r.wrist_speed_w1,
            100.0 * r.static_fraction,
            100.0 * r.static_fraction_teacher,
            r.jerk_raw
        );
    }
    s
}

fn quality_table(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| sampler | FGD feature | FGD raw | BeatAlign (teacher) | skate ratio / planted-foot speed m/s | jerk (teacher) m/s³ | persona accuracy (teacher) | seconds |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {:.1} | {:.3} ({:.3}) | {:.3} / {:.3} | {:.1} ({:.1}) | {:.0}% ({:.0}%) | {:.1} |\n",
            r.sampler,
            if r.fgd_feature_sd > 0.0 {
                format!("{:.3} ± {:.3}", r.fgd_feature, r.fgd_feature_sd)
            } else {
                format!("{:.3}", r.fgd_feature)
            },
            r.fgd_raw,
            r.beat_align,
            r.beat_align_teacher,
            r.skate,
            r.skate_speed,
            r.jerk,
            r.jerk_teacher,
            100.0 * r.persona_accuracy,
            100.0 * r.persona_accuracy_teacher,
            r.seconds
        );
    }
    s
}

/// FGD and persona accuracy against sampler steps, as SVG.
pub fn plot(rows: &[EvalRow]) -> String {
    // Steps span 1 to 1000: a log axis keeps the points apart. The student's rows and each
    // other grid's get their own series, so their curves can be read against each other.
    let steps = |r: &EvalRow| {
        let n = r.sampler.split_once('-').map_or("", |(_, rest)| rest.split(' ').next().unwrap_or(""));
        n.parse::<f64>().map_or(f64::NAN, f64::log10)
    };
    let group = |r: &EvalRow| match r.sampler.as_str() {
        s if s.starts_with("distilled") => ", distilled",
        s if s.ends_with("(linspace)") => ", linspace grid",
        s if s.ends_with("(uniform)") => ", uniform grid",
        s if s.ends_with("(truncated)") => ", truncated grid",
        _ => "",
    };
    let mut series = Vec::new();
    for who in ["", ", linspace grid", ", uniform grid", ", truncated grid", ", distilled"] {
        let rows: Vec<&EvalRow> = rows.iter().filter(|r| group(r) == who).collect();
        if rows.is_empty() {
            continue;
        }
        series.push(Series {
            label: format!("FGD (feature){who}"),
            points: rows.iter().map(|r| (steps(r), r.fgd_feature)).collect(),
        });
        series.push(Series {
            label: format!("persona accuracy{who}"),
            points: rows.iter().map(|r| (steps(r), r.persona_accuracy)).collect(),
        });
        series.push(Series {
            label: format!("BeatAlign{who}"),
            points: rows.iter().map(|r| (steps(r), r.beat_align)).collect(),
        });
    }
    line_chart("Quality against sampler steps", "denoising steps (log10)", "value", &series, false)
}

#[cfg(test)]
mod tests {
    use super::{Energy, EvalRow, PersonaClassifier, energy_ratios, plot, table};

    #[test]
    fn post_filters_parse_and_bad_ones_are_refused() {
        use super::PostFilter;
        assert_eq!("checkpoint".parse(), Ok(PostFilter::Checkpoint));
        assert_eq!("none".parse(), Ok(PostFilter::Raw));
        assert_eq!("11, 4".parse(), Ok(PostFilter::SavGol(11, 4)));
        for bad in ["21", "10,4", "5,5", "403,4", "a,b", "11,4,2", ""] {
            assert!(bad.parse::<PostFilter>().is_err(), "{bad:?} refused");
        }
    }

    #[test]
    fn fgd_compares_the_channels_that_move_in_the_reference() {
        // Three channels over three frames: the middle one still (as a root velocity in takes
        // that never step), the last barely moving, the first moving.
        let a = [0.0f32, 0.5, 1.0, 1.0, 0.5, 1.0001, -1.0, 0.5, 1.0];
        let b = [2.0f32, 0.5, 1.0];
        let keep = super::moving_channels([&a[..], &b[..]].into_iter(), 3);
        assert_eq!(keep, vec![0]);
        assert_eq!(super::moving_channels([&a[..]].into_iter(), 3), vec![0], "1e-4 is still");
        assert_eq!(super::select_channels(&a, 3, &[0, 2]), vec![0.0, 1.0, 1.0, 1.0001, -1.0, 1.0]);
        assert_eq!(super::select_channels(&a, 3, &[0, 1, 2]), a.to_vec());
        assert!(super::moving_channels(std::iter::empty(), 2).is_empty(), "no frames: nothing moves");
    }

    #[test]
    fn every_sample_of_every_line_gets_its_own_noise_and_the_first_is_the_single_samples() {
        let one = super::sample_seeds(7, 1, 3);
        assert_eq!(one, vec![(0, 0, 7), (0, 1, 8), (0, 2, 9)]);
        let three = super::sample_seeds(7, 3, 3);
        assert_eq!(three.len(), 9);
        assert_eq!(three[..3], one[..], "sample 0 is the one-sample run");
        let seeds: std::collections::BTreeSet<u64> = three.iter().map(|c| c.2).collect();
        assert_eq!(seeds.len(), 9, "no two clips share a seed");
        assert_eq!(three[4], (1, 1, 11));
        assert_eq!(super::sample_seeds(0, 0, 2).len(), 2, "at least one sample per line");
        let (m, sd) = super::mean_sd(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (sd - 1.0).abs() < 1e-12, "{m} {sd}");
        assert_eq!(super::mean_sd(&[0.4]), (0.4, 0.0));
    }

    #[test]
    fn labels_name_what_differs_from_the_plugin() {
        use super::{DEFAULT_CLIP, Guidance, TimestepGrid, ddim_eta, run_label, sampler_label};
        assert_eq!(sampler_label(&ddim_eta(20, TimestepGrid::Strided, 0.0)), "DDIM-20");
        assert_eq!(sampler_label(&ddim_eta(4, TimestepGrid::Truncated, 0.0)), "DDIM-4 (truncated)");
        assert_eq!(sampler_label(&ddim_eta(20, TimestepGrid::Strided, 0.5)), "DDIM-20 (η 0.5)");
        assert_eq!(sampler_label(&ddim_eta(8, TimestepGrid::Truncated, 1.0)), "DDIM-8 (truncated, η 1)");
        assert_eq!(run_label("DDIM-20".into(), Some(DEFAULT_CLIP), None), "DDIM-20");
        assert_eq!(run_label("DDIM-20".into(), Some(DEFAULT_CLIP), Some(Guidance::new(1.0))), "DDIM-20 [unguided]");
        assert_eq!(
            run_label(
                "DDIM-20".into(),
                Some(DEFAULT_CLIP),
                Some(Guidance { weight: 2.0, steps: (0, 600), keep_style: false })
            ),
            "DDIM-20 [guidance 2 at t 0–600]"
        );
        assert_eq!(
            run_label("DDIM-4".into(), Some(DEFAULT_CLIP), Some(Guidance { keep_style: true, ..Guidance::new(1.5) })),
            "DDIM-4 [guidance 1.5 keeping style]"
        );
        assert_eq!(run_label("DDIM-20".into(), Some(1.0), None), "DDIM-20 [clip ±1]");
        assert_eq!(
            run_label("distilled-4".into(), None, Some(Guidance::new(2.5))),
            "distilled-4 [unclipped, guidance 2.5]"
        );
    }

    #[test]
    fn energy_columns_hold_ratios_to_the_teacher() {
        let e = |spread: f64, speed: f64| [Energy { spread, speed }; 4];
        let ratios = energy_ratios(&[e(0.2, 1.0), e(0.4, 3.0)], &[e(0.1, 1.0), e(0.2, 1.0)]);
        assert!(ratios.iter().all(|&(a, b)| (a - 2.0).abs() < 1e-12 && (b - 2.0).abs() < 1e-12), "{ratios:?}");
        let row = EvalRow {
            sampler: "DDIM-4".into(),
            fgd_feature: 0.1,
            fgd_feature_sd: 0.0,
            fgd_raw: 1.0,
            beat_align: 0.5,
            beat_align_teacher: 0.6,
            skate: 0.0,
            skate_speed: 0.04,
            jerk: 20.0,
            jerk_teacher: 45.0,
            persona_accuracy: 1.0,
            persona_accuracy_teacher: 1.0,
            energy_ratio: [(0.91, 0.87), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0)],
            energy_ratio_raw: [(0.95, 1.21), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0)],
            energy_teacher: [(0.1, 0.2), (0.1, 0.2), (0.1, 0.2), (0.0005, 0.001)],
            energy_generated: [(0.091, 0.174), (0.1, 0.2), (0.1, 0.2), (0.004, 0.012)],
            wrist_speed_w1: 0.012,
            static_fraction: 0.25,
            static_fraction_teacher: 0.2,
            jerk_raw: 150.0,
            post_filter: Some((11, 4)),
            filter_ceiling: Some([(1.0, 0.96), (1.0, 0.86), (0.99, 0.8), (90.0, 20.0)]),
            seconds: 1.0,
        };
        let text = table(std::slice::from_ref(&row));
        assert!(
            text.contains(
                "leaves spread / speed hands 1.00 / 0.96, arms 1.00 / 0.86, spine/head 0.99 / 0.80: the most"
            ),
            "the ceiling, without the still feet: {text}"
        );
        assert!(text.starts_with("Post-filter: Savitzky–Golay, window 11, order 4."), "{text}");
        let header = text.lines().find(|l| l.contains("hands energy")).expect("energy header");
        assert_eq!(header.matches("energy").count(), 4, "{header}");
        assert!(text.contains("| 0.000 / 0.040 |"), "planted-foot speed beside the skate ratio: {text}");
        // Still feet: millimetres, not a ratio over a near-zero teacher.
        assert!(text.contains("| 4.0 mm / 12.0 mm/s (teacher 0.5 / 1.0) |"), "{text}");
        assert!(
            text.contains("| DDIM-4 | 0.91 / 0.87 (0.95 / 1.21) |") && text.contains("| 0.012 | 25% (20%) | 150.0 |"),
            "{text}"
        );

        // The plot: a series per grid and for the student, each point at its step count.
        let at = |sampler: &str| EvalRow { sampler: sampler.into(), ..row.clone() };
        let svg = plot(&[
            at("DDIM-4"),
            at("DDIM-10"),
            at("DDIM-4 (linspace)"),
            at("DDIM-10 (linspace)"),
            at("DDIM-4 (truncated)"),
            at("DDPM-1000"),
            at("distilled-1"),
            at("distilled-4"),
        ]);
        for label in [
            ">FGD (feature)<",
            ">FGD (feature), linspace grid<",
            ">FGD (feature), truncated grid<",
            ">FGD (feature), distilled<",
        ] {
            assert!(svg.contains(label), "{label}");
        }
        let points: Vec<usize> = svg
            .split("points='")
            .skip(1)
            .map(|p| p[..p.find('\'').expect("closed")].split(' ').filter(|s| !s.is_empty()).count())
            .collect();
        assert_eq!(
            points,
            vec![3, 3, 3, 2, 2, 2, 1, 1, 1, 2, 2, 2],
            "strided with DDPM, linspace, truncated, student: no point lost to parsing"
        );
    }

    /// One informative feature among many that the teacher holds (almost) constant: a clip
    /// that misses the constant ones by a hair must still be classified by its style.
    #[test]
    fn classifier_follows_the_discriminative_features() {
        let mut rng = persona_gestor_model::noise::Xoshiro::new(5);
        let personas = ["a", "b", "c"];
        let mut samples = Vec::new();
        for (p, name) in personas.iter().enumerate() {
            for _ in 0..20 {
                let mut v = vec![p as f64 + 0.1 * rng.normal()];
                v.extend((0..40).map(|_| 1e-6 * rng.normal()));
                samples.push((v, (*name).to_owned()));
            }
        }
        let c = PersonaClassifier::fit(&samples);
        for (p, name) in personas.iter().enumerate() {
            let mut v = vec![p as f64 + 0.05];
            v.extend((0..40).map(|i| if i % 2 == 0 { 0.01 } else { -0.01 }));
            assert_eq!(c.predict(&v), *name);
        }
        // The classifier is not a constant: a clip between b and c goes to the nearer one.
        let mut v = vec![1.8];
        v.extend(std::iter::repeat_n(0.0, 40));
        assert_eq!(c.predict(&v), "c");
    }
}
