//! Charts for objects added after the atlas was built, and freeing a removed object's
//! charts (issue 16): the atlas changes while the bake runs, without moving a texel that
//! is already laid out.
//!
//! - An added object's charts (made as at the build) go into free space on the existing
//!   pages: first fit, top row first, then leftmost, on the first page with room. Pages keep
//!   their size, so no texel index and no tile of the lightmap moves.
//! - Charts that fit nowhere are packed onto new pages, cropped to what they hold, as the
//!   build crops its pages.
//! - Freeing clears the object's texels and gives its rectangles back.
//!
//! Both are deterministic functions of the atlas and the scene state: replaying the same
//! edits on the same origin lays the atlas out again texel for texel (`kiln bake
//! --journal` relies on it).

use super::*;

/// What placing or freeing changed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AtlasChange {
    /// Pages whose texels changed (existing or new), increasing.
    pub pages: Vec<u32>,
    /// How many pages were added at the end.
    pub new_pages: u32,
}

impl AtlasChange {
    pub fn is_empty(&self) -> bool {
        self.pages.is_empty()
    }
}

/// Per page, which texels the placed charts' rectangles (padding included) cover.
fn occupancy(atlas: &Atlas, page: u32) -> Vec<bool> {
    let p = &atlas.pages[page as usize];
    let mut used = vec![false; (p.width * p.height) as usize];
    for c in atlas.charts.iter().filter(|c| c.page == page) {
        mark(&mut used, p.width, c.origin, c.size);
    }
    used
}

fn mark(used: &mut [bool], width: u32, origin: [u32; 2], size: [u32; 2]) {
    for y in origin[1]..origin[1] + size[1] {
        let row = (y * width) as usize;
        used[row + origin[0] as usize..row + (origin[0] + size[0]) as usize].fill(true);
    }
}

/// The first free rectangle of `size` (top row first, then leftmost), by a summed-area
/// table of the occupancy: O(page texels) per search.
fn first_fit(used: &[bool], width: u32, height: u32, size: [u32; 2]) -> Option<[u32; 2]> {
    let [w, h] = size;
    if w > width || h > height {
        return None;
    }
    let (sw, sh) = (width as usize + 1, height as usize + 1);
    let mut sat = vec![0u32; sw * sh];
    for y in 0..height as usize {
        let mut row = 0u32;
        for x in 0..width as usize {
            row += used[y * width as usize + x] as u32;
            sat[(y + 1) * sw + x + 1] = sat[y * sw + x + 1] + row;
        }
    }
    let area = |x: usize, y: usize| {
        let (x1, y1) = (x + w as usize, y + h as usize);
        sat[y1 * sw + x1] + sat[y * sw + x] - sat[y * sw + x1] - sat[y1 * sw + x]
    };
    for y in 0..=(height - h) as usize {
        for x in 0..=(width - w) as usize {
            if area(x, y) == 0 {
                return Some([x as u32, y as u32]);
            }
        }
    }
    None
}

/// Where an object's charts will go: [`Atlas::plan_object`], then [`Atlas::commit`].
pub struct Placement {
    id: ObjectId,
    charts: Vec<chart::Chart>,
    /// Page and top-left texel per chart.
    spots: Vec<(u32, [u32; 2])>,
    /// Sizes of the pages to add.
    extents: Vec<[u32; 2]>,
    seam_edges: u64,
    downscaled: u32,
}

impl Atlas {
    /// Whether the object has charts in the atlas.
    pub fn holds(&self, id: ObjectId) -> bool {
        self.corner_uvs.contains_key(&id)
    }

    /// Lays out the charts of object `id` of `state` (a lightmapped object absent from the
    /// atlas; anything else changes nothing), in free space or on new pages; `bvh` (of
    /// `state`) runs the validity test on its texels. Fails, changing nothing, when the
    /// atlas would pass `max_texels`.
    pub fn place_object(
        &mut self,
        id: ObjectId,
        state: &SceneState,
        bvh: Option<&SceneBvh>,
    ) -> Result<AtlasChange, AtlasError> {
        let plan = self.plan_object(id, state)?;
        Ok(self.commit(plan, state, bvh))
    }

