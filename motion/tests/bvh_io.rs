//! BVH parsing of real files, exact write → read, and typed errors on malformed input.

mod common;

use persona_gestor_motion::bvh::BvhLimits;
use persona_gestor_motion::{Bvh, BvhError, BvhErrorKind, Skeleton};

fn real_files() -> Vec<std::path::PathBuf> {
    let mut files = common::bvh_files_in(&common::shared_motion_dir());
    // Debian's assimp-testmodels ships more CMU takes; use them when installed.
    files.extend(common::bvh_files_in(std::path::Path::new("/usr/share/assimp/models/BVH")));
    files
}

#[test]
fn real_files_parse_and_round_trip_exactly() {
    let files = real_files();
    assert!(!files.is_empty(), "no BVH file found");
    for f in &files {
        let bvh = Bvh::load(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(!bvh.frames.is_empty() && bvh.skeleton.len() > 1, "{}", f.display());
        let back = Bvh::parse(&bvh.to_text()).unwrap_or_else(|e| panic!("{} re-read: {e}", f.display()));
        assert_eq!(back.skeleton.joints.len(), bvh.skeleton.joints.len());
        for (a, b) in bvh.skeleton.joints.iter().zip(&back.skeleton.joints) {
            assert_eq!((&a.name, a.parent, &a.channels), (&b.name, b.parent, &b.channels));
            for k in 0..3 {
                assert!((a.offset[k] - b.offset[k]).abs() < 1e-9);
            }
        }
        assert_eq!(back.frames.len(), bvh.frames.len());
        let tol = 0.5 * 10f64.powi(-(bvh.decimals as i32));
        for (ra, rb) in bvh.frames.iter().zip(&back.frames) {
            for (a, b) in ra.iter().zip(rb) {
                assert!((a - b).abs() <= tol * 1e-6 + 1e-12, "{}: {a} vs {b}", f.display());
            }
        }
        assert!((back.frame_time - bvh.frame_time).abs() < 1e-9);
    }
}

#[test]
fn poses_round_trip_through_euler_channels() {
    let f = common::shared_motion_dir().join("cmu_01_01.bvh");
    let bvh = Bvh::load(&f).expect("cmu take");
    let poses: Vec<_> = bvh.poses().into_iter().step_by(97).collect();
    let rebuilt = Bvh::from_poses(bvh.skeleton.clone(), &poses, bvh.frame_time);
    for (i, p) in rebuilt.poses().iter().enumerate() {
        let w0 = bvh.skeleton.forward_kinematics(&poses[i]);
        let w1 = bvh.skeleton.forward_kinematics(p);
        for (a, b) in w0.positions.iter().zip(&w1.positions) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-9, "frame {i}");
            }
        }
    }
}

#[test]
fn canonical_skeleton_writes_valid_bvh() {
    let s = Skeleton::canonical_humanoid(true);
    let rest = vec![s.rest_pose(); 3];
    let bvh = Bvh::from_poses(s.clone(), &rest, 0.05);
    let back = Bvh::parse(&bvh.to_text()).expect("parse");
    assert_eq!(back.skeleton.len(), s.len());
    assert_eq!(back.frames.len(), 3);
}

fn line_of(e: &BvhError) -> usize {
    match e {
        BvhError::Parse { line, .. } => *line,
        _ => 0,
    }
}

const GOOD: &str = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n JOINT Spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.05\n0 1 2 3 4 5 6 7 8\n0 1 2 3 4 5 6 7 8\n";

#[test]
fn malformed_input_is_a_typed_error_with_a_line() {
    assert!(Bvh::parse(GOOD).is_ok());
    type Case = (String, usize, fn(&BvhErrorKind) -> bool);
    let cases: Vec<Case> = vec![
        (
            GOOD.replace("OFFSET 0 1 0\n  CHANNELS", "OFFSET 0 x 0\n  CHANNELS"),
            8,
            |k| matches!(k, BvhErrorKind::BadNumber(t) if t == "x"),
        ),
        (GOOD.replace("0 1 2 3 4 5 6 7 8\n0 1", "0 1 2 3 4 5 6 7\n0 1"), 19, |k| {
            matches!(k, BvhErrorKind::ChannelCount { expected: 9, got: 8 })
        }),
        (GOOD.replace(" JOINT Spine", " JIONT Spine"), 6, |k| matches!(k, BvhErrorKind::UnknownKeyword(_))),
        (GOOD.replace("Zrotation Xrotation Yrotation\n  End", "Zrotation Xrotation Wrotation\n  End"), 9, |k| {
            matches!(k, BvhErrorKind::UnknownChannel(_))
        }),
        (GOOD.replace("Frames: 2", "Frames: 3"), 20, |k| matches!(k, BvhErrorKind::FrameCount { declared: 3, got: 2 })),
        (GOOD[..GOOD.find("MOTION").unwrap_or(0) - 3].to_owned(), 14, |k| matches!(k, BvhErrorKind::UnexpectedEof(_))),
        (GOOD.replace("6 7 8\n0 1 2", "6 7 nan\n0 1 2"), 19, |k| matches!(k, BvhErrorKind::BadNumber(_))),
        (GOOD.replace("Frame Time: 0.05", "Frame Time: -1"), 18, |k| matches!(k, BvhErrorKind::Structure(_))),
    ];
    for (i, (text, line, kind)) in cases.iter().enumerate() {
        let err = Bvh::parse(text).expect_err(&format!("case {i} must fail"));
        let BvhError::Parse { kind: k, .. } = &err else { panic!("case {i}: {err}") };
        assert!(kind(k), "case {i}: {err}");
        assert_eq!(line_of(&err), *line, "case {i}: {err}");
    }
    // Truncation anywhere never panics.
    for cut in (0..GOOD.len()).step_by(7) {
        let _ = Bvh::parse(&GOOD[..cut]);
    }
}

