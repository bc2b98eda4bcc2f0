//! Downlink: depth, all-in-focus image and light field from a registered focus stack.
