"""X3D / VRML interchange of Lattice meshes and glTF / X3D export of tessellated surfaces."""

from __future__ import annotations

import json
import struct
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

import lattice_core
from lattice_cli import main as cli_main
from lattice_core import LatticeMesh, codec, round_mesh
from lattice_core.io import MeshFileError
from lattice_core.x3d import export_lattice, export_surface, import_lattice
from lattice_testkit import shapes
from lattice_testkit.web import WEB, static_server
from tests.test_codec import SHAPES, assert_same_connectivity, with_weights

ENCODINGS = (".x3d", ".x3dv", ".wrl")


def _icosphere_surface(subdivisions: int = 2) -> SimpleNamespace:
    """A TriangleMesh-like object (vertices, faces, normals): only the writer is under test."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=20.0)
    return SimpleNamespace(
        vertices=np.asarray(sphere.vertices),
        faces=np.asarray(sphere.faces),
        normals=np.asarray(sphere.vertex_normals),
    )


# -- Lattice mesh round trips -------------------------------------------------------------------


@pytest.mark.parametrize("suffix", ENCODINGS)
@pytest.mark.parametrize("name", SHAPES)
def test_round_trip_is_exact_with_weights(tmp_path, name, suffix):
    mesh = with_weights(SHAPES[name]())
    path = export_lattice(mesh, tmp_path / f"mesh{suffix}")
    back = import_lattice(path)
    assert_same_connectivity(back, mesh)
    assert np.array_equal(back.vertices, mesh.vertices)
    assert np.array_equal(back.vertex_weights, mesh.vertex_weights)
    assert np.array_equal(back.edge_weights, mesh.edge_weights)


@pytest.mark.parametrize("suffix", ENCODINGS)
def test_lattice_core_load_and_the_cli_open_x3d_and_vrml(tmp_path, suffix, capsys):
    mesh = with_weights(SHAPES["closed_mix"]())
    path = export_lattice(mesh, tmp_path / f"mesh{suffix}")
    back = lattice_core.load(path)
    assert np.array_equal(back.vertices, mesh.vertices)
    assert np.array_equal(back.edge_weights, mesh.edge_weights)
    assert cli_main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["faces"] == mesh.n_faces


@pytest.mark.parametrize("suffix", ENCODINGS)
def test_default_weights_write_empty_fields(tmp_path, suffix):
    mesh = shapes.torus(6, 4)
    back = import_lattice(export_lattice(mesh, tmp_path / f"plain{suffix}"))
    assert np.all(back.vertex_weights == 1) and np.all(back.edge_weights == 1)
    text = (tmp_path / f"plain{suffix}").read_text()
    assert "vertexWeight [ ]" in text or 'name="vertexWeight" value=""' in text


def test_lat_to_x3d_and_back_keeps_the_decoded_mesh(tmp_path):
    lat = codec.decode(codec.encode(with_weights(SHAPES["closed_mix"]()), position_bits=12))
    back = import_lattice(export_lattice(lat, tmp_path / "m.x3d"))
    assert codec.encode(back, position_bits=12) == codec.encode(lat, position_bits=12)


# -- structure of the X3D XML -------------------------------------------------------------------


def test_x3d_xml_is_structurally_valid(tmp_path):
    mesh = with_weights(SHAPES["mixed_polygons"]())
    root = ET.parse(export_lattice(mesh, tmp_path / "m.x3d", tessellation=6)).getroot()
    assert root.tag == "X3D" and root.get("profile") == "Immersive"
    assert root.get("version", "").startswith("3.")
    scene = root.find("Scene")
    assert scene is not None
    children = [e.tag for e in scene]
    assert children.index("ProtoDeclare") < children.index("Group")  # declared before use
    declare = scene.find("ProtoDeclare")
    assert declare.get("name") == "LatticeRounding"
    declared = {f.get("name"): f.get("type") for f in declare.find("ProtoInterface")}
    assert declared == {
        "rounding": "SFBool",
        "vertexWeight": "MFFloat",
        "edgeStart": "MFInt32",
        "edgeEnd": "MFInt32",
        "edgeWeight": "MFFloat",
        "tessellation": "SFInt32",
        "units": "SFString",
    }
    assert declare.find("ProtoBody") is not None

    ifs = scene.find("Group/Shape/IndexedFaceSet")
    assert ifs is not None and ifs.get("DEF") == "LatticeControlMesh"
    index = [int(x) for x in ifs.get("coordIndex").split()]
    assert index[-1] == -1 and index.count(-1) == mesh.n_faces
    faces, current = [], []
    for i in index:
        if i == -1:
            faces.append(current)
            current = []
        else:
            current.append(i)
    assert faces == [f.tolist() for f in mesh.faces]
    point = ifs.find("Coordinate").get("point").replace(",", " ").split()
    assert len(point) == 3 * mesh.n_vertices
    assert np.array_equal(np.array(point, dtype=float).reshape(-1, 3), mesh.vertices)

    switch = scene.find("Group/Switch")
    assert switch is not None and switch.get("whichChoice") == "-1"
    instance = switch.find("ProtoInstance")
    assert instance.get("name") == "LatticeRounding"
    values = {f.get("name"): f.get("value") for f in instance.findall("fieldValue")}
    assert values["rounding"] == "true" and values["tessellation"] == "6"
    changed = np.flatnonzero(mesh.edge_weights != 1)
    assert len(values["edgeStart"].split()) == len(changed) == len(values["edgeWeight"].split())
    assert len(values["vertexWeight"].split()) == mesh.n_vertices


def test_classic_encodings_use_the_right_switch_field(tmp_path):
    mesh = SHAPES["cube"]()
    vrml = export_lattice(mesh, tmp_path / "m.wrl").read_text()
    classic = export_lattice(mesh, tmp_path / "m.x3dv").read_text()
    assert vrml.startswith("#VRML V2.0 utf8\n") and classic.startswith("#X3D V3.3 utf8\n")
    assert "choice [ LatticeRounding {" in vrml and "field SFBool rounding TRUE" in vrml
    assert "children [ LatticeRounding {" in classic and "initializeOnly SFBool" in classic
    assert "whichChoice -1" in vrml and "whichChoice -1" in classic


@pytest.mark.parametrize("name", ["cube", "mixed_polygons", "torus", "two_components"])
def test_vrml_loads_in_vtk_importer(tmp_path, name):
    pyvista = pytest.importorskip("pyvista")
    mesh = SHAPES[name]()
    blocks = pyvista.read(export_lattice(mesh, tmp_path / "m.wrl"))
    polys = [b for b in blocks if b is not None and b.n_cells]
    assert len(polys) == 1  # the Switch holds no geometry
    poly = polys[0]
    assert poly.n_points == mesh.n_vertices
    assert poly.n_cells == mesh.n_faces
    sizes = sorted(len(poly.get_cell(i).point_ids) for i in range(poly.n_cells))
    assert sizes == sorted(mesh.topology.face_sizes.tolist())
    assert np.allclose(poly.points, mesh.vertices, atol=1e-5 * mesh.diagonal)


# -- X_ITE, a real X3D browser, in Chromium --------------------------------------------------

X_ITE = WEB / "node_modules" / "x_ite" / "dist"
X_ITE_PAGE = """<!doctype html><html><head><link rel="icon" href="data:,"></head>
<body style="margin:0"><script src="/x_ite/x_ite.min.js"></script>
<x3d-canvas id="view" src="/model/{name}" style="width:320px;height:240px;display:block"
  splashScreen="false" notifications="false" contextMenu="false"></x3d-canvas>
