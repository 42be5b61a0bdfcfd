"""Object models (§7): Mesh geometry, the procedural leaves and feather, and .obj loading."""

import math

import numpy as np
import pytest
from PIL import Image

from featherfall.models import (BUILTIN, Mesh, ModelError, elliptic_leaf, feather, load_obj, maple_leaf,
                                model_mesh)
from featherfall.scene import BUILTIN_MODELS

BUILDERS = {"leaf": elliptic_leaf, "maple": maple_leaf, "feather": feather}


@pytest.fixture(scope="module")
def built():
    return {(name, seed): f(seed=seed) for name, f in BUILDERS.items() for seed in (0, 1)}


def square(a=1.0, n=4):
    """Flat a × a square in the x–z plane centred at the origin, split into 2 n² triangles,
    counter-clockwise seen from +Y."""
    g = np.linspace(-a / 2, a / 2, n + 1)
    x, z = np.meshgrid(g, g, indexing="ij")
    v = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = []
    for i in range(n):
        for j in range(n):
            p, q, r, s = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[p, s, r], [p, r, q]]
    normals = np.tile([0.0, 1.0, 0.0], (len(v), 1))
    return Mesh("square", v, np.array(faces), normals, uvs=v[:, [0, 2]] / a + 0.5)


# ---------------------------------------------------------------------------------------------
def test_square_fixture_faces_up():
    assert np.allclose(square().face_normals(), [0, 1, 0])


def test_inertia_flat_square_matches_thin_plate():
    a, m = 0.3, 0.002
    I = square(a, n=3).transformed(np.eye(3), (0.7, -0.2, 1.1)).inertia(m)   # off-origin: about the COM
    expected = np.diag([m * a * a / 12, m * a * a / 6, m * a * a / 12])
    assert np.allclose(I, expected, rtol=0, atol=1e-9 * expected.max())


def test_inertia_rotated_plate_rotates_tensor():
    a, m = 0.2, 0.01
    ang = 0.7
    R = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
    I = square(a).transformed(R).inertia(m)
    I0 = np.diag([m * a * a / 12, m * a * a / 6, m * a * a / 12])
    assert np.allclose(I, R @ I0 @ R.T, rtol=0, atol=1e-9 * I0.max())


def test_inertia_triangle_matches_monte_carlo():
    rng = np.random.default_rng(3)
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.1], [0.3, 0.1, 0.9]])
    mesh = Mesh("tri", v, np.array([[0, 1, 2]]), np.tile([0.0, 1.0, 0.0], (3, 1)))
    r1, r2 = rng.random(400_000), rng.random(400_000)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * v[0] + (s * (1 - r2))[:, None] * v[1] + (s * r2)[:, None] * v[2]
    d = pts - pts.mean(axis=0)
    cov = d.T @ d / len(d)
    mc = np.trace(cov) * np.eye(3) - cov
    assert np.allclose(mesh.centre_of_mass(), v.mean(axis=0), atol=1e-15)
    assert np.allclose(mesh.inertia(1.0), mc, atol=3e-3 * np.abs(mc).max())


def test_projected_area_of_square():
    a = 0.25
    sq = square(a)
    assert sq.projected_area([0, 1, 0]) == pytest.approx(a * a, rel=1e-12)
    assert sq.projected_area([0, -3, 0]) == pytest.approx(a * a, rel=1e-12)     # normalised, either side
    assert sq.projected_area([1, 0, 0]) == pytest.approx(0.0, abs=1e-15)
    assert sq.projected_area([0, 0, 1]) == pytest.approx(0.0, abs=1e-15)
    assert sq.projected_area([1, 1, 0]) == pytest.approx(a * a / math.sqrt(2), rel=1e-12)
    with pytest.raises(ValueError):
        sq.projected_area([0, 0, 0])


def test_centre_of_mass_and_recentred():
    sq = square(0.5).transformed(np.eye(3), (1.0, 2.0, 3.0))
    assert np.allclose(sq.centre_of_mass(), [1, 2, 3], atol=1e-14)
    rc = sq.recentred()
    assert np.abs(rc.centre_of_mass()).max() < 1e-14
    assert np.allclose(sq.vertices, square(0.5).vertices + [1, 2, 3])        # original untouched


