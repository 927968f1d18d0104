//! Script cues: the gestures a line asks for on a word (point, shrug, nod, head shake, open
//! palms, wave, count, emphasis beat, rest), as key clips on the canonical skeleton with the
//! joints each one constrains. [`cue_spans`] turns a line's cues into the feature-space
//! targets ([`ChannelSpan`]) the sampler is steered towards, eased in before the cue's apex and
//! out after its hold, so the speech gestures carry on around it and on the other joints.
//!
//! Angles follow the canonical skeleton (Y up, facing +Z, arms along ±X in the rest pose):
//! X turns the head down (a nod) and the spine forward; Y turns the head left and swings an
//! arm forward; Z lowers an arm from the T-pose and curls a finger.

use std::f64::consts::{PI, TAU};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::MotionError;
use crate::features::MotionPipeline;
use crate::rotation::{Quat, Vec3, cross, dot, norm, scale};
use crate::steer::ChannelSpan;

/// Longest ease-in or ease-out accepted, seconds.
pub const MAX_EASE: f64 = 1.0;
/// Longest hold accepted, seconds (a rest through a long pause holds that long).
pub const MAX_HOLD: f64 = 600.0;
/// Ease-in and ease-out of a cue that names none, seconds.
pub const DEFAULT_EASE: f64 = 0.8;

/// A gesture a script can ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CueKind {
    /// Point with one hand at a direction (the head looks there too).
    Point,
    /// Both forearms up and out, palms up, head tilted.
    Shrug,
    /// Two nods of the head.
    Nod,
    /// The head shaken twice.
    HeadShake,
    /// Both hands forward with open palms up.
    OpenPalms,
    /// One hand raised, waving.
    Wave,
    /// One hand raised in front, fingers extended one by one.
    Count,
    /// Emphasis: a lean in with a small nod.
    Beat,
    /// Arms down at the sides, still (what a pause settles to).
    Rest,
}

impl CueKind {
    /// Every cue, in the order the docs list them.
    pub const ALL: [CueKind; 9] = [
        CueKind::Point,
        CueKind::Shrug,
        CueKind::Nod,
        CueKind::HeadShake,
        CueKind::OpenPalms,
        CueKind::Wave,
        CueKind::Count,
        CueKind::Beat,
        CueKind::Rest,
    ];

    /// Its name in scripts and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            CueKind::Point => "point",
            CueKind::Shrug => "shrug",
            CueKind::Nod => "nod",
            CueKind::HeadShake => "head_shake",
            CueKind::OpenPalms => "open_palms",
            CueKind::Wave => "wave",
            CueKind::Count => "count",
            CueKind::Beat => "beat",
            CueKind::Rest => "rest",
        }
    }

    /// Seconds the key clip lasts after its apex when the cue names no hold.
    pub fn default_hold(self) -> f64 {
        match self {
            CueKind::Point => 0.6,
            CueKind::Shrug => 0.5,
            CueKind::Nod => 0.6,
            CueKind::HeadShake => 1.0,
            CueKind::OpenPalms => 0.6,
            CueKind::Wave => 1.2,
            CueKind::Count => 1.2,
            CueKind::Beat => 0.3,
            CueKind::Rest => 1.0,
        }
    }

    /// The hand it uses when the cue names none.
    fn default_hand(self) -> Hand {
        match self {
            CueKind::Point | CueKind::Wave | CueKind::Count => Hand::Right,
            _ => Hand::Both,
        }
    }
}

impl FromStr for CueKind {
    type Err = MotionError;
    fn from_str(s: &str) -> Result<Self, MotionError> {
        let key = s.trim().to_ascii_lowercase().replace('-', "_");
        let alias = match key.as_str() {
            "shake" | "headshake" => "head_shake",
            "palms" | "openpalms" => "open_palms",
            "emphasis" | "lean" => "beat",
            other => other,
        };
        CueKind::ALL.into_iter().find(|k| k.name() == alias).ok_or_else(|| {
            let names: Vec<&str> = CueKind::ALL.iter().map(|k| k.name()).collect();
            MotionError::Cue(format!("unknown cue `{s}` (known: {})", names.join(", ")))
        })
    }
}

/// Which hand a cue uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Hand {
    /// The character's left.
    Left,
    /// The character's right.
    Right,
    /// Both (cues that are one-handed take the right).
    Both,
}

