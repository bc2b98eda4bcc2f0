//! The simulated focusd rig: a physically based focus-stack renderer, servo firmware and camera.

pub mod camera;
pub mod geometry;
pub mod loopback;
pub mod pty;
pub mod render;
pub mod scene;
pub mod servo;
pub mod texture;
