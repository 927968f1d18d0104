//! Scoring a checkpoint on a real-voice set (`persona-gestor voices eval`): per clip and per
//! group, hand speed while talking and in silence (speech activity from the clean audio), how
//! far the hands settle in a long pause, gesture energy against the seen espeak-ng lines, onset
//! alignment against its chance level, FGD and BeatAlign against the teacher's motion for the
//! same audio, and the persona the motion reads as; with plots and contact sheets.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;
use persona_gestor_model::audio::{MODEL_SAMPLE_RATE, Waveform, load_wav};
use persona_gestor_model::fgd::{FgdConfig, FgdEvaluator};
use persona_gestor_model::sampler::{DEFAULT_CLIP, SamplerKind};
use persona_gestor_model::steering::{SettlePauses, Steer};
use persona_gestor_model::{ModelError, ModelOptions, SamplerOptions, open_generator_with_student};
use persona_gestor_motion::activity::{
    ActivityConfig, Responsiveness, onset_alignment, relative_hand_speeds, responsiveness, speech_activity,
};
use persona_gestor_motion::metrics::motion_beats;
use persona_gestor_motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{MotionPipeline, Skeleton};

use super::{DEGRADED_GROUPS, REAL_GROUPS, SEEN_GROUP, SetClip, read_set};
use crate::eval::{
    FGD_WINDOW, PersonaClassifier, load_lines, moving_channels, num, positions, select_channels, style_vector,
    to_windows,
};
use crate::plot::{Series, line_chart};
use crate::sheet::{SheetRow, contact_sheet};

/// BeatAlign's σ, seconds (3 frames at 20 fps).
const SIGMA: f64 = 0.15;
/// Circular shifts of the onsets behind the chance level.
const SHIFTS: usize = 16;

/// One clip scored under one sampler.
#[derive(Debug, Clone)]
pub struct ClipScore {
    /// The clip.
    pub clip: SetClip,
    /// Seconds of audio.
    pub seconds: f64,
    /// The generated motion's hands against the speech.
    pub generated: Responsiveness,
    /// The teacher's, on the clean audio, as the persona the motion reads as.
    pub teacher: Responsiveness,
    /// BeatAlign of the generated motion on the clean audio's onsets, and its chance level.
    pub onset: (f64, f64),
    /// The same for the teacher's motion.
    pub teacher_onset: (f64, f64),
    /// The persona the generated motion reads as.
    pub persona: String,
    /// Per-frame hand speeds (generated, teacher) and speech activity, for plots.
    trace: (Vec<f64>, Vec<f64>, Vec<bool>),
    /// World positions (generated, teacher), for contact sheets.
    frames: (Vec<Vec<Vec3>>, Vec<Vec<Vec3>>),
    /// FGD windows (generated, teacher).
    windows: (Vec<Vec<f32>>, Vec<Vec<f32>>),
}

/// A group's row.
#[derive(Debug, Clone)]
pub struct GroupRow {
    /// The group.
    pub group: String,
    /// Clips in it.
    pub clips: usize,
    /// Mean over clips of the hand speed while talking / in silence (m/s).
    pub talking: f64,
    /// See `talking`.
    pub silence: f64,
    /// The lowest per-clip talking / silence ratio, and the mean.
    pub ratio_min: f64,
    /// See `ratio_min`.
    pub ratio_mean: f64,
    /// The highest per-clip silence speed (m/s) over clips with a long pause; NaN without.
    pub silence_max: f64,
    /// Mean talking speed over the seen espeak-ng lines' mean talking speed.
    pub energy: f64,
    /// Mean BeatAlign on the onsets, and its mean chance level.
    pub onset: (f64, f64),
    /// FGD against the teacher on the same audio (NaN with too few windows).
    pub fgd: f64,
    /// The teacher's own lowest ratio and highest settled speed on these clips.
    pub teacher_ratio_min: f64,
    /// See `teacher_ratio_min`.
    pub teacher_silence_max: f64,
    /// The teacher's mean BeatAlign and chance.
    pub teacher_onset: (f64, f64),
    /// How often each persona was picked.
    pub personas: BTreeMap<String, usize>,
}