impl FromStr for Hand {
    type Err = MotionError;
    fn from_str(s: &str) -> Result<Self, MotionError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "left" | "l" => Ok(Hand::Left),
            "right" | "r" => Ok(Hand::Right),
            "both" => Ok(Hand::Both),
            _ => Err(MotionError::Cue(format!("unknown hand `{s}` (left, right or both)"))),
        }
    }
}

/// When a cue's apex falls.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CueTime {
    /// Seconds from the start of the line.
    Seconds(f64),
    /// The start of word `n` (0-based) of the line's transcript timings.
    Word(usize),
}

/// One cue on a line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cue {
    /// Which gesture.
    pub kind: CueKind,
    /// When the key pose is reached.
    pub at: CueTime,
    /// Which hand (the cue's own default when `None`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hand: Option<Hand>,
    /// Where a point aims, in the character's frame (x left, y up, z forward); straight ahead
    /// when `None`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<Vec3>,
    /// Size of the gesture, 0 to 2 (1: as authored).
    #[serde(default = "Cue::unit")]
    pub intensity: f64,
    /// Seconds the key clip lasts after the apex (the cue's default when `None`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hold: Option<f64>,
    /// Seconds of ease-in before the apex and of ease-out after the hold (at most
    /// [`MAX_EASE`]; [`DEFAULT_EASE`] when `None`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ease: Option<f64>,
    /// Seconds of ease-out when they differ from the ease-in (at most [`MAX_EASE`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ease_out: Option<f64>,
    /// Fingers a count reaches (1 to 5; 3 when `None`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<u8>,
}

impl Cue {
    fn unit() -> f64 {
        1.0
    }

    /// `kind` at `seconds`, with every parameter at its default.
    pub fn new(kind: CueKind, seconds: f64) -> Self {
        Self {
            kind,
            at: CueTime::Seconds(seconds),
            hand: None,
            target: None,
            intensity: 1.0,
            hold: None,
            ease: None,
            ease_out: None,
            count: None,
        }
    }

    /// The same cue with `hand`.
    pub fn with_hand(mut self, hand: Hand) -> Self {
        self.hand = Some(hand);
        self
    }

    /// The same cue aimed at `direction` (character frame: x left, y up, z forward).
    pub fn with_target(mut self, direction: Vec3) -> Self {
        self.target = Some(direction);
        self
    }

    /// The same cue at `intensity` (0 to 2).
    pub fn with_intensity(mut self, intensity: f64) -> Self {
        self.intensity = intensity;
        self
    }

    /// The same cue easing out over `seconds` (its ease-in unchanged).
    pub fn with_ease_out(mut self, seconds: f64) -> Self {
        self.ease_out = Some(seconds);
        self
    }

    /// The same cue held `seconds` after its apex.
    pub fn with_hold(mut self, seconds: f64) -> Self {
        self.hold = Some(seconds);
        self
    }

    /// The same cue with `seconds` of ease-in and ease-out.
    pub fn with_ease(mut self, seconds: f64) -> Self {
        self.ease = Some(seconds);
        self
    }

