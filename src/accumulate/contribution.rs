//! What a baked light put on the lightmap, kept so that taking it out, or re-powering it,
//! is arithmetic on memory instead of tracing rays again (issue 14, item 6).
//!
//! A light's fixed-point contribution to a texel is quantize((c·g)·f) per channel
//! ([`kernel::quantized_term`]): c is its packed power, g the geometric factor of its shape
//! at the texel, f the open fraction of its shadow targets. Neither g nor f depends on the
//! power. A [`Contribution`] records (texel, g, f) for every texel the light lit when it was
//! evaluated; from it, subtracting the light, or replacing it by a light of the same shape
//! and another power, runs the very f32 operations an evaluation would run, so the bits are
//! those of evaluating again (invariant 2 of docs/invariants.md holds exactly).
//!
//! A record stays true while the lightmap holds the light as it was recorded. A
//! differential re-evaluation that moves the light into a newer epoch carries it
//! ([`carried`]): the terms on the texels it evaluated again are replaced by what it found. Records are bounded by a [`ContributionBudget`]: a light that does not fit is
//! not recorded, and is evaluated as before when it leaves.

use super::kernel;
use crate::lightmap::Lightmap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// One lit texel of a light: its index in its page and the light's two factors there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Term {
    pub texel: u32,
    pub g: f32,
    pub f: f32,
}

/// The terms of one light, by page; counted against the budget that admitted it until
/// dropped.
#[derive(Debug)]
pub struct Contribution {
    pages: PageTerms,
    bytes: usize,
    used: Arc<AtomicUsize>,
}

impl Contribution {
    /// (page, terms) pairs, pages ascending.
    pub fn pages(&self) -> &[(u32, Vec<Term>)] {
        &self.pages
    }

    /// The terms less those on texels `gone(page, texel)`, or None where none is gone. What
    /// is left is the record of the light on the texels that stay: each term is that
    /// texel's alone.
    pub fn without(&self, gone: impl Fn(u32, u32) -> bool) -> Option<PageTerms> {
        let touches = self
            .pages
            .iter()
            .any(|(p, terms)| terms.iter().any(|t| gone(*p, t.texel)));
        touches.then(|| {
            self.pages
                .iter()
                .map(|(p, terms)| {
                    let kept = terms.iter().filter(|t| !gone(*p, t.texel)).copied();
                    (*p, kept.collect::<Vec<_>>())
                })
                .filter(|(_, terms)| !terms.is_empty())
                .collect()
        })
    }
}

impl Drop for Contribution {
    fn drop(&mut self) {
        self.used.fetch_sub(self.bytes, Ordering::Relaxed);
    }
}

/// Whether a light of packed power `c` can be kept as terms: every channel finite and not
/// negative, one positive. Then it lights a texel exactly where g > 0 and a target is open,
/// whatever such power it is given later, so the terms say everything it does.
pub fn recordable(c: [f32; 4]) -> bool {
    let rgb = &c[..3];
    rgb.iter().all(|v| v.is_finite() && *v >= 0.0) && rgb.iter().any(|v| *v > 0.0)
}

/// The memory contributions may hold, shared by every record it admitted.
#[derive(Clone, Debug)]
pub struct ContributionBudget {
    limit: usize,
    used: Arc<AtomicUsize>,
}

impl ContributionBudget {
    pub fn new(limit_bytes: usize) -> ContributionBudget {
        ContributionBudget {
            limit: limit_bytes,
            used: Arc::default(),
        }
    }

    /// Bytes held by live records.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }

    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Whether recording is on at all.
    pub fn enabled(&self) -> bool {
        self.limit > 0
    }

    /// A record of `pages` (page, terms), or None where it does not fit.
    pub fn admit(&self, pages: PageTerms) -> Option<Arc<Contribution>> {
        let bytes = std::mem::size_of::<Contribution>()
            + pages
                .iter()
                .map(|(_, t)| 16 + t.len() * std::mem::size_of::<Term>())
                .sum::<usize>();
        let mut used = self.used.load(Ordering::Relaxed);
        loop {
            if used + bytes > self.limit {
                return None;
            }
            match self.used.compare_exchange_weak(
                used,
                used + bytes,
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => break,
                Err(now) => used = now,
            }
        }
        Some(Arc::new(Contribution {
            pages,
            bytes,
            used: self.used.clone(),
        }))
    }
}

