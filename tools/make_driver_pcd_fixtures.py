#!/usr/bin/env python3
"""Writes tests/fixtures/pcd/{velodyne,ouster,livox}.pcd: small binary PCDs with the field
layouts the common drivers' point types have when PCL saves them (pcl::io::savePCDFileBinary
packs the named fields, dropping the structs' padding):

- velodyne_pointcloud (PointXYZIRT): x y z intensity (f32), ring (u16), time (f32 seconds
  since the start of the scan);
- ouster-ros (ouster_ros::Point): x y z intensity (f32), t (u32 ns since the start of the
  scan), reflectivity (u16), ring (u16), ambient (u16), range (u32 mm);
- livox_ros_driver2 (PointXYZRTLT): x y z intensity (f32), tag (u8), line (u8), timestamp
  (f64 nanoseconds, absolute).

Point k of each file follows formulas tests/pointcloud_drivers.rs recomputes: position
(1 + 0.01 k, -0.5 + 0.02 k, 0.1 - 0.005 k), intensity 10 + k, ring (or line) k % 16.
Run from the repository root: python3 tools/make_driver_pcd_fixtures.py
"""
import numpy as np

N = 24


def header(fields, sizes, types, n):
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\n"
        f"SIZE {' '.join(map(str, sizes))}\n"
        f"TYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    ).encode()


def base(k):
    return 1 + 0.01 * k, -0.5 + 0.02 * k, 0.1 - 0.005 * k


def write(path, fields, sizes, types, dtype, rows):
    data = np.array(rows, dtype=dtype)
    assert data.dtype.itemsize == sum(sizes)
    with open(path, "wb") as f:
        f.write(header(fields, sizes, types, len(rows)))
        f.write(data.tobytes())


k = np.arange(N)
write(
    "tests/fixtures/pcd/velodyne.pcd",
    ["x", "y", "z", "intensity", "ring", "time"],
    [4, 4, 4, 4, 2, 4],
    ["F", "F", "F", "F", "U", "F"],
    np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]),
    [(*base(i), 10 + i, i % 16, i * 1e-4) for i in k],
)
write(
    "tests/fixtures/pcd/ouster.pcd",
    ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
    [4, 4, 4, 4, 4, 2, 2, 2, 4],
    ["F", "F", "F", "F", "U", "U", "U", "U", "U"],
    np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4"),
              ("reflectivity", "<u2"), ("ring", "<u2"), ("ambient", "<u2"), ("range", "<u4")]),
    [(*base(i), 10 + i, i * 50_000, 200 + i, i % 16, 300 + i, 1000 + 10 * i) for i in k],
)
write(
    "tests/fixtures/pcd/livox.pcd",
    ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
    [4, 4, 4, 4, 1, 1, 8],
    ["F", "F", "F", "F", "U", "U", "F"],
    np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("tag", "u1"),
              ("line", "u1"), ("timestamp", "<f8")]),
    [(*base(i), 10 + i, 0x10, i % 16, 1.7e18 + i * 1e4) for i in k],
)
