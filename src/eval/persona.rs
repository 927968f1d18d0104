//! The persona classifier: nearest centroid on per-clip style vectors.

use std::collections::BTreeMap;

/// Per-clip style vector: mean and standard deviation of every feature channel.
pub fn style_vector(data: &[f32], dim: usize) -> Vec<f64> {
    let frames = (data.len() / dim).max(1);
    let mut out = Vec::with_capacity(2 * dim);
    for k in 0..dim {
        let v: Vec<f64> = data.chunks(dim).map(|r| f64::from(r[k])).collect();
        let m = v.iter().sum::<f64>() / frames as f64;
        out.push(m);
        out.push((v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / frames as f64).sqrt());
    }
    out
}

/// Style features the persona classifier keeps (the most discriminative ones on the teacher).
pub const CLASSIFIER_FEATURES: usize = 16;

/// Smallest within-persona standard deviation a style feature is credited with, in the
/// feature's own units (each channel has unit variance over the training frames).
const CLASSIFIER_FLOOR: f64 = 0.1;

/// Nearest-centroid persona classifier on style vectors, restricted to the
/// [`CLASSIFIER_FEATURES`] features with the highest Fisher ratio (between-persona over pooled
/// within-persona variance) on its training motion, each scaled by its pooled within-persona
/// standard deviation, floored at `CLASSIFIER_FLOOR`.
///
/// Why the floor and the selection: the synthetic teacher holds some style features exactly
/// constant (a persona's lean does not vary within a clip, so its spread is ~1e-5 σ). Without a
/// floor such a feature dominates every distance and the clip lands on whichever centroid is
/// largest there, whatever its style; most other features do not depend on the persona at all.
#[derive(Debug, Clone)]
pub struct PersonaClassifier {
    centroids: BTreeMap<String, Vec<f64>>,
    /// Kept feature indices.
    pub(super) features: Vec<usize>,
    /// Scale of each kept feature.
    scale: Vec<f64>,
}

impl PersonaClassifier {
    /// Fits on (style vector, persona) pairs.
    pub fn fit(samples: &[(Vec<f64>, String)]) -> Self {
        let d = samples.first().map_or(0, |s| s.0.len());
        let n = samples.len().max(1) as f64;
        let mut sums: BTreeMap<String, (Vec<f64>, usize)> = BTreeMap::new();
        for (v, p) in samples {
            let e = sums.entry(p.clone()).or_insert_with(|| (vec![0.0; d], 0));
            e.0.iter_mut().zip(v).for_each(|(a, b)| *a += b);
            e.1 += 1;
        }
        let means: BTreeMap<String, Vec<f64>> =
            sums.into_iter().map(|(p, (s, c))| (p, s.iter().map(|x| x / c as f64).collect())).collect();
        let mean: Vec<f64> = (0..d).map(|k| samples.iter().map(|s| s.0[k]).sum::<f64>() / n).collect();
        let within: Vec<f64> =
            (0..d).map(|k| samples.iter().map(|(v, p)| (v[k] - means[p][k]).powi(2)).sum::<f64>() / n).collect();
        let total: Vec<f64> =
            (0..d).map(|k| samples.iter().map(|(v, _)| (v[k] - mean[k]).powi(2)).sum::<f64>() / n).collect();
        let floor = CLASSIFIER_FLOOR * CLASSIFIER_FLOOR;
        let fisher: Vec<f64> = (0..d).map(|k| (total[k] - within[k]).max(0.0) / within[k].max(floor)).collect();
        let mut features: Vec<usize> = (0..d).collect();
        features.sort_by(|&a, &b| fisher[b].total_cmp(&fisher[a]));
        features.truncate(CLASSIFIER_FEATURES);
        let scale = features.iter().map(|&k| within[k].max(floor).sqrt()).collect();
        let centroids = means.into_iter().map(|(p, m)| (p, features.iter().map(|&k| m[k]).collect())).collect();
        Self { centroids, features, scale }
    }

    /// The nearest persona.
    pub fn predict(&self, v: &[f64]) -> String {
        self.centroids
            .iter()
            .map(|(p, c)| {
                (
                    p,
                    self.features
                        .iter()
                        .zip(c)
                        .zip(&self.scale)
                        .map(|((&k, m), s)| ((v[k] - m) / s).powi(2))
                        .sum::<f64>(),
                )
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or_else(String::new, |(p, _)| p.clone())
    }
}
