//! Motion energy: what few-step samplers lose first and FGD does not show. Per joint group,
//! the spread of positions about the clip's mean and the mean speed; the distribution of wrist
//! speeds (Wasserstein-1 between two of them) and the share of frames where both hands rest.

use crate::rotation::{Vec3, norm, sub};
use crate::skeleton::Skeleton;

/// Frames whose faster wrist moves below this are static (2 cm/s).
pub const STATIC_WRIST_SPEED: f64 = 0.02;

/// Body parts compared separately.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JointGroup {
    /// Wrists and fingers (`*Hand*`).
    Hands,
    /// Shoulders, upper and lower arms.
    Arms,
    /// Spine, neck and head.
    SpineHead,
    /// Feet and toes.
    Feet,
}

impl JointGroup {
    /// Every group, in report order.
    pub const ALL: [JointGroup; 4] = [JointGroup::Hands, JointGroup::Arms, JointGroup::SpineHead, JointGroup::Feet];

    /// Short label for tables.
    pub fn label(self) -> &'static str {
        match self {
            JointGroup::Hands => "hands",
            JointGroup::Arms => "arms",
            JointGroup::SpineHead => "spine/head",
            JointGroup::Feet => "feet",
        }
    }

    /// Whether a joint of this name belongs to the group (BVH / Mixamo-style names).
    pub fn contains(self, name: &str) -> bool {
        match self {
            JointGroup::Hands => name.contains("Hand"),
            JointGroup::Arms => !name.contains("Hand") && (name.contains("Shoulder") || name.contains("Arm")),
            JointGroup::SpineHead => name.contains("Spine") || name.contains("Neck") || name.contains("Head"),
            JointGroup::Feet => name.contains("Foot") || name.contains("Toe"),
        }
    }

    /// Indices of the group's joints in `skeleton`.
    pub fn joints(self, skeleton: &Skeleton) -> Vec<usize> {
        skeleton.joints.iter().enumerate().filter(|(_, j)| self.contains(&j.name)).map(|(i, _)| i).collect()
    }
}

/// Energy of some joints over one clip.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Energy {
    /// RMS distance of the joints from their own mean position over the clip (m).
    pub spread: f64,
    /// Mean speed of the joints over the clip (m/s).
    pub speed: f64,
}

/// [`Energy`] of `joints` in world positions `pos` (`[frame][joint]`) at `fps`. Zero for an
/// empty selection or a clip of fewer than two frames.
pub fn energy(pos: &[Vec<Vec3>], joints: &[usize], fps: f64) -> Energy {
    let frames = pos.len();
    if joints.is_empty() || frames < 2 {
        return Energy::default();
    }
    let mut sq = 0.0;
    let mut speed = 0.0;
    for &j in joints {
        // About the first frame, then the mean of the offsets: a still joint gives exactly 0.
        let first = pos[0][j];
        let mean = pos
            .iter()
            .fold([0.0; 3], |m, p| {
                let d = sub(p[j], first);
                [m[0] + d[0], m[1] + d[1], m[2] + d[2]]
            })
            .map(|v| v / frames as f64);
        sq += pos.iter().map(|p| norm(sub(sub(p[j], first), mean)).powi(2)).sum::<f64>();
        speed += pos.windows(2).map(|w| norm(sub(w[1][j], w[0][j])) * fps).sum::<f64>();
    }
    Energy { spread: (sq / (frames * joints.len()) as f64).sqrt(), speed: speed / ((frames - 1) * joints.len()) as f64 }
}

/// Per-frame speed of the faster wrist (m/s), `frames − 1` values.
pub fn wrist_speeds(pos: &[Vec<Vec3>], wrists: &[usize], fps: f64) -> Vec<f64> {
    pos.windows(2).map(|w| wrists.iter().map(|&j| norm(sub(w[1][j], w[0][j])) * fps).fold(0.0, f64::max)).collect()
}

/// Share of frames whose faster wrist moves below [`STATIC_WRIST_SPEED`] (1 for a clip without
/// motion; 0 when there are no speeds).
pub fn static_fraction(speeds: &[f64]) -> f64 {
    if speeds.is_empty() {
        return 0.0;
    }
    speeds.iter().filter(|&&v| v < STATIC_WRIST_SPEED).count() as f64 / speeds.len() as f64
}

