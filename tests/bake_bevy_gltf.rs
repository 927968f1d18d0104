//! A baked clip loads through Bevy's own glTF loader (what a game does with it): a node per
//! model joint and one animation as long as the line.

use std::path::Path;
use std::time::Duration;

use bevy::animation::AnimationClip;
use bevy::gltf::{Gltf, GltfPlugin};
use bevy::prelude::*;
use persona_gestor::bake::shard::Shard;
use persona_gestor::bake::{BakeOptions, run};
use persona_gestor::motion::bake::BakeManifest;

#[test]
fn a_baked_glb_loads_in_bevys_gltf_loader() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("pg-bake-bevy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("lines")).expect("tmp");
    std::fs::copy(root.join("assets/lines/odo_1.wav"), dir.join("lines/odo_1.wav")).expect("copy");
    let out = dir.join("bake");
    let opts = BakeOptions {
        input: dir.join("lines"),
        out: out.clone(),
        checkpoint: root.join("assets/demo/persona_gestor_demo.safetensors"),
        wavlm: None,
        asset_root: None,
        steps: 2,
        eta: 0.0,
        seed: 1,
        csv: false,
        shard: Shard::WHOLE,
        batch: 1,
        jobs: Some(1),
        progress: false,
        model: persona_gestor::model::ModelOptions::default(),
        settle_pauses: true,
    };
    let summary = run(&opts).expect("bake");
    assert_eq!(summary.done, 1, "{:?}", summary.failed);
    let manifest =
        BakeManifest::from_json(&std::fs::read_to_string(out.join("manifest.json")).expect("manifest")).expect("valid");
    let line = &manifest.lines[0];

    let mut app = App::new();
    app.add_plugins((
        MinimalPlugins,
        AssetPlugin { file_path: out.to_string_lossy().into_owned(), ..default() },
        bevy::world_serialization::WorldSerializationPlugin,
        bevy::mesh::MeshPlugin,
        bevy::animation::AnimationPlugin,
        GltfPlugin::default(),
    ));
    app.finish();
    app.cleanup();
    let handle: Handle<Gltf> = app.world().resource::<AssetServer>().load(line.files.glb.clone());
    let mut loaded = false;
    for _ in 0..2000 {
        app.update();
        let server = app.world().resource::<AssetServer>();
        if let bevy::asset::LoadState::Failed(e) = server.load_state(&handle) {
            panic!("Bevy could not load {}: {e}", line.files.glb);
        }
        if server.is_loaded_with_dependencies(&handle) {
            loaded = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(loaded, "the glb never loaded");
    let world = app.world();
    let gltf = world.resource::<Assets<Gltf>>().get(&handle).expect("gltf");
    assert_eq!(gltf.animations.len(), 1);
    // Bevy makes skins only for skinned meshes (a clip has none); the joints are its nodes, by
    // name, which is how its animation targets bind to a character with the same bones.
    let pipeline =
        persona_gestor::motion::MotionPipeline::load(&root.join("assets/demo/persona_gestor_demo.pipeline.json"))
            .expect("pipeline");
    for j in &pipeline.skeleton.joints {
        assert!(gltf.named_nodes.contains_key(j.name.as_str()), "no node named {}", j.name);
    }
    let clip = world.resource::<Assets<AnimationClip>>().get(&gltf.animations[0]).expect("clip");
    let expected = (line.frames - 1) as f32 / line.fps as f32;
    assert!((clip.duration() - expected).abs() < 1e-3, "the clip lasts {} s, the line {expected} s", clip.duration());
    assert_eq!(
        clip.curves().len(),
        pipeline.skeleton.len(),
        "one animated target per joint (the root's translation shares the root's)"
    );
    // The targets are named as the mannequin's bones are (root node, then the joint chain), so
    // the clip plays on it through an AnimationPlayer.
    let sk = &pipeline.skeleton;
    for (j, joint) in sk.joints.iter().enumerate() {
        let mut names = vec![joint.name.clone()];
        let mut p = joint.parent;
        while let Some(i) = p {
            names.push(sk.joints[i].name.clone());
            p = sk.joints[i].parent;
        }
        names.push(persona_gestor::gltf::ARMATURE.to_owned());
        names.reverse();
        let id = bevy::animation::AnimationTargetId::from_names(
            names.iter().map(|n| Name::new(n.clone())).collect::<Vec<_>>().iter(),
        );
        assert!(clip.curves_for_target(id).is_some(), "no curve for {}", names.join("/"));
        if j == 0 {
            let mannequin = gltf::Gltf::open(root.join("assets/characters/mannequin.glb")).expect("mannequin");
            let scene_root = mannequin.scenes().next().and_then(|s| s.nodes().next()).expect("root node");
            assert_eq!(scene_root.name(), Some(persona_gestor::gltf::ARMATURE));
            assert!(
                scene_root.children().any(|c| c.name() == Some(joint.name.as_str())),
                "the mannequin's root joint sits under its root node"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
