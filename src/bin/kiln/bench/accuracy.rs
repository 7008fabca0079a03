//! `kiln bench accuracy`: what accuracy costs in time. For a scene, the independent
//! reference ([`kiln::reference`]) gives the irradiance at a grid of probe points on
//! lightmapped surfaces; the pipeline is baked with one setting varied at a time from the
//! defaults (paths, bounces, cluster budget N, K, shadow samples S, texel density), and each
//! bake's error against the reference (relative RMS and max over the probes, from the baked
//! lights and from the lightmap texels) is recorded with the seconds the bake took. Output:
//! a CSV, an SVG of error against seconds with one curve per setting and the Pareto front,
//! the defaults marked.

use glam::Vec3;
use kiln::accumulate::Backend;
use kiln::bake::Bake;
use kiln::paths::Bounces;
use kiln::reference::{Part, Reference};
use kiln::scene::{Scene, LUMINANCE_WEIGHTS};
use kiln::settings::BakeSettings;
use kiln::trace::SceneBvh;
use std::path::Path;

/// One bake of the sweep.
#[derive(Clone, Debug)]
pub struct Row {
    pub scene: String,
    /// The setting varied (`default` for the baseline).
    pub setting: String,
    pub value: String,
    pub seconds: f64,
    /// Relative RMS and max error over the probes, from the baked lights.
    pub lights_rms: f64,
    pub lights_max: f64,
    /// The same from the lightmap texels (bilinear, resolution error included).
    pub lightmap_rms: f64,
    pub lightmap_max: f64,
    pub is_default: bool,
}

/// Probe points: up to `count` valid lightmap texels spread over the atlas (world position
/// and normal).
pub fn probe_grid(scene: &Scene, settings: &BakeSettings, count: usize) -> Vec<(Vec3, Vec3)> {
    probe_texels(scene, settings, count)
        .into_iter()
        .map(|t| (t.position, t.normal))
        .collect()
}

/// A probe on a lightmap texel: where it is in the atlas and in the world.
#[derive(Clone, Copy, Debug)]
pub struct ProbeTexel {
    pub page: usize,
    pub x: u32,
    pub y: u32,
    /// Lifted off the surface by a hair so the probe is in front of it.
    pub position: Vec3,
    pub normal: Vec3,
}

/// Up to `count` valid lightmap texels (centres inside their triangle) spread evenly over
/// the atlas of `scene` at `settings`.
pub fn probe_texels(scene: &Scene, settings: &BakeSettings, count: usize) -> Vec<ProbeTexel> {
    let state = scene.current();
    let bvh = SceneBvh::build(state, None);
    let Ok(atlas) = kiln::atlas::Atlas::build(state, &settings.atlas, Some(&bvh)) else {
        return Vec::new();
    };
    let texels: Vec<_> = atlas
        .pages
        .iter()
        .enumerate()
        .flat_map(|(page, p)| {
            p.texels.iter().enumerate().filter_map(move |(i, t)| {
                let t = t.as_ref()?;
                (t.centre_covered && !t.invalid).then_some((
                    page,
                    i as u32 % p.width,
                    i as u32 / p.width,
                    t,
                ))
            })
        })
        .collect();
    let step = (texels.len() / count.max(1)).max(1);
    texels
        .iter()
        .step_by(step)
        .take(count)
        .filter_map(|&(page, x, y, t)| {
            let o = state.objects.get(&t.object)?;
            let p = o.transform.transform_point3(t.position);
            let n = Vec3::from(
                o.transform
                    .matrix3
                    .inverse()
                    .transpose()
                    .mul_vec3a(t.normal.into())
                    .normalize_or_zero(),
            );
            Some(ProbeTexel {
                page,
                x,
                y,
                position: p + n * 1e-4,
                normal: n,
            })
        })
        .collect()
}

/// One lightmap's error at the probe texels against the reference (luminance): relative RMS
/// and max with the lightmap's values times `scale`, and the least-squares scale that fits
/// it best with the relative RMS left after it (what remains once a unit conversion or a
/// global bias is taken out: noise and local errors).
#[derive(Clone, Debug, serde::Serialize)]
pub struct LightmapError {
    pub name: String,
    pub scale: f64,
    pub rms: f64,
    pub max: f64,
    pub fitted_scale: f64,
    pub fitted_rms: f64,
}

/// A lightmap image to compare (page 0 of the atlas): its name, width, height, RGB values
/// row by row from the top, and the factor that turns them into lux.
pub struct LightmapImage {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub values: Vec<[f32; 3]>,
    pub scale: f64,
}

