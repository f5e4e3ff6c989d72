//! A scene of convex planar polygons with materials, and ray casting against it.
//!
//! Everything in the calibration scenes is planar (floor, walls, boxes, board wings), so one
//! primitive suffices; curved shapes come with the map builder's scenes. Coordinates are in the
//! world frame (metres); for the static calibration scenes the world is `base_link`.

use nalgebra::{Point3, Unit, Vector3};

use crate::geometry::Pose3;
use crate::vboard::{VBoard, Wing};

/// Surface appearance for both sensors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear RGB albedo in [0, 1].
    pub albedo: [f64; 3],
    /// LiDAR reflectivity in [0, 1]; low values return less often.
    pub reflectivity: f64,
    /// Square tiles of this size (metres) alternate brightness by `checker_contrast`.
    pub checker_m: Option<f64>,
    pub checker_contrast: f64,
    /// A printed checkerboard in the polygon's own frame (overrides `checker_m`).
    pub board: Option<BoardTexture>,
}

/// A printed calibration checkerboard: dark and light squares in board coordinates, a light
/// margin (the material's own albedo and reflectivity) around them.
///
/// Board frame as in [`crate::checkerboard`]: corner (i, j) at (i s, j s, 0); the square whose
/// lowest-index corner is (a, b), a and b from -1, is dark when a + b is even.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardTexture {
    pub board_from_world: Pose3,
    pub square_m: f64,
    /// Squares along the board's x and y (inner corners + 1).
    pub squares_x: usize,
    pub squares_y: usize,
    pub dark_albedo: [f64; 3],
    pub dark_reflectivity: f64,
}

impl BoardTexture {
    /// Index of the square at a world point, or `None` on the margin. Squares are numbered
    /// row-major from the board origin's outer square.
    pub fn square_at(&self, p: &Point3<f64>) -> Option<(i64, i64)> {
        let q = self.board_from_world * p;
        let a = (q.x / self.square_m).floor() as i64 + 1;
        let b = (q.y / self.square_m).floor() as i64 + 1;
        ((0..self.squares_x as i64).contains(&a) && (0..self.squares_y as i64).contains(&b))
            .then_some((a, b))
    }

    fn is_dark(&self, p: &Point3<f64>) -> Option<bool> {
        self.square_at(p).map(|(a, b)| (a + b) % 2 == 0)
    }
}

impl Material {
    pub fn plain(rgb: [f64; 3], reflectivity: f64) -> Self {
        Material {
            albedo: rgb,
            reflectivity,
            checker_m: None,
            checker_contrast: 0.0,
            board: None,
        }
    }

    pub fn from_rgb8(rgb: [u8; 3], reflectivity: f64) -> Self {
        Self::plain(
            [
                rgb[0] as f64 / 255.0,
                rgb[1] as f64 / 255.0,
                rgb[2] as f64 / 255.0,
            ],
            reflectivity,
        )
    }

    /// LiDAR reflectivity at a surface point.
    pub fn reflectivity_at(&self, p: &Point3<f64>) -> f64 {
        match self
            .board
            .as_ref()
            .and_then(|b| b.is_dark(p).map(|d| (b, d)))
        {
            Some((b, true)) => b.dark_reflectivity,
            _ => self.reflectivity,
        }
    }

    /// An id of the uniform patch of texture at a point: equal ids on one polygon mean equal
    /// albedo, which lets the renderer skip supersampling inside uniform pixels.
    pub fn texel_at(&self, p: &Point3<f64>) -> i64 {
        if let Some(b) = &self.board {
            return b.square_at(p).map_or(-1, |(a, c)| a * 1000 + c);
        }
        match self.checker_m {
            None => 0,
            Some(cell) => {
                (p.x / cell).floor() as i64 * 1_000_000
                    + (p.y / cell).floor() as i64 * 1000
                    + (p.z / cell).floor() as i64
            }
        }
    }

    /// Albedo at a surface point (tiles use the point's world x and y, then z).
    pub fn albedo_at(&self, p: &Point3<f64>) -> [f64; 3] {
        if let Some(board) = &self.board {
            return match board.is_dark(p) {
                Some(true) => board.dark_albedo,
                _ => self.albedo,
            };
        }
        match self.checker_m {
            None => self.albedo,
            Some(cell) => {
                let idx = (p.x / cell).floor() as i64
                    + (p.y / cell).floor() as i64
                    + (p.z / cell).floor() as i64;
                let f = if idx.rem_euclid(2) == 0 {
                    1.0 + self.checker_contrast
                } else {
                    1.0 - self.checker_contrast
                };
                self.albedo.map(|c| (c * f).min(1.0))
            }
        }
    }
}

