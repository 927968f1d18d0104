//! Root motion in the heading frame: ground velocity and yaw rate, and their integration back
//! into a world trajectory.

use serde::{Deserialize, Serialize};

use crate::rotation::{Quat, Vec3, sub};

/// Yaw (about +Y) of the heading of a root rotation: +Z rotated by it, flattened.
pub fn heading_yaw(root: Quat) -> f64 {
    let f = root.rotate([0.0, 0.0, 1.0]);
    if f[0].abs() < 1e-12 && f[2].abs() < 1e-12 {
        // Facing straight up or down: take the heading of +Y instead.
        let u = root.rotate([0.0, 1.0, 0.0]);
        return (-u[0]).atan2(-u[2]);
    }
    f[0].atan2(f[2])
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut a = (a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI;
    if a <= -std::f64::consts::PI {
        a += tau;
    }
    a
}

/// Where the integrated trajectory starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct RootStart {
    /// Ground position (x, z) of frame 0.
    pub xz: [f64; 2],
    /// Heading yaw of frame 0.
    pub yaw: f64,
}

/// Per-frame root channels in the heading frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RootFrame {
    /// Root height.
    pub height: f64,
    /// Ground velocity in the heading frame, per frame: (x, z).
    pub velocity: [f64; 2],
    /// Yaw rate, radians per frame.
    pub yaw_rate: f64,
    /// Root rotation relative to the heading.
    pub local_rotation: Quat,
}

/// Splits a root trajectory into heading-frame channels (PyMO `pos_rot_deltas`): velocity
/// v_t = R_t⁻¹(r_t − r_{t−1}), ω_t = ψ_t − ψ_{t−1}, with frame 0 copying frame 1.
pub fn decompose(positions: &[Vec3], rotations: &[Quat]) -> (Vec<RootFrame>, RootStart) {
    let n = positions.len().min(rotations.len());
    let mut d = Decomposer::default();
    let mut frames: Vec<RootFrame> =
        positions[..n].iter().zip(&rotations[..n]).flat_map(|(p, r)| d.push(*p, *r)).collect();
    frames.extend(d.finish());
    let start = RootStart {
        xz: positions.first().map_or([0.0; 2], |p| [p[0], p[2]]),
        yaw: rotations.first().map_or(0.0, |q| heading_yaw(*q)),
    };
    (frames, start)
}

/// [`decompose`] one frame at a time: frames come out as soon as they are final (frame 0
/// waits for frame 1, whose velocity it copies).
#[derive(Debug, Clone, Default)]
pub struct Decomposer {
    previous: Option<(Vec3, f64)>,
    first: Option<RootFrame>,
    seen: usize,
}

impl Decomposer {
    /// The next frame's world root position and rotation; returns the frames now final.
    pub fn push(&mut self, position: Vec3, rotation: Quat) -> Vec<RootFrame> {
        let yaw = heading_yaw(rotation);
        let heading = Quat::about(1, yaw);
        let (velocity, yaw_rate) = match self.previous {
            None => ([0.0; 2], 0.0),
            Some((p, y)) => {
                let d = sub(position, p);
                let local = heading.conj().rotate([d[0], 0.0, d[2]]);
                ([local[0], local[2]], wrap_angle(yaw - y))
            }
        };
        self.previous = Some((position, yaw));
        let frame = RootFrame { height: position[1], velocity, yaw_rate, local_rotation: heading.conj() * rotation };
        self.seen += 1;
        match self.seen {
            1 => {
                self.first = Some(frame);
                Vec::new()
            }
            2 => {
                let mut out: Vec<RootFrame> =
                    self.first.take().into_iter().map(|f| RootFrame { velocity, yaw_rate, ..f }).collect();
                out.push(frame);
                out
            }
            _ => vec![frame],
        }
    }

    /// The frame still held back (frame 0 of a one-frame trajectory), if any.
    pub fn finish(&mut self) -> Option<RootFrame> {
        self.first.take()
    }
}

/// Integrates heading-frame channels into world root positions and rotations: ψ_t = ψ_{t−1} +
/// ω_t and r_t = r_{t−1} + R_t·v_t for t ≥ 1; frame 0 sits at `start`.
pub fn integrate(frames: &[RootFrame], start: RootStart) -> (Vec<Vec3>, Vec<Quat>) {
    let mut root = Integrator::new(start);
    frames.iter().map(|f| root.step(f)).unzip()
}

/// [`integrate`] one frame at a time.
#[derive(Debug, Clone, Copy)]
pub struct Integrator {
    x: f64,
    z: f64,
    yaw: f64,
    started: bool,
}

impl Integrator {
    /// Frame 0 will sit at `start`.
    pub fn new(start: RootStart) -> Self {
        Self { x: start.xz[0], z: start.xz[1], yaw: start.yaw, started: false }
    }

    /// The world root position and rotation of the next frame.
    pub fn step(&mut self, f: &RootFrame) -> (Vec3, Quat) {
        if self.started {
            self.yaw += f.yaw_rate;
            let d = Quat::about(1, self.yaw).rotate([f.velocity[0], 0.0, f.velocity[1]]);
            self.x += d[0];
            self.z += d[2];
        }
        self.started = true;
        ([self.x, f.height, self.z], Quat::about(1, self.yaw) * f.local_rotation)
    }
}

/// Path length of a ground trajectory (x, z), for per-metre error figures.
pub fn ground_path_length(positions: &[Vec3]) -> f64 {
    positions.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walking_in_a_circle_round_trips() {
        let n = 200;
        let positions: Vec<Vec3> = (0..n)
            .map(|t| {
                let a = t as f64 * 0.03;
                [3.0 * (1.0 - a.cos()), 0.9 + 0.02 * (t as f64).sin(), 3.0 * a.sin()]
            })
            .collect();
        let rotations: Vec<Quat> = (0..n).map(|t| Quat::about(1, t as f64 * 0.03) * Quat::about(0, 0.1)).collect();
        let (frames, start) = decompose(&positions, &rotations);
        // Constant speed around the circle: the heading-frame velocity is constant forward.
        assert!((frames[10].velocity[1] - frames[150].velocity[1]).abs() < 1e-3 && frames[10].velocity[1] > 0.0);
        assert!((frames[50].yaw_rate - 0.03).abs() < 1e-12);
        let (p, r) = integrate(&frames, start);
        for t in 0..n {
            for k in 0..3 {
                assert!((p[t][k] - positions[t][k]).abs() < 1e-9);
            }
            assert!(r[t].angle_to(rotations[t]) < 1e-9);
        }
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.5) - (3.5 - std::f64::consts::TAU)).abs() < 1e-12);
        assert_eq!(wrap_angle(std::f64::consts::PI), std::f64::consts::PI);
    }
}
