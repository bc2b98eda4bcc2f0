//! NL-means (placeholder).
use serde::Serialize;
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct NlMeansParams {}
