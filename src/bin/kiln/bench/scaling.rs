//! `kiln bench scaling`: how the cost of a bake and of an update grows with the work —
//! triangles (warehouse sizes), lightmap texels (texel density), lights (point lights added
//! to the cornell box) and particle paths — with log-log slopes fitted by least squares.
//! An update is one moved object, stepped to convergence.

use glam::{Quat, Vec3};
use kiln::accumulate::Backend;
use kiln::engine::{Engine, StepBudget};
use kiln::scene::{demo, Aperture, Edit, EmissionProfile, Intensity, Light, Scene, Transform};
use kiln::settings::BakeSettings;
use std::path::Path;
use std::time::Instant;

/// One measurement: the work size on the axis, and the seconds of a bake and an update.
#[derive(Clone, Debug)]
pub struct Point {
    pub axis: &'static str,
    pub size: f64,
    pub bake_s: f64,
    pub update_s: f64,
}

/// Least-squares slope of log(y) against log(x): the exponent of the growth.
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let pts: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = pts.len() as f64;
    if n < 2.0 {
        return f64::NAN;
    }
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    sxy / sxx
}

fn base() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.paths.paths = 20_000;
    s.clusters.budget = 256;
    s.accumulate.shadow_samples = 1;
    s.atlas.texels_per_metre = 8.0;
    s
}

/// Bakes, then moves `object` to `to` and steps to convergence: the point at `size` on `axis`.
fn measure(
    axis: &'static str,
    size: f64,
    scene: Scene,
    settings: BakeSettings,
    (object, to): (u32, Vec3),
) -> Result<Point, String> {
    let t = Instant::now();
    let mut e = Engine::new(scene, settings, Backend::Cpu).map_err(|e| e.to_string())?;
    e.run_to_convergence(StepBudget::default(), 1_000_000)
        .map_err(|e| e.to_string())?;
    let bake = t.elapsed().as_secs_f64();
    let edit = Edit::MoveObject {
        object: kiln::scene::ObjectId(object).into(),
        transform: Transform {
            translation: to.to_array(),
            rotation: [0.0, 0.0, 0.0, 1.0],
            scale: [1.0; 3],
        },
    };
    e.apply(&edit).map_err(|x| x.to_string())?;
    let t = Instant::now();
    e.run_to_convergence(StepBudget::default(), 1_000_000)
        .map_err(|e| e.to_string())?;
    Ok(Point {
        axis,
        size,
        bake_s: bake,
        update_s: t.elapsed().as_secs_f64(),
    })
}

/// The cornell box with `n` extra point lights spread under its ceiling.
fn cornell_with_lights(n: usize) -> Scene {
    let mut scene = demo::cornell();
    for i in 0..n {
        let a = i as f32 / n.max(1) as f32 * std::f32::consts::TAU;
        let light = Light {
            range: None,
            name: format!("extra{i}"),
            position: Vec3::new(0.6 * a.cos(), 1.7, 0.6 * a.sin()),
            rotation: Quat::IDENTITY,
            aperture: Aperture::Point,
            profile: EmissionProfile::Isotropic,
            intensity: Intensity::Candela(20.0),
            color: Vec3::ONE,
        };
        scene
            .apply(&Edit::AddLight { light })
            .expect("a valid light");
    }
    scene
}