def test_scaled():
    sq = square(0.5)
    s = sq.scaled(0.08)
    assert s.extent == pytest.approx(0.08, abs=1e-15)
    assert np.allclose(s.vertices, sq.vertices * 0.16)
    assert np.array_equal(s.normals, sq.normals) and np.array_equal(s.uvs, sq.uvs)
    assert s.area == pytest.approx(sq.area * 0.16 ** 2)
    with pytest.raises(ValueError):
        sq.scaled(0.0)


def test_transformed_rotation_and_reflection():
    sq = square(0.4)
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])          # +90° about X: +Y -> +Z
    t = np.array([0.1, 0.2, 0.3])
    m = sq.transformed(R, t)
    assert np.allclose(m.vertices, sq.vertices @ R.T + t)
    assert np.allclose(m.normals, [0, 0, 1]) and np.allclose(m.face_normals(), [0, 0, 1])
    assert np.allclose(m.centre_of_mass(), t)
    assert m.area == pytest.approx(sq.area)
    F = np.diag([1.0, -1.0, 1.0])                               # reflection: faces flipped to agree
    mf = sq.transformed(F)
    assert np.allclose(mf.normals, [0, -1, 0]) and np.allclose(mf.face_normals(), [0, -1, 0])
    assert np.array_equal(sq.faces, square(0.4).faces)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_model_is_valid(built, name):
    m = built[(name, 0)]
    assert isinstance(m, Mesh) and m.name == name
    assert m.extent == pytest.approx(0.12, abs=1e-9)
    assert np.abs(m.centre_of_mass()).max() < 1e-12
    assert np.ptp(m.vertices[:, 0]) == pytest.approx(m.extent)               # tip along +X
    assert m.normals[:, 1].mean() > 0.9 and m.face_normals()[:, 1].mean() > 0.9
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0)
    assert m.face_normals()[:, 1].min() > 0                                   # consistent upper side
    assert np.ptp(m.vertices[:, 1]) > 1e-3 * m.extent                         # curved
    assert len(np.unique(m.faces)) == len(m.vertices)                         # no stray vertices
    assert m.uvs.min() >= 0 and m.uvs.max() <= 1
    assert m.texture.shape in ((256, 256, 4), (512, 512, 4)) and m.texture.dtype == np.uint8


@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_model_deterministic_and_seeded(built, name):
    a, b = built[(name, 0)], BUILDERS[name](seed=0)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.texture, b.texture)
    c = built[(name, 1)]
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)
    assert not np.array_equal(a.texture, c.texture)


@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_texture_cutout_covers_vertices(built, name):
    m = built[(name, 0)]
    alpha = m.texture[..., 3]
    assert (alpha == 255).any() and (alpha == 0).any()
    assert set(np.unique(alpha)) <= {0, 255}
    h, w = alpha.shape
    col = np.minimum((m.uvs[:, 0] * w).astype(int), w - 1)
    row = np.minimum(((1 - m.uvs[:, 1]) * h).astype(int), h - 1)
    assert (alpha[row, col] > 0).mean() >= 0.95
    rgb = m.texture[..., :3][alpha > 0].astype(float)
    assert rgb.std(axis=0).max() > 3                                          # colour varies


@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_size_and_curl(name):
    m = BUILDERS[name](size=0.05, seed=2, curl=0.0)
    assert m.extent == pytest.approx(0.05, abs=1e-9)
    assert np.ptp(m.vertices[:, 1]) < 1e-12                                   # flat
    assert np.allclose(m.normals, [0, 1, 0])
    assert m.projected_area([0, 1, 0]) == pytest.approx(m.area, rel=1e-12)
    with pytest.raises(ValueError):
        BUILDERS[name](size=-1.0)
    with pytest.raises(ValueError):
        BUILDERS[name](seed=-1)


def test_elliptic_leaf_area_near_ellipse():
    for seed in range(3):
        m = elliptic_leaf(size=0.1, seed=seed, curl=0.0, petiole=False)
        lx, _, lz = np.ptp(m.vertices, axis=0)
        ellipse = math.pi * lx * lz / 4
        assert abs(m.area / ellipse - 1) < 0.15
        assert 0.3 < lz / lx < 0.5


def test_maple_and_feather_area_ranges():
    m = maple_leaf(curl=0.0)
    lx, _, lz = np.ptp(m.vertices, axis=0)
    assert 0.25 < m.area / (lx * lz) < 0.6                   # lobed: well under the bounding box
    f = feather(curl=0.0)
    lx, _, lz = np.ptp(f.vertices, axis=0)
    assert 0.15 < lz / lx < 0.4
    assert 0.5 < f.area / (lx * lz) < 0.85