/// Compares lightmap images with the reference at the probe texels.
pub fn compare_lightmaps(
    probes: &[ProbeTexel],
    want: &[f64],
    maps: &[LightmapImage],
) -> Vec<LightmapError> {
    maps.iter()
        .map(|m| {
            let (name, w, h, values, scale) = (&m.name, &m.width, &m.height, &m.values, &m.scale);
            let got: Vec<Option<Vec3>> = probes
                .iter()
                .map(|t| {
                    let (x, y) = (t.x as usize, t.y as usize);
                    (t.page == 0 && x < *w && y < *h).then(|| {
                        let v = values[y * w + x];
                        Vec3::new(v[0], v[1], v[2]) * *scale as f32
                    })
                })
                .collect();
            let (rms, max) = errors(&got, want);
            let (mut gw, mut gg) = (0.0f64, 0.0f64);
            for (g, w) in got.iter().zip(want) {
                if let Some(g) = g {
                    let g = luminance(*g);
                    gw += g * w;
                    gg += g * g;
                }
            }
            let fit = if gg > 0.0 { gw / gg } else { 0.0 };
            let fitted: Vec<Option<Vec3>> = got.iter().map(|g| g.map(|g| g * fit as f32)).collect();
            LightmapError {
                name: name.clone(),
                scale: *scale,
                rms,
                max,
                fitted_scale: fit * scale,
                fitted_rms: errors(&fitted, want).0,
            }
        })
        .collect()
}

/// The reference's total irradiance (luminance) at each probe.
pub fn reference_at(scene: &Scene, probes: &[ProbeTexel], samples: u32) -> Vec<f64> {
    let points: Vec<(Vec3, Vec3)> = probes.iter().map(|t| (t.position, t.normal)).collect();
    reference_at_points(scene, &points, samples)
}

/// The reference's total irradiance (luminance) at each (position, normal), probe `i`
/// seeded with 1000 + i.
fn reference_at_points(scene: &Scene, points: &[(Vec3, Vec3)], samples: u32) -> Vec<f64> {
    use rayon::prelude::*;
    let state = scene.current().clone();
    let bvh = SceneBvh::build(&state, None);
    let reference = Reference::new(&state, &bvh);
    points
        .par_iter()
        .enumerate()
        .map(|(i, &(p, n))| {
            luminance(
                reference
                    .irradiance(p, n, Part::Total, samples, 1000 + i as u64)
                    .mean,
            )
        })
        .collect()
}

fn luminance(v: Vec3) -> f64 {
    v.dot(LUMINANCE_WEIGHTS) as f64
}

/// Relative RMS and max of `got` against `want` (luminance), over probes the reference lights.
fn errors(got: &[Option<Vec3>], want: &[f64]) -> (f64, f64) {
    let mean_want = want.iter().sum::<f64>() / want.len().max(1) as f64;
    let (mut sq, mut max, mut n) = (0.0, 0.0f64, 0);
    for (g, w) in got.iter().zip(want) {
        let Some(g) = g else { continue };
        let d = luminance(*g) - w;
        sq += d * d;
        // Max relative to the larger of the value and a tenth of the mean (dark probes).
        max = max.max(d.abs() / w.max(0.1 * mean_want));
        n += 1;
    }
    ((sq / n.max(1) as f64).sqrt() / mean_want.max(1e-30), max)
}

/// The settings the sweep varies, one at a time from the defaults.
pub fn sweep(base: &BakeSettings, quick: bool) -> Vec<(String, String, BakeSettings)> {
    let mut out = vec![("default".to_string(), "default".to_string(), base.clone())];
    let mut vary = |name: &str, value: String, f: &dyn Fn(&mut BakeSettings)| {
        let mut s = base.clone();
        f(&mut s);
        out.push((name.to_string(), value, s));
    };
    let paths: &[u32] = if quick {
        &[5_000, 20_000]
    } else {
        &[5_000, 20_000, 50_000, 400_000]
    };
    for &p in paths {
        vary("paths", p.to_string(), &|s| s.paths.paths = p);
    }
    let budgets: &[usize] = if quick {
        &[128, 4096]
    } else {
        &[128, 256, 512, 4096, 16384]
    };
    for &n in budgets {
        vary("budget", n.to_string(), &|s| s.clusters.budget = n);
    }
    for k in [1usize, 2, 8] {
        vary("k", k.to_string(), &|s| {
            s.clusters.similarity.max_lights = k
        });
    }
    // S buys square grids (1, 2 × 2 from 4, 4 × 4 from 16, 8 × 8 from 64, 16 × 16 from 256).
    let shadow: &[u32] = if quick { &[4, 64] } else { &[1, 4, 64, 256] };
    for &v in shadow {
        vary("shadow_samples", v.to_string(), &|s| {
            s.accumulate.shadow_samples = v
        });
    }
    for b in [0u32, 1, 2] {
        vary("bounces", b.to_string(), &|s| {
            s.paths.bounces = Bounces::Fixed(b)
        });
    }
    let density = base.atlas.texels_per_metre;
    for f in [0.5f32, 2.0] {
        vary("texel_density", (density * f).to_string(), &|s| {
            s.atlas.texels_per_metre = density * f
        });
    }
    out
}

