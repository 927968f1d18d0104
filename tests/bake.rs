//! `persona-gestor bake` on the bundled lines with the demo model: the files a game needs,
//! the cache, bit-identical regeneration, a bad file failing only its line, and shards run as
//! separate processes merging into exactly the single-process bake.

use std::path::{Path, PathBuf};

use persona_gestor::bake::shard::Shard;
use persona_gestor::bake::{BakeOptions, BakeSummary, merge, run};
use persona_gestor::model::ModelOptions;
use persona_gestor::motion::Bvh;
use persona_gestor::motion::bake::BakeManifest;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pg-bake-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// An input folder with three of the bundled lines (one in a subfolder).
fn lines(dir: &Path) -> PathBuf {
    let input = dir.join("lines");
    std::fs::create_dir_all(input.join("odo")).expect("dirs");
    for (from, to) in [("greeting.wav", "greeting.wav"), ("mira_1.wav", "mira_1.wav"), ("odo_2.wav", "odo/odo_2.wav")] {
        std::fs::copy(root().join("assets/lines").join(from), input.join(to)).expect("copy line");
    }
    input
}

fn options(input: &Path, out: &Path) -> BakeOptions {
    BakeOptions {
        input: input.to_owned(),
        out: out.to_owned(),
        checkpoint: root().join("assets/demo/persona_gestor_demo.safetensors"),
        wavlm: None,
        asset_root: None,
        steps: 4,
        eta: 0.0,
        seed: 7,
        csv: true,
        shard: Shard::WHOLE,
        batch: 2,
        jobs: Some(2),
        progress: false,
        model: ModelOptions::default(),
        settle_pauses: true,
    }
}

fn bake(opts: &BakeOptions) -> BakeSummary {
    run(opts).expect("bake runs")
}

fn manifest(out: &Path) -> BakeManifest {
    BakeManifest::from_json(&std::fs::read_to_string(out.join("manifest.json")).expect("manifest"))
        .expect("valid manifest")
}

