//! Across-frames fusion for the 3D map (design.md section 5): a voxel grid that merges the
//! map's points so the cloud stays bounded however long the drive, and a tracker that
//! associates the per-frame object observations into physical objects.
//!
//! Frames: everything here is in the world frame (`odom`, metres, radians); nothing is
//! transformed.
//!
//! Memory: [`VoxelGrid`] holds one running sum per occupied voxel (bounded by the occupied
//! volume, optionally by a hard cap); [`ObjectTracker`] holds per object O(1) running sums plus
//! at most [`TrackerConfig::max_samples`] observations for the robust estimates.
//!
//! Not for: placing one frame's points or footprints in the world (the caller does that with
//! the robot pose), nor writing the map out.

use std::collections::{HashMap, HashSet};

use kiddo::{ImmutableKdTree, MutableKdTree, SquaredEuclidean};

use super::{HeightMethod, MapObject, MapPoint, ObjectObservation, ObjectSpread, PointSource};

// ---------------------------------------------------------------------------------------------
// Voxel grid
// ---------------------------------------------------------------------------------------------

/// Running sums of the points that fell in one voxel. Positions are summed relative to the
/// voxel's corner so the sums keep their precision far from the origin.
#[derive(Debug, Clone, Copy, Default)]
struct VoxelAcc {
    offset_sum: [f64; 3],
    rgb_sum: [u64; 3],
    count: u64,
}

/// Counts kept by a [`VoxelGrid`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VoxelStats {
    /// LiDAR points merged into a voxel (new or existing).
    pub inserted_lidar: u64,
    /// Virtual points merged into a voxel (new or existing).
    pub inserted_virtual: u64,
    /// Points dropped because they needed a new voxel past the cap.
    pub dropped_cap: u64,
    /// Points dropped because a coordinate was NaN or infinite (or so far away that its voxel
    /// index does not fit an `i32`).
    pub rejected_non_finite: u64,
    /// Occupied LiDAR voxels.
    pub voxels_lidar: usize,
    /// Occupied virtual voxels.
    pub voxels_virtual: usize,
}

/// Merges map points on a regular voxel grid (world frame, cubic voxels of `voxel_m`, the
/// voxel of a point is `floor(xyz / voxel_m)`).
///
/// LiDAR and virtual points are kept in two separate voxel sets, so both kinds survive where
/// they overlap and a LiDAR point is never replaced by (nor averaged with) a virtual one.
/// Each occupied voxel gives one output point: the mean position of the points that fell in
/// it, their mean colour, and its kind. Memory grows with the number of occupied voxels, not
/// with the number of inserts; [`VoxelGrid::with_max_voxels`] adds a hard cap on the total
/// (both kinds together) past which points needing a new voxel are dropped and counted.
#[derive(Debug, Clone)]
pub struct VoxelGrid {
    voxel_m: f64,
    max_voxels: usize,
    lidar: HashMap<[i32; 3], VoxelAcc>,
    virtual_: HashMap<[i32; 3], VoxelAcc>,
    stats: VoxelStats,
}

impl VoxelGrid {
    /// A grid of cubic voxels `voxel_m` on a side, without a cap.
    ///
    /// Panics if `voxel_m` is not finite and positive.
    pub fn new(voxel_m: f64) -> Self {
        Self::with_max_voxels(voxel_m, usize::MAX)
    }

    /// A grid of cubic voxels `voxel_m` on a side holding at most `max_voxels` voxels (LiDAR
    /// and virtual together).
    ///
    /// Panics if `voxel_m` is not finite and positive.
    pub fn with_max_voxels(voxel_m: f64, max_voxels: usize) -> Self {
        assert!(
            voxel_m.is_finite() && voxel_m > 0.0,
            "voxel size must be finite and positive, got {voxel_m}"
        );
        Self {
            voxel_m,
            max_voxels,
            lidar: HashMap::new(),
            virtual_: HashMap::new(),
            stats: VoxelStats::default(),
        }
    }

    /// The voxel size, metres.
    pub fn voxel_m(&self) -> f64 {
        self.voxel_m
    }

    /// The voxel index of a position, or `None` if it is not finite or out of `i32` range.
    fn key(&self, xyz: &[f64; 3]) -> Option<[i32; 3]> {
        let mut key = [0i32; 3];
        for (k, &c) in key.iter_mut().zip(xyz) {
            let v = (c / self.voxel_m).floor();
            if !v.is_finite() || v < i32::MIN as f64 || v > i32::MAX as f64 {
                return None;
            }
            *k = v as i32;
        }
        Some(key)
    }

    /// Merges one point into its voxel.
    pub fn insert(&mut self, point: &MapPoint) {
        let Some(key) = self.key(&point.xyz) else {
            self.stats.rejected_non_finite += 1;
            return;
        };
        let full = self.len() >= self.max_voxels;
        let map = match point.source {
            PointSource::Lidar => &mut self.lidar,
            PointSource::Virtual => &mut self.virtual_,
        };
        let acc = match map.get_mut(&key) {
            Some(acc) => acc,
            None if full => {
                self.stats.dropped_cap += 1;
                return;
            }
            None => map.entry(key).or_default(),
        };
        for (i, &k) in key.iter().enumerate() {
            acc.offset_sum[i] += point.xyz[i] - k as f64 * self.voxel_m;
            acc.rgb_sum[i] += u64::from(point.rgb[i]);
        }
        acc.count += 1;
        match point.source {
            PointSource::Lidar => self.stats.inserted_lidar += 1,
            PointSource::Virtual => self.stats.inserted_virtual += 1,
        }
    }

    /// Merges every point of `points`.
    pub fn insert_all<'a, I: IntoIterator<Item = &'a MapPoint>>(&mut self, points: I) {
        for p in points {
            self.insert(p);
        }
    }

    /// Occupied voxels, LiDAR and virtual together (the number of points [`Self::points`]
    /// returns).
    pub fn len(&self) -> usize {
        self.lidar.len() + self.virtual_.len()
    }

    /// Whether no voxel is occupied.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Points merged so far (both kinds; dropped and rejected ones not counted).
    pub fn inserted(&self) -> u64 {
        self.stats.inserted_lidar + self.stats.inserted_virtual
    }

    /// The grid's counts.
    pub fn stats(&self) -> VoxelStats {
        VoxelStats {
            voxels_lidar: self.lidar.len(),
            voxels_virtual: self.virtual_.len(),
            ..self.stats
        }
    }

