"""Batched fixed-camera renderer in pure JAX: analytic ray casting of primitive MuJoCo geoms.

No OpenGL: runs under ``jit``/``vmap`` on CPU and GPU alike. Camera model as MuJoCo's: the columns of
``cam_xmat`` are the camera's x (right), y (up) and z axes, the camera looks along -z, ``fovy`` is the
vertical field of view in degrees, pixels are square, row 0 is the top of the image (as
``mujoco.Renderer.render()`` returns it) and pixel centres sit at +0.5. Depth is MuJoCo's: the distance
along the camera's -z axis (not the ray length), ``zfar`` for misses; geoms closer than ``znear`` are
clipped (``znear``/``zfar`` = ``model.vis.map`` times ``model.stat.extent``, as MuJoCo's renderer).

Supported geoms (mjtGeom): plane (0, finite rectangle of half sizes size[0:2], 0 = infinite; seen
from its +z side only), sphere (2), capsule (3), cylinder (5), box (6). Colour: geom rgba, or material
rgba (times the mean colour of its RGB texture) where the geom has a material and the default rgba,
as MuJoCo does; alpha is ignored (geoms with alpha 0 are not rendered). Shading: ambient + Lambert
diffuse of one directional light, times a per-channel gain; no shadows, no specular.

Typical use::

    spec = RenderSpec.from_model(model, camera="front", height=64, width=64)
    obs = jax.vmap(lambda d: render_data(spec, d))(batched_mjx_data)   # rgb (B,64,64,3) uint8
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

PLANE, SPHERE, CAPSULE, CYLINDER, BOX = 0, 2, 3, 5, 6
_TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", CYLINDER: "cylinder", BOX: "box"}
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's internal geom rgba default (material colour then wins)
_EPS = 1e-9
_HI = jax.lax.Precision.HIGHEST  # full float32 rotations (no TF32 on GPU)


class Light(NamedTuple):
    """Shading parameters (all may be traced / vmapped for domain randomisation).

    direction (3,): direction the light travels, world frame (need not be normalised);
    ambient, diffuse: scalars; gain (3,): per-channel colour gain applied to the shaded colour;
    background (3,): RGB in [0, 1] of pixels that hit nothing.
    """

    direction: jax.Array = (0.3, 0.0, -1.0)
    ambient: jax.Array = 0.35
    diffuse: jax.Array = 0.65
    gain: jax.Array = (1.0, 1.0, 1.0)
    background: jax.Array = (0.62, 0.66, 0.70)


@dataclass(frozen=True, eq=False)  # identity hash: usable as a static jit argument
class RenderSpec:
    """Static render structure, built once per model with :meth:`from_model`.

    Geoms are sorted by type so each type is intersected by one vectorised call.
    geom_ids (G,) int: MuJoCo geom ids; geom_type (G,) int; geom_size (G,3) and geom_rgba (G,4)
    float32 defaults; ngeom: model.ngeom (length expected of the full per-geom input arrays).
    """

    camera: str
    camera_id: int
    fovy: float
    height: int
    width: int
    znear: float
    zfar: float
    ngeom: int
    geom_ids: np.ndarray
    geom_type: np.ndarray
    geom_size: np.ndarray
    geom_rgba: np.ndarray

    @classmethod
    def from_model(cls, model: mujoco.MjModel, camera: str | int = "front", height: int = 96,
                   width: int = 96, geom_groups=(0, 1, 2, 3)) -> "RenderSpec":
        for field, value in (("height", height), ("width", width)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or not 16 <= value <= 512:
                raise ValueError(f"RenderSpec.{field}={value!r}: expected an int in [16, 512]")
        cam_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        if isinstance(camera, (int, np.integer)) and not isinstance(camera, bool):
            if not 0 <= camera < model.ncam:
                raise ValueError(f"RenderSpec.camera={camera!r}: expected a camera id in [0, {model.ncam})")
            cam_id = int(camera)
        else:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, str(camera))
            if cam_id < 0:
                raise ValueError(f"RenderSpec.camera={camera!r}: unknown camera; expected one of {cam_names}")
        if model.cam_projection[cam_id] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
            raise ValueError(f"RenderSpec.camera={camera!r}: orthographic cameras are not supported; "
                             "expected a perspective camera")
        if np.any(model.cam_sensorsize[cam_id] > 0):
            raise ValueError(f"RenderSpec.camera={camera!r}: cameras defined by sensorsize/focal are not "
                             "supported; expected one defined by fovy")
        groups = np.asarray(geom_groups, dtype=int).reshape(-1)
        if groups.size == 0 or np.any((groups < 0) | (groups > 5)):
            raise ValueError(f"RenderSpec.geom_groups={geom_groups!r}: expected a non-empty tuple of ints in [0, 5]")

        rgba = _effective_rgba(model)
        picked = np.flatnonzero(np.isin(model.geom_group, groups) & (rgba[:, 3] > 0))
        for g in picked:
            if int(model.geom_type[g]) not in _TYPE_NAMES:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"<unnamed #{g}>"
                raise ValueError(f"geom {name!r} (id {g}) has type {mujoco.mjtGeom(model.geom_type[g]).name}: "
                                 f"expected one of {sorted(_TYPE_NAMES.values())} (or exclude its group)")
        if picked.size == 0:
            raise ValueError(f"RenderSpec.geom_groups={geom_groups!r}: no visible geom in these groups")
        picked = picked[np.argsort(model.geom_type[picked], kind="stable")]
        extent = float(model.stat.extent)
        return cls(camera=cam_names[cam_id] or str(cam_id), camera_id=cam_id, fovy=float(model.cam_fovy[cam_id]),
                   height=int(height), width=int(width), znear=float(model.vis.map.znear) * extent,
                   zfar=float(model.vis.map.zfar) * extent, ngeom=int(model.ngeom), geom_ids=picked.astype(np.int32),
                   geom_type=model.geom_type[picked].astype(np.int32),
                   geom_size=model.geom_size[picked].astype(np.float32), geom_rgba=rgba[picked])


def _effective_rgba(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,4) float32 colour as MuJoCo picks it: material (x mean RGB texture) if rgba is the default."""
    rgba = model.geom_rgba.astype(np.float64).copy()
    use_mat = (model.geom_matid >= 0) & np.all(np.isclose(rgba, _DEFAULT_RGBA), axis=1)
    for g in np.flatnonzero(use_mat):
        mat = model.geom_matid[g]
        rgba[g] = model.mat_rgba[mat]
        tex = model.mat_texid[mat, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]
        if tex >= 0 and model.tex_nchannel[tex] >= 3:
            n, c = model.tex_width[tex] * model.tex_height[tex], model.tex_nchannel[tex]
            data = model.tex_data[model.tex_adr[tex]: model.tex_adr[tex] + n * c].reshape(n, c)
            rgba[g, :3] *= data[:, :3].mean(axis=0) / 255.0
    return rgba.astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# Ray-geom intersections in the geom's local frame. o (...,3) origin, d (...,3) direction (any length),
