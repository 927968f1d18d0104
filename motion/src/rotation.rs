//! Rotations in f64: quaternions, Euler angles in any of the six orders, exponential maps.

use serde::{Deserialize, Serialize};

/// A 3-vector.
pub type Vec3 = [f64; 3];

/// Adds two vectors.
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// a − b.
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// Scales a vector.
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// Dot product.
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// Cross product.
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
/// Euclidean length.
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// A unit quaternion w + xi + yj + zk.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quat {
    /// Scalar part.
    pub w: f64,
    /// i.
    pub x: f64,
    /// j.
    pub y: f64,
    /// k.
    pub z: f64,
}

impl Default for Quat {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl std::ops::Mul for Quat {
    type Output = Quat;
    /// Hamilton product: `(a * b).rotate(v) == a.rotate(b.rotate(v))`.
    fn mul(self, b: Quat) -> Quat {
        let a = self;
        Quat {
            w: a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
            x: a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
            y: a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
            z: a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
        }
    }
}

impl Quat {
    /// No rotation.
    pub const IDENTITY: Quat = Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 };

    /// Rotation by `angle` radians about the unit `axis`.
    pub fn from_axis_angle(axis: Vec3, angle: f64) -> Quat {
        let (s, c) = (angle * 0.5).sin_cos();
        Quat { w: c, x: axis[0] * s, y: axis[1] * s, z: axis[2] * s }
    }

    /// Rotation about one coordinate axis (0 = X, 1 = Y, 2 = Z).
    pub fn about(axis: usize, angle: f64) -> Quat {
        let mut v = [0.0; 3];
        v[axis] = 1.0;
        Self::from_axis_angle(v, angle)
    }

    /// The inverse of a unit quaternion.
    pub fn conj(self) -> Quat {
        Quat { w: self.w, x: -self.x, y: -self.y, z: -self.z }
    }

