//! Minimal SVG line plots for reports (loss curves, metric-vs-steps), no plotting dependency.

/// One named series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
}

const COLOURS: [&str; 6] = ["#c0392b", "#2471a3", "#229954", "#b7950b", "#7d3c98", "#566573"];

/// An SVG line chart of `series` with a title and axis labels; `log_y` plots log10(y).
pub fn line_chart(title: &str, x_label: &str, y_label: &str, series: &[Series], log_y: bool) -> String {
    let (w, h, pad) = (720.0, 420.0, 60.0);
    let tf = |y: f64| if log_y { y.max(1e-12).log10() } else { y };
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().map(|&(x, y)| (x, tf(y))))
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let (x0, x1) = pts.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = pts.iter().fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let (x1, y1) = (if x1 > x0 { x1 } else { x0 + 1.0 }, if y1 > y0 { y1 } else { y0 + 1.0 });
    let sx = |x: f64| pad + (w - 2.0 * pad) * (x - x0) / (x1 - x0);
    let sy = |y: f64| h - pad - (h - 2.0 * pad) * (y - y0) / (y1 - y0);
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n"
    );
    s += &format!("<text x='{}' y='22' text-anchor='middle' font-size='14'>{title}</text>\n", w / 2.0);
    s += &format!(
        "<line x1='{pad}' y1='{}' x2='{}' y2='{}' stroke='black'/><line x1='{pad}' y1='{pad}' x2='{pad}' y2='{}' stroke='black'/>\n",
        h - pad,
        w - pad,
        h - pad,
        h - pad
    );
    s += &format!("<text x='{}' y='{}' text-anchor='middle'>{x_label}</text>\n", w / 2.0, h - 15.0);
    s += &format!(
        "<text x='15' y='{}' transform='rotate(-90 15 {})' text-anchor='middle'>{y_label}{}</text>\n",
        h / 2.0,
        h / 2.0,
        if log_y { " (log10)" } else { "" }
    );
    for k in 0..=4 {
        let (xv, yv) = (x0 + (x1 - x0) * k as f64 / 4.0, y0 + (y1 - y0) * k as f64 / 4.0);
        s += &format!("<text x='{}' y='{}' text-anchor='middle'>{:.3}</text>\n", sx(xv), h - pad + 16.0, xv);
        s += &format!("<text x='{}' y='{}' text-anchor='end'>{:.3}</text>\n", pad - 4.0, sy(yv) + 4.0, yv);
    }
    for (i, ser) in series.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        let path: Vec<String> = ser
            .points
            .iter()
            .map(|&(x, y)| (x, tf(y)))
            .filter(|p| p.1.is_finite())
            .map(|(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
            .collect();
        // Past the palette, series repeat its colours dashed.
        let dash = if (i / COLOURS.len()) % 2 == 1 { " stroke-dasharray='6 3'" } else { "" };
        s += &format!("<polyline fill='none' stroke='{c}' stroke-width='1.5'{dash} points='{}'/>\n", path.join(" "));
        s += &format!(
            "<text x='{}' y='{}' fill='{c}'>{}</text>\n",
            w - pad - 120.0,
            pad + 16.0 * (i as f64 + 1.0),
            ser.label
        );
    }
    s + "</svg>\n"
}
