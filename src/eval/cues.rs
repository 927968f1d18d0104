//! The script-cue evaluation (`persona-gestor cues eval`): every cue of the vocabulary on every
//! held-out line, in both steering modes, against the same line without it. Per cue and mode:
//! how far the constrained joints are from the key pose at the apex, when they reach it, how
//! smooth the ease windows are against the teacher's motion there, and whether the frames the
//! cue does not constrain keep their FGD and BeatAlign.

use std::path::Path;

use burn::tensor::Device;
use persona_gestor_model::fgd::{FgdConfig, FgdEvaluator};
use persona_gestor_model::steering::{Steer, SteerMode};
use persona_gestor_model::{GestureGenerator, ModelError, ModelOptions, SamplerOptions, open_generator_with_student};
use persona_gestor_motion::cue::{Cue, CueKind, cue_spans};
use persona_gestor_motion::metrics::{average_jerk, beat_align, motion_beats};
use persona_gestor_motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{ChannelSpan, MotionPipeline, Quat};

use super::data::{FGD_WINDOW, load_lines, moving_channels, positions, select_channels, to_windows};
use super::options::ddim;
use super::report::num;
use crate::sheet::{SheetRow, contact_sheet};

/// A joint counts as at the key pose within this angle (degrees), for the timing column.
pub const REACHED_DEGREES: f64 = 5.0;

/// What to run.
#[derive(Debug, Clone)]
pub struct CueEvalPlan {
    /// DDIM steps (the plugin's 4 by default).
    pub steps: usize,
    /// Noise seed of every line.
    pub seed: u64,
    /// At most this many held-out lines (the first ones).
    pub lines: usize,
    /// How the model runs.
    pub model: ModelOptions,
}

/// One cue in one steering mode, over the lines.
#[derive(Debug, Clone, PartialEq)]
pub struct CueRow {
    /// The cue.
    pub kind: CueKind,
    /// How the sampler followed it.
    pub mode: SteerMode,
    /// Lines it was placed on.
    pub lines: usize,
    /// Mean angle (degrees) of the constrained joints from the key pose at the apex (the pose
    /// the model's features can express).
    pub apex_degrees: f64,
    /// The same for the line without the cue: how far the speech gestures alone are.
    pub uncued_degrees: f64,
    /// Mean |first frame within [`REACHED_DEGREES`] of the apex pose − the apex|, seconds,
    /// over the lines where it is reached in the ease-in or the hold.
    pub timing_seconds: f64,
    /// Lines where it is reached.
    pub reached: usize,
    /// Mean jerk of every joint through the ease windows over the teacher's there.
    pub jerk_ratio: f64,
    /// The same for the line without the cue.
    pub uncued_jerk_ratio: f64,
    /// FGD against the teacher of the frames outside the cue's window, over the same for the
    /// line without the cue (1: unchanged).
    pub fgd_ratio: f64,
    /// BeatAlign of those frames, over the line without the cue's.
    pub beat_align_ratio: f64,
    /// The FGD ratio of the line without the cue at another seed over the line without the
    /// cue, on the same frames: how much that ratio moves by sampling noise alone.
    pub seed_fgd_ratio: f64,
}

/// The cue of a line of `seconds`: its apex early enough that the frames after its window
/// give FGD windows, never before its own ease-in.
fn placed(kind: CueKind, seconds: f64) -> Option<Cue> {
    let cue = Cue::new(kind, 0.0);
    let apex = cue.ease_seconds() + 0.3;
    let end = apex + cue.hold_seconds() + cue.ease_out_seconds();
    (end + 0.5 < seconds).then(|| Cue::new(kind, apex))
}

/// The local rotations of the constrained joints, as decoded from a row of features.
fn joint_rotations(pipe: &MotionPipeline, row: &[f32], joints: &[usize]) -> Vec<Quat> {
    let (_, rotations) = pipe.decode_row(row);
    joints
        .iter()
        .map(|&j| pipe.selected.iter().position(|&s| s == j).map_or(Quat::IDENTITY, |k| rotations[k - 1]))
        .collect()
}

