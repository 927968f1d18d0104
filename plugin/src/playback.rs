//! Playback: each line's clock (the audio leads while it plays; a late chunk holds both),
//! blend weights, root motion, and bone poses layered over the game's own animation.

use std::sync::Arc;

use bevy::prelude::*;
use persona_gestor_motion::{Quat as MQuat, Skeleton};

use crate::audio::DialogueAudio;
use crate::binding::bind_rigs;
use crate::engine::source::ModelSkeleton;
use crate::layer::GestureLayer;
use crate::messages::PlaybackFinished;
use crate::rig::{RigBinding, RigMap};
use crate::sets::{GestureSystems, JobSteps, PlaybackSteps};
use crate::settings::{GestureSettings, check_base};
use crate::speaker::{FadingLine, Playback, Speaker, SpeakerState};

/// Plays the lines the jobs hand over: binds each speaker's rig (its named bones) to the
/// engine's skeleton once its scene has spawned (in [`GestureSystems::Jobs`]); advances each
/// line's clock, following its audio and holding when the next chunk is late; moves the
/// speaker's `Transform` by the line's root motion; ends lines, sending [`PlaybackFinished`]
/// (in [`GestureSystems::Playback`]); and writes bone `Transform`s, layered over the game's own
/// animation by [`GestureLayer`] and blended in and out, with an idle pose between lines (in
/// [`GestureSystems::Pose`]).
///
/// Disabled, lines are still generated and reach [`SpeakerState::Playing`] with their clip
/// ([`Playback::clip`]), for a game that plays them itself, but nothing moves: no rig is bound,
/// no bone or root is written, the clock stays at 0, and a line never ends by itself (no
/// `PlaybackFinished`; a new request or a despawn still replaces or cancels it).
#[derive(Debug, Clone, Copy, Default)]
pub struct GesturePlaybackPlugin;

impl Plugin for GesturePlaybackPlugin {
    fn build(&self, app: &mut App) {
        app.register_type::<GestureLayer>().add_systems(Update, bind_rigs.in_set(JobSteps::Bind)).add_systems(
            PostUpdate,
            (advance_playback.in_set(PlaybackSteps::Clock), write_poses.in_set(GestureSystems::Pose)),
        );
    }

    fn finish(&self, app: &mut App) {
        // Say what is missing instead of adding it behind the user's back.
        if !app.is_plugin_added::<bevy::time::TimePlugin>() {
            log::error!(
                "GesturePlaybackPlugin needs TimePlugin (in DefaultPlugins and MinimalPlugins): lines cannot advance"
            );
        }
        if !app.is_plugin_added::<TransformPlugin>() {
            log::warn!(
                "GesturePlaybackPlugin: TransformPlugin is missing, so bone poses are written but never propagated to GlobalTransform"
            );
        }
        check_base(app, "GesturePlaybackPlugin");
    }
}

/// Blend weight at `t` seconds into a line of `duration` seconds that blends in over
/// `blend_in` and out over `blend_out`, from its end or from `stop_at` if it was stopped.
fn envelope(t: f32, duration: f32, stop_at: Option<f32>, blend_in: f32, blend_out: f32) -> f32 {
    let w_in = if blend_in > 0.0 { (t / blend_in).clamp(0.0, 1.0) } else { 1.0 };
    let end = stop_at.map_or(duration, |s| s.min(duration));
    let w_out = if t <= end {
        1.0
    } else if blend_out > 0.0 {
        (1.0 - (t - end) / blend_out).clamp(0.0, 1.0)
    } else {
        0.0
    };
    // A line stopped during its blend-in fades from where it got to.
    let w_in = stop_at.map_or(w_in, |s| w_in.min(if blend_in > 0.0 { (s / blend_in).clamp(0.0, 1.0) } else { 1.0 }));
    w_in.min(w_out)
}