fn read(out: &Path, name: &str) -> Vec<u8> {
    std::fs::read(out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn a_bake_writes_clips_caches_them_and_regenerates_bit_identically() {
    let dir = scratch("single");
    let input = lines(&dir);
    std::fs::write(input.join("broken.wav"), b"RIFF\x10\x00\x00\x00WAVEjunk").expect("corrupt file");
    let out = dir.join("out");
    let opts = options(&input, &out);

    let first = bake(&opts);
    assert_eq!((first.done, first.cached), (3, 0), "{:?}", first.failed);
    assert_eq!(first.failed.len(), 1, "only the corrupt file fails");
    assert_eq!(first.failed[0].0, "broken");
    let m = manifest(&out);
    assert_eq!(m.schema, persona_gestor::motion::bake::SCHEMA_VERSION);
    assert_eq!(m.expected, ["broken", "greeting", "mira_1", "odo/odo_2"]);
    assert_eq!(m.lines.iter().map(|l| l.id.as_str()).collect::<Vec<_>>(), ["greeting", "mira_1", "odo/odo_2"]);
    let pipeline =
        persona_gestor::motion::MotionPipeline::load(&root().join("assets/demo/persona_gestor_demo.pipeline.json"))
            .expect("pipeline");
    for l in &m.lines {
        assert_eq!(l.source, format!("{}.wav", l.id));
        assert!((l.duration - l.frames as f64 / 20.0).abs() < 1e-9 && l.frames > 90, "{l:?}");
        // The glTF: one skin over the skeleton, one animation of the clip's length.
        let glb = read(&out, &l.files.glb);
        let gltf = gltf::Gltf::from_slice(&glb).expect("a valid glb");
        let skin = gltf.skins().next().expect("a skin");
        assert_eq!(skin.joints().count(), pipeline.skeleton.len());
        let anim = gltf.animations().next().expect("an animation");
        assert_eq!(
            anim.channels().count(),
            pipeline.skeleton.len() + 1,
            "a rotation per joint and the root's translation"
        );
        let input = anim.channels().next().expect("channel").sampler().input();
        assert_eq!(input.count(), l.frames);
        let last = input.max().and_then(|v| v.as_array().and_then(|a| a[0].as_f64())).expect("max time");
        assert!((last - (l.frames - 1) as f64 / 20.0).abs() < 1e-4, "animation ends at {last} s");
        // The BVH round-trips through the motion crate.
        let text = String::from_utf8(read(&out, &l.files.bvh)).expect("utf8");
        let bvh = Bvh::parse(&text).expect("bvh parses");
        assert_eq!(bvh.frames.len(), l.frames);
        assert_eq!(bvh.to_text(), text);
        let csv = String::from_utf8(read(&out, l.files.csv.as_deref().expect("csv"))).expect("utf8");
        assert_eq!(csv.lines().count(), l.frames);
    }

    // A rerun regenerates nothing.
    let again = bake(&opts);
    assert_eq!((again.done, again.cached, again.failed.len()), (0, 3, 1));
    assert_eq!(manifest(&out), m);

    // A line whose files went missing is regenerated alone, bit for bit (it was first made in a
    // batch of three).
    let glb_before = read(&out, "mira_1.glb");
    let bvh_before = read(&out, "mira_1.bvh");
    std::fs::remove_file(out.join("mira_1.glb")).expect("remove");
    let repaired = bake(&opts);
    assert_eq!((repaired.done, repaired.cached), (1, 2));
    assert_eq!(read(&out, "mira_1.glb"), glb_before);
    assert_eq!(read(&out, "mira_1.bvh"), bvh_before);

    // Changing one line's audio regenerates that line only.
    std::fs::copy(root().join("assets/lines/bram_1.wav"), input.join("greeting.wav")).expect("swap audio");
    let changed = bake(&opts);
    assert_eq!((changed.done, changed.cached), (1, 2));
    let m2 = manifest(&out);
    let key = |m: &BakeManifest, id: &str| m.lines.iter().find(|l| l.id == id).map(|l| l.key.clone());
    assert_ne!(key(&m, "greeting"), key(&m2, "greeting"));
    assert_eq!(key(&m, "mira_1"), key(&m2, "mira_1"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn shards_in_separate_processes_merge_into_the_single_bake() {
    let dir = scratch("shards");
    let input = lines(&dir);
    let single = dir.join("single");
    bake(&options(&input, &single));
    let sharded = dir.join("sharded");
    let cli = |args: &[&str], envs: &[(&str, &str)]| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_persona-gestor"));
        cmd.arg("bake").args(args).args(["--steps", "4", "--seed", "7", "--csv", "--out"]).arg(&sharded);
        for (k, v) in envs {
            cmd.env(k, v);
        }
        let res = cmd.output().expect("run the CLI");
        (res.status.success(), String::from_utf8_lossy(&res.stderr).into_owned())
    };
    let input_s = input.to_string_lossy().into_owned();
    // Shard 0 by flag, shard 1 the way a Kubernetes Indexed Job names it.
    let (ok0, log0) = cli(&[&input_s, "--shard", "0/2"], &[]);
    assert!(ok0, "{log0}");
    let (ok1, log1) = cli(&[&input_s], &[("JOB_COMPLETION_INDEX", "1"), ("PERSONA_GESTOR_SHARDS", "2")]);
    assert!(ok1, "{log1}");
    assert!(log0.contains("done") && log0.contains("cached"), "{log0}");
    assert!(!sharded.join("manifest.json").exists(), "a shard writes only its own manifest");
    let report = merge(&sharded).expect("merge");
    assert_eq!((report.shards, report.lines), (2, 3));
    assert!(report.missing.is_empty() && report.duplicates.is_empty());
    assert_eq!(
        read(&sharded, "manifest.json"),
        read(&single, "manifest.json"),
        "the merged manifest is the single bake's"
    );
    for l in &manifest(&single).lines {
        for f in [&l.files.glb, &l.files.bvh] {
            assert_eq!(read(&sharded, f), read(&single, f), "{f}");
        }
    }
    // A missing shard is reported (and the CLI merge fails).
    std::fs::remove_file(sharded.join(Shard { index: 1, count: 2 }.manifest_name())).expect("drop a shard");
    let partial = merge(&sharded).expect("merge");
    assert!(!partial.missing.is_empty());
    let (ok, log) = cli(&["--merge"], &[]);
    assert!(!ok && log.contains("missing lines"), "{log}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn zero_steps_refuse_the_bake_or_fail_only_their_own_line() {
    let dir = scratch("zero-steps");
    let input = lines(&dir);
    let out = dir.join("out");
    let err = run(&BakeOptions { steps: 0, ..options(&input, &out) }).expect_err("0 steps for every line");
    assert!(err.to_string().contains("0 DDIM steps"), "{err}");
    assert!(!out.exists(), "nothing written");
    // One line of the list asks for 0 steps: it fails, the other bakes.
    let list = input.join("lines.csv");
    std::fs::write(&list, "path,steps\ngreeting.wav,0\nmira_1.wav,\n").expect("list");
    let summary = bake(&options(&list, &out));
    assert_eq!(summary.done, 1, "{:?}", summary.failed);
    assert_eq!(summary.failed.len(), 1);
    assert_eq!(summary.failed[0].0, "greeting");
    assert!(summary.failed[0].1.contains("0 DDIM steps"), "{:?}", summary.failed);
    std::fs::remove_dir_all(&dir).ok();
}

/// The features a line's CSV holds.
fn csv_features(out: &Path, name: &str) -> Vec<f32> {
    String::from_utf8(read(out, name))
        .expect("utf8")
        .lines()
        .flat_map(|l| l.split(',').map(|v| v.parse::<f32>().expect("a number")).collect::<Vec<_>>())
        .collect()
}

#[test]
fn cues_are_baked_into_the_clip_and_part_of_its_cache_key() {
    use persona_gestor::model::{SamplerOptions, open_generator_with_student};
    use persona_gestor::motion::cue::{Cue, CueKind, Hand, LineScript};
    let dir = scratch("cues");
    let input = dir.join("lines");
    std::fs::create_dir_all(&input).expect("dirs");
    std::fs::copy(root().join("assets/lines/greeting.wav"), input.join("greeting.wav")).expect("copy");
    std::fs::copy(root().join("assets/lines/mira_1.wav"), input.join("mira_1.wav")).expect("copy");
    // greeting: a cue from its sidecar; mira_1: one from the list, with a target holding commas.
    std::fs::write(input.join("greeting.cues.json"), r#"{ "cues": [ { "kind": "wave", "at": { "seconds": 2.0 } } ] }"#)
        .expect("sidecar");
    let list = dir.join("lines.csv");
    std::fs::write(
        &list,
        "path,seed,cues\nlines/greeting.wav,3,\nlines/mira_1.wav,4,\"point@1.5:left:target=0.5,0,1;nod@3\"\n",
    )
    .expect("list");
    let out = dir.join("out");
    let opts = BakeOptions { input: list.clone(), asset_root: Some(dir.clone()), ..options(&input, &out) };
    let first = bake(&opts);
    assert_eq!((first.done, first.failed.len()), (2, 0), "{:?}", first.failed);

    // Each line's clip is what generating it with its cues gives (the CSV holds the features).
    let checkpoint = root().join("assets/demo/persona_gestor_demo.safetensors");
    let model =
        open_generator_with_student(&checkpoint, None, burn::tensor::Device::flex(), &opts.model).expect("model");
    let pipeline =
        persona_gestor::motion::MotionPipeline::load(&checkpoint.with_extension("pipeline.json")).expect("pipe");
    let options = SamplerOptions::new(persona_gestor::eval::ddim(4, model.grid_for_steps(4)));
    let expected = |wav: &str, seed: u64, script: &LineScript, settle: bool| {
        let wave = persona_gestor::model::audio::load_wav(input.join(wav)).expect("wav");
        let steer = persona_gestor::line_cues::line_steer(model.as_ref(), Some(&pipeline), &wave, script, settle)
            .expect("steer");
        let mut f = model
            .generate_steered(&wave, options, seed, &steer, &mut |_| std::ops::ControlFlow::Continue(()))
            .expect("generate");
        let (w, o) = model.default_smoothing().expect("post-filter");
        persona_gestor::motion::filter::savgol_smooth(&mut f.data, f.channels, w, o);
        f.data
    };
    let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5);
    let wave = LineScript { words: None, cues: vec![Cue::new(CueKind::Wave, 2.0)] };
    let point = LineScript {
        words: None,
        cues: vec![
            Cue::new(CueKind::Point, 1.5).with_hand(Hand::Left).with_target([0.5, 0.0, 1.0]),
            Cue::new(CueKind::Nod, 3.0),
        ],
    };
    let greeting = csv_features(&out, "lines/greeting.csv");
    assert!(close(&greeting, &expected("greeting.wav", 3, &wave, true)), "the sidecar's wave is in the clip");
    assert!(!close(&greeting, &expected("greeting.wav", 3, &LineScript::default(), true)), "and it changes the clip");
    assert!(
        close(&csv_features(&out, "lines/mira_1.csv"), &expected("mira_1.wav", 4, &point, true)),
        "the list's cues"
    );

    // Editing a sidecar re-bakes its line alone; turning settling off re-bakes both.
    std::fs::write(
        input.join("greeting.cues.json"),
        r#"{ "cues": [ { "kind": "shrug", "at": { "seconds": 2.0 } } ] }"#,
    )
    .expect("sidecar");
    let again = bake(&opts);
    assert_eq!((again.done, again.cached), (1, 1), "{:?}", again.failed);
    let unsettled = bake(&BakeOptions { settle_pauses: false, ..opts.clone() });
    assert_eq!((unsettled.done, unsettled.cached), (2, 0));

    // A bad cue fails its own line only.
    std::fs::write(
        input.join("greeting.cues.json"),
        r#"{ "cues": [ { "kind": "salute", "at": { "seconds": 2.0 } } ] }"#,
    )
    .expect("sidecar");
    let bad = bake(&opts);
    assert_eq!(bad.failed.len(), 1, "{:?}", bad.failed);
    assert!(bad.failed[0].1.contains("salute"), "{:?}", bad.failed);
    let _ = std::fs::remove_dir_all(&dir);
}