    /// Rescaled to unit length.
    pub fn normalized(self) -> Quat {
        let n = (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt();
        if n == 0.0 { Self::IDENTITY } else { Quat { w: self.w / n, x: self.x / n, y: self.y / n, z: self.z / n } }
    }

    /// 4-D dot product.
    pub fn dot(self, b: Quat) -> f64 {
        self.w * b.w + self.x * b.x + self.y * b.y + self.z * b.z
    }

    /// Rotates a vector.
    pub fn rotate(self, v: Vec3) -> Vec3 {
        let u = [self.x, self.y, self.z];
        let t = scale(cross(u, v), 2.0);
        add(add(v, scale(t, self.w)), cross(u, t))
    }

    /// Row-major 3×3 rotation matrix.
    pub fn to_matrix(self) -> [[f64; 3]; 3] {
        let Quat { w, x, y, z } = self;
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    }

    /// The quaternion of a rotation matrix (Shepperd's method).
    pub fn from_matrix(m: [[f64; 3]; 3]) -> Quat {
        let tr = m[0][0] + m[1][1] + m[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            Quat { w: 0.25 * s, x: (m[2][1] - m[1][2]) / s, y: (m[0][2] - m[2][0]) / s, z: (m[1][0] - m[0][1]) / s }
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
            Quat { w: (m[2][1] - m[1][2]) / s, x: 0.25 * s, y: (m[0][1] + m[1][0]) / s, z: (m[0][2] + m[2][0]) / s }
        } else if m[1][1] > m[2][2] {
            let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
            Quat { w: (m[0][2] - m[2][0]) / s, x: (m[0][1] + m[1][0]) / s, y: 0.25 * s, z: (m[1][2] + m[2][1]) / s }
        } else {
            let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
            Quat { w: (m[1][0] - m[0][1]) / s, x: (m[0][2] + m[2][0]) / s, y: (m[1][2] + m[2][1]) / s, z: 0.25 * s }
        };
        q.normalized()
    }

    /// Exponential map (axis × angle, angle in [0, π]).
    pub fn to_expmap(self) -> Vec3 {
        let q = if self.w < 0.0 { Quat { w: -self.w, x: -self.x, y: -self.y, z: -self.z } } else { self };
        let s = (q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
        if s < 1e-12 {
            // Small angle: θ·axis ≈ 2·(x, y, z).
            return [2.0 * q.x, 2.0 * q.y, 2.0 * q.z];
        }
        let angle = 2.0 * s.atan2(q.w);
        scale([q.x, q.y, q.z], angle / s)
    }

    /// Inverse of [`to_expmap`](Self::to_expmap) (any angle).
    pub fn from_expmap(e: Vec3) -> Quat {
        let angle = norm(e);
        if angle < 1e-12 {
            return Quat { w: 1.0, x: e[0] * 0.5, y: e[1] * 0.5, z: e[2] * 0.5 }.normalized();
        }
        Self::from_axis_angle(scale(e, 1.0 / angle), angle)
    }

    /// Angle of the rotation taking `self` to `b`, in [0, π].
    pub fn angle_to(self, b: Quat) -> f64 {
        // atan2 keeps precision near 0, where acos of a dot product does not.
        let d = self.conj() * b;
        2.0 * (d.x * d.x + d.y * d.y + d.z * d.z).sqrt().atan2(d.w.abs())
    }

    /// Spherical linear interpolation along the shorter arc.
    pub fn slerp(self, b: Quat, t: f64) -> Quat {
        let mut d = self.dot(b);
        let b = if d < 0.0 {
            d = -d;
            Quat { w: -b.w, x: -b.x, y: -b.y, z: -b.z }
        } else {
            b
        };
        if d > 0.9995 {
            return Quat {
                w: self.w + t * (b.w - self.w),
                x: self.x + t * (b.x - self.x),
                y: self.y + t * (b.y - self.y),
                z: self.z + t * (b.z - self.z),
            }
            .normalized();
        }
        let theta = d.acos();
        let (wa, wb) = (((1.0 - t) * theta).sin() / theta.sin(), (t * theta).sin() / theta.sin());
        Quat {
            w: wa * self.w + wb * b.w,
            x: wa * self.x + wb * b.x,
            y: wa * self.y + wb * b.y,
            z: wa * self.z + wb * b.z,
        }
    }
}

/// The order in which a joint's three rotation channels are listed (and applied, intrinsically:
/// `ZXY` means R = Rz · Rx · Ry, as BVH defines it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EulerOrder {
    /// X, then Y, then Z.
    XYZ,
    /// X, Z, Y.
    XZY,
    /// Y, X, Z.
    YXZ,
    /// Y, Z, X.
    YZX,
    /// Z, X, Y (the usual BVH order).
    ZXY,
    /// Z, Y, X.
    ZYX,
}

impl EulerOrder {
    /// All six.
    pub const ALL: [EulerOrder; 6] = [Self::XYZ, Self::XZY, Self::YXZ, Self::YZX, Self::ZXY, Self::ZYX];

    /// Axis indices in order.
    pub fn axes(self) -> [usize; 3] {
        match self {
            Self::XYZ => [0, 1, 2],
            Self::XZY => [0, 2, 1],
            Self::YXZ => [1, 0, 2],
            Self::YZX => [1, 2, 0],
            Self::ZXY => [2, 0, 1],
            Self::ZYX => [2, 1, 0],
        }
    }

    /// The order with these axes, if they are a permutation of 0, 1, 2.
    pub fn from_axes(axes: [usize; 3]) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.axes() == axes)
    }

    /// e.g. "ZXY".
    pub fn name(self) -> &'static str {
        match self {
            Self::XYZ => "XYZ",
            Self::XZY => "XZY",
            Self::YXZ => "YXZ",
            Self::YZX => "YZX",
            Self::ZXY => "ZXY",
            Self::ZYX => "ZYX",
        }
    }
}

/// R = R_a(θ₀) · R_b(θ₁) · R_c(θ₂) for order (a, b, c); angles in radians.
pub fn euler_to_quat(order: EulerOrder, angles: Vec3) -> Quat {
    let [a, b, c] = order.axes();
    Quat::about(a, angles[0]) * Quat::about(b, angles[1]) * Quat::about(c, angles[2])
}

/// Inverse of [`euler_to_quat`], with the middle angle in [−π/2, π/2].
pub fn quat_to_euler(order: EulerOrder, q: Quat) -> Vec3 {
    let m = q.to_matrix();
    let [i, j, k] = order.axes();
    // Sign of the permutation (i, j, k): +1 if cyclic.
    let sign = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
    let sb = sign * m[i][k];
    let cb = (m[i][i] * m[i][i] + m[i][j] * m[i][j]).sqrt();
    // atan2 rather than asin: exact near ±π/2, where asin loses half the digits.
    let b = sb.atan2(cb);
    if cb > 1e-9 {
        let a = (-sign * m[j][k]).atan2(m[k][k]);
        let c = (-sign * m[i][j]).atan2(m[i][i]);
        [a, b, c]
    } else {
        // Gimbal lock: put all of the remaining rotation into the first angle.
        let a = (sign * m[k][j]).atan2(m[j][j]);
        [a, b, 0.0]
    }
}