impl Playback {
    /// The line's blend weight now.
    fn weight(&self, settings: &GestureSettings) -> f32 {
        envelope(self.time, self.duration(), self.stop_at, settings.blend_in, settings.blend_out)
    }

    /// Whether its blend-out has ended.
    fn is_over(&self, settings: &GestureSettings) -> bool {
        let end = self.stop_at.map_or(self.duration(), |s| s.min(self.duration()));
        self.time >= end + settings.blend_out && (self.complete || self.stop_at.is_some())
    }
}

/// Advances each line's clock, holds it when the next chunk is late, integrates root motion and
/// ends finished lines.
#[allow(clippy::type_complexity)]
fn advance_playback(
    mut commands: Commands,
    time: Res<Time>,
    settings: Res<GestureSettings>,
    audio: Option<Res<DialogueAudio>>,
    mut speakers: Query<
        (
            Entity,
            &mut SpeakerState,
            Option<&mut FadingLine>,
            &mut Transform,
            &GlobalTransform,
            &RigMap,
            Option<&RigBinding>,
        ),
        With<Speaker>,
    >,
    mut finished: MessageWriter<PlaybackFinished>,
) {
    let dt = time.delta_secs();
    for (entity, mut state, fading, mut tf, at, map, binding) in &mut speakers {
        if let Some(mut f) = fading {
            f.0.time += dt;
            let duration = f.0.duration();
            f.0.pose = f.0.clip.sample(f64::from(f.0.time.min(duration)));
            if f.0.is_over(&settings) {
                commands.entity(entity).remove::<FadingLine>();
            }
        }
        let SpeakerState::Playing(p) = &mut *state else { continue };
        let playable = p.playable();
        let mut clock = p.time + if p.holding { 0.0 } else { dt };
        if let (Some(id), Some(a)) = (p.audio, &audio) {
            a.with(|out| {
                out.set_emitter(id, at.translation());
                // While its audio plays, the audio clock leads so lips and hands stay in sync.
                if !p.holding
                    && let Some(pos) = out.position(id)
                {
                    clock = pos as f32;
                }
            });
        }
        // Caught up with generation: hold pose and audio together until the next chunk (a
        // hold lasts until new frames arrive).
        let behind = if p.holding { playable <= p.time + 1e-6 } else { clock > playable };
        let late = !p.complete && p.stop_at.is_none() && behind;
        match (late, p.holding) {
            (true, false) => {
                p.holding = true;
                p.late_chunks += 1;
                log::debug!("speaker {entity}: chunk late at {playable:.2} s, holding");
                if let (Some(id), Some(a)) = (p.audio, &audio) {
                    a.with(|out| out.pause(id));
                }
            }
            (false, true) => {
                p.holding = false;
                if let (Some(id), Some(a)) = (p.audio, &audio) {
                    a.with(|out| out.resume(id));
                }
            }
            _ => {}
        }
        // Root motion moves by the frame's time (not the audio clock's jitter), none while held.
        let step = if late { 0.0 } else { dt };
        p.time = if late { playable.max(p.time) } else { clock };
        let duration = p.duration();
        p.pose = p.clip.sample(f64::from(p.time.min(duration)));
        if p.root_motion
            && p.time <= duration
            && step > 0.0
            && let Some(s) = &p.pose
        {
            let w = p.weight(&settings);
            let scale = binding.map_or(1.0 / map.model_units_per_metre, |b| b.scale);
            // Yaw first, then move along the new heading (the motion crate's integration).
            let heading = (tf.rotation * Quat::from_rotation_y(s.yaw_rate as f32 * step * w)).normalize();
            let v = map.model_to_character * Vec3::new(s.velocity[0] as f32, 0.0, s.velocity[1] as f32);
            tf.rotation = heading;
            tf.translation += heading * v * (step * w * scale);
        }
        if p.is_over(&settings) {
            if let (Some(id), Some(a)) = (p.audio, &audio) {
                a.with(|out| out.stop(id, 0.0));
            }
            let ev = PlaybackFinished { entity, job: p.job, interrupted: p.stop_at.is_some() };
            *state = SpeakerState::Idle;
            finished.write(ev.clone());
            commands.trigger(ev);
        }
    }
}

