// Closest-hit ray traversal over kiln's flat two-level BVH (src/trace/gpu_layout.rs).
// The layout and this traversal mirror `GpuSceneLayout::closest_hit` on the CPU, which is
// tested equal to the obvhs traversal; `tests/shaders.rs` checks that this file validates
// and that its structs have the byte sizes of the Rust records.
//
// Node: count == 0 -> inner node, children at index and index + 1; count > 0 -> leaf over
// `count` triangles (bottom level) or instances (top level) from `index`.

struct BvhNode {
    min: vec3<f32>,
    count: u32,
    max: vec3<f32>,
    index: u32,
}

struct Triangle {
    // xyz: object-space corner; v0.w holds the mesh triangle index as bits.
    v0: vec4<f32>,
    v1: vec4<f32>,
    v2: vec4<f32>,
}

struct Instance {
    world_from_object: array<vec4<f32>, 3>,
    object_from_world: array<vec4<f32>, 3>,
    blas_root: u32,
    object_id: u32,
    pad0: u32,
    pad1: u32,
}

struct Ray {
    origin: vec3<f32>,
    t_max: f32,
    direction: vec3<f32>,
    pad: f32,
}

struct Hit {
    t: f32,
    object_id: u32,
    triangle: u32,
    // 1 when something was hit.
    valid: u32,
    u: f32,
    v: f32,
    pad0: f32,
    pad1: f32,
}

@group(0) @binding(0) var<storage, read> tlas_nodes: array<BvhNode>;
@group(0) @binding(1) var<storage, read> instances: array<Instance>;
@group(0) @binding(2) var<storage, read> blas_nodes: array<BvhNode>;
@group(0) @binding(3) var<storage, read> triangles: array<Triangle>;
@group(0) @binding(4) var<storage, read> rays: array<Ray>;
@group(0) @binding(5) var<storage, read_write> hits: array<Hit>;

const STACK_SIZE: u32 = 64u;

fn apply_rows(m: array<vec4<f32>, 3>, p: vec3<f32>, w: f32) -> vec3<f32> {
    let h = vec4<f32>(p, w);
    return vec3<f32>(dot(m[0], h), dot(m[1], h), dot(m[2], h));
}

fn safe_inverse(d: vec3<f32>) -> vec3<f32> {
    let big = vec3<f32>(3.4028235e38);
    let tiny = abs(d) < vec3<f32>(1.1754944e-38);
    return select(1.0 / d, select(big, -big, d < vec3<f32>(0.0)), tiny);
}

fn slab(node: BvhNode, o: vec3<f32>, inv: vec3<f32>, t_max: f32) -> bool {
    let t0 = (node.min - o) * inv;
    let t1 = (node.max - o) * inv;
    let lo = min(t0, t1);
    let hi = max(t0, t1);
    let near = max(max(max(lo.x, lo.y), lo.z), 0.0);
    let far = min(min(min(hi.x, hi.y), hi.z), t_max);
    return near <= far;
}

// Möller–Trumbore, as `kiln::trace::intersect_triangle`: returns (t, u, v) or t < 0 on miss.
fn intersect(o: vec3<f32>, d: vec3<f32>, tri: Triangle, t_max: f32) -> vec3<f32> {
    let miss = vec3<f32>(-1.0, 0.0, 0.0);
    let e1 = tri.v1.xyz - tri.v0.xyz;
    let e2 = tri.v2.xyz - tri.v0.xyz;
    let p = cross(d, e2);
    let det = dot(e1, p);
    if (det == 0.0) {
        return miss;
    }
    let inv = 1.0 / det;
    let s = o - tri.v0.xyz;
    let u = dot(s, p) * inv;
    if (u < 0.0 || u > 1.0) {
        return miss;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if (v < 0.0 || u + v > 1.0) {
        return miss;
    }
    let t = dot(e2, q) * inv;
    if (t > 0.0 && t < t_max) {
        return vec3<f32>(t, u, v);
    }
    return miss;
}

fn closest_hit(ray: Ray) -> Hit {
    var best = Hit(ray.t_max, 0u, 0u, 0u, 0.0, 0.0, 0.0, 0.0);
    if (arrayLength(&tlas_nodes) == 0u) {
        return best;
    }
    let inv_w = safe_inverse(ray.direction);
    var top: array<u32, STACK_SIZE>;
    var top_len = 1u;
    top[0] = 0u;
    loop {
        if (top_len == 0u) {
            break;
        }
        top_len -= 1u;
        let node = tlas_nodes[top[top_len]];
        if (!slab(node, ray.origin, inv_w, best.t)) {
            continue;
        }
        if (node.count == 0u) {
            if (top_len + 2u <= STACK_SIZE) {
                top[top_len] = node.index;
                top[top_len + 1u] = node.index + 1u;
                top_len += 2u;
            }
            continue;
        }
        for (var k = node.index; k < node.index + node.count; k += 1u) {
            let inst = instances[k];
            let o = apply_rows(inst.object_from_world, ray.origin, 1.0);
            let d = apply_rows(inst.object_from_world, ray.direction, 0.0);
            let inv = safe_inverse(d);
            var bottom: array<u32, STACK_SIZE>;
            var len = 1u;
            bottom[0] = inst.blas_root;
            loop {
                if (len == 0u) {
                    break;
                }
                len -= 1u;
                let b = blas_nodes[bottom[len]];
                if (!slab(b, o, inv, best.t)) {
                    continue;
                }
                if (b.count == 0u) {
                    if (len + 2u <= STACK_SIZE) {
                        bottom[len] = b.index;
                        bottom[len + 1u] = b.index + 1u;
                        len += 2u;
                    }
                    continue;
                }
                for (var j = b.index; j < b.index + b.count; j += 1u) {
                    let tri = triangles[j];
                    let h = intersect(o, d, tri, best.t);
                    if (h.x > 0.0) {
                        best = Hit(h.x, inst.object_id, bitcast<u32>(tri.v0.w), 1u, h.y, h.z, 0.0, 0.0);
                    }
                }
            }
        }
    }
    return best;
}

@compute @workgroup_size(64)
fn trace_rays(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x >= arrayLength(&rays)) {
        return;
    }
    hits[id.x] = closest_hit(rays[id.x]);
}
