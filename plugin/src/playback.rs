//! Playback: the line's clock (audio is the master when it plays), blend weights, root motion,
//! bone poses and the foot-skate check.

use bevy::diagnostic::{Diagnostics, DiagnosticPath};
use bevy::prelude::*;
use persona_gestor_motion::Quat as MQuat;

use crate::audio::DialogueAudio;
use crate::rig::{RigBinding, RigMap};
use crate::settings::GestureSettings;
use crate::speaker::{FootSkate, PlaybackFinished, Speaker, SpeakerState};

/// Diagnostic: the fastest planted-foot speed over all speakers this frame, m/s.
pub const SKATE_SPEED: DiagnosticPath = DiagnosticPath::const_new("persona_gestor/skate_speed");

/// Marks a speaker whose rig must return to rest this frame.
#[derive(Component, Debug, Clone, Copy, Default)]
pub struct ResetPose;

/// Blend weight at `t` seconds into a line of `duration` seconds.
pub fn blend_weight(t: f32, duration: f32, blend_in: f32, blend_out: f32) -> f32 {
    let w_in = if blend_in > 0.0 { (t / blend_in).clamp(0.0, 1.0) } else { 1.0 };
    let w_out = if t <= duration { 1.0 } else if blend_out > 0.0 { (1.0 - (t - duration) / blend_out).clamp(0.0, 1.0) } else { 0.0 };
    w_in.min(w_out)
}

/// Advances each line's clock, integrates root motion and ends finished lines.
pub(crate) fn advance_playback(
    mut commands: Commands,
    time: Res<Time>,
    settings: Res<GestureSettings>,
    audio: Option<Res<DialogueAudio>>,
    mut speakers: Query<(Entity, &mut SpeakerState, &mut Transform, &RigMap, Option<&RigBinding>, &mut FootSkate), With<Speaker>>,
    mut finished: MessageWriter<PlaybackFinished>,
) {
    let dt = time.delta_secs();
    for (entity, mut state, mut tf, map, binding, mut skate) in &mut speakers {
        let SpeakerState::Playing(p) = &mut *state else { continue };
        p.time += dt;
        if let (Some(id), Some(a)) = (p.audio, &audio) {
            // While its audio plays, the audio clock leads so lips and hands stay in sync.
            if let Some(Some(pos)) = a.with(|out| out.position(id)) {
                p.time = pos as f32;
            }
        }
        let duration = p.clip.duration() as f32;
        p.pose = p.clip.sample(f64::from(p.time.min(duration)));
        if p.root_motion && p.time <= duration {
            if let Some(s) = &p.pose {
                let w = blend_weight(p.time, duration, settings.blend_in, settings.blend_out);
                let scale = binding.map_or(1.0 / map.model_units_per_metre, |b| b.scale);
                // Yaw first, then move along the new heading (the motion crate's integration).
                tf.rotation = (tf.rotation * Quat::from_rotation_y(s.yaw_rate as f32 * dt * w)).normalize();
                let v = map.model_to_character * Vec3::new(s.velocity[0] as f32, 0.0, s.velocity[1] as f32);
                let step = tf.rotation * v * (dt * w * scale);
                tf.translation += step;
            }
        }
        if p.time >= duration + settings.blend_out {
            if let (Some(id), Some(a)) = (p.audio, &audio) {
                a.with(|out| out.stop(id));
            }
            let ev = PlaybackFinished { entity, job: p.job };
            *state = SpeakerState::Idle;
            skate.last_feet = None;
            finished.write(ev.clone());
            commands.trigger(ev);
            commands.entity(entity).insert(ResetPose);
        }
    }
}

/// A relaxed standing pose on the model skeleton: arms down, elbows soft, a slow breathing sway.
pub fn idle_rotations(skeleton: &persona_gestor_motion::Skeleton, time: f32) -> Vec<MQuat> {
    let mut r = vec![MQuat::IDENTITY; skeleton.len()];
    let sway = f64::from(time * 0.8).sin();
    for (i, j) in skeleton.joints.iter().enumerate() {
        r[i] = match j.name.as_str() {
            "LeftArm" => MQuat::about(2, -1.2),
            "RightArm" => MQuat::about(2, 1.2),
            "LeftForeArm" => MQuat::about(1, 0.25),
            "RightForeArm" => MQuat::about(1, -0.25),
            "Spine1" => MQuat::about(0, 0.015 * sway),
            "Spine2" => MQuat::about(2, 0.01 * sway),
            "Head" => MQuat::about(0, 0.02 * sway),
            _ => MQuat::IDENTITY,
        };
    }
    r
}

