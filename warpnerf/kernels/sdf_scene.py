"""Ground-truth scenes: unions of SDF primitives, sphere traced and Lambertian shaded (pure Warp).

A scene is a ``SdfParts`` struct of flat per-part arrays built from the catalogue
(``Part.packed()``): a type code, two vectors ``v0``, ``v1`` and two scalars ``s`` (layout in
``warpnerf.catalogue.Part.packed``), the colour, the pattern (amplitude, n, frequency; amplitude
0 means none) and the pattern centre.

Primitives (p relative to the centre or to ``a``; all exact Euclidean distances except the
ellipsoid, whose value is the usual bound ``k0 * (k0 - 1) / k1``, k0 = |q / r|, k1 = |q / r^2|):

- sphere ``|q| - r``; rounded box with OUTER half extents h and rounding r:
  ``|max(w, 0)| + min(max_i w_i, 0) - r`` with ``w = |q| - (h - r)``;
- capsule: distance to the segment ab minus r; cylinder (flat caps at a and b): the 2-D box
  distance in (axial, radial) coordinates; torus in the xy plane:
  ``|(sqrt(qx^2 + qy^2) - R, qz)| - r``;
- roundcone (convex hull of the spheres (a, ra) and (b, rb), |ra - rb| < |b - a|): in
  (axial x, radial y) coordinates with L = |b - a|, sin t = (ra - rb) / L, the side line has
  normal n = (sin t, cos t); with ``s = x cos t - y sin t`` the distance is ``|q| - ra`` for
  s < 0, ``|q - (L, 0)| - rb`` for s > L cos t, and ``x sin t + y cos t - ra`` in between.

Union: distance = min over parts; the albedo is that of the part with the smallest distance
(strict <, so ties go to the first part), times ``1 - amplitude * s_hatch`` with
``s_hatch = 0.25 (1 + sin(n phi + f dz)) (1 + sin(n phi - f dz))``, phi = atan2(dy, dx), d = p -
pattern centre.

Sphere tracing (one thread per ray, unit directions): the ray is clipped to the sphere of radius
``bound`` around the origin; from its entry ``t`` steps by the scene distance until the distance
is below ``HIT_EPS`` (a hit), ``t`` leaves the sphere or ``MAX_STEPS`` steps are spent (misses).
Normals are central differences of the union SDF with step ``NORMAL_STEP``, normalised.
Shading: ``rgb = albedo * (AMBIENT + DIFFUSE * max(0, n . l))``; misses get the background
colour and albedo 0. Nothing here is differentiable (``enable_backward=False``).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

SPHERE = wp.constant(0)
ELLIPSOID = wp.constant(1)
BOX = wp.constant(2)
CAPSULE = wp.constant(3)
ROUNDCONE = wp.constant(4)
CYLINDER = wp.constant(5)
TORUS = wp.constant(6)

MAX_STEPS = wp.constant(256)
HIT_EPS = wp.constant(1.0e-4)
NORMAL_STEP = wp.constant(2.0e-4)
AMBIENT = wp.constant(0.35)
DIFFUSE = wp.constant(0.65)


@wp.struct
class SdfParts:
    """One scene's parts as flat arrays of length P, and the tracing bound."""

    codes: wp.array(dtype=wp.int32)
    v0: wp.array(dtype=wp.vec3)
    v1: wp.array(dtype=wp.vec3)
    scalars: wp.array(dtype=wp.vec2)
    colors: wp.array(dtype=wp.vec3)
    patterns: wp.array(dtype=wp.vec3)
    centers: wp.array(dtype=wp.vec3)
    bound: float


@wp.func
def axial_radial(p: wp.vec3, a: wp.vec3, b: wp.vec3):
    """(axial coordinate from a, radial distance, |b - a|) of p for the axis a -> b."""
    ba = b - a
    length = wp.length(ba)
    u = ba / length
    pa = p - a
    x = wp.dot(pa, u)
    return x, wp.length(pa - u * x), length


@wp.func
def sd_ellipsoid(q: wp.vec3, r: wp.vec3) -> float:
    k1 = wp.length(wp.cw_div(q, wp.cw_mul(r, r)))
    if k1 == 0.0:
        return -wp.min(r[0], wp.min(r[1], r[2]))
    k0 = wp.length(wp.cw_div(q, r))
    return k0 * (k0 - 1.0) / k1


@wp.func
def sd_box(q: wp.vec3, half: wp.vec3, rounding: float) -> float:
    inner = half - wp.vec3(rounding)
    w = wp.vec3(wp.abs(q[0]) - inner[0], wp.abs(q[1]) - inner[1], wp.abs(q[2]) - inner[2])
    outside = wp.length(wp.vec3(wp.max(w[0], 0.0), wp.max(w[1], 0.0), wp.max(w[2], 0.0)))
    inside = wp.min(wp.max(w[0], wp.max(w[1], w[2])), 0.0)
    return outside + inside - rounding


@wp.func
def sd_roundcone(p: wp.vec3, a: wp.vec3, b: wp.vec3, ra: float, rb: float) -> float:
    x, y, length = axial_radial(p, a, b)
    sin_t = (ra - rb) / length
    cos_t = wp.sqrt(wp.max(1.0 - sin_t * sin_t, 0.0))
    s = x * cos_t - y * sin_t
    if s < 0.0:
        return wp.sqrt(x * x + y * y) - ra
    if s > length * cos_t:
        return wp.sqrt((x - length) * (x - length) + y * y) - rb
    return x * sin_t + y * cos_t - ra


