"""A shader-ball scene for a Smits material: mesh, floor, dome and key light, camera (``make demo``).

:func:`shader_ball_stage` writes a small ``.usda`` (Y up, defaultPrim ``/ShaderBall``, 1 unit = 10 cm)
that the tracer (:func:`usdsmits.trace.integrator.render`) and usdview both open:

* ``/ShaderBall/Ball``: a UV sphere of radius 1 with an inset groove ring a little above the equator
  (a surface of revolution around +Y; vertex normals from the profile, ``st`` per vertex wrapping the
  ball twice around and once from pole to pole, as the analytic preview spheres do), bound to the
  material;
* ``/ShaderBall/Pedestal``: a short bevelled cylinder under the ball (dark satin material);
* ``/ShaderBall/Floor``: a large plane at y = 0 (gray, diffuse only);
* ``/ShaderBall/Looks``: the three Smits materials (the ball's through
  :func:`usdsmits.usd.material.write_material`, which re-anchors relative texture paths to the
  written file's folder);
* ``/ShaderBall/Lights/Sky``: a DomeLight textured with a small lat-long sky EXR written beside the
  scene (``sky.exr``: the blue zenith and bright horizon of :func:`usdsmits.preview.sky`, a neutral
  gray ground);
  ``/ShaderBall/Lights/Key``: a DistantLight (angle 8 degrees, normalized: intensity = illuminance)
  from the upper left front, the direction of the preview's :data:`usdsmits.preview.KEY_LIGHT`;
* ``/ShaderBall/Camera``: a 50 mm camera framing ball and pedestal.

Files are written under a temporary name in the target folder and renamed into place.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["shader_ball_stage", "shader_ball_mesh", "write_sky", "BALL_PATH", "LOOKS_PATH"]

BALL_PATH = "/ShaderBall/Ball"
LOOKS_PATH = "/ShaderBall/Looks"

#: Ball centre (the ball has radius 1) and the pedestal it sits in.
BALL_CENTER = np.array([0.0, 1.12, 0.0])
PEDESTAL_RADIUS = 0.62
PEDESTAL_HEIGHT = 0.2
#: Toward the key light (world), the preview's key light direction (camera on +Z looking at -Z).
KEY_DIRECTION = np.array([-0.45, 0.55, 0.70])
#: Groove ring: latitude band (degrees), depth (fraction of the radius), edge width (degrees).
GROOVE = (14.0, 24.0, 0.045, 1.2)

#: Radiance of the sky below the horizon (what the camera sees past the floor's edge).
GROUND = (0.3, 0.3, 0.31)
_FLOOR = dict(color=(0.3, 0.3, 0.3), roughness=1.0, specular_scale=0.0, reflection_scale=0.0)
_PEDESTAL = dict(color=(0.04, 0.04, 0.045), roughness=0.35)


# ----------------------------------------------------------------------------------------------
# geometry (numpy): surfaces of revolution around +Y

def _revolve(r, y, nr, ny, v, segments, u_repeat=1.0):
    """Revolve a profile (r, y) with profile normals (nr, ny) and texture v around +Y.

    Returns points (P, 3), normals (P, 3), st (P, 2) and triangles (T, 3), counter-clockwise seen from
    outside.  The seam column is duplicated (its own st); rings of radius 0 make triangle fans
    (no degenerate triangles)."""
    r, y, nr, ny, v = (np.asarray(a, np.float64) for a in (r, y, nr, ny, v))
    rows, cols = len(r), segments + 1
    phi = np.linspace(0.0, 2.0 * np.pi, cols)
    s, c = np.sin(phi), np.cos(phi)
    # x = r sin(phi), z = r cos(phi): phi = 0 faces +Z (the camera), u grows toward +X
    pts = np.stack([r[:, None] * s, np.broadcast_to(y[:, None], (rows, cols)), r[:, None] * c], axis=-1)
    nrm = np.stack([nr[:, None] * s, np.broadcast_to(ny[:, None], (rows, cols)), nr[:, None] * c], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    st = np.stack([np.broadcast_to(phi[None, :] / (2 * np.pi) * u_repeat, (rows, cols)),
                   np.broadcast_to(v[:, None], (rows, cols))], axis=-1)
    idx = np.arange(rows * cols).reshape(rows, cols)
    tris = []
    for j in range(rows - 1):
        a, b = idx[j, :-1], idx[j, 1:]            # lower ring
        cc, d = idx[j + 1, :-1], idx[j + 1, 1:]   # upper ring
        # outward winding for a profile going up (y increasing along the outside)
        if r[j] > 1e-12:
            tris.append(np.stack([a, b, cc], axis=1))
        if r[j + 1] > 1e-12:
            tris.append(np.stack([b, d, cc], axis=1))
    tris = np.concatenate(tris)
    return pts.reshape(-1, 3), nrm.reshape(-1, 3), st.reshape(-1, 2), tris


def _merge(pieces):
    pts, nrm, st, tris, off = [], [], [], [], 0
    for p, n, s, t in pieces:
        pts.append(p)
        nrm.append(n)
        st.append(s)
        tris.append(t + off)
        off += len(p)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(st), np.concatenate(tris)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def shader_ball_mesh(segments=96, rows=100):
    """The ball: points, normals, st, triangles (radius 1, centred at the origin).

    A sphere whose radius dips by ``GROOVE[2]`` in a latitude band (smooth edges): the inset ring.
    ``st``: u wraps twice around, growing toward +X on the side facing +Z (the camera), with the
    seam column at the back (-Z); v from the south pole (0) to the north pole (1), as the analytic
    preview spheres have them.  About ``2 * segments * (rows + 16)`` triangles."""
    lat0, lat1, depth, edge = GROOVE
    lat = np.linspace(-90.0, 90.0, rows + 1)
    dense = np.concatenate([np.linspace(lat0 - edge, lat0 + edge, 9), np.linspace(lat1 - edge, lat1 + edge, 9)])
    lat = np.unique(np.round(np.concatenate([lat, dense]), 6))
    th = np.radians(lat)

    def radius(t):
        d = np.degrees(t)
        return 1.0 - depth * (_smoothstep(lat0 - edge, lat0 + edge, d) - _smoothstep(lat1 - edge, lat1 + edge, d))

    rad = radius(th)
    h = 1e-5
    drad = (radius(th + h) - radius(th - h)) / (2 * h)
    r = rad * np.cos(th)
    y = rad * np.sin(th)
    dr = drad * np.cos(th) - rad * np.sin(th)
    dy = drad * np.sin(th) + rad * np.cos(th)
    nr, ny = dy, -dr                                 # profile tangent rotated outward
    r[0] = r[-1] = 0.0
    nr[0], ny[0], nr[-1], ny[-1] = 0.0, -1.0, 0.0, 1.0
    v = (th + np.pi / 2) / np.pi
    # revolve from +Z, then turn the ball half a turn so that the seam faces away from the camera
    p, n, s, t = _revolve(r, y, nr, ny, v, segments, u_repeat=2.0)
    rot = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])   # 180 degrees around Y (keeps winding)
    return p @ rot, n @ rot, s, t


def _pedestal_mesh(segments=96):
    """A bevelled disc: bottom, side, bevel, top (hard edges: separate pieces)."""
    R, H, b = PEDESTAL_RADIUS, PEDESTAL_HEIGHT, 0.04
    pieces = []
    # bottom disc (facing down): profile from the rim inward, so the revolve winding faces -Y
    pieces.append(_revolve([R, 0.0], [0.0, 0.0], [0, 0], [-1, -1], [0.0, 0.05], segments))
    pieces.append(_revolve([R, R], [0.0, H - b], [1, 1], [0, 0], [0.05, 0.4], segments))
    arc = np.linspace(0.0, np.pi / 2, 7)
    pieces.append(_revolve(R - b + b * np.cos(arc), H - b + b * np.sin(arc), np.cos(arc), np.sin(arc),
                           np.linspace(0.4, 0.5, 7), segments))
    pieces.append(_revolve([R - b, 0.0], [H, H], [0, 0], [1, 1], [0.5, 1.0], segments))
    return _merge(pieces)


# ----------------------------------------------------------------------------------------------
# files

def _tmp(path):
    folder, base = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{base}.tmp{os.getpid()}{os.path.splitext(base)[1]}")


def write_sky(path, width=128, height=64):
    """A lat-long sky (OpenEXR convention: +Y top, centre column +Z) of :func:`usdsmits.preview.sky`,
    written through OpenImageIO to a temporary name, then renamed."""
    import OpenImageIO as oiio

    from usdsmits.errors import SmitsError
    from usdsmits.preview import sky

    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    lat = np.pi * (0.5 - v)[:, None]
    lon = np.pi * (1.0 - 2.0 * u)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)), axis=-1)
    img = sky(d.reshape(-1, 3)).reshape(height, width, 3)
    img[d[..., 1] < 0.0] = GROUND      # below the horizon: neutral, close to the lit floor
    img = img.astype(np.float32)
    spec = oiio.ImageSpec(width, height, 3, oiio.HALF)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), img)
    from usdsmits.preview import write_buf

    write_buf(buf, path)
    return path


def _constant_graph(**params):
    from usdsmits.usd.material import LayerRecord, MaterialGraph

    rec = LayerRecord()
    rec.inputs.update(params)
    return MaterialGraph(layers=[rec])


def _look_at(eye, target, up=(0.0, 1.0, 0.0)):
    from pxr import Gf

    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3], m[3, :3] = x, y, z, eye
    return Gf.Matrix4d(*m.ravel().tolist())


def _mesh(stage, path, points, normals, st, tris, material):
    from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.astype(np.int32).ravel()))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    lo, hi = points.min(axis=0), points.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
    pv.Set(Vt.Vec2fArray.FromNumpy(st.astype(np.float32)))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    return mesh


def shader_ball_stage(path, graph, *, name=None, sky_file="sky.exr", key_intensity=3.0, key_angle=8.0,
                      dome_intensity=1.0, segments=96, rows=100):
    """Write a shader-ball scene for the Smits material ``graph`` (a
    :class:`~usdsmits.usd.material.MaterialGraph`) to the ``.usda`` file ``path``; returns ``path``.

    ``name``: the ball material's prim name (default: the name of ``graph.path``, else ``Material``).
    ``sky_file``: the dome's lat-long EXR, written beside the scene (relative to its folder; ``None``
    for a constant white dome).  ``key_intensity``: the key light's illuminance on a surface facing it
    (normalized DistantLight), ``key_angle`` its angular diameter in degrees; ``dome_intensity``
    multiplies the sky.  ``segments`` / ``rows``: the ball's tessellation (about
    ``2 * segments * (rows + 16)`` triangles, 22k by default).

    The ball's material is authored by :func:`usdsmits.usd.material.write_material` on the new layer,
    so texture paths that resolved where the material was read are re-anchored to ``path``'s folder.
    The file is saved under a temporary name in the same folder and renamed into place.
    """
    from pxr import Sdf

    from usdsmits.errors import SmitsError

    path = os.path.abspath(os.fspath(path))
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise SmitsError(f"{path}: output folder {folder} does not exist")
    if not path.endswith(".usda"):
        raise SmitsError(f"{path}: a shader-ball scene is written as .usda")
    if name is None:
        name = (graph.path.rstrip("/").rsplit("/", 1)[-1] if graph.path else "") or "Material"
    if not Sdf.Path.IsValidIdentifier(name) or name in ("Floor", "Pedestal"):
        name = "BallMaterial"

    tmp = _tmp(path)
    if os.path.exists(tmp):
        os.remove(tmp)
    try:
        _author(tmp, graph, name, sky_file, key_intensity, key_angle, dome_intensity, segments, rows)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    layer = Sdf.Layer.Find(path)   # a stage of an earlier version of this file may still be open
    if layer is not None:
        layer.Reload(force=True)
    return path


def _author(tmp, graph, name, sky_file, key_intensity, key_angle, dome_intensity, segments, rows):
    """The scene authored into the new layer ``tmp`` (in the target folder) and saved."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

    from usdsmits.usd.material import write_material

    folder = os.path.dirname(tmp)
    stage = Usd.Stage.CreateNew(tmp)
    try:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 0.1)   # the ball is 20 cm across
        root = UsdGeom.Xform.Define(stage, "/ShaderBall")
        stage.SetDefaultPrim(root.GetPrim())
        stage.GetRootLayer().documentation = "usdsmits shader-ball scene (usdsmits/demo_scene.py)"
        UsdGeom.Scope.Define(stage, LOOKS_PATH)

        ball_mat = write_material(stage, f"{LOOKS_PATH}/{name}", graph)
        floor_mat = write_material(stage, f"{LOOKS_PATH}/Floor", _constant_graph(**_FLOOR))
        ped_mat = write_material(stage, f"{LOOKS_PATH}/Pedestal", _constant_graph(**_PEDESTAL))

        p, n, s, t = shader_ball_mesh(segments, rows)
        _mesh(stage, BALL_PATH, p + BALL_CENTER, n, s, t, ball_mat)
        p, n, s, t = _pedestal_mesh()
        _mesh(stage, "/ShaderBall/Pedestal", p, n, s, t, ped_mat)
        half = 60.0
        fp = np.array([[-half, 0, half], [half, 0, half], [half, 0, -half], [-half, 0, -half]])
        fs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) * (2 * half / 4.0)   # 40 cm tiles
        _mesh(stage, "/ShaderBall/Floor", fp, np.tile([0.0, 1.0, 0.0], (4, 1)), fs, np.array([[0, 1, 2], [0, 2, 3]]),
              floor_mat)

        UsdGeom.Scope.Define(stage, "/ShaderBall/Lights")
        dome = UsdLux.DomeLight.Define(stage, "/ShaderBall/Lights/Sky")
        dome.CreateIntensityAttr(float(dome_intensity))
        if sky_file:
            write_sky(os.path.join(folder, sky_file))
            dome.CreateTextureFileAttr(Sdf.AssetPath("./" + sky_file.replace(os.sep, "/")))
            dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
        key = UsdLux.DistantLight.Define(stage, "/ShaderBall/Lights/Key")
        key.CreateAngleAttr(float(key_angle))
        key.CreateIntensityAttr(float(key_intensity))
        key.CreateNormalizeAttr(True)
        key.CreateColorAttr(Gf.Vec3f(1.0, 0.95, 0.87))
        # local +Z toward the light (the light shines along its -Z)
        key.AddTransformOp().Set(_look_at(np.zeros(3), -KEY_DIRECTION / np.linalg.norm(KEY_DIRECTION)))

        cam = UsdGeom.Camera.Define(stage, "/ShaderBall/Camera")
        cam.CreateFocalLengthAttr(50.0)
        cam.CreateHorizontalApertureAttr(20.955)
        cam.CreateVerticalApertureAttr(20.955)
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000.0))
        cam.AddTransformOp().Set(_look_at((0.0, 1.7, 6.7), (0.0, 1.02, 0.0)))
        stage.GetRootLayer().Save()
    finally:
        del stage
