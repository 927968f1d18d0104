//! BVH read and write for any hierarchy and channel order.

use std::fmt::Write as _;
use std::path::Path;

use crate::rotation::{EulerOrder, Quat, euler_to_quat, quat_to_euler};
use crate::skeleton::{Channel, Joint, Pose, Skeleton};

/// What a BVH reader accepts: checked before anything is allocated for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BvhLimits {
    /// Most frames (default 1 000 000: over 2 h at 120 fps).
    pub max_frames: usize,
    /// Most joints (default 1024).
    pub max_joints: usize,
    /// Deepest nesting of joints (default 256).
    pub max_depth: usize,
}

impl Default for BvhLimits {
    fn default() -> Self {
        Self { max_frames: 1_000_000, max_joints: 1024, max_depth: 256 }
    }
}

/// What went wrong while reading a BVH file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BvhError {
    /// A parse error at a 1-based line.
    #[error("line {line}: {kind}")]
    Parse {
        /// 1-based line number.
        line: usize,
        /// What.
        kind: BvhErrorKind,
    },
    /// The file could not be read.
    #[error("cannot read {path}: {reason}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// The kind of a [`BvhError::Parse`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BvhErrorKind {
    /// The file is over one of [`BvhLimits`].
    #[error("{what}: {found} is over the limit of {limit} (BvhLimits)")]
    Limit {
        /// Which limit: "frames", "joints" or "nesting depth".
        what: &'static str,
        /// The limit.
        limit: usize,
        /// What the file has (or declares).
        found: usize,
    },
    /// The file ended early.
    #[error("unexpected end of file, expected {0}")]
    UnexpectedEof(&'static str),
    /// A token that is not a number where one was needed.
    #[error("`{0}` is not a number")]
    BadNumber(String),
    /// An unknown keyword.
    #[error("unknown keyword `{0}`")]
    UnknownKeyword(String),
    /// An unknown channel name.
    #[error("unknown channel `{0}`")]
    UnknownChannel(String),
    /// A frame line with the wrong number of values.
    #[error("frame has {got} values, the hierarchy has {expected} channels")]
    ChannelCount {
        /// Channels in the hierarchy.
        expected: usize,
        /// Values on the line.
        got: usize,
    },
    /// Fewer frames than the header declares.
    #[error("header declares {declared} frames, the file holds {got}")]
    FrameCount {
        /// From `Frames:`.
        declared: usize,
        /// Actually present.
        got: usize,
    },
    /// Anything else structural (braces, missing sections, a bad frame time).
    #[error("{0}")]
    Structure(String),
}

/// A parsed BVH file: hierarchy plus raw channel values per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Bvh {
    /// The hierarchy.
    pub skeleton: Skeleton,
    /// Seconds per frame.
    pub frame_time: f64,
    /// Channel values per frame, in hierarchy order (degrees for rotations).
    pub frames: Vec<Vec<f64>>,
    /// Decimals to print numbers with (the most found in the file read, else 6).
    pub decimals: usize,
}

struct Lexer<'a> {
    lines: Vec<(usize, Vec<&'a str>)>,
    pos: usize,
    tok: usize,
}

