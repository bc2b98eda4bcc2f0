//! The paper's light-field path (placeholder while being written).
use serde::Serialize;

use super::{FrameSource, Output, Params, Progress, ReconstructError, Window};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LightfieldParams {
    pub views_per_side: usize,
    pub iterations: usize,
    pub view_spacing: Option<f64>,
}
impl Default for LightfieldParams {
    fn default() -> Self {
        LightfieldParams { views_per_side: 5, iterations: 8, view_spacing: None }
    }
}
#[derive(Debug, Clone)]
pub struct LightField {
    pub views_per_side: usize,
    pub width: usize,
    pub height: usize,
    pub views: Vec<Vec<f32>>,
}
impl LightField {
    pub fn grid_position(&self, k: usize) -> (usize, usize) {
        (k / self.views_per_side, k % self.views_per_side)
    }
}
pub fn run_pipeline(
    _src: &dyn FrameSource,
    _params: &Params,
    _win: Window,
    _progress: Progress,
) -> Result<Output, ReconstructError> {
    Err(ReconstructError::Param("light-field path not built yet".into()))
}
