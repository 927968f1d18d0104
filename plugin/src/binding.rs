//! Binding rigs: once a speaker's bones exist (a glTF scene spawns a few frames after its
//! entity), they are mapped onto the engine's skeleton.

use bevy::prelude::*;

use crate::engine::source::ModelSkeleton;
use crate::rig::{RigBinding, RigMap, bind, facing_fix};
use crate::speaker::Speaker;

/// Speakers whose rig is not bound yet, with their bone map and children.
type UnboundSpeakers<'w, 's> =
    Query<'w, 's, (Entity, &'static RigMap, Option<&'static Children>), (With<Speaker>, Without<RigBinding>)>;

/// Finds the bones under each unbound speaker and binds them once any bone exists.
pub(crate) fn bind_rigs(
    mut commands: Commands,
    skeleton: Option<Res<ModelSkeleton>>,
    speakers: UnboundSpeakers,
    nodes: Query<(Option<&Name>, &Transform, Option<&Children>)>,
) {
    let Some(skeleton) = skeleton else { return };
    for (speaker, map, children) in &speakers {
        let Some(children) = children else { continue };
        let mut bones: Vec<(Entity, String, Option<usize>, Transform)> = Vec::new();
        let mut queue: std::collections::VecDeque<(Entity, Option<usize>)> =
            children.iter().map(|c| (c, None)).collect();
        while let Some((e, parent)) = queue.pop_front() {
            let Ok((name, tf, kids)) = nodes.get(e) else { continue };
            let idx = bones.len();
            bones.push((e, name.map(|n| n.as_str().to_owned()).unwrap_or_default(), parent, *tf));
            if let Some(kids) = kids {
                queue.extend(kids.iter().map(|k| (k, Some(idx))));
            }
        }
        // A rig facing the other way than its map says would bind with each arm swung across:
        // turn the map (root motion and the foot check read it too).
        let fixed = facing_fix(&skeleton.0, &bones, map).map(|m| RigMap { model_to_character: m, ..map.clone() });
        let map = fixed.as_ref().unwrap_or(map);
        let binding = bind(&skeleton.0, &bones, map);
        if binding.root_bone.is_none() && binding.bones.iter().all(|b| b.joint.is_none()) {
            // The rig's scene has not spawned yet; try again next frame.
            continue;
        }
        if !binding.missing.is_empty() {
            log::info!(
                "speaker {speaker}: rig lacks {} model joints ({}); they are skipped",
                binding.missing.len(),
                binding.missing.join(", ")
            );
        }
        if let Some(fixed) = fixed {
            log::info!(
                "speaker {speaker}: its rig faces the other way than its RigMap says; model_to_character turned 180°"
            );
            commands.entity(speaker).insert(fixed);
        }
        commands.entity(speaker).insert(binding);
    }
}