    /// Where [`Atlas::place_object`] would put the object's charts, changing nothing: lets
    /// an edit be refused before anything else has taken it.
    pub fn plan_object(&self, id: ObjectId, state: &SceneState) -> Result<Placement, AtlasError> {
        let empty = Placement {
            id,
            charts: Vec::new(),
            spots: Vec::new(),
            extents: Vec::new(),
            seam_edges: 0,
            downscaled: 0,
        };
        let Some(object) = state.objects.get(&id) else {
            return Ok(empty);
        };
        let Some(mesh) = state.meshes.get(&object.mesh) else {
            return Ok(empty);
        };
        if !object.receives_lightmap || self.holds(id) {
            return Ok(empty);
        }
        let made = chart::charts_for_object(id, object, mesh, &self.settings);
        // Tallest first, as the packer takes them.
        let mut order: Vec<usize> = (0..made.charts.len()).collect();
        order.sort_by_key(|&i| (std::cmp::Reverse(made.charts[i].size[1]), i));
        let mut occupied: Vec<Option<Vec<bool>>> = vec![None; self.pages.len()];
        let mut spots: Vec<Option<(u32, [u32; 2])>> = vec![None; made.charts.len()];
        for &i in &order {
            let size = made.charts[i].size;
            for (page, p) in self.pages.iter().enumerate() {
                let used = occupied[page].get_or_insert_with(|| occupancy(self, page as u32));
                if let Some(origin) = first_fit(used, p.width, p.height, size) {
                    mark(used, p.width, origin, size);
                    spots[i] = Some((page as u32, origin));
                    break;
                }
            }
        }
        // What found no room goes onto new pages.
        let homeless: Vec<usize> = order
            .iter()
            .copied()
            .filter(|&i| spots[i].is_none())
            .collect();
        let sizes: Vec<[u32; 2]> = homeless.iter().map(|&i| made.charts[i].size).collect();
        let first_new = self.pages.len() as u32;
        let mut extents: Vec<[u32; 2]> = Vec::new();
        if !sizes.is_empty() {
            for (&i, p) in homeless
                .iter()
                .zip(pack_compact(&sizes, self.settings.page_size)?)
            {
                let k = p.page as usize;
                if extents.len() <= k {
                    extents.resize(k + 1, [1, 1]);
                }
                let size = made.charts[i].size;
                extents[k][0] = extents[k][0].max(p.origin[0] + size[0]);
                extents[k][1] = extents[k][1].max(p.origin[1] + size[1]);
                spots[i] = Some((first_new + p.page, p.origin));
            }
        }
        let now: u64 = self
            .pages
            .iter()
            .map(|p| p.width as u64 * p.height as u64)
            .sum();
        let needed = now
            + extents
                .iter()
                .map(|e| e[0] as u64 * e[1] as u64)
                .sum::<u64>();
        if needed > self.settings.max_texels {
            return Err(AtlasError::TooManyTexels {
                needed,
                pages: self.pages.len() + extents.len(),
                max: self.settings.max_texels,
                texels_per_metre: self.settings.texels_per_metre,
            });
        }
        Ok(Placement {
            id,
            spots: spots
                .into_iter()
                .map(|s| s.expect("every chart placed"))
                .collect(),
            charts: made.charts,
            extents,
            seam_edges: made.seam_edges,
            downscaled: made.downscaled,
        })
    }