    /// Parses the command line's form `NAME@TIME[:OPTION]...`: TIME in seconds, or `wN` for
    /// word N; options `left` / `right` / `both`, `hold=S`, `ease=S`, `intensity=X`,
    /// `count=N`, `target=X,Y,Z`. E.g. `point@1.2:right`, `nod@w3`, `wave@2:left:hold=1.5`.
    pub fn parse(text: &str) -> Result<Self, MotionError> {
        let bad =
            |why: &str| MotionError::Cue(format!("`{text}`: {why} (NAME@SECONDS[:OPTION]..., e.g. point@1.2:right)"));
        let mut parts = text.split(':');
        let head = parts.next().unwrap_or_default();
        let (name, time) = head.split_once('@').ok_or_else(|| bad("no @TIME"))?;
        let kind: CueKind = name.parse()?;
        let time = time.trim();
        let at = match time.strip_prefix('w') {
            Some(n) => CueTime::Word(n.parse().map_err(|_| bad("a word index is wN, N a whole number"))?),
            None => CueTime::Seconds(time.parse().map_err(|_| bad("the time is not a number"))?),
        };
        let mut cue = Cue { at, ..Cue::new(kind, 0.0) };
        for opt in parts {
            let number = |v: &str| v.trim().parse::<f64>().map_err(|_| bad(&format!("`{opt}` is not a number")));
            match opt.split_once('=') {
                None => cue.hand = Some(opt.parse()?),
                Some(("hold", v)) => cue.hold = Some(number(v)?),
                Some(("ease", v)) => cue.ease = Some(number(v)?),
                Some(("ease_out", v)) => cue.ease_out = Some(number(v)?),
                Some(("intensity", v)) => cue.intensity = number(v)?,
                Some(("count", v)) => cue.count = Some(v.trim().parse().map_err(|_| bad("count is 1 to 5"))?),
                Some(("target", v)) => {
                    let xyz: Vec<f64> = v.split(',').map(number).collect::<Result<_, _>>()?;
                    let [x, y, z] = xyz[..] else { return Err(bad("target is X,Y,Z")) };
                    cue.target = Some([x, y, z]);
                }
                Some((k, _)) => return Err(bad(&format!("unknown option `{k}`"))),
            }
        }
        cue.check()?;
        Ok(cue)
    }

    /// The command line's form of this cue ([`parse`](Self::parse) reads it back).
    pub fn to_arg(&self) -> String {
        let mut s = match self.at {
            CueTime::Seconds(t) => format!("{}@{t}", self.kind.name()),
            CueTime::Word(n) => format!("{}@w{n}", self.kind.name()),
        };
        if let Some(h) = self.hand {
            s += match h {
                Hand::Left => ":left",
                Hand::Right => ":right",
                Hand::Both => ":both",
            };
        }
        if let Some([x, y, z]) = self.target {
            s += &format!(":target={x},{y},{z}");
        }
        if self.intensity != 1.0 {
            s += &format!(":intensity={}", self.intensity);
        }
        if let Some(h) = self.hold {
            s += &format!(":hold={h}");
        }
        if let Some(e) = self.ease {
            s += &format!(":ease={e}");
        }
        if let Some(e) = self.ease_out {
            s += &format!(":ease_out={e}");
        }
        if let Some(c) = self.count {
            s += &format!(":count={c}");
        }
        s
    }

    /// Refuses parameters outside their ranges (and any that is not a finite number).
    pub fn check(&self) -> Result<(), MotionError> {
        let bad = |why: String| Err(MotionError::Cue(format!("{}: {why}", self.kind.name())));
        if let CueTime::Seconds(t) = self.at
            && !(t.is_finite() && t >= 0.0)
        {
            return bad(format!("time {t} s: it must be a finite number of at least 0"));
        }
        if !(self.intensity.is_finite() && (0.0..=2.0).contains(&self.intensity)) {
            return bad(format!("intensity {} outside 0..=2", self.intensity));
        }
        if let Some(h) = self.hold
            && !(h.is_finite() && (0.0..=MAX_HOLD).contains(&h))
        {
            return bad(format!("hold {h} s outside 0..={MAX_HOLD}"));
        }
        for e in [self.ease, self.ease_out].into_iter().flatten() {
            if !(e.is_finite() && e > 0.0 && e <= MAX_EASE) {
                return bad(format!("ease {e} s outside (0, {MAX_EASE}]"));
            }
        }
        if let Some(c) = self.count
            && !(1..=5).contains(&c)
        {
            return bad(format!("count {c} outside 1..=5"));
        }
        if let Some(t) = self.target
            && !(t.iter().all(|v| v.is_finite()) && norm(t) > 1e-6)
        {
            return bad(format!("target {t:?} is not a direction"));
        }
        Ok(())
    }

    /// The apex in seconds: its own, or word `n`'s start in `words` (start times, seconds).
    pub fn seconds(&self, words: Option<&[f64]>) -> Result<f64, MotionError> {
        match self.at {
            CueTime::Seconds(t) => Ok(t),
            CueTime::Word(n) => match words {
                None => {
                    Err(MotionError::Cue(format!("{} on word {n}: the line has no word timings", self.kind.name())))
                }
                Some(w) => w.get(n).copied().ok_or_else(|| {
                    MotionError::Cue(format!("{} on word {n}: the line has {} words", self.kind.name(), w.len()))
                }),
            },
        }
    }

