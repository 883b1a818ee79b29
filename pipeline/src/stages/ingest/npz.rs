//! NumPy archives in the CAIAC Fetch layout (the reference code's replay buffers).
//!
//! Arrays: `o` (N, T+1, obs) observations, `ag` (N, T+1, goal) achieved goals, `g`
//! (N, T, goal) desired goals, `u` (N, T, act) actions; float32 or float64. There are no
//! stored rewards or flags: rewards are computed with the env spec's reward from the next
//! achieved goal and the desired goal, no step is terminal, and the last step of each
//! episode is truncated (time limit).

use super::{ColumnKeys, InputError, Locator, ReadResult, canonical_obs, check_finite};
use crate::data::episodes::Episode;
use caiac_schemas::{EnvSpec, TransitionsLayout};
use npyz::npz::NpzArchive;
use npyz::{DType, TypeChar};
use std::path::Path;

const KEYS: ColumnKeys =
    ColumnKeys { obs: "o", action: "u", next_obs: "o", reward: "ag", achieved_goal: "ag", desired_goal: "g" };

/// A 3-D array (N, T, D) as f32.
struct Array3 {
    values: Vec<f32>,
    shape: [usize; 3],
}

fn read_array(
    npz: &mut NpzArchive<std::io::BufReader<std::fs::File>>,
    loc: &Locator,
    key: &str,
    names: &[String],
) -> Result<Array3, InputError> {
    let arr = npz.by_name(key).map_err(|e| loc.err(key, format!("cannot read: {e}")))?.ok_or_else(|| {
        loc.err(key, format!("is missing; a CAIAC Fetch .npz has arrays o, ag, g, u (found: {})", names.join(", ")))
    })?;
    let shape: Vec<usize> = arr.shape().iter().map(|&d| d as usize).collect();
    let [n, t, d] = shape[..] else {
        return Err(loc.err(key, format!("has shape {shape:?}, expected 3 dims (episodes, steps, dim)")));
    };
    if arr.order() == npyz::Order::Fortran {
        return Err(loc.err(key, "is stored in Fortran order; save it in C order (np.ascontiguousarray)"));
    }
    let values: Vec<f32> = match arr.dtype() {
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 4 => {
            arr.into_vec::<f32>().map_err(|e| loc.err(key, format!("cannot read: {e}")))?
        }
        DType::Plain(ts) if ts.type_char() == TypeChar::Float && ts.size_field() == 8 => arr
            .into_vec::<f64>()
            .map_err(|e| loc.err(key, format!("cannot read: {e}")))?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
        other => return Err(loc.err(key, format!("has dtype {}, expected float32 or float64", other.descr()))),
    };
    Ok(Array3 { values, shape: [n, t, d] })
}

pub(crate) fn read(path: &Path, spec: &EnvSpec) -> Result<ReadResult, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let mut npz =
        NpzArchive::open(path).map_err(|e| loc.file_err(format!("cannot open as a NumPy .npz archive: {e}")))?;
    let names: Vec<String> = npz.array_names().map(str::to_owned).collect();
    let layout = TransitionsLayout::for_spec(spec, false);
    let Some(g) = layout.goal_dim else {
        return Err(
            loc.file_err(format!("the .npz Fetch layout needs a goal env, but env spec `{}` has no [goal]", spec.name))
        );
    };
    if spec.reward.is_none() {
        return Err(
            loc.file_err(format!("env spec `{}` has no [reward]; .npz files carry no rewards to keep", spec.name))
        );
    }
    let o = read_array(&mut npz, &loc, "o", &names)?;
    let ag = read_array(&mut npz, &loc, "ag", &names)?;
    let dg = read_array(&mut npz, &loc, "g", &names)?;
    let u = read_array(&mut npz, &loc, "u", &names)?;
    let src_dim = spec.source_obs_dim();
    let [n, t1, _] = o.shape;
    if t1 < 2 {
        return Err(loc.err("o", format!("has shape {:?}, expected at least 2 observations per episode", o.shape)));
    }
    let t = t1 - 1;
    for (key, shape, want) in [
        ("o", o.shape, [n, t + 1, src_dim]),
        ("ag", ag.shape, [n, t + 1, g]),
        ("g", dg.shape, [n, t, g]),
        ("u", u.shape, [n, t, spec.action_dim]),
    ] {
        if shape != want {
            return Err(loc.err(
                key,
                format!(
                    "has shape {shape:?}, expected {want:?} (o is (N, T+1, obs) with N = {n}, T = {t}; env spec `{}`)",
                    spec.name
                ),
            ));
        }
    }
    let od = spec.obs_dim;
    let ad = spec.action_dim;
    let mut episodes = Vec::with_capacity(n);
    for i in 0..n {
        let obs_all = match canonical_obs(
            &o.values[i * (t + 1) * src_dim..(i + 1) * (t + 1) * src_dim],
            spec,
            &loc,
            "o",
            Some(i as u64),
        ) {
            Ok(obs) => obs,
            Err(problem) => {
                episodes.push(Err(problem));
                continue;
            }
        };
        let ag_all = &ag.values[i * (t + 1) * g..(i + 1) * (t + 1) * g];
        let mut ep = Episode {
            episode: i as u64,
            obs: obs_all[..t * od].to_vec(),
            next_obs: obs_all[od..].to_vec(),
            action: u.values[i * t * ad..(i + 1) * t * ad].to_vec(),
            achieved_goal: ag_all[..t * g].to_vec(),
            next_achieved_goal: ag_all[g..].to_vec(),
            desired_goal: dg.values[i * t * g..(i + 1) * t * g].to_vec(),
            terminated: vec![false; t],
            truncated: (0..t).map(|k| k == t - 1).collect(),
            ..Default::default()
        };
        ep.reward = ep
            .next_achieved_goal
            .chunks_exact(g)
            .zip(ep.desired_goal.chunks_exact(g))
            .map(|(a, d)| {
                if a.iter().chain(d).all(|v| v.is_finite()) {
                    spec.reward(a, d).expect("spec has a reward")
                } else {
                    f32::NAN
                }
            })
            .collect();
        episodes.push(check_finite(&ep, &layout, &loc, &KEYS).map(|_| ep));
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(ReadResult { source: format!("ingest:npz:{name}"), episodes, terminal_rows_dropped: 0 })
}