<script>
  const view = document.getElementById("view");
  // A few frames after the scene loads, so that it has been drawn.
  view.addEventListener("load", () => setTimeout(() => (window.shown = "load"), 500));
  view.addEventListener("error", () => (window.shown = "error"));
</script></body></html>"""


def _metre_model_far_from_the_origin() -> LatticeMesh:
    """The demo jaw in metres (about 0.2 m across), 3 m to the side: what X3D's default camera,
    10 m away on +z, shows as a few pixels."""
    from lattice_core.demo import demo_model

    mesh = demo_model()
    return mesh.with_vertices(mesh.vertices * 1e-3 + [3.0, -1.0, 0.5])


async def _x_ite_lit_fraction(browser, folder: Path, name: str) -> tuple[float, list[str]]:
    """Load ``folder/name`` in X_ITE; (share of canvas pixels off the background, console
    errors and page errors)."""
    import io

    from PIL import Image

    (folder / "page.html").write_text(X_ITE_PAGE.format(name=name))
    async with static_server({"/x_ite": X_ITE, "/model": folder}) as base:
        page = await browser.new_page()
        errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and errors.append(m.text))
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        try:
            await page.goto(f"{base}/model/page.html")
            await page.wait_for_function("window.shown !== undefined", timeout=60_000)
            assert await page.evaluate("window.shown") == "load"
            png = await page.locator("#view").screenshot()
        finally:
            await page.close()
    (folder / f"{name}.png").write_bytes(png)
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    lit = np.abs(pixels - pixels[0, 0]).sum(axis=2) > 30
    return float(lit.mean()), errors


@pytest.mark.browser
@pytest.mark.asyncio(loop_scope="session")
@pytest.mark.parametrize("kind", [*ENCODINGS, "surface.x3d"])
async def test_x_ite_shows_the_exported_model_without_view_all(browser, tmp_path, kind):
    if not (X_ITE / "x_ite.min.js").exists():
        pytest.skip("clients/web/node_modules/x_ite is missing: run `npm ci` in clients/web")
    mesh = _metre_model_far_from_the_origin()
    path = tmp_path / f"jaw{kind if kind.startswith('.') else '_' + kind}"
    if kind == "surface.x3d":
        export_surface(round_mesh(mesh).tessellate(4), path, units="m")
    else:
        export_lattice(mesh, path, units="m")
    text = path.read_text()
    lit, errors = await _x_ite_lit_fraction(browser, tmp_path, path.name)
    assert errors == []
    assert lit > 0.03, lit
    # The same file without its Viewpoint and NavigationInfo: the default camera barely sees it.
    bare = tmp_path / f"bare_{path.name}"
    bare.write_text(
        "\n".join(
            line
            for line in text.splitlines()
            if "Viewpoint" not in line and "NavigationInfo" not in line
        )
    )
    unframed, errors = await _x_ite_lit_fraction(browser, tmp_path, bare.name)
    assert errors == []
    assert unframed < 0.1 * lit, (unframed, lit)


def test_x3d_states_the_units_and_frames_the_model(tmp_path):
    mesh = _metre_model_far_from_the_origin()
    xml = export_lattice(mesh, tmp_path / "jaw.x3d", units="m").read_text()
    root = ET.fromstring(xml)
    unit = root.find("head/unit")
    assert unit is not None and unit.attrib == {
        "category": "length",
        "name": "metre",
        "conversionFactor": "1.0",
    }
    view = root.find("Scene/Viewpoint")
    center = np.array(view.get("centerOfRotation").split(), dtype=float)
    position = np.array(view.get("position").split(), dtype=float)
    lo, hi = mesh.bounding_box
    assert np.allclose(center, (lo + hi) / 2)
    radius = np.linalg.norm(hi - lo) / 2
    # On +z of the centre, far enough for the bounding sphere to fit the 45-degree view.
    assert np.allclose(position[:2], center[:2])
    assert position[2] - center[2] >= radius / np.sin(np.pi / 8)
    near = float(root.find("Scene/NavigationInfo").get("avatarSize").split()[0]) / 2
    assert near < 0.1 * (position[2] - center[2] - radius)
    classic = export_lattice(mesh, tmp_path / "jaw.x3dv", units="mm").read_text()
    assert "\nUNIT length millimetre 0.001\n" in classic
    vrml = export_lattice(mesh, tmp_path / "jaw.wrl").read_text()
    assert "UNIT" not in vrml and "centerOfRotation" not in vrml and "Viewpoint {" in vrml
    with pytest.raises(MeshFileError, match="units='furlong' unknown"):
        export_lattice(mesh, tmp_path / "jaw.x3d", units="furlong")
    # lattice export takes them from the .lat file, unless told otherwise.
    lat = tmp_path / "jaw.lat"
    lat.write_bytes(codec.encode(mesh, units="m"))
    assert cli_main(["export", str(lat), "-o", str(tmp_path / "cli.x3d")]) == 0
    assert 'name="metre"' in (tmp_path / "cli.x3d").read_text()
    assert cli_main(["export", str(lat), "-o", str(tmp_path / "cli.glb"), "--units", "mm"]) == 0
    assert _read_glb(tmp_path / "cli.glb")[0]["nodes"][0]["scale"] == [0.001] * 3


# -- import of files written elsewhere ----------------------------------------------------------

FOREIGN_VRML = """#VRML V2.0 utf8
# a file from another tool: nesting, DEF/USE, comments, a Script, a ROUTE, a foreign PROTO
PROTO Marker [ field SFColor tint 1 0 0  exposedField MFString label [ "a" "b]" ] ] {
  Shape { geometry Sphere { radius 0.1 } }
}
DEF Clock TimeSensor { loop TRUE }
DEF S Script {
  eventIn SFTime tick
  field SFNode target NULL
  url "javascript: function tick(t) {}"
}
Transform {
  translation 0 0 0
  children [
    Marker { tint 0 1 0 }
    Shape {
      geometry IndexedFaceSet {
        coord DEF C Coordinate { point [ 0 0 0, 1 0 0, 1 1 0, 0 1 0,
                                         0.5 0.5 1 ] }
        coordIndex [ 3 2 1 0 -1 0 1 4 -1 1 2 4 -1 2 3 4 -1 3 0 4 ]  # last face without -1
      }
    }
  ]
}
ROUTE Clock.cycleTime TO S.tick
"""

FOREIGN_X3D = """<?xml version="1.0" encoding="UTF-8"?>
<X3D profile="Interchange" version="4.0" xmlns="http://www.web3d.org/specifications/x3d-namespace">
  <head><meta name="title" content="pyramid"/></head>
  <Scene>
    <Transform DEF="T">
      <Shape>
        <IndexedFaceSet coordIndex="3 2 1 0 -1, 0 1 4 -1, 1 2 4 -1, 2 3 4 -1, 3 0 4 -1">
          <Coordinate DEF="P" point="0 0 0 1 0 0 1 1 0 0 1 0 0.5 0.5 1"/>
        </IndexedFaceSet>
      </Shape>
    </Transform>
  </Scene>