    /// One point per occupied voxel: the LiDAR voxels first, then the virtual ones, each set
    /// in voxel-index order (so the output does not depend on hashing).
    pub fn points(&self) -> Vec<MapPoint> {
        let mut out = Vec::with_capacity(self.len());
        for (map, source) in [
            (&self.lidar, PointSource::Lidar),
            (&self.virtual_, PointSource::Virtual),
        ] {
            let mut keys: Vec<&[i32; 3]> = map.keys().collect();
            keys.sort_unstable();
            for key in keys {
                let acc = &map[key];
                let n = acc.count as f64;
                let mut xyz = [0.0; 3];
                let mut rgb = [0u8; 3];
                for i in 0..3 {
                    xyz[i] = key[i] as f64 * self.voxel_m + acc.offset_sum[i] / n;
                    rgb[i] = ((acc.rgb_sum[i] as f64 / n).round()).clamp(0.0, 255.0) as u8;
                }
                out.push(MapPoint { xyz, rgb, source });
            }
        }
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Object tracker
// ---------------------------------------------------------------------------------------------

/// Settings of an [`ObjectTracker`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// Smallest association gate, metres: an observation joins an object only if their
    /// footprint centres are closer than `max(gate_min_m, gate_width_factor * max(widths))`.
    pub gate_min_m: f64,
    /// See [`Self::gate_min_m`].
    pub gate_width_factor: f64,
    /// Observations kept per object for the robust estimates (a decimating buffer: when full,
    /// every other one is dropped and from then on only every 2nd, 4th, ... is kept, so the
    /// kept ones stay spread evenly over the object's whole history). At least 2.
    pub max_samples: usize,
    /// Observations further than this many robust standard deviations (1.4826 MAD with the
    /// small-sample correction, or for positions the median distance / sqrt(2 ln 2), the
    /// Rayleigh equivalent) from the median are outliers: left out of the fused estimate and
    /// of the spread. Default 3.5.
    pub outlier_sigmas: f64,
    /// At the final merge, two objects closer than the gate are kept apart if they were seen
    /// in the same frame in more than this fraction of the less-seen one's frames (the
    /// detector saw two things there). 1.0 merges whatever is within the gate.
    pub max_coobserved_fraction: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            gate_min_m: 0.35,
            gate_width_factor: 0.6,
            max_samples: 256,
            outlier_sigmas: 3.5,
            max_coobserved_fraction: 0.5,
        }
    }
}

impl TrackerConfig {
    /// The association (and merge) gate between two footprints of these widths, metres.
    pub fn gate_m(&self, width_a_m: f64, width_b_m: f64) -> f64 {
        let w = width_a_m.max(width_b_m);
        let w = if w.is_finite() { w } else { 0.0 };
        self.gate_min_m.max(self.gate_width_factor * w)
    }
}

/// Counts kept by an [`ObjectTracker`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TrackerStats {
    /// Observations given to the tracker.
    pub observations: u64,
    /// Observations that joined an existing object.
    pub joined: u64,
    /// Observations that started a new object.
    pub started: u64,
    /// Observations ignored because their position or width was not finite.
    pub rejected_non_finite: u64,
}

/// What the robust estimates need of one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    frame: usize,
    xy: [f64; 2],
    yaw: f64,
    width: f64,
    height: Option<f64>,
    height_ray: Option<f64>,
}

/// One object being tracked.
#[derive(Debug, Clone)]
struct Track {
    /// Order of first sighting (creation order; the smaller one survives a merge).
    first_seq: usize,
    /// Observations joined (all of them, not only the kept samples).
    observations: u64,
    /// Distinct frames seen; equals `observations` unless merged with an object seen in the
    /// same frames (then an estimate when the buffers were decimated).
    frames: u64,
    last_frame: usize,
    /// Running sums over all observations: position, width (the association uses their
    /// means), colour.
    xy_sum: [f64; 2],
    width_sum: f64,
    rgb_sum: [u64; 3],
    /// Decimating buffer: the observations of index (in this track) a multiple of `stride`.
    samples: Vec<Sample>,
    stride: u64,
    /// Where the track is in the kd-tree (exactly the point added, so it can be removed).
    tree_xy: [f64; 2],
    alive: bool,
}

impl Track {
    fn mean_xy(&self) -> [f64; 2] {
        let n = self.observations as f64;
        [self.xy_sum[0] / n, self.xy_sum[1] / n]
    }

    fn mean_width(&self) -> f64 {
        self.width_sum / self.observations as f64
    }

    fn offer(&mut self, sample: Sample, cap: usize) {
        let idx = self.observations - 1; // already counted
        if !idx.is_multiple_of(self.stride) {
            return;
        }
        if self.samples.len() >= cap {
            decimate(&mut self.samples);
            self.stride *= 2;
            if !idx.is_multiple_of(self.stride) {
                return;
            }
        }
        self.samples.push(sample);
    }
}

/// Keeps the samples at even positions.
fn decimate(samples: &mut Vec<Sample>) {
    let mut i = 0;
    samples.retain(|_| {
        let keep = i % 2 == 0;
        i += 1;
        keep
    });
}

/// Associates per-frame [`ObjectObservation`]s (world frame) into physical objects and fuses
/// their estimates.
///
/// Rules:
/// - **gate**: an observation may join an object if their footprint centres are closer than
///   [`TrackerConfig::gate_m`] of the observation's width and the object's mean width; the
///   object's position for the gate is the mean of all its observations so far (kept in a
///   kiddo kd-tree, moved on every join).
/// - **one per object per frame**: the observations of one frame are assigned greedily,
///   nearest pair first, over all (observation, object) pairs within their gates, each object
///   and each observation used once; an object already given an observation of that frame
///   (by an earlier call) takes no other. An observation left over joins its next-nearest
///   free object within the gate, or else starts a new object.
/// - **fusion** (at [`ObjectTracker::finish`], over the kept samples): position, width and
///   both heights are the mean of the inliers around the median (component-wise median for
///   the position, outliers beyond [`TrackerConfig::outlier_sigmas`] robust sigmas left
///   out); yaw is fused modulo pi (doubled-angle circular mean, then the same inlier
///   trimming on the residuals, then the sense, `yaw` or `yaw + pi`, the inliers mostly
///   face); colour is the mean over all observations. Spreads are sample standard deviations
///   (n - 1) over the inliers: for the position the RMS distance of the inlier positions
///   from the fused one; for yaw the RMS of the residuals modulo pi.
/// - **merge** (at `finish`): objects whose fused positions are closer than the gate of their
///   fused widths are merged, nearest pairs first, until none is, unless they were seen
///   together in the same frames (see [`TrackerConfig::max_coobserved_fraction`]).
#[derive(Debug)]
pub struct ObjectTracker {
    config: TrackerConfig,
    tracks: Vec<Track>,
    tree: MutableKdTree<f64, 2>,
    /// Set when kiddo refused an add (more than a bucket of objects at one exact point):
    /// from then on the candidates come from a linear scan.
    tree_broken: bool,
    /// The largest mean width of any object, for the candidate search radius.
    max_width: f64,
    stats: TrackerStats,
}

impl Default for ObjectTracker {
    fn default() -> Self {
        Self::new(TrackerConfig::default())
    }
}

impl ObjectTracker {
    /// An empty tracker.
    ///
    /// Panics if `config.max_samples < 2`.
    pub fn new(config: TrackerConfig) -> Self {
        assert!(config.max_samples >= 2, "max_samples must be at least 2");
        Self {
            config,
            tracks: Vec::new(),
            tree: MutableKdTree::default(),
            tree_broken: false,
            max_width: 0.0,
            stats: TrackerStats::default(),
        }
    }

    /// The tracker's settings.
    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// Objects being tracked (before the merge and the `min_frames` filter of
    /// [`Self::finish`]).
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    /// Whether no object is tracked yet.
    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    /// The tracker's counts.
    pub fn stats(&self) -> TrackerStats {
        self.stats
    }

    /// Adds one observation; same as [`Self::observe_frame`] with a one-element slice.
    pub fn observe(&mut self, observation: &ObjectObservation) -> Option<usize> {
        self.observe_frame(std::slice::from_ref(observation))[0]
    }