def test_builtin_names_and_model_mesh():
    assert BUILTIN == ("leaf", "maple", "feather")
    assert set(BUILTIN) == set(BUILTIN_MODELS)
    for name in BUILTIN:
        m = model_mesh(name, 0.2, seed=4)
        assert m.name == name and m.extent == pytest.approx(0.2, abs=1e-9)


# ---------------------------------------------------------------------------------------------
OBJ_SQUARE = """\
# unit square with UVs, one quad (to be triangulated) and a triangle whose corner 2 disagrees
v 0 0 0
v 1 0 0
v 1 0 1
v 0 0 1
v 2 0 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5
f 1/1 4/4 3/3 2/2
f 2/5 3/3 5/5
"""


def write(path, text):
    path.write_text(text)
    return path


def test_load_obj_round_trip(tmp_path):
    obj = write(tmp_path / "square.obj", "v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\n"
                                         "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 4/4 3/3 2/2\n")
    m = load_obj(obj)
    assert m.name == "square" and len(m.faces) == 2 and len(m.vertices) == 4
    assert m.area == pytest.approx(1.0)
    assert np.abs(m.centre_of_mass()).max() < 1e-15
    assert np.allclose(m.face_normals(), [0, 1, 0]) and np.allclose(m.normals, [0, 1, 0])
    # each vertex keeps its UV: (x, z) + 0.5 for this square
    assert np.allclose(m.uvs, m.vertices[:, [0, 2]] + 0.5)
    assert m.texture is None
    s = load_obj(obj, size=0.3)
    assert s.extent == pytest.approx(0.3, abs=1e-12)


def test_load_obj_splits_vertices_with_disagreeing_uvs(tmp_path):
    m = load_obj(write(tmp_path / "two.obj", OBJ_SQUARE))
    assert len(m.faces) == 3 and len(m.vertices) == 6
    assert m.area == pytest.approx(1.5)
    # vertex (1, 0, 0) of the file appears twice, with UV (1, 0) and (0.5, 0.5)
    orig = m.vertices + load_com()
    at = np.all(np.isclose(orig, [1, 0, 0]), axis=1)
    assert at.sum() == 2
    assert sorted(map(tuple, np.round(m.uvs[at], 9))) == [(0.5, 0.5), (1.0, 0.0)]


def load_com():
    """The centre of mass load_obj removed, for the file OBJ_SQUARE: square (area 1, COM (½, 0, ½))
    and triangle (area ½, COM (4/3, 0, 1/3))."""
    return (np.array([0.5, 0, 0.5]) * 1 + np.array([4 / 3, 0, 1 / 3]) * 0.5) / 1.5


def test_load_obj_reads_texture_and_model_mesh_finds_png(tmp_path):
    obj = write(tmp_path / "bark.obj", OBJ_SQUARE)
    img = np.zeros((8, 16, 4), np.uint8)
    img[..., 0], img[..., 3] = 200, 255
    Image.fromarray(img, "RGBA").save(tmp_path / "bark.png")
    Image.fromarray(img[..., :3], "RGB").save(tmp_path / "rgb.png")
    m = load_obj(obj, texture=tmp_path / "bark.png")
    assert m.texture.shape == (8, 16, 4) and m.texture.dtype == np.uint8 and (m.texture[..., 0] == 200).all()
    m = load_obj(obj, texture=str(tmp_path / "rgb.png"))
    assert m.texture.shape == (8, 16, 4) and (m.texture[..., 3] == 255).all()
    mm = model_mesh(str(obj), 0.1)
    assert mm.texture is not None and mm.extent == pytest.approx(0.1, abs=1e-9)


def test_load_obj_polygons_and_relative_indices(tmp_path):
    # a convex pentagon (area 3.5) and a quad given with negative (relative) indices
    m = load_obj(write(tmp_path / "poly.obj", "v 0 0 0\nv 0 0 2\nv 1 0 2.5\nv 2 0 2\nv 2 0 0\nf 1 2 3 4 5\n"
                                              "v 3 0 0\nv 3 0 1\nv 4 0 1\nv 4 0 0\nf -4 -3 -2 -1\n"))
    assert len(m.faces) == 3 + 2 and m.area == pytest.approx(4.5 + 1.0)
    assert np.allclose(m.face_normals(), [0, 1, 0])


