//! A light field's views on their grid: what the light-field reconstruction (`lightfield.rs`)
//! produces and the block matching (`disparity.rs`) reads, in a module of its own so that
//! neither of the two imports the other's type from it.

/// A reconstructed light field (luma views, window size), views row-major on the grid.
#[derive(Debug, Clone)]
pub struct LightField {
    pub views_per_side: usize,
    pub width: usize,
    pub height: usize,
    /// View offsets (fraction of the aperture) along one side.
    pub offsets: Vec<f32>,
    /// Light share of each view (Σ = 1), see [`super::lightfield::Geometry::weights`].
    pub weights: Vec<f32>,
    pub views: Vec<Vec<f32>>,
}

impl LightField {
    pub fn grid_position(&self, k: usize) -> (usize, usize) {
        (k / self.views_per_side, k % self.views_per_side)
    }
}