/// How one scene's sweep runs.
#[derive(Clone, Copy, Debug)]
pub struct SweepOptions {
    /// Probe points per scene.
    pub probes: usize,
    /// Reference samples per probe.
    pub reference_samples: u32,
    /// The shorter sweep.
    pub quick: bool,
    /// The default settings only.
    pub defaults_only: bool,
    /// Each setting's values are swept in order of growing cost; once one of its bakes
    /// takes longer than this, its remaining values are skipped (and reported).
    pub max_bake_seconds: Option<f64>,
}

/// One scene's sweep: its bakes, and the (setting, value) pairs skipped for time.
#[derive(Clone, Debug, Default)]
pub struct SceneSweep {
    pub rows: Vec<Row>,
    pub skipped: Vec<(String, String)>,
}

/// The probe points of a scene's sweep with their true irradiance (luminance), where the
/// truth is known exactly (the exact penumbra); else the reference is run on a probe grid.
pub type Truth = Option<(Vec<(Vec3, Vec3)>, Vec<f64>)>;

/// Runs the sweep on one scene.
pub fn run_scene(
    name: &str,
    scene: &Scene,
    truth: Truth,
    base: &BakeSettings,
    options: &SweepOptions,
    mut log: impl FnMut(&Row),
) -> Result<SceneSweep, String> {
    let SweepOptions {
        probes,
        reference_samples,
        quick,
        defaults_only,
        max_bake_seconds,
    } = *options;
    let (points, want) = match truth {
        Some(t) => t,
        None => {
            let points = probe_grid(scene, base, probes);
            if points.is_empty() {
                return Err(format!("{name}: no lightmapped texels to probe"));
            }
            let want = reference_at_points(scene, &points, reference_samples);
            (points, want)
        }
    };
    let mut out = SceneSweep::default();
    let mut too_slow: Vec<String> = Vec::new();
    let mut settings = sweep(base, quick);
    if defaults_only {
        settings.truncate(1);
    }
    for (setting, value, mut s) in settings {
        // The probe of the baked lights reads at the bake's own S, so that the sweep of S
        // measures S.
        s.probes.tolerance = 1.0;
        if too_slow.contains(&setting) {
            out.skipped.push((setting, value));
            continue;
        }
        let t = std::time::Instant::now();
        let bake = Bake::run(scene.clone(), s.clone(), Backend::Cpu, &mut |_, _, _| {})
            .map_err(|e| e.to_string())?;
        let seconds = t.elapsed().as_secs_f64();
        let lights: Vec<Option<Vec3>> = bake
            .engine
            .probe_lights(&points)
            .into_iter()
            .map(Some)
            .collect();
        let lightmap = bake.engine.probe_lightmap(&points);
        let (lights_rms, lights_max) = errors(&lights, &want);
        let (lightmap_rms, lightmap_max) = errors(&lightmap, &want);
        let row = Row {
            scene: name.to_string(),
            is_default: setting == "default",
            setting,
            value,
            seconds,
            lights_rms,
            lights_max,
            lightmap_rms,
            lightmap_max,
        };
        log(&row);
        if max_bake_seconds.is_some_and(|m| seconds > m) && !row.is_default {
            too_slow.push(row.setting.clone());
        }
        out.rows.push(row);
    }
    Ok(out)
}

/// The rows no other row beats in both seconds and lightmap error.
pub fn pareto(rows: &[Row]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..rows.len()).collect();
    idx.sort_by(|&a, &b| rows[a].seconds.partial_cmp(&rows[b].seconds).unwrap());
    let mut front = Vec::new();
    let mut best = f64::INFINITY;
    for i in idx {
        if rows[i].lightmap_rms < best {
            best = rows[i].lightmap_rms;
            front.push(i);
        }
    }
    front
}

pub fn write_csv(rows: &[Row], path: &Path) -> Result<(), String> {
    let mut csv = String::from(
        "scene,setting,value,seconds,lights_rel_rms,lights_rel_max,lightmap_rel_rms,lightmap_rel_max,default,pareto\n",
    );
    for scene in scenes_of(rows) {
        let of: Vec<Row> = rows.iter().filter(|r| r.scene == scene).cloned().collect();
        let front = pareto(&of);
        for (i, r) in of.iter().enumerate() {
            csv.push_str(&format!(
                "{},{},{},{:.4},{:.5},{:.5},{:.5},{:.5},{},{}\n",
                r.scene,
                r.setting,
                r.value,
                r.seconds,
                r.lights_rms,
                r.lights_max,
                r.lightmap_rms,
                r.lightmap_max,
                r.is_default,
                front.contains(&i)
            ));
        }
    }
    std::fs::write(path, csv).map_err(|e| format!("{}: {e}", path.display()))
}