/// Mean angle in degrees between two sets of joint rotations.
fn mean_degrees(a: &[Quat], b: &[Quat]) -> f64 {
    let n = a.len().max(1) as f64;
    a.iter().zip(b).map(|(x, y)| x.angle_to(*y).to_degrees()).sum::<f64>() / n
}

/// The row at `frame` with the span's targets written over it: the key pose as the model's
/// features can express it.
fn with_targets(data: &[f32], dim: usize, span: &ChannelSpan, frame: usize) -> Vec<f32> {
    let mut row = data[frame * dim..(frame + 1) * dim].to_vec();
    let k = span.channels.len();
    let at = frame - span.start;
    for (&c, &v) in span.channels.iter().zip(&span.values[at * k..(at + 1) * k]) {
        row[c] = v;
    }
    row
}

fn mean(v: &[f64]) -> f64 {
    let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

/// Mean jerk of `pos` over the frame ranges (each long enough for a third difference).
fn jerk_in(pos: &[Vec<Vec3>], ranges: &[std::ops::Range<usize>], fps: f64) -> f64 {
    mean(&ranges.iter().filter(|r| r.len() >= 5).map(|r| average_jerk(&pos[r.clone()], fps)).collect::<Vec<_>>())
}

struct Generated {
    data: Vec<f32>,
    pos: Vec<Vec<Vec3>>,
}

fn generate(
    model: &dyn GestureGenerator,
    pipe: &MotionPipeline,
    wave: &persona_gestor_model::audio::Waveform,
    options: SamplerOptions,
    seed: u64,
    steer: &Steer,
) -> Result<Generated, ModelError> {
    let mut g = model.generate_steered(wave, options, seed, steer, &mut |_| std::ops::ControlFlow::Continue(()))?;
    if let Some((w, o)) = model.default_smoothing() {
        persona_gestor_motion::filter::savgol_smooth(&mut g.data, g.channels, w, o);
    }
    let pos = positions(pipe, &g.data)?;
    Ok(Generated { data: g.data, pos })
}

/// Runs the evaluation; also returns a contact sheet (SVG) of the first line with a point:
/// the teacher, the line without the cue, and with it.
pub fn evaluate_cues(
    checkpoint: &Path,
    reference: &Path,
    heldout: &Path,
    plan: &CueEvalPlan,
    device: &Device,
) -> Result<(Vec<CueRow>, String), ModelError> {
    let model = open_generator_with_student(checkpoint, None, device.clone(), &plan.model)?;
    let pipe = MotionPipeline::load(&checkpoint.with_extension("pipeline.json"))
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let dim = pipe.dim();
    let fps = pipe.config.fps;
    let refs = load_lines(reference, &pipe)?;
    let mut lines = load_lines(heldout, &pipe)?;
    lines.truncate(plan.lines.max(1));
    let keep = moving_channels(refs.iter().map(|l| l.teacher.as_slice()), dim);
    let ref_windows: Vec<Vec<f32>> =
        refs.iter().flat_map(|l| to_windows(&select_channels(&l.teacher, dim, &keep), keep.len())).collect();
    let (fgd, _) =
        FgdEvaluator::train(FgdConfig { epochs: 20, ..FgdConfig::new(FGD_WINDOW, keep.len()) }, &ref_windows, device)?;
    let options = SamplerOptions::new(ddim(plan.steps, model.grid_for_steps(plan.steps)));
    let uncued: Vec<Generated> = lines
        .iter()
        .map(|l| generate(model.as_ref(), &pipe, &l.audio, options, plan.seed, &Steer::default()))
        .collect::<Result<_, _>>()?;
    let reseeded: Vec<Generated> = lines
        .iter()
        .map(|l| generate(model.as_ref(), &pipe, &l.audio, options, plan.seed ^ 0x5EED, &Steer::default()))
        .collect::<Result<_, _>>()?;
    let mut rows = Vec::new();
    let mut sheet = String::new();
    for kind in CueKind::ALL.into_iter().filter(|&k| k != CueKind::Rest) {
        for mode in [SteerMode::Estimate, SteerMode::Replace] {
            let (mut apex_e, mut uncued_e, mut timing, mut jerk, mut jerk_u) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
            // FGD windows and BeatAlign of the frames outside each cue's window: cued, uncued, teacher.
            let (mut win_c, mut win_u, mut win_t, mut win_s) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let (mut ba_c, mut ba_u) = (Vec::new(), Vec::new());
            let mut placed_on = 0;
            for ((l, plain), other) in lines.iter().zip(&uncued).zip(&reseeded) {
                let frames = plain.data.len() / dim;
                let Some(cue) = placed(kind, frames as f64 / fps) else { continue };
                let spans = cue_spans(&pipe, std::slice::from_ref(&cue), frames, None)
                    .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
                let span = spans[0].clone();
                let steer = Steer { spans, mode };
                let cued = generate(model.as_ref(), &pipe, &l.audio, options, plan.seed, &steer)?;
                placed_on += 1;
                let apex_s = cue.seconds(None).map_err(|e| ModelError::InvalidInput(e.to_string()))?;
                let apex = (apex_s * fps).round() as usize;
                let joints: Vec<usize> = cue
                    .key_pose(0.0)
                    .iter()
                    .filter_map(|(n, q)| pipe.skeleton.index(n).filter(|&j| pipe.rotation_channels(j, *q).is_some()))
                    .collect();
                let key_at =
                    |data: &[f32], f: usize| joint_rotations(&pipe, &with_targets(data, dim, &span, f), &joints);
                let got = |data: &[f32], f: usize| joint_rotations(&pipe, &data[f * dim..(f + 1) * dim], &joints);
                apex_e.push(mean_degrees(&got(&cued.data, apex), &key_at(&cued.data, apex)));
                uncued_e.push(mean_degrees(&got(&plain.data, apex), &key_at(&plain.data, apex)));
                let hold_end = ((apex_s + cue.hold_seconds()) * fps).round() as usize;
                let start = span.first_active().unwrap_or(span.start);
                if let Some(f) = (start..=hold_end.min(frames - 1))
                    .find(|&f| mean_degrees(&got(&cued.data, f), &key_at(&cued.data, apex)) <= REACHED_DEGREES)
                {
                    timing.push((f as f64 - apex as f64).abs() / fps);
                }
                let ease = [start..apex + 1, hold_end..span.end().min(frames)];
                let teacher_pos = positions(&pipe, &l.teacher[..frames.min(l.teacher.len() / dim) * dim])?;
                let teacher_jerk = jerk_in(&teacher_pos, &ease, fps);
                jerk.push(jerk_in(&cued.pos, &ease, fps) / teacher_jerk);
                jerk_u.push(jerk_in(&plain.pos, &ease, fps) / teacher_jerk);
                let outside: Vec<usize> = (0..frames).filter(|&f| f < start || f >= span.end()).collect();
                let pick = |data: &[f32]| -> Vec<f32> {
                    outside.iter().flat_map(|&f| select_channels(&data[f * dim..(f + 1) * dim], dim, &keep)).collect()
                };
                win_c.extend(to_windows(&pick(&cued.data), keep.len()));
                win_u.extend(to_windows(&pick(&plain.data), keep.len()));
                win_s.extend(to_windows(&pick(&other.data), keep.len()));
                let teacher_frames = l.teacher.len() / dim;
                if teacher_frames >= frames {
                    win_t.extend(to_windows(&pick(&l.teacher), keep.len()));
                }
                let (lo, hi) = (start as f64 / fps, span.end() as f64 / fps);
                let out_of = |t: &f64| *t < lo || *t >= hi;
                let onsets: Vec<f64> = detect_onsets(l.audio.samples(), 16_000, &OnsetConfig::default())
                    .into_iter()
                    .filter(out_of)
                    .collect();
                let beats = |p: &[Vec<Vec3>]| motion_beats(p, fps).into_iter().filter(out_of).collect::<Vec<_>>();
                ba_c.push(beat_align(&onsets, &beats(&cued.pos), 0.15));
                ba_u.push(beat_align(&onsets, &beats(&plain.pos), 0.15));
                if sheet.is_empty() && kind == CueKind::Point && mode == SteerMode::Estimate {
                    let cut = |p: &[Vec<Vec3>]| p[start..span.end().min(p.len())].to_vec();
                    sheet = contact_sheet(
                        &format!(
                            "point at {apex_s:.1} s on {}: teacher, without the cue, with it",
                            l.wav.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
                        ),
                        &pipe.skeleton,
                        &[
                            SheetRow { label: "teacher".into(), frames: cut(&teacher_pos) },
                            SheetRow { label: "no cue".into(), frames: cut(&plain.pos) },
                            SheetRow { label: "point".into(), frames: cut(&cued.pos) },
                        ],
                        fps,
                        8,
                    );
                }
            }
            let fgd_of = |w: &[Vec<f32>]| {
                if w.len() < 8 || win_t.len() < 8 { Ok(f64::NAN) } else { fgd.fgd(&win_t, w) }
            };
            rows.push(CueRow {
                kind,
                mode,
                lines: placed_on,
                apex_degrees: mean(&apex_e),
                uncued_degrees: mean(&uncued_e),
                timing_seconds: mean(&timing),
                reached: timing.len(),
                jerk_ratio: mean(&jerk),
                uncued_jerk_ratio: mean(&jerk_u),
                fgd_ratio: fgd_of(&win_c)? / fgd_of(&win_u)?,
                beat_align_ratio: mean(&ba_c) / mean(&ba_u),
                seed_fgd_ratio: fgd_of(&win_s)? / fgd_of(&win_u)?,
            });
            log::info!("{} / {mode:?}: {placed_on} lines", kind.name());
        }
    }
    Ok((rows, sheet))
}

/// The report's table.
pub fn cue_table(rows: &[CueRow]) -> String {
    let mut md = String::from(
        "| cue | mode | lines | apex error ° (no cue) | reached ≤ 5° / timing s | jerk in the ease windows ÷ teacher (no cue) | FGD outside the window ÷ no cue (another seed ÷ no cue) | BeatAlign outside ÷ no cue |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        md += &format!(
            "| {} | {} | {} | {} ({}) | {} / {} | {} ({}) | {} ({}) | {} |\n",
            r.kind.name(),
            match r.mode {
                SteerMode::Estimate => "estimate",
                SteerMode::Replace => "replace",
            },
            r.lines,
            num(r.apex_degrees, 1),
            num(r.uncued_degrees, 1),
            r.reached,
            num(r.timing_seconds, 2),
            num(r.jerk_ratio, 2),
            num(r.uncued_jerk_ratio, 2),
            num(r.fgd_ratio, 3),
            num(r.seed_fgd_ratio, 3),
            num(r.beat_align_ratio, 3),
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cues_are_placed_where_their_window_fits() {
        assert!(placed(CueKind::Wave, 2.0).is_none(), "a 2 s line has no room for a wave and frames after it");
        let c = placed(CueKind::Nod, 5.0).expect("a nod fits 5 s");
        assert!((c.seconds(None).unwrap() - 1.1).abs() < 1e-12, "after its 0.8 s ease-in and 0.3 s");
    }

    #[test]
    fn the_table_marks_missing_values() {
        let row = CueRow {
            kind: CueKind::Point,
            mode: SteerMode::Replace,
            lines: 3,
            apex_degrees: 1.26,
            uncued_degrees: 40.0,
            timing_seconds: f64::NAN,
            reached: 0,
            jerk_ratio: 1.1,
            uncued_jerk_ratio: 1.0,
            fgd_ratio: 1.01,
            beat_align_ratio: 0.99,
            seed_fgd_ratio: 1.2,
        };
        let t = cue_table(&[row]);
        assert!(
            t.contains("| point | replace | 3 | 1.3 (40.0) | 0 / – | 1.10 (1.00) | 1.010 (1.200) | 0.990 |"),
            "{t}"
        );
    }
}