/// Wasserstein-1 distance between the empirical distributions of `a` and `b`: ∫|F_a − F_b|,
/// exact for any two sample sizes. 0 if either is empty.
pub fn wasserstein1(a: &[f64], b: &[f64]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return 0.0;
    }
    let sorted = |v: &[f64]| {
        let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let (a, b) = (sorted(a), sorted(b));
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (mut i, mut j) = (0, 0);
    let mut x = a[0].min(b[0]);
    let mut total = 0.0;
    while i < a.len() || j < b.len() {
        let next = match (a.get(i), b.get(j)) {
            (Some(&p), Some(&q)) => p.min(q),
            (Some(&p), None) => p,
            (None, Some(&q)) => q,
            (None, None) => break,
        };
        total += (i as f64 / na - j as f64 / nb).abs() * (next - x);
        x = next;
        while a.get(i).is_some_and(|&p| p <= x) {
            i += 1;
        }
        while b.get(j).is_some_and(|&q| q <= x) {
            j += 1;
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two joints moving on circles of radius `r` at `hz` around fixed centres, 100 frames.
    fn circling(r: f64, hz: f64, fps: f64) -> Vec<Vec<Vec3>> {
        (0..100)
            .map(|t| {
                let a = std::f64::consts::TAU * hz * t as f64 / fps;
                vec![[r * a.cos(), 1.0 + r * a.sin(), 0.0], [0.5 + r * a.cos(), 1.0, r * a.sin()]]
            })
            .collect()
    }

    #[test]
    fn a_still_clip_has_no_energy_and_is_all_static() {
        let still = vec![vec![[0.1, 1.2, 0.3], [0.0, 0.9, 0.0]]; 50];
        assert_eq!(energy(&still, &[0, 1], 20.0), Energy { spread: 0.0, speed: 0.0 });
        assert_eq!(static_fraction(&wrist_speeds(&still, &[0, 1], 20.0)), 1.0);
    }

    #[test]
    fn energy_scales_with_the_motion_about_the_mean() {
        let fps = 20.0;
        let (one, two) = (circling(0.1, 1.0, fps), circling(0.2, 1.0, fps));
        let (e1, e2) = (energy(&one, &[0, 1], fps), energy(&two, &[0, 1], fps));
        // Five whole turns: each joint stays 0.1 m from its mean.
        assert!((e1.spread - 0.1).abs() < 1e-9, "{e1:?}");
        assert!(
            (e2.spread / e1.spread - 2.0).abs() < 1e-9 && (e2.speed / e1.speed - 2.0).abs() < 1e-9,
            "{e1:?} {e2:?}"
        );
        // Chord speed of a 0.1 m circle at 1 Hz sampled at 20 fps.
        let chord = 2.0 * 0.1 * (std::f64::consts::PI / fps).sin() * fps;
        assert!((e1.speed - chord).abs() < 1e-9, "{} vs {chord}", e1.speed);
        // A fixed offset of the whole clip changes nothing.
        let moved: Vec<Vec<Vec3>> =
            one.iter().map(|f| f.iter().map(|p| [p[0] + 3.0, p[1], p[2] - 1.0]).collect()).collect();
        let em = energy(&moved, &[0, 1], fps);
        assert!((em.spread - e1.spread).abs() < 1e-9 && (em.speed - e1.speed).abs() < 1e-9);
    }

    #[test]
    fn wasserstein_matches_hand_computed_values() {
        assert_eq!(wasserstein1(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]), 0.0);
        assert!((wasserstein1(&[1.0, 2.0, 3.0], &[1.5, 2.5, 3.5]) - 0.5).abs() < 1e-12);
        // Point mass at 0 against half at 0, half at 1: half the mass moves by 1.
        assert!((wasserstein1(&[0.0], &[0.0, 1.0]) - 0.5).abs() < 1e-12);
        assert!((wasserstein1(&[0.0, 0.0, 0.0, 4.0], &[1.0]) - (3.0 * 1.0 + 3.0) / 4.0).abs() < 1e-12);
        assert_eq!(wasserstein1(&[], &[1.0]), 0.0);
    }

    #[test]
    fn a_slow_wrist_counts_as_static() {
        // Wrist 0 moves 0.5 mm per frame at 20 fps (1 cm/s), wrist 1 is still: static.
        let slow: Vec<Vec<Vec3>> = (0..21).map(|t| vec![[0.0005 * t as f64, 1.0, 0.0], [0.3, 1.0, 0.0]]).collect();
        assert_eq!(static_fraction(&wrist_speeds(&slow, &[0, 1], 20.0)), 1.0);
        // 2 mm per frame (4 cm/s) for half the clip.
        let half: Vec<Vec<Vec3>> =
            (0..21).map(|t| vec![[0.002 * t.min(10) as f64, 1.0, 0.0], [0.3, 1.0, 0.0]]).collect();
        assert!((static_fraction(&wrist_speeds(&half, &[0, 1], 20.0)) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn groups_pick_the_canonical_skeletons_joints() {
        let s = Skeleton::canonical_humanoid(true);
        let names = |g: JointGroup| g.joints(&s).into_iter().map(|i| s.joints[i].name.clone()).collect::<Vec<_>>();
        let hands = names(JointGroup::Hands);
        assert!(hands.contains(&"LeftHand".to_owned()) && hands.contains(&"RightHandPinky3".to_owned()), "{hands:?}");
        assert_eq!(names(JointGroup::Arms).len(), 6, "{:?}", names(JointGroup::Arms));
        assert!(names(JointGroup::SpineHead).contains(&"Head".to_owned()));
        assert!(names(JointGroup::Feet).iter().all(|n| n.contains("Foot") || n.contains("Toe")));
        for g in JointGroup::ALL {
            for h in JointGroup::ALL.into_iter().filter(|&h| h != g) {
                assert!(g.joints(&s).iter().all(|j| !h.joints(&s).contains(j)), "{g:?} and {h:?} overlap");
            }
        }
    }
}
