"""The scan as every registration method sees it, built once per `register` call."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.registration import toolbox as tb
from echogui.core.registration.params import RegistrationParams


@dataclass
class ScanContext:
    scan: object                  # open3d PointCloud: the scan at fit.voxel_m, normals toward anterior
    scan_pts: np.ndarray          # its points (N,3), {B}
    tree: cKDTree                 # over scan_pts
    head: np.ndarray              # unit head axis in {B} (checked perpendicular to anterior)
    anterior: np.ndarray          # unit anterior axis in {B}
    points: np.ndarray            # the preprocessed cloud as given (full resolution)
    normals: np.ndarray | None    # its normals, if given
    _fpfh: object = field(default=None, repr=False)
    _start: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, points, normals, head, anterior, params: RegistrationParams) -> "ScanContext":
        scan = tb.with_normals(points, params.fit.voxel_m, params.fit.normal_radius_m, anterior)
        scan_pts = np.asarray(scan.points)
        return cls(scan=scan, scan_pts=scan_pts, tree=cKDTree(scan_pts), head=head, anterior=anterior,
                   points=points, normals=normals)

    def fpfh(self, radius_m):
        """The scan's FPFH features (computed once)."""
        if self._fpfh is None:
            self._fpfh = tb.fpfh(self.scan, radius_m)
        return self._fpfh

    def start_copy(self, voxel_m):
        """(cloud, points) of the scan at `voxel_m` with unit normals, for coarse starts (memoised)."""
        if voxel_m not in self._start:
            ss = self.scan.voxel_down_sample(voxel_m)
            if ss.has_normals():  # voxel averages of unit normals: unit again for point-to-plane
                n = np.asarray(ss.normals)
                ss.normals = type(ss.normals)(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
            self._start[voxel_m] = (ss, np.asarray(ss.points))
        return self._start[voxel_m]

    def surface(self):
        """(points, normals, tree) for fits that want the full-resolution surface: the given
        cloud and normals when both are there, else the voxel scan."""
        if self.normals is None or len(self.normals) != len(self.points):
            return self.scan_pts, np.asarray(self.scan.normals), self.tree
        return self.points, self.normals, None
