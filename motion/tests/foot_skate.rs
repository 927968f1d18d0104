//! Skating on a real take with injected sliding, and the foot lock that removes it while
//! leaving the upper body untouched.
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

mod common;

use persona_gestor_motion::contact::{ContactConfig, find_legs, foot_lock, skate_report};
use persona_gestor_motion::{Bvh, MotionPipeline, PipelineConfig, Pose};

#[test]
fn injected_sliding_is_measured_and_locked_away() {
    for name in ["assimp_boxing_toes.bvh", "cmu_01_01.bvh"] {
        let bvh = Bvh::load(&common::shared_motion_dir().join(name)).expect("take");
        let pipe = MotionPipeline::fit(PipelineConfig::default(), &[&bvh]).expect("fit");
        let poses = pipe.target_poses(&bvh);
        let upm = common::units_per_metre(&bvh);
        let cfg = ContactConfig { units_per_metre: upm, ..ContactConfig::default() };
        let legs = find_legs(&bvh.skeleton).expect("legs");
        let fps = 20.0;
        let clean = skate_report(&bvh.skeleton, &poses, &legs, fps, &cfg);
        // Slide the whole body back and forth: 6 cm at 1.5 Hz, up to 0.57 m/s.
        let slid: Vec<Pose> = poses
            .iter()
            .enumerate()
            .map(|(t, p)| {
                let mut p = p.clone();
                let dx = 0.06 * upm * (2.0 * std::f64::consts::PI * 1.5 * t as f64 / fps).sin();
                p.translations[0][0] += dx;
                p
            })
            .collect();
        let sliding = skate_report(&bvh.skeleton, &slid, &legs, fps, &cfg);
        let locked = foot_lock(&bvh.skeleton, &slid, &legs, fps, &cfg, 2);
        let fixed = skate_report(&bvh.skeleton, &locked, &legs, fps, &cfg);
        let contact_frames = sliding.contact.iter().filter(|c| c[0] || c[1]).count();
        let mean = |r: &persona_gestor_motion::contact::SkateReport| {
            r.skate_speed.iter().sum::<f64>() / r.skate_speed.len() as f64
        };
        println!(
            "{name}: contact frames {contact_frames}/{}; skate ratio clean {:.3}, slid {:.3}, locked {:.3}; mean skate speed clean {:.3}, slid {:.3}, locked {:.3} m/s",
            poses.len(),
            clean.ratio,
            sliding.ratio,
            fixed.ratio,
            mean(&clean),
            mean(&sliding),
            mean(&fixed)
        );
        assert!(contact_frames > poses.len() / 4, "{name}: too few contacts to test");
        assert!(sliding.ratio > clean.ratio + 0.05, "{name}: injected sliding not measured");
        assert!(fixed.ratio <= clean.ratio + 0.02, "{name}: lock left ratio {}", fixed.ratio);
        assert!(mean(&fixed) < 0.5 * mean(&sliding), "{name}: lock left speed");
        // Nothing but the legs changed.
        let leg_joints: Vec<usize> = legs.iter().flat_map(|l| [l.hip, l.knee, l.ankle]).collect();
        for (a, b) in slid.iter().zip(&locked) {
            assert_eq!(a.translations, b.translations);
            for (j, (qa, qb)) in a.rotations.iter().zip(&b.rotations).enumerate() {
                if !leg_joints.contains(&j) {
                    assert_eq!(qa, qb, "{name}: joint {j} changed");
                }
            }
        }
    }
}

/// What the evaluation's skate column must be able to show: the canonical figure standing in
/// its rest pose scores 0, the same figure gliding over the floor at 1 m/s scores near 1, and
/// gliding for half the clip about half. Below GMD's 0.5 m/s threshold the ratio stays 0 (a
/// 0.3 m/s glide): the mean speed of planted feet is what shows slow sliding.
#[test]
fn a_gliding_figure_skates_and_a_standing_one_does_not() {
    let s = persona_gestor_motion::Skeleton::canonical_humanoid(false);
    let legs = find_legs(&s).expect("legs");
    let (fps, frames) = (20.0, 100);
    let cfg = ContactConfig::default();
    let glide = |speed: f64, moving: usize| -> Vec<Pose> {
        (0..frames)
            .map(|t| {
                let mut p = s.rest_pose();
                p.translations[0][0] += speed * t.min(moving) as f64 / fps;
                p
            })
            .collect()
    };
    let mean = |r: &persona_gestor_motion::contact::SkateReport| {
        r.skate_speed.iter().sum::<f64>() / r.skate_speed.len() as f64
    };
    let still = skate_report(&s, &glide(1.0, 0), &legs, fps, &cfg);
    let gliding = skate_report(&s, &glide(1.0, frames), &legs, fps, &cfg);
    let half = skate_report(&s, &glide(1.0, frames / 2), &legs, fps, &cfg);
    let slow = skate_report(&s, &glide(0.3, frames), &legs, fps, &cfg);
    assert_eq!((still.ratio, mean(&still)), (0.0, 0.0));
    assert!(gliding.ratio > 0.9, "gliding ratio {}", gliding.ratio);
    assert!((half.ratio - 0.5).abs() < 0.1, "half-gliding ratio {}", half.ratio);
    assert_eq!(slow.ratio, 0.0, "under the threshold");
    assert!((mean(&slow) - 0.3).abs() < 0.02, "planted feet glide at {} m/s", mean(&slow));
}
