//! Skating on a real take with injected sliding, and the foot lock that removes it while
//! leaving the upper body untouched.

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
        let mean = |r: &persona_gestor_motion::contact::SkateReport| r.skate_speed.iter().sum::<f64>() / r.skate_speed.len() as f64;
        println!(
            "{name}: contact frames {contact_frames}/{}; skate ratio clean {:.3}, slid {:.3}, locked {:.3}; mean skate speed clean {:.3}, slid {:.3}, locked {:.3} m/s",
            poses.len(), clean.ratio, sliding.ratio, fixed.ratio, mean(&clean), mean(&sliding), mean(&fixed)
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