/// A convex planar polygon.
#[derive(Debug, Clone, PartialEq)]
pub struct Polygon {
    pub vertices: Vec<Point3<f64>>,
    pub normal: Unit<Vector3<f64>>,
    offset: f64,
    pub material: usize,
}

impl Polygon {
    /// A polygon from convex, coplanar vertices in order.
    pub fn new(vertices: Vec<Point3<f64>>, material: usize) -> Polygon {
        assert!(vertices.len() >= 3, "a polygon needs three vertices");
        let n = (vertices[1] - vertices[0]).cross(&(vertices[2] - vertices[0]));
        let normal = Unit::new_normalize(n);
        let offset = normal.dot(&vertices[0].coords);
        Polygon {
            vertices,
            normal,
            offset,
            material,
        }
    }

    /// Ray parameter of the hit, if the ray `origin + t dir` (t > 1e-9) crosses the polygon.
    fn intersect(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let denom = self.normal.dot(dir);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = (self.offset - self.normal.dot(&origin.coords)) / denom;
        if t <= 1e-9 {
            return None;
        }
        let p = origin + dir * t;
        let n = self.vertices.len();
        let mut sign = 0.0;
        for i in 0..n {
            let a = &self.vertices[i];
            let b = &self.vertices[(i + 1) % n];
            let s = (b - a).cross(&(p - a)).dot(&self.normal);
            if sign == 0.0 {
                sign = s;
            } else if s * sign < 0.0 {
                return None;
            }
        }
        Some(t)
    }
}

/// The result of a ray cast.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub distance: f64,
    pub point: Point3<f64>,
    pub normal: Unit<Vector3<f64>>,
    pub material: usize,
    /// Index of the polygon hit, in [`Scene::polygons`].
    pub polygon: usize,
}

/// A scene: polygons, their materials, and the lighting.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub polygons: Vec<Polygon>,
    pub materials: Vec<Material>,
    /// Direction towards the (distant) light.
    pub light: Unit<Vector3<f64>>,
    /// Ambient share of the lighting.
    pub ambient: f64,
}

impl Scene {
    pub fn empty() -> Scene {
        Scene {
            polygons: Vec::new(),
            materials: Vec::new(),
            light: Unit::new_normalize(Vector3::new(-0.4, 0.3, 1.0)),
            ambient: 0.45,
        }
    }

    pub fn add_material(&mut self, m: Material) -> usize {
        self.materials.push(m);
        self.materials.len() - 1
    }

    pub fn add_polygon(&mut self, vertices: Vec<Point3<f64>>, material: usize) {
        self.polygons.push(Polygon::new(vertices, material));
    }

