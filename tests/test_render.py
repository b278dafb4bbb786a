"""envs/render.py: pure-JAX ray-cast camera vs. its own projection, analytic depth and (if an
offscreen GL context works) mujoco.Renderer segmentation/depth on the same inline scene."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.render import Light, RenderSpec, project_points, render, render_data

H = W = 96
CAM_POS = np.array([0.9, -0.3, 0.6])


def _xyaxes(pos, target):
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.concatenate([x, np.cross(z, x)])


XML = f"""
<mujoco>
  <visual><global offwidth="128" offheight="128"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" rgba="0.8 0.8 0.8 1"/>
    <geom name="red_box" type="box" size=".05 .05 .05" pos=".1 -.15 .05" euler="0 0 20" rgba="1 0 0 1"/>
    <geom name="blue_box" type="box" size=".06 .03 .04" pos="-.15 .15 .04" rgba="0 0 1 1" group="1"/>
    <geom name="green_ball" type="sphere" size=".05" pos=".15 .22 .05" rgba="0 1 0 1"/>
    <geom name="yellow_ball" type="sphere" size=".04" pos="-.25 -.2 .04" rgba="1 1 0 1" group="2"/>
    <geom name="capsule" type="capsule" size=".03 .06" pos=".32 .05 .03" euler="90 0 0" rgba="1 0 1 1"/>
    <geom name="cylinder" type="cylinder" size=".04 .05" pos="-.05 -.38 .05" rgba="0 1 1 1"/>
    <geom name="hidden" type="box" size=".2 .2 .2" pos="0 0 .3" group="4"/>
    <geom name="invisible" type="sphere" size=".1" pos="0 .3 .3" rgba="1 1 1 0"/>
    <body name="mover" pos="0 0 0.2">
      <freejoint/>
      <geom name="mover" type="sphere" size=".03" rgba="1 .5 0 1"/>
      <site name="s" size=".1"/>
    </body>
    <camera name="front" pos="{' '.join(map(str, CAM_POS))}"
            xyaxes="{' '.join(f'{v:.6f}' for v in _xyaxes(CAM_POS, np.array([0.0, 0.0, 0.05])))}" fovy="50"/>
    <camera name="other" pos="0 0 1"/>
  </worldbody>
