//! Checks that the native libraries (libtorch through tch, libmujoco through mujoco-rs) load
//! and work: `caiac doctor` prints this report, and the tests call it so a broken setup fails
//! early with a message instead of deep inside a stage.

use mujoco_rs::prelude::*;

/// What the native-library check found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NativeReport {
    pub mujoco_version: String,
    /// Time after 100 physics steps of a falling box; proves stepping works.
    pub mujoco_probe_time: f64,
    /// Height of the box after falling onto the floor (about its half-size, 0.025).
    pub mujoco_probe_box_z: f64,
    pub torch_threads: i64,
    pub torch_cuda_available: bool,
    /// `sum(ones(3,4) @ ones(4,5))` = 60, computed by libtorch.
    pub torch_probe_sum: f64,
}

const PROBE_XML: &str = r#"
<mujoco model="probe">
  <option timestep="0.002"/>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body name="box" pos="0 0 0.2">
      <freejoint/>
      <geom type="box" size="0.025 0.025 0.025" mass="0.1"/>
    </body>
  </worldbody>
</mujoco>
"#;

/// Loads a tiny MuJoCo scene and steps it, and runs a small libtorch matmul.
pub fn check() -> Result<NativeReport, String> {
    let model = MjModel::from_xml_string(PROBE_XML).map_err(|e| format!("libmujoco could not load a model: {e:?}"))?;
    let mut data = MjData::new(&model);
    for _ in 0..500 {
        data.step();
    }
    let t = tch::Tensor::ones([3, 4], (tch::Kind::Float, tch::Device::Cpu));
    let u = tch::Tensor::ones([4, 5], (tch::Kind::Float, tch::Device::Cpu));
    let sum = t.matmul(&u).sum(tch::Kind::Double).double_value(&[]);
    Ok(NativeReport {
        mujoco_version: mujoco_rs::mujoco_version().to_string(),
        mujoco_probe_time: data.time(),
        mujoco_probe_box_z: data.qpos()[2],
        torch_threads: tch::get_num_threads() as i64,
        torch_cuda_available: tch::Cuda::is_available(),
        torch_probe_sum: sum,
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn native_libraries_load_and_compute() {
        let r = super::check().unwrap();
        assert_eq!(r.mujoco_version, "3.17.0");
        assert!((r.mujoco_probe_time - 1.0).abs() < 1e-9, "{r:?}");
        assert!((r.mujoco_probe_box_z - 0.025).abs() < 0.005, "box rests on the floor: {r:?}");
        assert_eq!(r.torch_probe_sum, 60.0);
    }
}
