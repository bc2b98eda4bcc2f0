//! Host driver for the lens-servo controller (wire protocol in `firmware-protocol`).