def test_load_obj_computes_or_keeps_normals(tmp_path):
    # faces wound clockwise seen from +Y: computed normals face -Y
    m = load_obj(write(tmp_path / "down.obj", "v 0 0 0\nv 0 0 1\nv 1 0 0\nf 1 3 2\n"))
    assert np.allclose(m.normals, [0, -1, 0]) and m.uvs is None
    m = load_obj(write(tmp_path / "vn.obj", "v 0 0 0\nv 0 0 1\nv 1 0 0\nvn 0 0 2\nf 1//1 3//1 2//1\n"))
    assert np.allclose(m.normals, [0, 0, 1])


@pytest.mark.parametrize("text, message", [
    ("v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nv 0 1 0\nv 1 1 0\nv 1 1 1\nv 0 1 1\n\n\n\nf 1 2 9\n",
     "model.obj: line 12: face index 9 out of range (8 vertices)"),
    ("v 0 0 0\nv 1 0 0\n", "model.obj: no faces"),
    ("", "model.obj: no faces"),
    ("v 0 0 0\nv 1 0 0\nv 1 0 1\nf 1 2\n", "model.obj: line 4: face has 2 vertices (needs at least 3)"),
    ("v 0 0 x\n", "model.obj: line 1: 'v' has a value that is not a number"),
    ("v 0 0 0\nv 1 0 0\nv 1 0 1\nvt 0 0\nf 1/1 2/2 3/1\n", "model.obj: line 5: texture index 2 out of range"),
    ("v 0 0 0\nv 1 0 0\nv 1 0 1\nf -4 2 3\n", "model.obj: line 4: face index -4 out of range (3 vertices)"),
    ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "model.obj: all faces have zero area"),
    ("v 0 0 0\nv 2 0 0\nv 2 0 2\nv 1 0 0.5\nv 0 0 2\nf 1 5 4 3 2\n",
     "model.obj: line 6: face with 5 corners is not convex"),
])
def test_load_obj_bad_files(tmp_path, text, message):
    obj = write(tmp_path / "model.obj", text)
    with pytest.raises(ModelError) as e:
        load_obj(obj)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(message)
    assert isinstance(e.value, ValueError)


def test_load_obj_missing_file_and_bad_texture(tmp_path):
    with pytest.raises(ModelError, match=r"^missing\.obj: no such file$"):
        load_obj(tmp_path / "missing.obj")
    obj = write(tmp_path / "leaf.obj", OBJ_SQUARE)
    (tmp_path / "bark.png").write_bytes(b"not a png at all")
    with pytest.raises(ModelError) as e:
        load_obj(obj, texture=tmp_path / "bark.png")
    assert str(e.value).startswith("bark.png: cannot read texture (") and "\n" not in str(e.value)
    with pytest.raises(ModelError, match=r"^nothere\.png: no such file$"):
        load_obj(obj, texture=tmp_path / "nothere.png")
    plain = write(tmp_path / "plain.obj", "v 0 0 0\nv 0 0 1\nv 1 0 0\nf 1 3 2\n")
    with pytest.raises(ModelError, match=r"^plain\.obj: has no texture coordinates"):
        load_obj(plain, texture=tmp_path / "bark.png")


def test_scene_accepts_maple():
    from conftest import feather_scene
    from featherfall.scene import parse_scene

    text = feather_scene("m", 10, {"a": (1.0, 2.0, 1.0)}).replace("model = 'feather'", "model = 'maple'")
    scene = parse_scene(text, source="m.toml")
    assert [o.model for o in scene.objects] == ["maple"] and scene.objects[0].is_builtin_model