/// A relaxed standing pose on the model skeleton: arms down, elbows soft, a slow breathing sway.
pub(crate) fn idle_rotations(skeleton: &Skeleton, time: f32) -> Vec<MQuat> {
    let sway = f64::from(time * 0.8).sin();
    skeleton
        .joints
        .iter()
        .map(|j| match j.name.as_str() {
            "LeftArm" => MQuat::about(2, -1.2),
            "RightArm" => MQuat::about(2, 1.2),
            "LeftForeArm" => MQuat::about(1, 0.25),
            "RightForeArm" => MQuat::about(1, -0.25),
            "Spine1" => MQuat::about(0, 0.015 * sway),
            "Spine2" => MQuat::about(2, 0.01 * sway),
            "Head" => MQuat::about(0, 0.02 * sway),
            _ => MQuat::IDENTITY,
        })
        .collect()
}

/// `neutral · (neutral⁻¹ · target)^k`: k = 0 gives `neutral`, 1 `target`, > 1 exaggerates.
pub(crate) fn scale_about(neutral: Quat, target: Quat, k: f32) -> Quat {
    let mut delta = neutral.inverse() * target;
    if delta.w < 0.0 {
        delta = -delta;
    }
    (neutral * Quat::from_scaled_axis(delta.to_scaled_axis() * k)).normalize()
}

/// What one line contributes this frame: per bone, the generated local transform (intensity
/// applied) and the weight to apply it with.
struct LineTarget {
    locals: Vec<Transform>,
    weight: f32,
    /// During the blend-in: the pose the line started from and how far the base has moved
    /// from it to the neutral pose (0..1).
    from: Option<(Arc<Vec<Transform>>, f32)>,
}

fn line_target(
    p: &Playback,
    binding: &RigBinding,
    map: &RigMap,
    neutral: &[Transform],
    intensity: f32,
    weight: f32,
    settings: &GestureSettings,
) -> Option<LineTarget> {
    let s = p.pose.as_ref()?;
    let generated = binding.pose(&p.clip.skeleton, &s.rotations, s.root_height as f32, 1.0, map);
    let locals = generated
        .iter()
        .zip(neutral)
        .map(|(g, n)| Transform {
            translation: n.translation.lerp(g.translation, intensity),
            rotation: scale_about(n.rotation, g.rotation, intensity),
            scale: g.scale,
        })
        .collect();
    let from = p
        .from_pose
        .clone()
        .filter(|_| p.stop_at.is_none() && p.time < settings.blend_in)
        .map(|f| (f, p.time / settings.blend_in));
    Some(LineTarget { locals, weight: (weight * p.weight(settings)).clamp(0.0, 1.0), from })
}

