//! Importing the authors' files: a Lightning `.ckpt` (written here in torch's zip + pickle
//! format, the way `torch.save` lays it out) with the ε-network and a WavLM in unilm names;
//! the unilm → HF renaming against the WavLM fixtures; the end-to-end released generation.

mod common;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use burn::tensor::{Tensor, TensorData};
use persona_gestor_model::audio::Waveform;
use persona_gestor_model::released::{ReleasedCheckpoint, ReleasedModel, WAVLM_PREFIX, is_released};
use persona_gestor_model::sampler::SamplerKind;
use persona_gestor_model::schedule::TimestepGrid;
use persona_gestor_model::wavlm::{WavLm, WavLmConfig, config_from_unilm};
use persona_gestor_model::weights::{HostTensor, read_safetensors, read_torch};
use persona_gestor_model::{CancelToken, GestureGenerator, ModelError, SamplerOptions};

// ---- a minimal torch.save writer (pickle protocol 2 inside a stored zip) ----

fn unicode(p: &mut Vec<u8>, s: &str) {
    p.push(b'X');
    p.extend((s.len() as u32).to_le_bytes());
    p.extend(s.as_bytes());
}

fn int(p: &mut Vec<u8>, v: usize) {
    p.push(b'J');
    p.extend((v as i32).to_le_bytes());
}

fn global(p: &mut Vec<u8>, module: &str, name: &str) {
    p.push(b'c');
    p.extend(format!("{module}\n{name}\n").as_bytes());
}

fn tuple(p: &mut Vec<u8>, items: &[usize]) {
    p.push(b'(');
    items.iter().for_each(|&v| int(p, v));
    p.push(b't');
}

fn ordered_dict(p: &mut Vec<u8>) {
    global(p, "collections", "OrderedDict");
    p.extend(b")R");
}

/// Writes `{"state_dict": OrderedDict(tensors), "epoch": 7}` as `torch.save` would; tensors
/// named `*num_batches_tracked` are int64, the rest float32.
fn write_ckpt(path: &Path, tensors: &BTreeMap<String, HostTensor>) {
    write_ckpt_as(path, tensors, zip::CompressionMethod::Stored);
}

/// [`write_ckpt`] with the storages compressed by `method` (`torch.save` never does; a
/// repacking tool might).
fn write_ckpt_as(path: &Path, tensors: &BTreeMap<String, HostTensor>, method: zip::CompressionMethod) {
    let mut p = vec![0x80, 2, b'}', b'('];
    unicode(&mut p, "state_dict");
    ordered_dict(&mut p);
    p.push(b'(');
    let mut storages = Vec::new();
    for (i, (name, t)) in tensors.iter().enumerate() {
        let long = name.ends_with("num_batches_tracked");
        unicode(&mut p, name);
        global(&mut p, "torch._utils", "_rebuild_tensor_v2");
        p.push(b'(');
        // Persistent id: ('storage', storage type, key, location, numel).
        p.push(b'(');
        unicode(&mut p, "storage");
        global(&mut p, "torch", if long { "LongStorage" } else { "FloatStorage" });
        unicode(&mut p, &i.to_string());
        unicode(&mut p, "cpu");
        int(&mut p, t.data.len());
        p.extend(b"tQ");
        int(&mut p, 0);
        tuple(&mut p, &t.shape);
        let strides: Vec<usize> = (0..t.shape.len()).map(|d| t.shape[d + 1..].iter().product()).collect();
        tuple(&mut p, &strides);
        p.push(0x89); // False
        ordered_dict(&mut p);
        p.extend(b"tR");
        let bytes: Vec<u8> = if long {
            t.data.iter().flat_map(|&v| (v as i64).to_le_bytes()).collect()
        } else {
            t.data.iter().flat_map(|v| v.to_le_bytes()).collect()
        };
        storages.push((i.to_string(), bytes));
    }
    p.push(b'u');
    unicode(&mut p, "epoch");
    int(&mut p, 7);
    p.extend(b"u.");
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).expect("create ckpt"));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let data_opts = zip::write::SimpleFileOptions::default().compression_method(method);
    zip.start_file("archive/data.pkl", opts).expect("zip");
    zip.write_all(&p).expect("zip");
    zip.start_file("archive/byteorder", opts).expect("zip");
    zip.write_all(b"little").expect("zip");
    for (key, bytes) in storages {
        zip.start_file(format!("archive/data/{key}"), data_opts).expect("zip");
        zip.write_all(&bytes).expect("zip");
    }
    zip.start_file("archive/version", opts).expect("zip");
    zip.write_all(b"3\n").expect("zip");
    zip.finish().expect("zip");
}

