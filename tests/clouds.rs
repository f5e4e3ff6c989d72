//! Point clouds as the LiDAR drivers write them: PCD fixtures with velodyne_pointcloud's,
//! ouster-ros's and livox_ros_driver2's field layouts (tests/fixtures/pcd, written by
//! tools/make_driver_pcd_fixtures.py), read back against the formulas that made them.

use lidarcam::pointcloud::read_cloud;

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pcd")
        .join(name)
}

/// Point k: (1 + 0.01 k, -0.5 + 0.02 k, 0.1 - 0.005 k), intensity 10 + k, ring k % 16, as
/// written in f32.
fn check_points(cloud: &lidarcam::pointcloud::PointCloud, name: &str) {
    assert_eq!(cloud.len(), 24, "{name}");
    let intensity = cloud.intensity.as_ref().expect("intensity");
    let ring = cloud.ring.as_ref().expect("ring");
    for (k, p) in cloud.points.iter().enumerate() {
        let kf = k as f64;
        let want = [1.0 + 0.01 * kf, -0.5 + 0.02 * kf, 0.1 - 0.005 * kf];
        for (got, want) in [p.x, p.y, p.z].iter().zip(want) {
            assert!(
                (got - want).abs() < 1e-6,
                "{name} point {k}: {got} vs {want}"
            );
        }
        assert_eq!(intensity[k], 10.0 + k as f32, "{name} point {k}");
        assert_eq!(ring[k] as usize, k % 16, "{name} point {k}");
    }
}

#[test]
fn each_drivers_pcd_layout_reads_with_its_time_in_seconds() {
    let _exclusive = crate::common::cpu_exclusive();
    // velodyne_pointcloud: f32 `time`, seconds since the scan's start.
    let v = read_cloud(&fixture("velodyne.pcd")).unwrap();
    check_points(&v, "velodyne");
    for (k, t) in v.time.as_ref().unwrap().iter().enumerate() {
        assert!((t - k as f64 * 1e-4).abs() < 1e-9, "velodyne time {k}: {t}");
    }
    // ouster-ros: u32 `t`, nanoseconds since the scan's start; `intensity` wins over
    // `reflectivity`.
    let o = read_cloud(&fixture("ouster.pcd")).unwrap();
    check_points(&o, "ouster");
    for (k, t) in o.time.as_ref().unwrap().iter().enumerate() {
        assert_eq!(*t, k as f64 * 50_000.0 / 1e9, "ouster t {k}");
    }
    // livox_ros_driver2: f64 `timestamp` in nanoseconds (absolute), `line` as the ring.
    let l = read_cloud(&fixture("livox.pcd")).unwrap();
    check_points(&l, "livox");
    for (k, t) in l.time.as_ref().unwrap().iter().enumerate() {
        let want = (1.7e18 + k as f64 * 1e4) / 1e9;
        assert!(
            (t - want).abs() < 1e-6,
            "livox timestamp {k}: {t} vs {want}"
        );
    }
    // Consecutive Livox stamps are 10 us apart (to the f64's 256 ns at 1.7e18 ns).
    let lt = l.time.as_ref().unwrap();
    assert!(((lt[1] - lt[0]) - 1e-5).abs() < 3e-7, "{}", lt[1] - lt[0]);
}
