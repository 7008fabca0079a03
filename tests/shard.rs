//! Texel shards (issue 20): engines that each accumulate only their share of the tiles end,
//! put together, bit for bit where one engine ends — after the bake, after moves, a power
//! change and an added object that grows the atlas — each leaving the others' texels zero,
//! and between them they evaluate exactly the texel-light pairs one engine evaluates, each
//! about its share.

use kiln::accumulate::Backend;
use kiln::atlas::shard::Shard;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::{demo, Edit, Intensity, LightChange, LightId, ObjectId, Ref, Transform};
use kiln::settings::BakeSettings;

const SHARDS: u32 = 3;

fn settings() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = 24.0;
    s.paths.paths = 2_000;
    s.clusters.budget = 48;
    s.accumulate.shadow_samples = 1;
    s
}

fn converge(e: &mut Engine) {
    e.run_to_convergence(StepBudget::default(), 10_000).unwrap();
}

/// Every texel's fixed-point sums, taken from the shard that owns its tile.
fn assembled(shards: &[Engine]) -> Vec<Vec<[i64; 3]>> {
    let atlas = shards[0].atlas();
    (0..atlas.pages.len())
        .map(|p| {
            let width = atlas.pages[p].width;
            (0..shards[0].lightmap().pages[p].sums.len())
                .map(|i| {
                    let owner = shards
                        .iter()
                        .find(|e| e.shard().unwrap().owns_texel(p as u32, i as u32, width))
                        .unwrap();
                    owner.lightmap().pages[p].sums[i]
                })
                .collect()
        })
        .collect()
}

fn sums(e: &Engine) -> Vec<Vec<[i64; 3]>> {
    e.lightmap().pages.iter().map(|p| p.sums.clone()).collect()
}

/// Each shard's texels outside its tiles are zero.
fn only_own(e: &Engine) {
    let shard = e.shard().unwrap();
    for (p, page) in e.lightmap().pages.iter().enumerate() {
        let width = e.atlas().pages[p].width;
        for (i, s) in page.sums.iter().enumerate() {
            if !shard.owns_texel(p as u32, i as u32, width) {
                assert_eq!(*s, [0; 3], "shard {shard:?} wrote page {p} texel {i}");
            }
        }
    }
}