# s (...,3) geom size; all broadcast. Return t (...) with hit point o + t d (inf on miss or t <= near)
# and the local outward unit normal n (...,3).
# ---------------------------------------------------------------------------------------------------

def _first_root(o, d, r, near):
    """Entry t of the ray o + t d (vectors along the last axis) into the ball |x| <= r; inf if it
    misses or t <= near. Discriminant from the ray's closest approach (accurate in float32)."""
    a = jnp.maximum((d * d).sum(-1), _EPS)
    t_mid = -(o * d).sum(-1) / a
    closest = o + t_mid[..., None] * d
    disc = r * r - (closest * closest).sum(-1)
    t = t_mid - jnp.sqrt(jnp.maximum(disc, 0.0) / a)
    return jnp.where((disc >= 0.0) & (t > near), t, jnp.inf)


def _nearest(*ts):
    """Elementwise min over candidate t's and the index of the winner."""
    t = jnp.stack(ts, axis=-1)
    return t.min(axis=-1), t.argmin(axis=-1)


def hit_plane(o, d, s, near=0.0):
    """Finite plane |x|<=s0, |y|<=s1 at z=0 (s0 or s1 = 0: unbounded), hit from its +z side only."""
    dz = jnp.minimum(d[..., 2], -_EPS)
    t = -o[..., 2] / dz
    p = o + t[..., None] * d
    half = [jnp.where(s[..., i] > 0, s[..., i], jnp.inf) for i in (0, 1)]
    ok = (d[..., 2] < 0) & (t > near) & (jnp.abs(p[..., 0]) <= half[0]) & (jnp.abs(p[..., 1]) <= half[1])
    return jnp.where(ok, t, jnp.inf), jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), p.shape)


def hit_sphere(o, d, s, near=0.0):
    """Sphere of radius s0 at the origin."""
    r = s[..., 0]
    t = _first_root(o, d, r, near)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[..., None] * d
    return t, p / jnp.maximum(r, _EPS)[..., None]


def _hit_tube(o, d, r, h, near):
    """Side of the cylinder x^2+y^2=r^2, |z|<=h: t and hit point."""
    t = _first_root(o[..., :2], d[..., :2], r, near)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[..., None] * d
    return jnp.where(jnp.abs(p[..., 2]) <= h, t, jnp.inf), p


