//! Generates the cmappo.v1 messages and the tonic client and server, and the
//! ONNX model messages (`onnx/onnx.proto`, messages only), with protox (a
//! protobuf compiler in Rust): no protoc on the machine.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "cmappo/v1/cmappo.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    tonic_prost_build::configure()
        // Weight blobs are cloned to every watcher: share, do not copy.
        .bytes(".cmappo.v1.PolicyUpdate.weights")
        .compile_fds(fds)?;
    let onnx = "onnx/onnx.proto";
    println!("cargo:rerun-if-changed={onnx}");
    prost_build::Config::new().compile_fds(protox::compile([onnx], ["."])?)?;
    Ok(())
}
