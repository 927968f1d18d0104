//! What to evaluate: the plan of sampler runs, the post-filter, and the `persona-gestor eval`
//! flags that make them.

use persona_gestor_model::steering::SettlePauses;
use std::path::PathBuf;

use persona_gestor_model::ModelOptions;
use persona_gestor_model::sampler::{DEFAULT_CLIP, Guidance, SamplerKind};
use persona_gestor_model::schedule::TimestepGrid;

use super::Clamp;

/// What to evaluate: the checkpoint's own samplers, and its distilled student at some step
/// counts.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The checkpoint's samplers (rows `DDIM-N`, `DDPM-1000`).
    pub samplers: Vec<SamplerKind>,
    /// Student step counts (rows `distilled-N`).
    pub distilled: Vec<usize>,
    /// The student (default: [`student_path`](persona_gestor_model::student_path) of the
    /// checkpoint).
    pub student: Option<PathBuf>,
    /// x̂₀ clamp of every run
    /// ([`SamplerOptions::clip_denoised`](persona_gestor_model::SamplerOptions::clip_denoised));
    /// rows whose clamp is not the plugin's [`DEFAULT_CLIP`] say so.
    pub clip_denoised: Option<f64>,
    /// Classifier-free guidance of the teacher's runs
    /// ([`SamplerOptions::guidance`](persona_gestor_model::SamplerOptions::guidance); `None`:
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
    /// How the checkpoint and its student run (CPU kernels, step weights; `student` is for
    /// the `distilled` rows, which name it).
    pub model: ModelOptions,
    /// Arms steered to rest in the pauses of each line's audio, if set (as the plugin does
    /// by default).
    pub settle: Option<SettlePauses>,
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
            model: ModelOptions::default(),
            settle: None,
        }
    }
}

/// The post-filter generated clips get before they are scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PostFilter {
    /// The checkpoint's own
    /// ([`GestureGenerator::default_smoothing`](persona_gestor_model::GestureGenerator::default_smoothing)),
    /// as the plugin, `generate` and `bake` apply it.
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
    /// Steer the arms to rest in every pause of a line's audio (pause settling).
    #[arg(long)]
    pub settle_pauses: bool,
}

impl EvalArgs {
    /// The plan these flags ask for: DDIM at every step count on every grid (grid by grid), then
    /// DDPM with `--ddpm`; the students, clamp, guidance and samples as named; the model run as
    /// `model` says.
    pub fn plan(&self, model: ModelOptions) -> EvalPlan {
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
            model,
            settle: self.settle_pauses.then(SettlePauses::default),
        }
    }
}

/// DDIM at `steps` on `grid` (η = 0).
pub fn ddim(steps: usize, grid: TimestepGrid) -> SamplerKind {
    ddim_eta(steps, grid, 0.0)
}

/// DDIM at `steps` on `grid` with stochasticity η (0: deterministic, 1: DDPM-like variance).
pub fn ddim_eta(steps: usize, grid: TimestepGrid, eta: f64) -> SamplerKind {
    SamplerKind::Ddim { steps, eta, grid }
}
