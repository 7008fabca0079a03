//! Edits cost what they change: on the office demo (rooms with doorways off a corridor, a
//! light per room, furniture; `kiln::scene::demo::office`) a fresh bake is timed, then each
//! edit scenario is applied to the converged engine and stepped to convergence. Reported per
//! scenario: seconds to converge and to remove 90% of the RMS error (against the lightmap it
//! converges to), both as a ratio of the fresh bake's seconds, and the work counters (paths
//! traced, texel-light pairs evaluated and culled, lights in and out and how many of them only
//! rebalanced the cut, lights re-powered, terms applied from recorded contributions,
//! updates). The fresh bake records no contributions (as `kiln bake`); each scenario's
//! engine bakes recording them (its seconds and the memory are printed) before the edit. Writes
//! `target/bench/locality.csv`, `docs/plots/locality.svg` and prints a table.
//!
//! Run: `cargo bench --bench locality` (ROOMS=8 TEXELS=8 by default); under `cargo test` a
//! smoke run on two rooms at 2 texels/m that writes nothing outside target/.

use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget, UpdateReport};
use kiln::scene::{demo, Edit, Scene};
use kiln::settings::BakeSettings;
use std::time::Instant;

use kiln::lightmap::{rms_luminance_difference, Sums};

fn sums(e: &Engine) -> Sums {
    e.lightmap().sums()
}

fn settings(texels: f32, smoke: bool) -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = texels;
    if smoke {
        s.paths.paths = 4_000;
        s.clusters.budget = 64;
    }
    s
}

/// The work of a run of steps, summed.
#[derive(Default, Debug, Clone, Copy)]
struct Work {
    rays: u64,
    paths_walked: u64,
    updates: u64,
    evaluations: u64,
    culled: u64,
    differential: u64,
    lights: u64,
    rebalance_lights: u64,
    relit: u64,
    terms: u64,
}

impl Work {
    fn add(&mut self, r: &UpdateReport) {
        self.rays += r.rays;
        self.paths_walked += r.paths_walked;
        self.updates += r.updates;
        self.evaluations += r.texel_light_evaluations;
        self.culled += r.texel_light_culled;
        self.differential += r.differential_updates;
        self.lights += r.lights_added + r.lights_subtracted;
        self.rebalance_lights += r.rebalance_lights;
        self.relit += r.relit_lights;
        self.terms += r.terms_applied;
    }
}

/// Steps to convergence, recording (seconds, lightmap) after every step (the snapshots are
/// not counted in the seconds).
fn converge(engine: &mut Engine, budget: StepBudget) -> (Vec<(f64, Sums)>, Work) {
    let t = Instant::now();
    let mut measuring = std::time::Duration::ZERO;
    let mut out = vec![(0.0, sums(engine))];
    let mut work = Work::default();
    loop {
        let r = engine.step(budget).unwrap();
        work.add(&r);
        let m = Instant::now();
        let s = sums(engine);
        measuring += m.elapsed();
        out.push(((t.elapsed() - measuring).as_secs_f64(), s));
        if r.converged {
            return (out, work);
        }
    }
}

fn edit(json: &str) -> Edit {
    serde_json::from_str(json).expect("scenario edit")
}

fn object_named(scene: &Scene, name: &str) -> u32 {
    scene
        .current()
        .objects
        .iter()
        .find(|(_, o)| o.name == name)
        .map(|(id, _)| id.0)
        .expect("object in the office demo")
}

