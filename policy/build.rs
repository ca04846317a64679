//! Let the extension and the test binaries find libtorch with no environment variable.
fn main() {
    // The Python module: site-packages/chained_policy/*.so -> site-packages/torch/lib.
    println!("cargo:rustc-link-arg-cdylib=-Wl,-rpath,$ORIGIN/../torch/lib");
    // cargo test / bench (built without the `python` feature): the libtorch torch-sys
    // linked against, by absolute path.
    if std::env::var_os("CARGO_FEATURE_PYTHON").is_none() {
        if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