// ---- HF → unilm names, written out independently of the loader's map ----

fn unilm_name(hf: &str, large: bool) -> String {
    let hf = hf.strip_prefix("wavlm.").unwrap_or(hf);
    let rules: [(&str, &str); 14] = [
        ("feature_projection.layer_norm.", "layer_norm."),
        ("feature_projection.projection.", "post_extract_proj."),
        ("encoder.pos_conv_embed.conv.parametrizations.weight.original0", "encoder.pos_conv.0.weight_g"),
        ("encoder.pos_conv_embed.conv.parametrizations.weight.original1", "encoder.pos_conv.0.weight_v"),
        ("encoder.pos_conv_embed.conv.", "encoder.pos_conv.0."),
        (".attention.gru_rel_pos_linear.", ".self_attn.grep_linear."),
        (".attention.gru_rel_pos_const", ".self_attn.grep_a"),
        (".attention.rel_attn_embed.", ".self_attn.relative_attention_bias."),
        (".attention.", ".self_attn."),
        (".feed_forward.intermediate_dense.", ".fc1."),
        (".feed_forward.output_dense.", ".fc2."),
        ("masked_spec_embed", "mask_emb"),
        (".conv.weight", ".0.weight"),
        (".layer_norm.", if large { ".2.1." } else { ".2." }),
    ];
    if let Some(rest) = hf.strip_prefix("encoder.layers.") {
        let (l, tail) = rest.split_once('.').expect("layer index");
        let tail = if let Some(t) = tail.strip_prefix("layer_norm.") {
            format!("self_attn_layer_norm.{t}")
        } else {
            tail.to_owned()
        };
        let mut name = format!("encoder.layers.{l}.{tail}");
        for (from, to) in &rules[5..11] {
            if name.contains(from) {
                name = name.replacen(from, to, 1);
                break;
            }
        }
        return name;
    }
    if hf.starts_with("feature_extractor.") {
        let mut name = hf.to_owned();
        for (from, to) in &rules[12..] {
            name = name.replacen(from, to, 1);
        }
        return name;
    }
    rules[..5]
        .iter()
        .chain(&rules[11..12])
        .find(|(from, _)| hf.starts_with(from))
        .map_or_else(|| hf.to_owned(), |(from, to)| hf.replacen(from, to, 1))
}

fn wavlm_fixture(variant: &str) -> (std::path::PathBuf, BTreeMap<String, HostTensor>) {
    let dir = common::fixture_dir("PERSONA_GESTOR_WAVLM_FIXTURES", "wavlm");
    let (t, _) = read_safetensors(&dir.join(variant).join("model.safetensors")).expect("WavLM fixture weights");
    (dir, t)
}

fn hidden_states(model: &WavLm, wave: &HostTensor, device: &burn::tensor::Device) -> Vec<Vec<f32>> {
    let input = Tensor::<2>::from_data(TensorData::new(wave.data.clone(), [wave.shape[0], wave.shape[1]]), device);
    model
        .forward(input, model.config().num_hidden_layers)
        .expect("forward")
        .hidden_states
        .iter()
        .map(common::values)
        .collect()
}

#[test]
fn unilm_named_wavlm_matches_hf_outputs() {
    let device = common::device();
    for (variant, large) in [("large_style_weight_g_v", true), ("base_style_weight_g_v", false)] {
        let (dir, hf) = wavlm_fixture(variant);
        let unilm: BTreeMap<String, HostTensor> = hf.into_iter().map(|(k, v)| (unilm_name(&k, large), v)).collect();
        let hf_config = WavLmConfig::from_json_file(&dir.join(variant).join("config.json")).expect("config");
        let inferred = config_from_unilm(&unilm).expect("geometry from shapes");
        assert_eq!(inferred, hf_config, "{variant}: inferred geometry");
        let model = WavLm::from_unilm(variant, unilm, &device).expect("every unilm tensor maps");
        let prefix = if large { "large" } else { "base" };
        let (expected, _) =
            read_safetensors(&dir.join(format!("outputs_{prefix}_style_speech_1s.safetensors"))).expect("outputs");
        for (i, got) in hidden_states(&model, &expected["input_waveform"], &device).iter().enumerate() {
            let d = common::max_abs_diff(got, &expected[&format!("hidden_state_{i}")].data);
            assert!(d <= 1e-4, "{variant}: hidden state {i} off by {d:e}");
        }
    }
}

