//! The dependency rules the code layout promises, checked on the sources themselves: the
//! imaging core never calls the simulator (its flat field comes in as an instrument response),
//! and the instrument crate stays pure numbers.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).expect("readable source folder") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

#[test]
fn nothing_in_the_imaging_core_imports_the_simulator() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = rust_files(&root.join("src/imaging"));
    assert!(files.len() >= 5, "{files:?}");
    for file in files {
        let text = std::fs::read_to_string(&file).expect("source");
        for (i, line) in text.lines().enumerate() {
            assert!(
                !line.contains("r3dcgi_sim") && !line.contains("r3dcgi-sim"),
                "{}:{}: the imaging core must not use the simulator: {line}",
                file.display(),
                i + 1
            );
        }
    }
}

#[test]
fn the_instrument_crate_depends_only_on_numbers_and_json() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let manifest =
        std::fs::read_to_string(root.join("instrument/Cargo.toml")).expect("instrument manifest");
    let deps = manifest
        .split("[dependencies]")
        .nth(1)
        .and_then(|rest| rest.split("\n[").next())
        .expect("a [dependencies] table");
    let names: Vec<&str> = deps
        .lines()
        .filter_map(|l| l.split(['.', '=', ' ']).next())
        .filter(|n| !n.is_empty() && !n.starts_with('#'))
        .collect();
    assert_eq!(
        names,
        ["libm", "serde", "serde_json", "thiserror"],
        "{deps}"
    );
    for file in rust_files(&root.join("instrument/src")) {
        let text = std::fs::read_to_string(&file).expect("source");
        assert!(
            !text.contains("r3dcgi_sim")
                && !text.contains("r3dcgi_drivers")
                && !text.contains("tokio"),
            "{} must stay free of the simulator, drivers and async",
            file.display()
        );
    }
}
