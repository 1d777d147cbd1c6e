//! Loading other people's Go1 MJCF files by the standard names.

mod common;

use std::sync::Arc;

use common::*;
use gaitd_sim::*;

/// A minimal Go1-named model: box trunk, capsule legs, sphere feet, a plane called "ground".
fn minimal_go1(skip_joint: Option<&str>, actuator: bool) -> String {
    let mut legs = String::new();
    for (leg, x, y) in [
        ("FR", 0.19, -0.05),
        ("FL", 0.19, 0.05),
        ("RR", -0.19, -0.05),
        ("RL", -0.19, 0.05),
    ] {
        let joint = |name: &str, attrs: &str| {
            let full = format!("{leg}_{name}_joint");
            if skip_joint == Some(full.as_str()) {
                String::new()
            } else {
                format!(r#"<joint name="{full}" {attrs}/>"#)
            }
        };
        let side = if y < 0.0 { -0.08 } else { 0.08 };
        legs += &format!(
            r#"
      <body name="{leg}_hip" pos="{x} {y} 0">
        {hip}
        <geom type="sphere" size="0.04" mass="0.6"/>
        <body name="{leg}_thigh" pos="0 {side} 0">
          {thigh}
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02" mass="1"/>
          <body name="{leg}_calf" pos="0 0 -0.2">
            {calf}
            <geom type="capsule" fromto="0 0 0 0 0 -0.18" size="0.012" mass="0.15"/>
            <geom name="{leg}" type="sphere" size="0.02" pos="0 0 -0.2" mass="0.05"/>
          </body>
        </body>
      </body>"#,
            hip = joint("hip", r#"axis="1 0 0" range="-0.8 0.8""#),
            thigh = joint("thigh", r#"axis="0 1 0" range="-0.6 4.5""#),
            calf = joint("calf", r#"axis="0 1 0" range="-2.8 -0.9""#),
        );
    }
    let actuators = if actuator {
        r#"<actuator><position name="pull" joint="FR_thigh_joint" kp="300"/><motor joint="RL_calf_joint" gear="1"/></actuator>"#
    } else {
        ""
    };
    format!(
        r#"<mujoco model="minimal_go1">
  <compiler angle="radian"/>
  <worldbody>
    <geom name="ground" type="plane" size="5 5 0.1"/>
    <body name="base" pos="0 0 0.4">
      <freejoint/>
      <geom type="box" size="0.19 0.05 0.05" mass="5"/>{legs}
    </body>
  </worldbody>
  {actuators}
</mujoco>"#
    )
}

fn write(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_minimal_go1_file_loads_and_its_actuators_are_disabled() {
    let dir = temp_dir("minimal");
    let with = write(&dir, "with.xml", &minimal_go1(None, true));
    let without = write(&dir, "without.xml", &minimal_go1(None, false));
    let p = PhysicsParams::default();
    let a = Arc::new(Go1Model::from_file(&with, &p).unwrap());
    let b = Arc::new(Go1Model::from_file(&without, &p).unwrap());
    assert!(
        (a.total_mass() - (5.0 + 4.0 * 1.8)).abs() < 1e-9,
        "{}",
        a.total_mass()
    );
    assert_eq!(a.mj().ffi().nu, 2);
    assert_eq!(a.physics_dt(), p.physics_dt());
    assert_eq!(a.mj().geom_friction()[a.floor_geom()][0], p.ground_friction);
    assert_eq!(
        a.mj()
            .id_to_name(mujoco_rs::prelude::MjtObjBase::mjOBJ_GEOM, a.floor_geom()),
        Some("ground")
    );

    let cfg = EnvConfig {
        initial_pose: InitialPose::Standing,
        ..Default::default()
    };
    let mut ea = Go1Env::new(a.clone(), cfg);
    let mut eb = Go1Env::new(b.clone(), cfg);
    // Feet placed on the ground: 0.2 + 0.2 legs at (0.9, −1.8) plus the foot radius.
    let h = 0.4 * 0.9f64.cos() + 0.02;
    assert!((ea.trunk_height() - h).abs() < 0.01, "{}", ea.trunk_height());
    for _ in 0..100 {
        ea.step_tick();
        eb.step_tick();
    }
    assert_eq!(ea.joint_q(), eb.joint_q(), "an actuator changed the motion");
    assert!(ea.mj_data().qfrc_actuator().iter().all(|&f| f == 0.0));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_missing_joint_is_named() {
    let dir = temp_dir("missing");
    let path = write(&dir, "go1.xml", &minimal_go1(Some("RL_calf_joint"), false));
    let err = Go1Model::from_file(&path, &PhysicsParams::default()).unwrap_err();
    match &err {
        ModelError::Missing(what) => assert_eq!(what, &["joint `RL_calf_joint`".to_string()]),
        other => panic!("{other:?}"),
    }
    assert!(err.to_string().contains("RL_calf_joint"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn missing_feet_and_floor_are_all_listed() {
    let xml = minimal_go1(None, false)
        .replace(r#"name="FL" type="sphere""#, r#"type="sphere""#)
        .replace(r#"<geom name="ground" type="plane" size="5 5 0.1"/>"#, "");
    let err = Go1Model::from_xml_str(&xml, &PhysicsParams::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("`FL`") && err.contains("floor"), "{err}");
}

#[test]
fn malformed_xml_is_an_error_not_a_panic() {
    let dir = temp_dir("malformed");
    let path = write(
        &dir,
        "bad.xml",
        "<mujoco><worldbody><body name=\"trunk\"></worldbody>",
    );
    match Go1Model::from_file(&path, &PhysicsParams::default()) {
        Err(ModelError::Load(text)) => assert!(!text.is_empty()),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        Go1Model::from_file(dir.join("absent.xml"), &PhysicsParams::default()),
        Err(ModelError::Load(_))
    ));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_root_without_free_joint_is_rejected() {
    let xml = minimal_go1(None, false).replace("<freejoint/>", "");
    let err = Go1Model::from_xml_str(&xml, &PhysicsParams::default()).unwrap_err();
    assert!(matches!(err, ModelError::Invalid(_)), "{err}");
}

#[test]
fn the_builtin_file_loads_from_disk_too() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/go1.xml");
    let m = Go1Model::from_file(path, &PhysicsParams::default()).unwrap();
    assert_eq!(m.total_mass(), builtin().total_mass());
}
