//! Features → inverse → FK reproduces the downsampled take: joint world positions within
//! 1e-4 m and local rotations within 1e-4 rad, on every file of `PERSONA_GESTOR_BVH_FILES`
//! (colon-separated; default: the BVH files in ../shared/assets/motion that parse).
// Tests print what they measured, for the log of a failing run.
#![allow(clippy::print_stdout, clippy::print_stderr)]

mod common;

use persona_gestor_motion::{Bvh, MotionPipeline, PipelineConfig};

fn files() -> Vec<std::path::PathBuf> {
    match std::env::var("PERSONA_GESTOR_BVH_FILES") {
        Ok(list) => list.split(':').filter(|s| !s.is_empty()).map(Into::into).collect(),
        Err(_) => {
            common::bvh_files_in(&common::shared_motion_dir()).into_iter().filter(|p| Bvh::load(p).is_ok()).collect()
        }
    }
}

#[test]
fn features_invert_exactly() {
    let files = files();
    assert!(!files.is_empty(), "no BVH file to test");
    for f in &files {
        let bvh = Bvh::load(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let pipe = MotionPipeline::fit(PipelineConfig::default(), &[&bvh]).expect("fit");
        let clips = pipe.transform(&bvh).expect("transform");
        assert_eq!(clips.len(), 1);
        let clip = &clips[0];
        let target = pipe.target_poses(&bvh);
        assert_eq!(clip.frames, target.len());
        assert!(
            (clip.frames as f64 - bvh.frames.len() as f64 / bvh.fps() * 20.0).abs() <= 1.5,
            "{} frames at 20 fps",
            clip.frames
        );
        let back = pipe.inverse(&clip.data, clip.start).expect("inverse");
        let tol_units = 1e-4 * common::units_per_metre(&bvh);
        let (mut worst_pos, mut worst_rot) = (0.0f64, 0.0f64);
        for (a, b) in target.iter().zip(&back) {
            let wa = bvh.skeleton.forward_kinematics(a);
            let wb = bvh.skeleton.forward_kinematics(b);
            for (pa, pb) in wa.positions.iter().zip(&wb.positions) {
                worst_pos =
                    common::nan_max(worst_pos, (0..3).map(|k| (pa[k] - pb[k]).abs()).fold(0.0, common::nan_max));
            }
            for (qa, qb) in a.rotations.iter().zip(&b.rotations) {
                worst_rot = common::nan_max(worst_rot, qa.angle_to(*qb));
            }
        }
        // Root trajectory integrated from f32 velocity and yaw rate against the recorded path.
        let rec: Vec<_> = target.iter().map(|p| p.root_position()).collect();
        let integ: Vec<_> = back.iter().map(|p| p.root_position()).collect();
        let path_m = persona_gestor_motion::root::ground_path_length(&rec) / common::units_per_metre(&bvh);
        let end_err = rec
            .iter()
            .zip(&integ)
            .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt())
            .fold(0.0, common::nan_max)
            / common::units_per_metre(&bvh);
        println!(
            "{}: root path {path_m:.2} m, worst root drift {end_err:.2e} m = {:.2e} m per metre travelled",
            f.display(),
            end_err / path_m.max(1e-9)
        );
        assert!(end_err <= 1e-4 * path_m.max(1.0), "root drift {end_err} m over {path_m} m");
        println!(
            "{}: {} frames, worst position error {:.3e} m, worst rotation error {:.3e} rad",
            f.display(),
            clip.frames,
            worst_pos / common::units_per_metre(&bvh),
            worst_rot
        );
        assert!(worst_pos <= tol_units, "{}: position error {worst_pos} units (tolerance {tol_units})", f.display());
        assert!(worst_rot <= 1e-4, "{}: rotation error {worst_rot} rad", f.display());
        // The fitted pipeline survives a save/load.
        let path = std::env::temp_dir().join(format!("pg-pipe-{}.json", std::process::id()));
        pipe.save(&path).expect("save");
        assert_eq!(MotionPipeline::load(&path).expect("load"), pipe);
        std::fs::remove_file(&path).ok();
    }
}

#[test]
fn mirrored_copy_is_the_mirror_image() {
    let f = common::shared_motion_dir().join("cmu_01_01.bvh");
    let bvh = Bvh::load(&f).expect("cmu");
    let pipe = MotionPipeline::fit(PipelineConfig { mirror: true, ..PipelineConfig::default() }, &[&bvh]).expect("fit");
    let clips = pipe.transform(&bvh).expect("transform");
    assert_eq!(clips.len(), 2);
    assert!(clips[1].mirrored);
    let start = persona_gestor_motion::root::RootStart {
        xz: [-clips[0].start.xz[0], clips[0].start.xz[1]],
        yaw: -clips[0].start.yaw,
    };
    let orig = pipe.inverse(&clips[0].data, clips[0].start).expect("orig");
    let mirr = pipe.inverse(&clips[1].data, start).expect("mirror");
    let l = bvh.skeleton.index("LeftHand").expect("LeftHand");
    let r = bvh.skeleton.index("RightHand").expect("RightHand");
    for t in (0..orig.len()).step_by(50) {
        let a = bvh.skeleton.forward_kinematics(&orig[t]);
        let b = bvh.skeleton.forward_kinematics(&mirr[t]);
        // The mirrored right hand is where the original left hand is, reflected in x.
        let (pl, pr) = (a.positions[l], b.positions[r]);
        let err = ((pl[0] + pr[0]).abs()).max((pl[1] - pr[1]).abs()).max((pl[2] - pr[2]).abs());
        assert!(err < 0.05 * common::units_per_metre(&bvh), "frame {t}: {pl:?} vs {pr:?}");
    }
}