/// Writes bone transforms for every playing speaker, the idle pose for idle ones (when
/// enabled), and rest poses for those that finished with the idle pose off.
pub(crate) fn write_poses(
    mut commands: Commands,
    time: Res<Time>,
    settings: Res<GestureSettings>,
    skeleton: Option<Res<crate::jobs::ModelSkeleton>>,
    speakers: Query<(Entity, &SpeakerState, &RigMap, &RigBinding, Has<ResetPose>), With<Speaker>>,
    mut bones: Query<&mut Transform, Without<Speaker>>,
) {
    let now = time.elapsed_secs();
    for (entity, state, map, binding, reset) in &speakers {
        let locals = match (state, &skeleton) {
            (SpeakerState::Playing(p), _) => {
                let duration = p.clip.duration() as f32;
                let Some(s) = &p.pose else { continue };
                let w = blend_weight(p.time, duration, settings.blend_in, settings.blend_out);
                if settings.idle_pose {
                    let idle = idle_rotations(&p.clip.skeleton, now);
                    let rot: Vec<MQuat> = idle.iter().zip(&s.rotations).map(|(a, b)| a.slerp(*b, f64::from(w))).collect();
                    let height = binding.model_root_height + (s.root_height as f32 - binding.model_root_height) * w;
                    binding.pose(&p.clip.skeleton, &rot, height, 1.0, map)
                } else {
                    binding.pose(&p.clip.skeleton, &s.rotations, s.root_height as f32, w, map)
                }
            }
            (_, Some(sk)) if settings.idle_pose => binding.pose(&sk.0, &idle_rotations(&sk.0, now), binding.model_root_height, 1.0, map),
            _ if reset => binding.bones.iter().map(|b| b.rest_local).collect(),
            _ => continue,
        };
        for (b, local) in binding.bones.iter().zip(locals) {
            if let Ok(mut t) = bones.get_mut(b.entity) {
                t.translation = local.translation;
                t.rotation = local.rotation;
            }
        }
        if reset {
            commands.entity(entity).remove::<ResetPose>();
        }
    }
}

/// Foot contact and skate speed of each playing speaker, in metres and m/s.
pub(crate) fn check_feet(
    settings: Res<GestureSettings>,
    time: Res<Time>,
    mut speakers: Query<(&SpeakerState, &Transform, &RigMap, Option<&RigBinding>, &mut FootSkate), With<Speaker>>,
    mut diagnostics: Diagnostics,
) {
    let dt = time.delta_secs();
    let mut fastest = 0.0f32;
    for (state, tf, map, binding, mut skate) in &mut speakers {
        let SpeakerState::Playing(p) = state else { continue };
        let (Some(feet), Some(s)) = (&p.feet, &p.pose) else { continue };
        let mut pose = p.clip.skeleton.rest_pose();
        pose.rotations.clone_from(&s.rotations);
        pose.translations[0] = [0.0, s.root_height, 0.0];
        let world = p.clip.skeleton.forward_kinematics(&pose).positions;
        let upm = map.model_units_per_metre.max(1e-6);
        let to_world_scale = binding.map_or(1.0 / upm, |b| b.scale);
        let mut now = [Vec3::ZERO; 2];
        let mut contact = [false; 2];
        for (k, leg) in feet.legs.iter().enumerate() {
            let lowest = leg.contacts.iter().map(|&j| world[j][1]).fold(f64::MAX, f64::min);
            contact[k] = ((lowest - feet.floor) as f32 / upm) < settings.contact_height;
            let a = world[leg.ankle];
            let local = map.model_to_character * Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32) * to_world_scale;
            now[k] = tf.transform_point(local);
        }
        let mut speed = 0.0f32;
        if let (Some(last), true) = (skate.last_feet, dt > 0.0) {
            for k in 0..2 {
                if contact[k] && skate.contact[k] {
                    let d = now[k] - last[k];
                    speed = speed.max(Vec2::new(d.x, d.z).length() / dt);
                }
            }
        }
        skate.contact = contact;
        skate.skate_speed = speed;
        skate.mean_skate_speed += (speed - skate.mean_skate_speed) * (dt / 1.0).min(1.0);
        skate.frames += 1;
        skate.skating_frames += u32::from(speed > settings.skate_speed);
        skate.last_feet = Some(now);
        fastest = fastest.max(speed);
    }
    diagnostics.add_measurement(&SKATE_SPEED, || f64::from(fastest));
}