/// A light's terms by page: (page, terms), pages ascending.
pub type PageTerms = Vec<(u32, Vec<Term>)>;

/// A change of one light applied from its terms: the power it had (subtracted) and the
/// power it has now (added), either absent.
pub struct Repower {
    pub terms: Arc<Contribution>,
    pub old: Option<[f32; 4]>,
    pub new: Option<[f32; 4]>,
}

/// Applies changes from terms to the lightmap, one page delta per page they touch; the
/// number of terms applied.
pub fn apply(lightmap: &mut Lightmap, changes: &[Repower]) -> u64 {
    use rayon::prelude::*;
    let scale = lightmap.scale;
    let mut applied = 0;
    for page in 0..lightmap.pages.len() {
        let on_page: Vec<(&Repower, &[Term])> = changes
            .iter()
            .filter_map(|r| {
                let (_, terms) = r.terms.pages.iter().find(|(p, _)| *p as usize == page)?;
                Some((r, &terms[..]))
            })
            .collect();
        if on_page.is_empty() {
            continue;
        }
        let len = lightmap.pages[page].sums.len();
        let terms: usize = on_page.iter().map(|(_, t)| t.len()).sum();
        applied += terms as u64;
        let sum_into = |d: &mut Vec<[i64; 3]>, part: &[(&Repower, &[Term])]| {
            for (r, terms) in part {
                add_terms(d, r, terms, scale);
            }
        };
        // Integer sums are the same bits in any order, so the changes can be split between
        // threads, each summing into a delta of its own. Only where the terms outnumber
        // the page's texels: adding the deltas up is a pass over the page.
        let threads = rayon::current_num_threads();
        let delta = if threads > 1 && terms > len.max(1 << 14) && on_page.len() > 1 {
            on_page
                .par_chunks(on_page.len().div_ceil(threads))
                .map(|part| {
                    let mut d = vec![[0; 3]; len];
                    sum_into(&mut d, part);
                    d
                })
                .reduce_with(|mut a, b| {
                    for (x, y) in a.iter_mut().zip(&b) {
                        for k in 0..3 {
                            x[k] = x[k].wrapping_add(y[k]);
                        }
                    }
                    a
                })
                .expect("at least one part")
        } else {
            let mut d = vec![[0; 3]; len];
            sum_into(&mut d, &on_page);
            d
        };
        lightmap.add_page_delta(page, &delta);
    }
    applied
}

/// Adds one change's terms on a page to that page's delta: its new power's bits added, its
/// old power's taken away.
fn add_terms(delta: &mut [[i64; 3]], r: &Repower, terms: &[Term], scale: f32) {
    for t in terms {
        let cell = &mut delta[t.texel as usize];
        if let Some(c) = r.new {
            let q = kernel::quantized_term(c, t.g, t.f, scale);
            for k in 0..3 {
                cell[k] = cell[k].wrapping_add(q[k]);
            }
        }
        if let Some(c) = r.old {
            let q = kernel::quantized_term(c, t.g, t.f, scale);
            for k in 0..3 {
                cell[k] = cell[k].wrapping_sub(q[k]);
            }
        }
    }
}

/// Gathers recorded (slot, texel, g, f) of one page into per-slot terms (`out[slot]`).
pub fn gather(out: &mut [PageTerms], page: u32, recorded: impl IntoIterator<Item = (usize, Term)>) {
    for (slot, term) in recorded {
        let pages = &mut out[slot];
        match pages.last_mut() {
            Some((p, terms)) if *p == page => terms.push(term),
            _ => pages.push((page, vec![term])),
        }
    }
}

/// What a differential re-evaluation found of one light whose record is carried through
/// it: the texels it evaluated again whose object did not change (per page, ascending), and
/// the light's terms in the new epoch there and on the changed objects' texels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Revisit {
    pub texels: Vec<(u32, Vec<u32>)>,
    pub terms: PageTerms,
}

impl Revisit {
    /// Notes a texel evaluated again on a page (pages in increasing order; texels sorted by
    /// [`Revisit::finish`]).
    pub fn evaluated(&mut self, page: u32, texel: u32) {
        match self.texels.last_mut() {
            Some((p, t)) if *p == page => t.push(texel),
            _ => self.texels.push((page, vec![texel])),
        }
    }

