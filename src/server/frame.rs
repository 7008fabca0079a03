//! Binary tile frames (byte layout in `proto/tile-frame.md`): a 40-byte little-endian header
//! then the tile's texels, row-major, RGB, in one of three encodings. Decoding checks every
//! length and field; it never panics on any input.

use super::protocol::Encoding;
use half::f16;

pub const MAGIC: [u8; 4] = *b"KLTF";
pub const VERSION: u16 = 1;
pub const HEADER_BYTES: usize = 40;
/// Flag bit: the frame is part of a snapshot (else a delta).
pub const FLAG_SNAPSHOT: u8 = 1;

/// A frame's header.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameHeader {
    pub encoding: Encoding,
    pub flags: u8,
    pub page: u32,
    pub tile_x: u16,
    pub tile_y: u16,
    pub tile_size: u16,
    pub width: u16,
    pub height: u16,
    pub seq: u64,
    /// f16 frames: decoded value × scale = lux (a power of two that keeps the tile's largest
    /// value in range). 1 for the other encodings.
    pub scale: f32,
}

fn encoding_byte(e: Encoding) -> u8 {
    match e {
        Encoding::F32 => 0,
        Encoding::F16 => 1,
        Encoding::Rgbe => 2,
    }
}

/// Bytes per texel of an encoding.
pub fn texel_bytes(e: Encoding) -> usize {
    match e {
        Encoding::F32 => 12,
        Encoding::F16 => 6,
        Encoding::Rgbe => 4,
    }
}

/// The f16 scale for a tile whose largest value is `max`: a power of two with max/scale
/// at most 2^15 (f16 holds up to 65504), 1 where the values fit as they are.
fn f16_scale(max: f32) -> f32 {
    if max.is_nan() || max <= 32768.0 || !max.is_finite() {
        return 1.0;
    }
    2f32.powi((max / 32768.0).log2().ceil() as i32)
}

pub use crate::lightmap::rgbe::{decode as rgbe_decode, encode as rgbe_encode};

/// A tile's texels in one encoding, with the f16 scale (1 for the others): what every
/// frame of that tile and encoding carries after its header.
#[derive(Debug, PartialEq)]
pub struct Payload {
    pub scale: f32,
    pub bytes: Vec<u8>,
}

/// Encodes a tile's texels.
pub fn payload(e: Encoding, texels: &[[f32; 3]]) -> Payload {
    let scale = match e {
        Encoding::F16 => f16_scale(texels.iter().flatten().copied().fold(0.0, f32::max)),
        _ => 1.0,
    };
    let mut bytes = Vec::with_capacity(texels.len() * texel_bytes(e));
    for t in texels {
        match e {
            Encoding::F32 => t
                .iter()
                .for_each(|c| bytes.extend_from_slice(&c.to_le_bytes())),
            Encoding::F16 => t.iter().for_each(|c| {
                bytes.extend_from_slice(&f16::from_f32(c / scale).to_le_bytes());
            }),
            Encoding::Rgbe => bytes.extend_from_slice(&rgbe_encode(*t)),
        }
    }
    Payload { scale, bytes }
}

/// One frame: the header (its `scale` replaced by the payload's) and the encoded texels.
pub fn frame(header: &FrameHeader, payload: &Payload) -> Vec<u8> {
    let e = header.encoding;
    debug_assert_eq!(
        payload.bytes.len(),
        header.width as usize * header.height as usize * texel_bytes(e)
    );
    let mut out = Vec::with_capacity(HEADER_BYTES + payload.bytes.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.push(encoding_byte(e));
    out.push(header.flags);
    out.extend_from_slice(&header.page.to_le_bytes());
    for v in [
        header.tile_x,
        header.tile_y,
        header.tile_size,
        header.width,
        header.height,
        0,
    ] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&header.seq.to_le_bytes());
    out.extend_from_slice(&payload.scale.to_le_bytes());
    out.extend_from_slice(&(payload.bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(&payload.bytes);
    out
}

/// Encodes one tile as a frame.
pub fn encode(header: &FrameHeader, texels: &[[f32; 3]]) -> Vec<u8> {
    debug_assert_eq!(texels.len(), header.width as usize * header.height as usize);
    frame(header, &payload(header.encoding, texels))
}

/// Why bytes are not a tile frame (proto/tile-frame.md).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("a frame is at least {HEADER_BYTES} bytes, got {0}")]
    Short(usize),
    #[error("bad magic (expected KLTF)")]
    Magic,
    #[error("unsupported frame version {0}")]
    Version(u16),
    #[error("unknown encoding {0}")]
    Encoding(u8),
    #[error(
        "payload length {payload} (frame {bytes} bytes) does not match {width}×{height} texels"
    )]
    Payload {
        payload: usize,
        bytes: usize,
        width: u16,
        height: u16,
    },
    #[error("bad scale {0}")]
    Scale(f32),
}

