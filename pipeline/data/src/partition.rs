//! Work partitions for the map-style stages (`score`, `validate`): `--partition i/n` runs the
//! i-th of n contiguous ranges of a stage's units (input files, sampled windows), so several
//! processes or machines can share one stage over a shared filesystem. Each partition stages
//! its results beside the output; whichever partition completes the set writes the table.

/// Parses `i/n` with `0 <= i < n`.
pub fn parse_partition(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}`: expected i/n with 0 <= i < n, e.g. 0/4");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

/// The contiguous range of unit indices of partition `i` of `n` over `units` units (in u128,
/// so that no `i/n` a user can type overflows).
pub fn partition_range(units: usize, i: usize, n: usize) -> std::ops::Range<usize> {
    let bound = |j: usize| (j as u128 * units as u128 / n.max(1) as u128) as usize;
    bound(i)..bound(i + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partitions_cover_all_units_once() {
        for units in [0, 1, 2, 7, 10] {
            for n in 1..5 {
                let mut covered = Vec::new();
                for i in 0..n {
                    covered.extend(partition_range(units, i, n));
                }
                assert_eq!(covered, (0..units).collect::<Vec<_>>(), "{units} units, {n} partitions");
            }
        }
    }

    #[test]
    fn partition_flags_parse() {
        assert_eq!(parse_partition("1/4"), Ok((1, 4)));
        assert!(parse_partition("4/4").is_err());
        assert!(parse_partition("0/0").is_err());
        assert!(parse_partition("x").is_err());
        // The largest partitions a user can type do not overflow.
        let (i, n) = parse_partition("18446744073709551614/18446744073709551615").unwrap();
        assert_eq!(partition_range(10, i, n), 9..10);
        assert_eq!(partition_range(10, 0, n), 0..0);
    }
}
