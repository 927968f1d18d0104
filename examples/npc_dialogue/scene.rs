//! The NPC dialogue scene itself, shared by the native example (`main.rs`) and the web page
//! (`web/`, which includes this file): three mannequin NPCs with their own voices, a player
//! capsule, NPCs that talk when the player comes near and turn to face them, Mira's scripted
//! point and Odo's walk on the spot under an upper-body gesture layer.

use bevy::app::AnimationSystems;
use bevy::prelude::*;
use bevy::world_serialization::WorldAssetRoot;
use bevy_persona_gestor::prelude::*;

/// The scene: its systems, and what `setup` spawns.
#[derive(Resource, Debug, Clone)]
pub struct NpcScene {
    /// The NPCs' humanoid glTF, as an asset path.
    pub character: String,
    /// Its bone map.
    pub rig: RigMap,
    /// Every NPC says its first line as the scene starts (smoke runs).
    pub everyone_speaks: bool,
}

impl Default for NpcScene {
    fn default() -> Self {
        Self {
            character: "characters/mannequin.glb".into(),
            rig: RigMap::preset(BonePreset::Canonical),
            everyone_speaks: false,
        }
    }
}

impl Plugin for NpcScene {
    fn build(&self, app: &mut App) {
        app.insert_resource(self.clone())
            .add_systems(Startup, setup)
            .add_systems(Update, (move_player, talk_on_approach, face_the_player, cool_down))
            .add_systems(PostUpdate, step_in_place.in_set(AnimationSystems));
    }
}

const TALK_DISTANCE: f32 = 1.9;

/// A talking NPC and its lines.
#[derive(Component, Debug)]
pub struct Npc {
    /// The lines it says in turn.
    pub lines: Vec<Handle<DialogueClip>>,
    /// Its next line.
    pub next: usize,
    /// Seconds before it talks again.
    pub cooldown: f32,
}

/// The player's capsule (WASD / arrow keys).
#[derive(Component, Debug)]
pub struct Player;

/// Stands in for a game's walk cycle on one NPC: hips and legs step on the spot, written where
/// an `AnimationPlayer` would write them (in `AnimationSystems`).
#[derive(Component, Debug, Default)]
struct StepInPlace {
    legs: Option<[Entity; 4]>,
}

fn setup(
    mut commands: Commands,
    assets: Res<AssetServer>,
    mut meshes: ResMut<Assets<Mesh>>,
    mut materials: ResMut<Assets<StandardMaterial>>,
    scene: Res<NpcScene>,
) {
    // Framed so that all three NPCs and the player are in view, the panel docked top left.
    commands.spawn((
        Camera3d::default(),
        DialogueListener,
        Transform::from_xyz(0.9, 2.3, 6.6).looking_at(Vec3::new(0.5, 0.95, 0.0), Vec3::Y),
    ));
    commands.spawn((
        DirectionalLight { illuminance: 9_000.0, shadow_maps_enabled: true, ..default() },
        Transform::from_xyz(3.0, 6.0, 4.0).looking_at(Vec3::ZERO, Vec3::Y),
    ));
    commands.insert_resource(GlobalAmbientLight { brightness: 450.0, ..default() });
    commands.spawn((
        Mesh3d(meshes.add(Plane3d::default().mesh().size(16.0, 16.0))),
        MeshMaterial3d(materials.add(Color::srgb(0.35, 0.45, 0.32))),
    ));
    commands.spawn((
        Player,
        Name::new("Player"),
        Mesh3d(meshes.add(Capsule3d::new(0.25, 1.1))),
        MeshMaterial3d(materials.add(Color::srgb(0.25, 0.35, 0.75))),
        Transform::from_xyz(2.4, 0.8, 2.3),
    ));
    let rig = scene.rig.clone();
    let mannequin = assets.load(GltfAssetLabel::Scene(0).from_asset(scene.character.clone()));
    for (i, name) in ["mira", "bram", "odo"].into_iter().enumerate() {
        let x = (i as f32 - 1.0) * 2.0;
        let lines: Vec<Handle<DialogueClip>> = (1..=2).map(|k| assets.load(format!("lines/{name}_{k}.wav"))).collect();
        let mut npc = commands.spawn((
            Name::new(name),
            Speaker::default(),
            rig.clone(),
            WorldAssetRoot(mannequin.clone()),
            // Facing the camera a little, turned toward the middle.
            Transform::from_xyz(x, 0.0, 0.0).with_rotation(Quat::from_rotation_y(-0.25 * (i as f32 - 1.0))),
            Npc { lines: lines.clone(), next: 0, cooldown: 0.0 },
        ));
        if name == "odo" {
            // The game's own walk cycle drives his legs; the line drives his upper body.
            npc.insert((StepInPlace::default(), GestureLayer::upper_body()));
        }
        if scene.everyone_speaks {
            // Smoke run: everyone talks at once so the screenshot shows gestures (and cues).
            let at = GlobalTransform::from(Transform::from_xyz(x, 0.0, 0.0));
            npc.say(with_cues(name, lines[0].clone(), &at, Vec3::new(2.4, 0.8, 2.3)));
        }
    }
}

