//! The daemon's async, networked layer: REST API, events, metrics, capture orchestration.

pub mod api;
pub mod calibration;
pub mod console;
pub mod db;
pub mod events;
pub mod metrics;
pub mod openapi;
pub mod orchestrator;
pub mod request;
pub mod routes;
pub mod server;
pub mod streaming;
pub mod systemd;