/// Runs every axis; `quick` uses fewer, smaller sizes.
pub fn run(quick: bool, mut log: impl FnMut(&Point)) -> Result<Vec<Point>, String> {
    let mut out = Vec::new();
    let mut push = |p: Point, out: &mut Vec<Point>| {
        log(&p);
        out.push(p);
    };
    // The short box (object 6) moves 20 cm in the cornell scenes.
    let cornell_move = Vec3::new(0.2, 0.3, 0.35);
    let sizes: &[u32] = if quick { &[1, 2] } else { &[1, 2, 3, 4] };
    for &size in sizes {
        let scene = demo::warehouse(size);
        let triangles =
            kiln::trace::SceneBvh::build(scene.current(), None).instanced_triangle_count() as f64;
        let mut s = base();
        s.atlas.texels_per_metre = 2.0;
        // Object 1 is a rack; shifting it by half a metre is a local edit.
        let to = scene
            .current()
            .objects
            .get(&kiln::scene::ObjectId(1))
            .map(|o| Vec3::from(o.transform.translation) + Vec3::new(0.5, 0.0, 0.0))
            .unwrap_or(Vec3::ZERO);
        push(
            measure("triangles", triangles, scene, s, (1, to))?,
            &mut out,
        );
    }
    let densities: &[f32] = if quick {
        &[4.0, 8.0]
    } else {
        &[4.0, 8.0, 16.0, 32.0]
    };
    for &d in densities {
        let mut s = base();
        s.atlas.texels_per_metre = d;
        let texels = {
            let state = demo::cornell().current().clone();
            kiln::atlas::Atlas::build(&state, &s.atlas, None)
                .map(|a| a.stats.used_texels as f64)
                .unwrap_or(0.0)
        };
        push(
            measure("texels", texels, demo::cornell(), s, (6, cornell_move))?,
            &mut out,
        );
    }
    let lights: &[usize] = if quick { &[0, 3] } else { &[0, 1, 3, 7, 15] };
    for &n in lights {
        push(
            measure(
                "lights",
                (n + 1) as f64,
                cornell_with_lights(n),
                base(),
                (6, cornell_move),
            )?,
            &mut out,
        );
    }
    let paths: &[u32] = if quick {
        &[5_000, 20_000]
    } else {
        &[5_000, 20_000, 80_000, 320_000]
    };
    for &p in paths {
        let mut s = base();
        s.paths.paths = p;
        push(
            measure("paths", p as f64, demo::cornell(), s, (6, cornell_move))?,
            &mut out,
        );
    }
    Ok(out)
}

pub const AXES: [&str; 4] = ["triangles", "texels", "lights", "paths"];

/// Slopes (bake, update) per axis.
pub fn slopes(points: &[Point], axis: &str) -> (f64, f64) {
    let of: Vec<&Point> = points.iter().filter(|p| p.axis == axis).collect();
    (
        slope(&of.iter().map(|p| (p.size, p.bake_s)).collect::<Vec<_>>()),
        slope(&of.iter().map(|p| (p.size, p.update_s)).collect::<Vec<_>>()),
    )
}

pub fn write_csv(points: &[Point], path: &Path) -> Result<(), String> {
    let mut csv = String::from("axis,size,bake_seconds,update_seconds\n");
    for p in points {
        csv.push_str(&format!(
            "{},{},{:.4},{:.4}\n",
            p.axis, p.size, p.bake_s, p.update_s
        ));
    }
    std::fs::write(path, csv).map_err(|e| format!("{}: {e}", path.display()))
}

/// Four log-log panels, bake and update seconds against each axis, slopes in the captions.
pub fn plot(points: &[Point], path: &Path) -> Result<(), String> {
    use super::plot;
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (1400, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    for (panel, axis) in root.split_evenly((1, 4)).iter().zip(AXES) {
        let of: Vec<&Point> = points.iter().filter(|p| p.axis == axis).collect();
        if of.is_empty() {
            continue;
        }
        let (sb, su) = slopes(points, axis);
        let x = plot::log_span(of.iter().map(|p| p.size), 0.0, 0.8, 1.25);
        let y = plot::log_span(
            of.iter().flat_map(|p| [p.bake_s, p.update_s]),
            1e-4,
            0.7,
            1.4,
        );
        let mut chart = plot::log_chart(
            panel,
            &format!("{axis}: bake slope {sb:.2}, update slope {su:.2}"),
            (x, y),
            (axis, "seconds"),
            (&|v| format!("{v:.0}"), &|v| format!("{v:.2}")),
        )?;
        for (get, colour, name) in [
            ((|p: &Point| p.bake_s) as fn(&Point) -> f64, BLUE, "bake"),
            (|p: &Point| p.update_s, RED, "update"),
        ] {
            let pts: Vec<(f64, f64)> = of.iter().map(|p| (p.size, get(p).max(y.0))).collect();
            plot::curve(&mut chart, &pts, colour, name)?;
        }
        plot::legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    }
    root.present().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slopes_recover_power_laws() {
        let quadratic: Vec<(f64, f64)> = [1.0, 2.0, 4.0, 8.0]
            .iter()
            .map(|&x| (x, 3.0 * x * x))
            .collect();
        assert!((slope(&quadratic) - 2.0).abs() < 1e-9);
        let flat = [(1.0, 5.0), (10.0, 5.0)];
        assert!(slope(&flat).abs() < 1e-12);
        assert!(slope(&[(1.0, 1.0)]).is_nan());
    }
}
