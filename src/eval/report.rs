//! The report: markdown tables of the rows, their plot, and the labels that name each run.

use persona_gestor_model::sampler::{DEFAULT_CLIP, Guidance, SamplerKind};
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_motion::energy::JointGroup;

use super::{EvalRow, STILL_SPREAD};
use crate::plot::{Series, line_chart};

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
pub(super) fn run_label(label: String, clip: Option<f64>, guidance: Option<Guidance>) -> String {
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

/// How a report names a post-filter.
pub(super) fn filter_label(smooth: Option<(usize, usize)>) -> String {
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

/// A table cell: `v` with `digits` decimals, or a dash for a value that could not be measured.
pub(crate) fn num(v: f64, digits: usize) -> String {
    if v.is_finite() { format!("{v:.digits$}") } else { "–".into() }
}
