"""glTF 2.0 binary export (pygltflib): one .glb with the objects' meshes (shared per distinct
model), PBR materials with embedded PNG base-colour textures (alpha cut-out), one node per
object and one animation (LINEAR translation + rotation channels, a key a frame), plus the
obstacles as static grey meshes.

glTF conventions handled here: rotations are quaternions (x, y, z, w) — featherfall stores
(w, x, y, z); texture coordinates have their origin at the image's top-left, so V is flipped;
all buffer views start on 4-byte boundaries; glTF is Y up and in metres like featherfall.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..models.mesh import Mesh
from .common import (BoxObstacle, check_animation, distinct_meshes, normalise_obstacles, png_bytes,
                     prepare_output, rotation_y_to, textured, write_atomic)

ALPHA_CUTOFF = 0.5
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
FLOAT, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5123, 5125
LINEAR_FILTER, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
UNTEXTURED_COLOUR = (0.45, 0.55, 0.25, 1.0)
OBSTACLE_COLOUR = (0.5, 0.5, 0.5, 1.0)
CYLINDER_SEGMENTS = 32


class _Builder:
    """Accumulates the binary buffer and the JSON objects that point into it."""

    def __init__(self, g):
        import pygltflib as gl

        self.gl, self.g, self.blob = gl, g, bytearray()

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-len(self.blob)) % 4
        self.blob += b"\0" * pad
        self.g.bufferViews.append(self.gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data),
                                                     target=target))
        self.blob += data
        return len(self.g.bufferViews) - 1

    def accessor(self, a: np.ndarray, kind: str, target: int | None = None, bounds: bool = False) -> int:
        a = np.ascontiguousarray(a)
        ctype = {np.dtype(np.float32): FLOAT, np.dtype(np.uint16): UNSIGNED_SHORT,
                 np.dtype(np.uint32): UNSIGNED_INT}[a.dtype]
        flat = a.reshape(len(a), -1)
        kw = {}
        if bounds:
            cast = float if ctype == FLOAT else int
            kw = {"min": [cast(x) for x in flat.min(0)], "max": [cast(x) for x in flat.max(0)]}
        self.g.accessors.append(self.gl.Accessor(bufferView=self.view(a.tobytes(), target), byteOffset=0,
                                                 componentType=ctype, count=len(a), type=kind, **kw))
        return len(self.g.accessors) - 1

    def material(self, name: str, colour, double_sided: bool, texture: int | None) -> int:
        gl = self.gl
        pbr = gl.PbrMetallicRoughness(baseColorFactor=list(colour), metallicFactor=0.0, roughnessFactor=0.8)
        kw = {}
        if texture is not None:
            pbr.baseColorFactor = [1.0, 1.0, 1.0, 1.0]
            pbr.baseColorTexture = gl.TextureInfo(index=texture)
            kw = {"alphaMode": gl.MASK, "alphaCutoff": ALPHA_CUTOFF}
        self.g.materials.append(gl.Material(name=name, pbrMetallicRoughness=pbr, doubleSided=bool(double_sided),
                                            **kw))
        return len(self.g.materials) - 1

    def mesh(self, name: str, vertices, normals, faces, uvs=None, material: int | None = None) -> int:
        gl = self.gl
        v = np.asarray(vertices, np.float32)
        nrm = np.asarray(normals, np.float64)
        nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
        attrs = gl.Attributes(POSITION=self.accessor(v, gl.VEC3, ARRAY_BUFFER, bounds=True),
                              NORMAL=self.accessor(nrm, gl.VEC3, ARRAY_BUFFER))
        if uvs is not None:
            st = np.asarray(uvs, np.float64).copy()
            st[:, 1] = 1.0 - st[:, 1]           # glTF's UV origin is the image's top-left
            attrs.TEXCOORD_0 = self.accessor(st.astype(np.float32), gl.VEC2, ARRAY_BUFFER)
        # index 65535 is the primitive-restart value, not allowed as an index in glTF 2.0
        itype = np.uint16 if len(v) <= 65535 else np.uint32
        idx = self.accessor(np.asarray(faces).reshape(-1).astype(itype), gl.SCALAR, ELEMENT_ARRAY_BUFFER,
                            bounds=True)
        self.g.meshes.append(gl.Mesh(name=name, primitives=[gl.Primitive(attributes=attrs, indices=idx,
                                                                         material=material, mode=gl.TRIANGLES)]))
        return len(self.g.meshes) - 1


def _box_geometry():
    """A unit cube centred at the origin: 24 vertices (flat normals), 12 triangles (CCW outside)."""
    verts, norms, faces = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            w = np.cross(n, u)
            base = len(verts)
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                verts.append(0.5 * (n + a * u + b * w))
                norms.append(n)
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.array(verts), np.array(norms), np.array(faces)


def _cylinder_geometry(radius: float, height: float, segments: int = CYLINDER_SEGMENTS):
    """A closed cylinder about +Y centred at the origin (side with smooth normals, flat caps)."""
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.zeros_like(ang), -np.sin(ang)], axis=1)  # CCW seen from +Y
    h = height / 2
    verts = [radius * ring + [0, -h, 0], radius * ring + [0, h, 0]]
    norms = [ring, ring]
    k = np.arange(segments)
    k1 = (k + 1) % segments
    faces = [np.stack([k, k1, segments + k1], 1), np.stack([k, segments + k1, segments + k], 1)]
    base = 2 * segments
    for y, s in ((-h, -1.0), (h, 1.0)):
        centre = base
        verts += [np.array([[0.0, y, 0.0]]), radius * ring + [0, y, 0]]
        norms += [np.array([[0.0, s, 0.0]]), np.tile([0.0, s, 0.0], (segments, 1))]
        rim = centre + 1 + k
        rim1 = centre + 1 + k1
        faces.append(np.stack([np.full(segments, centre), rim, rim1] if s > 0 else
                              [np.full(segments, centre), rim1, rim], 1))
        base += segments + 1
    return np.concatenate(verts), np.concatenate(norms), np.concatenate(faces)


def write_glb(path, names, fps, positions, orientations, meshes: list[Mesh], obstacles=None) -> Path:
    """Write the animation as a glTF 2.0 binary file and return its path (``.glb`` appended when
    the name lacks it).

    Arguments as :func:`featherfall.export.write_usd`; frame k is keyed at time k / fps s.
    Raises ValueError (one line, naming the path) for bad inputs or an unwritable folder.
    """
    import pygltflib as gl

    path = prepare_output(path, ".glb")
    anim = check_animation(path, names, fps, positions, orientations, meshes)
    obs = normalise_obstacles(obstacles, path)
    protos, which = distinct_meshes(meshes)

    g = gl.GLTF2(asset=gl.Asset(version="2.0", generator="featherfall"), scene=0)
    g.scenes, g.nodes, g.meshes, g.accessors, g.bufferViews = [gl.Scene(nodes=[])], [], [], [], []
    g.materials, g.textures, g.images, g.samplers, g.animations = [], [], [], [], []
    b = _Builder(g)

    mesh_index = []
    for mesh in protos:
        tex = None
        if textured(mesh):
            image = len(g.images)
            g.images.append(gl.Image(name=mesh.name, mimeType="image/png", bufferView=b.view(png_bytes(mesh.texture))))
            if not g.samplers:
                g.samplers.append(gl.Sampler(magFilter=LINEAR_FILTER, minFilter=LINEAR_MIPMAP_LINEAR,
                                             wrapS=CLAMP_TO_EDGE, wrapT=CLAMP_TO_EDGE))
            g.textures.append(gl.Texture(sampler=0, source=image))
            tex = len(g.textures) - 1
        mat = b.material(mesh.name, UNTEXTURED_COLOUR, mesh.double_sided, tex)
        mesh_index.append(b.mesh(mesh.name, mesh.vertices, mesh.normals, mesh.faces,
                                 mesh.uvs if tex is not None else None, mat))

    xyzw = anim.orientations[..., [1, 2, 3, 0]]                 # w-first -> glTF's x, y, z, w
    xyzw = xyzw / np.linalg.norm(xyzw, axis=-1, keepdims=True)
    times = b.accessor((np.arange(anim.frames) / anim.fps).astype(np.float32), gl.SCALAR, bounds=True)
    samplers, channels = [], []
    for j, name in enumerate(anim.names):
        node = len(g.nodes)
        g.nodes.append(gl.Node(name=name, mesh=mesh_index[which[j]],
                               translation=[float(x) for x in anim.positions[0, j]],
                               rotation=[float(x) for x in xyzw[0, j]]))
        g.scenes[0].nodes.append(node)
        for prop, values, kind in (("translation", anim.positions[:, j], gl.VEC3), ("rotation", xyzw[:, j], gl.VEC4)):
            out = b.accessor(values.astype(np.float32), kind)
            samplers.append(gl.AnimationSampler(input=times, output=out, interpolation=gl.ANIM_LINEAR))
            channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                                target=gl.AnimationChannelTarget(node=node, path=prop)))
    g.animations.append(gl.Animation(name="featherfall", samplers=samplers, channels=channels))

    if obs:
        grey = b.material("obstacle", OBSTACLE_COLOUR, False, None)
        box_mesh = None
        for i, ob in enumerate(obs):
            if isinstance(ob, BoxObstacle):
                if box_mesh is None:
                    box_mesh = b.mesh("box", *_box_geometry(), material=grey)
                node = gl.Node(name=f"box_{i}", mesh=box_mesh,
                               translation=[float(x) for x in (ob.lower + ob.upper) / 2],
                               scale=[float(x) for x in ob.upper - ob.lower])
            else:
                w, x, y, z = rotation_y_to(ob.axis)
                node = gl.Node(name=f"cylinder_{i}", mesh=b.mesh(f"cylinder_{i}", *_cylinder_geometry(ob.radius,
                                                                                                     ob.height),
                                                                 material=grey),
                               translation=[float(c) for c in ob.centre],
                               rotation=[float(x), float(y), float(z), float(w)])
            g.nodes.append(node)
            g.scenes[0].nodes.append(len(g.nodes) - 1)

    for name in ("materials", "textures", "images", "samplers"):
        if not getattr(g, name):
            setattr(g, name, [])
    b.blob += b"\0" * ((-len(b.blob)) % 4)
    g.buffers = [gl.Buffer(byteLength=len(b.blob))]
    g.set_binary_blob(bytes(b.blob))
    data = b"".join(g.save_to_bytes())
    return write_atomic(path, data)