    /// Seconds of ease-in.
    pub fn ease_seconds(&self) -> f64 {
        self.ease.unwrap_or(DEFAULT_EASE)
    }

    /// Seconds of ease-out.
    pub fn ease_out_seconds(&self) -> f64 {
        self.ease_out.unwrap_or(self.ease_seconds())
    }

    /// Seconds held after the apex.
    pub fn hold_seconds(&self) -> f64 {
        self.hold.unwrap_or(self.kind.default_hold())
    }

    /// The local rotations it sets `tau` seconds after its apex (`tau` clamped to the hold),
    /// by joint name on the canonical skeleton.
    pub fn key_pose(&self, tau: f64) -> Vec<(String, Quat)> {
        let tau = tau.clamp(0.0, self.hold_seconds());
        let i = self.intensity;
        let hand = self.hand.unwrap_or(self.kind.default_hand());
        let one = match hand {
            Hand::Left => [("Left", 1.0)],
            Hand::Right | Hand::Both => [("Right", -1.0)],
        };
        let both = [("Left", 1.0), ("Right", -1.0)];
        let mut out: Vec<(String, Quat)> = Vec::new();
        let mut set = |name: String, q: Quat| out.push((name, q));
        let fingers = |set: &mut dyn FnMut(String, Quat), side: &str, sx: f64, curl: [f64; 5]| {
            for (f, c) in ["Thumb", "Index", "Middle", "Ring", "Pinky"].into_iter().zip(curl) {
                for n in 1..=3 {
                    set(format!("{side}Hand{f}{n}"), Quat::about(2, -c * sx));
                }
            }
        };
        match self.kind {
            CueKind::Point => {
                let d = unit(self.target.unwrap_or([0.0, 0.0, 1.0]));
                for (side, sx) in one {
                    // The upper arm turned from its rest direction (±X) onto the target, the
                    // forearm almost straight, the index out and the others curled.
                    let arm = from_to([sx, 0.0, 0.0], d);
                    set(format!("{side}Arm"), slerp_id(arm, i.min(1.0)));
                    set(format!("{side}ForeArm"), Quat::about(1, -0.1 * sx));
                    set(format!("{side}Hand"), Quat::IDENTITY);
                    fingers(&mut set, side, sx, [0.6, 0.0, 1.4, 1.4, 1.4]);
                }
                let yaw = d[0].atan2(d[2]);
                let pitch = -d[1].asin();
                set("Head".into(), Quat::about(1, 0.7 * yaw) * Quat::about(0, 0.5 * pitch));
            }
            CueKind::Shrug => {
                for (side, sx) in both {
                    set(format!("{side}Arm"), Quat::about(1, -0.25 * sx) * Quat::about(2, -1.05 * sx));
                    set(format!("{side}ForeArm"), Quat::about(0, 1.2 * i * sx) * Quat::about(1, -(0.6 + 0.6 * i) * sx));
                    set(format!("{side}Hand"), Quat::about(2, 0.35 * i * sx));
                    fingers(&mut set, side, sx, [0.1; 5]);
                }
                set("Head".into(), Quat::about(2, 0.18 * i) * Quat::about(0, -0.08 * i));
            }
            CueKind::Nod => {
                let hold = self.hold_seconds().max(0.2);
                // Two nods over the hold: down, up, down, up.
                let a = 0.22 * i * (2.0 * PI * tau / hold).sin().powi(2);
                set("Head".into(), Quat::about(0, a));
            }
            CueKind::HeadShake => {
                let hold = self.hold_seconds().max(0.2);
                let a = 0.35 * i * (TAU * 2.0 * tau / hold).sin() * (PI * tau / hold).sin();
                set("Head".into(), Quat::about(1, a));
            }
            CueKind::OpenPalms => {
                for (side, sx) in both {
                    set(format!("{side}Arm"), Quat::about(1, -0.45 * i * sx) * Quat::about(2, -sx));
                    set(format!("{side}ForeArm"), Quat::about(0, 1.1 * sx) * Quat::about(1, -0.9 * sx));
                    set(format!("{side}Hand"), Quat::IDENTITY);
                    fingers(&mut set, side, sx, [0.0; 5]);
                }
            }
            CueKind::Wave => {
                for (side, sx) in one {
                    // Upper arm out and a little up, forearm up, swinging side to side.
                    let swing = 0.35 * i * (TAU * 2.0 * tau).sin();
                    set(format!("{side}Arm"), Quat::about(1, -0.35 * sx) * Quat::about(2, 0.25 * sx));
                    set(format!("{side}ForeArm"), Quat::about(2, (1.35 + swing) * sx));
                    set(format!("{side}Hand"), Quat::IDENTITY);
                    fingers(&mut set, side, sx, [0.0; 5]);
                }
            }
            CueKind::Count => {
                let n = usize::from(self.count.unwrap_or(3).clamp(1, 5));
                let per = self.hold_seconds().max(0.1) / n as f64;
                for (side, sx) in one {
                    set(format!("{side}Arm"), Quat::about(1, -0.9 * sx) * Quat::about(2, -0.9 * sx));
                    set(format!("{side}ForeArm"), Quat::about(0, -0.4 * sx) * Quat::about(2, 1.2 * sx));
                    set(format!("{side}Hand"), Quat::IDENTITY);
                    // Index, middle, ring, pinky, then thumb, one every `per` seconds.
                    let order = [1, 2, 3, 4, 0];
                    let mut curl = [1.4; 5];
                    curl[0] = 0.7;
                    for (k, &f) in order.iter().enumerate().take(n) {
                        let u = ((tau - k as f64 * per) / (0.5 * per)).clamp(0.0, 1.0);
                        curl[f] *= 1.0 - smoothstep(u);
                    }
                    fingers(&mut set, side, sx, curl);
                }
            }
            CueKind::Beat => {
                set("Spine".into(), Quat::about(0, 0.12 * i));
                set("Spine1".into(), Quat::about(0, 0.06 * i));
                set("Head".into(), Quat::about(0, 0.12 * i * (PI * tau / self.hold_seconds().max(0.1)).sin()));
            }
            CueKind::Rest => {
                for (side, sx) in both {
                    // The teacher's arms between beats (its personas' mean palm and curl).
                    set(format!("{side}Arm"), Quat::about(2, -1.25 * sx));
                    set(format!("{side}ForeArm"), Quat::about(0, 0.07 * sx) * Quat::about(1, -0.3 * sx));
                    set(format!("{side}Hand"), Quat::IDENTITY);
                }
            }
        }
        out
    }
}

