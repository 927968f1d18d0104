//! The procedural gesture teacher: motion on the canonical skeleton (fingers included) whose
//! beats follow the speech and whose style follows the persona. Beat strokes land on speech
//! onsets with an amplitude from the local energy; posture, handedness, palm orientation, head
//! nods, finger curl, sway, weight shifts and occasional steps (with planted feet solved by
//! two-bone IK) come from the persona. Deterministic for a given seed.

use persona_gestor_model::noise::Xoshiro;
use persona_gestor_motion::contact::{Leg, find_legs, solve_two_bone};
use persona_gestor_motion::onset::{OnsetConfig, detect_onsets};
use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::{Pose, Quat, Skeleton};

use super::personas::Persona;

/// Frame rate the teacher animates at (the pipeline downsamples by 3 to 20 fps).
pub const TEACHER_FPS: f64 = 60.0;

/// Share of the would-be steps at long pauses the teacher takes: a persona with a step chance
/// of 0.3 steps in about one pause of 3 s in five, and one of 0.02 almost never.
pub const STEP_KEEP: f64 = 0.05;

/// Raised-cosine bump of half-width `w` centred on `c`.
fn bump(t: f64, c: f64, w: f64) -> f64 {
    let u = (t - c) / w;
    if u.abs() >= 1.0 { 0.0 } else { 0.5 * (1.0 + (std::f64::consts::PI * u).cos()) }
}

/// A gesture unit whose stroke ends on `apex`: rise over `stroke` seconds, hold briefly, then
/// retract more slowly, so the hand is still (a kinematic beat) on the speech beat.
fn unit(t: f64, apex: f64, stroke: f64) -> f64 {
    let hold = 0.12;
    if t <= apex {
        smoothstep(1.0 - (apex - t) / stroke)
    } else if t <= apex + hold {
        1.0
    } else {
        1.0 - smoothstep((t - apex - hold) / (1.5 * stroke))
    }
}

fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

#[derive(Debug, Clone, Copy)]
enum Hand {
    Left,
    Right,
    Both,
}

struct Beat {
    time: f64,
    amp: f64,
    hand: Hand,
    stressed: bool,
}

struct Step {
    start: f64,
    dur: f64,
    delta: [f64; 2],
    yaw: f64,
    lead: usize,
}

/// RMS energy per teacher frame over the recording's noise floor, normalised to a maximum of
/// 1 and lightly smoothed. The floor is twice the quietest frame's RMS, taken out in power when
/// it is within 34 dB of the loudest frame's (where the teacher's beat threshold, a tenth of the
/// loudest, comes within reach): a real recording's hiss, hum or room then
/// no longer reads as quiet speech with beats in it, and synthetic speech, whose quietest
/// frames are digital silence or all but, keeps its plain RMS (the corpus does not change).
fn energy(samples: &[f32], sr: f64, frames: usize) -> Vec<f64> {
    let win = (0.03 * sr) as usize;
    let mut e: Vec<f64> = (0..frames)
        .map(|f| {
            let c = (f as f64 / TEACHER_FPS * sr) as usize;
            let (lo, hi) = (c.saturating_sub(win / 2), (c + win / 2).min(samples.len()));
            if hi <= lo {
                0.0
            } else {
                (samples[lo..hi].iter().map(|&s| f64::from(s) * f64::from(s)).sum::<f64>() / (hi - lo) as f64).sqrt()
            }
        })
        .collect();
    let floor = 2.0 * e.iter().copied().fold(f64::INFINITY, f64::min);
    let loudest = e.iter().copied().fold(0.0, f64::max);
    if floor.is_finite() && floor > 0.02 * loudest {
        e.iter_mut().for_each(|v| *v = (*v * *v - floor * floor).max(0.0).sqrt());
    }
    let max = e.iter().copied().fold(1e-9, f64::max);
    e.iter_mut().for_each(|v| *v /= max);
    persona_gestor_motion::metrics::gaussian_smooth(&e, 2.0)
}