@wp.func
def sd_cylinder(p: wp.vec3, a: wp.vec3, b: wp.vec3, radius: float) -> float:
    x, y, length = axial_radial(p, a, b)
    dx = wp.abs(x - 0.5 * length) - 0.5 * length
    dy = y - radius
    ox = wp.max(dx, 0.0)
    oy = wp.max(dy, 0.0)
    return wp.sqrt(ox * ox + oy * oy) + wp.min(wp.max(dx, dy), 0.0)


@wp.func
def part_distance(code: int, p: wp.vec3, v0: wp.vec3, v1: wp.vec3, s: wp.vec2) -> float:
    """Signed distance of p to one primitive (code and packing as in the module docstring)."""
    if code == SPHERE:
        return wp.length(p - v0) - s[0]
    if code == ELLIPSOID:
        return sd_ellipsoid(p - v0, v1)
    if code == BOX:
        return sd_box(p - v0, v1, s[0])
    if code == CAPSULE:
        ba = v1 - v0
        h = wp.clamp(wp.dot(p - v0, ba) / wp.dot(ba, ba), 0.0, 1.0)
        return wp.length(p - v0 - ba * h) - s[0]
    if code == ROUNDCONE:
        return sd_roundcone(p, v0, v1, s[0], s[1])
    if code == CYLINDER:
        return sd_cylinder(p, v0, v1, s[0])
    q = p - v0
    ring = wp.sqrt(q[0] * q[0] + q[1] * q[1]) - s[0]
    return wp.sqrt(ring * ring + q[2] * q[2]) - s[1]


@wp.func
def scene_nearest(parts: SdfParts, p: wp.vec3):
    """(union distance, index of the nearest part; ties: the first)."""
    best = wp.float32(1.0e30)
    index = wp.int32(0)
    for i in range(parts.codes.shape[0]):
        d = part_distance(parts.codes[i], p, parts.v0[i], parts.v1[i], parts.scalars[i])
        if d < best:
            best = d
            index = i
    return best, index


@wp.func
def scene_distance(parts: SdfParts, p: wp.vec3) -> float:
    d, i = scene_nearest(parts, p)
    return d


@wp.func
def part_albedo(parts: SdfParts, i: int, p: wp.vec3) -> wp.vec3:
    """Colour of part i at p, with its crosshatch pattern where the amplitude is > 0."""
    color = parts.colors[i]
    pattern = parts.patterns[i]
    if pattern[0] > 0.0:
        d = p - parts.centers[i]
        phi = wp.atan2(d[1], d[0])
        up = 1.0 + wp.sin(pattern[1] * phi + pattern[2] * d[2])
        down = 1.0 + wp.sin(pattern[1] * phi - pattern[2] * d[2])
        color = color * (1.0 - pattern[0] * 0.25 * up * down)
    return color


@wp.func
def scene_normal(parts: SdfParts, p: wp.vec3) -> wp.vec3:
    """Outward unit normal: central differences of the union SDF."""
    h = NORMAL_STEP
    ex = wp.vec3(h, 0.0, 0.0)
    ey = wp.vec3(0.0, h, 0.0)
    ez = wp.vec3(0.0, 0.0, h)
    g = wp.vec3(
        scene_distance(parts, p + ex) - scene_distance(parts, p - ex),
        scene_distance(parts, p + ey) - scene_distance(parts, p - ey),
        scene_distance(parts, p + ez) - scene_distance(parts, p - ez),
    )
    return wp.normalize(g)


@wp.kernel(enable_backward=False)
def trace_rays(
    parts: SdfParts,
    origins: wp.array(dtype=wp.vec3),
    directions: wp.array(dtype=wp.vec3),
    lights: wp.array(dtype=wp.vec3),
    rays_per_image: int,
    ray_offset: int,
    background: wp.vec3,
    rgb: wp.array(dtype=wp.vec3),
    hit: wp.array(dtype=wp.float32),
    albedo: wp.array(dtype=wp.vec3),
):
    """One ray per thread (ray ``tid + ray_offset``): shaded colour, hit flag, albedo."""
    r = wp.tid() + ray_offset
    o = origins[r]
    d = directions[r]
    rgb[r] = background
    hit[r] = 0.0
    albedo[r] = wp.vec3(0.0)
    b = wp.dot(o, d)
    disc = b * b - (wp.dot(o, o) - parts.bound * parts.bound)
    if disc <= 0.0:
        return
    root = wp.sqrt(disc)
    t = wp.max(-b - root, 0.0)
    t_far = -b + root
    for _step in range(MAX_STEPS):
        if t > t_far:
            return
        p = o + d * t
        dist, index = scene_nearest(parts, p)
        if dist < HIT_EPS:
            a = part_albedo(parts, index, p)
            n = scene_normal(parts, p)
            light = lights[r / rays_per_image]
            rgb[r] = a * (AMBIENT + DIFFUSE * wp.max(wp.dot(n, light), 0.0))
            hit[r] = 1.0
            albedo[r] = a
            return
        t = t + dist


@wp.kernel(enable_backward=False)
def query_points(
    parts: SdfParts,
    points: wp.array(dtype=wp.vec3),
    offset: int,
    distance: wp.array(dtype=wp.float32),
    albedo: wp.array(dtype=wp.vec3),
):
    """Union distance and nearest-part albedo (with pattern) at point ``tid + offset``."""
    i = wp.tid() + offset
    p = points[i]
    dist, index = scene_nearest(parts, p)
    distance[i] = dist
    albedo[i] = part_albedo(parts, index, p)