/// Writes bone transforms of every bound speaker. Per bone the base is the game's own
/// animation when something animated the bone this frame (its transform is not what we wrote
/// last), else the pose the line started from (during its blend-in), else the neutral pose
/// (the idle pose, or the rest pose with `idle_pose` off). The line's pose, scaled by the
/// layer's intensity about the neutral pose, is blended over that base by the layer's weight
/// and the line's blend envelope; joints outside the layer's mask are left to the game.
#[allow(clippy::type_complexity)]
fn write_poses(
    time: Res<Time>,
    settings: Res<GestureSettings>,
    skeleton: Option<Res<ModelSkeleton>>,
    mut speakers: Query<
        (&mut SpeakerState, Option<&FadingLine>, &RigMap, &mut RigBinding, Option<&GestureLayer>),
        With<Speaker>,
    >,
    mut bones: Query<&mut Transform, Without<Speaker>>,
) {
    let Some(skeleton) = skeleton else { return };
    let now = time.elapsed_secs();
    let default_layer = GestureLayer::default();
    for (mut state, fading, map, mut binding, layer) in &mut speakers {
        let layer = layer.unwrap_or(&default_layer);
        let mask = layer.mask.resolve(&skeleton.0);
        let neutral: Vec<Transform> = if settings.idle_pose {
            binding.pose(&skeleton.0, &idle_rotations(&skeleton.0, now), binding.model_root_height, 1.0, map)
        } else {
            binding.bones.iter().map(|b| b.rest_local).collect()
        };
        // A new line takes a snapshot of where the bones are, to blend from.
        if let SpeakerState::Playing(p) = &mut *state
            && p.from_pose.is_none()
        {
            p.from_pose = Some(Arc::new(
                binding.bones.iter().map(|b| bones.get(b.entity).map_or(b.rest_local, |t| *t)).collect(),
            ));
        }
        let target = match (&*state, fading) {
            (SpeakerState::Playing(p), _) => {
                line_target(p, &binding, map, &neutral, layer.intensity, layer.weight, &settings)
            }
            (_, Some(f)) => line_target(&f.0, &binding, map, &neutral, layer.intensity, layer.weight, &settings),
            _ => None,
        };
        let root_bone = binding.root_bone;
        for (i, b) in binding.bones.iter_mut().enumerate() {
            let Some(j) = b.joint else { continue };
            let Ok(mut t) = bones.get_mut(b.entity) else { continue };
            let animated = b.last_written.is_some_and(|w| w != *t);
            let masked = mask.get(j).copied().unwrap_or(false);
            let out = match &target {
                Some(line) if masked => {
                    // The base itself moves from the starting pose to the neutral one over the
                    // blend-in, so a partial weight never jumps when the blend-in ends.
                    let base = match &line.from {
                        _ if animated => *t,
                        Some((from, u)) => {
                            let f = from.get(i).copied().unwrap_or(neutral[i]);
                            Transform {
                                translation: f.translation.lerp(neutral[i].translation, *u),
                                rotation: f.rotation.slerp(neutral[i].rotation, *u),
                                scale: f.scale,
                            }
                        }
                        None => neutral[i],
                    };
                    let g = line.locals[i];
                    let translation = if Some(i) == root_bone {
                        base.translation.lerp(g.translation, line.weight)
                    } else {
                        base.translation
                    };
                    Transform { translation, rotation: base.rotation.slerp(g.rotation, line.weight), scale: t.scale }
                }
                // Nothing of ours drives it now: the game's animation keeps it, else the
                // neutral pose holds it.
                _ if animated => continue,
                _ if settings.idle_pose || b.last_written.is_some() => Transform { scale: t.scale, ..neutral[i] },
                _ => continue,
            };
            if *t != out {
                *t = out;
            }
            b.last_written = Some(out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::envelope;

    #[test]
    fn the_envelope_blends_in_holds_and_blends_out_from_the_end_or_the_stop() {
        let w = |t, stop| envelope(t, 4.0, stop, 0.5, 1.0);
        assert_eq!((w(0.0, None), w(0.25, None), w(0.5, None), w(3.0, None)), (0.0, 0.5, 1.0, 1.0));
        assert_eq!((w(4.5, None), w(5.0, None), w(6.0, None)), (0.5, 0.0, 0.0));
        // Stopped at 2 s: out from there, not from the line's end.
        assert_eq!((w(2.0, Some(2.0)), w(2.5, Some(2.0)), w(3.5, Some(2.0))), (1.0, 0.5, 0.0));
        // Stopped during its blend-in at 0.25 s: it fades from the half weight it reached.
        assert_eq!((w(0.25, Some(0.25)), w(0.75, Some(0.25))), (0.5, 0.5));
        // No blend times: a step in and out.
        assert_eq!((envelope(0.0, 4.0, None, 0.0, 0.0), envelope(4.01, 4.0, None, 0.0, 0.0)), (1.0, 0.0));
    }
}