#[test]
fn any_generated_clip_exports_as_bvh() {
    let f = common::shared_motion_dir().join("cmu_01_01.bvh");
    let bvh = Bvh::load(&f).expect("cmu");
    let pipe = MotionPipeline::fit(PipelineConfig::default(), &[&bvh]).expect("fit");
    // Arbitrary "generated" features: a smooth wander in the scaled space.
    let frames = 60;
    let data: Vec<f32> = (0..frames * pipe.dim())
        .map(|i| (((i % pipe.dim()) as f32 * 0.7 + (i / pipe.dim()) as f32 * 0.05).sin()) * 0.8)
        .collect();
    let poses = pipe.inverse(&data, Default::default()).expect("inverse");
    let out = pipe.to_bvh(&poses);
    let text = out.to_text();
    let back = Bvh::parse(&text).expect("exported BVH parses");
    assert_eq!(back.frames.len(), frames);
    assert!((back.fps() - 20.0).abs() < 1e-6);
    // Its poses are the generated ones (to the 6 printed decimals of degrees).
    for (a, b) in poses.iter().zip(back.poses()) {
        for (qa, qb) in a.rotations.iter().zip(&b.rotations) {
            assert!(qa.angle_to(*qb) < 1e-6);
        }
    }
    assert!(pipe.inverse(&data[..data.len() - 1], Default::default()).is_err(), "ragged features are refused");
}

#[test]
fn non_integer_rates_resample_with_slerp() {
    use persona_gestor_motion::resample::resample_poses;
    use persona_gestor_motion::{Quat, Skeleton};
    // 30 fps → 20 fps (ratio 1.5): a joint turning at a constant rate about a fixed axis is
    // reproduced exactly by slerp, and the root translation by lerp.
    let s = Skeleton::canonical_humanoid(false);
    let arm = s.index("LeftArm").expect("arm");
    let poses: Vec<_> = (0..31)
        .map(|t| {
            let mut p = s.rest_pose();
            p.rotations[arm] = Quat::about(2, 0.05 * t as f64);
            p.translations[0][0] = 0.01 * t as f64;
            p
        })
        .collect();
    let out = resample_poses(&poses, 30.0, 20.0);
    assert_eq!(out.len(), 21);
    for (k, p) in out.iter().enumerate() {
        let src = k as f64 * 1.5;
        assert!(p.rotations[arm].angle_to(Quat::about(2, 0.05 * src)) < 1e-9, "frame {k}");
        assert!((p.translations[0][0] - 0.01 * src).abs() < 1e-12);
    }
    // Integer ratios decimate (120 → 20 keeps every 6th frame, never the last one).
    let many: Vec<_> = (0..13)
        .map(|t| {
            let mut p = s.rest_pose();
            p.translations[0][0] = t as f64;
            p
        })
        .collect();
    let dec = resample_poses(&many, 120.0, 20.0);
    assert_eq!(dec.iter().map(|p| p.translations[0][0]).collect::<Vec<_>>(), vec![0.0, 6.0]);
}

#[test]
fn features_decode_the_same_in_pieces() {
    let f = files().into_iter().next().expect("a BVH file");
    let bvh = Bvh::load(&f).expect("bvh");
    let pipe = MotionPipeline::fit(PipelineConfig::default(), &[&bvh]).expect("fit");
    let clip = pipe.transform(&bvh).expect("transform").remove(0);
    let whole = persona_gestor_motion::MotionClip::from_features(&pipe, &clip.data).expect("decode");
    let d = pipe.dim();
    for cuts in [vec![1usize, 1, 5], vec![2, 40], vec![clip.frames - 1]] {
        let mut decoder = persona_gestor_motion::clip::ClipDecoder::new(&pipe);
        let (mut frames, mut at) = (Vec::new(), 0);
        for &n in cuts.iter().chain(std::iter::repeat(&17)) {
            if at >= clip.frames {
                break;
            }
            let n = n.min(clip.frames - at);
            frames.extend(decoder.push(&clip.data[at * d..(at + n) * d]).expect("piece"));
            at += n;
        }
        frames.extend(decoder.finish());
        assert_eq!(frames, whole.frames, "cuts {cuts:?}");
    }
    // One frame alone still decodes.
    let mut one = persona_gestor_motion::clip::ClipDecoder::new(&pipe);
    assert!(one.push(&clip.data[..d]).expect("row").is_empty());
    assert_eq!(one.finish().map(|f| f.velocity), Some([0.0, 0.0]));
    assert!(one.push(&clip.data[..d - 1]).is_err(), "a partial row is a shape error");
}
