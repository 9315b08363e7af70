"""Robot meshes: STL reading and the decimation that keeps CPU rendering cheap (robots/mjcf.py)."""

import mujoco
import numpy as np
import pytest

from cortex_humanoid import Humanoid
from cortex_single_ur import SingleUR
from cortex_sdk.errors import SimulationError
from cortex_sdk.robots.mjcf import MAX_MESH_FACES, MESH_EXTENT_TOLERANCE, read_stl, spec_from_urdf


def _mesh_boxes(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """World-frame bounding box corners (min, max) of every mesh geom at the model's zero pose."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    boxes = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        m = model.geom_dataid[g]
        verts = model.mesh_vert[model.mesh_vertadr[m]: model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        world = verts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        boxes[model.geom(g).name or str(g)] = np.stack([world.min(0), world.max(0)])
    return boxes


def test_read_stl_merges_shared_vertices(tmp_path):
    faces = [[(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 0, 0), (0, 1, 0), (0, 0, 1)],
             [(0, 0, 0), (0, 0, 1), (1, 0, 0)], [(1, 0, 0), (0, 0, 1), (0, 1, 0)]]
    lines = ["solid t"]
    for face in faces:
        lines += ["facet normal 0 0 0", "outer loop", *(f"vertex {a} {b} {c}" for a, b, c in face), "endloop", "endfacet"]
    ascii_stl = "\n".join([*lines, "endsolid t", ""])
    path = tmp_path / "tetra.stl"
    path.write_text(ascii_stl)
    vertices, faces = read_stl(path)
    assert vertices.shape == (4, 3) and faces.shape == (4, 3)
    np.testing.assert_allclose(vertices[faces[3]], [[1, 0, 0], [0, 0, 1], [0, 1, 0]])
    (tmp_path / "junk.stl").write_bytes(b"\x00\x01garbage")
    with pytest.raises(SimulationError, match="junk.stl"):
        read_stl(tmp_path / "junk.stl")


def test_ur_meshes_are_left_as_they_are():
    spec = spec_from_urdf(SingleUR().urdf_text)
    assert spec.meshes and all(mesh.file for mesh in spec.meshes)  # none replaced: the UR's models are unchanged
    model = spec.compile()
    assert model.mesh_facenum.max() <= MAX_MESH_FACES


def test_humanoid_meshes_are_decimated_without_moving_their_surface():
    text = Humanoid().urdf_text
    full, small = spec_from_urdf(text, None).compile(), spec_from_urdf(text).compile()
    assert small.mesh_facenum.sum() < 0.4 * full.mesh_facenum.sum()  # measured: 169 576 -> 60 137
    assert np.all(small.mesh_facenum <= full.mesh_facenum)
    full_boxes, small_boxes = _mesh_boxes(full), _mesh_boxes(small)
    assert full_boxes.keys() == small_boxes.keys()
    for name in full_boxes:  # a box in the world frame: its sides may grow by up to sqrt(3) x the mesh's
        size = (full_boxes[name][1] - full_boxes[name][0]).max()
        moved = np.abs(full_boxes[name] - small_boxes[name]).max()
        assert moved < 2 * MESH_EXTENT_TOLERANCE * size, f"decimating mesh geom {name} moved its extent by {moved * 1000:.1f} mm"
