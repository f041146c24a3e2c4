//! Order statistics of reported figures. Every table, plot and summary that says "median",
//! "q1" or "p95" means the same thing: the quantile by linear interpolation between the closest
//! ranks (Hyndman & Fan type 7, NumPy's and R's default). The median of an even count is the
//! mean of the middle two; p95 of 20 values lies between the 19th and the 20th.
//!
//! Robust estimators inside the pipeline (a median residual that rejects outliers) select an
//! order statistic in place instead; they are not reported figures. The latency percentiles of
//! the benches (`bench rcm`, `bench realtime`, `bench link`) come from an HdrHistogram at three
//! significant digits: the smallest recorded value at or above the rank.

/// The `q`-quantile (0 ≤ q ≤ 1) of values already sorted ascending; `None` when empty or `q`
/// is outside [0, 1].
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return None;
    }
    let position = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (position - lo as f64))
}

/// The `q`-quantile of `values` in any order (NaNs sort last, as `f64::total_cmp` orders them).
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    quantile_sorted(&sorted, q)
}

/// The median of `values` in any order.
pub fn median(values: &[f64]) -> Option<f64> {
    quantile(values, 0.5)
}

/// The pipeline's robust order statistic: the element of rank `len / 2` (the upper median of an
/// even count), selected in place in O(n) without allocating; reorders `values`. `None` when
/// empty. NaNs rank last (`f64::total_cmp`).
pub fn upper_median_in_place(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    Some(*values.select_nth_unstable_by(mid, f64::total_cmp).1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn known_quantiles() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        let twenty: Vec<f64> = (1..=20).map(f64::from).collect();
        assert!((quantile(&twenty, 0.95).unwrap() - 19.05).abs() < 1e-12);
        assert_eq!(quantile(&twenty, 0.0), Some(1.0));
        assert_eq!(quantile(&twenty, 1.0), Some(20.0));
        assert_eq!(median(&[]), None);
        assert_eq!(quantile(&[1.0], 1.5), None);
        assert_eq!(upper_median_in_place(&mut [4.0, 1.0, 3.0, 2.0]), Some(3.0));
        assert_eq!(upper_median_in_place(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(upper_median_in_place(&mut []), None);
    }

    proptest! {
        #[test]
        fn a_quantile_lies_between_its_neighbouring_ranks(values in proptest::collection::vec(-1e6f64..1e6, 1..200), q in 0.0f64..=1.0) {
            let mut sorted = values.clone();
            sorted.sort_by(f64::total_cmp);
            let v = quantile(&values, q).unwrap();
            let position = q * (sorted.len() - 1) as f64;
            prop_assert!(sorted[position.floor() as usize] <= v && v <= sorted[position.ceil() as usize]);
            // Monotone in q.
            prop_assert!(quantile(&values, q * 0.5).unwrap() <= v);
        }
    }
}