def hit_capsule(o, d, s, near=0.0):
    """Capsule of radius s0, half-length s1 along z: tube side + two sphere caps (union: min of entries)."""
    r, h = s[..., 0], s[..., 1]
    cap = jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), h], axis=-1)
    t_side, _ = _hit_tube(o, d, r, h, near)
    t_top, _ = hit_sphere(o - cap, d, s, near)
    t_bot, _ = hit_sphere(o + cap, d, s, near)
    t, _ = _nearest(t_side, t_top, t_bot)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0)[..., None] * d
    n = p.at[..., 2].add(-jnp.clip(p[..., 2], -h, h))  # p minus its nearest point on the segment
    return t, n / jnp.maximum(r, _EPS)[..., None]


def hit_cylinder(o, d, s, near=0.0):
    """Cylinder of radius s0, half-length s1 along z: side + two flat discs."""
    r, h = s[..., 0], s[..., 1]
    t_side, p_side = _hit_tube(o, d, r, h, near)
    dz = jnp.where(jnp.abs(d[..., 2]) < _EPS, _EPS, d[..., 2])
    discs = []
    for sign in (1.0, -1.0):
        t = (sign * h - o[..., 2]) / dz
        p = o + t[..., None] * d
        ok = (t > near) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r)
        discs.append(jnp.where(ok, t, jnp.inf))
    t, which = _nearest(t_side, *discs)
    side_n = p_side * jnp.array([1.0, 1.0, 0.0]) / jnp.maximum(r, _EPS)[..., None]
    z = jnp.array([0.0, 0.0, 1.0])
    n = jnp.where((which == 0)[..., None], side_n, jnp.where((which == 1)[..., None], z, -z))
    return t, n


def hit_box(o, d, s, near=0.0):
    """Box of half sizes s (slab method)."""
    d = jnp.where(jnp.abs(d) < _EPS, _EPS, d)
    t1, t2 = (-s - o) / d, (s - o) / d
    t_in = jnp.minimum(t1, t2)
    t_enter, t_exit = t_in.max(-1), jnp.maximum(t1, t2).min(-1)
    ok = (t_enter <= t_exit) & (t_enter > near)
    axis = jax.nn.one_hot(t_in.argmax(-1), 3, dtype=o.dtype)
    return jnp.where(ok, t_enter, jnp.inf), -jnp.sign(d) * axis


_HIT = {PLANE: hit_plane, SPHERE: hit_sphere, CAPSULE: hit_capsule, CYLINDER: hit_cylinder, BOX: hit_box}


# ---------------------------------------------------------------------------------------------------

def _check(name, x, shapes):
    x = jnp.asarray(x, jnp.float32)
    if x.shape not in shapes:
        raise ValueError(f"{name}.shape={x.shape}: expected one of {shapes} (per episode; vmap for a batch)")
    return x


def camera_rays(spec: RenderSpec, cam_xmat) -> jax.Array:
    """(H*W,3) world-frame ray directions, scaled so that depth along the camera's -z equals the ray t."""
    f = 0.5 * spec.height / np.tan(np.deg2rad(spec.fovy) / 2)  # focal length in pixels
    col = (np.arange(spec.width) + 0.5 - spec.width / 2) / f
    row = (spec.height / 2 - np.arange(spec.height) - 0.5) / f
    x, y = np.meshgrid(col, row)  # (H,W), row 0 = top
    d_cam = np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3).astype(np.float32)
    return jnp.matmul(d_cam, jnp.reshape(cam_xmat, (3, 3)).T, precision=_HI)


