//! Build script: only under the `realsense` feature, add an rpath so `limbrigd` and the tests find
//! the librealsense2 that `scripts/setup-realsense` prepared (realsense-sys adds none), and the
//! shared libpython it depends on.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=LIMBRIG_REALSENSE_LIBDIR");
    println!("cargo:rerun-if-env-changed=LIMBRIG_PYTHON_LIBDIR");
    // rusb must link the system libusb (scripts/setup installs libusb-1.0-0-dev); libusb1-sys
    // silently builds its own copy when pkg-config cannot find it, which we refuse.
    if std::env::var_os("DEP_USB_1.0_VENDORED").is_some() {
        panic!(
            "libusb was vendored: install the system library (apt-get install libusb-1.0-0-dev, \
             or run scripts/setup) so rusb links it"
        );
    }
    if std::env::var_os("CARGO_FEATURE_REALSENSE").is_none() {
        return;
    }
    if std::env::var("CARGO_CFG_TARGET_ARCH").as_deref() == Ok("aarch64") {
        require_board_librealsense();
    }
    let manifest = std::path::PathBuf::from(
        std::env::var("CARGO_MANIFEST_DIR").expect("cargo always sets CARGO_MANIFEST_DIR"),
    );
    let default_lib = manifest.join("../.cache/realsense/lib");
    let rs_lib = std::env::var("LIMBRIG_REALSENSE_LIBDIR")
        .map(std::path::PathBuf::from)
        .unwrap_or(default_lib);
    let rs_lib = rs_lib.canonicalize().unwrap_or(rs_lib);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", rs_lib.display());
    // libpython3.11.so.1.0 (a NEEDED entry of the patched library): setup-realsense records its
    // directory next to the library; the dynamic loader also searches the system paths.
    let recorded = rs_lib.join("python-libdir");
    println!("cargo:rerun-if-changed={}", recorded.display());
    let py = std::env::var("LIMBRIG_PYTHON_LIBDIR")
        .ok()
        .or_else(|| std::fs::read_to_string(&recorded).ok());
    if let Some(dir) = py {
        let dir = dir.trim();
        if !dir.is_empty() {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        }
    }
}

/// On aarch64 (the ring's board) there is no pyrealsense2 wheel to take librealsense2 from, so the
/// `realsense` feature needs a librealsense 2.56 built on or for the board. Without one, stop here
/// with what to install instead of realsense-sys's bare "pkg-config failed".
fn require_board_librealsense() {
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_PATH");
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu");
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_PATH_aarch64_unknown_linux_gnu");
    match pkg_config::Config::new()
        .atleast_version("2.56")
        .cargo_metadata(false)
        .probe("realsense2")
    {
        Ok(_) => {}
        Err(e) => panic!(
            "the `realsense` feature on aarch64 needs librealsense 2.56 (realsense2.pc) for the \
             board, and pkg-config did not find it ({e}). PyPI has no aarch64 pyrealsense2 wheel, \
             so build librealsense v2.56.5 from source on the board (or into a sysroot for it) \
             with -DFORCE_RSUSB_BACKEND=ON -DBUILD_EXAMPLES=OFF -DBUILD_GRAPHICAL_EXAMPLES=OFF, \
             install it (it puts realsense2.pc under <prefix>/lib/pkgconfig), and point \
             PKG_CONFIG_PATH (or, cross-building, PKG_CONFIG_PATH_aarch64_unknown_linux_gnu) at \
             that directory; the recipe is in daemon/README.md, \"On the board\". Or build \
             without the feature (the default): limbrigd then runs the simulated ring."
        ),
    }
}
