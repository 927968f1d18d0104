//! The foot check: each frame, which feet of a playing speaker are planted and how fast a
//! planted foot slides ([`FootSkate`], and the `persona_gestor/skate_speed` diagnostic), with
//! the helpers it and the engine's foot lock share ([`analyse_feet`], [`bake_foot_lock`]).

use bevy::diagnostic::{Diagnostic, DiagnosticPath, Diagnostics, RegisterDiagnostic};
use bevy::prelude::*;
use persona_gestor_motion::contact::{ContactConfig, Leg, estimate_floor, find_legs, foot_lock, world_positions};
use persona_gestor_motion::{ClipFrame, MotionClip, Skeleton};

use crate::rig::{RigBinding, RigMap};
use crate::sets::GestureSystems;
use crate::settings::{GestureSettings, check_base};
use crate::speaker::{JobId, Speaker, SpeakerState};

/// Measures foot contact and skating of every playing speaker, in [`GestureSystems::FootCheck`]
/// (`PostUpdate`, after the pose is written).
///
/// It makes every [`Speaker`] carry a [`FootSkate`] readout and records the
/// `persona_gestor/skate_speed` diagnostic ([`SKATE_SPEED`]). Disabled, speakers carry no
/// `FootSkate` (the debug panel shows no skate meter) and the diagnostic is never measured; the
/// motion itself is unchanged, and the foot lock ([`GestureSettings::foot_lock`], baked into a
/// line by the engine) still applies.
#[derive(Debug, Clone, Copy, Default)]
pub struct GestureFootCheckPlugin;

impl Plugin for GestureFootCheckPlugin {
    fn build(&self, app: &mut App) {
        app.register_required_components::<Speaker, FootSkate>()
            .register_diagnostic(Diagnostic::new(SKATE_SPEED))
            .add_systems(PostUpdate, check_feet.in_set(GestureSystems::FootCheck));
    }

    fn finish(&self, app: &mut App) {
        check_base(app, "GestureFootCheckPlugin");
    }
}

/// Diagnostic: the fastest planted-foot speed over all speakers this frame, m/s.
pub const SKATE_SPEED: DiagnosticPath = DiagnosticPath::const_new("persona_gestor/skate_speed");

/// Per-frame foot contact and skating of a speaker (metres, m/s). Every [`Speaker`] carries one
/// while [`GestureFootCheckPlugin`] is added; it starts over when a line starts playing.
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
pub struct FootSkate {
    /// Left, right foot planted.
    pub contact: [bool; 2],
    /// Horizontal speed of the fastest planted foot this frame, m/s.
    pub skate_speed: f32,
    /// Exponential moving average of `skate_speed` over about a second.
    pub mean_skate_speed: f32,
    /// Frames of the current line in which a planted foot skated.
    pub skating_frames: u32,
    /// Frames of the current line.
    pub frames: u32,
    /// The line measured.
    #[reflect(ignore)]
    job: Option<JobId>,
    /// Its legs and floor (from its first chunk).
    #[reflect(ignore)]
    feet: Option<FeetInfo>,
    #[reflect(ignore)]
    last_feet: Option<[Vec3; 2]>,
}

impl FootSkate {
    /// Share of frames with a skating planted foot in the current line.
    pub fn ratio(&self) -> f32 {
        if self.frames == 0 { 0.0 } else { self.skating_frames as f32 / self.frames as f32 }
    }
}

/// Runs the motion crate's foot lock over a whole clip (only leg rotations change).
pub(crate) fn bake_foot_lock(skeleton: &Skeleton, fps: f64, frames: Vec<ClipFrame>) -> Vec<ClipFrame> {
    let mut clip = MotionClip { skeleton: skeleton.clone(), fps, frames };
    let Some(legs) = find_legs(&clip.skeleton) else { return clip.frames };
    let poses = clip.to_poses(Default::default());
    let locked = foot_lock(&clip.skeleton, &poses, &legs, clip.fps, &ContactConfig::default(), 2);
    for (frame, pose) in clip.frames.iter_mut().zip(locked) {
        for leg in &legs {
            for j in [leg.hip, leg.knee, leg.ankle] {
                frame.rotations[j] = pose.rotations[j];
            }
        }
    }
    clip.frames
}

/// The legs of a clip's skeleton and the floor its feet stand on (for the skate check).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FeetInfo {
    /// Left and right leg chains.
    pub legs: [Leg; 2],
    /// Floor height in skeleton units.
    pub floor: f64,
}

/// Finds the legs and estimates the floor from the frames of a line's first chunk.
pub(crate) fn analyse_feet(skeleton: &Skeleton, fps: f64, frames: &[ClipFrame]) -> Option<FeetInfo> {
    let legs = find_legs(skeleton)?;
    let clip = MotionClip { skeleton: skeleton.clone(), fps, frames: frames.to_vec() };
    let pos = world_positions(skeleton, &clip.to_poses(Default::default()));
    let floor = estimate_floor(&pos, &legs);
    Some(FeetInfo { legs, floor })
}

/// Speakers with what the foot check reads and the skate readout it writes.
type FootSpeakers<'w, 's> = Query<
    'w,
    's,
    (&'static SpeakerState, &'static Transform, &'static RigMap, Option<&'static RigBinding>, &'static mut FootSkate),
    With<Speaker>,
>;

/// Most frames the floor is estimated from when a line starts (10 s at 20 fps): the work of a
/// line's first frame must not grow with the line.
const FLOOR_FRAMES: usize = 200;

/// Foot contact and skate speed of each playing speaker, in metres and m/s.
fn check_feet(
    settings: Res<GestureSettings>,
    time: Res<Time>,
    mut speakers: FootSpeakers,
    mut diagnostics: Diagnostics,
) {
    let dt = time.delta_secs();
    let mut fastest = 0.0f32;
    for (state, tf, map, binding, mut skate) in &mut speakers {
        let SpeakerState::Playing(p) = state else { continue };
        if skate.job != Some(p.job) {
            // A new line: the readout starts over, with the legs and floor of its first chunk
            // (a baked line's first chunk is the whole line: its first seconds are enough).
            let first = &p.clip.frames[..p.first_chunk.min(p.clip.len()).min(FLOOR_FRAMES)];
            let feet = analyse_feet(&p.clip.skeleton, p.clip.fps, first);
            *skate = FootSkate { job: Some(p.job), feet, ..FootSkate::default() };
        }
        let Some(s) = &p.pose else { continue };
        let upm = map.model_units_per_metre.max(1e-6);
        let (now, contact) = {
            let Some(feet) = &skate.feet else { continue };
            let mut pose = p.clip.skeleton.rest_pose();
            pose.rotations.clone_from(&s.rotations);
            if let Some(root) = pose.translations.first_mut() {
                *root = [0.0, s.root_height, 0.0];
            }
            let world = p.clip.skeleton.forward_kinematics(&pose).positions;
            let to_world_scale = binding.map_or(1.0 / upm, |b| b.scale);
            let mut now = [Vec3::ZERO; 2];
            let mut contact = [false; 2];
            for (k, leg) in feet.legs.iter().enumerate() {
                let lowest = leg.contacts.iter().filter_map(|&j| world.get(j)).map(|p| p[1]).fold(f64::MAX, f64::min);
                contact[k] = ((lowest - feet.floor) as f32 / upm) < settings.contact_height;
                let Some(a) = world.get(leg.ankle) else { continue };
                let local = map.model_to_character * Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32) * to_world_scale;
                now[k] = tf.transform_point(local);
            }
            (now, contact)
        };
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