/// Motion for 16 kHz speech `samples` in the style of `persona`, at [`TEACHER_FPS`].
pub fn teach(samples: &[f32], persona: &Persona, seed: u64) -> (Skeleton, Vec<Pose>) {
    let s = Skeleton::canonical_humanoid(true);
    let sr = 16_000.0;
    let seconds = samples.len() as f64 / sr;
    let frames = ((seconds * TEACHER_FPS).ceil() as usize).max(2);
    let mut rng = Xoshiro::new(seed);
    let mut keep = Xoshiro::new(seed ^ 0x57E9_5EED);
    let en = energy(samples, sr, frames);
    let at = |t: f64| en[((t * TEACHER_FPS) as usize).min(frames - 1)];

    // Beats: onsets with enough energy, at least the persona's gap apart.
    let mut beats: Vec<Beat> = Vec::new();
    for t in detect_onsets(samples, sr as u32, &OnsetConfig::default()) {
        let e = at(t);
        if e < 0.1 || beats.last().is_some_and(|b| t - b.time < persona.beat_gap) {
            continue;
        }
        let r = rng.uniform();
        let hand = if r < persona.two_handed {
            Hand::Both
        } else if rng.uniform() < persona.right_handed {
            Hand::Right
        } else {
            Hand::Left
        };
        let amp = persona.amplitude * (0.5 + 0.5 * e) * (0.85 + 0.3 * rng.uniform());
        beats.push(Beat { time: t, amp, hand, stressed: e > 0.6 });
    }

    // Steps at long pauses; weight shifts every few seconds.
    let mut steps: Vec<Step> = Vec::new();
    let mut quiet = 0.0;
    // `f` is the frame number (the time `t` comes from it); `en` has one value per frame.
    #[allow(clippy::needless_range_loop)]
    for f in 0..frames {
        let t = f as f64 / TEACHER_FPS;
        quiet = if en[f] < 0.08 { quiet + 1.0 / TEACHER_FPS } else { 0.0 };
        let free = steps.last().is_none_or(|st| t > st.start + st.dur + 0.5);
        // Each frame of a long pause may start a step; one in STEP_KEEP of those that would
        // have is kept, on a stream of its own, so a take that never stepped before is
        // unchanged (the first session of the corpus is byte-identical) and a pause of several
        // seconds no longer almost always ends in a step.
        if quiet > 0.5 && free && t + 0.8 < seconds && rng.uniform() < persona.step * 0.1 && keep.uniform() < STEP_KEEP
        {
            let ang = rng.uniform() * std::f64::consts::TAU;
            let d = 0.12 + 0.08 * rng.uniform();
            steps.push(Step {
                start: t,
                dur: 0.8,
                delta: [d * ang.sin(), d * ang.cos()],
                yaw: 0.3 * (rng.uniform() - 0.5),
                lead: usize::from(rng.uniform() < 0.5),
            });
            quiet = 0.0;
        }
    }
    let mut shifts: Vec<(f64, f64)> = Vec::new();
    let mut t = 1.0 + 2.0 * rng.uniform();
    while t < seconds {
        shifts.push((t, if shifts.len().is_multiple_of(2) { 1.0 } else { -1.0 } * (0.02 + 0.015 * rng.uniform())));
        t += 2.5 + 3.0 * rng.uniform();
    }

    let j = |n: &str| s.index(n);
    let legs = find_legs(&s).unwrap_or_else(|| unreachable!("the canonical skeleton has legs"));
    let rest = s.forward_kinematics(&s.rest_pose());
    let mut anchors: [Vec3; 2] = [rest.positions[legs[0].ankle], rest.positions[legs[1].ankle]];
    let phase = rng.uniform() * std::f64::consts::TAU;
    let mut poses = Vec::with_capacity(frames);
    let (mut root_xz, mut yaw) = ([0.0f64, 0.0f64], 0.0f64);
    // `f` is the frame number (the time `t` comes from it); `en` has one value per frame.
    #[allow(clippy::needless_range_loop)]
    for f in 0..frames {
        let t = f as f64 / TEACHER_FPS;
        let mut p = s.rest_pose();
        let set = |p: &mut Pose, name: &str, q: Quat| {
            if let Some(i) = j(name) {
                p.rotations[i] = q * p.rotations[i];
            }
        };
        // Posture, sway and energy lean.
        let sway = (std::f64::consts::TAU * persona.sway * t + phase).sin();
        set(&mut p, "Spine", Quat::about(0, persona.lean * 0.5 + 0.04 * en[f]));
        set(&mut p, "Spine1", Quat::about(2, 0.02 * sway) * Quat::about(0, persona.lean * 0.5));
        set(&mut p, "Spine3", Quat::about(1, 0.03 * (0.7 * std::f64::consts::TAU * persona.sway * t).sin()));
        // Arms at rest, then beats.
        let mut raise = [0.0; 2];
        let mut flex = [0.0; 2];
        let mut nod = 0.0;
        let mut open = 0.0f64;
        for b in &beats {
            let g = unit(t, b.time, persona.stroke);
            if g <= 0.0 {
                continue;
            }
            let (l, r) = match b.hand {
                Hand::Left => (1.0, 0.0),
                Hand::Right => (0.0, 1.0),
                Hand::Both => (0.8, 0.8),
            };
            raise[0] += l * b.amp * g;
            raise[1] += r * b.amp * g;
            flex[0] += l * (0.4 + b.amp) * g;
            flex[1] += r * (0.4 + b.amp) * g;
            open = open.max(g);
            if b.stressed {
                nod += persona.nod * bump(t, b.time + 0.05, 0.2);
            }
        }
        for (k, (side, sx)) in [("Left", 1.0), ("Right", -1.0)].into_iter().enumerate() {
            let down = -1.25 * sx + 0.6 * raise[k] * sx;
            set(&mut p, &format!("{side}Arm"), Quat::about(1, -0.55 * raise[k] * sx) * Quat::about(2, down));
            set(
                &mut p,
                &format!("{side}ForeArm"),
                Quat::about(0, persona.palm * (0.3 + 0.7 * open) * sx) * Quat::about(1, -(0.3 + flex[k]) * sx),
            );
            set(&mut p, &format!("{side}Hand"), Quat::about(2, 0.15 * raise[k] * sx));
            let curl = persona.curl * (1.0 - 0.6 * open);
            for finger in ["Thumb", "Index", "Middle", "Ring", "Pinky"] {
                for n in 1..=3 {
                    let c = if finger == "Thumb" { 0.5 * curl } else { curl };
                    set(&mut p, &format!("{side}Hand{finger}{n}"), Quat::about(2, -c * sx));
                }
            }
        }
        set(&mut p, "Head", Quat::about(0, nod + 0.03 * sway) * Quat::about(1, 0.05 * (0.4 * t + phase).sin()));
        // Root: weight shifts (lateral) and steps (translation and yaw); feet stay planted.
        let shift: f64 =
            shifts.iter().map(|&(t0, a)| a * (smoothstep((t - t0) / 1.0) - smoothstep((t - t0 - 1.5) / 1.0))).sum();
        let mut xz = root_xz;
        let mut cur_yaw = yaw;
        for st in &steps {
            let u = (t - st.start) / st.dur;
            if (0.0..1.0).contains(&u) {
                let w = smoothstep(u);
                xz = [root_xz[0] + st.delta[0] * w, root_xz[1] + st.delta[1] * w];
                cur_yaw = yaw + st.yaw * w;
                // The lead foot swings in the first half, the other in the second.
                for (k, anchor) in anchors.iter_mut().enumerate() {
                    let (a, b) = if k == st.lead { (0.0, 0.5) } else { (0.5, 1.0) };
                    let v = ((u - a) / (b - a)).clamp(0.0, 1.0);
                    let target = rest.positions[legs[k].ankle];
                    let heading = Quat::about(1, yaw + st.yaw);
                    let goal = heading.rotate(target);
                    let goal = [goal[0] + root_xz[0] + st.delta[0], goal[1], goal[2] + root_xz[1] + st.delta[1]];
                    let lift = 0.06 * (std::f64::consts::PI * v).sin();
                    if v > 0.0 && v < 1.0 {
                        let sv = smoothstep(v);
                        *anchor = [
                            anchor[0] + (goal[0] - anchor[0]) * sv,
                            target[1] + lift,
                            anchor[2] + (goal[2] - anchor[2]) * sv,
                        ];
                    } else if v >= 1.0 {
                        *anchor = goal;
                    }
                }
            } else if u >= 1.0 && u < 1.0 + 1.0 / (st.dur * TEACHER_FPS) {
                root_xz = [root_xz[0] + st.delta[0], root_xz[1] + st.delta[1]];
                yaw += st.yaw;
                xz = root_xz;
                cur_yaw = yaw;
            }
        }
        let heading = Quat::about(1, cur_yaw);
        let lateral = heading.rotate([shift, 0.0, 0.0]);
        p.translations[0] =
            [xz[0] + lateral[0], rest.positions[0][1] - 0.015 - 0.01 * shift.abs() / 0.035, xz[1] + lateral[2]];
        p.rotations[0] = heading * Quat::about(2, -0.8 * shift) * p.rotations[0];
        for (k, leg) in legs.iter().enumerate() {
            plant(&s, &mut p, leg, anchors[k], heading);
        }
        poses.push(p);
    }
    (s, poses)
}

/// Puts the ankle at `anchor` with IK and keeps the foot flat, facing the heading.
fn plant(s: &Skeleton, p: &mut Pose, leg: &Leg, anchor: Vec3, heading: Quat) {
    solve_two_bone(s, p, leg, anchor);
    let w = s.forward_kinematics(p);
    if let Some(parent) = s.joints[leg.ankle].parent {
        p.rotations[leg.ankle] = (w.rotations[parent].conj() * heading).normalized();
    }
}