    /// Lays out a planned placement ([`Atlas::plan_object`], on this atlas as it is).
    pub fn commit(
        &mut self,
        plan: Placement,
        state: &SceneState,
        bvh: Option<&SceneBvh>,
    ) -> AtlasChange {
        if plan.charts.is_empty() {
            return AtlasChange::default();
        }
        let id = plan.id;
        let mesh = &state.meshes[&state.objects[&id].mesh];
        for [width, height] in &plan.extents {
            let n = (width * height) as usize;
            self.pages.push(AtlasPage {
                width: *width,
                height: *height,
                texels: vec![None; n],
                chart_of: vec![u32::MAX; n],
                blocks: Vec::new(),
            });
        }
        let mut uvs = vec![[Vec2::ZERO; 3]; mesh.triangles.len()];
        let mut touched = std::collections::BTreeMap::<u32, Vec<u32>>::new();
        for (c, &(page, origin)) in plan.charts.iter().zip(&plan.spots) {
            let offset = Vec2::new(origin[0] as f32, origin[1] as f32);
            let index = self.next_chart;
            self.next_chart += 1;
            raster::rasterize_chart(&mut self.pages[page as usize], index, c, offset, id, mesh);
            for (k, &t) in c.triangles.iter().enumerate() {
                uvs[t as usize] = c.corners[k].map(|q| q + offset);
            }
            self.charts.push(PlacedChart {
                object: id,
                triangles: c.triangles.clone(),
                page,
                origin,
                size: c.size,
                from_asset_uvs: c.from_asset_uvs,
            });
            touched.entry(page).or_default().push(index);
        }
        self.corner_uvs.insert(id, uvs);
        if let Some(bvh) = bvh.filter(|_| self.settings.validity_rays > 0) {
            let normals = NormalMatrices::of(state);
            for (&page, charts) in &touched {
                mark_invalid(
                    &mut self.pages[page as usize],
                    state,
                    bvh,
                    &self.settings,
                    &normals,
                    |chart| charts.contains(&chart),
                );
            }
        }
        for &page in touched.keys() {
            let p = &mut self.pages[page as usize];
            p.blocks = p.cut_blocks();
        }
        self.stats.seam_edges += plan.seam_edges;
        self.stats.downscaled_charts += plan.downscaled;
        self.stats.lightmapped_objects += 1;
        self.count_stats();
        AtlasChange {
            pages: touched.into_keys().collect(),
            new_pages: plan.extents.len() as u32,
        }
    }

