//! Splitting a bake across machines without a scheduler: every process computes the same
//! balanced assignment of lines to shards and bakes only its own. The shard comes from
//! `--shard INDEX/COUNT`, or from a Kubernetes Indexed Job (`JOB_COMPLETION_INDEX`, with the
//! count in `PERSONA_GESTOR_SHARDS`), or from a Slurm array (`SLURM_ARRAY_TASK_ID`,
//! `SLURM_ARRAY_TASK_COUNT`, `SLURM_ARRAY_TASK_MIN`, `SLURM_ARRAY_TASK_STEP`: a range, stepped or
//! not; a list of ids is refused where it would misassign).

use std::collections::BTreeMap;

pub use persona_gestor_motion::bake::Shard;

/// Assigns lines (id, cache key, seconds) to `count` shards, balanced by duration: longest
/// first (ties by key), each to the shard with the least work so far (ties to the lowest).
/// The same input gives the same assignment in every process.
pub fn assign(lines: &[(String, String, f64)], count: usize) -> BTreeMap<String, usize> {
    let mut order: Vec<&(String, String, f64)> = lines.iter().collect();
    order.sort_by(|a, b| b.2.total_cmp(&a.2).then_with(|| a.1.cmp(&b.1)).then_with(|| a.0.cmp(&b.0)));
    let mut load = vec![0.0f64; count.max(1)];
    let mut out = BTreeMap::new();
    for (id, _, seconds) in order {
        let (best, _) =
            load.iter().enumerate().fold((0, f64::INFINITY), |acc, (i, &l)| if l < acc.1 { (i, l) } else { acc });
        load[best] += seconds.max(0.0);
        out.insert(id.clone(), best);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignment_balances_by_duration_and_is_stable() {
        let lines: Vec<(String, String, f64)> = (0..40)
            .map(|i| {
                (format!("line{i:02}"), format!("{:08x}", (i * 2_654_435_761u64) % 1_000_003), 1.0 + (i % 7) as f64)
            })
            .collect();
        let a = assign(&lines, 3);
        let mut shuffled = lines.clone();
        shuffled.reverse();
        assert_eq!(a, assign(&shuffled, 3), "the input order does not matter");
        let load = |s: usize| lines.iter().filter(|l| a[&l.0] == s).map(|l| l.2).sum::<f64>();
        let (lo, hi) = (0..3).map(load).fold((f64::MAX, 0.0f64), |(lo, hi), l| (lo.min(l), hi.max(l)));
        assert!(hi - lo <= 7.0, "shards carry {lo}..{hi} s");
        assert_eq!(assign(&lines, 1).values().filter(|&&s| s != 0).count(), 0);
    }
}
