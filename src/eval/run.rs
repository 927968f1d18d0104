//! The evaluation itself: every run generates the held-out lines and is scored against the
//! teacher's motion.

use persona_gestor_model::steering::Steer;
use std::path::Path;

use burn::tensor::Device;
use persona_gestor_model::fgd::{FgdConfig, FgdEvaluator};
use persona_gestor_model::sampler::{Guidance, SamplerKind};
use persona_gestor_model::{GestureGenerator, GestureModel, ModelError, SamplerOptions, open_generator, student_path};
use persona_gestor_motion::contact::{ContactConfig, SkateReport, find_legs, skate_report};
use persona_gestor_motion::energy::{Energy, JointGroup, energy, static_fraction, wasserstein1, wrist_speeds};
use persona_gestor_motion::metrics::{average_jerk, beat_align, frechet_distance, motion_beats, windows};
use persona_gestor_motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{MotionClip, MotionPipeline};

use super::data::to_f64;
use super::report::{filter_label, run_label};
use super::{
    EvalPlan, FGD_WINDOW, PersonaClassifier, PostFilter, ddim, load_lines, mean_sd, moving_channels, positions,
    sampler_label, select_channels, style_vector, to_windows,
};
use crate::sheet::{SheetRow, contact_sheet};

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
pub(super) fn energy_ratios(generated: &[[Energy; 4]], teacher: &[[Energy; 4]]) -> [(f64, f64); 4] {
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
    let model = open_generator(checkpoint, None, device.clone(), &plan.model)?;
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
        let student = GestureModel::load(&path, None, device.clone())?.with_options(&plan.model);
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
            let steer = match &plan.settle {
                Some(settle) => settle.steer(&pipe, l.audio.samples(), model.frames_for_wave(&l.audio))?,
                None => Steer::default(),
            };
            let mut g = model.generate_steered(
                &l.audio,
                SamplerOptions { kind: *kind, clip_denoised: clip, guidance: *guidance },
                line_seed,
                &steer,
                &mut |_| std::ops::ControlFlow::Continue(()),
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

/// The clips of a run: (sample k, line i, seed), sample k of line i seeded `seed + k·lines + i`,
/// so sample 0 is what one sample per line gives and no two clips share noise.
pub(super) fn sample_seeds(seed: u64, samples: usize, lines: usize) -> Vec<(usize, usize, u64)> {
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
