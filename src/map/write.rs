//! Writes a map's files into its output folder (formats in [`crate::map::output`]).

use std::path::{Path, PathBuf};

use crate::map::PointSource;
use crate::map::build::MapResult;
use crate::map::output::{
    OutputError, Overview, TruthFootprint, write_map_mcap, write_map_pcd, write_map_ply,
    write_objects_csv, write_objects_json, write_overview_png,
};

/// The names of the files [`write_map_outputs`] writes, in order.
pub const MAP_FILES: [&str; 6] = [
    "map.ply",
    "map.pcd",
    "objects.csv",
    "objects.json",
    "map.mcap",
    "overview.png",
];

/// Writes `map.ply`, `map.pcd`, `objects.csv`, `objects.json`, `map.mcap` and `overview.png`
/// into `dir` (created if needed); returns their paths.
pub fn write_map_outputs(dir: &Path, result: &MapResult) -> Result<Vec<PathBuf>, OutputError> {
    std::fs::create_dir_all(dir).map_err(|source| OutputError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let [ply, pcd, csv, json, mcap, png] = MAP_FILES.map(|f| dir.join(f));
    let objects = &result.report.objects;
    write_map_ply(&ply, &result.points)?;
    write_map_pcd(&pcd, &result.points)?;
    write_objects_csv(&csv, objects)?;
    write_objects_json(&json, objects)?;
    let stamp = result.path.last().map_or(0.0, |p| p.stamp_s);
    write_map_mcap(&mcap, &result.points, objects, &result.path, stamp)?;
    let scan_points: Vec<[f64; 2]> = result
        .points
        .iter()
        .filter(|p| p.source == PointSource::Lidar)
        .map(|p| [p.xyz[0], p.xyz[1]])
        .collect();
    let truth: Vec<TruthFootprint> = result
        .truth_objects
        .iter()
        .map(|o| TruthFootprint {
            position_m: o.position,
            yaw_rad: o.yaw_rad,
            width_m: o.width_m,
            depth_m: o.depth_m,
            height_m: o.height_m,
        })
        .collect();
    write_overview_png(
        &png,
        &Overview {
            path: &result.path,
            scan_points: &scan_points,
            objects,
            truth: &truth,
        },
    )?;
    Ok(vec![ply, pcd, csv, json, mcap, png])
}
