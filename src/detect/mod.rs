//! Uplink: object detection on every frame (ONNX Runtime) and the merge across the stack.
