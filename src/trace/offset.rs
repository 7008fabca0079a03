//! Self-intersection avoidance that holds at any scene scale.
//!
//! A ray leaving a surface must not hit that surface again because of rounding in the hit
//! point. A fixed epsilon fails either at millimetre scale (it skips real geometry) or at
//! kilometre scale (it is below the rounding error). Instead the origin is moved along the
//! geometric normal by a fixed number of units in the last place of each coordinate, which
//! scales with the coordinate's magnitude ("A Fast and Robust Method for Avoiding
//! Self-Intersection", Wächter and Binder, Ray Tracing Gems, 2019). Near zero, where ulps
//! become tiny, a small absolute offset takes over.

use glam::Vec3;

/// Ulp steps per unit of normal: 256 ulps covers the error of a transformed hit point.
const INT_SCALE: f32 = 256.0;
/// Absolute offset used for coordinates close to zero.
const FLOAT_SCALE: f32 = 1.0 / 65536.0;
/// Below this magnitude a coordinate is offset absolutely.
const ORIGIN: f32 = 1.0 / 32.0;

/// Moves `p` off the surface with geometric normal `n` (pointing to the side the ray leaves
/// towards), far enough that the surface cannot be hit again through rounding.
pub fn offset_ray_origin(p: Vec3, n: Vec3) -> Vec3 {
    let of_i = (n * INT_SCALE).to_array().map(|x| x as i32);
    let pa = p.to_array();
    let na = n.to_array();
    let mut out = [0.0f32; 3];
    for k in 0..3 {
        let bits = pa[k].to_bits() as i32;
        let step = if pa[k] < 0.0 { -of_i[k] } else { of_i[k] };
        let p_i = f32::from_bits(bits.wrapping_add(step) as u32);
        out[k] = if pa[k].abs() < ORIGIN {
            pa[k] + FLOAT_SCALE * na[k]
        } else {
            p_i
        };
    }
    Vec3::from_array(out)
}
