//! focusd: focus stack → depth, all-in-focus image, targets and 3D point clouds.
//!
//! The data flows one way, one module per stage:
//! acquire (`servo`, `camera`) → (`detect` ∥ `reconstruct`) → `fuse` → `products` → `store` →
//! `service`; `products` runs one typed reconstruction job from a stored stack to its files.
//! `stack`, `imageio`, `optics`, `ply`, `calibrate`, `reconstruct` and `detect` are pure: plain buffers in,
//! plain buffers out, no tokio, HTTP or hardware.

pub mod acquire;
pub mod calibrate;
pub mod camera;
pub mod config;
pub mod detect;
pub mod eval;
pub mod fuse;
pub mod imageio;
pub mod memory;
pub mod optics;
pub mod ply;
pub mod preview;
pub mod products;
pub mod reconstruct;
pub mod service;
pub mod servo;
pub mod sim_rig;
pub mod stack;
pub mod store;