/// Makes a sequence of exponential maps continuous: where it reduces the jump from the
/// previous frame, replace θ·u by (θ − 2π)·u (the same rotation).
pub fn unroll_expmaps(seq: &mut [Vec3]) {
    for t in 1..seq.len() {
        let prev = seq[t - 1];
        let e = seq[t];
        let theta = norm(e);
        if theta < 1e-12 {
            continue;
        }
        let u = scale(e, 1.0 / theta);
        // Candidates θ + 2πk for small k along the same axis; keep the closest to prev.
        let best = (-2..=2)
            .map(|k| scale(u, theta + 2.0 * std::f64::consts::PI * k as f64))
            .min_by(|a, b| norm(sub(*a, prev)).total_cmp(&norm(sub(*b, prev))))
            .unwrap_or(e);
        seq[t] = best;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Quat, b: Quat) -> bool {
        a.angle_to(b) < 1e-9
    }

    #[test]
    fn euler_round_trips_in_every_order() {
        let samples = [
            [0.3, -0.7, 1.1],
            [-2.5, 0.2, 3.0],
            [1.0, 1.5, -0.4],
            [0.0, 0.0, 0.0],
            [3.1, -1.2, -3.1],
            [0.4, std::f64::consts::FRAC_PI_2, 0.3],
            [0.4, -std::f64::consts::FRAC_PI_2, -0.7],
        ];
        for order in EulerOrder::ALL {
            for a in samples {
                let q = euler_to_quat(order, a);
                let back = quat_to_euler(order, q);
                assert!(close(euler_to_quat(order, back), q), "{order:?} {a:?} → {back:?}");
            }
        }
    }

    #[test]
    fn euler_composes_intrinsically() {
        // ZXY: rotate about Z, then the new X, then the new Y — equal to the matrix Rz·Rx·Ry.
        let q = euler_to_quat(EulerOrder::ZXY, [0.5, 0.0, 0.0]);
        let v = q.rotate([1.0, 0.0, 0.0]);
        assert!((v[0] - 0.5f64.cos()).abs() < 1e-12 && (v[1] - 0.5f64.sin()).abs() < 1e-12);
        let q2 = euler_to_quat(EulerOrder::XYZ, [0.2, 0.3, 0.4]);
        let m = q2.to_matrix();
        let r = Quat::from_matrix(m);
        assert!(close(q2, r));
    }

    #[test]
    fn expmap_round_trip_and_unroll() {
        for e in [[0.1, 0.2, -0.3], [2.0, -1.0, 0.5], [0.0, 3.0, 0.0], [1e-14, 0.0, 0.0]] {
            let q = Quat::from_expmap(e);
            assert!(close(Quat::from_expmap(q.to_expmap()), q));
        }
        // A rotation sweeping through π about Y flips the exp map unless unrolled.
        let mut seq: Vec<Vec3> = (0..40).map(|i| Quat::about(1, 2.8 + i as f64 * 0.02).to_expmap()).collect();
        let nan_max = |m: f64, v: f64| if m.is_nan() || v.is_nan() { f64::NAN } else { m.max(v) };
        let raw_jump = (1..seq.len()).map(|t| norm(sub(seq[t], seq[t - 1]))).fold(0.0, nan_max);
        assert!(raw_jump > 5.0);
        unroll_expmaps(&mut seq);
        let jump = (1..seq.len()).map(|t| norm(sub(seq[t], seq[t - 1]))).fold(0.0, nan_max);
        assert!(jump < 0.03, "{jump}");
        for (i, e) in seq.iter().enumerate() {
            assert!(close(Quat::from_expmap(*e), Quat::about(1, 2.8 + i as f64 * 0.02)));
        }
    }

    #[test]
    fn slerp_halfway() {
        let a = Quat::about(2, 0.0);
        let b = Quat::about(2, 1.0);
        assert!(close(a.slerp(b, 0.5), Quat::about(2, 0.5)));
    }
}