fn smoothstep(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

fn unit(v: Vec3) -> Vec3 {
    scale(v, 1.0 / norm(v).max(1e-12))
}

/// The shortest rotation taking unit `a` onto unit `b`.
fn from_to(a: Vec3, b: Vec3) -> Quat {
    let c = cross(a, b);
    let s = norm(c);
    let d = dot(a, b);
    if s < 1e-9 {
        // Parallel: none; opposite: half a turn about Y (the arms' swing axis).
        return if d > 0.0 { Quat::IDENTITY } else { Quat::about(1, PI) };
    }
    Quat::from_axis_angle(scale(c, 1.0 / s), s.atan2(d))
}

fn slerp_id(q: Quat, t: f64) -> Quat {
    Quat::IDENTITY.slerp(q, t)
}

/// The weight of a cue at `t` seconds: 0 before `apex − ease_in`, rising smoothly to 1 at
/// the apex, 1 through the hold, falling to 0 over `ease_out` after it. The ramps are cubic
/// (smoothstep): quintic ones, whose second derivative vanishes at the ends too, measured a
/// 10–20 % higher jerk through the ease windows (`cues eval`: they are steeper in the middle).
pub fn cue_weight(t: f64, apex: f64, hold: f64, (ease_in, ease_out): (f64, f64)) -> f64 {
    if t < apex {
        smoothstep(1.0 - (apex - t) / ease_in)
    } else if t <= apex + hold {
        1.0
    } else {
        1.0 - smoothstep((t - apex - hold) / ease_out)
    }
}

/// Targets for `cues` on a line of `frames` frames at the pipeline's rate, one span per cue
/// (word cues resolved against `words`, start times in seconds). A cue whose apex falls
/// outside the line, or that the pipeline cannot express (none of its joints is a feature),
/// is an error; its windows are cut at the line's ends.
pub fn cue_spans(
    pipeline: &MotionPipeline,
    cues: &[Cue],
    frames: usize,
    words: Option<&[f64]>,
) -> Result<Vec<ChannelSpan>, MotionError> {
    let fps = pipeline.config.fps;
    let seconds = frames as f64 / fps;
    cues.iter()
        .map(|cue| {
            cue.check()?;
            let apex = cue.seconds(words)?;
            if apex >= seconds {
                return Err(MotionError::Cue(format!(
                    "{} at {apex:.2} s: the line is {seconds:.2} s long",
                    cue.kind.name()
                )));
            }
            let (hold, ease) = (cue.hold_seconds(), (cue.ease_seconds(), cue.ease_out_seconds()));
            let first = ((apex - ease.0) * fps).ceil().max(0.0) as usize;
            let end = (((apex + hold + ease.1) * fps).floor() as usize + 1).min(frames);
            // The joints of the key pose, each with the channels the pipeline keeps.
            let joints: Vec<usize> = cue
                .key_pose(0.0)
                .iter()
                .map(|(name, _)| pipeline.skeleton.index(name).ok_or_else(|| MotionError::UnknownJoint(name.clone())))
                .collect::<Result<_, _>>()?;
            let mut rows: Vec<Vec<(usize, f32)>> = Vec::with_capacity(end - first);
            let mut weights = Vec::with_capacity(end - first);
            for f in first..end {
                let t = f as f64 / fps;
                let pose = cue.key_pose(t - apex);
                let mut row: Vec<(usize, f32)> = joints
                    .iter()
                    .zip(&pose)
                    .filter_map(|(&j, (_, q))| pipeline.rotation_channels(j, *q))
                    .flatten()
                    .collect();
                row.sort_by_key(|&(c, _)| c);
                rows.push(row);
                weights.push(cue_weight(t, apex, hold, ease) as f32);
            }
            let channels: Vec<usize> = rows.first().map(|r| r.iter().map(|&(c, _)| c).collect()).unwrap_or_default();
            if channels.is_empty() {
                return Err(MotionError::Cue(format!(
                    "{}: none of its joints is a feature of this model",
                    cue.kind.name()
                )));
            }
            let values = rows.into_iter().flat_map(|r| r.into_iter().map(|(_, v)| v)).collect();
            Ok(ChannelSpan { start: first, channels, values, weights })
        })
        .collect()
}

/// A line's script: the cues its sidecar `LINE.cues.json` (beside `LINE.wav`) asks for and
/// the transcript's word timings. The file reads
///
/// ```json
/// { "words": [0.12, 0.48, 0.9], "cues": [
///     { "kind": "point", "at": { "seconds": 1.2 }, "hand": "right", "target": [0.3, 0.0, 1.0] },
///     { "kind": "nod", "at": { "word": 2 } } ] }
/// ```
///
/// (`hand`, `target`, `intensity`, `hold`, `ease`, `ease_out` and `count` are optional; see
/// [`Cue`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineScript {
    /// Start times of the transcript's words, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub words: Option<Vec<f64>>,
    /// The cues.
    #[serde(default)]
    pub cues: Vec<Cue>,
}