</mujoco>
"""
COMPACT = ["red_box", "blue_box", "green_ball", "yellow_ball", "capsule", "cylinder", "mover"]


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    spec = RenderSpec.from_model(m, camera="front", height=H, width=W)
    return m, d, spec


@pytest.fixture(scope="module")
def rend(scene):
    """One jitted single-state render (all optional arrays always passed: one compile)."""
    m, _, spec = scene
    f = jax.jit(lambda xp, xm, cp, cm, rgba, size, light: render(spec, xp, xm, cp, cm, rgba, size, light))
    rgba0 = np.zeros((m.ngeom, 4), np.float32)
    rgba0[spec.geom_ids] = spec.geom_rgba

    def call(d, rgba=rgba0, size=m.geom_size, light=Light()):
        out = f(d.geom_xpos, d.geom_xmat, d.cam_xpos[spec.camera_id], d.cam_xmat[spec.camera_id],
                rgba, size, jax.tree.map(jnp.asarray, light))
        return {k: np.asarray(v) for k, v in out.items()}

    return call


def gid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def centroids(seg, ids):
    """{geom id: (col, row) mean pixel index} for ids present in the (H,W) id image."""
    out = {}
    for g in ids:
        r, c = np.nonzero(seg == g)
        if r.size:
            out[g] = np.array([c.mean(), r.mean()])
    return out


def test_spec(scene):
    m, _, spec = scene
    assert spec.camera_id == 0 and spec.fovy == 50.0 and (spec.height, spec.width) == (H, W)
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in spec.geom_ids}
    assert names == {"floor", *COMPACT}  # group 4 and alpha-0 geoms dropped
    assert np.all(np.diff(spec.geom_type) >= 0)  # grouped by type
    assert isinstance(spec.geom_ids, np.ndarray) and hash(spec)


def test_outputs_and_centroids(scene, rend):
    m, d, spec = scene
    out = rend(d)
    assert out["rgb"].shape == (H, W, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (H, W) and out["depth"].dtype == np.float32
    assert out["geom"].shape == (H, W) and out["geom"].dtype == np.int32
    assert np.isfinite(out["depth"]).all() and (out["depth"] >= spec.znear).all()
    assert set(np.unique(out["geom"])) <= set(spec.geom_ids.tolist()) | {-1}
    assert (out["geom"] == -1).any() and (out["geom"] == gid(m, "floor")).any()
    assert np.allclose(out["depth"][out["geom"] == -1], spec.zfar)
    ids = [gid(m, n) for n in COMPACT]
    cen = centroids(out["geom"], ids)
    proj = np.asarray(project_points(spec, d.geom_xpos[ids], d.cam_xpos[0], d.cam_xmat[0]))
    for name, g, p in zip(COMPACT, ids, proj):
        assert g in cen, name
        assert np.abs(cen[g] - p).max() < 2.0, (name, cen[g], p)
        # object colour dominates its pixels (shading only scales it)
        px = out["rgb"][out["geom"] == g].astype(float).mean(0)
        want = spec.geom_rgba[list(spec.geom_ids).index(g), :3]
        assert np.allclose(px / px.max(), want / want.max(), atol=0.05), (name, px)


def test_box_face_depth(scene, rend):
    """Pixel at the projected centre of blue_box's +x face (faces the camera): depth = analytic
    ray-plane distance along the camera axis."""
    m, d, spec = scene
    g = gid(m, "blue_box")
    face_c = d.geom_xpos[g] + np.array([m.geom_size[g][0], 0, 0])
    col, row = np.round(np.asarray(project_points(spec, face_c[None], d.cam_xpos[0], d.cam_xmat[0]))[0]).astype(int)
    out = rend(d)
    assert out["geom"][row, col] == g
    f = 0.5 * H / np.tan(np.deg2rad(50) / 2)
    ray = d.cam_xmat[0].reshape(3, 3) @ np.array([(col + 0.5 - W / 2) / f, (H / 2 - row - 0.5) / f, -1.0])
    t = (face_c[0] - d.cam_xpos[0][0]) / ray[0]  # plane x = face_c.x; t = depth since ray_cam.z = -1
    assert abs(out["depth"][row, col] - t) < 1e-4
    assert abs(t - (-(d.cam_xmat[0].reshape(3, 3).T @ (face_c - d.cam_xpos[0]))[2])) < 0.01


def test_overrides_and_light(scene, rend):
    m, d, spec = scene
    g = gid(m, "green_ball")
    base = rend(d)
    size = m.geom_size.copy()
    size[g, 0] *= 1.5
    rgba = np.zeros((m.ngeom, 4), np.float32)
    rgba[spec.geom_ids] = spec.geom_rgba
    rgba[g] = (0, 0, 1, 1)
    out = rend(d, rgba=rgba, size=size)
    assert (out["geom"] == g).sum() > 1.8 * (base["geom"] == g).sum()
    px = out["rgb"][out["geom"] == g].astype(int)
    assert (px[:, 2] > 0).all() and (px[:, :2] == 0).all()
    dark = rend(d, light=Light(ambient=0.0, diffuse=0.0, gain=(1.0, 1.0, 1.0), background=(0.0, 0.0, 0.0)))
    assert dark["rgb"].max() == 0
    np.testing.assert_array_equal(dark["geom"], base["geom"])


def _states(m, n):
    out = []
    for i in range(n):
        d = mujoco.MjData(m)
        d.qpos[:3] = (0.05 * i - 0.1, 0.1 * i - 0.1, 0.1 + 0.02 * i)
        mujoco.mj_forward(m, d)
        out.append(d)
    return out


def test_vmap_matches_single(scene, rend):
    m, _, spec = scene
    states = _states(m, 3)
    lights = Light(direction=jnp.array([[0.3, 0, -1], [0, 0.5, -1], [-0.2, 0.1, -1.0]]),
                   ambient=jnp.array([0.2, 0.3, 0.4]), diffuse=jnp.array([0.8, 0.6, 0.5]),
                   gain=jnp.array([[1, 1, 1], [1.1, 0.9, 1], [0.9, 1, 1.1]]),
                   background=jnp.ones((3, 3)) * 0.5)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[{"geom_xpos": s.geom_xpos, "geom_xmat": s.geom_xmat,
                                                     "cam_xpos": s.cam_xpos, "cam_xmat": s.cam_xmat}
                                                    for s in states])

    class D:  # render_data accepts anything with the four attributes
        def __init__(self, x):
            self.__dict__.update(x)

    out = jax.jit(jax.vmap(lambda x, lt: render_data(spec, D(x), light=lt)))(batch, lights)
    assert out["rgb"].shape == (3, H, W, 3) and not np.isnan(np.asarray(out["depth"])).any()
    for i, s in enumerate(states):
        one = rend(s, light=jax.tree.map(lambda x: x[i], lights))
        np.testing.assert_array_equal(np.asarray(out["geom"][i]), one["geom"])
        np.testing.assert_allclose(np.asarray(out["depth"][i]), one["depth"], rtol=2e-6)
        assert np.abs(np.asarray(out["rgb"][i]).astype(int) - one["rgb"]).max() <= 1
    assert not np.array_equal(np.asarray(out["geom"][0]), np.asarray(out["geom"][2]))  # states differ


def test_errors(scene):
    m, d, spec = scene
    with pytest.raises(ValueError, match=r"camera='nope'.*\['front', 'other'\]"):
        RenderSpec.from_model(m, camera="nope")
    for bad in (15, 513, 64.0):
        with pytest.raises(ValueError, match=r"height=.*\[16, 512\]"):
            RenderSpec.from_model(m, height=bad)
    with pytest.raises(ValueError, match=r"width=0"):
        RenderSpec.from_model(m, width=0)
    with pytest.raises(ValueError, match=r"geom_groups"):
        RenderSpec.from_model(m, geom_groups=(7,))
    m2 = mujoco.MjModel.from_xml_string(XML.replace('type="cylinder" size=".04 .05"', 'type="ellipsoid" size=".04 .05 .03"'))
    with pytest.raises(ValueError, match=r"'cylinder'.*ELLIPSOID"):
        RenderSpec.from_model(m2)
    with pytest.raises(ValueError, match=r"geom_xpos.shape=\(3,\)"):
        render(spec, d.geom_xpos[0], d.geom_xmat, d.cam_xpos[0], d.cam_xmat[0])


_GL_SCRIPT = """
import sys, numpy as np, mujoco
m = mujoco.MjModel.from_xml_string(open(sys.argv[1]).read())
d = mujoco.MjData(m); mujoco.mj_forward(m, d)
opt = mujoco.MjvOption(); opt.geomgroup[:] = [1, 1, 1, 1, 0, 0]; opt.sitegroup[:] = 0
r = mujoco.Renderer(m, int(sys.argv[3]), int(sys.argv[4]))
r.enable_segmentation_rendering(); r.update_scene(d, "front", scene_option=opt); seg = r.render()
r.disable_segmentation_rendering(); r.enable_depth_rendering(); r.update_scene(d, "front", scene_option=opt)
np.savez(sys.argv[2], seg=seg, depth=r.render())
"""


def _gl_render(tmp_path):
    """Run mujoco.Renderer in a subprocess (EGL, then OSMesa); None + reasons if neither works."""
    xml = tmp_path / "scene.xml"
    xml.write_text(XML)
    reasons = []
    for backend in ("egl", "osmesa"):
        out = tmp_path / f"gl_{backend}.npz"
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        try:
            p = subprocess.run([sys.executable, "-c", _GL_SCRIPT, str(xml), str(out), str(H), str(W)],
                               env=env, capture_output=True, text=True, timeout=60)
        except subprocess.TimeoutExpired:
            reasons.append(f"{backend}: timeout")
            continue
        if p.returncode == 0:
            return np.load(out), backend
        reasons.append(f"{backend}: " + (p.stderr.strip().splitlines() or ["rc %d" % p.returncode])[-1])
    return None, "; ".join(reasons)


def test_against_mujoco_renderer(scene, rend, tmp_path):
    m, d, spec = scene
    gl, info = _gl_render(tmp_path)
    if gl is None:
        pytest.skip(f"no offscreen GL context: {info}")
    seg = np.where(gl["seg"][..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), gl["seg"][..., 0], -1)
    out = rend(d)
    ids = [gid(m, n) for n in COMPACT]
    ours, theirs = centroids(out["geom"], ids), centroids(seg, ids)
    for name, g in zip(COMPACT, ids):
        assert g in theirs, (info, name)
        assert np.abs(ours[g] - theirs[g]).max() < 1.0, (info, name, ours[g], theirs[g])
    agree = out["geom"] == seg
    assert agree.mean() > 0.99, (info, agree.mean())
    both = agree & (seg >= 0)
    assert np.median(np.abs(out["depth"][both] - gl["depth"][both])) < 1e-3, info


def test_non_square(scene):
    """Square pixels, horizontal extent from the aspect ratio: centroid still matches the projection."""
    m, d, _ = scene
    spec = RenderSpec.from_model(m, camera="front", height=32, width=48)
    out = jax.jit(lambda *a: render(spec, *a))(d.geom_xpos, d.geom_xmat, d.cam_xpos[0], d.cam_xmat[0])
    g = gid(m, "red_box")
    cen = centroids(np.asarray(out["geom"]), [g])[g]
    p = np.asarray(project_points(spec, d.geom_xpos[g][None], d.cam_xpos[0], d.cam_xmat[0]))[0]
    assert out["rgb"].shape == (32, 48, 3) and np.abs(cen - p).max() < 1.0, (cen, p)
