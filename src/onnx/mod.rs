//! The ONNX path: the DINOv2 backbone written as an ONNX graph straight from the loaded
//! weights (no PyTorch needed, so the same file can go to TensorRT on a Jetson), and an
//! ONNX Runtime backend that runs it.

pub mod export;
pub mod proto;
pub mod runtime;