    /// Adds the observations of one frame (a slice holding several frames is split into runs
    /// of equal `frame`, taken in order). Returns, per observation, the tracker's internal
    /// index of the object it joined or started (`None` if it was rejected as non-finite).
    /// These indices are stable while tracking but are not the ids [`Self::finish`] gives.
    ///
    /// Frames are expected in non-decreasing order: the one-observation-per-object-per-frame
    /// rule compares with the frame an object was last seen in.
    pub fn observe_frame(&mut self, observations: &[ObjectObservation]) -> Vec<Option<usize>> {
        let mut out = Vec::with_capacity(observations.len());
        for run in observations.chunk_by(|a, b| a.frame == b.frame) {
            out.extend(self.observe_one_frame(run));
        }
        out
    }

    fn observe_one_frame(&mut self, obs: &[ObjectObservation]) -> Vec<Option<usize>> {
        let mut result: Vec<Option<usize>> = vec![None; obs.len()];
        let mut valid = vec![false; obs.len()];
        // Candidate pairs (distance, observation, track) within the pair's gate.
        let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
        for (i, o) in obs.iter().enumerate() {
            self.stats.observations += 1;
            if !(o.position_m[0].is_finite()
                && o.position_m[1].is_finite()
                && o.width_m.is_finite())
            {
                self.stats.rejected_non_finite += 1;
                continue;
            }
            valid[i] = true;
            let radius = self.config.gate_m(o.width_m, self.max_width);
            for (d, j) in self.candidates(&o.position_m, radius) {
                let t = &self.tracks[j];
                if t.last_frame == o.frame {
                    continue;
                }
                if d < self.config.gate_m(o.width_m, t.mean_width()) {
                    pairs.push((d, i, j));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut track_taken: HashSet<usize> = HashSet::new();
        for &(_, i, j) in &pairs {
            if result[i].is_none() && !track_taken.contains(&j) {
                result[i] = Some(j);
                track_taken.insert(j);
            }
        }
        for (i, o) in obs.iter().enumerate() {
            if !valid[i] {
                continue;
            }
            match result[i] {
                Some(j) => {
                    self.stats.joined += 1;
                    self.join(j, o);
                }
                None => {
                    self.stats.started += 1;
                    result[i] = Some(self.start(o));
                }
            }
        }
        result
    }

    /// Tracks whose gating position is within `radius` of `xy`, with their distances.
    fn candidates(&self, xy: &[f64; 2], radius: f64) -> Vec<(f64, usize)> {
        if self.tree_broken {
            return self
                .tracks
                .iter()
                .enumerate()
                .map(|(j, t)| (dist(&t.tree_xy, xy), j))
                .filter(|&(d, _)| d <= radius)
                .collect();
        }
        self.tree
            .query(xy)
            .within::<SquaredEuclidean<f64>>(radius * radius)
            .execute()
            .into_iter()
            .map(|r| (r.distance.sqrt(), r.item as usize))
            .collect()
    }

    fn tree_add(&mut self, xy: [f64; 2], j: usize) {
        if !self.tree_broken && self.tree.add(&xy, j as u32).is_err() {
            self.tree_broken = true;
        }
    }

    fn start(&mut self, o: &ObjectObservation) -> usize {
        let j = self.tracks.len();
        let xy = o.position_m;
        self.tracks.push(Track {
            first_seq: j,
            observations: 0,
            frames: 0,
            last_frame: o.frame,
            xy_sum: [0.0; 2],
            width_sum: 0.0,
            rgb_sum: [0; 3],
            samples: Vec::new(),
            stride: 1,
            tree_xy: xy,
            alive: true,
        });
        self.tree_add(xy, j);
        self.accumulate(j, o);
        j
    }

    fn join(&mut self, j: usize, o: &ObjectObservation) {
        self.accumulate(j, o);
        let new_xy = self.tracks[j].mean_xy();
        let old_xy = self.tracks[j].tree_xy;
        if new_xy != old_xy {
            if !self.tree_broken {
                self.tree.remove(&old_xy, j as u32);
            }
            self.tracks[j].tree_xy = new_xy;
            self.tree_add(new_xy, j);
        }
    }

    fn accumulate(&mut self, j: usize, o: &ObjectObservation) {
        let cap = self.config.max_samples;
        let t = &mut self.tracks[j];
        t.observations += 1;
        t.frames += 1;
        t.last_frame = o.frame;
        t.xy_sum[0] += o.position_m[0];
        t.xy_sum[1] += o.position_m[1];
        t.width_sum += o.width_m;
        for c in 0..3 {
            t.rgb_sum[c] += u64::from(o.rgb[c]);
        }
        t.offer(
            Sample {
                frame: o.frame,
                xy: o.position_m,
                yaw: o.yaw_rad,
                width: o.width_m,
                height: o.height_m.filter(|h| h.is_finite()),
                height_ray: o.height_ray_m.filter(|h| h.is_finite()),
            },
            cap,
        );
        let w = t.mean_width();
        self.max_width = self.max_width.max(w);
    }

    /// The map's objects: the tracked objects merged (see the type's rules), those seen in at
    /// least `min_frames` frames, ids renumbered from 0 in order of first sighting. The tracker
    /// is left as it was, so this can be called for intermediate maps too.
    pub fn finish(&self, min_frames: usize) -> Vec<MapObject> {
        let mut tracks = self.tracks.clone();
        let mut fused: Vec<Fused> = tracks.iter().map(|t| fuse(t, &self.config)).collect();
        self.merge_pass(&mut tracks, &mut fused);
        let mut order: Vec<usize> = (0..tracks.len())
            .filter(|&j| tracks[j].alive && tracks[j].frames >= min_frames as u64)
            .collect();
        order.sort_by_key(|&j| tracks[j].first_seq);
        order
            .into_iter()
            .enumerate()
            .map(|(id, j)| map_object(id, &tracks[j], &fused[j]))
            .collect()
    }

    /// Merges objects whose fused footprints are within the gate, nearest pairs first (each
    /// round a greedy matching over the pairs, so each object merges at most once a round),
    /// until a round merges nothing.
    fn merge_pass(&self, tracks: &mut [Track], fused: &mut [Fused]) {
        loop {
            let alive: Vec<usize> = (0..tracks.len()).filter(|&j| tracks[j].alive).collect();
            if alive.len() < 2 {
                return;
            }
            let points: Vec<[f64; 2]> = alive.iter().map(|&j| fused[j].xy).collect();
            let max_width = alive.iter().map(|&j| fused[j].width).fold(0.0, f64::max);
            let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
            match ImmutableKdTree::<f64, 2>::new_from_slice(&points) {
                Ok(tree) => {
                    for (a, &ja) in alive.iter().enumerate() {
                        let radius = self.config.gate_m(fused[ja].width, max_width);
                        let found = tree
                            .query(&points[a])
                            .within::<SquaredEuclidean<f64>>(radius * radius)
                            .execute();
                        for r in found {
                            let b = r.item as usize;
                            if b > a {
                                pairs.push((r.distance.sqrt(), ja, alive[b]));
                            }
                        }
                    }
                }
                Err(_) => {
                    for (a, &ja) in alive.iter().enumerate() {
                        for (b, &jb) in alive.iter().enumerate().skip(a + 1) {
                            pairs.push((dist(&points[a], &points[b]), ja, jb));
                        }
                    }
                }
            }
            pairs.retain(|&(d, ja, jb)| {
                d < self.config.gate_m(fused[ja].width, fused[jb].width)
                    && coobserved_fraction(&tracks[ja], &tracks[jb])
                        <= self.config.max_coobserved_fraction
            });
            pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
            let mut used: HashSet<usize> = HashSet::new();
            let mut merged = false;
            for (_, ja, jb) in pairs {
                if used.contains(&ja) || used.contains(&jb) {
                    continue;
                }
                used.insert(ja);
                used.insert(jb);
                let (keep, gone) = if tracks[ja].first_seq <= tracks[jb].first_seq {
                    (ja, jb)
                } else {
                    (jb, ja)
                };
                let other = tracks[gone].clone();
                tracks[gone].alive = false;
                merge_tracks(&mut tracks[keep], &other, self.config.max_samples);
                fused[keep] = fuse(&tracks[keep], &self.config);
                merged = true;
            }
            if !merged {
                return;
            }
        }
    }
}

fn dist(a: &[f64; 2], b: &[f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Of the less-seen track's frames, the fraction in which the other was seen too, estimated
/// from the kept samples (each kept sample of the other stands for `stride` observations).
fn coobserved_fraction(a: &Track, b: &Track) -> f64 {
    let (small, large) = if a.frames <= b.frames { (a, b) } else { (b, a) };
    if small.samples.is_empty() {
        return 0.0;
    }
    let frames: HashSet<usize> = large.samples.iter().map(|s| s.frame).collect();
    let common = small
        .samples
        .iter()
        .filter(|s| frames.contains(&s.frame))
        .count();
    (common as f64 * large.stride as f64 / small.samples.len() as f64).min(1.0)
}

/// Folds `b` into `a`.
fn merge_tracks(a: &mut Track, b: &Track, cap: usize) {
    let common_frames = {
        let frames: HashSet<usize> = a.samples.iter().map(|s| s.frame).collect();
        let common = b
            .samples
            .iter()
            .filter(|s| frames.contains(&s.frame))
            .count() as u64;
        // Each common kept pair stands for stride_a * stride_b common frames on average.
        (common * a.stride * b.stride).min(a.frames.min(b.frames))
    };
    a.first_seq = a.first_seq.min(b.first_seq);
    a.observations += b.observations;
    a.frames = a.frames + b.frames - common_frames;
    a.last_frame = a.last_frame.max(b.last_frame);
    for c in 0..2 {
        a.xy_sum[c] += b.xy_sum[c];
    }
    a.width_sum += b.width_sum;
    for c in 0..3 {
        a.rgb_sum[c] += b.rgb_sum[c];
    }
    // Bring both buffers to the same stride, so each kept sample stands for as many
    // observations, then decimate the union to the cap.
    let stride = a.stride.max(b.stride);
    let mut own = std::mem::take(&mut a.samples);
    let mut s = a.stride;
    while s < stride {
        decimate(&mut own);
        s *= 2;
    }
    let mut theirs = b.samples.clone();
    let mut s = b.stride;
    while s < stride {
        decimate(&mut theirs);
        s *= 2;
    }
    own.extend(theirs);
    own.sort_by_key(|s| s.frame);
    a.stride = stride;
    while own.len() > cap {
        decimate(&mut own);
        a.stride *= 2;
    }
    a.samples = own;
}

/// One track's fused estimates.
#[derive(Debug, Clone, Copy)]
struct Fused {
    xy: [f64; 2],
    yaw: f64,
    width: f64,
    height: Option<f64>,
    height_ray: Option<f64>,
    spread: ObjectSpread,
}

fn fuse(t: &Track, config: &TrackerConfig) -> Fused {
    let k = config.outlier_sigmas;
    let (xy, xy_spread) = robust_xy(&t.samples.iter().map(|s| s.xy).collect::<Vec<_>>(), k);
    let (yaw, yaw_spread) = robust_yaw(&t.samples.iter().map(|s| s.yaw).collect::<Vec<_>>(), k);
    let widths: Vec<f64> = t.samples.iter().map(|s| s.width).collect();
    let heights: Vec<f64> = t.samples.iter().filter_map(|s| s.height).collect();
    let rays: Vec<f64> = t.samples.iter().filter_map(|s| s.height_ray).collect();
    let (width, width_spread) = robust_scalar(&widths, k, SCALAR_FLOOR_M).unwrap_or((0.0, 0.0));
    let height = robust_scalar(&heights, k, SCALAR_FLOOR_M);
    let height_ray = robust_scalar(&rays, k, SCALAR_FLOOR_M);
    Fused {
        xy,
        yaw,
        width,
        height: height.map(|h| h.0),
        height_ray: height_ray.map(|h| h.0),
        spread: ObjectSpread {
            position_m: xy_spread,
            yaw_rad: yaw_spread,
            width_m: width_spread,
            height_m: height.map(|h| h.1),
            height_ray_m: height_ray.map(|h| h.1),
        },
    }
}

fn map_object(id: usize, t: &Track, f: &Fused) -> MapObject {
    let n = t.observations.max(1) as f64;
    let rgb = t
        .rgb_sum
        .map(|s| ((s as f64 / n).round()).clamp(0.0, 255.0) as u8);
    let height_method = if f.height.is_some() {
        HeightMethod::ProportionFactor
    } else if f.height_ray.is_some() {
        HeightMethod::Ray
    } else {
        HeightMethod::None
    };
    MapObject {
        id,
        position_m: f.xy,
        yaw_rad: f.yaw,
        width_m: f.width,
        depth_m: None,
        height_m: f.height,
        height_ray_m: f.height_ray,
        height_method,
        frames_seen: t.frames as usize,
        spread: f.spread,
        rgb,
    }
}

// ---------------------------------------------------------------------------------------------
// Robust estimates
// ---------------------------------------------------------------------------------------------

/// Smallest inlier threshold for lengths (position, width, heights), metres: below it a tiny
/// MAD (few, nearly equal samples) would throw out good observations.
const SCALAR_FLOOR_M: f64 = 0.005;
/// Smallest inlier threshold for yaw residuals, radians (1 degree).
const YAW_FLOOR_RAD: f64 = 0.017_453_292_519_943_295;
/// Standard deviation of a normal distribution per unit of MAD.
const MAD_TO_SIGMA: f64 = 1.482_602_218_505_602;
/// Median of a Rayleigh distribution per unit of its sigma: sqrt(2 ln 2).
const RAYLEIGH_MEDIAN: f64 = 1.177_410_022_515_474_6;

/// Small-sample correction of the MAD as an estimate of sigma (Croux and Rousseeuw 1992): the
/// MAD of a few samples is biased low.
fn mad_small_sample(n: usize) -> f64 {
    const TABLE: [f64; 8] = [1.196, 1.495, 1.363, 1.206, 1.200, 1.140, 1.129, 1.107];
    match n {
        0 | 1 => 1.0,
        2..=9 => TABLE[n - 2],
        _ => n as f64 / (n as f64 - 0.8),
    }
}

fn median(values: &mut [f64]) -> f64 {
    debug_assert!(!values.is_empty());
    values.sort_unstable_by(f64::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Mean and sample standard deviation of the values within `k` robust sigmas (at least
/// `floor`) of the median, or `None` if there are none.
fn robust_scalar(values: &[f64], k: f64, floor: f64) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    let med = median(&mut v);
    let mut dev: Vec<f64> = values.iter().map(|x| (x - med).abs()).collect();
    let sigma = MAD_TO_SIGMA * mad_small_sample(values.len()) * median(&mut dev);
    let threshold = (k * sigma).max(floor);
    let inliers: Vec<f64> = values
        .iter()
        .copied()
        .filter(|x| (x - med).abs() <= threshold)
        .collect();
    let n = inliers.len() as f64;
    let mean = inliers.iter().sum::<f64>() / n;
    let std = if inliers.len() > 1 {
        (inliers.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    Some((mean, std))
}

/// Mean of the positions within `k` robust sigmas (per axis; at least `SCALAR_FLOOR_M`) of the
/// component-wise median, and the RMS distance (n - 1) of those from it.
fn robust_xy(points: &[[f64; 2]], k: f64) -> ([f64; 2], f64) {
    if points.is_empty() {
        return ([f64::NAN; 2], 0.0);
    }
    let mut xs: Vec<f64> = points.iter().map(|p| p[0]).collect();
    let mut ys: Vec<f64> = points.iter().map(|p| p[1]).collect();
    let med = [median(&mut xs), median(&mut ys)];
    let mut d: Vec<f64> = points.iter().map(|p| dist(p, &med)).collect();
    let sigma = median(&mut d) / RAYLEIGH_MEDIAN;
    let threshold = (k * sigma).max(SCALAR_FLOOR_M);
    let inliers: Vec<[f64; 2]> = points
        .iter()
        .copied()
        .filter(|p| dist(p, &med) <= threshold)
        .collect();
    let n = inliers.len() as f64;
    let mean = [
        inliers.iter().map(|p| p[0]).sum::<f64>() / n,
        inliers.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let spread = if inliers.len() > 1 {
        (inliers.iter().map(|p| dist(p, &mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (mean, spread)
}

/// `a` wrapped into [-pi/2, pi/2).
fn wrap_half_pi(a: f64) -> f64 {
    use std::f64::consts::PI;
    (a + PI / 2.0).rem_euclid(PI) - PI / 2.0
}

/// `a` wrapped into (-pi, pi].
fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::PI;
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI { w + 2.0 * PI } else { w }
}

/// Yaw fused modulo pi: the doubled-angle circular mean, the residuals (modulo pi) within `k`
/// robust sigmas (at least 1 degree) of it averaged in, then the sense (`yaw` or `yaw + pi`)
/// the inliers mostly face. Returns it in (-pi, pi] and the RMS (n - 1) of the inliers'
/// residuals.
fn robust_yaw(yaws: &[f64], k: f64) -> (f64, f64) {
    let yaws: Vec<f64> = yaws.iter().copied().filter(|y| y.is_finite()).collect();
    if yaws.is_empty() {
        return (0.0, 0.0);
    }
    let (s, c) = yaws.iter().fold((0.0, 0.0), |(s, c), y| {
        (s + (2.0 * y).sin(), c + (2.0 * y).cos())
    });
    let axis = 0.5 * s.atan2(c);
    let residuals: Vec<f64> = yaws.iter().map(|y| wrap_half_pi(y - axis)).collect();
    let mut dev: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
    let sigma = MAD_TO_SIGMA * mad_small_sample(yaws.len()) * median(&mut dev);
    let threshold = (k * sigma).max(YAW_FLOOR_RAD);
    let inliers: Vec<usize> = (0..yaws.len())
        .filter(|&i| residuals[i].abs() <= threshold)
        .collect();
    let n = inliers.len() as f64;
    let shift = inliers.iter().map(|&i| residuals[i]).sum::<f64>() / n;
    let mut yaw = axis + shift;
    let facing: f64 = inliers.iter().map(|&i| (yaws[i] - yaw).cos()).sum();
    if facing < 0.0 {
        yaw += std::f64::consts::PI;
    }
    let spread = if inliers.len() > 1 {
        (inliers
            .iter()
            .map(|&i| wrap_half_pi(yaws[i] - yaw).powi(2))
            .sum::<f64>()
            / (n - 1.0))
            .sqrt()
    } else {
        0.0
    };
    (wrap_pi(yaw), spread)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use std::f64::consts::PI;

    fn obs(frame: usize, xy: [f64; 2], width: f64) -> ObjectObservation {
        ObjectObservation {
            frame,
            stamp_s: frame as f64 * 0.1,
            position_m: xy,
            yaw_rad: 0.0,
            width_m: width,
            height_m: Some(1.0),
            height_ray_m: None,
            lidar_hits: vec![("front".into(), 10)],
            rgb: [100, 150, 200],
        }
    }

    // ---------------- voxel grid ----------------

    #[test]
    fn voxel_grid_stays_bounded_and_keeps_the_means() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let voxel = 0.1;
        // 1000 locations at voxel centres, 0.5 m apart, on a 10 x 10 x 10 lattice.
        let truth: Vec<[f64; 3]> = (0..1000)
            .map(|i| {
                let (a, b, c) = (i % 10, (i / 10) % 10, i / 100);
                [
                    a as f64 * 0.5 + 0.05,
                    b as f64 * 0.5 - 3.95,
                    c as f64 * 0.5 + 0.05,
                ]
            })
            .collect();
        let noise = Normal::new(0.0, 0.008).unwrap();
        let mut grid = VoxelGrid::new(voxel);
        let mut sums = vec![[0.0f64; 3]; 1000];
        let mut counts = vec![0usize; 1000];
        for _ in 0..1_000_000 {
            let i = rng.random_range(0..1000);
            let xyz = truth[i].map(|c| c + noise.sample(&mut rng));
            for k in 0..3 {
                sums[i][k] += xyz[k];
            }
            counts[i] += 1;
            grid.insert(&MapPoint {
                xyz,
                rgb: [(i % 256) as u8, 7, 9],
                source: PointSource::Lidar,
            });
        }
        assert_eq!(grid.inserted(), 1_000_000);
        // 8 mm noise in a 10 cm voxel centred on the truth: crossing a face takes 6 sigma.
        assert_eq!(grid.len(), 1000, "one voxel per location");
        let points = grid.points();
        assert_eq!(points.len(), 1000);
        for p in &points {
            let i = truth
                .iter()
                .position(|t| (0..3).all(|k| (t[k] - p.xyz[k]).abs() < 0.05))
                .expect("a point near a location");
            let sample_mean = sums[i].map(|s| s / counts[i] as f64);
            for k in 0..3 {
                // ~1000 points a location: the mean is within 0.25 mm (1 sigma) of the truth.
                assert!(
                    (p.xyz[k] - truth[i][k]).abs() < 0.0012,
                    "{:?} vs {:?}",
                    p.xyz,
                    truth[i]
                );
                assert!((p.xyz[k] - sample_mean[k]).abs() < 1e-9);
            }
            assert_eq!(p.rgb, [(i % 256) as u8, 7, 9]);
            assert_eq!(p.source, PointSource::Lidar);
        }
    }

    #[test]
    fn voxel_grid_keeps_lidar_and_virtual_apart() {
        let mut grid = VoxelGrid::new(0.05);
        for k in 0..10 {
            let d = k as f64 * 0.001;
            grid.insert(&MapPoint {
                xyz: [1.01 + d, 2.01, 0.31],
                rgb: [255, 0, 0],
                source: PointSource::Lidar,
            });
            grid.insert(&MapPoint {
                xyz: [1.03, 2.03 + d, 0.33],
                rgb: [0, 0, 255],
                source: PointSource::Virtual,
            });
        }
        let s = grid.stats();
        assert_eq!((s.inserted_lidar, s.inserted_virtual), (10, 10));
        assert_eq!((s.voxels_lidar, s.voxels_virtual), (1, 1));
        let points = grid.points();
        assert_eq!(points.len(), 2);
        assert_eq!(points[0].source, PointSource::Lidar);
        assert_eq!(points[0].rgb, [255, 0, 0]);
        assert!((points[0].xyz[0] - 1.0145).abs() < 1e-9);
        assert_eq!(points[1].source, PointSource::Virtual);
        assert_eq!(points[1].rgb, [0, 0, 255]);
        assert!((points[1].xyz[1] - 2.0345).abs() < 1e-9);
        // Negative coordinates floor to their own voxel, not towards zero.
        grid.insert(&MapPoint {
            xyz: [-0.01, -0.01, -0.01],
            rgb: [0; 3],
            source: PointSource::Lidar,
        });
        assert_eq!(grid.len(), 3);
    }

    #[test]
    fn voxel_grid_cap_and_non_finite() {
        let mut grid = VoxelGrid::with_max_voxels(0.1, 10);
        for i in 0..20 {
            grid.insert(&MapPoint {
                xyz: [i as f64 * 0.1 + 0.05, 0.05, 0.05],
                rgb: [0; 3],
                source: PointSource::Lidar,
            });
        }
        // A point in an occupied voxel still merges past the cap.
        grid.insert(&MapPoint {
            xyz: [0.06, 0.05, 0.05],
            rgb: [0; 3],
            source: PointSource::Lidar,
        });
        grid.insert(&MapPoint {
            xyz: [f64::NAN, 0.0, 0.0],
            rgb: [0; 3],
            source: PointSource::Virtual,
        });
        grid.insert(&MapPoint {
            xyz: [1e300, 0.0, 0.0],
            rgb: [0; 3],
            source: PointSource::Virtual,
        });
        let s = grid.stats();
        assert_eq!(grid.len(), 10);
        assert_eq!(s.dropped_cap, 10);
        assert_eq!(s.inserted_lidar, 11);
        assert_eq!(s.rejected_non_finite, 2);
        assert!((grid.points()[0].xyz[0] - 0.055).abs() < 1e-12);
    }

    // ---------------- tracker: a long simulated drive ----------------

    struct Truth {
        xy: [f64; 2],
        yaw: f64,
        width: f64,
        height: f64,
        /// Relative height noise.
        height_noise: f64,
        /// Radial RMS position noise, metres.
        pos_noise: f64,
        proportion: bool,
        rgb: [u8; 3],
        frames: Vec<usize>,
    }

    const YAW_NOISE: f64 = 0.035; // 2 degrees
    const WIDTH_NOISE: f64 = 0.015;

    fn simulate_drive(seed: u64) -> (Vec<Truth>, Vec<ObjectObservation>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut truth: Vec<Truth> = Vec::new();
        for i in 0..20 {
            let xy = if i == 19 {
                // 0.5 m from object 9, seen in the same frames.
                let a = 0.5f64.to_radians() * 60.0;
                [
                    truth[9].xy[0] + 0.5 * a.cos(),
                    truth[9].xy[1] + 0.5 * a.sin(),
                ]
            } else {
                let side = if i % 2 == 0 { 1.5 } else { -1.5 };
                [1.5 + 3.1 * i as f64, side + rng.random_range(-0.3..0.3)]
            };
            let width = if i == 9 || i == 19 {
                rng.random_range(0.25..0.5)
            } else {
                rng.random_range(0.3..0.8)
            };
            truth.push(Truth {
                xy,
                yaw: rng.random_range(-PI..PI),
                width,
                height: rng.random_range(0.3..1.5),
                height_noise: rng.random_range(0.01..0.03),
                pos_noise: rng.random_range(0.02..0.04),
                proportion: i % 4 != 3,
                // Away from 0 and 255, so the colour jitter is not clamped.
                rgb: [0; 3].map(|_: u8| rng.random_range(20..=235)),
                frames: Vec::new(),
            });
        }
        // The robot drives along x at 0.1 m a frame (600 frames for 60 m); an object is seen
        // in 5 to 40 frames of a window starting 2 m before it, with dropouts.
        for i in 0..20 {
            if i == 19 {
                truth[19].frames = truth[9].frames.clone();
                continue;
            }
            let n = rng.random_range(5..=40);
            let mut f = ((truth[i].xy[0] - 2.0) / 0.1).max(0.0) as usize;
            while truth[i].frames.len() < n {
                if rng.random::<f64>() < 0.85 {
                    truth[i].frames.push(f);
                }
                f += 1;
            }
        }
        let unit = Normal::new(0.0, 1.0).unwrap();
        let mut observations = Vec::new();
        for t in &truth {
            let axis = t.pos_noise / 2f64.sqrt();
            for &frame in &t.frames {
                let mut xy = [
                    t.xy[0] + axis * unit.sample(&mut rng),
                    t.xy[1] + axis * unit.sample(&mut rng),
                ];
                if rng.random::<f64>() < 0.05 {
                    let a = rng.random_range(-PI..PI);
                    xy[0] += 0.10 * a.cos();
                    xy[1] += 0.10 * a.sin();
                }
                let h = t.height * (1.0 + t.height_noise * unit.sample(&mut rng));
                let jitter = |rng: &mut ChaCha8Rng, c: u8| {
                    (c as i32 + rng.random_range(-10..=10)).clamp(0, 255) as u8
                };
                observations.push(ObjectObservation {
                    frame,
                    stamp_s: frame as f64 * 0.1,
                    position_m: xy,
                    yaw_rad: wrap_pi(t.yaw + YAW_NOISE * unit.sample(&mut rng)),
                    width_m: t.width + WIDTH_NOISE * unit.sample(&mut rng),
                    height_m: t.proportion.then_some(h),
                    height_ray_m: (!t.proportion).then_some(h),
                    lidar_hits: vec![],
                    rgb: [
                        jitter(&mut rng, t.rgb[0]),
                        jitter(&mut rng, t.rgb[1]),
                        jitter(&mut rng, t.rgb[2]),
                    ],
                });
            }
        }
        // Frame order, shuffled within each frame.
        observations.shuffle(&mut rng);
        observations.sort_by_key(|o| o.frame);
        (truth, observations)
    }

    fn drive_seeds() -> Vec<u64> {
        match std::env::var("FUSE_DRIVE_SEEDS") {
            Ok(n) => (0..n.parse().unwrap()).collect(),
            Err(_) => vec![11, 12, 13, 14],
        }
    }

    #[test]
    fn long_drive_gives_one_object_per_physical_object() {
        for seed in drive_seeds() {
            let (truth, observations) = simulate_drive(seed);
            let shared = observations
                .chunk_by(|a, b| a.frame == b.frame)
                .filter(|run| run.len() > 1)
                .count();
            assert!(shared >= 5, "the drive has frames that see several objects");
            let mut tracker = ObjectTracker::default();
            // Whole frames at once, as the map builder gives them.
            for run in observations.chunk_by(|a, b| a.frame == b.frame) {
                tracker.observe_frame(run);
            }
            let stats = tracker.stats();
            assert_eq!(stats.observations as usize, observations.len());
            assert_eq!(stats.joined + stats.started, stats.observations);
            let objects = tracker.finish(1);
            assert_eq!(
                objects.len(),
                20,
                "seed {seed}: one fused object per physical one"
            );
            let mut matched = [false; 20];
            let (mut pos_err_sum, mut within_15mm) = (0.0, 0);
            let (mut pos_ratio, mut width_ratio, mut height_ratio) = (0.0, 0.0, 0.0);
            let mut yaw_ratio = 0.0;
            for t in &truth {
                let (j, o) = objects
                    .iter()
                    .enumerate()
                    .min_by(|a, b| {
                        dist(&a.1.position_m, &t.xy).total_cmp(&dist(&b.1.position_m, &t.xy))
                    })
                    .unwrap();
                assert!(
                    !matched[j],
                    "seed {seed}: two physical objects fused into one"
                );
                matched[j] = true;
                let n = t.frames.len() as f64;
                assert_eq!(o.frames_seen, t.frames.len());
                // Position: the mean's radial error has per-axis sigma pos_noise / sqrt(2 n), so
                // this bound is 5.7 of those sigmas (the outliers make the tail a little
                // heavier than Gaussian); never tighter than 1.5 cm.
                let err = dist(&o.position_m, &t.xy);
                assert!(
                    err < (4.0 * t.pos_noise / n.sqrt()).max(0.015),
                    "seed {seed}: position error {err} for noise {} over {n} frames",
                    t.pos_noise
                );
                pos_err_sum += err;
                if err < 0.015 {
                    within_15mm += 1;
                }
                pos_ratio += o.spread.position_m / t.pos_noise;
                let yaw_err = wrap_pi(o.yaw_rad - t.yaw).abs();
                assert!(
                    yaw_err < 5.0 * YAW_NOISE / n.sqrt(),
                    "seed {seed}: yaw error {yaw_err}"
                );
                yaw_ratio += o.spread.yaw_rad / YAW_NOISE;
                let werr = (o.width_m - t.width).abs();
                assert!(
                    werr < 5.0 * WIDTH_NOISE / n.sqrt(),
                    "seed {seed}: width error {werr}"
                );
                width_ratio += o.spread.width_m / WIDTH_NOISE;
                let h_sigma = t.height * t.height_noise;
                let (h, h_spread, method) = if t.proportion {
                    assert_eq!(o.height_ray_m, None);
                    (
                        o.height_m,
                        o.spread.height_m,
                        HeightMethod::ProportionFactor,
                    )
                } else {
                    assert_eq!(o.height_m, None);
                    (o.height_ray_m, o.spread.height_ray_m, HeightMethod::Ray)
                };
                assert_eq!(o.height_method, method);
                let herr = (h.unwrap() - t.height).abs();
                assert!(
                    herr < 5.0 * h_sigma / n.sqrt(),
                    "seed {seed}: height error {herr} sigma {h_sigma} n {n} fused {h:?} truth {} at {:?}",
                    t.height,
                    t.xy
                );
                height_ratio += h_spread.unwrap() / h_sigma;
                // Jitter uniform in +-10 (sigma 6.06), plus rounding.
                for c in 0..3 {
                    let e = (o.rgb[c] as f64 - t.rgb[c] as f64).abs();
                    assert!(
                        e <= 1.0 + 5.0 * 6.06 / n.sqrt(),
                        "seed {seed}: colour error {e}"
                    );
                }
            }
            let mean_err = pos_err_sum / 20.0;
            // 1.5 cm for every object is more than 5 to 40 frames of 2 to 4 cm noise can give
            // (5 frames at 4 cm: 1.3 cm per axis, 1 sigma); over 300 seeds the mean error is
            // 6.9 mm (worst 10.9 mm) and 15 to 20 of the 20 objects are within 1.5 cm.
            assert!(
                mean_err < 0.012,
                "seed {seed}: mean position error {mean_err}"
            );
            assert!(
                within_15mm >= 14,
                "seed {seed}: {within_15mm} of 20 within 1.5 cm"
            );
            // Spreads: the sample standard deviations average to the noise put in (over 300
            // seeds the 20-object averages range over 0.81 to 1.11; a little low for objects
            // seen in few frames, where the MAD trimming also drops a few good samples).
            for (what, r) in [
                ("position", pos_ratio),
                ("yaw", yaw_ratio),
                ("width", width_ratio),
                ("height", height_ratio),
            ] {
                let r = r / 20.0;
                assert!(
                    (0.75..1.25).contains(&r),
                    "seed {seed}: {what} spread / noise = {r}"
                );
            }
            // Ids in order of first sighting.
            let first_frame: Vec<usize> = objects
                .iter()
                .map(|o| {
                    let t = truth.iter().min_by(|a, b| {
                        dist(&a.xy, &o.position_m).total_cmp(&dist(&b.xy, &o.position_m))
                    });
                    t.unwrap().frames[0]
                })
                .collect();
            assert!(first_frame.windows(2).all(|w| w[0] <= w[1]));
            assert!(objects.iter().enumerate().all(|(i, o)| o.id == i));
        }
    }

    #[test]
    fn observing_one_at_a_time_gives_the_same_objects() {
        let (truth, observations) = simulate_drive(21);
        let mut tracker = ObjectTracker::default();
        for o in &observations {
            tracker.observe(o);
        }
        let objects = tracker.finish(1);
        assert_eq!(objects.len(), truth.len());
    }

    // ---------------- tracker: rules ----------------

    #[test]
    fn same_frame_observations_take_distinct_objects_nearest_first() {
        let mut tracker = ObjectTracker::default();
        // Frame 0: two objects 0.3 m apart (inside each other's gate, but the same frame).
        let ids = tracker.observe_frame(&[obs(0, [0.0, 0.0], 0.3), obs(0, [0.3, 0.0], 0.3)]);
        assert_eq!(ids, vec![Some(0), Some(1)]);
        // Frame 1: both observations are nearest to object 0; the nearer one takes it, the
        // other goes to its next nearest, object 1.
        let ids = tracker.observe_frame(&[obs(1, [0.12, 0.0], 0.3), obs(1, [0.1, 0.0], 0.3)]);
        assert_eq!(ids, vec![Some(1), Some(0)]);
        // Frame 2: two observations near object 0, object 1 out of their gates: the nearer
        // joins, the other starts a new object.
        let ids = tracker.observe_frame(&[obs(2, [-0.2, 0.0], 0.3), obs(2, [-0.1, 0.0], 0.3)]);
        assert_eq!(ids, vec![Some(2), Some(0)]);
        // Given one at a time, a second observation of frame 3 cannot join the object the
        // first joined.
        assert_eq!(tracker.observe(&obs(3, [0.0, 0.0], 0.3)), Some(0));
        assert_eq!(tracker.observe(&obs(3, [-0.05, 0.0], 0.3)), Some(2));
        assert_eq!(tracker.len(), 3);
        let s = tracker.stats();
        assert_eq!((s.observations, s.joined, s.started), (8, 5, 3));
    }

    #[test]
    fn gate_grows_with_width() {
        let config = TrackerConfig::default();
        assert_eq!(config.gate_m(0.2, 0.3), 0.35);
        assert!((config.gate_m(1.0, 0.3) - 0.6).abs() < 1e-12);
        let mut tracker = ObjectTracker::default();
        tracker.observe(&obs(0, [0.0, 0.0], 1.0));
        // 0.5 m away: inside the 0.6 m gate of a 1 m wide object.
        assert_eq!(tracker.observe(&obs(1, [0.5, 0.0], 0.3)), Some(0));
        let mut tracker = ObjectTracker::default();
        tracker.observe(&obs(0, [0.0, 0.0], 0.3));
        assert_eq!(tracker.observe(&obs(1, [0.5, 0.0], 0.3)), Some(1));
        // Non-finite observations are refused.
        assert_eq!(tracker.observe(&obs(2, [f64::NAN, 0.0], 0.3)), None);
        assert_eq!(tracker.stats().rejected_non_finite, 1);
    }

    #[test]
    fn memory_stays_bounded_over_a_long_track() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let noise = Normal::new(0.0, 0.02).unwrap();
        let mut tracker = ObjectTracker::default();
        for frame in 0..100_000 {
            let xy = [3.0 + noise.sample(&mut rng), -2.0 + noise.sample(&mut rng)];
            tracker.observe(&obs(frame, xy, 0.4));
        }
        assert_eq!(tracker.len(), 1);
        let t = &tracker.tracks[0];
        let cap = tracker.config().max_samples;
        assert!(
            t.samples.len() <= cap && t.samples.len() > cap / 2,
            "{}",
            t.samples.len()
        );
        // The kept samples span the whole track.
        assert_eq!(t.samples[0].frame, 0);
        assert!(t.samples.last().unwrap().frame > 100_000 - 2 * t.stride as usize);
        assert!(
            t.samples
                .windows(2)
                .all(|w| w[1].frame - w[0].frame == t.stride as usize)
        );
        let objects = tracker.finish(1);
        assert_eq!(objects[0].frames_seen, 100_000);
        assert!(dist(&objects[0].position_m, &[3.0, -2.0]) < 0.006);
        // 2 cm per axis: 2.83 cm radial RMS, estimated from ~200 samples.
        assert!((objects[0].spread.position_m - 0.0283).abs() < 0.005);
    }

    #[test]
    fn min_frames_filters_and_ids_follow_first_sighting() {
        let mut tracker = ObjectTracker::default();
        for f in 0..10 {
            let mut frame = vec![obs(f, [5.0, 0.0], 0.3)];
            if f >= 2 {
                frame.push(obs(f, [0.0, 0.0], 0.3));
            }
            if f == 1 || f == 2 {
                frame.push(obs(f, [10.0, 0.0], 0.3)); // seen twice only
            }
            tracker.observe_frame(&frame);
        }
        let all = tracker.finish(1);
        assert_eq!(all.len(), 3);
        let kept = tracker.finish(3);
        assert_eq!(kept.len(), 2);
        assert_eq!(
            (kept[0].id, kept[0].position_m, kept[0].frames_seen),
            (0, [5.0, 0.0], 10)
        );
        assert_eq!(
            (kept[1].id, kept[1].position_m, kept[1].frames_seen),
            (1, [0.0, 0.0], 8)
        );
        assert!(tracker.finish(11).is_empty());
    }

    #[test]
    fn merge_pass_joins_a_split_object() {
        let mut tracker = ObjectTracker::default();
        for f in 0..5 {
            tracker.observe(&obs(f, [0.0, 0.0], 0.3));
        }
        // A stray sighting 0.4 m away starts a second object ...
        assert_eq!(tracker.observe(&obs(5, [0.4, 0.0], 0.3)), Some(1));
        // ... then the object is seen at 0.2 m (its true place) for long: these join object
        // 0, whose fused (robust) position ends near 0.2, within the gate of object 1.
        for f in 6..31 {
            assert_eq!(tracker.observe(&obs(f, [0.2, 0.0], 0.3)), Some(0));
        }
        assert_eq!(tracker.len(), 2);
        let objects = tracker.finish(1);
        assert_eq!(objects.len(), 1);
        assert_eq!(objects[0].frames_seen, 31);
        assert!((objects[0].position_m[0] - 0.2).abs() < 1e-9);
    }

    #[test]
    fn merge_pass_keeps_apart_objects_seen_together() {
        let mut tracker = ObjectTracker::default();
        for f in 0..10 {
            tracker.observe_frame(&[obs(f, [0.0, 0.0], 0.3), obs(f, [0.3, 0.0], 0.3)]);
        }
        assert_eq!(tracker.finish(1).len(), 2);
        // With the co-observation guard off they merge (and share their 10 frames).
        let config = TrackerConfig {
            max_coobserved_fraction: 1.0,
            ..TrackerConfig::default()
        };
        let mut tracker = ObjectTracker::new(config);
        for f in 0..10 {
            tracker.observe_frame(&[obs(f, [0.0, 0.0], 0.3), obs(f, [0.3, 0.0], 0.3)]);
        }
        let objects = tracker.finish(1);
        assert_eq!(objects.len(), 1);
        assert_eq!(objects[0].frames_seen, 10);
        assert!((objects[0].position_m[0] - 0.15).abs() < 1e-9);
    }

    #[test]
    fn yaw_is_fused_modulo_pi() {
        // Around the +-pi wrap, with a few sightings of the opposite face.
        let mut tracker = ObjectTracker::default();
        for f in 0..20 {
            let mut o = obs(f, [1.0, 1.0], 0.3);
            let d = if f % 2 == 0 { 0.02 } else { -0.02 };
            o.yaw_rad = wrap_pi(PI - 0.05 + d + if f % 5 == 0 { PI } else { 0.0 });
            tracker.observe(&o);
        }
        let o = &tracker.finish(1)[0];
        assert!(
            wrap_pi(o.yaw_rad - (PI - 0.05)).abs() < 1e-9,
            "{}",
            o.yaw_rad
        );
        assert!(
            (o.spread.yaw_rad - 0.02).abs() < 0.002,
            "{}",
            o.spread.yaw_rad
        );
    }

    #[test]
    fn height_method_follows_what_was_measured() {
        let mut tracker = ObjectTracker::default();
        for f in 0..3 {
            let mut a = obs(f, [0.0, 0.0], 0.3);
            a.height_m = (f == 0).then_some(0.8);
            a.height_ray_m = Some(0.9);
            let mut b = obs(f, [5.0, 0.0], 0.3);
            b.height_m = None;
            b.height_ray_m = Some(0.7);
            let mut c = obs(f, [10.0, 0.0], 0.3);
            c.height_m = None;
            tracker.observe_frame(&[a, b, c]);
        }
        let objects = tracker.finish(1);
        assert_eq!(objects[0].height_method, HeightMethod::ProportionFactor);
        assert_eq!(objects[0].height_m, Some(0.8));
        assert_eq!(objects[0].height_ray_m, Some(0.9));
        assert_eq!(objects[1].height_method, HeightMethod::Ray);
        assert_eq!(objects[1].height_m, None);
        assert!((objects[1].height_ray_m.unwrap() - 0.7).abs() < 1e-12);
        assert_eq!(objects[2].height_method, HeightMethod::None);
        assert_eq!(objects[2].spread.height_m, None);
    }

    #[test]
    fn robust_estimates_ignore_outliers() {
        let v = [1.0, 1.01, 0.99, 1.02, 0.98, 5.0];
        let (m, s) = robust_scalar(&v, 3.0, SCALAR_FLOOR_M).unwrap();
        assert!((m - 1.0).abs() < 1e-12);
        assert!((s - 0.0158).abs() < 1e-3);
        let p = [
            [0.0, 0.0],
            [0.01, 0.0],
            [-0.01, 0.0],
            [0.0, 0.01],
            [0.0, -0.01],
            [0.1, 0.0],
        ];
        let (xy, _) = robust_xy(&p, 3.0);
        assert!(dist(&xy, &[0.0, 0.0]) < 1e-12);
    }
}
