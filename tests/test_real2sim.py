"""Real2Sim import: meshes (OBJ/STL) and 6-DoF poses in the camera frame plus camera extrinsics become world poses
in a scene the twin runs; optional physical parameters reach the simulator; a re-import with the same meshes only
moves bodies; a bad file is refused naming the object and the field, and the running twin is left untouched."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from services.cli import real2sim
from services.cli.reference import ReferenceSolver
from services.twin.real2sim import Real2SimImporter
from services.twin.twin import DigitalTwin
from shared.errors import ConfigError
from shared.geometry import (
    invert,
    matrix_to_quat,
    pose_matrix,
    quat_angle,
    quat_from_axis_angle,
    quat_from_yaw,
)
from shared.settings.twin import TwinConfig
from shared.sim.meshes import load_mesh

SECRET = b"r" * 32
EXAMPLE = Path(__file__).resolve().parents[1] / "configs" / "scenes" / "sponge_stacking_real2sim.toml"
SPONGE = (0.10, 0.065, 0.035)


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ]
    )
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return v, f


def write_obj(path: Path, lo, hi, quads: bool = False) -> None:
    v, f = _box(lo, hi)
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    if quads:  # polygons and negative indices, as exporters write them
        lines += ["f -8 -5 -6 -7", "f 5 6 7 8", "f 1 2 6 5", "f 2 3 7 6", "f 3 4 8 7", "f 4 1 5 8"]
    else:
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    path.write_text("# a box\n" + "\n".join(lines) + "\n")


def write_stl(path: Path, lo, hi, binary: bool = True) -> None:
    v, f = _box(lo, hi)
    if binary:
        data = b"box".ljust(80, b" ") + struct.pack("<I", len(f))
        for t in f:
            a, b, c = v[t]
            data += struct.pack("<12fH", 0, 0, 1, *a, *b, *c, 0)
        path.write_bytes(data)
    else:
        facets = "".join(
            "facet normal 0 0 1\n outer loop\n"
            + "".join(f"  vertex {x} {y} {z}\n" for x, y, z in v[t])
            + " endloop\nendfacet\n"
            for t in f
        )
        path.write_text(f"solid box\n{facets}endsolid box\n")


CAMERA = pose_matrix(
    (0.6, -0.5, 1.2), matrix_to_quat(np.array([[0.0, -1.0, 0.0], [-0.6, 0.0, -0.8], [0.8, 0.0, -0.6]]).T)
)


def _rows(m: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.12f}" for v in row) + "]" for row in m) + "]"


def scene_file(
    folder: Path,
    yellow_world: np.ndarray,
    blue_world: np.ndarray,
    *,
    units: str = "m",
    extra: str = "",
    yellow_fields: str = "",
) -> Path:
    """A sponge_stacking scene: the yellow sponge an OBJ with its frame at a corner, the blue one an STL, centred."""
    write_obj(folder / "yellow.obj", (0, 0, 0), SPONGE)
    write_stl(folder / "blue.stl", [-s / 2 for s in SPONGE], [s / 2 for s in SPONGE])
    corner = pose_matrix([-s / 2 for s in SPONGE], (0, 0, 0, 1))
    scale = 1000.0 if units == "mm" else 1.0
    entries = []
    for name, mesh, world in (
        ("yellow_sponge", "yellow.obj", yellow_world @ corner),
        ("blue_sponge", "blue.stl", blue_world),
    ):
        in_camera = invert(CAMERA) @ world
        t = ", ".join(f"{v * scale:.9f}" for v in in_camera[:3, 3])
        fields = yellow_fields if name == "yellow_sponge" else ""
        entries.append(
            f'[[objects]]\nname = "{name}"\nmesh = "{mesh}"\nrotation = {_rows(in_camera[:3, :3])}\ntranslation = [{t}]\n{fields}\n'
        )
    text = (
        f'task = "sponge_stacking"\nunits = "{units}"\n{extra}\n[camera]\nposition = [{", ".join(str(v) for v in CAMERA[:3, 3])}]\n'
        f"rotation = {_rows(CAMERA[:3, :3])}\n\n" + "\n".join(entries)
    )
    path = folder / "scene.toml"
    path.write_text(text)
    return path


YELLOW = pose_matrix((-0.15, 0.02, 0.7176), quat_from_yaw(math.radians(25)))
BLUE = pose_matrix((0.14, -0.01, 0.7176), quat_from_yaw(math.radians(-10)))


@pytest.fixture
def twin():
    t = DigitalTwin(TwinConfig(), "c0", SECRET)
    yield t
    t.close()


# -------------------------------------------------------------------------------------------------- meshes
@pytest.mark.parametrize("kind", ["obj", "obj-quads", "stl-binary", "stl-ascii"])
def test_obj_and_stl_meshes_load_with_their_triangles(tmp_path: Path, kind):
    path = tmp_path / ("m.obj" if kind.startswith("obj") else "m.stl")
    if kind.startswith("obj"):
        write_obj(path, (0, 0, 0), (0.1, 0.2, 0.3), quads=kind == "obj-quads")
    else:
        write_stl(path, (0, 0, 0), (0.1, 0.2, 0.3), binary=kind == "stl-binary")
    mesh = load_mesh(path)
    assert len(mesh.vertices) == 8 and len(mesh.faces) == 12
    centred, offset = mesh.centred()
    np.testing.assert_allclose(offset, [0.05, 0.1, 0.15], atol=1e-6)
    np.testing.assert_allclose(centred.vertices.max(axis=0), [0.05, 0.1, 0.15], atol=1e-6)


def test_a_broken_mesh_is_refused_naming_the_file(tmp_path: Path):
    path = tmp_path / "broken.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ConfigError, match=r"broken\.obj"):
        load_mesh(path)


# --------------------------------------------------------------------------------------------------- import
@pytest.mark.parametrize("units", ["m", "mm"])
def test_poses_in_the_camera_frame_become_world_poses(tmp_path: Path, units):
    imported = Real2SimImporter().load(scene_file(tmp_path, YELLOW, BLUE, units=units))
    bodies = {b.name: b for b in imported.scene.bodies}
    for name, expected in (("yellow_sponge", YELLOW), ("blue_sponge", BLUE)):
        body = bodies[name]
        assert body.shape == "mesh"
        np.testing.assert_allclose(body.pose.position, expected[:3, 3], atol=1e-6)
        assert quat_angle(body.pose.orientation, matrix_to_quat(expected[:3, :3])) < 1e-6
        np.testing.assert_allclose(body.size, SPONGE, atol=1e-6)


def test_the_twin_runs_an_imported_scene_and_the_task_is_solvable_in_it(twin, tmp_path: Path):
    reply = twin.import_scene("imported", scene_file(tmp_path, YELLOW, BLUE))
    np.testing.assert_allclose(reply.state.body("yellow_sponge").position, YELLOW[:3, 3], atol=0.002)
    solver = ReferenceSolver(twin)
    solver.run()
    ok, detail = twin.task_outcome()
    assert ok, detail + "\n" + "\n".join(solver.log)


def test_mass_centre_of_mass_inertia_and_friction_reach_the_simulator(twin, tmp_path: Path):
    fields = "mass = 0.07\ncom = [0.05, 0.0325, 0.012]\ninertia = [3e-5, 5e-5, 6e-5]\nfriction = 0.55\n"
    path = scene_file(tmp_path, YELLOW, BLUE, yellow_fields=fields)
    twin.import_scene("imported", path)
    world = twin.world
    info = pb.getDynamicsInfo(world.ids["yellow_sponge"], -1, physicsClientId=world.client)
    assert info[0] == pytest.approx(0.07)
    assert info[1] == pytest.approx(0.55)
    np.testing.assert_allclose(info[2], [3e-5, 5e-5, 6e-5], rtol=1e-6)
    # The centre of mass was given in the mesh file's frame (a corner): 5.5 mm below the box centre.
    np.testing.assert_allclose(info[3], [0.0, 0.0, 0.012 - SPONGE[2] / 2], atol=1e-9)
    np.testing.assert_allclose(world.pose("yellow_sponge")[0], YELLOW[:3, 3], atol=0.002)


def test_reimporting_reused_meshes_only_moves_the_bodies(twin, tmp_path: Path):
    twin.import_scene("first", scene_file(tmp_path, YELLOW, BLUE))
    world, client = twin.world, twin.world.client
    moved = pose_matrix((-0.2, -0.05, 0.7176), quat_from_yaw(math.radians(-30)))
    again = twin._importer.load(scene_file(tmp_path, moved, BLUE))
    assert again.reused_meshes == 2  # no mesh read again
    reply = twin.import_scene("second", tmp_path / "scene.toml")
    assert twin.world is world and twin.world.client == client  # the same world, bodies moved
    np.testing.assert_allclose(reply.state.body("yellow_sponge").position, moved[:3, 3], atol=0.002)
    assert reply.state.episode_id == "second" and reply.grant.kind == "reset"


def test_a_task_model_object_is_placed_by_its_estimated_pose(tmp_path: Path):
    cabinet = pose_matrix((0.27, 0.0, 0.76), quat_from_axis_angle((0, 0, 1), math.radians(5)))
    in_camera = invert(CAMERA) @ cabinet
    write_obj(tmp_path / "screwdriver.obj", (-0.065, -0.013, -0.013), (0.065, 0.013, 0.013))
    driver = invert(CAMERA) @ pose_matrix((-0.05, 0.0, 0.7133), (0, 0, 0, 1))
    mat = invert(CAMERA) @ pose_matrix((-0.3, 0.0, 0.703), (0, 0, 0, 1))

    def entry(name, m, mesh=""):
        t = ", ".join(f"{v:.9f}" for v in m[:3, 3])
        return f'[[objects]]\nname = "{name}"\n{mesh}rotation = {_rows(m[:3, :3])}\ntranslation = [{t}]\n'

    text = (
        f'task = "drawer_retrieval"\n[camera]\nposition = [{", ".join(str(v) for v in CAMERA[:3, 3])}]\n'
        f"rotation = {_rows(CAMERA[:3, :3])}\n"
        + entry("cabinet", in_camera)
        + entry("screwdriver", driver, 'mesh = "screwdriver.obj"\n')
        + entry("mat", mat)
    )
    (tmp_path / "drawer.toml").write_text(text)
    scene = Real2SimImporter().load(tmp_path / "drawer.toml").scene
    bodies = {b.name: b for b in scene.bodies}
    assert bodies["cabinet"].shape == "compound" and bodies["drawer"].joint is not None
    np.testing.assert_allclose(bodies["cabinet"].pose.position, cabinet[:3, 3], atol=1e-6)
    assert bodies["screwdriver"].shape == "mesh" and bodies["screwdriver"].graspable


# --------------------------------------------------------------------------------------------- bad files
def _broken(tmp_path: Path, edit: tuple[str, str] | None = None, *, drop_mesh: bool = False) -> Path:
    path = scene_file(tmp_path, YELLOW, BLUE)
    text = path.read_text()
    if edit is not None:
        assert edit[0] in text
        text = text.replace(*edit, 1)
    path.write_text(text)
    if drop_mesh:
        (tmp_path / "blue.stl").unlink()
    return path


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        pytest.param("missing-mesh", "objects.1 (blue_sponge).mesh: file not found", id="missing-mesh"),
        pytest.param("not-orthonormal", "objects.0 (yellow_sponge)", id="non-orthonormal-rotation"),
        pytest.param("nan", "objects.1 (blue_sponge).translation.1", id="nan"),
        pytest.param("camera", "camera", id="bad-camera"),
        pytest.param("unknown-task", "task:", id="unknown-task"),
        pytest.param("missing-object", "needs blue_sponge", id="task-object-missing"),
    ],
)
def test_a_bad_scene_file_is_refused_naming_the_object_and_field_and_the_twin_is_untouched(
    twin, tmp_path: Path, case, expected
):
    twin.reset("running", "sponge_stacking", 1)
    before, version = twin.snapshot(), twin.version
    good = scene_file(tmp_path, YELLOW, BLUE).read_text()
    if case == "missing-mesh":
        path = _broken(tmp_path, drop_mesh=True)
    elif case == "not-orthonormal":
        head, _, tail = good.partition("[[objects]]")
        start = tail.index("rotation = [[") + len("rotation = [[")
        end = tail.index(",", start)
        path = tmp_path / "scene.toml"
        path.write_text(head + "[[objects]]" + tail[:start] + "1.3" + tail[end:])  # a scaled first row
    elif case == "nan":
        head, sep, second = good.rpartition("[[objects]]")
        parts = second.split("translation = [", 1)
        numbers = parts[1].split("]", 1)
        values = numbers[0].split(", ")
        values[1] = "nan"
        path = tmp_path / "scene.toml"
        path.write_text(head + sep + parts[0] + "translation = [" + ", ".join(values) + "]" + numbers[1])
    elif case == "camera":
        path = _broken(tmp_path, ("[camera]\nposition = [", "[camera]\nposition = [inf, "))
    elif case == "unknown-task":
        path = _broken(tmp_path, ('task = "sponge_stacking"', 'task = "juggling"'))
    else:
        path = tmp_path / "scene.toml"
        path.write_text(good.rpartition("[[objects]]")[0])
    with pytest.raises(ConfigError) as error:
        twin.import_scene("imported", path)
    message = str(error.value)
    assert str(path) in message and expected in message, message
    if case == "not-orthonormal":
        assert "rotation" in message and "orthonormal" in message
    assert twin.version == version and twin.episode_id == "running"
    after = twin.snapshot()
    assert after.bodies == before.bodies and after.joints == before.joints


def test_the_checker_prints_world_poses_and_fails_on_a_bad_file(tmp_path: Path, capsys):
    assert real2sim.main([str(EXAMPLE)], prog="ag real2sim") == 0
    out = capsys.readouterr().out
    assert "yellow_sponge" in out and "mesh" in out
    assert real2sim.main([str(tmp_path / "nothing.toml")], prog="ag real2sim") == 2
