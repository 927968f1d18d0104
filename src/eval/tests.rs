use persona_gestor_motion::energy::Energy;

use super::run::energy_ratios;
use super::{EvalRow, PersonaClassifier, plot, table};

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
    let one = super::run::sample_seeds(7, 1, 3);
    assert_eq!(one, vec![(0, 0, 7), (0, 1, 8), (0, 2, 9)]);
    let three = super::run::sample_seeds(7, 3, 3);
    assert_eq!(three.len(), 9);
    assert_eq!(three[..3], one[..], "sample 0 is the one-sample run");
    let seeds: std::collections::BTreeSet<u64> = three.iter().map(|c| c.2).collect();
    assert_eq!(seeds.len(), 9, "no two clips share a seed");
    assert_eq!(three[4], (1, 1, 11));
    assert_eq!(super::run::sample_seeds(0, 0, 2).len(), 2, "at least one sample per line");
    let (m, sd) = super::mean_sd(&[1.0, 2.0, 3.0]);
    assert!((m - 2.0).abs() < 1e-12 && (sd - 1.0).abs() < 1e-12, "{m} {sd}");
    assert_eq!(super::mean_sd(&[0.4]), (0.4, 0.0));
}

#[test]
fn labels_name_what_differs_from_the_plugin() {
    use super::report::run_label;
    use super::{ddim_eta, sampler_label};
    use persona_gestor_model::sampler::{DEFAULT_CLIP, Guidance};
    use persona_gestor_model::schedule::TimestepGrid;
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
        text.contains("leaves spread / speed hands 1.00 / 0.96, arms 1.00 / 0.86, spine/head 0.99 / 0.80: the most"),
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
