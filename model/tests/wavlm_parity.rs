//! Parity with HF `WavLMModel` on the shared fixtures (max abs diff ≤ 1e-4 on every tensor).

mod common;

use std::path::Path;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::wavlm::{WavLm, relative_bucket};
use persona_gestor_model::weights::read_safetensors;

const TOL: f32 = 1e-4;

fn fixtures() -> std::path::PathBuf {
    common::fixture_dir("PERSONA_GESTOR_WAVLM_FIXTURES", "wavlm")
}

#[test]
fn every_fixture_matches_hf() {
    let dir = fixtures();
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("fixture folder {} unreadable: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("outputs_") && n.ends_with(".safetensors"))
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no outputs_*.safetensors in {}", dir.display());
    let mut checked = 0;
    for file in &files {
        let (tensors, meta) = read_safetensors(file).expect("fixture reads");
        let info: serde_json::Value =
            serde_json::from_str(meta.get("fixture_info").expect("fixture_info metadata")).expect("json");
        let model_dir = info["model_dir"].as_str().expect("model_dir");
        for variant in [model_dir.to_owned(), format!("{model_dir}_weight_g_v")] {
            let mdir = dir.join(&variant);
            if !mdir.exists() {
                continue;
            }
            checked += check_model(&mdir, &tensors, file);
        }
    }
    assert!(checked > 0, "no tensor compared");
}

fn check_model(
    mdir: &Path,
    expected: &std::collections::BTreeMap<String, persona_gestor_model::weights::HostTensor>,
    file: &Path,
) -> usize {
    let device = common::device();
    let model = WavLm::from_hf_dir(mdir, &device).unwrap_or_else(|e| panic!("{}: {e}", mdir.display()));
    let wave = &expected["input_waveform"];
    let input = Tensor::<2>::from_data(TensorData::new(wave.data.clone(), [wave.shape[0], wave.shape[1]]), &device);
    let layers = model.config().num_hidden_layers;
    assert!(model.has_cpu_kernels(), "the CPU device takes the CPU kernels");
    // The CPU kernels' pass and burn's, both against HF.
    let mut n = 0;
    for (path, out) in [
        ("cpu kernels", model.forward(input.clone(), layers).expect("forward")),
        ("burn ops", model.forward_backend(input, layers).expect("forward")),
    ] {
        n += check_output(&out, expected, mdir, file, path);
    }
    // hidden_state(k) must equal the k-th state of the full pass.
    let k = layers / 2 + 1;
    let wave_t = Tensor::<2>::from_data(TensorData::new(wave.data.clone(), [wave.shape[0], wave.shape[1]]), &device);
    let hk = model.hidden_state(wave_t, k).expect("hidden state");
    assert!(common::max_abs_diff(&common::values(&hk), &expected[&format!("hidden_state_{k}")].data) <= TOL);
    n
}

fn check_output(
    out: &persona_gestor_model::wavlm::WavLmOutput,
    expected: &std::collections::BTreeMap<String, persona_gestor_model::weights::HostTensor>,
    mdir: &Path,
    file: &Path,
    path: &str,
) -> usize {
    let mut got: Vec<(String, Vec<f32>)> = vec![
        ("conv_features".into(), common::values(&out.conv_features)),
        ("extract_features".into(), common::values(&out.extract_features)),
        ("projected_features".into(), common::values(&out.projected_features)),
        ("pos_conv_embedding".into(), common::values(&out.pos_conv_embedding)),
        ("position_bias".into(), common::values(&out.position_bias)),
        ("last_hidden_state".into(), common::values(out.last_hidden_state.as_ref().expect("all layers ran"))),
    ];
    for (i, h) in out.hidden_states.iter().enumerate() {
        got.push((format!("hidden_state_{i}"), common::values(h)));
    }
    let mut n = 0;
    for (name, values) in &got {
        let want = expected.get(name).unwrap_or_else(|| panic!("{} lacks {name}", file.display()));
        let diff = common::max_abs_diff(values, &want.data);
        assert!(diff <= TOL, "{} / {} ({path}): {name} differs by {diff:e}", mdir.display(), file.display());
        n += 1;
    }
    n
}

#[test]
fn bucket_table_matches_hf() {
    let (t, _) = read_safetensors(&fixtures().join("relative_position_buckets.safetensors")).expect("bucket fixture");
    let rel = &t["relative_position"].data;
    let bucket = &t["bucket"].data;
    assert!(!rel.is_empty());
    for (r, b) in rel.iter().zip(bucket) {
        assert_eq!(relative_bucket(*r as i64, 320, 800) as f32, *b, "rel {r}");
    }
}

#[test]
fn missing_and_misshaped_tensors_are_named() {
    let dir = fixtures().join("base_style");
    let device = common::device();
    let (mut tensors, _) = read_safetensors(&dir.join("model.safetensors")).expect("weights");
    tensors.remove("encoder.layers.1.attention.q_proj.weight");
    tensors.get_mut("feature_projection.projection.bias").expect("bias").shape = vec![63, 1];
    tensors.insert("extra.thing".into(), persona_gestor_model::weights::HostTensor { shape: vec![1], data: vec![0.0] });
    let config = persona_gestor_model::wavlm::WavLmConfig::from_json_file(&dir.join("config.json")).expect("config");
    let mut loader = persona_gestor_model::weights::WeightLoader::new("test", tensors, &device);
    let _ = WavLm::load(config, &mut loader).expect("builds");
    let err = loader.finish().expect_err("must fail").to_string();
    assert!(err.contains("missing tensor `encoder.layers.1.attention.q_proj.weight`"), "{err}");
    assert!(err.contains("feature_projection.projection.bias` has shape [63, 1]"), "{err}");
    assert!(err.contains("unexpected tensor `extra.thing`"), "{err}");
}