impl<'a> Lexer<'a> {
    fn new(text: &'a str) -> Self {
        let lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.split_whitespace().collect::<Vec<_>>()))
            .filter(|(_, t)| !t.is_empty())
            .collect();
        Self { lines, pos: 0, tok: 0 }
    }

    fn line(&self) -> usize {
        self.lines.get(self.pos).map_or_else(|| self.lines.last().map_or(1, |l| l.0), |l| l.0)
    }

    fn err(&self, kind: BvhErrorKind) -> BvhError {
        BvhError::Parse { line: self.line(), kind }
    }

    fn next(&mut self, what: &'static str) -> Result<&'a str, BvhError> {
        loop {
            let Some((_, toks)) = self.lines.get(self.pos) else {
                return Err(self.err(BvhErrorKind::UnexpectedEof(what)));
            };
            if let Some(t) = toks.get(self.tok) {
                self.tok += 1;
                return Ok(t);
            }
            self.pos += 1;
            self.tok = 0;
        }
    }

    fn expect(&mut self, word: &'static str) -> Result<(), BvhError> {
        let t = self.next(word)?;
        if t.eq_ignore_ascii_case(word) {
            Ok(())
        } else {
            Err(self.err(BvhErrorKind::Structure(format!("expected `{word}`, found `{t}`"))))
        }
    }

    fn number(&mut self, what: &'static str) -> Result<f64, BvhError> {
        let t = self.next(what)?;
        parse_num(t).ok_or_else(|| self.err(BvhErrorKind::BadNumber(t.to_owned())))
    }

    /// The rest of the current line, moving to the next.
    fn rest_of_line(&mut self) -> Option<(usize, &[&'a str])> {
        let (n, toks) = self.lines.get(self.pos)?;
        let rest = &toks[self.tok.min(toks.len())..];
        self.pos += 1;
        self.tok = 0;
        Some((*n, rest))
    }
}

fn parse_num(t: &str) -> Option<f64> {
    t.parse::<f64>().ok().filter(|v| v.is_finite())
}

fn decimals_of(t: &str) -> usize {
    let mantissa = t.split(['e', 'E']).next().unwrap_or(t);
    mantissa.split_once('.').map_or(0, |(_, f)| f.len())
}

impl Bvh {
    /// Reads a file.
    pub fn load(path: &Path) -> Result<Self, BvhError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| BvhError::Io { path: path.display().to_string(), reason: e.to_string() })?;
        Self::parse(&text)
    }

    /// Parses BVH text within [`BvhLimits::default`].
    pub fn parse(text: &str) -> Result<Self, BvhError> {
        Self::parse_limited(text, &BvhLimits::default())
    }

    /// Parses BVH text within `limits`.
    pub fn parse_limited(text: &str, limits: &BvhLimits) -> Result<Self, BvhError> {
        let mut lx = Lexer::new(text);
        lx.expect("HIERARCHY")?;
        lx.expect("ROOT")?;
        let name = lx.next("root name")?.to_owned();
        let joints = parse_hierarchy(&mut lx, name, limits)?;
        lx.expect("MOTION")?;
        lx.expect("Frames:")?;
        let declared = lx.number("frame count")?;
        if declared < 0.0 || declared.fract() != 0.0 {
            return Err(lx.err(BvhErrorKind::Structure(format!("bad frame count {declared}"))));
        }
        if declared > limits.max_frames as f64 {
            return Err(lx.err(BvhErrorKind::Limit {
                what: "frames",
                limit: limits.max_frames,
                found: declared.min(usize::MAX as f64) as usize,
            }));
        }
        lx.expect("Frame")?;
        lx.expect("Time:")?;
        let frame_time = lx.number("frame time")?;
        if frame_time <= 0.0 {
            return Err(lx.err(BvhErrorKind::Structure(format!("frame time must be positive, got {frame_time}"))));
        }
        // The frame time may share its line with nothing else; frames start on the next line.
        if lx.tok > 0
            && let Some((line, rest)) = lx.rest_of_line()
            && !rest.is_empty()
        {
            return Err(BvhError::Parse { line, kind: BvhErrorKind::Structure("values after the frame time".into()) });
        }
        let expected: usize = joints.iter().map(|j| j.channels.len()).sum();
        let mut frames = Vec::with_capacity((declared as usize).min(lx.lines.len().saturating_sub(lx.pos)));
        let mut decimals = 0;
        while let Some((line, toks)) = lx.rest_of_line() {
            if frames.len() == declared as usize {
                // Some exporters write one frame more than they declare; readers such as
                // Blender take the declared count, and so do we.
                log::warn!("line {line}: ignoring frames beyond the {declared} declared");
                break;
            }
            if toks.len() != expected {
                return Err(BvhError::Parse { line, kind: BvhErrorKind::ChannelCount { expected, got: toks.len() } });
            }
            let mut row = Vec::with_capacity(expected);
            for t in toks {
                let v = parse_num(t)
                    .ok_or_else(|| BvhError::Parse { line, kind: BvhErrorKind::BadNumber((*t).to_owned()) })?;
                decimals = decimals.max(decimals_of(t));
                row.push(v);
            }
            frames.push(row);
        }
        if frames.len() != declared as usize {
            return Err(lx.err(BvhErrorKind::FrameCount { declared: declared as usize, got: frames.len() }));
        }
        Ok(Self {
            skeleton: Skeleton { joints },
            frame_time,
            frames,
            decimals: if decimals == 0 { 6 } else { decimals },
        })
    }

    /// Frames per second.
    pub fn fps(&self) -> f64 {
        1.0 / self.frame_time
    }

    /// The pose of one frame (rotations from degrees in each joint's channel order).
    pub fn pose(&self, frame: usize) -> Pose {
        let mut pose = self.skeleton.rest_pose();
        let Some(values) = self.frames.get(frame) else { return pose };
        let mut k = 0;
        for (i, j) in self.skeleton.joints.iter().enumerate() {
            let mut q = Quat::IDENTITY;
            for c in &j.channels {
                let v = values.get(k).copied().unwrap_or(0.0);
                k += 1;
                if c.is_rotation() {
                    q = q * Quat::about(c.axis(), v.to_radians());
                } else {
                    pose.translations[i][c.axis()] = v;
                }
            }
            pose.rotations[i] = q;
        }
        pose
    }

    /// All poses.
    pub fn poses(&self) -> Vec<Pose> {
        (0..self.frames.len()).map(|f| self.pose(f)).collect()
    }

    /// A BVH of `poses` on `skeleton` (rotation channels in each joint's order, in degrees).
    pub fn from_poses(skeleton: Skeleton, poses: &[Pose], frame_time: f64) -> Self {
        let frames = poses
            .iter()
            .map(|pose| {
                let mut row = Vec::new();
                for (i, j) in skeleton.joints.iter().enumerate() {
                    let rot: Vec<Channel> = j.channels.iter().copied().filter(|c| c.is_rotation()).collect();
                    let angles = match rot.as_slice() {
                        [a, b, c] => EulerOrder::from_axes([a.axis(), b.axis(), c.axis()])
                            .map(|o| quat_to_euler(o, pose.rotations[i])),
                        _ => None,
                    };
                    let mut r = 0;
                    for c in &j.channels {
                        if c.is_rotation() {
                            row.push(angles.map_or(0.0, |a| a[r].to_degrees()));
                            r += 1;
                        } else {
                            row.push(pose.translations[i][c.axis()]);
                        }
                    }
                }
                row
            })
            .collect();
        Self { skeleton, frame_time, frames, decimals: 6 }
    }

    /// BVH text.
    pub fn to_text(&self) -> String {
        let mut out = String::from("HIERARCHY\n");
        let children = self.skeleton.children();
        if !self.skeleton.is_empty() {
            write_joint(&mut out, &self.skeleton, &children, 0, 0);
        }
        // The hierarchy is written depth-first, so the channel values must follow that order
        // too, whatever order the skeleton keeps its joints in.
        let mut starts = Vec::with_capacity(self.skeleton.len());
        let mut at = 0;
        for j in &self.skeleton.joints {
            starts.push(at);
            at += j.channels.len();
        }
        let order: Vec<(usize, usize)> = self
            .skeleton
            .depth_first()
            .into_iter()
            .map(|j| (starts[j], self.skeleton.joints[j].channels.len()))
            .collect();
        let _ = writeln!(
            out,
            "MOTION\nFrames: {}\nFrame Time: {:.*}",
            self.frames.len(),
            self.decimals.max(7),
            self.frame_time
        );
        for row in &self.frames {
            let line: Vec<String> = order
                .iter()
                .flat_map(|&(s, n)| row[s..s + n].iter())
                .map(|v| format!("{:.*}", self.decimals, v))
                .collect();
            out.push_str(&line.join(" "));
            out.push('\n');
        }
        out
    }

    /// Writes the file.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.to_text())
    }
}