def render(spec: RenderSpec, geom_xpos, geom_xmat, cam_xpos, cam_xmat, geom_rgba=None, geom_size=None,
           light: Light | dict | None = None) -> dict:
    """Render one state. Per-episode inputs (vmap for a batch), full model-sized arrays:

    geom_xpos (ngeom,3), geom_xmat (ngeom,3,3) or (ngeom,9), cam_xpos (3,), cam_xmat (3,3) or (9,);
    optional overrides geom_rgba (ngeom,4), geom_size (ngeom,3); light: :class:`Light` or a dict of
    some of its fields. Returns dict(rgb=(H,W,3) uint8, depth=(H,W) float32 [m, along the camera's -z,
    zfar on miss], geom=(H,W) int32 MuJoCo geom id or -1).
    """
    n = spec.ngeom
    ids = spec.geom_ids
    xpos = _check("geom_xpos", geom_xpos, [(n, 3)])[ids]
    xmat = _check("geom_xmat", geom_xmat, [(n, 3, 3), (n, 9)]).reshape(n, 3, 3)[ids]
    cam_pos = _check("cam_xpos", cam_xpos, [(3,)])
    cam_mat = _check("cam_xmat", cam_xmat, [(3, 3), (9,)]).reshape(3, 3)
    rgba = jnp.asarray(spec.geom_rgba) if geom_rgba is None else _check("geom_rgba", geom_rgba, [(n, 4)])[ids]
    size = jnp.asarray(spec.geom_size) if geom_size is None else _check("geom_size", geom_size, [(n, 3)])[ids]
    light = Light(**light) if isinstance(light, dict) else (light or Light())

    d_world = camera_rays(spec, cam_mat)                                      # (P,3)
    o_local = jnp.einsum("gji,gj->gi", xmat, cam_pos - xpos, precision=_HI)   # (G,3) = R^T (o - p)
    d_local = jnp.einsum("gji,pj->pgi", xmat, d_world, precision=_HI)         # (P,G,3)

    best_t = jnp.full(d_world.shape[:1], jnp.inf)
    best_g = jnp.zeros(d_world.shape[:1], jnp.int32)  # index into spec.geom_ids
    best_n = jnp.zeros_like(d_world)                  # local normal of the winner
    for typ in np.unique(spec.geom_type):             # trace-time branch over types, not per pixel
        sl = np.flatnonzero(spec.geom_type == typ)
        hit_fn = _HIT[int(typ)]
        t, _ = hit_fn(o_local[sl], d_local[:, sl], size[sl], spec.znear)       # (P,Gk); normals unused
        k = t.argmin(axis=1)
        dk = jnp.where((k[:, None] == np.arange(sl.size))[..., None], d_local[:, sl], 0.0).sum(1)  # (P,3)
        tk, nk = hit_fn(o_local[sl][k], dk, size[sl][k], spec.znear)          # winner only: (P,), (P,3)
        closer = tk < best_t
        best_t = jnp.where(closer, tk, best_t)
        best_g = jnp.where(closer, sl[0] + k, best_g)
        best_n = jnp.where(closer[:, None], nk, best_n)

    hit = best_t < spec.zfar
    normal = jnp.einsum("pij,pj->pi", xmat[best_g], best_n, precision=_HI)   # world frame
    to_light = -jnp.asarray(light.direction, jnp.float32)
    to_light = to_light / jnp.maximum(jnp.linalg.norm(to_light), _EPS)
    shade = light.ambient + light.diffuse * jnp.maximum(normal @ to_light, 0.0)
    colour = rgba[best_g, :3] * shade[:, None] * jnp.asarray(light.gain, jnp.float32)
    colour = jnp.where(hit[:, None], colour, jnp.asarray(light.background, jnp.float32))
    hw = (spec.height, spec.width)
    return dict(
        rgb=jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8).reshape(*hw, 3),
        depth=jnp.where(hit, best_t, spec.zfar).astype(jnp.float32).reshape(hw),
        geom=jnp.where(hit, jnp.asarray(ids)[best_g], -1).astype(jnp.int32).reshape(hw),
    )


def render_data(spec: RenderSpec, data, **kw) -> dict:
    """:func:`render` from an mjx.Data / mujoco.MjData (anything with geom_xpos, geom_xmat, cam_xpos,
    cam_xmat), using spec's camera. Keyword arguments go to :func:`render`."""
    c = spec.camera_id
    return render(spec, data.geom_xpos, data.geom_xmat, data.cam_xpos[c], data.cam_xmat[c], **kw)


def project_points(spec: RenderSpec, points, cam_xpos, cam_xmat) -> jax.Array:
    """(N,3) world points -> (N,2) float (col, row) in pixel-index units (pixel (r, c) has its centre at
    (c, r); row 0 = top), same camera model as :func:`render`. Points not in front of the camera: nan."""
    p_cam = jnp.matmul(jnp.asarray(points, jnp.float32) - jnp.asarray(cam_xpos, jnp.float32),
                       jnp.reshape(jnp.asarray(cam_xmat, jnp.float32), (3, 3)), precision=_HI)  # R^T (p - o)
    f = 0.5 * spec.height / np.tan(np.deg2rad(spec.fovy) / 2)
    depth = -p_cam[:, 2]
    safe = jnp.where(depth > 0, depth, 1.0)
    col = spec.width / 2 + f * p_cam[:, 0] / safe - 0.5
    row = spec.height / 2 - f * p_cam[:, 1] / safe - 0.5
    return jnp.where((depth > 0)[:, None], jnp.stack([col, row], axis=-1), jnp.nan)
