//! Radiance RGBE: three 8-bit mantissas over a shared 8-bit exponent, about 1% of a texel's
//! brightest channel over any range of light. The tile frames' `rgbe` encoding and the lit
//! GLB's HDR lightmap (`.hdr`, `MOZ_texture_rgbe`) use it.

/// Radiance RGBE: a shared 8-bit exponent over three 8-bit mantissas (negative values → 0).
pub fn encode(v: [f32; 3]) -> [u8; 4] {
    let m = v[0].max(v[1]).max(v[2]);
    if m.is_nan() || m <= 1e-32 || !m.is_finite() {
        return [0; 4];
    }
    let e = m.log2().floor() as i32 + 1;
    let e = e.clamp(-127, 127);
    let f = 256.0 / 2f32.powi(e);
    let c = |x: f32| (x.max(0.0) * f).clamp(0.0, 255.0) as u8;
    [c(v[0]), c(v[1]), c(v[2]), (e + 128) as u8]
}

/// The value at the centre of an RGBE code's interval.
pub fn decode(b: [u8; 4]) -> [f32; 3] {
    if b[3] == 0 {
        return [0.0; 3];
    }
    let f = 2f32.powi(b[3] as i32 - 128 - 8);
    [
        (b[0] as f32 + 0.5) * f,
        (b[1] as f32 + 0.5) * f,
        (b[2] as f32 + 0.5) * f,
    ]
}

/// A Radiance `.hdr` image of `width` × `height` linear RGB pixels (row-major, top row
/// first): the `#?RADIANCE` header and flat (not run-length coded) RGBE scanlines, which
/// every reader takes.
pub fn radiance_hdr(width: u32, height: u32, pixels: &[[f32; 3]]) -> Vec<u8> {
    debug_assert_eq!(pixels.len(), (width * height) as usize);
    let mut out =
        format!("#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {height} +X {width}\n").into_bytes();
    out.reserve(pixels.len() * 4);
    for p in pixels {
        out.extend_from_slice(&encode(*p));
    }
    out
}

/// Reads a `.hdr` that [`radiance_hdr`] wrote (flat scanlines): width, height, pixels.
pub fn read_radiance_hdr(bytes: &[u8]) -> Result<(u32, u32, Vec<[f32; 3]>), String> {
    let text_end = bytes
        .windows(2)
        .position(|w| w == b"\n\n")
        .ok_or("no blank line after the header")?;
    let header = std::str::from_utf8(&bytes[..text_end]).map_err(|e| e.to_string())?;
    if !header.starts_with("#?RADIANCE") || !header.contains("FORMAT=32-bit_rle_rgbe") {
        return Err("not a Radiance RGBE image".into());
    }
    let rest = &bytes[text_end + 2..];
    let line_end = rest
        .iter()
        .position(|&b| b == b'\n')
        .ok_or("no size line")?;
    let size = std::str::from_utf8(&rest[..line_end]).map_err(|e| e.to_string())?;
    let f: Vec<&str> = size.split_whitespace().collect();
    let (h, w) = match f.as_slice() {
        ["-Y", h, "+X", w] => (
            h.parse::<u32>().map_err(|e| e.to_string())?,
            w.parse::<u32>().map_err(|e| e.to_string())?,
        ),
        _ => return Err(format!("size line '{size}' is not -Y H +X W")),
    };
    let data = &rest[line_end + 1..];
    if data.len() != (w as usize) * (h as usize) * 4 {
        return Err(format!("{} bytes of pixels for {w} x {h}", data.len()));
    }
    let pixels = data
        .chunks_exact(4)
        .map(|c| decode([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((w, h, pixels))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hdr_images_round_trip_within_rgbe_precision() {
        let pixels: Vec<[f32; 3]> = (0..12)
            .map(|i| [i as f32 * 37.5, 0.001 * i as f32, 1e4 / (i as f32 + 1.0)])
            .collect();
        let bytes = radiance_hdr(4, 3, &pixels);
        let (w, h, back) = read_radiance_hdr(&bytes).unwrap();
        assert_eq!((w, h), (4, 3));
        for (a, b) in pixels.iter().zip(&back) {
            let m = a[0].max(a[1]).max(a[2]);
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() <= m / 128.0, "{a:?} {b:?}");
            }
        }
        assert!(read_radiance_hdr(&bytes[..bytes.len() - 1]).is_err());
        assert!(read_radiance_hdr(b"P6\n\n").is_err());
    }
}