/// The hierarchy from just after `ROOT <name>` to its closing brace, without recursion: the
/// open joints are a stack, so nesting depth costs heap within `limits`, never stack.
fn parse_hierarchy(lx: &mut Lexer<'_>, root: String, limits: &BvhLimits) -> Result<Vec<Joint>, BvhError> {
    let mut joints: Vec<Joint> = Vec::new();
    let mut open: Vec<usize> = Vec::new();
    let start =
        |lx: &mut Lexer<'_>, joints: &mut Vec<Joint>, open: &mut Vec<usize>, name: String| -> Result<(), BvhError> {
            if joints.len() >= limits.max_joints {
                return Err(lx.err(BvhErrorKind::Limit {
                    what: "joints",
                    limit: limits.max_joints,
                    found: joints.len() + 1,
                }));
            }
            if open.len() >= limits.max_depth {
                return Err(lx.err(BvhErrorKind::Limit {
                    what: "nesting depth",
                    limit: limits.max_depth,
                    found: open.len() + 1,
                }));
            }
            lx.expect("{")?;
            joints.push(Joint {
                name,
                parent: open.last().copied(),
                offset: [0.0; 3],
                channels: Vec::new(),
                end_site: None,
            });
            open.push(joints.len() - 1);
            Ok(())
        };
    start(lx, &mut joints, &mut open, root)?;
    while let Some(&index) = open.last() {
        let t = lx.next("`}`")?;
        match t.to_ascii_uppercase().as_str() {
            "OFFSET" => {
                joints[index].offset = [lx.number("offset x")?, lx.number("offset y")?, lx.number("offset z")?];
            }
            "CHANNELS" => {
                let n = lx.number("channel count")?;
                if !(0.0..=6.0).contains(&n) || n.fract() != 0.0 {
                    return Err(lx.err(BvhErrorKind::Structure(format!("bad channel count {n}"))));
                }
                let mut chans = Vec::new();
                for _ in 0..n as usize {
                    let c = lx.next("channel name")?;
                    chans.push(Channel::parse(c).ok_or_else(|| lx.err(BvhErrorKind::UnknownChannel(c.to_owned())))?);
                }
                joints[index].channels = chans;
            }
            "JOINT" => {
                let name = lx.next("joint name")?.to_owned();
                start(lx, &mut joints, &mut open, name)?;
            }
            "END" => {
                lx.expect("Site")?;
                lx.expect("{")?;
                lx.expect("OFFSET")?;
                joints[index].end_site = Some([lx.number("end x")?, lx.number("end y")?, lx.number("end z")?]);
                lx.expect("}")?;
            }
            "}" => {
                open.pop();
            }
            _ => return Err(lx.err(BvhErrorKind::UnknownKeyword(t.to_owned()))),
        }
    }
    Ok(joints)
}

