//! Where each episode's rows are: the one index every reader of an episode table uses.
//!
//! Episode tables (transitions, influence, counterfactuals) hold each episode's rows
//! contiguously with `t = 0, 1, ...` in order. [`EpisodeIndex`] is built while the rows are
//! read, file by file, and checks exactly that as it goes: an episode that appears twice, a
//! gap or a repeated `t` is refused naming the file, the episode and the row. Lookups then are
//! arithmetic: the row of `(episode, t)` is the episode's first row plus `t`.

use crate::table::TableError;
use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

/// First row and length of every episode of a run of rows read in table order.
#[derive(Debug, Clone, Default)]
pub struct EpisodeIndex {
    spans: HashMap<u64, (usize, usize)>,
    rows: usize,
    /// The episode the last row belongs to (its span may continue in the next batch).
    last: Option<u64>,
}

impl EpisodeIndex {
    pub fn new() -> EpisodeIndex {
        EpisodeIndex::default()
    }

    /// The index of one run of rows (`episodes[i]`, `ts[i]` per row) read from `path`.
    pub fn from_rows(episodes: &[u64], ts: &[u32], path: &Path) -> Result<EpisodeIndex, TableError> {
        let mut index = EpisodeIndex::new();
        index.extend(episodes, ts, path)?;
        Ok(index)
    }

    /// Appends the next rows (a file's or a batch's, read from `path`), checking that every
    /// episode's rows are contiguous and count `t = 0, 1, ...` without gaps or repeats.
    pub fn extend(&mut self, episodes: &[u64], ts: &[u32], path: &Path) -> Result<(), TableError> {
        let invalid = |message: String| Err(TableError::Invalid { path: path.to_path_buf(), message });
        if episodes.len() != ts.len() {
            return invalid(format!("{} episode ids for {} steps", episodes.len(), ts.len()));
        }
        // The open episode's (id, first row, length), written back when it closes.
        let mut open = self.last.map(|e| (e, self.spans[&e].0, self.spans[&e].1));
        for (i, (&e, &t)) in episodes.iter().zip(ts).enumerate() {
            let row = self.rows + i;
            if open.map(|o| o.0) != Some(e) {
                if let Some((id, first, len)) = open {
                    self.spans.insert(id, (first, len));
                }
                if self.spans.contains_key(&e) {
                    return invalid(format!(
                        "episode {e} appears again at row {row} after other episodes; a table holds each episode's rows together (redo the stage that wrote it)"
                    ));
                }
                self.spans.insert(e, (row, 0));
                open = Some((e, row, 0));
            }
            let (id, _, len) = open.as_mut().expect("an episode is open");
            if t as usize != *len {
                return invalid(format!(
                    "episode {id} has t = {t} at row {row}, its step {len}; a table holds each episode's steps t = 0, 1, ... in order without gaps or repeats (redo the stage that wrote it)"
                ));
            }
            *len += 1;
        }
        if let Some((id, first, len)) = open {
            self.spans.insert(id, (first, len));
            self.last = Some(id);
        }
        self.rows += episodes.len();
        Ok(())
    }

    /// The row of step `t` of `episode`, if the rows hold it.
    pub fn row(&self, episode: u64, t: u32) -> Option<usize> {
        let &(first, len) = self.spans.get(&episode)?;
        ((t as usize) < len).then_some(first + t as usize)
    }

    /// The rows of `episode`, if the rows hold it.
    pub fn span(&self, episode: u64) -> Option<Range<usize>> {
        self.spans.get(&episode).map(|&(first, len)| first..first + len)
    }

    /// Every episode with its number of steps, in table order.
    pub fn lengths(&self) -> Vec<(u64, usize)> {
        let mut spans: Vec<(usize, u64, usize)> =
            self.spans.iter().map(|(&e, &(first, len))| (first, e, len)).collect();
        spans.sort_unstable();
        spans.into_iter().map(|(_, e, len)| (e, len)).collect()
    }

    /// Rows indexed so far.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Distinct episodes indexed so far.
    pub fn episodes(&self) -> usize {
        self.spans.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_of_steps_across_batches() {
        let path = Path::new("t/part-00000.parquet");
        let mut index = EpisodeIndex::from_rows(&[4, 4, 4, 9], &[0, 1, 2, 0], path).unwrap();
        // Episode 9 continues in the next batch.
        index.extend(&[9, 2], &[1, 0], path).unwrap();
        assert_eq!((index.rows(), index.episodes()), (6, 3));
        assert_eq!(index.row(4, 2), Some(2));
        assert_eq!(index.row(4, 3), None, "past the episode's end");
        assert_eq!(index.row(9, 1), Some(4));
        assert_eq!(index.row(7, 0), None);
        assert_eq!(index.span(9), Some(3..5));
        assert_eq!(index.span(2), Some(5..6));
        assert_eq!(index.lengths(), vec![(4, 3), (9, 2), (2, 1)]);
    }

    #[test]
    fn split_episodes_gaps_and_repeats_are_refused_by_name() {
        let path = Path::new("t/part-00001.parquet");
        let err = |e: &[u64], t: &[u32]| EpisodeIndex::from_rows(e, t, path).unwrap_err().to_string();
        assert!(err(&[1, 1, 2, 1], &[0, 1, 0, 2]).contains("episode 1 appears again at row 3"));
        assert!(err(&[1, 1, 1], &[0, 2, 3]).contains("episode 1 has t = 2 at row 1"));
        assert!(err(&[1, 1], &[0, 0]).contains("episode 1 has t = 0 at row 1"));
        assert!(err(&[5], &[1]).contains("episode 5 has t = 1 at row 0"));
        assert!(err(&[5], &[1]).contains("part-00001.parquet"));
        // Across batches too.
        let mut index = EpisodeIndex::from_rows(&[1, 2], &[0, 0], path).unwrap();
        assert!(index.extend(&[1], &[1], path).unwrap_err().to_string().contains("appears again"));
    }
}