# ---------------------------------------------------------------------------------------------
def _flat_triangulations(monkeypatch, name, seed):
    """Build model ``name`` flat (curl = 0), recording the outline, polylines and triangulation it
    made (in flat model coordinates, before lifting, recentring and scaling)."""
    from featherfall.models import procedural

    calls = []
    real = procedural.triangulate

    def recording(outline, inner=(), **kw):
        out = real(outline, inner, **kw)
        calls.append((np.asarray(outline, float), [np.asarray(q, float) for q in inner], *out))
        return out

    monkeypatch.setattr(procedural, "triangulate", recording)
    m = BUILDERS[name](seed=seed, curl=0.0)
    assert len(calls) == 1
    return m, calls[0]


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_triangulation_inside_outline_and_area(monkeypatch, name, seed):
    from featherfall.models.procedural import inside_polygon, polygon_area

    m, (outline, inner, pts, tris) = _flat_triangulations(monkeypatch, name, seed)
    assert 1500 <= len(pts) <= 3500 and len(m.vertices) == len(pts) and len(m.faces) == len(tris)
    assert len(np.unique(tris)) == len(pts)
    scale = np.ptp(outline, axis=0).max()
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    assert inside_polygon((a + b + c) / 3, outline).all()                    # strictly, centroids
    for u, v in ((a, b), (b, c), (c, a)):                                      # on the outline at most
        assert inside_polygon(0.5 * (u + v), outline, tol=1e-9 * scale).all()
    assert inside_polygon(pts, outline, tol=1e-9 * scale).all()
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert np.abs(cross).min() > 0
    assert 0.5 * np.abs(cross).sum() == pytest.approx(polygon_area(outline), rel=0.01)
    # the flat mesh has the same area, scaled by (size / flat extent)²
    assert m.area == pytest.approx(0.5 * np.abs(cross).sum() * (m.extent / np.ptp(pts, axis=0).max()) ** 2,
                                   rel=1e-9)


@pytest.mark.parametrize("name", list(BUILDERS))
def test_procedural_triangulation_keeps_outline_and_polylines_as_edges(monkeypatch, name):
    """Conforming Delaunay: each outline segment (and, for the feather, each rachis segment) is a
    chain of mesh edges through the mesh vertices that lie on it."""
    _, (outline, inner, pts, tris) = _flat_triangulations(monkeypatch, name, 0)
    edges = {tuple(sorted(e)) for t in tris.tolist() for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    chains = [(outline, True)] + [(q, False) for q in inner]
    assert name != "feather" or len(inner) == 2
    scale = np.ptp(outline, axis=0).max()
    for chain, closed in chains:
        ends = zip(chain, np.roll(chain, -1, axis=0)) if closed else zip(chain[:-1], chain[1:])
        for p, q in ends:
            d = q - p
            L = np.linalg.norm(d)
            if L < 1e-9:
                continue
            t = (pts - p) @ d / L ** 2
            off = np.abs((pts - p) @ np.array([-d[1], d[0]])) / L
            on = np.flatnonzero((off < 1e-9 * scale) & (t > -1e-9) & (t < 1 + 1e-9))
            on = on[np.argsort(t[on])]
            assert len(on) >= 2
            assert all(tuple(sorted((int(i), int(j)))) in edges for i, j in zip(on[:-1], on[1:]))


def test_a_built_in_mesh_is_kept_between_runs_bit_for_bit(tmp_path, monkeypatch, capsys):
    """The cache folder keeps a built-in model's mesh: read back it is the built one, bit for bit;
    once kept, the builder is not called again; a damaged entry is said in one line, built again
    and replaced."""
    import featherfall.models as models

    monkeypatch.setenv("FEATHERFALL_CACHE_DIR", str(tmp_path))
    built = BUILDERS["maple"](size=0.1, seed=2)
    first = models.model_mesh("maple", 0.1, 2)
    (entry,) = (tmp_path / "meshes").glob("maple-*.npz")

    def equal(a, b):
        for k in ("vertices", "faces", "normals", "uvs", "texture"):
            x, y = getattr(a, k), getattr(b, k)
            assert (x is None and y is None) or (x.dtype == y.dtype and np.array_equal(x, y)), k
        assert (a.name, a.double_sided) == (b.name, b.double_sided)

    equal(first, built)

    def refuse(**kw):
        raise AssertionError("built again although kept")

    with monkeypatch.context() as m:
        m.setitem(models._BUILDERS, "maple", refuse)  # the builder models.builtin_mesh calls
        equal(models.model_mesh("maple", 0.1, 2), built)
        with pytest.raises(AssertionError):
            models.model_mesh("maple", 0.1, 3)  # another seed is another mesh
    entry.write_bytes(b"PK\x03\x04 cut short")
    again = models.model_mesh("maple", 0.1, 2)
    said = [ln for ln in capsys.readouterr().err.splitlines() if "damaged mesh cache entry" in ln]
    assert len(said) == 1 and entry.name in said[0]
    equal(again, built)
    equal(models.model_mesh("maple", 0.1, 2), built)  # replaced: read back whole