fn scenes_of(rows: &[Row]) -> Vec<String> {
    let mut s: Vec<String> = rows.iter().map(|r| r.scene.clone()).collect();
    s.dedup();
    s
}

/// Error (lightmap, relative RMS, log) against seconds (log): one curve per setting through
/// the default, the Pareto front dashed, the default marked.
pub fn plot(rows: &[Row], path: &Path) -> Result<(), String> {
    use plotters::prelude::*;
    let scenes = scenes_of(rows);
    let root = SVGBackend::new(path, (700 * scenes.len().max(1) as u32, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let panels = root.split_evenly((1, scenes.len().max(1)));
    for (panel, scene) in panels.iter().zip(&scenes) {
        let of: Vec<Row> = rows.iter().filter(|r| &r.scene == scene).cloned().collect();
        plot_scene(panel, scene, &of)?;
    }
    root.present().map_err(|e| e.to_string())
}

/// One scene's panel: a curve per setting through the defaults, the Pareto front dashed,
/// the defaults crossed.
fn plot_scene(
    panel: &plotters::prelude::DrawingArea<plotters::prelude::SVGBackend, plotters::coord::Shift>,
    scene: &str,
    of: &[Row],
) -> Result<(), String> {
    use super::plot;
    use plotters::prelude::*;
    let colours = [RED, BLUE, GREEN, MAGENTA, CYAN, RGBColor(230, 130, 0)];
    let x = plot::log_span(of.iter().map(|r| r.seconds), 0.0, 0.8, 1.25);
    let y = plot::log_span(of.iter().map(|r| r.lightmap_rms), 1e-5, 0.8, 1.25);
    let mut chart = plot::log_chart(
        panel,
        &format!("{scene}: lightmap error vs bake time"),
        (x, y),
        ("seconds", "relative RMS error"),
        (&|v| format!("{v:.2}"), &|v| format!("{:.1}%", 100.0 * v)),
    )?;
    let default = of.iter().find(|r| r.is_default);
    let mut names: Vec<&str> = of.iter().map(|r| r.setting.as_str()).collect();
    names.dedup();
    for (k, name) in names.iter().filter(|n| **n != "default").enumerate() {
        let mut pts: Vec<(f64, f64)> = of
            .iter()
            .filter(|r| r.setting == *name)
            .chain(default)
            .map(|r| (r.seconds, r.lightmap_rms))
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        plot::curve(&mut chart, &pts, colours[k % colours.len()], name)?;
    }
    let front: Vec<(f64, f64)> = pareto(of)
        .iter()
        .map(|&i| (of[i].seconds, of[i].lightmap_rms))
        .collect();
    chart
        .draw_series(DashedLineSeries::new(front, 4, 4, BLACK.stroke_width(1)))
        .map_err(|e| e.to_string())?
        .label("Pareto front")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
    if let Some(d) = default {
        chart
            .draw_series(std::iter::once(Cross::new(
                (d.seconds, d.lightmap_rms),
                8,
                BLACK.stroke_width(3),
            )))
            .map_err(|e| e.to_string())?
            .label("defaults")
            .legend(|(x, y)| Cross::new((x + 8, y), 5, BLACK.stroke_width(2)));
    }
    plot::legend(&mut chart, SeriesLabelPosition::UpperRight)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seconds: f64, err: f64) -> Row {
        Row {
            scene: "s".into(),
            setting: "x".into(),
            value: String::new(),
            seconds,
            lights_rms: err,
            lights_max: err,
            lightmap_rms: err,
            lightmap_max: err,
            is_default: false,
        }
    }

    #[test]
    fn the_pareto_front_keeps_only_undominated_bakes() {
        let rows = [
            row(1.0, 0.5),
            row(2.0, 0.1),
            row(3.0, 0.2),
            row(4.0, 0.05),
            row(0.5, 0.9),
        ];
        assert_eq!(pareto(&rows), vec![4, 0, 1, 3]);
    }

    #[test]
    fn errors_are_relative_to_the_mean_and_skip_missing_probes() {
        let (rms, max) = errors(
            &[Some(Vec3::splat(1.1)), None, Some(Vec3::splat(0.9))],
            &[1.0, 5.0, 1.0],
        );
        // Two probes off by 0.1 against a mean reference of 7/3.
        assert!((rms - 0.1 / (7.0 / 3.0)).abs() < 1e-6, "{rms}");
        assert!((max - 0.1).abs() < 1e-6, "{max}");
    }
}