#[test]
fn unknown_unilm_tensors_are_named() {
    let (_, hf) = wavlm_fixture("large_style_weight_g_v");
    let mut unilm: BTreeMap<String, HostTensor> = hf.into_iter().map(|(k, v)| (unilm_name(&k, true), v)).collect();
    unilm.insert("final_proj.weight".into(), HostTensor { shape: vec![2, 2], data: vec![0.0; 4] });
    unilm.remove("encoder.layers.1.fc2.bias");
    let err = WavLm::from_unilm("test", unilm, &common::device()).expect_err("must fail").to_string();
    assert!(err.contains("final_proj.weight"), "{err}");
    assert!(err.contains("missing tensor `encoder.layers.1.feed_forward.output_dense.bias`"), "{err}");
}

#[test]
fn lightning_ckpt_loads_network_and_wavlm() {
    let device = common::device();
    let released = common::fixture_dir("PERSONA_GESTOR_RELEASED_FIXTURES", "released");
    let (mut tensors, _) = read_safetensors(&released.join("weights.safetensors")).expect("released weights");
    let (_, hf) = wavlm_fixture("large_style_weight_g_v");
    tensors.extend(hf.into_iter().map(|(k, v)| (format!("{WAVLM_PREFIX}{}", unilm_name(&k, true)), v)));
    let dir = std::env::temp_dir().join(format!("pg-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let path = dir.join("authors.ckpt");
    write_ckpt(&path, &tensors);

    // The reader gives back every tensor bit for bit (num_batches_tracked through int64).
    let back = read_torch(&path).expect("torch zip reads");
    assert_eq!(back.len(), tensors.len());
    for (k, v) in &tensors {
        assert_eq!(&back[k], v, "{k}");
    }
    assert!(is_released(&path), "a .ckpt is the authors'");
    assert!(is_released(&released.join("weights.safetensors")), "their key names in safetensors");

    let ckpt = ReleasedCheckpoint::open(&path, &device).expect("ckpt loads");
    let wavlm = ckpt.wavlm.as_ref().expect("WavLM inside the checkpoint");
    assert_eq!(wavlm.config().hidden_size, 64);
    // ε̂ as in the parity fixture. Without torch's frequency vector (a non-persistent buffer, so
    // never in a real checkpoint) the step table may differ by an ulp: 1e-4 relative.
    let (inputs, _) = read_safetensors(&released.join("inputs.safetensors")).expect("inputs");
    let (outputs, _) = read_safetensors(&released.join("outputs.safetensors")).expect("outputs");
    let t3 = |h: &HostTensor| {
        Tensor::<3>::from_data(TensorData::new(h.data.clone(), [h.shape[0], h.shape[1], h.shape[2]]), &device)
    };
    let steps: Vec<usize> = inputs["n"].data.iter().map(|&v| v as usize).collect();
    let (eps, _) = ckpt.net.forward_traced(t3(&inputs["x_t"]), t3(&inputs["z_a"]), &steps).expect("forward");
    let want = &outputs["eps_hat"].data;
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let d = common::max_abs_diff(&common::values(&eps), want) / scale;
    assert!(d <= 1e-4, "eps_hat from the .ckpt off by {d:e} relative");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_checkpoint_declaring_more_than_it_can_hold_is_refused_before_reading() {
    let dir = std::env::temp_dir().join(format!("pg-ckpt-bomb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    // 2 M zeros (8 MiB as f32) deflate to a few KiB: what a decompression bomb looks like.
    let bomb = BTreeMap::from([("w".to_owned(), HostTensor { shape: vec![2048, 1024], data: vec![0.0; 2048 * 1024] })]);
    let path = dir.join("bomb.ckpt");
    write_ckpt_as(&path, &bomb, zip::CompressionMethod::Deflated);
    let file_len = std::fs::metadata(&path).expect("written").len();
    assert!(file_len < 200_000, "the bomb is small ({file_len} bytes)");
    match read_torch(&path) {
        Err(ModelError::WeightsTooLarge { declared, limit, .. }) => {
            assert_eq!(declared, 8 << 20);
            assert_eq!(limit, 4 * file_len + (1 << 20));
        }
        other => panic!("expected WeightsTooLarge, got {other:?}"),
    }
    // Real-looking weights deflated (they barely compress) still read, bit for bit.
    let mut state = 1u32;
    let noise: Vec<f32> = (0..200_000)
        .map(|_| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        })
        .collect();
    let real = BTreeMap::from([("w".to_owned(), HostTensor { shape: vec![400, 500], data: noise })]);
    let path = dir.join("deflated.ckpt");
    write_ckpt_as(&path, &real, zip::CompressionMethod::Deflated);
    assert_eq!(read_torch(&path).expect("deflated real weights read"), real);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A WavLM of the released width (24) with the 12 layers the released model reads; zero
/// weights are enough to exercise windowing, batching and the sampler.
fn tiny_wavlm(device: &burn::tensor::Device) -> WavLm {
    let config = WavLmConfig {
        hidden_size: 24,
        num_hidden_layers: 12,
        num_attention_heads: 4,
        intermediate_size: 48,
        conv_dim: vec![8; 7],
        num_conv_pos_embedding_groups: 4,
        ..WavLmConfig::large()
    };
    WavLm::zeros(config, device).expect("tiny WavLM")
}

#[test]
fn released_model_generates_whole_lines_in_windows() {
    let device = common::device();
    let released = common::fixture_dir("PERSONA_GESTOR_RELEASED_FIXTURES", "released");
    let open = || ReleasedCheckpoint::open(&released.join("weights.safetensors"), &device).expect("checkpoint");
    let model = ReleasedModel::new(open(), tiny_wavlm(&device), None, device.clone()).expect("model");
    assert_eq!(model.motion_channels(), 9);
    let opts = SamplerOptions::new(SamplerKind::Ddim { steps: 3, eta: 0.0, grid: TimestepGrid::Trailing });
    // 25 s → two windows, cut to 500 frames.
    let samples: Vec<f32> = (0..400_000).map(|i| (i as f32 * 0.01).sin() * 0.1).collect();
    let wave = Waveform::from_samples_16k(samples).expect("wave");
    let mut steps_seen = 0;
    let a = model
        .generate_with(&wave, opts, 3, &mut |_| {
            steps_seen += 1;
            std::ops::ControlFlow::Continue(())
        })
        .expect("generate");
    assert_eq!((a.frames, a.channels, a.fps), (500, 9, 20.0));
    assert_eq!(a.data.len(), 500 * 9);
    // Window by window: three steps each.
    assert_eq!(steps_seen, 6);
    assert!(a.data.iter().all(|v| v.is_finite()));
    let b = model.generate_cancellable(&wave, opts, 3, &CancelToken::new()).expect("again");
    assert_eq!(a.data, b.data, "same seed, same clip");
    let c = model.generate_cancellable(&wave, opts, 4, &CancelToken::new()).expect("other seed");
    assert_ne!(a.data, c.data, "the seed matters");
    // The second window has its own noise stream, so it is not a copy of the first.
    assert_ne!(a.data[..100 * 9], a.data[400 * 9..], "windows differ");
    // A 1 s line is padded to one window and cut to 20 frames.
    let short = Waveform::from_samples_16k(vec![0.05; 16_000]).expect("wave");
    assert_eq!(model.generate_cancellable(&short, opts, 0, &CancelToken::new()).expect("short").frames, 20);
    let cancel = CancelToken::new();
    cancel.cancel();
    assert!(matches!(model.generate_cancellable(&wave, opts, 0, &cancel), Err(ModelError::Cancelled)));
    // These networks never saw a line without its audio: guidance is refused, a weight of 1
    // (no guidance) is not.
    let guided = SamplerOptions { guidance: Some(persona_gestor_model::sampler::Guidance::new(2.0)), ..opts };
    assert!(matches!(
        model.generate_cancellable(&short, guided, 0, &CancelToken::new()),
        Err(ModelError::InvalidInput(_))
    ));
    let unit = SamplerOptions { guidance: Some(persona_gestor_model::sampler::Guidance::new(1.0)), ..opts };
    assert_eq!(model.generate_cancellable(&short, unit, 0, &CancelToken::new()).expect("w = 1").frames, 20);
    // A WavLM of the wrong width is refused.
    let wide = WavLm::zeros(
        WavLmConfig { hidden_size: 32, num_conv_pos_embedding_groups: 4, conv_dim: vec![8; 7], ..WavLmConfig::large() },
        &device,
    )
    .expect("wavlm");
    assert!(ReleasedModel::new(open(), wide, None, device.clone()).is_err());
}

#[test]
fn a_released_line_streams_window_by_window_with_the_bits_of_the_whole_line() {
    let device = common::device();
    let released = common::fixture_dir("PERSONA_GESTOR_RELEASED_FIXTURES", "released");
    let ckpt = ReleasedCheckpoint::open(&released.join("weights.safetensors"), &device).expect("checkpoint");
    let model = ReleasedModel::new(ckpt, tiny_wavlm(&device), None, device.clone()).expect("model");
    let opts = SamplerOptions::new(SamplerKind::Ddim { steps: 3, eta: 0.5, grid: TimestepGrid::Trailing });
    // 45 s: three windows, the last one padded, 900 frames.
    let samples: Vec<f32> = (0..720_000).map(|i| (i as f32 * 0.013).sin() * 0.2).collect();
    let wave = Waveform::from_samples_16k(samples).expect("wave");
    let whole = model.generate_cancellable(&wave, opts, 9, &CancelToken::new()).expect("whole");
    assert_eq!(whole.frames, 900);
    for chunks in [vec![900], vec![10, 390, 1, 499], vec![64; 15], vec![401, 399, 100]] {
        let mut stream = model.stream(&wave, opts, 9).expect("stream");
        let (mut data, mut steps) = (Vec::new(), Vec::new());
        for &n in &chunks {
            let mut seen = 0;
            let part = stream
                .next_chunk(n, &mut |_| {
                    seen += 1;
                    std::ops::ControlFlow::Continue(())
                })
                .expect("chunk");
            data.extend(part.data);
            steps.push(seen);
        }
        assert_eq!(stream.emitted(), 900);
        assert!(data.iter().zip(&whole.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{chunks:?} differs");
        assert_eq!(data.len(), whole.data.len());
        // A chunk generates only the windows it reaches: the first of 10 frames runs window
        // 0's three steps alone.
        if chunks[0] == 10 {
            assert_eq!(steps, [3, 0, 3, 3], "steps per chunk");
        }
    }
}

#[test]
fn released_lines_started_together_get_the_bits_each_gets_alone() {
    use persona_gestor_model::steering::Steer;
    let device = common::device();
    let released = common::fixture_dir("PERSONA_GESTOR_RELEASED_FIXTURES", "released");
    let ckpt = ReleasedCheckpoint::open(&released.join("weights.safetensors"), &device).expect("checkpoint");
    let model = ReleasedModel::new(ckpt, tiny_wavlm(&device), None, device.clone()).expect("model");
    let opts = SamplerOptions::new(SamplerKind::Ddim { steps: 3, eta: 0.5, grid: TimestepGrid::Trailing });
    let wave = |seconds: usize, f: f32| {
        Waveform::from_samples_16k((0..seconds * 16_000).map(|i| (i as f32 * f).sin() * 0.2).collect()).expect("wave")
    };
    // Three windows, one, and two: lines of different lengths stop taking part in the batch
    // as their windows run out.
    let waves = [wave(45, 0.013), wave(3, 0.02), wave(25, 0.007)];
    let seeds = [9u64, 4, 7];
    // One line steered across its window boundary, to check each window gets its share.
    let span = persona_gestor_motion::ChannelSpan {
        start: 390,
        channels: vec![0, 4],
        values: vec![1.5; 40],
        weights: vec![0.8; 20],
    };
    let steers = [Steer::new(vec![span]), Steer::default(), Steer::default()];
    let alone: Vec<_> = waves
        .iter()
        .zip(seeds)
        .zip(&steers)
        .map(|((w, s), st)| {
            model.generate_steered(w, opts, s, st, &mut |_| std::ops::ControlFlow::Continue(())).expect("alone")
        })
        .collect();
    assert_eq!(alone.iter().map(|a| a.frames).collect::<Vec<_>>(), [900, 60, 500]);
    let items: Vec<(&Waveform, u64)> = waves.iter().zip(seeds).collect();
    for chunks in [vec![900], vec![10, 390, 1, 499], vec![401, 499]] {
        let mut batch = model.stream_batch_steered(&items, opts, &steers).expect("batches").expect("batch");
        assert_eq!(batch.lengths(), [900, 60, 500]);
        let mut got = vec![Vec::new(); 3];
        let mut steps = Vec::new();
        for &n in &chunks {
            let mut seen = 0;
            let part = batch
                .next_chunk(n, &mut |_| {
                    seen += 1;
                    std::ops::ControlFlow::Continue(())
                })
                .expect("chunk");
            for (g, p) in got.iter_mut().zip(part) {
                assert_eq!(p.channels, 9);
                g.extend(p.data);
            }
            steps.push(seen);
        }
        assert_eq!(batch.emitted(), 900);
        for (b, (g, a)) in got.iter().zip(&alone).enumerate() {
            assert_eq!(g.len(), a.data.len(), "line {b}, chunks {chunks:?}");
            assert!(
                g.iter().zip(&a.data).all(|(x, y)| x.to_bits() == y.to_bits()),
                "line {b} differs, chunks {chunks:?}"
            );
        }
        // A batch steps its windows together: three steps per window index, not per line.
        if chunks[0] == 10 {
            assert_eq!(steps, [3, 0, 3, 3], "steps per chunk");
        }
        assert!(batch.next_chunk(1, &mut |_| std::ops::ControlFlow::Continue(())).is_err(), "complete");
    }
    // The steering did something: the same line unsteered differs in the steered frames.
    let plain = model.generate_cancellable(&waves[0], opts, 9, &CancelToken::new()).expect("plain");
    assert_ne!(plain.data[390 * 9..410 * 9], alone[0].data[390 * 9..410 * 9]);
    // Mismatched or empty batches are refused, not panicked on.
    assert!(matches!(model.stream_batch_steered(&items, opts, &steers[..2]), Some(Err(ModelError::InvalidInput(_)))));
    assert!(matches!(model.stream_batch_steered(&[], opts, &[]), Some(Err(ModelError::InvalidInput(_)))));
    // A line that cannot start fails alone: the batch declines, and the lines start one by one.
    let tiny = Waveform::from_samples_16k(vec![0.1; 100]).expect("wave");
    let with_tiny = [items[0], (&tiny, 1)];
    assert!(model.stream_batch_steered(&with_tiny, opts, &steers[..2]).is_none());
    assert!(model.stream(&tiny, opts, 1).is_err() && model.stream(&waves[0], opts, 9).is_ok());
    let guided = SamplerOptions { guidance: Some(persona_gestor_model::sampler::Guidance::new(2.0)), ..opts };
    assert!(matches!(model.stream_batch_steered(&items, guided, &steers), Some(Err(ModelError::InvalidInput(_)))));
    // Cancelled between steps.
    let mut batch = model.stream_batch_steered(&items, opts, &steers).expect("batches").expect("batch");
    let mut n = 0;
    let cancelled = batch.next_chunk(10, &mut |_| {
        n += 1;
        if n == 2 { std::ops::ControlFlow::Break(()) } else { std::ops::ControlFlow::Continue(()) }
    });
    assert!(matches!(cancelled, Err(ModelError::Cancelled)), "{cancelled:?}");
    assert_eq!(n, 2);
}

#[test]
fn exported_audio_scaler_loads_and_is_checked() {
    use persona_gestor_model::released::AudioScaler;
    use safetensors::tensor::{Dtype, TensorView};
    let dir = std::env::temp_dir().join(format!("pg-scaler-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let write = |name: &str, n: usize, scale: f32| {
        let mean: Vec<u8> = (0..n).flat_map(|i| (i as f32 * 1e-6).to_le_bytes()).collect();
        let sc: Vec<u8> = (0..n).flat_map(|_| scale.to_le_bytes()).collect();
        let views = [
            ("mean", TensorView::new(Dtype::F32, vec![n], &mean).expect("view")),
            ("scale", TensorView::new(Dtype::F32, vec![n], &sc).expect("view")),
        ];
        let path = dir.join(name);
        safetensors::serialize_to_file(views, None, &path).expect("write");
        path
    };
    let ok = AudioScaler::load(&write("ok.safetensors", 320_000, 0.5)).expect("loads");
    assert_eq!((ok.mean.len(), ok.scale[7], ok.mean[10]), (320_000, 0.5, 1e-5));
    assert!(AudioScaler::load(&write("short.safetensors", 1000, 0.5)).is_err(), "one value per sample position");
    assert!(AudioScaler::load(&write("zero.safetensors", 320_000, 0.0)).is_err(), "scales must be positive");
    let _ = std::fs::remove_dir_all(&dir);
}
