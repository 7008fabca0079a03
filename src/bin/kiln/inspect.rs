//! `kiln inspect`: what a scene or a photometric file holds.

use crate::args::SceneArgs;
use anyhow::{Context, Result};
use clap::Args;
use kiln::atlas::{Atlas, AtlasSettings};
use kiln::scene::photometry::PhotometricTable;
use kiln::scene::{Aperture, Scene, LUMINANCE_WEIGHTS};
use kiln::trace::gpu_layout::GpuSceneLayout;
use kiln::trace::SceneBvh;
use serde_json::json;
use std::path::{Path, PathBuf};

/// Print what a scene (.glb/.gltf) or photometric file (.ies, .ldt) holds.
#[derive(Args)]
pub struct InspectArgs {
    /// SCENE may also be an IES LM-63 .ies or a EULUMDAT .ldt file.
    #[command(flatten)]
    scene: SceneArgs,
    /// Machine-readable JSON output.
    #[arg(long)]
    json: bool,
    /// Draw the atlas's first page to this PNG (one file per page: OUT, OUT.1.png, ...).
    #[arg(long)]
    atlas_png: Option<PathBuf>,
    /// Lightmap texel density in texels per metre.
    #[arg(long, default_value_t = AtlasSettings::default().texels_per_metre,
          value_parser = crate::args::positive_f32)]
    texel_density: f32,
    /// Lightmap page size in texels.
    #[arg(long, default_value_t = AtlasSettings::default().page_size)]
    page_size: u32,
    /// Empty texels around every chart.
    #[arg(long, default_value_t = AtlasSettings::default().padding)]
    padding: u32,
    /// Most texels the atlas may allocate over all pages.
    #[arg(long, default_value_t = AtlasSettings::default().max_texels)]
    max_texels: u64,
}

pub fn run(a: InspectArgs) -> Result<i32> {
    let settings = AtlasSettings {
        texels_per_metre: a.texel_density,
        page_size: a.page_size,
        padding: a.padding,
        max_texels: a.max_texels,
        ..AtlasSettings::default()
    };
    if let Some(f) = a.scene.scene.as_deref().filter(|f| is_photometric(f)) {
        inspect_photometry(f, a.json)?;
        return Ok(0);
    }
    let loaded = a.scene.load()?;
    let name = match &a.scene.scene {
        Some(f) => f.display().to_string(),
        None => loaded.origin_name.clone(),
    };
    inspect_scene(
        &name,
        &loaded.scene,
        &loaded.warnings,
        &settings,
        a.json,
        a.atlas_png.as_deref(),
    )?;
    Ok(0)
}

/// Whether a file is an IES LM-63 (.ies) or EULUMDAT (.ldt) photometric file.
fn is_photometric(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ies") || e.eq_ignore_ascii_case("ldt"))
}

fn inspect_photometry(path: &Path, as_json: bool) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let eulumdat = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ldt"));
    let table = if eulumdat {
        PhotometricTable::parse_eulumdat(&text)
    } else {
        PhotometricTable::parse_ies(&text)
    }
    .with_context(|| format!("parsing {}", path.display()))?;
    let lumens = table.luminous_flux();
    let zonal = table.zonal_lumens(10.0);
    if as_json {
        let out = json!({
            "file": path.display().to_string(),
            "header": table.header,
            "photometric_type": table.photometric_type,
            "vertical_angles": table.vertical_angles,
            "horizontal_angles": table.horizontal_angles,
            "peak_candela": table.peak_candela,
            "total_lumens": lumens,
            "zonal_lumens_10deg": zonal,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let h = table.header.as_ref();
        println!("{}", path.display());
        println!(
            "  version        {}",
            h.map_or("EULUMDAT", |h| h.version.as_str())
        );
        for (k, v) in h.map(|h| h.keywords.as_slice()).unwrap_or(&[]) {
            println!("  [{k}] {v}");
        }
        println!("  type           {:?}", table.photometric_type);
        println!(
            "  vertical       {} angles, {}°..{}°",
            table.vertical_angles.len(),
            table.vertical_angles[0],
            table.vertical_angles.last().unwrap()
        );
        println!(
            "  horizontal     {} angles, {}°..{}°",
            table.horizontal_angles.len(),
            table.horizontal_angles[0],
            table.horizontal_angles.last().unwrap()
        );
        println!("  peak           {:.1} cd", table.peak_candela);
        println!("  total flux     {lumens:.2} lm (exact integral of the interpolated table)");
        println!("  zonal flux     {zonal:.2} lm (10° zonal-lumen method)");
    }
    Ok(())
}

fn inspect_scene(
    name: &str,
    scene: &Scene,
    warnings: &[String],
    settings: &AtlasSettings,
    as_json: bool,
    atlas_png: Option<&Path>,
) -> Result<()> {
    let state = scene.current();
    let bvh = SceneBvh::build(state, None);
    let atlas = Atlas::build(state, settings, Some(&bvh)).map_err(anyhow::Error::msg)?;
    let bounds = state.bounds();
    let scene_radius = 0.5 * bounds.diagonal().length();
    let lights: Vec<_> = state
        .lights
        .iter()
        .map(|(id, l)| {
            let kind = match (&l.aperture, &l.profile) {
                (Aperture::Directional { .. }, _) => "directional".to_string(),
                (a, p) => format!("{}/{}", aperture_name(a), profile_name(p)),
            };
            let flux = l.luminous_flux();
            json!({
                "id": id.0, "name": l.name, "kind": kind,
                "position": l.position.to_array(), "direction": l.direction().to_array(),
                "intensity": l.intensity, "color": l.color.to_array(),
                "aperture_area_m2": l.aperture.area(),
                "peak_candela": l.peak_candela(),
                "luminous_flux_lm": flux,
                // A sun's flux is its illuminance over the disk the scene presents to it.
                "flux_over_scene_lm": if let kiln::scene::Intensity::Lux(lx) = l.intensity { Some(lx as f64 * std::f64::consts::PI * (scene_radius as f64).powi(2)) } else { None },
            })
        })
        .collect();
    let emissive: Vec<_> = state
        .emissive_surfaces()
        .iter()
        .map(|e| json!({"object": e.object.0, "name": state.objects[&e.object].name, "area_m2": e.area, "luminous_flux_lm": e.flux_rgb.dot(LUMINANCE_WEIGHTS), "flux_rgb": e.flux_rgb.to_array()}))
        .collect();
    let objects: Vec<_> = state
        .objects
        .iter()
        .map(|(id, o)| json!({"id": id.0, "name": o.name, "mesh": o.mesh.0, "triangles": state.meshes[&o.mesh].triangles.len(), "receives_lightmap": o.receives_lightmap, "lightmap_uvs_from_asset": state.meshes[&o.mesh].lightmap_uvs.is_some()}))
        .collect();
    let report = json!({
        "scene": name,
        "epoch": state.epoch.0,
        "bounds": {"min": bounds.min.to_array(), "max": bounds.max.to_array()},
        "meshes": state.meshes.len(),
        "materials": state.materials.len(),
        "triangles": state.triangle_count(),
        "objects": objects,
        "lights": lights,
        "emissive_surfaces": emissive,
        "bvh": {
            "instances": bvh.instances.len(),
            "meshes": bvh.meshes.len(),
            "instanced_triangles": bvh.instanced_triangle_count(),
            "gpu_layout_bytes": GpuSceneLayout::from_scene(&bvh).byte_size(),
        },
        "atlas": atlas.stats,
        "atlas_pages": atlas.pages.iter().map(|p| [p.width, p.height]).collect::<Vec<_>>(),
        "atlas_settings": settings,
        "warnings": warnings,
    });
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_scene(name, &report, &atlas, settings);
    }
    if let Some(out) = atlas_png {
        write_atlas_pngs(&atlas, out)?;
    }
    Ok(())
}

