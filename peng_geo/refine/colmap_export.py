"""The refined reference map as a COLMAP model (``cameras.bin``, ``images.bin``, ``points3D.bin`` via pycolmap).

* one PINHOLE camera per distinct set of intrinsics (the store's crops share one);
* one image per reference view, named ``<store crop file name>`` (``crops/<view>.jpg`` of the store, so COLMAP's
  ``--image_path`` is the store folder), posed with the refined node position and yaw (world-to-camera, the graph's
  local frame in metres: x east, y north, z up);
* 3D points: the matches of every pair the store holds (along each edge, both directions) triangulated again with the
  refined poses (``solvers.triangulate``, the store's reprojection threshold and minimum angle), so each point
  reprojects into both crops within that threshold; a keypoint observes at most one point (first pair wins).

Pixel coordinates move to COLMAP's convention (+0.5) in ``solvers`` only (``to_colmap_pixels``,
``make_colmap_camera``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from peng_geo.imagery import camera_rotation
from peng_geo.references.store import DIRECTIONS, ReferenceStore
from peng_geo.references.views import View
from solvers import Pose, make_colmap_camera, to_colmap_pixels, triangulate


def refined_view_pose(view: View, xy: np.ndarray, yaw_correction_deg: float, camera_height_m: float) -> Pose:
    """World-to-camera pose of ``view`` for its node's refined position ``xy`` (2,) and yaw correction."""
    return Pose.from_center(camera_rotation(view.heading_deg + yaw_correction_deg),
                            np.array([xy[0], xy[1], camera_height_m]))


def export_colmap(store: ReferenceStore, xy: np.ndarray, dyaw: np.ndarray, camera_height_m: float,
                  out: Path) -> dict[str, int]:
    """Write the model into folder ``out`` (binary). ``xy`` (N, 2) refined node positions, ``dyaw`` (N,) yaw
    corrections (degrees). Returns counts {cameras, images, points3D, observations}."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    views = store.all_views()
    cam_ids: dict[tuple, int] = {}
    camera_of: dict[str, int] = {}           # view -> camera id
    image_ids: dict[str, int] = {}
    poses: dict[str, Pose] = {}
    used: dict[str, dict[int, int]] = {}     # view -> keypoint index -> point2D index in the image
    obs_points: dict[str, list[np.ndarray]] = {}
    for v in views:
        key = (v.camera.fx, v.camera.fy, v.camera.cx, v.camera.cy, v.camera.width, v.camera.height)
        if key not in cam_ids:
            cam = make_colmap_camera(v.camera)
            cam.camera_id = len(cam_ids) + 1
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cam.camera_id
        camera_of[v.name] = cam_ids[key]
        image_ids[v.name] = len(image_ids) + 1
        poses[v.name] = refined_view_pose(v, xy[v.node], float(dyaw[v.node]), camera_height_m)
        used[v.name], obs_points[v.name] = {}, []
    tracks = _triangulate_pairs(store, poses, used, obs_points)
    for name, iid in image_ids.items():
        kp = np.array(obs_points[name]).reshape(-1, 2)
        image = pycolmap.Image(name=store.crop_file(name).relative_to(store.root).as_posix(),
                               keypoints=to_colmap_pixels(kp), camera_id=camera_of[name], image_id=iid)
        p = poses[name]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), p.t))
    n_obs = 0
    for X, (na, ia), (nb, ib) in tracks:
        track = pycolmap.Track()
        track.add_element(image_ids[na], ia)
        track.add_element(image_ids[nb], ib)
        rec.add_point3D(X, track, np.array([128, 128, 128], np.uint8))
        n_obs += 2
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
    return {"cameras": len(cam_ids), "images": len(image_ids), "points3D": len(tracks), "observations": n_obs}


def _triangulate_pairs(store: ReferenceStore, poses: dict[str, Pose], used: dict[str, dict[int, int]],
                       obs_points: dict[str, list[np.ndarray]]) -> list[tuple[np.ndarray, tuple, tuple]]:
    """Points (X (3,), (view a, point2D index), (view b, point2D index)) of every stored pair, triangulated with the
    refined poses; fills ``used`` and ``obs_points`` (the keypoints each image observes, OpenCV pixels)."""
    opts = store.config.priors
    out = []
    for e in range(len(store.graph.edges)):
        prior = store.edge_prior(e)
        if prior is None:
            continue
        for d in DIRECTIONS:
            for p in prior.pairs[d]:
                if len(p.index_a) == 0 or p.view_a not in poses or p.view_b not in poses:
                    continue
                va, vb = store.view(p.view_a), store.view(p.view_b)
                ka = store.features(va).keypoints[p.index_a]
                kb = store.features(vb).keypoints[p.index_b]
                X, valid = triangulate(ka, kb, va.camera, poses[va.name], vb.camera, poses[vb.name],
                                       max_reprojection_error_px=opts.triangulation_max_error_px,
                                       min_triangulation_angle_deg=opts.min_triangulation_angle_deg, min_depth=0.5)
                for k in np.flatnonzero(valid):
                    ia, ib = int(p.index_a[k]), int(p.index_b[k])
                    if ia in used[va.name] or ib in used[vb.name]:
                        continue
                    used[va.name][ia] = len(obs_points[va.name])
                    obs_points[va.name].append(ka[k])
                    used[vb.name][ib] = len(obs_points[vb.name])
                    obs_points[vb.name].append(kb[k])
                    out.append((X[k], (va.name, used[va.name][ia]), (vb.name, used[vb.name][ib])))
    return out