fn main() {
    let smoke = !std::env::args().any(|a| a == "--bench");
    let rooms: u32 = std::env::var("ROOMS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if smoke { 2 } else { 8 });
    let texels: f32 = std::env::var("TEXELS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if smoke { 2.0 } else { 8.0 });
    let budget = StepBudget {
        paths: 1 << 16,
        updates: 64,
    };
    let scene = demo::office(rooms);
    // The fresh bake a rebake would be: `kiln bake` records no contributions (it never
    // takes a light out).
    let mut rebake = settings(texels, smoke);
    rebake.accumulate.contribution_cache_mib = 0;
    let t = Instant::now();
    let mut base = Engine::new(scene.clone(), rebake, Backend::Cpu).unwrap();
    let (_, bake_work) = converge(&mut base, budget);
    let bake_s = t.elapsed().as_secs_f64();
    println!(
        "office, {rooms} rooms, {texels} texels/m: {} texels, fresh bake {bake_s:.2} s ({} pairs evaluated, {} culled)",
        base.tile_texels(),
        bake_work.evaluations,
        bake_work.culled
    );
    let desk = object_named(&scene, "desk_1");
    let desk_at = scene.current().objects[&kiln::scene::ObjectId(desk)]
        .transform
        .translation;
    let scenarios: Vec<(&str, Edit)> = vec![
        (
            "desk moved 0.6 m in its room",
            edit(&format!(
                r#"{{"edit":"move_object","object":{desk},"transform":{{"translation":[{},{},{}]}}}}"#,
                desk_at.x - 0.6,
                desk_at.y,
                desk_at.z
            )),
        ),
        (
            "light added in a room",
            edit(&format!(
                r#"{{"edit":"add_light","light":{{"name":"lamp","position":[{},1.2,{}],"rotation":[0,0,0,1],"aperture":{{"shape":"point"}},"profile":{{"kind":"isotropic"}},"intensity":{{"candela":40.0}},"color":[1.0,0.9,0.7]}}}}"#,
                desk_at.x + 1.5,
                desk_at.z - 1.0
            )),
        ),
        (
            "one light's intensity changed",
            edit(r#"{"edit":"modify_light","light":2,"change":{"intensity":{"candela":60.0}}}"#),
        ),
    ];
    std::fs::create_dir_all("target/bench").unwrap();
    let mut csv = String::from("scenario,seconds,rms_lux\n");
    let mut table = Vec::new();
    let mut curves = Vec::new();
    // SCENARIO=word runs only the scenarios whose name holds it (for profiling one).
    let only = std::env::var("SCENARIO").unwrap_or_default();
    for (name, e) in scenarios.into_iter().filter(|(n, _)| n.contains(&only)) {
        let mut engine = Engine::with_layout(
            scene.clone(),
            base.layout(),
            settings(texels, smoke),
            Backend::Cpu,
        )
        .unwrap();
        let t = Instant::now();
        converge(&mut engine, budget);
        let (held, limit) = engine.contribution_bytes();
        println!(
            "{name}: its bake, recording contributions: {:.2} s, {:.1} MiB recorded (budget {} MiB)",
            t.elapsed().as_secs_f64(),
            held as f64 / (1u64 << 20) as f64,
            limit >> 20
        );
        engine.apply(&e).unwrap();
        let (points, work) = converge(&mut engine, budget);
        let last = &points.last().unwrap().1;
        let curve: Vec<(f64, f64)> = points
            .iter()
            .map(|(s, m)| {
                (
                    *s,
                    rms_luminance_difference(engine.atlas(), engine.lightmap().scale, m, last),
                )
            })
            .collect();
        let initial = curve[0].1;
        let t90 = curve
            .iter()
            .find(|p| p.1 <= 0.1 * initial)
            .map_or(f64::NAN, |p| p.0);
        let done = curve.last().unwrap().0;
        for (s, e) in &curve {
            csv += &format!("{name},{s:.4},{e:.6e}\n");
        }
        println!(
            "{name}: initial RMS {initial:.4} lx, 90% gone {t90:.3} s ({:.3}x bake), converged {done:.3} s ({:.3}x bake); rays {}, paths walked {}, updates {} ({} differential), lights in/out {} ({} rebalancing), re-powered {}, pairs evaluated {}, culled {}, terms applied {}",
            t90 / bake_s,
            done / bake_s,
            work.rays,
            work.paths_walked,
            work.updates,
            work.differential,
            work.lights,
            work.rebalance_lights,
            work.relit,
            work.evaluations,
            work.culled,
            work.terms
        );
        table.push((name, initial, t90, done, work));
        curves.push((name, curve));
    }
    std::fs::write("target/bench/locality.csv", csv).unwrap();
    println!("\n| scenario | initial RMS (lx) | 90% gone (s) | ÷ bake | converged (s) | ÷ bake | rays | lights in/out (rebalancing) | re-powered | pairs evaluated | pairs culled | terms applied |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (name, initial, t90, done, w) in &table {
        println!(
            "| {name} | {initial:.4} | {t90:.3} | {:.3} | {done:.3} | {:.3} | {} | {} ({}) | {} | {} | {} | {} |",
            t90 / bake_s,
            done / bake_s,
            w.rays,
            w.lights,
            w.rebalance_lights,
            w.relit,
            w.evaluations,
            w.culled,
            w.terms
        );
    }
    println!("fresh bake: {bake_s:.2} s");
    plot(&curves, bake_s, !smoke);
}

fn plot(curves: &[(&str, Vec<(f64, f64)>)], bake_s: f64, to_docs: bool) {
    use plotters::prelude::*;
    let path = "target/bench/locality.svg";
    {
        let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
        root.fill(&WHITE).unwrap();
        let max = curves
            .iter()
            .flat_map(|c| c.1.iter().map(|p| p.1))
            .fold(1e-9, f64::max);
        let t_max = curves
            .iter()
            .flat_map(|c| c.1.iter().map(|p| p.0 / bake_s))
            .fold(1e-3, f64::max);
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "office: RMS error after an edit (lx, log) against time ÷ fresh bake",
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_max, (max * 1e-4..max * 1.5).log_scale())
            .unwrap();
        chart
            .configure_mesh()
            .x_desc("seconds ÷ fresh bake seconds")
            .draw()
            .unwrap();
        for (k, (name, c)) in curves.iter().enumerate() {
            let colour = Palette99::pick(k).to_rgba();
            chart
                .draw_series(LineSeries::new(
                    c.iter().map(|p| (p.0 / bake_s, p.1.max(max * 1e-4))),
                    colour,
                ))
                .unwrap()
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .unwrap();
        root.present().unwrap();
    }
    if to_docs {
        std::fs::create_dir_all("docs/plots").unwrap();
        std::fs::copy(path, "docs/plots/locality.svg").unwrap();
    }
}