    /// Adds an axis-aligned box (its faces but the bottom) of size `size` whose bottom centre
    /// is at `centre` on the floor, turned by `yaw_rad` about z.
    pub fn add_box(
        &mut self,
        centre: Point3<f64>,
        size: Vector3<f64>,
        yaw_rad: f64,
        material: usize,
    ) {
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad);
        let h = size / 2.0;
        let corner = |sx: f64, sy: f64, sz: f64| {
            centre + r * Vector3::new(sx * h.x, sy * h.y, (sz + 1.0) * h.z)
        };
        let faces = [
            [(1., -1., -1.), (1., 1., -1.), (1., 1., 1.), (1., -1., 1.)],
            [
                (-1., -1., -1.),
                (-1., -1., 1.),
                (-1., 1., 1.),
                (-1., 1., -1.),
            ],
            [(-1., 1., -1.), (-1., 1., 1.), (1., 1., 1.), (1., 1., -1.)],
            [
                (-1., -1., -1.),
                (1., -1., -1.),
                (1., -1., 1.),
                (-1., -1., 1.),
            ],
            [(-1., -1., 1.), (1., -1., 1.), (1., 1., 1.), (-1., 1., 1.)],
        ];
        for f in faces {
            self.add_polygon(
                f.iter().map(|&(x, y, z)| corner(x, y, z)).collect(),
                material,
            );
        }
    }

    /// Adds a checkerboard panel at `world_from_board`: the squares on a light panel whose
    /// extent `outline` (x0, y0, x1, y1, board coordinates: corner (i, j) at (i s, j s)) is
    /// the print's margin or the larger board it is mounted on; returns its material index.
    #[allow(clippy::too_many_arguments)]
    pub fn add_checkerboard(
        &mut self,
        world_from_board: &Pose3,
        inner_cols: usize,
        inner_rows: usize,
        square_m: f64,
        outline: [f64; 4],
        light: Material,
        dark_albedo: [f64; 3],
        dark_reflectivity: f64,
    ) -> usize {
        let mut m = light;
        m.board = Some(BoardTexture {
            board_from_world: world_from_board.inverse(),
            square_m,
            squares_x: inner_cols + 1,
            squares_y: inner_rows + 1,
            dark_albedo,
            dark_reflectivity,
        });
        let id = self.add_material(m);
        let [x0, y0, x1, y1] = outline;
        // Counter-clockwise seen from the front (board -z), so the normal faces the viewer.
        let corners = [(x0, y0), (x0, y1), (x1, y1), (x1, y0)]
            .iter()
            .map(|&(x, y)| world_from_board * Point3::new(x, y, 0.0))
            .collect();
        self.add_polygon(corners, id);
        id
    }

    /// A furnished room around the origin: floor with large low-contrast tiles, four walls, a
    /// ceiling, a cabinet and a box off to the sides (out of the calibration area).
    pub fn room() -> Scene {
        let mut s = Scene::bare_room(-3.0, 5.5, -4.0, 4.0);
        let cabinet = s.add_material(Material::plain([0.35, 0.25, 0.18], 0.5));
        let carton = s.add_material(Material::plain([0.6, 0.5, 0.35], 0.7));
        let p = Point3::new;
        s.add_box(p(-1.5, 3.6, 0.0), Vector3::new(1.0, 0.5, 0.9), 0.0, cabinet);
        s.add_box(p(0.8, -3.2, 0.0), Vector3::new(0.5, 0.4, 0.35), 0.3, carton);
        s
    }

    /// An empty room spanning `[x0, x1] x [y0, y1]`: tiled floor, four walls, a ceiling.
    pub fn bare_room(x0: f64, x1: f64, y0: f64, y1: f64) -> Scene {
        let mut s = Scene::empty();
        let floor = s.add_material(Material {
            albedo: [0.55, 0.47, 0.38],
            reflectivity: 0.7,
            checker_m: Some(0.6),
            checker_contrast: 0.04,
            board: None,
        });
        let wall = s.add_material(Material::plain([0.78, 0.77, 0.74], 0.8));
        let wall2 = s.add_material(Material::plain([0.70, 0.72, 0.76], 0.8));
        let ceiling = s.add_material(Material::plain([0.9, 0.9, 0.9], 0.8));
        let top = 2.6;
        let p = Point3::new;
        s.add_polygon(
            vec![
                p(x0, y0, 0.0),
                p(x1, y0, 0.0),
                p(x1, y1, 0.0),
                p(x0, y1, 0.0),
            ],
            floor,
        );
        s.add_polygon(
            vec![
                p(x0, y0, top),
                p(x0, y1, top),
                p(x1, y1, top),
                p(x1, y0, top),
            ],
            ceiling,
        );
        s.add_polygon(
            vec![
                p(x1, y0, 0.0),
                p(x1, y0, top),
                p(x1, y1, top),
                p(x1, y1, 0.0),
            ],
            wall,
        );
        s.add_polygon(
            vec![
                p(x0, y0, 0.0),
                p(x0, y1, 0.0),
                p(x0, y1, top),
                p(x0, y0, top),
            ],
            wall,
        );
        s.add_polygon(
            vec![
                p(x0, y1, 0.0),
                p(x1, y1, 0.0),
                p(x1, y1, top),
                p(x0, y1, top),
            ],
            wall2,
        );
        s.add_polygon(
            vec![
                p(x0, y0, 0.0),
                p(x0, y0, top),
                p(x1, y0, top),
                p(x1, y0, 0.0),
            ],
            wall2,
        );
        s
    }

    /// Adds an upright cone (a pyramid of `sides` faces) with its base centred at `centre`.
    pub fn add_cone(
        &mut self,
        centre: Point3<f64>,
        radius: f64,
        height: f64,
        sides: usize,
        material: usize,
    ) {
        let apex = centre + Vector3::new(0.0, 0.0, height);
        let rim = |k: usize| {
            let a = std::f64::consts::TAU * k as f64 / sides as f64;
            centre + Vector3::new(radius * a.cos(), radius * a.sin(), 0.0)
        };
        for k in 0..sides {
            self.add_polygon(vec![rim(k), rim(k + 1), apex], material);
        }
    }

    /// Adds a ball (a polyhedron of `rings` x `segments` quads) resting on the floor at
    /// `centre` (the point below its centre).
    pub fn add_ball(
        &mut self,
        centre: Point3<f64>,
        radius: f64,
        rings: usize,
        segments: usize,
        material: usize,
    ) {
        let c = centre + Vector3::new(0.0, 0.0, radius);
        let at = |ring: usize, seg: usize| {
            let polar = std::f64::consts::PI * ring as f64 / rings as f64;
            let az = std::f64::consts::TAU * seg as f64 / segments as f64;
            c + radius * Vector3::new(polar.sin() * az.cos(), polar.sin() * az.sin(), polar.cos())
        };
        for ring in 0..rings {
            for seg in 0..segments {
                let (a, b) = (at(ring, seg), at(ring, seg + 1));
                let (d, e) = (at(ring + 1, seg), at(ring + 1, seg + 1));
                if ring == 0 {
                    self.add_polygon(vec![a, d, e], material);
                } else if ring == rings - 1 {
                    self.add_polygon(vec![a, d, b], material);
                } else {
                    self.add_polygon(vec![a, d, e, b], material);
                }
            }
        }
    }

    /// Adds a V-board standing at `world_from_board` (see [`crate::vboard`] for its frame).
    pub fn add_vboard(&mut self, board: &VBoard, world_from_board: &Pose3) {
        for wing in Wing::BOTH {
            let m = self.add_material(Material::from_rgb8(board.wing_rgb(wing), 0.8));
            let corners = board
                .wing_corners()
                .iter()
                .map(|c| world_from_board * board.board_point(wing, c))
                .collect();
            self.add_polygon(corners, m);
        }
    }

    /// The nearest hit along a ray (`dir` need not be unit; `distance` is in units of `dir`).
    pub fn cast(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> Option<Hit> {
        let mut best: Option<(f64, usize)> = None;
        for (i, poly) in self.polygons.iter().enumerate() {
            if let Some(t) = poly.intersect(origin, dir)
                && best.is_none_or(|(bt, _)| t < bt)
            {
                best = Some((t, i));
            }
        }
        best.map(|(t, i)| {
            let poly = &self.polygons[i];
            Hit {
                distance: t,
                point: origin + dir * t,
                normal: poly.normal,
                material: poly.material,
                polygon: i,
            }
        })
    }

    /// Linear RGB radiance seen along a ray: Lambertian shading with ambient light.
    pub fn shade(&self, origin: &Point3<f64>, dir: &Vector3<f64>) -> [f64; 3] {
        match self.cast(origin, dir) {
            None => [0.0; 3],
            Some(hit) => self.shade_hit(&hit),
        }
    }

    /// Radiance of a hit: constant over a polygon's uniform texel (distant light, flat faces).
    pub fn shade_hit(&self, hit: &Hit) -> [f64; 3] {
        let m = &self.materials[hit.material];
        let diffuse = hit.normal.dot(&self.light).abs();
        let light = self.ambient + (1.0 - self.ambient) * diffuse;
        m.albedo_at(&hit.point).map(|c| c * light)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cast_hits_the_nearest_polygon() {
        let s = Scene::room();
        let hit = s
            .cast(&Point3::new(0.0, 0.0, 0.5), &Vector3::new(1.0, 0.0, 0.0))
            .unwrap();
        assert!((hit.distance - 5.5).abs() < 1e-9, "front wall at x = 5.5");
        let down = s
            .cast(&Point3::new(0.3, 0.2, 0.5), &Vector3::new(0.0, 0.0, -1.0))
            .unwrap();
        assert!((down.point.z).abs() < 1e-12 && (down.distance - 0.5).abs() < 1e-12);
    }

    #[test]
    fn board_wing_is_hit_at_its_width() {
        let board = crate::rig::default_rig().vboard.unwrap();
        let mut s = Scene::room();
        // Board 2 m ahead, fold towards the origin.
        let pose = Pose3::new(
            Vector3::new(2.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, std::f64::consts::PI),
        );
        s.add_vboard(&board, &pose);
        // Straight ahead at 0.3 m height: the fold, 2 m away.
        let hit = s.cast(&Point3::new(0.0, 0.0, 0.3), &Vector3::x()).unwrap();
        assert!((hit.distance - 2.0).abs() < 1e-9);
        assert!(hit.material >= s.materials.len() - 2);
        // The left wing at z = 0.3 ends at s = w(0.3) along its direction.
        let end = pose
            * board.board_point(
                Wing::Left,
                &nalgebra::Point2::new(board.width_at(0.3) - 1e-4, 0.3),
            );
        assert!(end.y > 0.0, "the left wing is on the robot's left");
        let dir = end - Point3::new(0.0, 0.0, 0.3);
        let hit = s.cast(&Point3::new(0.0, 0.0, 0.3), &dir).unwrap();
        assert!((hit.distance - 1.0).abs() < 1e-6);
    }
}
