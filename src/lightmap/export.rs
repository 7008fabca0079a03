//! Lightmap files: OpenEXR (linear lux, 32-bit float RGB, one file per page) and a
//! tone-mapped PNG preview. Both are written from the dilated float view.

use super::{dilated, Lightmap};
use crate::atlas::Atlas;
use std::path::{Path, PathBuf};

/// Rings of dilation applied to exported views (covers the atlas padding).
pub const EXPORT_DILATION: u32 = 4;

/// What writing or reading a lightmap file can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The EXR codec refused the file (not an RGB EXR, damaged).
    #[error("{}: {message}", path.display())]
    Exr { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Png {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    /// Values that do not fill the page they are said to be.
    #[error("{values} values for a {width}×{height} page")]
    Size {
        values: usize,
        width: u32,
        height: u32,
    },
}

/// The dilated float view of one page and which texels are real samples.
pub fn page_view(lightmap: &Lightmap, atlas: &Atlas, page: usize) -> Vec<[f32; 3]> {
    let p = &atlas.pages[page];
    let valid: Vec<bool> = p
        .texels
        .iter()
        .map(|t| t.as_ref().is_some_and(|t| !t.invalid))
        .collect();
    dilated(
        &lightmap.page_values(page),
        &valid,
        p.width,
        p.height,
        EXPORT_DILATION,
    )
}

/// File of page `page` for an output path: the path itself for page 0, `stem-pageN.ext`
/// for the others.
pub fn page_path(out: &Path, page: usize) -> PathBuf {
    if page == 0 {
        return out.to_path_buf();
    }
    let stem = out
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("lightmap");
    let ext = out.extension().and_then(|s| s.to_str()).unwrap_or("exr");
    out.with_file_name(format!("{stem}-page{page}.{ext}"))
}

/// Writes every page as a float RGB EXR in lux; returns the files written.
pub fn write_exr(
    lightmap: &Lightmap,
    atlas: &Atlas,
    out: &Path,
) -> Result<Vec<PathBuf>, ExportError> {
    let mut files = Vec::new();
    for page in 0..atlas.pages.len() {
        let view = page_view(lightmap, atlas, page);
        let (w, h) = (atlas.pages[page].width, atlas.pages[page].height);
        let path = page_path(out, page);
        let bytes = exr_bytes(w, h, &view)?;
        std::fs::write(&path, bytes).map_err(|source| ExportError::Io {
            path: path.clone(),
            source,
        })?;
        files.push(path);
    }
    Ok(files)
}

/// One page's values (row-major, lux) as the bytes of a float RGB EXR.
pub fn exr_bytes(width: u32, height: u32, values: &[[f32; 3]]) -> Result<Vec<u8>, ExportError> {
    use exr::prelude::*;
    if values.len() != (width * height) as usize {
        return Err(ExportError::Size {
            values: values.len(),
            width,
            height,
        });
    }
    let w = width as usize;
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let v = values[y * w + x];
        (v[0], v[1], v[2])
    });
    // Blocks in increasing order: the parallel writer otherwise stores them in the order
    // they finish compressing, and the same lightmap gives different files.
    let encoding = Encoding {
        line_order: LineOrder::Increasing,
        ..Encoding::default()
    };
    let mut bytes = std::io::Cursor::new(Vec::new());
    Image::from_encoded_channels((w, height as usize), encoding, channels)
        .write()
        .to_buffered(&mut bytes)
        .expect("an EXR of whole pages encodes into memory");
    Ok(bytes.into_inner())
}

/// Reads an RGB EXR back (width, height, row-major values).
pub fn read_exr(path: &Path) -> Result<(usize, usize, Vec<[f32; 3]>), ExportError> {
    use exr::prelude::*;
    let image = read_first_rgba_layer_from_file(
        path,
        |resolution, _| {
            (
                resolution.width(),
                vec![[0.0f32; 3]; resolution.width() * resolution.height()],
            )
        },
        |(w, pixels), position, (r, g, b, _a): (f32, f32, f32, f32)| {
            pixels[position.y() * *w + position.x()] = [r, g, b];
        },
    )
    .map_err(|e| match e {
        exr::error::Error::Io(source) => ExportError::Io {
            path: path.to_path_buf(),
            source,
        },
        other => ExportError::Exr {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    })?;
    let size = image.layer_data.size;
    Ok((
        size.width(),
        size.height(),
        image.layer_data.channel_data.pixels.1,
    ))
}

/// Encodes a linear value in [0, 1] as an 8-bit sRGB code (values outside are clamped).
pub fn srgb_u8(x: f32) -> u8 {
    let x = x.clamp(0.0, 1.0);
    let s = if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Writes a tone-mapped sRGB preview of each page: exposure set so the mean lit texel is
/// mid-grey, then Reinhard x/(1+x).
pub fn write_png(
    lightmap: &Lightmap,
    atlas: &Atlas,
    out: &Path,
) -> Result<Vec<PathBuf>, ExportError> {
    let mut files = Vec::new();
    for page in 0..atlas.pages.len() {
        let view = page_view(lightmap, atlas, page);
        let (w, h) = (atlas.pages[page].width, atlas.pages[page].height);
        let lum: Vec<f32> = view
            .iter()
            .map(|v| 0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2])
            .filter(|&l| l > 0.0)
            .collect();
        let mean = if lum.is_empty() {
            1.0
        } else {
            lum.iter().sum::<f32>() / lum.len() as f32
        };
        let exposure = 0.18 / mean.max(1e-20);
        let mut img = image::RgbImage::new(w, h);
        for (i, v) in view.iter().enumerate() {
            let px = v.map(|c| {
                let e = (c * exposure).max(0.0);
                srgb_u8(e / (1.0 + e))
            });
            img.put_pixel(i as u32 % w, i as u32 / w, image::Rgb(px));
        }
        let path = page_path(out, page);
        img.save(&path).map_err(|source| ExportError::Png {
            path: path.clone(),
            source,
        })?;
        files.push(path);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same page always gives the same file (CI and caches compare lightmaps by their
    /// bytes), and it reads back exactly.
    #[test]
    fn exr_bytes_are_deterministic_and_exact() {
        let (w, h) = (300u32, 200u32);
        let values: Vec<[f32; 3]> = (0..w * h)
            .map(|i| {
                let x = (i % w) as f32;
                let y = (i / w) as f32;
                [x * 0.37 + y, (x * y).sqrt(), 1e-3 * i as f32]
            })
            .collect();
        let first = exr_bytes(w, h, &values).unwrap();
        // Blocks stored in order, not as the parallel compressor finishes them.
        let meta =
            exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(&first), true).unwrap();
        assert_eq!(
            meta.headers[0].line_order,
            exr::meta::attribute::LineOrder::Increasing
        );
        for _ in 0..4 {
            assert_eq!(exr_bytes(w, h, &values).unwrap(), first);
        }
        let path = std::env::temp_dir().join(format!("kiln-exr-{}.exr", std::process::id()));
        std::fs::write(&path, &first).unwrap();
        let back = read_exr(&path);
        let _ = std::fs::remove_file(&path);
        assert_eq!(back.unwrap(), (w as usize, h as usize, values));
    }
}
