//! A pipeline rebuilt from the PyMO export format (`tools/export_released.py`) decodes the
//! network's features exactly as the pipeline it describes, whatever order the columns come in;
//! a column outside the layout is named in the error.

mod common;

use persona_gestor_motion::{Bvh, MotionPipeline, PipelineConfig, PymoExport};

fn take() -> Bvh {
    let files: Vec<_> =
        common::bvh_files_in(&common::shared_motion_dir()).into_iter().filter(|p| Bvh::load(p).is_ok()).collect();
    let f = files.first().expect("a shared BVH file");
    Bvh::load(f).expect("parses")
}

/// A pipeline over every other rotating joint, so that the fill pose matters.
fn fitted(bvh: &Bvh) -> MotionPipeline {
    let names: Vec<String> = bvh
        .skeleton
        .joints
        .iter()
        .filter(|j| j.channels.iter().any(|c| c.is_rotation()))
        .map(|j| j.name.clone())
        .step_by(2)
        .collect();
    MotionPipeline::fit(PipelineConfig { joints: Some(names), ..PipelineConfig::default() }, &[bvh]).expect("fit")
}

#[test]
fn rebuilt_pipeline_decodes_like_the_original() {
    let bvh = take();
    let pipe = fitted(&bvh);
    let mut export = pipe.to_pymo();
    // PyMO's column order is its own: reverse it, keeping the scaler aligned.
    export.feature_columns.reverse();
    export.scaler_mean.reverse();
    export.scaler_scale.reverse();
    let root = bvh.skeleton.joints[0].name.clone();
    export.constants.push((format!("{root}_Xposition"), 0.0));
    let json = serde_json::to_string(&export).expect("serialise");
    let back: PymoExport = serde_json::from_str(&json).expect("parse");
    let rebuilt = MotionPipeline::from_pymo(&back).expect("rebuild");
    // `MotionPipeline::load` takes the export file as it takes our own.
    let file = std::env::temp_dir().join(format!("pg-pymo-{}.pipeline.json", std::process::id()));
    std::fs::write(&file, &json).expect("write");
    let loaded = MotionPipeline::load(&file).expect("load the export");
    let _ = std::fs::remove_file(&file);
    assert_eq!(loaded, rebuilt);
    assert_eq!(rebuilt.dim(), pipe.dim());
    assert_eq!(rebuilt.selected, pipe.selected);

    let clip = pipe.transform(&bvh).expect("transform").remove(0);
    let d = pipe.dim();
    let reordered: Vec<f32> =
        clip.data.chunks(d).flat_map(|row| row.iter().rev().copied().collect::<Vec<_>>()).collect();
    let want = pipe.inverse(&clip.data, clip.start).expect("inverse");
    let got = rebuilt.inverse(&reordered, clip.start).expect("inverse of the rebuilt pipeline");
    let tol = 1e-4 * common::units_per_metre(&bvh);
    let (mut worst_pos, mut worst_rot) = (0.0f64, 0.0f64);
    for (a, b) in want.iter().zip(&got) {
        let (wa, wb) = (bvh.skeleton.forward_kinematics(a), bvh.skeleton.forward_kinematics(b));
        for (pa, pb) in wa.positions.iter().zip(&wb.positions) {
            worst_pos = common::nan_max(worst_pos, (0..3).map(|k| (pa[k] - pb[k]).abs()).fold(0.0, common::nan_max));
        }
        for (qa, qb) in a.rotations.iter().zip(&b.rotations) {
            worst_rot = common::nan_max(worst_rot, qa.angle_to(*qb));
        }
    }
    // The fill pose travels as BVH text (6 decimals of a degree), nothing else is rounded.
    assert!(worst_pos <= tol, "positions differ by {worst_pos}");
    assert!(worst_rot <= 1e-5, "rotations differ by {worst_rot} rad");
}

#[test]
fn columns_outside_the_layout_are_named() {
    let bvh = take();
    let pipe = fitted(&bvh);
    let mut bad = pipe.to_pymo();
    bad.feature_columns[1] = "Nowhere_alpha".into();
    let err = MotionPipeline::from_pymo(&bad).expect_err("unknown joint").to_string();
    assert!(err.contains("Nowhere_alpha"), "{err}");

    let mut missing = pipe.to_pymo();
    let dropped = missing.feature_columns.pop().expect("a column");
    missing.scaler_mean.pop();
    missing.scaler_scale.pop();
    let err = MotionPipeline::from_pymo(&missing).expect_err("a layout column is unaccounted for").to_string();
    assert!(err.contains(&dropped) && err.contains("neither a feature nor a constant"), "{err}");

    let mut short = pipe.to_pymo();
    short.scaler_scale.pop();
    assert!(MotionPipeline::from_pymo(&short).is_err(), "scaler length is checked");
    let mut zero = pipe.to_pymo();
    zero.scaler_scale[0] = 0.0;
    assert!(MotionPipeline::from_pymo(&zero).expect_err("zero scale").to_string().contains(&zero.feature_columns[0]));
}