#[test]
fn shards_put_together_are_one_engine_bit_for_bit() {
    let mut one = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    let tiles: u32 = one
        .atlas()
        .pages
        .iter()
        .map(|p| p.width.div_ceil(64) * p.height.div_ceil(64))
        .sum();
    assert!(tiles >= 2 * SHARDS, "{tiles} tiles: too few to share");
    let mut shards: Vec<Engine> = (0..SHARDS)
        .map(|i| {
            let mut e = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
            e.restrict_to(Shard::new(i, SHARDS).unwrap()).unwrap();
            e
        })
        .collect();
    converge(&mut one);
    shards.iter_mut().for_each(converge);
    assert_eq!(assembled(&shards), sums(&one), "after the bake");
    shards.iter().for_each(only_own);
    // A shard that has baked cannot become another.
    assert!(shards[0]
        .restrict_to(Shard::new(1, SHARDS).unwrap())
        .is_err());

    let edits = [
        Edit::MoveObject {
            object: Ref::Id(ObjectId(6)),
            transform: Transform {
                translation: [0.1, 0.3, 0.5],
                rotation: [0.0, 0.2, 0.0, 0.98],
                scale: [1.0; 3],
            },
        },
        Edit::ModifyLight {
            light: Ref::Id(LightId(0)),
            change: LightChange {
                intensity: Some(Intensity::Lumens(1800.0)),
                ..Default::default()
            },
        },
        // A plate wider than any gap on the page: the atlas gains a page, shared alike.
        serde_json::from_value(serde_json::json!({"edit": "add_object", "name": "plate",
            "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [0.0, 0.02, 0.0], "scale": [2.8, 0.05, 2.8]}}))
        .unwrap(),
    ];
    for edit in &edits {
        one.apply(edit).unwrap();
        converge(&mut one);
        for e in &mut shards {
            e.apply(edit).unwrap();
            converge(e);
        }
        assert_eq!(assembled(&shards), sums(&one), "after {edit:?}");
        shards.iter().for_each(only_own);
    }
    assert!(
        one.atlas().pages.len() > 1,
        "the plate got a page of its own"
    );

    // The work is shared: each shard evaluated texel-light pairs for its tiles only.
    let total = |e: &Engine| e.evaluations_by_object().iter().sum::<u64>();
    let all = total(&one);
    let parts: Vec<u64> = shards.iter().map(total).collect();
    let sum: u64 = parts.iter().sum();
    println!("texel-light pairs: one engine {all}, shards {parts:?} (sum {sum})");
    for &p in &parts {
        assert!(p > 0 && p < all * 6 / 10, "a shard's {p} of {all}");
    }
    // Paths, clusters and the updates a bake needs do not depend on texels (only which
    // step an update lands in may), so the shards split one engine's evaluations exactly:
    // none is done twice, none left out.
    assert_eq!(sum, all, "shards together, one engine");
}

/// Issue 20, snapshots: a shard taken over from its snapshot (an engine that tracked the
/// bake without a texel up to the snapshot's record, then took the sums over) goes on bit
/// for bit as the engine that baked it — through a power change (which the baking engine
/// does from recorded terms, the resumed one by evaluating), another move and an object
/// that grows the atlas — having evaluated nothing to get there.
#[test]
fn a_shard_resumed_from_its_snapshot_goes_on_as_the_one_that_baked_it() {
    use kiln::sharding::snapshot::Snapshot;
    let shard = Shard::new(1, SHARDS).unwrap();
    let total = |e: &Engine| e.evaluations_by_object().iter().sum::<u64>();
    let moved = |x: f32| Edit::MoveObject {
        object: Ref::Id(ObjectId(6)),
        transform: Transform {
            translation: [x, 0.3, 0.5],
            rotation: [0.0, 0.2, 0.0, 0.98],
            scale: [1.0; 3],
        },
    };
    let mut baked = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    baked.restrict_to(shard).unwrap();
    converge(&mut baked);
    baked.apply(&moved(0.1)).unwrap();
    converge(&mut baked);
    let taken = Snapshot::decode(&Snapshot::of(&baked, 1, 0x1234).encode()).unwrap();
    assert_eq!(taken.header.records, 1);
    assert_eq!(taken.header.record_crc, 0x1234);

    let mut resumed = Engine::new(demo::cornell(), settings(), Backend::Cpu).unwrap();
    resumed.restrict_to(Shard::NOTHING).unwrap();
    resumed.apply(&moved(0.1)).unwrap();
    // Not converged yet: refused, and nothing changes.
    assert!(resumed.resume_shard(shard, &taken.tiles).is_err());
    converge(&mut resumed);
    assert_eq!(total(&resumed), 0, "tracking evaluates no texel");
    taken.fits(&resumed).unwrap();
    // Tiles that are not the shard's whole set are refused.
    let short = &taken.tiles[..taken.tiles.len() - 1];
    assert!(resumed.resume_shard(shard, short).is_err());
    assert!(resumed
        .resume_shard(Shard::new(2, SHARDS).unwrap(), &taken.tiles)
        .is_err());
    resumed.resume_shard(shard, &taken.tiles).unwrap();
    assert_eq!(resumed.shard(), Some(shard));
    assert_eq!(sums(&resumed), sums(&baked), "at the snapshot");

    let later = [
        Edit::ModifyLight {
            light: Ref::Id(LightId(0)),
            change: LightChange {
                intensity: Some(Intensity::Lumens(1800.0)),
                ..Default::default()
            },
        },
        moved(-0.2),
        serde_json::from_value(serde_json::json!({"edit": "add_object", "name": "plate",
            "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [0.0, 0.02, 0.0], "scale": [2.8, 0.05, 2.8]}}))
        .unwrap(),
    ];
    let before = total(&baked);
    for edit in &later {
        for e in [&mut baked, &mut resumed] {
            e.apply(edit).unwrap();
            converge(e);
        }
        assert_eq!(sums(&resumed), sums(&baked), "after {edit:?}");
        only_own(&resumed);
    }
    println!(
        "shard {shard:?}: {before} pairs to the snapshot; after it, baked {} and resumed {}",
        total(&baked) - before,
        total(&resumed)
    );
    assert!(total(&resumed) > 0, "the later edits were evaluated");
}
