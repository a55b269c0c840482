//! The priority tree: for every slot its priority `p^α`, with the sum (to sample
//! proportionally) and the minimum (for the largest importance weight) over every subtree.
//!
//! It is 8-ary, not binary: the 8 children of a node are adjacent, one cache line of f64, so a
//! descent over 1M slots reads 7 lines instead of 20 scattered ones. Levels are stored
//! separately (`level[0]` = slots), each node `j` of level `k + 1` summarising nodes
//! `8j .. 8j + 8` of level `k`. Nodes are f64 so a 1M-slot sum keeps its small terms; internal
//! nodes are always recomputed from their children, never nudged by deltas, so no drift
//! builds up.

const B: usize = 8;

pub(crate) struct PriorityTree {
    sum: Vec<Vec<f64>>,
    min: Vec<Vec<f64>>,
    // Scratch: nodes to recompute on the next level.
    dirty: Vec<usize>,
}

/// Nodes per level, slots first, up to the root.
fn level_sizes(capacity: usize) -> Vec<usize> {
    let mut sizes = vec![capacity.max(1)];
    while let Some(&n) = sizes.last()
        && n > 1
    {
        sizes.push(n.div_ceil(B));
    }
    sizes
}

impl PriorityTree {
    pub(crate) fn new(capacity: usize) -> Self {
        let sizes = level_sizes(capacity);
        Self {
            sum: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            min: sizes.iter().map(|&n| vec![f64::INFINITY; n]).collect(),
            dirty: Vec::new(),
        }
    }

    /// Memory a tree over `capacity` slots takes (its two f64 trees).
    pub(crate) fn bytes(capacity: usize) -> u64 {
        level_sizes(capacity).iter().map(|&n| n as u64 * 16).sum()
    }

    pub(crate) fn get(&self, slot: usize) -> f64 {
        self.sum[0][slot]
    }

    pub(crate) fn total(&self) -> f64 {
        self.sum[self.sum.len() - 1][0]
    }

    /// Smallest priority over slots ever set.
    pub(crate) fn min(&self) -> f64 {
        self.min[self.min.len() - 1][0]
    }

    /// Sets `slots[i]` to `values[i]` and recomputes the ancestors, one level at a time.
    pub(crate) fn set(&mut self, slots: &[usize], values: impl Iterator<Item = f64>) {
        self.dirty.clear();
        for (&s, v) in slots.iter().zip(values) {
            self.sum[0][s] = v;
            self.min[0][s] = v;
            self.dirty.push(s / B);
        }
        self.fix_up();
    }

    /// Sets the contiguous slots `start..start + values.len()` to `values`.
    pub(crate) fn set_range(&mut self, start: usize, values: impl ExactSizeIterator<Item = f64>) {
        let n = values.len();
        for (s, v) in (start..start + n).zip(values) {
            self.sum[0][s] = v;
            self.min[0][s] = v;
        }
        self.fix_range(start, n);
    }

    /// Empties the slots `start..start + n`: no mass to sample, and out of the minimum.
    pub(crate) fn clear_range(&mut self, start: usize, n: usize) {
        self.sum[0][start..start + n].fill(0.0);
        self.min[0][start..start + n].fill(f64::INFINITY);
        self.fix_range(start, n);
    }

    fn fix_range(&mut self, start: usize, n: usize) {
        self.dirty.clear();
        if n > 0 {
            self.dirty.extend(start / B..=(start + n - 1) / B);
        }
        self.fix_up();
    }

    fn fix_up(&mut self) {
        for k in 1..self.sum.len() {
            // Neighbouring slots share parents; sampled ones rarely do, so this is cheap.
            self.dirty.dedup();
            let (lower_sum, upper_sum) = self.sum.split_at_mut(k);
            let (lower_min, upper_min) = self.min.split_at_mut(k);
            let (child_sum, child_min) = (&lower_sum[k - 1], &lower_min[k - 1]);
            let (node_sum, node_min) = (&mut upper_sum[0], &mut upper_min[0]);
            for j in self.dirty.iter_mut() {
                let children = B * *j..(B * *j + B).min(child_sum.len());
                node_sum[*j] = child_sum[children.clone()].iter().sum();
                node_min[*j] = child_min[children]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min);
                *j /= B;
            }
        }
    }

    /// For each target `u` in `[0, total)`, the slot where the running sum of priorities
    /// passes `u`. All descents advance together, one level at a time, so their memory loads
    /// overlap instead of waiting on each other. A descent never ends on a zero slot while
    /// the total is positive: rounding past the last child with mass steps back to it.
    pub(crate) fn find_all(&self, targets: &mut [f64], slots: &mut Vec<usize>) {
        slots.clear();
        slots.resize(targets.len(), 0);
        let top = self.sum.len() - 1;
        for k in (0..top).rev() {
            let level = &self.sum[k];
            for (node, u) in slots.iter_mut().zip(targets.iter_mut()) {
                let base = B * *node;
                let end = (base + B).min(level.len());
                let mut c = base;
                while c + 1 < end && *u >= level[c] {
                    *u -= level[c];
                    c += 1;
                }
                while level[c] <= 0.0 && c > base {
                    c -= 1;
                }
                *node = c;
                // This descent's children on the next level are read one pass from now.
                if k > 0 {
                    crate::prefetch(&self.sum[k - 1][(B * c).min(self.sum[k - 1].len() - 1)..]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_and_mins_follow_updates() {
        for cap in [1, 5, 8, 9, 64, 65, 1000] {
            let mut t = PriorityTree::new(cap);
            let values: Vec<f64> = (0..cap).map(|i| 1.0 + (i * 7 % 11) as f64).collect();
            t.set_range(0, values.iter().copied());
            assert_eq!(t.total(), values.iter().sum::<f64>(), "cap {cap}");
            assert_eq!(t.min(), 1.0);
            t.set(&[cap - 1, 0], [0.5, 100.0].into_iter());
            let want = values.iter().sum::<f64>() - values[cap - 1] - values[0] + 0.5 + 100.0;
            if cap > 1 {
                assert!((t.total() - want).abs() < 1e-9, "cap {cap}");
            }
            assert_eq!(t.min(), if cap > 1 { 0.5 } else { 100.0 });
        }
    }

    #[test]
    fn prefix_search_lands_on_the_right_slot() {
        let mut t = PriorityTree::new(70);
        let mut v = vec![0.0; 70];
        v[0] = 1.0;
        v[2] = 2.0;
        v[9] = 3.0;
        v[64] = 4.0;
        t.set_range(0, v.iter().copied());
        let mut u = vec![0.0, 0.99, 1.0, 2.5, 3.0, 5.99, 6.0, 9.99, 10.0, 1e9];
        let mut slots = Vec::new();
        t.find_all(&mut u, &mut slots);
        // 10.0 and beyond are past the total: they end on the last slot holding mass.
        assert_eq!(slots, vec![0, 0, 2, 2, 9, 9, 64, 64, 64, 64]);
    }
}
