//! A cache-friendly copy of a volume for ray casting: 16 x 16 x 16 bricks.
//!
//! In the NIfTI order (first axis fastest) a ray along the second axis, the usual direction of
//! a C-arm view, jumps a whole row (2 KiB on the example CT) at every voxel, so it spreads over
//! hundreds of pages and defeats the prefetcher once the volume outgrows the caches. In 16³
//! bricks (16 KiB each) a ray stays within a few pages for 16 voxels, and the rays of a detector
//! tile walk through the same bricks. On the example CT (139 MB) this and tiled rendering made
//! Siddon about 3 times faster; 4³, 8³ and 32³ bricks were slower than 16³ (measured on that CT
//! at 128 x 128).
//!
//! The brick offset of voxel `(i, j, k)` separates into `x[i] + y[j] + z[k]`, three small tables,
//! so a ray walk updates its position with one table lookup per step. The tables have one extra
//! entry at each end (indices -1 and n) holding `len`: a walk that rounding takes one step off
//! the grid lands on an index >= `len`, which callers skip.

/// Brick size along each axis (voxels).
const BS: [usize; 3] = [16, 16, 16];

/// A volume's voxels in 16³ bricks, with the per-axis offset tables.
#[derive(Debug, Clone)]
pub(crate) struct Bricks<T> {
    /// Voxels, brick after brick (first axis fastest over bricks and inside each brick);
    /// padding voxels are `T::default()`.
    pub(crate) data: Vec<T>,
    /// `tables[a][i + 1]` is the offset contribution of index `i` along axis `a`, for
    /// `i` in `-1..=n_a`; the two end entries are `data.len()`.
    pub(crate) tables: [Vec<usize>; 3],
}

impl<T: Copy + Default> Bricks<T> {
    pub(crate) fn new(dims: [usize; 3], data: &[T]) -> Self {
        let nb = [dims[0].div_ceil(BS[0]), dims[1].div_ceil(BS[1]), dims[2].div_ceil(BS[2])];
        let brick = BS[0] * BS[1] * BS[2];
        let len = nb[0] * nb[1] * nb[2] * brick;
        // Offset of brick row/slice along each axis, and of the voxel inside the brick.
        let outer = [brick, brick * nb[0], brick * nb[0] * nb[1]];
        let inner = [1, BS[0], BS[0] * BS[1]];
        let tables: [Vec<usize>; 3] = std::array::from_fn(|a| {
            let mut t = Vec::with_capacity(dims[a] + 2);
            t.push(len);
            t.extend((0..dims[a]).map(|i| (i / BS[a]) * outer[a] + (i % BS[a]) * inner[a]));
            t.push(len);
            t
        });
        let mut out = vec![T::default(); len];
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                let row = &data[dims[0] * (j + dims[1] * k)..][..dims[0]];
                let base = tables[1][j + 1] + tables[2][k + 1];
                for (i, v) in row.iter().enumerate() {
                    out[base + tables[0][i + 1]] = *v;
                }
            }
        }
        Self { data: out, tables }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn offset<T>(b: &Bricks<T>, axis: usize, index: isize) -> usize {
        b.tables[axis][(index + 1) as usize]
    }

    #[test]
    fn every_voxel_has_its_own_slot_and_value() {
        let dims = [21, 37, 3];
        let data: Vec<u32> = (0..21 * 37 * 3).collect();
        let b = Bricks::new(dims, &data);
        let mut seen = std::collections::HashSet::new();
        for k in 0..3 {
            for j in 0..37 {
                for i in 0..21 {
                    let o = offset(&b, 0, i) + offset(&b, 1, j) + offset(&b, 2, k);
                    assert!(seen.insert(o));
                    assert_eq!(b.data[o], data[i as usize + 21 * (j as usize + 37 * k as usize)]);
                }
            }
        }
        // Off-grid positions land beyond the data.
        assert!(offset(&b, 0, -1) + offset(&b, 1, 0) + offset(&b, 2, 0) >= b.data.len());
        assert!(offset(&b, 0, 0) + offset(&b, 1, 37) + offset(&b, 2, 0) >= b.data.len());
    }
}