impl LineScript {
    /// Parses a sidecar's JSON; every cue is checked ([`Cue::check`]), and word times must be
    /// finite, at least 0 and ascending.
    pub fn from_json(text: &str) -> Result<Self, MotionError> {
        crate::error::check_json_size("a cues sidecar", text)?;
        let script: Self = serde_json::from_str(text).map_err(|e| MotionError::Cue(format!("cues sidecar: {e}")))?;
        for cue in &script.cues {
            cue.check()?;
        }
        if let Some(w) = &script.words
            && (w.iter().any(|t| !t.is_finite() || *t < 0.0) || w.windows(2).any(|p| p[0] > p[1]))
        {
            return Err(MotionError::Cue("cues sidecar: word times must be finite, at least 0 and ascending".into()));
        }
        Ok(script)
    }

    /// The sidecar of a WAV: `LINE.cues.json` beside `LINE.wav`.
    pub fn sidecar(wav: &std::path::Path) -> std::path::PathBuf {
        wav.with_extension("cues.json")
    }

    /// The script beside `wav`, if there is one (a missing file is `None`; an unreadable or bad
    /// one an error).
    pub fn load_beside(wav: &std::path::Path) -> Result<Option<Self>, MotionError> {
        let path = Self::sidecar(wav);
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                Self::from_json(&text).map(Some).map_err(|e| MotionError::Cue(format!("{}: {e}", path.display())))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(MotionError::Io { path: path.display().to_string(), reason: e.to_string() }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo_pipeline() -> MotionPipeline {
        MotionPipeline::from_json(include_str!("../../assets/demo/persona_gestor_demo.pipeline.json")).unwrap()
    }

    #[test]
    fn the_command_line_form_round_trips() {
        let cue = Cue::parse("point@1.25:left:target=0.5,0,1:hold=0.8:ease=0.4:ease_out=0.3:intensity=0.7").unwrap();
        assert_eq!(cue.kind, CueKind::Point);
        assert_eq!(cue.at, CueTime::Seconds(1.25));
        assert_eq!((cue.hand, cue.target), (Some(Hand::Left), Some([0.5, 0.0, 1.0])));
        assert_eq!((cue.hold, cue.ease, cue.ease_out, cue.intensity), (Some(0.8), Some(0.4), Some(0.3), 0.7));
        assert_eq!(Cue::parse(&cue.to_arg()).unwrap(), cue);
        assert_eq!(Cue::parse("nod@w3").unwrap().at, CueTime::Word(3));
        assert_eq!(Cue::parse("shake@2").unwrap().kind, CueKind::HeadShake);
        for bad in [
            "salute@1",
            "point",
            "point@soon",
            "point@-1",
            "point@1:sideways",
            "point@1:hold=x",
            "point@1:ease=3",
            "point@1:target=0,0",
            "point@1:target=0,0,0",
            "count@1:count=9",
            "wave@1:colour=red",
            "wave@NaN",
        ] {
            let err = Cue::parse(bad).expect_err(bad);
            assert!(matches!(err, MotionError::Cue(_)), "{bad}: {err}");
        }
    }

    #[test]
    fn a_sidecar_reads_and_refuses_bad_scripts() {
        let text = r#"{ "words": [0.12, 0.48, 0.9], "cues": [
            { "kind": "point", "at": { "seconds": 1.2 }, "hand": "right", "target": [0.3, 0.0, 1.0] },
            { "kind": "nod", "at": { "word": 2 }, "intensity": 0.5 } ] }"#;
        let s = LineScript::from_json(text).unwrap();
        assert_eq!(s.words.as_deref(), Some(&[0.12, 0.48, 0.9][..]));
        assert_eq!(s.cues[0], Cue::new(CueKind::Point, 1.2).with_hand(Hand::Right).with_target([0.3, 0.0, 1.0]));
        assert_eq!((s.cues[1].at, s.cues[1].intensity), (CueTime::Word(2), 0.5));
        for bad in [
            r#"{ "cues": [ { "kind": "salute", "at": { "seconds": 1 } } ] }"#,
            r#"{ "cues": [ { "kind": "nod", "at": { "seconds": -1 } } ] }"#,
            r#"{ "cues": [ { "kind": "nod" } ] }"#,
            r#"{ "cues": [], "colour": 1 }"#,
            r#"{ "words": [0.5, 0.2] }"#,
            r#"{ "words": [0.5, NaN] }"#,
            "not json",
        ] {
            assert!(matches!(LineScript::from_json(bad), Err(MotionError::Cue(_))), "{bad}");
        }
        let dir = std::env::temp_dir().join(format!("pg-sidecar-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let wav = dir.join("line.wav");
        assert_eq!(LineScript::load_beside(&wav).unwrap(), None, "no sidecar");
        std::fs::write(dir.join("line.cues.json"), text).unwrap();
        assert_eq!(LineScript::load_beside(&wav).unwrap(), Some(s));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn weights_ease_in_hold_and_ease_out() {
        let w = |t| cue_weight(t, 2.0, 0.5, (0.5, 0.5));
        assert_eq!((w(1.4), w(1.5), w(2.0), w(2.3), w(2.5), w(3.0), w(3.1)), (0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0));
        assert!((w(1.75) - 0.5).abs() < 1e-12 && (w(2.75) - 0.5).abs() < 1e-12);
        assert!(w(1.6) < w(1.7) && w(2.6) > w(2.7), "monotone ramps");
        let w = |t| cue_weight(t, 2.0, 0.5, (0.5, 0.2));
        assert_eq!((w(2.7), w(2.8)), (0.0, 0.0));
        assert!((w(2.6) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn spans_reach_the_key_pose_at_the_apex() {
        let p = demo_pipeline();
        let fps = p.config.fps;
        for kind in CueKind::ALL {
            let cue = Cue::new(kind, 2.0);
            let spans = cue_spans(&p, std::slice::from_ref(&cue), 100, None).unwrap();
            let s = &spans[0];
            assert_eq!(s.start, ((2.0 - DEFAULT_EASE) * fps) as usize, "{kind:?}");
            s.check(p.dim()).unwrap();
            let apex = (2.0 * fps) as usize - s.start;
            assert_eq!(s.weights[apex], 1.0, "{kind:?}");
            assert_eq!(s.weights[0], 0.0, "{kind:?}: the ramp starts at 0");
            // The targets at the apex decode (on the kept channels) to the key pose.
            let mut row = vec![0.0f32; p.dim()];
            let k = s.channels.len();
            for (&c, &v) in s.channels.iter().zip(&s.values[apex * k..(apex + 1) * k]) {
                row[c] = v;
            }
            let (_, joints) = p.decode_row(&row);
            for (name, q) in cue.key_pose(0.0) {
                let j = p.skeleton.index(&name).unwrap();
                let Some(ch) = p.rotation_channels(j, q) else { continue };
                let pos = p.selected.iter().position(|&x| x == j).unwrap();
                // Where all three exp-map components are features, the joint is the key pose.
                if ch.len() == 3 {
                    assert!(joints[pos - 1].angle_to(q) < 1e-4, "{kind:?} {name}: {}", joints[pos - 1].angle_to(q));
                }
            }
        }
    }

    #[test]
    fn bad_cues_on_a_line_are_typed_errors() {
        let p = demo_pipeline();
        let err = cue_spans(&p, &[Cue::new(CueKind::Nod, 5.0)], 100, None).unwrap_err();
        assert!(matches!(err, MotionError::Cue(ref m) if m.contains("5.00 s long")), "{err}");
        let word = Cue { at: CueTime::Word(2), ..Cue::new(CueKind::Nod, 0.0) };
        assert!(matches!(cue_spans(&p, std::slice::from_ref(&word), 100, None), Err(MotionError::Cue(_))));
        assert!(matches!(cue_spans(&p, std::slice::from_ref(&word), 100, Some(&[0.1, 0.5])), Err(MotionError::Cue(_))));
        let spans = cue_spans(&p, &[word], 100, Some(&[0.1, 0.5, 1.5])).unwrap();
        assert_eq!(spans[0].start, 14, "word 2 at 1.5 s, eased in from 0.7 s");
        // Cut at the line's ends: a cue at 0.2 s eases in from frame 0, one near the end stops there.
        let spans = cue_spans(&p, &[Cue::new(CueKind::Wave, 0.2), Cue::new(CueKind::Wave, 4.9)], 100, None).unwrap();
        assert_eq!((spans[0].start, spans[1].end()), (0, 100));
    }

    #[test]
    fn a_point_aims_the_arm_at_its_target() {
        let s = crate::Skeleton::canonical_humanoid(true);
        for (hand, target) in
            [(Hand::Right, [0.0, 0.0, 1.0]), (Hand::Left, [1.0, 0.3, 1.0]), (Hand::Right, [-1.0, 0.0, 0.2])]
        {
            let cue = Cue::new(CueKind::Point, 1.0).with_hand(hand).with_target(target);
            let mut pose = s.rest_pose();
            for (name, q) in cue.key_pose(0.0) {
                pose.rotations[s.index(&name).unwrap()] = q;
            }
            let w = s.forward_kinematics(&pose);
            let side = if hand == Hand::Left { "Left" } else { "Right" };
            let (a, f) = (
                w.positions[s.index(&format!("{side}Arm")).unwrap()],
                w.positions[s.index(&format!("{side}ForeArm")).unwrap()],
            );
            let dir = unit(crate::rotation::sub(f, a));
            assert!(dot(dir, unit(target)) > 0.999, "{hand:?} {target:?}: upper arm along {dir:?}");
        }
    }
}