</X3D>
"""


@pytest.mark.parametrize(("suffix", "text"), [(".wrl", FOREIGN_VRML), (".x3d", FOREIGN_X3D)])
def test_foreign_files_import_with_default_weights(tmp_path, suffix, text):
    path = tmp_path / f"pyramid{suffix}"
    path.write_text(text)
    mesh = import_lattice(path)
    assert mesh.n_vertices == 5 and mesh.n_faces == 5
    assert mesh.faces[0].tolist() == [3, 2, 1, 0] and mesh.faces[-1].tolist() == [3, 0, 4]
    assert np.all(mesh.vertex_weights == 1) and np.all(mesh.edge_weights == 1)


def test_rounding_false_means_a_plain_polygon_mesh(tmp_path):
    mesh = with_weights(SHAPES["cube"]())
    path = export_lattice(mesh, tmp_path / "m.x3dv")
    path.write_text(path.read_text().replace("{ rounding TRUE", "{ rounding FALSE"))
    back = import_lattice(path)
    assert np.all(back.vertex_weights == 0) and np.all(back.edge_weights == 0)


def test_named_face_set_wins_over_the_first(tmp_path):
    mesh = SHAPES["cube"]()
    text = export_lattice(mesh, tmp_path / "m.wrl").read_text()
    decoy = (
        "Shape { geometry IndexedFaceSet { "
        "coord Coordinate { point [ 0 0 0, 1 0 0, 0 1 0 ] } coordIndex [ 0 1 2 ] } }\n"
    )
    head, body = text.split("DEF LatticeMesh", 1)
    (tmp_path / "m.wrl").write_text(head + decoy + "DEF LatticeMesh" + body)
    assert import_lattice(tmp_path / "m.wrl").n_faces == mesh.n_faces


# -- unreadable files (one table) ---------------------------------------------------------------

VRML_HEAD = "#VRML V2.0 utf8\n"
IFS = (
    "Shape {{ geometry IndexedFaceSet {{ coord Coordinate {{ point [ {p} ] }} "
    "coordIndex [ {i} ] }} }}"
)
GOOD_POINTS = "0 0 0, 1 0 0, 0 1 0, 0 0 1"
GOOD_INDEX = "0 2 1 -1 0 1 3 -1 1 2 3 -1 0 3 2 -1"
BAD_FILES = [
    ("no_header.wrl", "Shape { }", "1: missing '#VRML V2.0 utf8'"),
    ("string.wrl", VRML_HEAD + 'WorldInfo { title "open', "2: unterminated string"),
    ("eof.wrl", VRML_HEAD + "Group { children [ Shape {", "unexpected end of file"),
    ("brace.wrl", VRML_HEAD + "Group { ] }", "2: expected a field name in Group, got ']'"),
    ("use.wrl", VRML_HEAD + "Shape { geometry USE Missing }", "USE 'Missing' before its DEF"),
    ("empty.wrl", VRML_HEAD + "WorldInfo { }", "no IndexedFaceSet in the file"),
    ("nocoord.wrl", VRML_HEAD + "IndexedFaceSet { coordIndex [ 0 1 2 ] }", "has no Coordinate"),
    (
        "points.wrl",
        VRML_HEAD + IFS.format(p="0 0 0, 1 0", i="0 1 2"),
        "Coordinate.point has 5 numbers",
    ),
    ("range.wrl", VRML_HEAD + IFS.format(p=GOOD_POINTS, i="0 1 9 -1"), "refers to vertex 9"),
    ("negative.wrl", VRML_HEAD + IFS.format(p=GOOD_POINTS, i="0 1 -2"), "coordIndex[2]=-2"),
    (
        "float_index.wrl",
        VRML_HEAD + IFS.format(p=GOOD_POINTS, i="0 1 2.5"),
        "'2.5' is not an integer",
    ),
    (
        "nonmanifold.wrl",
        VRML_HEAD + IFS.format(p=GOOD_POINTS, i="0 1 2 -1 0 1 3 -1 0 1 2"),
        "edge (0, 1) is non-manifold",
    ),
    (
        "weights.wrl",
        VRML_HEAD
        + IFS.format(p=GOOD_POINTS, i=GOOD_INDEX)
        + " LatticeRounding { vertexWeight [ 1 1 ] }",
        "vertexWeight has 2 values for 4 vertices",
    ),
    (
        "edges.wrl",
        VRML_HEAD
        + IFS.format(p=GOOD_POINTS, i=GOOD_INDEX)
        + " LatticeRounding { edgeStart [ 0 ] edgeEnd [ ] edgeWeight [ 0 ] }",
        "edgeStart/edgeEnd/edgeWeight have 1/0/1 values",
    ),
    (
        "notedge.x3dv",
        "#X3D V3.3 utf8\n"
        + IFS.format(p="0 0 0, 1 0 0, 1 1 0, 0 1 0", i="0 1 2 3")
        + " LatticeRounding { edgeStart [ 0 ] edgeEnd [ 2 ] edgeWeight [ 0 ] }",
        "edge (0, 2) is not an edge of the mesh",
    ),
    ("bad.x3d", "<X3D><Scene><Shape></Scene></X3D>", "not well-formed XML: mismatched tag"),
    ("root.x3d", "<Scene/>", "root element is <Scene>, expected <X3D>"),
    (
        "use.x3d",
        '<X3D>\n<Scene>\n<Shape USE="nope"/>\n</Scene></X3D>',
        "3: USE 'nope' before its DEF",
    ),
    (
        "entity.x3d",
        '<?xml version="1.0"?>\n<!DOCTYPE X3D [<!ENTITY a "aaaaaaaa">]><X3D><Scene/></X3D>',
        "2: XML entity declaration 'a' is not allowed",
    ),
    ("noscene.x3d", "<X3D><head/></X3D>", "<X3D> has no <Scene>"),
    (
        "nan.x3d",
        '<X3D><Scene><IndexedFaceSet coordIndex="0 1 2"><Coordinate point="0 0 0 1 0 0 nan 1 0"/>'
        "</IndexedFaceSet></Scene></X3D>",
        "Coordinate.point contains NaN",
    ),
    (
        "word.x3d",
        '<X3D><Scene><IndexedFaceSet coordIndex="0 1 2"><Coordinate point="0 0 0 1 0 0 zero 1 0"/>'
        "</IndexedFaceSet></Scene></X3D>",
        "Coordinate.point: 'zero' is not a number",
    ),
]


@pytest.mark.parametrize(("filename", "text", "message"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_unreadable_files_give_clear_errors(tmp_path, filename, text, message):
    path = tmp_path / filename
    path.write_text(text)
    with pytest.raises(MeshFileError) as err:
        import_lattice(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


@pytest.mark.parametrize("suffix", [".wrl", ".x3d"])
def test_absurd_nesting_is_a_clear_error(tmp_path, suffix):
    depth = 20_000
    if suffix == ".wrl":
        text = VRML_HEAD + "Group { children [ " * depth + "] } " * depth
    else:
        text = "<X3D><Scene>" + "<Group>" * depth + "</Group>" * depth + "</Scene></X3D>"
    (tmp_path / f"deep{suffix}").write_text(text)
    with pytest.raises(MeshFileError, match="nested too deeply"):
        import_lattice(tmp_path / f"deep{suffix}")


def test_non_utf8_and_wrong_extension(tmp_path):
    (tmp_path / "m.wrl").write_bytes(b"#VRML V2.0 utf8\n\xff\xfe")
    with pytest.raises(MeshFileError, match="not UTF-8 text"):
        import_lattice(tmp_path / "m.wrl")
    with pytest.raises(MeshFileError, match="not an X3D/VRML file extension"):
        import_lattice(tmp_path / "m.obj")
    with pytest.raises(MeshFileError, match=r"cannot export a Lattice mesh as '\.obj'"):
        export_lattice(SHAPES["cube"](), tmp_path / "m.obj")
    with pytest.raises(MeshFileError, match="tessellation=0 must be an int >= 1"):
        export_lattice(SHAPES["cube"](), tmp_path / "m.x3d", tessellation=0)


# -- tessellated surfaces -----------------------------------------------------------------------


def _read_glb(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, length) == (b"glTF", 2, len(data))
    json_length, json_type = struct.unpack_from("<I4s", data, 12)
    assert json_type == b"JSON" and json_length % 4 == 0
    doc = json.loads(data[20 : 20 + json_length])
    bin_at = 20 + json_length
    bin_length, bin_type = struct.unpack_from("<I4s", data, bin_at)
    assert bin_type == b"BIN\x00" and bin_length % 4 == 0
    assert bin_at + 8 + bin_length == len(data)
    return doc, data[bin_at + 8 :]


def test_glb_is_valid_gltf_binary(tmp_path):
    surface = _icosphere_surface()
    path = export_surface(surface, tmp_path / "s.glb")
    doc, binary = _read_glb(path)
    assert doc["asset"]["version"] == "2.0"
    assert doc["buffers"][0]["byteLength"] == len(binary)
    primitive = doc["meshes"][0]["primitives"][0]
    accessors = doc["accessors"]
    position = accessors[primitive["attributes"]["POSITION"]]
    normal = accessors[primitive["attributes"]["NORMAL"]]
    indices = accessors[primitive["indices"]]
    assert position["count"] == normal["count"] == len(surface.vertices)
    assert indices["count"] == 3 * len(surface.faces)
    assert position["type"] == "VEC3" and position["componentType"] == 5126
    assert np.allclose(position["min"], surface.vertices.min(axis=0), atol=1e-5)
    for view in doc["bufferViews"]:
        assert view["byteOffset"] % 4 == 0
        assert view["byteOffset"] + view["byteLength"] <= len(binary)
    view = doc["bufferViews"][position["bufferView"]]
    stored = np.frombuffer(binary, "<f4", 3 * position["count"], view["byteOffset"]).reshape(-1, 3)
    assert np.allclose(stored, surface.vertices, atol=1e-5)
    view = doc["bufferViews"][normal["bufferView"]]
    normals = np.frombuffer(binary, "<f4", 3 * normal["count"], view["byteOffset"]).reshape(-1, 3)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-6)
    assert doc["nodes"][0]["scale"] == [0.001] * 3  # millimetres to glTF metres

    scene = trimesh.load(path)
    (geometry,) = scene.geometry.values()
    assert len(geometry.vertices) == len(surface.vertices)
    assert len(geometry.faces) == len(surface.faces)
    assert np.allclose(scene.bounds, [[-0.02] * 3, [0.02] * 3], atol=1e-6)


def test_x3d_triangle_set(tmp_path):
    surface = _icosphere_surface(1)
    root = ET.parse(export_surface(surface, tmp_path / "s.x3d")).getroot()
    its = root.find("Scene/Shape/IndexedTriangleSet")
    assert its is not None
    assert len(its.get("index").split()) == 3 * len(surface.faces)
    assert len(its.find("Coordinate").get("point").replace(",", " ").split()) == 3 * len(
        surface.vertices
    )
    assert len(its.find("Normal").get("vector").replace(",", " ").split()) == 3 * len(
        surface.vertices
    )


def test_rounded_surface_exports_with_split_creases(tmp_path):
    mesh = shapes.cube().with_weights(edge_weights=np.zeros(12))
    tri = round_mesh(mesh).tessellate(3)
    doc, _ = _read_glb(export_surface(tri, tmp_path / "cube.glb", units="cm"))
    positions = tri.render_arrays()[0]
    position = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    assert position["count"] == len(positions) > len(tri.vertices)
    assert doc["nodes"][0]["scale"] == [0.01] * 3


def test_surface_without_normals_and_bad_inputs(tmp_path):
    surface = _icosphere_surface(1)
    bare = SimpleNamespace(vertices=surface.vertices, faces=surface.faces)
    doc, _ = _read_glb(export_surface(bare, tmp_path / "bare.glb"))
    assert doc["accessors"][1]["count"] == len(surface.vertices)
    with pytest.raises(MeshFileError, match=r"cannot export a surface as '\.wrl'"):
        export_surface(surface, tmp_path / "s.wrl")
    with pytest.raises(MeshFileError, match="units='furlong' unknown"):
        export_surface(surface, tmp_path / "s.glb", units="furlong")
    broken = SimpleNamespace(vertices=surface.vertices, faces=surface.faces + len(surface.vertices))
    with pytest.raises(MeshFileError, match="face indices outside"):
        export_surface(broken, tmp_path / "s.glb")
    assert not (tmp_path / "s.glb").exists()


# -- command line -------------------------------------------------------------------------------


def test_cli_export_lattice_and_surfaces(tmp_path, capsys):
    mesh = with_weights(SHAPES["torus"]())
    source = codec.save(mesh, tmp_path / "torus.lat", lossless=True)
    assert cli_main(["export", str(source), "-o", str(tmp_path / "t.wrl")]) == 0
    back = import_lattice(tmp_path / "t.wrl")
    assert np.array_equal(back.vertices, mesh.vertices.astype(np.float32))
    assert (
        cli_main(["export", str(tmp_path / "t.wrl"), "-o", str(tmp_path / "t.glb"), "-n", "2"]) == 0
    )
    doc, _ = _read_glb(tmp_path / "t.glb")
    assert doc["accessors"][2]["count"] > 0
    assert cli_main(["export", str(source), "-o", str(tmp_path / "t.x3d"), "-n", "2"]) == 0
    assert ET.parse(tmp_path / "t.x3d").getroot().find("Scene/Shape/IndexedTriangleSet") is not None
    assert cli_main(["export", str(source), "-o", str(tmp_path / "t.stl"), "-n", "2"]) == 0
    assert len(trimesh.load(tmp_path / "t.stl").faces) == doc["accessors"][2]["count"] // 3
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-o", "out.wrl", "-n", "4"], ".wrl holds the Lattice mesh; -n needs one of"),
        (["-o", "out.xyz"], "cannot write '.xyz'"),
        (["-o", "out.glb", "-n", "0"], "-n 0 must be >= 1"),
    ],
)
def test_cli_export_errors(tmp_path, capsys, args, message):
    source = codec.save(SHAPES["cube"](), tmp_path / "cube.lat")
    args = [str(tmp_path / a) if a.startswith("out.") else a for a in args]
    assert cli_main(["export", str(source), *args]) == 2
    assert message in capsys.readouterr().err


def test_lattice_mesh_type_is_kept(tmp_path):
    back = import_lattice(export_lattice(SHAPES["open_grid"](), tmp_path / "g.x3d"))
    assert isinstance(back, LatticeMesh) and back.topology.vertex_boundary.any()