#[test]
fn skeletons_in_any_joint_order_write_consistent_files() {
    use persona_gestor_motion::Quat;
    // Put the legs before the spine: parents still precede children, but not depth-first.
    let c = Skeleton::canonical_humanoid(false);
    let legs: Vec<usize> = (0..c.len())
        .filter(|&i| {
            c.joints[i].name.contains("Leg") || c.joints[i].name.contains("Foot") || c.joints[i].name.contains("Toe")
        })
        .collect();
    let order: Vec<usize> =
        std::iter::once(0).chain(legs.iter().copied()).chain((1..c.len()).filter(|i| !legs.contains(i))).collect();
    let new_index = |old: usize| order.iter().position(|&o| o == old).expect("in order");
    let joints = order
        .iter()
        .map(|&o| {
            let mut j = c.joints[o].clone();
            j.parent = j.parent.map(new_index);
            j
        })
        .collect();
    let s = Skeleton { joints };
    let mut pose = s.rest_pose();
    for (i, q) in pose.rotations.iter_mut().enumerate() {
        *q = Quat::about(i % 3, 0.1 * i as f64);
    }
    let back = Bvh::parse(&Bvh::from_poses(s.clone(), &[pose.clone()], 0.05).to_text()).expect("parse");
    let (w0, w1) = (s.forward_kinematics(&pose), back.skeleton.forward_kinematics(&back.pose(0)));
    for (i, j) in s.joints.iter().enumerate() {
        let k = back.skeleton.index(&j.name).expect("joint kept");
        for a in 0..3 {
            assert!((w0.positions[i][a] - w1.positions[k][a]).abs() < 1e-6, "{}", j.name);
        }
    }
}

/// A chain of `depth` joints, each inside the last, with one frame.
fn chain(depth: usize) -> String {
    let mut t = String::from("HIERARCHY\nROOT J0\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n");
    for i in 1..depth {
        t.push_str(&format!("JOINT J{i}\n{{\nOFFSET 0 1 0\nCHANNELS 0\n"));
    }
    t.push_str(&"}\n".repeat(depth));
    t.push_str("MOTION\nFrames: 1\nFrame Time: 0.05\n0 0 0\n");
    t
}

#[test]
fn limits_refuse_huge_and_deep_files_before_allocating() {
    let limit = |text: &str, limits: &BvhLimits| match Bvh::parse_limited(text, limits) {
        Err(BvhError::Parse { kind: BvhErrorKind::Limit { what, limit, found }, .. }) => (what, limit, found),
        other => panic!("expected a limit error, got {other:?}"),
    };
    // A header declaring 10^15 frames is refused, not allocated.
    assert_eq!(
        limit(&GOOD.replace("Frames: 2", "Frames: 1000000000000000"), &BvhLimits::default()),
        ("frames", 1_000_000, 1_000_000_000_000_000)
    );
    // Nesting 100 000 deep overflowed the stack of a recursive parser; it is a typed error.
    assert_eq!(limit(&chain(100_000), &BvhLimits::default()), ("nesting depth", 256, 257));
    assert_eq!(limit(&chain(40), &BvhLimits { max_joints: 30, ..BvhLimits::default() }), ("joints", 30, 31));
    // Within the limits a deep chain parses, each joint the child of the one before.
    let deep = Bvh::parse(&chain(256)).expect("256 deep is allowed");
    assert_eq!(deep.skeleton.len(), 256);
    assert!(deep.skeleton.joints.iter().enumerate().skip(1).all(|(i, j)| j.parent == Some(i - 1)));
}