fn move_player(keys: Res<ButtonInput<KeyCode>>, time: Res<Time>, mut player: Query<&mut Transform, With<Player>>) {
    let mut d = Vec3::ZERO;
    for (k, v) in [
        (KeyCode::KeyW, -Vec3::Z),
        (KeyCode::ArrowUp, -Vec3::Z),
        (KeyCode::KeyS, Vec3::Z),
        (KeyCode::ArrowDown, Vec3::Z),
        (KeyCode::KeyA, -Vec3::X),
        (KeyCode::ArrowLeft, -Vec3::X),
        (KeyCode::KeyD, Vec3::X),
        (KeyCode::ArrowRight, Vec3::X),
    ] {
        if keys.pressed(k) {
            d += v;
        }
    }
    for mut t in &mut player {
        t.translation += d.normalize_or_zero() * 2.5 * time.delta_secs();
    }
}

fn talk_on_approach(
    mut commands: Commands,
    player: Query<&Transform, With<Player>>,
    mut npcs: Query<(Entity, &GlobalTransform, &SpeakerState, &Name, &mut Npc)>,
) {
    let Ok(p) = player.single() else { return };
    for (e, at, state, name, mut npc) in &mut npcs {
        let near = at.translation().with_y(0.0).distance(p.translation.with_y(0.0)) < TALK_DISTANCE;
        if near && !state.is_busy() && npc.cooldown <= 0.0 && !npc.lines.is_empty() {
            let line = npc.lines[npc.next % npc.lines.len()].clone();
            npc.next += 1;
            npc.cooldown = 2.0;
            commands.entity(e).say(with_cues(name, line, at, p.translation));
        }
    }
}

/// Mira's script: she points at the player two seconds into her line (and holds it a second).
/// A talking NPC turns to face the player (`face_the_player`), so the direction is taken, from
/// where the player stands when she is asked, in the frame she turns to: ahead of her, up or
/// down to the player from her shoulder. Bram's nod and Odo's shrug come with their WAVs
/// (`assets/lines/*.cues.json`), so a bake picks them up and their lines still play baked.
pub fn with_cues(name: &str, line: Handle<DialogueClip>, at: &GlobalTransform, player: Vec3) -> DialogueLine {
    let line = DialogueLine::clip(line);
    match name {
        "mira" => {
            let to = player - (at.translation() + Vec3::Y * 1.4);
            // The mannequin faces +Z: once she faces the player, the player is at +Z.
            let ahead = Vec3::new(0.0, to.y, to.with_y(0.0).length()).normalize_or(Vec3::Z);
            line.with_cue(
                Cue::new(CueKind::Point, 2.0)
                    .with_hand(Hand::Right)
                    .with_target(ahead.as_dvec3().to_array())
                    .with_hold(1.0),
            )
        }
        _ => line,
    }
}

/// A talking NPC turns to face the player (the line's own root motion adds to this).
fn face_the_player(
    time: Res<Time>,
    player: Query<&Transform, (With<Player>, Without<Npc>)>,
    mut npcs: Query<(&mut Transform, &SpeakerState), With<Npc>>,
) {
    let Ok(p) = player.single() else { return };
    for (mut t, state) in &mut npcs {
        if !state.is_busy() {
            continue;
        }
        let to = (p.translation - t.translation).with_y(0.0);
        if to.length() < 1e-3 {
            continue;
        }
        // The mannequin faces +Z.
        let want = Quat::from_rotation_y(to.x.atan2(to.z));
        t.rotation = t.rotation.slerp(want, (3.0 * time.delta_secs()).min(1.0));
    }
}

fn cool_down(time: Res<Time>, mut npcs: Query<(&SpeakerState, &mut Npc)>) {
    for (state, mut npc) in &mut npcs {
        if !state.is_busy() {
            npc.cooldown -= time.delta_secs();
        }
    }
}

fn step_in_place(
    time: Res<Time>,
    mut walkers: Query<(Entity, &mut StepInPlace)>,
    children: Query<&Children>,
    names: Query<&Name>,
    mut bones: Query<&mut Transform>,
) {
    let t = time.elapsed_secs();
    for (root, mut walk) in &mut walkers {
        if walk.legs.is_none() {
            let find =
                |want: &str| children.iter_descendants(root).find(|&e| names.get(e).is_ok_and(|n| n.as_str() == want));
            if let (Some(a), Some(b), Some(c), Some(d)) =
                (find("LeftUpLeg"), find("LeftLeg"), find("RightUpLeg"), find("RightLeg"))
            {
                walk.legs = Some([a, b, c, d]);
            }
        }
        let Some([lu, ll, ru, rl]) = walk.legs else { continue };
        let phase = 2.0 * std::f32::consts::PI * 0.9 * t;
        for (up, low, sign) in [(lu, ll, 1.0), (ru, rl, -1.0)] {
            let lift = (sign * phase.sin()).max(0.0);
            if let Ok(mut u) = bones.get_mut(up) {
                u.rotation = Quat::from_rotation_x(-0.55 * lift);
            }
            if let Ok(mut l) = bones.get_mut(low) {
                l.rotation = Quat::from_rotation_x(1.0 * lift);
            }
        }
    }
}
