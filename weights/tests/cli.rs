//! The `gaitd-weights` binary: exit codes and what it prints.

mod common;

use std::process::Command;

use common::{edit_manifest, Scratch};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gaitd-weights"))
}

#[test]
fn random_then_check_succeeds() {
    let s = Scratch::new("cli_ok");
    let dir = s.join("w");
    let out = bin()
        .args(["random", "--out"])
        .arg(&dir)
        .args(["--seed", "4", "--hidden", "64,32"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("5 networks") && text.contains("parameters") && text.contains("bytes"),
        "{text}"
    );

    let out = bin().arg("check").arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("2190 → 64 → 32 → 12") && text.contains("elu,elu,identity"),
        "{text}"
    );
    assert!(
        text.contains(&format!("{:#018x}", gaitd_weights::obs::OBS_LAYOUT_HASH)),
        "{text}"
    );
    for name in ["policy", "dynamics", "reward", "value"] {
        assert!(text.contains(name), "{text}");
    }

    // Writing over it is refused.
    let out = bin().args(["random", "--out"]).arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("refusing"));
}

#[test]
fn check_of_invalid_weights_exits_2_with_the_reason() {
    let s = Scratch::new("cli_invalid");
    let dir = common::weights(&s);
    edit_manifest(&dir, |m| m.normalisation.obs_std[0] = -1.0);
    let out = bin().arg("check").arg(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("obs_std[0]") && err.contains("must be > 0"), "{err}");
}

#[test]
fn bad_command_lines_exit_2() {
    for args in [
        &["frobnicate"][..],
        &["random"],
        &["random", "--out", "x", "--hidden", "a,b"],
        &["check"],
    ] {
        let out = bin().args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {out:?}");
    }
}