    /// Takes in another revisit of the same light (texel sets disjoint from this one's).
    pub fn absorb(&mut self, other: Revisit) {
        fn merge<T>(into: &mut Vec<(u32, Vec<T>)>, from: Vec<(u32, Vec<T>)>) {
            for (page, items) in from {
                match into.iter_mut().find(|(p, _)| *p == page) {
                    Some((_, v)) => v.extend(items),
                    None => into.push((page, items)),
                }
            }
            into.sort_by_key(|(p, _)| *p);
        }
        merge(&mut self.texels, other.texels);
        merge(&mut self.terms, other.terms);
        self.finish();
    }

    pub fn finish(&mut self) {
        for (_, t) in &mut self.texels {
            t.sort_unstable();
        }
    }
}

/// The record of a light after a differential re-evaluation moved it to a newer epoch:
/// its `prior` terms where nothing was evaluated again (there the differential proved both
/// epochs give the same bits, so the same g and f), none on the texels of changed objects
/// (`moved(page, texel)`) or on the revisited ones, and the revisit's terms. Exactly the
/// terms an evaluation of the light in the new epoch records.
pub fn carried(
    prior: &Contribution,
    moved: impl Fn(u32, u32) -> bool,
    revisit: &Revisit,
) -> PageTerms {
    let mut pages: std::collections::BTreeMap<u32, Vec<Term>> = Default::default();
    for (page, terms) in &prior.pages {
        let again = revisit
            .texels
            .iter()
            .find(|(p, _)| p == page)
            .map_or(&[][..], |(_, t)| &t[..]);
        let kept: Vec<Term> = terms
            .iter()
            .filter(|t| !moved(*page, t.texel) && again.binary_search(&t.texel).is_err())
            .copied()
            .collect();
        if !kept.is_empty() {
            pages.insert(*page, kept);
        }
    }
    for (page, terms) in &revisit.terms {
        pages.entry(*page).or_default().extend_from_slice(terms);
    }
    pages.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_admits_what_fits_and_frees_on_drop() {
        let budget = ContributionBudget::new(4096);
        let terms = |n: usize| {
            vec![(
                0u32,
                vec![
                    Term {
                        texel: 0,
                        g: 1.0,
                        f: 1.0
                    };
                    n
                ],
            )]
        };
        let a = budget.admit(terms(100)).expect("fits");
        assert!(budget.used() > 1200);
        assert!(budget.admit(terms(400)).is_none(), "over the limit");
        drop(a);
        assert_eq!(budget.used(), 0);
        assert!(budget.admit(terms(300)).is_some());
        assert!(ContributionBudget::new(0).admit(terms(1)).is_none());
    }

    #[test]
    fn a_record_without_some_texels_keeps_the_others_terms() {
        let term = |texel, g| Term { texel, g, f: 0.5 };
        let budget = ContributionBudget::new(1 << 20);
        let record = budget
            .admit(vec![
                (0, vec![term(1, 1.0), term(4, 2.0)]),
                (2, vec![term(4, 3.0)]),
            ])
            .unwrap();
        assert_eq!(record.without(|p, _| p == 1), None, "no term on page 1");
        // Texel 4 of page 0 goes: page 2's texel 4 stays, and so does page 0's texel 1.
        assert_eq!(
            record.without(|p, t| p == 0 && t == 4),
            Some(vec![(0, vec![term(1, 1.0)]), (2, vec![term(4, 3.0)])])
        );
        // A page left without terms is left out.
        assert_eq!(
            record.without(|p, _| p == 2),
            Some(vec![(0, vec![term(1, 1.0), term(4, 2.0)])])
        );
    }

    #[test]
    fn only_plain_powers_are_recordable() {
        assert!(recordable([1.0, 0.0, 0.0, 0.0]));
        assert!(!recordable([0.0, 0.0, 0.0, 0.0]));
        assert!(!recordable([1.0, -1.0, 0.0, 0.0]));
        assert!(!recordable([f32::INFINITY, 1.0, 1.0, 0.0]));
        assert!(!recordable([f32::NAN, 1.0, 1.0, 0.0]));
    }
}
