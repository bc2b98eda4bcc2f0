//! The simulated focusd rig: a physically based focus-stack renderer, servo firmware and camera.

pub mod pty;
pub mod servo;