/// The scene report as text.
fn print_scene(name: &str, report: &serde_json::Value, atlas: &Atlas, settings: &AtlasSettings) {
    println!("{name}");
    println!(
        "  {} objects, {} meshes, {} materials, {} triangles",
        report["objects"].as_array().map_or(0, Vec::len),
        report["meshes"],
        report["materials"],
        report["triangles"]
    );
    println!(
        "  bounds {} .. {}",
        report["bounds"]["min"], report["bounds"]["max"]
    );
    for l in report["lights"].as_array().into_iter().flatten() {
        let flux = l["luminous_flux_lm"]
            .as_f64()
            .map_or("n/a (directional)".to_string(), |f| format!("{f:.1} lm"));
        println!(
            "  light {:>3} {:<24} {:<22} {}",
            l["id"],
            l["name"].as_str().unwrap_or(""),
            l["kind"].as_str().unwrap_or(""),
            flux
        );
    }
    for e in report["emissive_surfaces"].as_array().into_iter().flatten() {
        println!(
            "  emissive surface {:<18} {:.3} m²  {:.1} lm",
            e["name"].as_str().unwrap_or(""),
            e["area_m2"].as_f64().unwrap_or(0.0),
            e["luminous_flux_lm"].as_f64().unwrap_or(0.0)
        );
    }
    let s = &atlas.stats;
    let dims: Vec<String> = atlas
        .pages
        .iter()
        .map(|p| format!("{}×{}", p.width, p.height))
        .collect();
    println!(
        "  atlas: {} page(s) [{}] at {} texels/m, {} texels used ({:.1}% utilization), {} charts, {} seam edges, {} invalid texels, {} conservative texels",
        s.pages, dims.join(", "), settings.texels_per_metre, s.used_texels, s.utilization * 100.0, s.charts, s.seam_edges, s.invalid_texels, s.conservative_texels
    );
    println!(
        "  bvh: {} instances of {} meshes, {} instanced triangles, {} bytes in the GPU layout",
        report["bvh"]["instances"],
        report["bvh"]["meshes"],
        report["bvh"]["instanced_triangles"],
        report["bvh"]["gpu_layout_bytes"]
    );
    for w in report["warnings"].as_array().into_iter().flatten() {
        println!("  warning: {}", w.as_str().unwrap_or(""));
    }
}

/// Each atlas page as a PNG: OUT for the first, OUT.N.png for page N.
fn write_atlas_pngs(atlas: &Atlas, out: &Path) -> Result<()> {
    for page in 0..atlas.pages.len() {
        let path = if page == 0 {
            out.to_path_buf()
        } else {
            out.with_extension(format!("{page}.png"))
        };
        atlas
            .page_image(page)
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn aperture_name(a: &Aperture) -> &'static str {
    match a {
        Aperture::Point => "point",
        Aperture::Sphere { .. } => "sphere",
        Aperture::Rectangle { .. } => "rectangle",
        Aperture::Disk { .. } => "disk",
        Aperture::Polygon { .. } => "polygon",
        Aperture::Directional { .. } => "directional",
    }
}

fn profile_name(p: &kiln::scene::EmissionProfile) -> &'static str {
    use kiln::scene::EmissionProfile::*;
    match p {
        Isotropic => "isotropic",
        Lambertian => "lambertian",
        Spot { .. } => "spot",
        Photometric(_) => "photometric",
    }
}
