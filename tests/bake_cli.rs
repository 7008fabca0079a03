//! `kiln bake` end to end: the EXR it writes read back with a real EXR reader, the probe
//! CSV, the GLB with its embedded lightmap loaded by a glTF reader, and bad input refused
//! with the problem named.

use std::path::PathBuf;
use std::process::Command;

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("kiln-bake-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn kiln() -> Command {
    Command::new(env!("CARGO_BIN_EXE_kiln"))
}

#[test]
fn bake_writes_exr_png_glb_and_probes() {
    let dir = out_dir("full");
    let points = dir.join("points.txt");
    // Floor points under the light, one on the back wall, one in mid-air facing up.
    std::fs::write(
        &points,
        "# x y z nx ny nz\n0 0 0 0 1 0\n0 0 0.8 0 1 0\n-0.6 0 0.6 0 1 0\n0 1 -1 0 0 1\n",
    )
    .unwrap();
    let exr = dir.join("lm.exr");
    let csv = dir.join("probes.csv");
    let csv_lm = dir.join("probes_lm.csv");
    let glb = dir.join("lit.glb");
    let png = dir.join("lm.png");
    let base = |extra: &[&str]| {
        let mut c = kiln();
        c.args([
            "bake",
            "--demo",
            "cornell",
            "--paths",
            "4000",
            "--texel-density",
            "6",
            "--budget",
            "128",
        ])
        .arg("--out")
        .arg(&exr)
        .arg("--probe")
        .arg(&points)
        .args(extra);
        c
    };
    let o = base(&[
        "--png",
        png.to_str().unwrap(),
        "--glb",
        glb.to_str().unwrap(),
        "--probe-out",
        csv.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = base(&[
        "--probe-from",
        "lightmap",
        "--probe-out",
        csv_lm.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let (w, h, values) = kiln::lightmap::export::read_exr(&exr).unwrap();
    assert_eq!(values.len(), w * h);
    assert!(values
        .iter()
        .all(|v| v.iter().all(|c| c.is_finite() && *c >= 0.0)));
    assert!(values.iter().any(|v| v[0] > 1.0), "the lightmap is dark");
    image::open(&png).unwrap();

    let parse = |f: &PathBuf| -> Vec<Vec<f64>> {
        let text = std::fs::read_to_string(f).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("x,y,z,E_r,E_g,E_b,status"));
        lines
            .map(|l| {
                assert!(l.ends_with(",ok"), "every point here is readable: {l}");
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect()
    };
    let direct = parse(&csv);
    let from_lightmap = parse(&csv_lm);
    assert_eq!(direct.len(), 4);
    assert_eq!(from_lightmap.len(), 4);
    assert_eq!(&direct[1][..3], &[0.0, 0.0, 0.8]);
    // The floor under the ceiling light gets hundreds of lux; both sources agree there.
    for k in 0..3 {
        let (a, b) = (direct[k][3], from_lightmap[k][3]);
        assert!(a > 50.0, "probe {k}: {a} lx");
        assert!(
            (a - b).abs() / a < 0.25,
            "probe {k}: lights {a} vs lightmap {b}"
        );
    }

    // Buffers only: the HDR image is a Radiance file, which a reader that decodes every
    // image it does not know refuses (gltf::import does); ours are decoded below.
    let gltf::Gltf {
        document: doc,
        blob,
    } = gltf::Gltf::open(&glb).unwrap();
    let buffers = gltf::import_buffers(&doc, None, blob).unwrap();
    assert!(doc.extensions_used().any(|e| e == "MOZ_lightmap"));
    assert!(doc.extensions_used().any(|e| e == "MOZ_texture_rgbe"));
    // The lightmap in linear HDR: texel × intensity is lux, the EXR's values within RGBE
    // precision; the 8-bit linear fallback within a step of 1/255 of the intensity.
    let material = doc
        .materials()
        .find_map(|m| m.extension_value("MOZ_lightmap").cloned())
        .unwrap();
    assert_eq!(material["index"], 0);
    let intensity = material["intensity"].as_f64().unwrap() as f32;
    let texture = doc.textures().next().unwrap();
    let json = doc.as_json();
    let rgbe = json.textures[0].extensions.as_ref().unwrap().others["MOZ_texture_rgbe"]["source"]
        .as_u64()
        .unwrap() as usize;
    let bytes_of = |image: usize| -> Vec<u8> {
        match doc.images().nth(image).unwrap().source() {
            gltf::image::Source::View { view, mime_type } => {
                let b = &buffers[view.buffer().index()];
                assert!(mime_type == "image/png" || mime_type == "image/vnd.radiance");
                b[view.offset()..view.offset() + view.length()].to_vec()
            }
            _ => panic!("images are embedded"),
        }
    };
    let (hw, hh, hdr) = kiln::lightmap::rgbe::read_radiance_hdr(&bytes_of(rgbe)).unwrap();
    assert_eq!((hw as usize, hh as usize), (w, h));
    let png = image::load_from_memory(&bytes_of(texture.source().index()))
        .unwrap()
        .to_rgb8();
    let view = kiln::lightmap::export::read_exr(&exr).unwrap().2;
    for (i, (want, got)) in view.iter().zip(&hdr).enumerate() {
        let brightest = want[0].max(want[1]).max(want[2]);
        let fallback = png.get_pixel(i as u32 % hw, i as u32 / hw).0;
        for c in 0..3 {
            let lux = got[c] * intensity;
            assert!(
                (lux - want[c]).abs() <= brightest / 64.0 + 1e-6,
                "texel {i}: {lux} vs {}",
                want[c]
            );
            let linear = fallback[c] as f32 / 255.0 * intensity;
            assert!((linear - want[c]).abs() <= intensity / 255.0, "texel {i}");
        }
    }
    let mut lightmapped = 0;
    for mesh in doc.meshes() {
        for prim in mesh.primitives() {
            let has_uv1 = prim.get(&gltf::Semantic::TexCoords(1)).is_some();
            let moz = prim.material().extension_value("MOZ_lightmap").is_some();
            assert_eq!(has_uv1, moz, "TEXCOORD_1 and MOZ_lightmap go together");
            if has_uv1 {
                lightmapped += 1;
                let reader = prim.reader(|b| Some(&buffers[b.index()]));
                let uv: Vec<[f32; 2]> = match reader.read_tex_coords(1).unwrap() {
                    gltf::mesh::util::ReadTexCoords::F32(it) => it.collect(),
                    _ => panic!("float UVs expected"),
                };
                assert!(uv
                    .iter()
                    .all(|u| (0.0..=1.0).contains(&u[0]) && (0.0..=1.0).contains(&u[1])));
            }
        }
    }
    assert!(lightmapped >= 7, "{lightmapped} lightmapped primitives");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_bake_input_is_refused_with_the_problem_named() {
    let dir = out_dir("bad");
    let points = dir.join("points.txt");
    std::fs::write(&points, "0 0 0 0 1 0\n1 2 three 0 1 0\n").unwrap();
    let exr = dir.join("lm.exr");
    let run = |args: &[&str]| {
        let o = kiln().args(args).output().unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let e = run(&[
        "bake",
        "--demo",
        "cornell",
        "--out",
        exr.to_str().unwrap(),
        "--probe",
        points.to_str().unwrap(),
    ]);
    assert!(e.contains("line 2") && e.contains("three"), "{e}");
    let e = run(&[
        "bake",
        "--demo",
        "cornell",
        "--out",
        exr.to_str().unwrap(),
        "--bounces",
        "many",
    ]);
    assert!(e.contains("--bounces"), "{e}");
    let e = run(&[
        "bake",
        "--demo",
        "cornell",
        "--out",
        exr.to_str().unwrap(),
        "--device",
        "tpu",
    ]);
    assert!(e.contains("--device"), "{e}");
    let e = run(&["bake", "--demo", "nowhere", "--out", exr.to_str().unwrap()]);
    assert!(e.to_lowercase().contains("nowhere"), "{e}");
    assert!(!exr.exists(), "a refused bake wrote output");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--device gpu` (lavapipe where there is no GPU) bakes the same lightmap as `--device cpu`.
#[test]
fn gpu_and_cpu_bakes_agree() {
    if let Err(e) = kiln::accumulate::device::GpuDevice::open(wgpu::Backends::VULKAN) {
        // Where lavapipe is installed (scripts/test.sh sets KILN_REQUIRE_GPU=1) this fails.
        assert!(
            std::env::var("KILN_REQUIRE_GPU").as_deref() != Ok("1"),
            "KILN_REQUIRE_GPU is set but there is no Vulkan adapter: {e}"
        );
        eprintln!("no Vulkan adapter: skipped");
        return;
    }
    let dir = out_dir("devices");
    let run = |device: &str| {
        let out = dir.join(format!("{device}.exr"));
        let o = kiln()
            .args([
                "bake",
                "--demo",
                "cornell",
                "--paths",
                "3000",
                "--texel-density",
                "4",
                "--budget",
                "64",
                "--device",
                device,
            ])
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let said = String::from_utf8_lossy(&o.stderr).to_string();
        (kiln::lightmap::export::read_exr(&out).unwrap(), said)
    };
    let ((w, h, cpu), said_cpu) = run("cpu");
    let ((w2, h2, gpu), said_gpu) = run("gpu");
    assert!(said_cpu.contains("device: CPU"), "{said_cpu}");
    assert!(said_gpu.contains("device: GPU"), "{said_gpu}");
    assert_eq!((w, h), (w2, h2));
    let bits = |v: &[[f32; 3]]| {
        v.iter()
            .flat_map(|p| p.map(f32::to_bits))
            .collect::<Vec<_>>()
    };
    assert!(
        bits(&cpu) == bits(&gpu),
        "the device bake differs from the CPU bake"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