fn write_joint(out: &mut String, s: &Skeleton, children: &[Vec<usize>], i: usize, depth: usize) {
    let pad = "\t".repeat(depth);
    let j = &s.joints[i];
    let kw = if j.parent.is_none() { "ROOT" } else { "JOINT" };
    let _ = writeln!(out, "{pad}{kw} {}\n{pad}{{", j.name);
    // Offsets print in the shortest form that reads back to the same f64.
    let _ = writeln!(out, "{pad}\tOFFSET {} {} {}", j.offset[0], j.offset[1], j.offset[2]);
    let names: Vec<&str> = j.channels.iter().map(|c| c.name()).collect();
    let _ = writeln!(out, "{pad}\tCHANNELS {} {}", names.len(), names.join(" "));
    for &c in &children[i] {
        write_joint(out, s, children, c, depth + 1);
    }
    if let Some(e) = j.end_site {
        let _ = writeln!(out, "{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {} {} {}\n{pad}\t}}", e[0], e[1], e[2]);
    }
    let _ = writeln!(out, "{pad}}}");
}

/// Euler angles (radians) of a pose's joint in that joint's channel order.
pub fn joint_euler(joint: &Joint, q: Quat) -> [f64; 3] {
    quat_to_euler(joint.rotation_order(), q)
}

/// Local rotation from Euler angles (radians) in the joint's channel order.
pub fn joint_quat(joint: &Joint, angles: [f64; 3]) -> Quat {
    euler_to_quat(joint.rotation_order(), angles)
}
