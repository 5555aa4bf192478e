"""The one-bounce ray cast of a set's mesh is kept for the same camera and geometry, and made
anew when either changes (``tofeval.effects.indirect.indirect_map``)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from tofeval.effects import indirect
from tofeval.sets.format import CameraInfo
from tofeval.sim.scene import Mesh


def _corner(depth: float) -> Mesh:
    # a floor and a wall meeting 0.2 m below the axis, depth m in front of a 24 x 18 px camera
    v = np.array([[-1, 0.2, 0.2], [1, 0.2, 0.2], [1, 0.2, depth], [-1, 0.2, depth],
                  [-1, -1, depth], [1, -1, depth]], dtype=np.float64)
    t = np.array([[0, 1, 2], [0, 2, 3], [3, 2, 5], [3, 5, 4]], dtype=np.int32)
    return Mesh(o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                          o3d.utility.Vector3iVector(t)))


def _camera(fx: float) -> CameraInfo:
    return CameraInfo(width=24, height=18, fx=fx, fy=fx, cx=11.5, cy=8.5,
                      frequencies_hz=(100e6,), illumination="flood")


def test_the_same_camera_and_mesh_reuse_the_ray_cast_and_others_do_not(monkeypatch):
    monkeypatch.setattr(indirect, "_MEMO", {})
    calls = []
    real = indirect._converged_map

    def counted(camera, scene):
        calls.append(1)
        return real(camera, scene)

    monkeypatch.setattr(indirect, "_converged_map", counted)
    a = indirect.indirect_map(_camera(17.0), _corner(1.0))
    b = indirect.indirect_map(_camera(17.0), _corner(1.0))  # a new Mesh of the same geometry
    assert b is a and len(calls) == 1
    assert np.abs(a.ratio).max() > 0  # the floor lights the wall: something was cast
    c = indirect.indirect_map(_camera(18.0), _corner(1.0))
    d = indirect.indirect_map(_camera(17.0), _corner(1.2))
    assert len(calls) == 3 and c is not a and d is not a
    assert not a.ratio.flags.writeable  # what is kept cannot be changed by a caller
