"""The surface to texture: the TSDF mesh of a run, or a Poisson surface of its fused points.

Pure functions over arrays (metres, world frame); reading the run dir lives in texture/run.py.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial import cKDTree

from engine.errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Surface:
    """A triangle mesh: vertices (M, 3) float64 metres, faces (F, 3) int64, RGB uint8 colours."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None  # (M, 3) uint8 RGB


def to_open3d(s: Surface) -> o3d.geometry.TriangleMesh:
    """The surface as an Open3D legacy TriangleMesh (colours scaled to [0, 1])."""
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(s.vertices), o3d.utility.Vector3iVector(s.faces.astype(np.int32))
    )
    if s.vertex_colors is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(s.vertex_colors / 255.0)
    return m


def from_open3d(m: o3d.geometry.TriangleMesh) -> Surface:
    """A Surface from an Open3D legacy TriangleMesh (copies the arrays)."""
    colors = None
    if m.has_vertex_colors():
        colors = np.clip(np.asarray(m.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return Surface(
        np.asarray(m.vertices, dtype=np.float64).copy(),
        np.asarray(m.triangles, dtype=np.int64).copy(),
        colors,
    )


def check_surface(s: Surface, path: object = None) -> Surface:
    """Raise InputError for a mesh that cannot be textured (no faces, bad indices, NaNs).

    Args:
        s: the surface. path: the file it came from (named in the message).

    Returns:
        s unchanged.
    """
    if len(s.faces) == 0 or len(s.vertices) < 3:
        raise InputError(
            f"mesh has {len(s.faces)} faces and {len(s.vertices)} vertices; expected a "
            "triangle mesh with at least one face",
            path=path,
        )
    if s.faces.min() < 0 or s.faces.max() >= len(s.vertices):
        raise InputError("mesh face indices out of range", path=path)
    if not np.isfinite(s.vertices).all():
        raise InputError("mesh has non-finite vertex coordinates", path=path)
    return s


def clean(s: Surface) -> Surface:
    """Remove degenerate, duplicated and unreferenced elements and non-manifold edges.

    Args:
        s: the surface.

    Returns:
        The cleaned surface.
    """
    m = to_open3d(s)
    m.remove_duplicated_vertices()
    m.remove_degenerate_triangles()
    m.remove_duplicated_triangles()
    m.remove_non_manifold_edges()
    m.remove_unreferenced_vertices()
    return from_open3d(m)


def orient_normals(
    points: npt.ArrayLike, camera_centers: npt.ArrayLike, knn: int = 20
) -> np.ndarray:
    """Unit normals of a point cloud (PCA over the k nearest points), each turned towards the
    nearest camera centre (the side of the surface the scope saw it from).

    Args:
        points: (N, 3) world points, metres.
        camera_centers: (V, 3) keyframe camera centres, world.
        knn: neighbours for the PCA normal.

    Returns:
        (N, 3) float64 unit normals.
    """
    p = np.asarray(points, dtype=np.float64)
    c = np.asarray(camera_centers, dtype=np.float64).reshape(-1, 3)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    n = np.asarray(pcd.normals).copy()
    # Turn each normal towards the nearest camera centre.
    _, nearest = cKDTree(c).query(p)
    flip = np.einsum("ij,ij->i", n, c[nearest] - p) < 0
    n[flip] *= -1
    return n


def poisson_surface(
    points: npt.ArrayLike,
    normals: npt.ArrayLike,
    colors: npt.ArrayLike | None = None,
    depth: int = 9,
    density_quantile: float = 0.05,
    support_factor: float = 3.0,
    min_component_faces: int = 50,
) -> Surface:
    """Screened Poisson surface (Open3D) of oriented points, trimmed to the supported part.

    Args:
        points: (N, 3) world points, metres. normals: (N, 3) oriented unit normals.
        colors: (N, 3) uint8 RGB per point (interpolated onto the vertices), or None.
        depth: octree depth of the Poisson solve.
        density_quantile: vertices whose Poisson density (support by samples) is below this
            quantile are removed (the extrapolated membrane).
        support_factor: vertices farther than this many median point spacings from the
            nearest input point are removed (parts with no support in the cloud).
        min_component_faces: connected parts with fewer faces are removed.

    Returns:
        The trimmed surface (vertex colours from the points when given).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 10:
        raise InputError(f"Poisson needs at least 10 points, got {len(p)}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64) / 255.0)
    # Solve the Poisson problem.
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    dens = np.asarray(dens)
    # Trim by density and by distance to the nearest input point.
    tree = cKDTree(p)
    spacing = float(np.median(tree.query(p, k=2)[0][:, 1]))
    dist, _ = tree.query(np.asarray(mesh.vertices))
    drop = (dens < np.quantile(dens, density_quantile)) | (dist > support_factor * spacing)
    mesh.remove_vertices_by_mask(drop)
    # Drop small disconnected parts.
    tri_cluster, cluster_n, _ = mesh.cluster_connected_triangles()
    tri_cluster, cluster_n = np.asarray(tri_cluster), np.asarray(cluster_n)
    if len(cluster_n):
        mesh.remove_triangles_by_mask(cluster_n[tri_cluster] < min_component_faces)
        mesh.remove_unreferenced_vertices()
    log.info(
        "poisson: %d points -> %d faces (spacing %.2e m)", len(p), len(mesh.triangles), spacing
    )
    return clean(from_open3d(mesh))


def decimate(s: Surface, target_faces: int) -> Surface:
    """Quadric decimation to at most `target_faces` faces (unchanged when already smaller).

    Args:
        s: the surface. target_faces: the face budget (> 0).

    Returns:
        The decimated surface.
    """
    if target_faces <= 0:
        raise InputError(f"target face count must be positive, got {target_faces}")
    if len(s.faces) <= target_faces:
        return s
    m = to_open3d(s).simplify_quadric_decimation(int(target_faces))
    return clean(from_open3d(m))


def subdivide(s: Surface, target_faces: int) -> Surface:
    """Midpoint subdivision until the mesh has at least `target_faces` faces (for benches).

    Args:
        s: the surface. target_faces: the face count to reach.

    Returns:
        The subdivided surface.
    """
    m = to_open3d(s)
    while len(m.triangles) < target_faces:
        m = m.subdivide_midpoint(1)
    return from_open3d(m)
