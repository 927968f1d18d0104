//! Contact sheets for reports: one line's motion as stick figures over time, one row per source
//! (the teacher, then each sampler), seen from the front, with each wrist's path since the
//! previous column, so amplitude and speed can be compared by eye. SVG, no dependency.

use persona_gestor_motion::rotation::Vec3;
use persona_gestor_motion::skeleton::Skeleton;

/// One row of a sheet: world positions per frame (any number of frames).
#[derive(Debug, Clone)]
pub struct SheetRow {
    /// Row label, e.g. `teacher` or `DDIM-20`.
    pub label: String,
    /// Joint positions per frame.
    pub frames: Vec<Vec<Vec3>>,
}

const CELL_W: f64 = 96.0;
const CELL_H: f64 = 150.0;
const LABEL_W: f64 = 92.0;
const TOP: f64 = 40.0;

/// An SVG sheet of `rows`, `columns` figures per row spread evenly over the shortest row, each
/// centred on its root horizontally. All figures share one scale, so sizes compare across rows.
pub fn contact_sheet(title: &str, skeleton: &Skeleton, rows: &[SheetRow], fps: f64, columns: usize) -> String {
    let columns = columns.max(1);
    let frames = rows.iter().map(|r| r.frames.len()).min().unwrap_or(0);
    let picks: Vec<usize> =
        (0..columns).map(|c| if columns == 1 { 0 } else { c * frames.saturating_sub(1) / (columns - 1) }).collect();
    let wrists: Vec<usize> = ["LeftHand", "RightHand"].iter().filter_map(|n| skeleton.index(n)).collect();
    // Centre every figure on its root's horizontal position; y stays world height.
    let local = |p: &[Vec3], j: usize| -> (f64, f64) { (p[j][0] - p[0][0], p[j][1]) };
    let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for r in rows {
        for &f in &picks {
            if let Some(p) = r.frames.get(f) {
                for j in 0..p.len().min(skeleton.len()) {
                    let (x, y) = local(p, j);
                    lo = (lo.0.min(x), lo.1.min(y));
                    hi = (hi.0.max(x), hi.1.max(y));
                }
            }
        }
    }
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-6);
    let scale = 0.9 * (CELL_H - 20.0).min(CELL_W * 1.4) / span;
    let (w, h) = (LABEL_W + CELL_W * columns as f64, TOP + CELL_H * rows.len() as f64 + 10.0);
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w:.0}' height='{h:.0}' font-family='sans-serif' font-size='11'>\n<rect width='100%' height='100%' fill='white'/>\n<style>.b{{fill:none;stroke:#2471a3;stroke-width:1.4}}.w{{fill:none;stroke:#f5b041;stroke-width:1}}</style>\n"
    );
    s += &format!("<text x='{:.0}' y='18' text-anchor='middle' font-size='13'>{}</text>\n", w / 2.0, escape(title));
    for (c, &f) in picks.iter().enumerate() {
        s += &format!(
            "<text x='{:.1}' y='34' text-anchor='middle' fill='#566573'>{:.1} s</text>\n",
            LABEL_W + CELL_W * (c as f64 + 0.5),
            f as f64 / fps
        );
    }
    for (ri, row) in rows.iter().enumerate() {
        let y0 = TOP + CELL_H * ri as f64;
        s += &format!("<text x='6' y='{:.1}'>{}</text>\n", y0 + CELL_H / 2.0, escape(&row.label));
        for (c, &f) in picks.iter().enumerate() {
            let Some(p) = row.frames.get(f) else { continue };
            let cx = LABEL_W + CELL_W * (c as f64 + 0.5);
            let base = y0 + CELL_H - 10.0;
            let to_px = |(x, y): (f64, f64)| (cx + (x - (lo.0 + hi.0) / 2.0) * scale, base - (y - lo.1) * scale);
            // Wrist paths since the previous column (root-centred per frame).
            let from = if c == 0 { f } else { picks[c - 1] };
            for &j in &wrists {
                let pts: Vec<String> = (from..=f)
                    .filter_map(|k| row.frames.get(k))
                    .map(|q| {
                        let (x, y) = to_px(local(q, j));
                        format!("{x:.1},{y:.1}")
                    })
                    .collect();
                s += &format!("<polyline class='w' points='{}'/>\n", pts.join(" "));
            }
            // One path per figure, a move and a line per bone (a third of the bytes of
            // one element per bone: a report has dozens of rows).
            let mut d = String::new();
            for (j, joint) in skeleton.joints.iter().enumerate().take(p.len()) {
                if let Some(parent) = joint.parent {
                    let ((x1, y1), (x2, y2)) = (to_px(local(p, parent)), to_px(local(p, j)));
                    d += &format!("M{x1:.1} {y1:.1}L{x2:.1} {y2:.1}");
                }
            }
            s += &format!("<path class='b' d='{d}'/>\n");
        }
    }
    s + "</svg>\n"
}

fn escape(t: &str) -> String {
    t.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('\'', "&apos;")
}

#[cfg(test)]
mod tests {
    use super::{SheetRow, contact_sheet};
    use persona_gestor_motion::skeleton::Skeleton;

    #[test]
    fn a_sheet_draws_every_bone_of_every_figure() {
        let sk = Skeleton::canonical_humanoid(false);
        let rest = sk.forward_kinematics(&sk.rest_pose()).positions;
        let rows = vec![
            SheetRow { label: "teacher".into(), frames: vec![rest.clone(); 30] },
            SheetRow { label: "a <b>".into(), frames: vec![rest; 40] },
        ];
        let svg = contact_sheet("line 1", &sk, &rows, 20.0, 5);
        let bones = sk.joints.iter().filter(|j| j.parent.is_some()).count();
        let figures: Vec<&str> = svg.split("<path class='b' d='").skip(1).collect();
        assert_eq!(figures.len(), 2 * 5, "a path per figure");
        for f in &figures {
            let d = &f[..f.find('\'').expect("closed")];
            assert_eq!((d.matches('M').count(), d.matches('L').count()), (bones, bones), "a segment per bone");
        }
        // Columns span the shorter row: 0 to 29 frames is 0.0 to 1.4 s.
        assert!(svg.contains(">1.4 s<") && svg.contains(">0.0 s<"), "{svg}");
        assert!(svg.contains("a &lt;b&gt;"));
    }
}
