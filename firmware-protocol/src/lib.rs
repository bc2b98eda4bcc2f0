//! The focusd lens-servo wire protocol, shared by the host driver, the firmware and the simulator.
//!
//! `no_std` and allocation-free; the `std` feature adds host conveniences.
#![cfg_attr(not(feature = "std"), no_std)]
