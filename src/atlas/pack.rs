//! Skyline bottom-left rectangle packing of charts into pages. Rectangles go in by
//! decreasing height; each is put at the lowest (then leftmost) place on a page's skyline.
//! Only the most recent pages stay open, which bounds the work for scenes with many charts.

/// Where a rectangle went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    pub page: u32,
    pub origin: [u32; 2],
}

/// Pages still tried for new rectangles.
const OPEN_PAGES: usize = 4;

struct Skyline {
    /// (x, y, width) segments covering [0, page) left to right.
    segments: Vec<(u32, u32, u32)>,
}

impl Skyline {
    fn find(&self, w: u32, h: u32, width: u32, height: u32) -> Option<(usize, u32, u32)> {
        let mut best: Option<(usize, u32, u32)> = None;
        for i in 0..self.segments.len() {
            let x = self.segments[i].0;
            if x + w > width {
                break;
            }
            let mut y = 0;
            let mut covered = 0;
            let mut j = i;
            while covered < w {
                y = y.max(self.segments[j].1);
                covered += self.segments[j].2;
                j += 1;
            }
            if y + h <= height && best.is_none_or(|b| (y, x) < (b.2, b.1)) {
                best = Some((i, x, y));
            }
        }
        best
    }

    fn place(&mut self, i: usize, x: u32, y: u32, w: u32, h: u32) {
        let mut rest = Vec::new();
        let end = x + w;
        for &(sx, sy, sw) in &self.segments[i..] {
            let s_end = sx + sw;
            if s_end <= end {
                continue;
            }
            if sx < end {
                rest.push((end, sy, s_end - end));
            } else {
                rest.push((sx, sy, sw));
            }
        }
        self.segments.truncate(i);
        self.segments.push((x, y + h, w));
        self.segments.extend(rest);
        // Merge neighbours at the same height to keep the skyline short.
        let mut merged: Vec<(u32, u32, u32)> = Vec::with_capacity(self.segments.len());
        for s in self.segments.drain(..) {
            match merged.last_mut() {
                Some(last) if last.1 == s.1 => last.2 += s.2,
                _ => merged.push(s),
            }
        }
        self.segments = merged;
    }
}

/// A chart that fits no page.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("chart of {chart:?} texels cannot be packed into {page:?} pages")]
pub struct PackError {
    /// The chart's [width, height] in texels.
    pub chart: [u32; 2],
    /// The page's [width, height].
    pub page: [u32; 2],
}

/// Packs rectangles (`[width, height]` in texels) into `width`×`height` pages.
pub fn pack(sizes: &[[u32; 2]], width: u32, height: u32) -> Result<Vec<Placement>, PackError> {
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| {
        (
            std::cmp::Reverse(sizes[i][1]),
            std::cmp::Reverse(sizes[i][0]),
            i,
        )
    });
    let mut pages: Vec<Skyline> = Vec::new();
    let mut out = vec![
        Placement {
            page: 0,
            origin: [0, 0]
        };
        sizes.len()
    ];
    for i in order {
        let [w, h] = sizes[i];
        if w > width || h > height || w == 0 || h == 0 {
            return Err(PackError {
                chart: [w, h],
                page: [width, height],
            });
        }
        let first_open = pages.len().saturating_sub(OPEN_PAGES);
        let found = (first_open..pages.len())
            .find_map(|p| pages[p].find(w, h, width, height).map(|f| (p, f)));
        let (p, (seg, x, y)) = match found {
            Some(f) => f,
            None => {
                pages.push(Skyline {
                    segments: vec![(0, 0, width)],
                });
                let p = pages.len() - 1;
                (
                    p,
                    pages[p]
                        .find(w, h, width, height)
                        .expect("fits an empty page"),
                )
            }
        };
        pages[p].place(seg, x, y, w, h);
        out[i] = Placement {
            page: p as u32,
            origin: [x, y],
        };
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectangles_never_overlap_and_stay_on_their_page() {
        let sizes: Vec<[u32; 2]> = (0..300)
            .map(|i| [1 + (i * 7) % 37, 1 + (i * 13) % 29])
            .collect();
        let placed = pack(&sizes, 128, 128).unwrap();
        for (i, (a, sa)) in placed.iter().zip(&sizes).enumerate() {
            assert!(a.origin[0] + sa[0] <= 128 && a.origin[1] + sa[1] <= 128);
            for (b, sb) in placed[i + 1..].iter().zip(&sizes[i + 1..]) {
                let apart = a.page != b.page
                    || a.origin[0] + sa[0] <= b.origin[0]
                    || b.origin[0] + sb[0] <= a.origin[0]
                    || a.origin[1] + sa[1] <= b.origin[1]
                    || b.origin[1] + sb[1] <= a.origin[1];
                assert!(apart, "{a:?} {sa:?} overlaps {b:?} {sb:?}");
            }
        }
        assert!(
            placed.iter().any(|p| p.page > 0),
            "300 rectangles need more than one 128² page"
        );
        assert!(pack(&[[200, 1]], 128, 128).is_err());
    }
}