/// The whole evaluation of one sampler.
#[derive(Debug, Clone)]
pub struct VoiceRun {
    /// `DDIM-4`, `2 steps (student)`, …
    pub label: String,
    /// Every clip.
    pub clips: Vec<ClipScore>,
    /// Every group, in report order.
    pub groups: Vec<GroupRow>,
    /// FGD of the seen (espeak-ng) and the unseen clips, pooled.
    pub fgd_seen_unseen: (f64, f64),
    /// Same-speaker pairs of clean clips that read as the same persona, and pairs of
    /// different speakers that read as different ones (shares, NaN without pairs).
    pub style_consistency: (f64, f64),
    /// Degraded clips that read as the persona of their clean version (share).
    pub persona_kept: f64,
}

/// What [`evaluate`] needs.
#[derive(Debug, Clone)]
pub struct VoiceEvalPlan {
    /// DDIM step counts, each a run (a count the checkpoint's student was trained for runs on it).
    pub steps: Vec<usize>,
    /// Noise seed of every clip.
    pub seed: u64,
    /// How the model runs (CPU kernels, step weights, the student).
    pub model: ModelOptions,
    /// Arms steered to rest in the pauses of each clip's own audio, if set.
    pub settle: Option<SettlePauses>,
}

fn mean(v: impl IntoIterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

fn fold_finite(v: impl IntoIterator<Item = f64>, f: fn(f64, f64) -> f64, start: f64) -> f64 {
    let out = v.into_iter().filter(|x| x.is_finite()).fold(start, f);
    if out == start { f64::NAN } else { out }
}

/// The hands and hips of `skeleton`.
fn hands_and_hips(skeleton: &Skeleton) -> Result<(Vec<usize>, usize), ModelError> {
    let hands: Vec<usize> = ["LeftHand", "RightHand"].iter().filter_map(|n| skeleton.index(n)).collect();
    let hips = skeleton.index("Hips").unwrap_or(0);
    if hands.len() != 2 {
        return Err(ModelError::InvalidInput("the motion's skeleton has no LeftHand and RightHand".into()));
    }
    Ok((hands, hips))
}

/// Scores `checkpoint` on the set in `set`, with the persona classifier and the FGD
/// autoencoder fit on the teacher motion of the corpus `reference`.
pub fn evaluate(
    checkpoint: &Path,
    reference: &Path,
    set: &Path,
    plan: &VoiceEvalPlan,
    device: &Device,
) -> Result<Vec<VoiceRun>, ModelError> {
    let clips = read_set(set)?;
    let model = open_generator_with_student(checkpoint, None, device.clone(), &plan.model)?;
    let pipe = MotionPipeline::load(&checkpoint.with_extension("pipeline.json"))
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let dim = pipe.dim();
    let refs = load_lines(reference, &pipe)?;
    let classifier = PersonaClassifier::fit(
        &refs.iter().map(|l| (style_vector(&l.teacher, dim), l.persona.clone())).collect::<Vec<_>>(),
    );
    let keep = moving_channels(refs.iter().map(|l| l.teacher.as_slice()), dim);
    let ref_windows: Vec<Vec<f32>> =
        refs.iter().flat_map(|l| to_windows(&select_channels(&l.teacher, dim, &keep), keep.len())).collect();
    let (fgd_net, _) =
        FgdEvaluator::train(FgdConfig { epochs: 20, ..FgdConfig::new(FGD_WINDOW, keep.len()) }, &ref_windows, device)?;
    let (hands, hips) = hands_and_hips(&pipe.skeleton)?;
    let smoothing = model.default_smoothing();
    let mut runs = Vec::new();
    for &steps in &plan.steps {
        let options = SamplerOptions {
            kind: SamplerKind::Ddim { steps, eta: 0.0, grid: model.grid_for_steps(steps) },
            clip_denoised: Some(DEFAULT_CLIP),
            guidance: None,
        };
        let label = format!("DDIM-{steps}");
        let mut scores = Vec::new();
        for clip in &clips {
            let wave = load_wav(set.join(&clip.file))?;
            let clean = match &clip.clean {
                Some(c) => load_wav(set.join(c))?,
                None => wave.clone(),
            };
            let steer = match &plan.settle {
                Some(settle) => {
                    let frames = model.frames_for_wave(&wave);
                    settle.steer(&pipe, wave.samples(), frames)?
                }
                None => Steer::default(),
            };
            let mut g = model
                .generate_steered(&wave, options, plan.seed, &steer, &mut |_| std::ops::ControlFlow::Continue(()))?;
            if let Some((w, o)) = smoothing {
                persona_gestor_motion::filter::savgol_smooth(&mut g.data, dim, w, o);
            }
            let persona = classifier.predict(&style_vector(&g.data, dim));
            let teacher = teacher_features(&clean, &persona, &pipe)?;
            let frames = g.frames.min(teacher.len() / dim);
            let (generated, tea) = (&g.data[..frames * dim], &teacher[..frames * dim]);
            let (gen_pos, tea_pos) = (positions(&pipe, generated)?, positions(&pipe, tea)?);
            let activity =
                speech_activity(clean.samples(), MODEL_SAMPLE_RATE, 20.0, frames, &ActivityConfig::default());
            let (gv, tv) = (
                relative_hand_speeds(&gen_pos, &hands, hips, 20.0),
                relative_hand_speeds(&tea_pos, &hands, hips, 20.0),
            );
            // Onsets while someone speaks: a recording's noise has onsets too, in its pauses,
            // and neither the teacher nor a listener gestures on them.
            let onsets: Vec<f64> = detect_onsets(clean.samples(), MODEL_SAMPLE_RATE, &OnsetConfig::default())
                .into_iter()
                .filter(|&t| activity.get((t * 20.0) as usize).copied().unwrap_or(false))
                .collect();
            let seconds = wave.seconds();
            let onset = onset_alignment(&onsets, &motion_beats(&gen_pos, 20.0), seconds, SIGMA, SHIFTS);
            let teacher_onset = onset_alignment(&onsets, &motion_beats(&tea_pos, 20.0), seconds, SIGMA, SHIFTS);
            log::info!("{label}: {} ({}) read as {persona}", clip.file.display(), clip.group);
            scores.push(ClipScore {
                clip: clip.clone(),
                seconds,
                generated: responsiveness(&gv, &activity, 20.0),
                teacher: responsiveness(&tv, &activity, 20.0),
                onset,
                teacher_onset,
                persona,
                windows: (
                    to_windows(&select_channels(generated, dim, &keep), keep.len()),
                    to_windows(&select_channels(tea, dim, &keep), keep.len()),
                ),
                trace: (gv, tv, activity),
                frames: (gen_pos, tea_pos),
            });
        }
        runs.push(summarise(label, scores, &fgd_net));
    }
    Ok(runs)
}

/// The teacher's features (20 fps, the checkpoint's scaling) for `wave` as `persona`.
fn teacher_features(wave: &Waveform, persona: &str, pipe: &MotionPipeline) -> Result<Vec<f32>, ModelError> {
    let persona = crate::corpus::persona(persona).or_else(|_| crate::corpus::persona("mira"))?;
    let bvh = crate::corpus::teach_wave(wave, persona, 0);
    let mut clips = pipe.transform(&bvh).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    Ok(clips.remove(0).data)
}

/// FGD of the pooled windows, NaN with fewer than 8 of either.
fn fgd_of(net: &FgdEvaluator, scores: &[&ClipScore]) -> f64 {
    let generated: Vec<Vec<f32>> = scores.iter().flat_map(|s| s.windows.0.clone()).collect();
    let tea: Vec<Vec<f32>> = scores.iter().flat_map(|s| s.windows.1.clone()).collect();
    if generated.len() < 8 || tea.len() < 8 { f64::NAN } else { net.fgd(&tea, &generated).unwrap_or(f64::NAN) }
}

fn summarise(label: String, clips: Vec<ClipScore>, net: &FgdEvaluator) -> VoiceRun {
    let seen_talking = mean(clips.iter().filter(|c| c.clip.group == SEEN_GROUP).map(|c| c.generated.talking));
    let order: Vec<&str> =
        [SEEN_GROUP].into_iter().chain(REAL_GROUPS).chain(["synthetic"]).chain(DEGRADED_GROUPS).collect();
    let mut names: Vec<String> = order.iter().map(|s| (*s).to_owned()).collect();
    for c in &clips {
        if !names.contains(&c.clip.group) {
            names.push(c.clip.group.clone());
        }
    }
    let groups = names
        .into_iter()
        .filter_map(|group| {
            let members: Vec<&ClipScore> = clips.iter().filter(|c| c.clip.group == group).collect();
            if members.is_empty() {
                return None;
            }
            let mut personas = BTreeMap::new();
            for m in &members {
                *personas.entry(m.persona.clone()).or_insert(0) += 1;
            }
            let talking = mean(members.iter().map(|m| m.generated.talking));
            Some(GroupRow {
                clips: members.len(),
                talking,
                silence: mean(members.iter().map(|m| m.generated.silence)),
                ratio_min: fold_finite(members.iter().map(|m| m.generated.ratio()), f64::min, f64::INFINITY),
                ratio_mean: mean(members.iter().map(|m| m.generated.ratio())),
                silence_max: fold_finite(members.iter().map(|m| m.generated.silence), f64::max, f64::NEG_INFINITY),
                energy: talking / seen_talking,
                onset: (mean(members.iter().map(|m| m.onset.0)), mean(members.iter().map(|m| m.onset.1))),
                fgd: fgd_of(net, &members),
                teacher_ratio_min: fold_finite(members.iter().map(|m| m.teacher.ratio()), f64::min, f64::INFINITY),
                teacher_silence_max: fold_finite(
                    members.iter().map(|m| m.teacher.silence),
                    f64::max,
                    f64::NEG_INFINITY,
                ),
                teacher_onset: (
                    mean(members.iter().map(|m| m.teacher_onset.0)),
                    mean(members.iter().map(|m| m.teacher_onset.1)),
                ),
                personas,
                group,
            })
        })
        .collect();
    let seen: Vec<&ClipScore> = clips.iter().filter(|c| c.clip.group == SEEN_GROUP).collect();
    let unseen: Vec<&ClipScore> = clips.iter().filter(|c| c.clip.group != SEEN_GROUP).collect();
    let fgd_seen_unseen = (fgd_of(net, &seen), fgd_of(net, &unseen));
    // Style: clean clips of one speaker (monologues), and across speakers.
    let clean: Vec<&ClipScore> = clips
        .iter()
        .filter(|c| c.clip.clean.is_none() && c.clip.group != "conversation" && c.clip.group != "turns")
        .collect();
    let (mut same, mut same_n, mut diff, mut diff_n) = (0usize, 0usize, 0usize, 0usize);
    for (i, a) in clean.iter().enumerate() {
        for b in &clean[i + 1..] {
            if a.clip.speaker == b.clip.speaker {
                same_n += 1;
                same += usize::from(a.persona == b.persona);
            } else {
                diff_n += 1;
                diff += usize::from(a.persona != b.persona);
            }
        }
    }
    let share = |k: usize, n: usize| if n == 0 { f64::NAN } else { k as f64 / n as f64 };
    let degraded: Vec<&ClipScore> = clips.iter().filter(|c| c.clip.clean.is_some()).collect();
    let kept = degraded
        .iter()
        .filter(|d| clips.iter().any(|c| Some(&c.clip.file) == d.clip.clean.as_ref() && c.persona == d.persona))
        .count();
    VoiceRun {
        label,
        groups,
        fgd_seen_unseen,
        style_consistency: (share(same, same_n), share(diff, diff_n)),
        persona_kept: share(kept, degraded.len()),
        clips,
    }
}

/// One goal of the issue, measured.
#[derive(Debug, Clone)]
pub struct Goal {
    /// What it asks.
    pub what: String,
    /// What was measured.
    pub measured: String,
    /// Whether it is met.
    pub met: bool,
}

/// The goals of a run: the responsiveness bars on real recordings and their degraded copies,
/// settling, energy, onset alignment above chance, unseen FGD within 1.5× of seen.
pub fn goals(run: &VoiceRun) -> Vec<Goal> {
    let clips = |groups: &[&str]| -> Vec<&ClipScore> {
        run.clips.iter().filter(|c| groups.contains(&c.clip.group.as_str())).collect()
    };
    let min_ratio = |v: &[&ClipScore]| fold_finite(v.iter().map(|c| c.generated.ratio()), f64::min, f64::INFINITY);
    let real = clips(&REAL_GROUPS);
    let degraded = clips(&["quiet", "reverberant", "telephone", "noisy"]);
    let settled = fold_finite(run.clips.iter().map(|c| c.generated.silence), f64::max, f64::NEG_INFINITY);
    let worst_settled = run
        .clips
        .iter()
        .filter(|c| c.generated.silence.is_finite())
        .max_by(|a, b| a.generated.silence.total_cmp(&b.generated.silence));
    let seen_talking = mean(clips(&[SEEN_GROUP]).iter().map(|c| c.generated.talking));
    let real_talking = mean(real.iter().map(|c| c.generated.talking));
    let unseen: Vec<&ClipScore> = run.clips.iter().filter(|c| c.clip.group != SEEN_GROUP).collect();
    let (ba, chance) = (mean(unseen.iter().map(|c| c.onset.0)), mean(unseen.iter().map(|c| c.onset.1)));
    let above = unseen.iter().filter(|c| c.onset.0 > c.onset.1).count();
    let (fs, fu) = run.fgd_seen_unseen;
    vec![
        Goal {
            what: "talking / silence ≥ 2 on every real recording".into(),
            measured: format!("lowest {} over {} clips", num(min_ratio(&real), 2), real.len()),
            met: min_ratio(&real) >= 2.0,
        },
        Goal {
            what: "≥ 1.8 on their quiet, reverberant, telephone-band and noisy versions".into(),
            measured: format!("lowest {} over {} clips", num(min_ratio(&degraded), 2), degraded.len()),
            met: min_ratio(&degraded) >= 1.8,
        },
        Goal {
            what: "hands settle in a pause: ≤ 0.06 m/s from 1 s after the speech stops, every voice".into(),
            measured: format!(
                "highest {} m/s ({})",
                num(settled, 3),
                worst_settled.map(|c| c.clip.file.display().to_string()).unwrap_or_default()
            ),
            met: settled <= 0.06,
        },
        Goal {
            what: "gesture energy while talking ≥ 0.7× the espeak lines'".into(),
            measured: format!(
                "{}× ({} against {} m/s)",
                num(real_talking / seen_talking, 2),
                num(real_talking, 3),
                num(seen_talking, 3)
            ),
            met: real_talking / seen_talking >= 0.7,
        },
        Goal {
            what: "onset alignment clearly above its chance level (unseen voices)".into(),
            measured: format!(
                "BeatAlign {} against chance {}; above chance on {above} of {} clips",
                num(ba, 3),
                num(chance, 3),
                unseen.len()
            ),
            met: ba - chance >= 0.05 && above * 4 >= unseen.len() * 3,
        },
        Goal {
            what: "FGD against the teacher on unseen voices within 1.5× of the seen voices'".into(),
            measured: format!("{} against {} ({}×)", num(fu, 3), num(fs, 3), num(fu / fs, 2)),
            met: fu <= 1.5 * fs,
        },
    ]
}

/// The report (Markdown) and its figures (file name, SVG), named after `stem`.
pub fn markdown(runs: &[VoiceRun], stem: &str, header: &str) -> (String, Vec<(String, String)>) {
    let mut md = String::from(header);
    let mut figures = Vec::new();
    for run in runs {
        md += &format!("\n## {}\n\n| goal | measured | met |\n| --- | --- | :---: |\n", run.label);
        for g in goals(run) {
            md += &format!("| {} | {} | {} |\n", g.what, g.measured, if g.met { "yes" } else { "**no**" });
        }
        md += "\nPer group (hand speeds relative to the hips, m/s; talking: outside the pauses over 1 s; \
               silence: those pauses from 1 s after the speech to 0.6 s before it resumes; the ratio is \
               talking / silence per clip; energy: talking speed over the espeak lines'; \
               onsets: BeatAlign on the clean audio's onsets / the same onsets shifted; FGD against the \
               teacher's motion for the same audio; the teacher's columns are its own on these clips):\n\n";
        md += "| group | clips | talking | silence | ratio min / mean | silence max | energy | onsets / chance | FGD | teacher: ratio min, silence max, onsets / chance | personas |\n";
        md += "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |\n";
        for g in &run.groups {
            let personas: Vec<String> = g.personas.iter().map(|(p, n)| format!("{p} {n}")).collect();
            md += &format!(
                "| {} | {} | {} | {} | {} / {} | {} | {} | {} / {} | {} | {}, {}, {} / {} | {} |\n",
                g.group,
                g.clips,
                num(g.talking, 3),
                num(g.silence, 3),
                num(g.ratio_min, 2),
                num(g.ratio_mean, 2),
                num(g.silence_max, 3),
                num(g.energy, 2),
                num(g.onset.0, 3),
                num(g.onset.1, 3),
                num(g.fgd, 3),
                num(g.teacher_ratio_min, 2),
                num(g.teacher_silence_max, 3),
                num(g.teacher_onset.0, 3),
                num(g.teacher_onset.1, 3),
                personas.join(", ")
            );
        }
        md += &format!(
            "\nFGD pooled: seen (espeak-ng) {}, unseen {}. Style: {} of same-speaker pairs of clean clips read as the same persona, {} of different-speaker pairs as different ones; {} of the degraded clips read as their clean version's persona.\n",
            num(run.fgd_seen_unseen.0, 3),
            num(run.fgd_seen_unseen.1, 3),
            pct(run.style_consistency.0),
            pct(run.style_consistency.1),
            pct(run.persona_kept),
        );
        // A plot and a sheet for the first clip of a few telling groups.
        let picks: Vec<&ClipScore> = ["real", "conversation", "long pauses", "telephone", SEEN_GROUP]
            .iter()
            .filter_map(|g| run.clips.iter().find(|c| c.clip.group == *g))
            .collect();
        md += "\nHand speed against the speech (generated, teacher, and speech activity drawn at 0.5 m/s), and contact sheets (teacher, then generated):\n\n";
        for c in picks {
            let name = c.clip.file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let tag = format!("{stem}.{}.{}", run.label.to_lowercase().replace(' ', "-"), name.replace(' ', "_"));
            let (gv, tv, act) = &c.trace;
            let series = |label: &str, v: &[f64]| Series {
                label: label.into(),
                points: v.iter().enumerate().map(|(f, &s)| (f as f64 / 20.0, s)).collect(),
            };
            let speech: Vec<f64> = act.iter().map(|&a| if a { 0.5 } else { 0.0 }).collect();
            let svg = line_chart(
                &format!("{} ({}), {}", c.clip.file.display(), c.clip.group, run.label),
                "seconds",
                "hand speed relative to the hips, m/s",
                &[series("generated", gv), series("teacher", tv), series("speech", &speech)],
                false,
            );
            let plot = format!("{tag}.speed.svg");
            figures.push((plot.clone(), svg));
            let sheet = format!("{tag}.sheet.svg");
            figures.push((
                sheet.clone(),
                contact_sheet(
                    &format!("{} ({}): teacher, then {}", c.clip.file.display(), c.clip.group, run.label),
                    &persona_gestor_motion::Skeleton::canonical_humanoid(true),
                    &[
                        SheetRow { label: "teacher".into(), frames: c.frames.1.clone() },
                        SheetRow { label: run.label.clone(), frames: c.frames.0.clone() },
                    ],
                    20.0,
                    10,
                ),
            ));
            md += &format!("![{} speed]({plot})\n![{} sheet]({sheet})\n\n", c.clip.group, c.clip.group);
        }
        md += "\nEvery clip:\n\n| clip | group | s | talking | silence | ratio | onsets / chance | persona | teacher: talking, silence, ratio |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | --- | --- |\n";
        for c in &run.clips {
            md += &format!(
                "| {} | {} | {:.1} | {} | {} | {} | {} / {} | {} | {}, {}, {} |\n",
                c.clip.file.display(),
                c.clip.group,
                c.seconds,
                num(c.generated.talking, 3),
                num(c.generated.silence, 3),
                num(c.generated.ratio(), 2),
                num(c.onset.0, 3),
                num(c.onset.1, 3),
                c.persona,
                num(c.teacher.talking, 3),
                num(c.teacher.silence, 3),
                num(c.teacher.ratio(), 2),
            );
        }
    }
    (md, figures)
}

fn pct(v: f64) -> String {
    if v.is_finite() { format!("{:.0} %", 100.0 * v) } else { "–".into() }
}