/// Decodes a frame into its header and texels (lux).
pub fn decode(bytes: &[u8]) -> Result<(FrameHeader, Vec<[f32; 3]>), FrameError> {
    if bytes.len() < HEADER_BYTES {
        return Err(FrameError::Short(bytes.len()));
    }
    if bytes[0..4] != MAGIC {
        return Err(FrameError::Magic);
    }
    let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    let version = u16_at(4);
    if version != VERSION {
        return Err(FrameError::Version(version));
    }
    let encoding = match bytes[6] {
        0 => Encoding::F32,
        1 => Encoding::F16,
        2 => Encoding::Rgbe,
        b => return Err(FrameError::Encoding(b)),
    };
    let header = FrameHeader {
        encoding,
        flags: bytes[7],
        page: u32_at(8),
        tile_x: u16_at(12),
        tile_y: u16_at(14),
        tile_size: u16_at(16),
        width: u16_at(18),
        height: u16_at(20),
        seq: u64::from_le_bytes(bytes[24..32].try_into().unwrap()),
        scale: f32::from_le_bytes(bytes[32..36].try_into().unwrap()),
    };
    let n = header.width as usize * header.height as usize;
    let len = u32_at(36) as usize;
    if len != n * texel_bytes(encoding) || bytes.len() != HEADER_BYTES + len {
        return Err(FrameError::Payload {
            payload: len,
            bytes: bytes.len(),
            width: header.width,
            height: header.height,
        });
    }
    if !(header.scale.is_finite() && header.scale > 0.0) {
        return Err(FrameError::Scale(header.scale));
    }
    let p = &bytes[HEADER_BYTES..];
    let texels = (0..n)
        .map(|i| match encoding {
            Encoding::F32 => {
                let f = |c: usize| f32::from_le_bytes(p[i * 12 + c * 4..][..4].try_into().unwrap());
                [f(0), f(1), f(2)]
            }
            Encoding::F16 => {
                let f = |c: usize| {
                    f16::from_le_bytes([p[i * 6 + c * 2], p[i * 6 + c * 2 + 1]]).to_f32()
                        * header.scale
                };
                [f(0), f(1), f(2)]
            }
            Encoding::Rgbe => rgbe_decode(p[i * 4..i * 4 + 4].try_into().unwrap()),
        })
        .collect();
    Ok((header, texels))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(encoding: Encoding) -> FrameHeader {
        FrameHeader {
            encoding,
            flags: FLAG_SNAPSHOT,
            page: 2,
            tile_x: 3,
            tile_y: 1,
            tile_size: 64,
            width: 3,
            height: 2,
            seq: 1 << 40,
            scale: 1.0,
        }
    }

    const TEXELS: [[f32; 3]; 6] = [
        [0.0, 0.0, 0.0],
        [1.0, 2.0, 3.0],
        [1e-6, 5e-7, 0.0],
        [120_000.0, 90_000.0, 1.0],
        [0.25, 0.5, 0.75],
        [7.0, 7.0, 7.0],
    ];

    #[test]
    fn f32_round_trips_exactly() {
        let bytes = encode(&header(Encoding::F32), &TEXELS);
        assert_eq!(bytes.len(), HEADER_BYTES + 6 * 12);
        let (h, t) = decode(&bytes).unwrap();
        assert_eq!(h, header(Encoding::F32));
        assert_eq!(t, TEXELS);
    }

    #[test]
    fn f16_scales_bright_tiles_and_rgbe_keeps_three_digits() {
        let (h, t) = decode(&encode(&header(Encoding::F16), &TEXELS)).unwrap();
        assert_eq!(h.scale, 4.0, "120 klx needs 2^2 to fit f16");
        for (a, b) in t.iter().zip(&TEXELS) {
            for c in 0..3 {
                assert!(
                    (a[c] - b[c]).abs() <= b[c].abs() * 2e-3 + 1e-7,
                    "{a:?} {b:?}"
                );
            }
        }
        let (_, t) = decode(&encode(&header(Encoding::Rgbe), &TEXELS)).unwrap();
        for (a, b) in t.iter().zip(&TEXELS) {
            let m = b[0].max(b[1]).max(b[2]);
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() <= m * 0.01, "{a:?} {b:?}");
            }
        }
    }

    #[test]
    fn bad_frames_are_rejected() {
        let good = encode(&header(Encoding::F32), &TEXELS);
        assert!(decode(&good[..39]).is_err());
        assert!(decode(&good[..good.len() - 1]).is_err());
        let mut bad = good.clone();
        bad[6] = 9;
        assert_eq!(decode(&bad).unwrap_err(), FrameError::Encoding(bad[6]));
        let mut bad = good;
        bad[0] = b'X';
        assert!(decode(&bad).is_err());
    }
}