    /// Clears object `id`'s texels and gives its charts' rectangles back. Pages stay (empty
    /// ones too), so page numbers do not change.
    pub fn free_object(&mut self, id: ObjectId) -> AtlasChange {
        if self.corner_uvs.remove(&id).is_none() {
            return AtlasChange::default();
        }
        let mut touched = std::collections::BTreeSet::new();
        for c in self.charts.iter().filter(|c| c.object == id) {
            let p = &mut self.pages[c.page as usize];
            for y in c.origin[1]..c.origin[1] + c.size[1] {
                for x in c.origin[0]..c.origin[0] + c.size[0] {
                    let i = (y * p.width + x) as usize;
                    if p.texels[i].is_some_and(|t| t.object == id) {
                        p.texels[i] = None;
                        p.chart_of[i] = u32::MAX;
                    }
                }
            }
            touched.insert(c.page);
        }
        self.charts.retain(|c| c.object != id);
        for &page in &touched {
            let p = &mut self.pages[page as usize];
            p.blocks = p.cut_blocks();
        }
        self.stats.lightmapped_objects = self.stats.lightmapped_objects.saturating_sub(1);
        self.count_stats();
        AtlasChange {
            pages: touched.into_iter().collect(),
            new_pages: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{demo, Edit, Transform};

    fn add(mesh: crate::scene::MeshId, translation: [f32; 3], scale: f32) -> Edit {
        Edit::AddObject {
            name: "added".into(),
            mesh: mesh.into(),
            transform: Transform {
                translation,
                rotation: [0.0, 0.0, 0.0, 1.0],
                scale: [scale; 3],
            },
            materials: vec![crate::scene::MaterialId(0).into()],
            receives_lightmap: true,
        }
    }

    fn settings() -> AtlasSettings {
        AtlasSettings {
            texels_per_metre: 10.0,
            page_size: 256,
            validity_rays: 0,
            ..Default::default()
        }
    }

    /// Every chart rectangle on a page is apart from every other (padding included).
    fn assert_disjoint(atlas: &Atlas) {
        for (i, a) in atlas.charts.iter().enumerate() {
            for b in &atlas.charts[i + 1..] {
                let apart = a.page != b.page
                    || a.origin[0] + a.size[0] <= b.origin[0]
                    || b.origin[0] + b.size[0] <= a.origin[0]
                    || a.origin[1] + a.size[1] <= b.origin[1]
                    || b.origin[1] + b.size[1] <= a.origin[1];
                assert!(apart, "charts overlap: {a:?} and {b:?}");
            }
        }
    }

    #[test]
    fn first_fit_finds_the_top_left_hole() {
        // A 4 × 3 page with its left 2 columns taken.
        let mut used = vec![false; 12];
        mark(&mut used, 4, [0, 0], [2, 3]);
        assert_eq!(first_fit(&used, 4, 3, [2, 2]), Some([2, 0]));
        assert_eq!(first_fit(&used, 4, 3, [3, 1]), None);
        mark(&mut used, 4, [2, 0], [2, 1]);
        assert_eq!(first_fit(&used, 4, 3, [2, 2]), Some([2, 1]));
    }

    /// An added object's charts go where nothing was, texels already laid out stay as they
    /// were, and freeing it gives the same atlas back texel for texel.
    #[test]
    fn placing_keeps_every_texel_and_freeing_restores_the_atlas() {
        let mut scene = demo::cornell();
        let before = Atlas::build(scene.current(), &settings(), None).unwrap();
        let mesh = scene.current().objects.values().next().unwrap().mesh;
        let state = scene.apply(&add(mesh, [0.2, 0.3, 0.1], 1.0)).unwrap();
        let id = *state.objects.keys().last().unwrap();
        let mut atlas = before.clone();
        let change = atlas.place_object(id, &state, None).unwrap();
        assert!(!change.is_empty());
        assert!(atlas.holds(id));
        assert_disjoint(&atlas);
        let mut added = 0;
        for (p, page) in atlas.pages.iter().enumerate() {
            for (i, t) in page.texels.iter().enumerate() {
                match before.pages.get(p).map(|q| &q.texels[i]) {
                    Some(Some(old)) => assert_eq!(t.as_ref(), Some(old), "texel {p}/{i} moved"),
                    _ => added += t.is_some_and(|t| t.object == id) as u32,
                }
            }
        }
        assert!(added > 0, "the added object got no texels");
        assert_eq!(
            atlas
                .pages
                .iter()
                .flat_map(|p| p.texels.iter().flatten())
                .filter(|t| t.object == id)
                .count() as u32,
            added
        );
        assert!(atlas
            .pages
            .iter()
            .flat_map(|p| &p.blocks)
            .any(|b| b.object == id));
        // Placing again does nothing.
        assert!(atlas.place_object(id, &state, None).unwrap().is_empty());
        let freed = atlas.free_object(id);
        assert_eq!(freed.pages, change.pages);
        assert!(!atlas.holds(id));
        for (p, page) in before.pages.iter().enumerate() {
            assert_eq!(page.texels, atlas.pages[p].texels);
            assert_eq!(page.chart_of, atlas.pages[p].chart_of);
        }
        assert_eq!(atlas.stats.used_texels, before.stats.used_texels);
        // The freed space is used again.
        let again = atlas.place_object(id, &state, None).unwrap();
        assert_eq!(again.new_pages, 0);
        assert_disjoint(&atlas);
    }

    /// A chart that fits on no page gets a new one, and the texel limit refuses a placement
    /// without changing the atlas.
    #[test]
    fn new_pages_and_the_texel_limit() {
        let mut scene = demo::cornell();
        let before = Atlas::build(scene.current(), &settings(), None).unwrap();
        let mesh = scene.current().objects.values().next().unwrap().mesh;
        let state = scene.apply(&add(mesh, [0.0; 3], 1.5)).unwrap();
        let id = *state.objects.keys().last().unwrap();
        // The box scaled 1.5× fits in no gap of the cornell's page.
        let mut atlas = before.clone();
        let pages = atlas.pages.len();
        let change = atlas.place_object(id, &state, None).unwrap();
        assert!(change.new_pages >= 1);
        assert_eq!(atlas.pages.len(), pages + change.new_pages as usize);
        assert!(change.pages.iter().all(|&p| p as usize >= pages));
        // With no texels to spare, the same placement is refused and changes nothing.
        let mut full = before.clone();
        for p in 0..full.pages.len() as u32 {
            let (w, h) = (full.pages[p as usize].width, full.pages[p as usize].height);
            full.charts.push(PlacedChart {
                object: ObjectId(u32::MAX),
                triangles: vec![],
                page: p,
                origin: [0, 0],
                size: [w, h],
                from_asset_uvs: false,
            });
        }
        full.settings.max_texels = full.pages.iter().map(|p| (p.width * p.height) as u64).sum();
        let err = full.place_object(id, &state, None).unwrap_err();
        assert!(matches!(err, AtlasError::TooManyTexels { .. }), "{err}");
        assert_eq!(full.pages.len(), before.pages.len());
        assert!(!full.holds(id));
    }
}
