//! `caiac train-policy` on a kitchen spec: the goal-conditioned skill model
//! ([`crate::engines::skill`]) trained on the demonstrations of a job directory's tables
//! (docs/METHOD.md section 13), read top to bottom: the data, the sample, the counterfactual
//! sample, the batch, the loop.
//!
//! - **Demonstrations**: the episodes the transitions table lists as such (`collect`: the
//!   scripted episodes that completed their task), else (an ingested dataset) the episodes
//!   that complete a goal task; random-action episodes kept for the world model are not
//!   imitated.
//! - **A sample**: a demonstration uniformly, a start `s` uniformly with `s + K` inside it; the
//!   window's `K` states and actions; the goal is the objects' positions after step
//!   `s + K - 1 + (G - 1)`, `G ~ Geometric(goal_p)`, capped at the demonstration's end.
//! - **`caiac`, fresh per sample** (share `cf_ratio`): an object is controlled in the window
//!   when the influence table flags it (smoothed CAI above theta) at any of its steps; each
//!   uncontrolled object is swapped with probability `swap_prob`: its positions over the
//!   window become those of a donor window of another demonstration, `K` steps where its
//!   smoothed CAI stays below `DONOR_THETA_SHARE x theta` (the reference's 0.15 against 0.2),
//!   and its goal part becomes the donor's state after the window.
//! - **`random-swap`**: as many objects as the `caiac` draw swaps, drawn uniformly, each from a
//!   uniformly drawn demonstration window, ignoring influence.
//! - **`coda-action`**: `caiac`'s sampling on the attention-mask scores (`influence_mask`,
//!   `caiac score --scorer mask`; docs/METHOD.md section 12): flags and donor windows from the
//!   smoothed mask entry action -> object and its threshold.
//! - **`coda`** (the reference's kitchen `compute_counterfactual_coda`): the window's sets are
//!   the components of the binarized mask free of the action and common to all its `K` steps
//!   (the agent may be in one); for each set, a donor window drawn uniformly from the
//!   demonstrations; when the set is a component at every step of the donor window too, its
//!   entities' states over the window are copied, the objects' goal parts too, as for `caiac`.
//! - **`caiac-shards`**: a materialized counterfactual window of the `counterfactuals` table
//!   (augment's windows must be `K` long) whose base is a demonstration window; the goal is the
//!   base's, with the swapped objects' parts their last counterfactual state.

use super::{
    Components, PolicyError, TrainPolicyConfig, TrainPolicySummary, check_scorer, influence_table, read_components,
    read_real, verified,
};
use crate::data::columns::{column, dictionary_names, fixed_size_list, primitive};
use crate::data::output::Staging;
use crate::data::table::{Manifest, OutputKind, check_output, move_into_place, read_file};
use crate::engines::skill::{self, SkillBatch, SkillCard, SkillCurvePoint, SkillModel, SkillSettings};
use crate::engines::td3::{Normalizer, Variant};
use crate::kitchen::{DEMONSTRATIONS, SkillLayout};
use crate::rng::Rng;
use arrow::array::{Array, AsArray, BooleanArray, Float32Array, ListArray};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

/// A donor window's objects stay below this share of theta (the reference: 0.15 / 0.2).
pub const DONOR_THETA_SHARE: f64 = 0.75;

/// The kitchen tables as the sampler reads them: per row the state, action and the goal
/// part of the next observation; the demonstrations' row ranges; per (row, object) flags.
struct Data {
    layout: SkillLayout,
    state: Vec<f32>,
    action: Vec<f32>,
    next_goal: Vec<f32>,
    demos: Vec<Range<usize>>,
    /// The demonstration of each row (`usize::MAX` outside any).
    demo_of: Vec<usize>,
    /// `controlled[row * objects + o]`: smoothed CAI above theta.
    controlled: Vec<bool>,
    /// Per object, the first rows of its donor windows (`K` calm rows inside one demonstration).
    donors: Vec<Vec<u32>>,
    /// Materialized counterfactual windows (`caiac-shards`).
    shards: Option<Shards>,
    /// The mask's components per row (`coda`).
    components: Option<Components>,
    k: usize,
    sd: usize,
    gd: usize,
    ad: usize,
    od: usize,
}

/// Counterfactual windows: `K` rows each, their base window's first row and swapped objects.
struct Shards {
    state: Vec<f32>,
    action: Vec<f32>,
    next_goal: Vec<f32>,
    base_row: Vec<u32>,
    swapped: Vec<u32>,
}

/// The influence table's per (row, object) smoothed CAI and flag, and theta.
fn read_influence(
    dir: &Path,
    manifest: &Manifest,
    real: &super::Real,
    names: &[String],
) -> Result<(Vec<f32>, Vec<bool>, f64), PolicyError> {
    let n = names.len();
    let (mut cai, mut flag) = (vec![0f32; real.rows * n], vec![false; real.rows * n]);
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&["episode", "t", "entity", "cai_smoothed", "controlled"]))?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        let entity = dictionary_names(&b, "entity", &path)?;
        let smoothed = column::<Float32Array>(&b, "cai_smoothed", &path)?;
        let controlled = column::<BooleanArray>(&b, "controlled", &path)?;
        for (i, name) in entity.iter().enumerate() {
            let (Some(row), Some(o)) = (real.index.row(ep.value(i), t.value(i)), names.iter().position(|x| x == name))
            else {
                continue;
            };
            cai[row * n + o] = smoothed.value(i);
            flag[row * n + o] = controlled.value(i);
        }
    }
    let theta = crate::data::influence::Theta::from_metadata(&manifest.metadata, dir)?.value;
    Ok((cai, flag, theta))
}

/// The counterfactual windows of `augment` whose base window lies in a demonstration.
fn read_shards(dir: &Path, manifest: &Manifest, real: &super::Real, d: &Data) -> Result<Shards, PolicyError> {
    let spec_cols = ["window", "step", "episode", "t", "obs", "action", "next_obs", "swapped_entities"];
    let mut rows: Vec<(u64, u32, u32, Vec<f32>, Vec<f32>, Vec<f32>, u32)> = Vec::new();
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&spec_cols))?;
        let window = primitive::<UInt64Type>(&b, "window", &path)?;
        let step = primitive::<UInt32Type>(&b, "step", &path)?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        let (obs_w, aw) = (d.od, d.ad);
        let (_, obs) = fixed_size_list::<Float32Type>(&b, "obs", &path, Some(obs_w))?;
        let (_, next) = fixed_size_list::<Float32Type>(&b, "next_obs", &path, Some(obs_w))?;
        let (_, action) = fixed_size_list::<Float32Type>(&b, "action", &path, Some(aw))?;
        let swapped = column::<ListArray>(&b, "swapped_entities", &path)?;
        for i in 0..b.num_rows() {
            let Some(base) = real.index.row(ep.value(i), t.value(i)) else {
                return Err(PolicyError::Config(format!(
                    "{}: names step {} of base episode {}, which the transitions table does not hold",
                    path.display(),
                    t.value(i),
                    ep.value(i)
                )));
            };
            let o = &obs.values()[i * obs_w..(i + 1) * obs_w];
            let nx = &next.values()[i * obs_w..(i + 1) * obs_w];
            let names = swapped.value(i);
            let names = names.as_string::<i32>();
            let mut bits = 0u32;
            for k in 0..names.len() {
                if let Some(e) = d.layout.object_names.iter().position(|n| n == names.value(k)) {
                    bits |= 1 << e;
                }
            }
            rows.push((
                window.value(i),
                step.value(i),
                base as u32,
                d.layout.state(o),
                action.values()[i * aw..(i + 1) * aw].to_vec(),
                d.layout.goal(nx),
                bits,
            ));
        }
    }
    rows.sort_by_key(|r| (r.0, r.1));
    let mut s = Shards { state: vec![], action: vec![], next_goal: vec![], base_row: vec![], swapped: vec![] };
    for w in rows.chunk_by(|a, b| a.0 == b.0) {
        // A window is usable when it is K consecutive steps inside one demonstration.
        let base = w[0].2 as usize;
        let consecutive = w.iter().enumerate().all(|(j, r)| r.1 as usize == j && r.2 as usize == base + j);
        if w.len() != d.k
            || !consecutive
            || d.demo_of[base] == usize::MAX
            || d.demo_of[base] != d.demo_of[base + d.k - 1]
        {
            continue;
        }
        s.base_row.push(base as u32);
        s.swapped.push(w.iter().fold(0, |m, r| m | r.6));
        for r in w {
            s.state.extend_from_slice(&r.3);
            s.action.extend_from_slice(&r.4);
            s.next_goal.extend_from_slice(&r.5);
        }
    }
    Ok(s)
}

/// Reads the tables `cfg.variant` samples from and indexes the demonstrations and donors.
fn load(
    spec: &EnvSpec,
    cfg: &TrainPolicyConfig,
    data_hashes: &mut HashMap<String, String>,
) -> Result<Data, PolicyError> {
    let tdir = cfg.dir.join("transitions");
    crate::ensure!(
        tdir.is_dir(),
        PolicyError::Config,
        "{}: no transitions table; pass the job directory with --dir",
        tdir.display()
    );
    let tman = verified(&tdir, "transitions", spec)?;
    let real = read_real(&tdir, &tman, spec)?;
    data_hashes.insert("transitions".into(), tman.content_hash());
    let layout = SkillLayout::of(spec);
    let (k, ad) = (cfg.skill_length, spec.action_dim);
    let od = spec.obs_dim;
    let (demos, demo_of) = demonstrations(&tdir, &tman, &real, k)?;
    crate::ensure!(
        !demos.is_empty(),
        PolicyError::Config,
        "{}: no demonstration (an episode of at least {k} steps that completes a goal task) to learn skills from",
        tdir.display()
    );
    let state: Vec<f32> = real.obs.chunks(od).flat_map(|o| layout.state(o)).collect();
    let next_goal: Vec<f32> = real.next_obs.chunks(od).flat_map(|o| layout.goal(o)).collect();
    let n = layout.object_names.len();
    let mut components = None;
    let (controlled, donors) = if cfg.variant == Variant::None {
        (vec![false; real.rows * n], vec![Vec::new(); n])
    } else {
        let table = influence_table(cfg.variant);
        let idir = cfg.dir.join(table);
        crate::ensure!(
            idir.is_dir(),
            PolicyError::Config,
            "{}: missing; variant `{}` needs the {} (or use --variant none)",
            idir.display(),
            cfg.variant,
            if table == "influence" {
                "score stage's influence table"
            } else {
                "mask-scored table of the [baselines] stages (`caiac score --scorer mask`)"
            }
        );
        let iman = verified(&idir, "influence", spec)?;
        iman.check_derived_from(&idir, "transitions", &tman.content_hash(), &tdir)?;
        check_scorer(&iman, &idir, cfg.variant)?;
        data_hashes.insert(table.into(), iman.content_hash());
        if cfg.variant == Variant::Coda {
            // CoDA swaps by the components alone: no flags, no donor pools.
            components = Some(read_components(&idir, &iman, &real, spec)?);
            (vec![false; real.rows * n], vec![Vec::new(); n])
        } else {
            let (cai, flag, theta) = read_influence(&idir, &iman, &real, &layout.object_names)?;
            let donors = donor_windows(&demos, &cai, n, k, (DONOR_THETA_SHARE * theta) as f32);
            (flag, donors)
        }
    };
    let (sd, gd) = (layout.state_dims.len(), layout.goal_dims.len());
    let mut d = Data {
        layout,
        state,
        action: real.action.clone(),
        next_goal,
        demos,
        demo_of,
        controlled,
        donors,
        shards: None,
        components,
        k,
        sd,
        gd,
        ad,
        od,
    };
    if cfg.variant == Variant::CaiacShards {
        let cdir = cfg.dir.join("counterfactuals");
        crate::ensure!(
            cdir.is_dir(),
            PolicyError::Config,
            "{}: missing; variant `caiac-shards` needs the augment stage's counterfactuals",
            cdir.display()
        );
        let cman = verified(&cdir, "counterfactuals", spec)?;
        cman.check_derived_from(&cdir, "transitions", &tman.content_hash(), &tdir)?;
        data_hashes.insert("counterfactuals".into(), cman.content_hash());
        let shards = read_shards(&cdir, &cman, &real, &d)?;
        crate::ensure!(
            !shards.base_row.is_empty(),
            PolicyError::Config,
            "{}: no counterfactual window of {k} steps inside a demonstration (augment's --window must equal --skill-length)",
            cdir.display()
        );
        d.shards = Some(shards);
    }
    Ok(d)
}

/// Per object, the first rows of the `k`-step windows inside a demonstration where its
/// smoothed CAI (`cai[row * objects + o]`) stays below `calm_below`.
fn donor_windows(demos: &[Range<usize>], cai: &[f32], objects: usize, k: usize, calm_below: f32) -> Vec<Vec<u32>> {
    (0..objects)
        .map(|o| {
            demos
                .iter()
                .flat_map(|rows| rows.start..rows.end + 1 - k)
                .filter(|&r| (r..r + k).all(|row| cai[row * objects + o] < calm_below))
                .map(|r| r as u32)
                .collect()
        })
        .collect()
}

/// The demonstrations' row ranges (at least `k` rows each) and each row's demonstration
/// (`usize::MAX` outside any): the table's `demonstrations` list (collect's), else the
/// episodes that complete a task.
fn demonstrations(
    tdir: &Path,
    tman: &Manifest,
    real: &super::Real,
    k: usize,
) -> Result<(Vec<Range<usize>>, Vec<usize>), PolicyError> {
    // Demonstrations: the table's list (collect's), else the episodes that complete a task;
    // at least K steps long.
    let listed: Option<std::collections::HashSet<u64>> = tman
        .stats
        .get(DEMONSTRATIONS)
        .and_then(|v| serde_json::from_value::<Vec<u64>>(v.clone()).ok())
        .map(|v| v.into_iter().collect());
    // The rewards are read only when the table lists no demonstrations.
    let rewards = if listed.is_none() { read_rewards(tdir, tman)? } else { Vec::new() };
    let mut demos = Vec::new();
    let mut demo_of = vec![usize::MAX; real.rows];
    let mut start = 0;
    while start < real.rows {
        let rows = start..real.episode_end[start] as usize;
        start = rows.end;
        let demo = match &listed {
            Some(ids) => ids.contains(&real.episode[rows.start]),
            None => rows.clone().any(|r| rewards[r] > 0.0),
        };
        if rows.len() >= k && demo {
            for r in rows.clone() {
                demo_of[r] = demos.len();
            }
            demos.push(rows);
        }
    }
    Ok((demos, demo_of))
}

/// Each row's reward, in the transitions table's order.
fn read_rewards(dir: &Path, manifest: &Manifest) -> Result<Vec<f32>, PolicyError> {
    let mut out = Vec::new();
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&["reward"]))?;
        out.extend_from_slice(column::<Float32Array>(&b, "reward", &path)?.values());
    }
    Ok(out)
}

/// A draw of `Geometric(p)` on {1, 2, ...}: the number of trials up to the first success.
fn geometric(p: f64, rng: &mut Rng) -> usize {
    if p >= 1.0 {
        return 1;
    }
    let u = 1.0 - rng.next_f64(); // in (0, 1]
    (u.ln() / (1.0 - p).ln()).floor() as usize + 1
}

/// One sample: the window's `K` states and actions and the goal, flat.
struct Sample {
    state: Vec<f32>,
    action: Vec<f32>,
    goal: Vec<f32>,
}

impl Data {
    /// The goal row of a window starting at `r0`: `r0 + K - 1 + (G - 1)`, capped at the
    /// demonstration's last row.
    fn goal_row(&self, r0: usize, goal_p: f64, rng: &mut Rng) -> usize {
        let end = self.demos[self.demo_of[r0]].end;
        (r0 + self.k - 1 + (geometric(goal_p, rng) - 1)).min(end - 1)
    }

    /// A real sample: a demonstration, a start, and the goal (module docs).
    fn real_sample(&self, goal_p: f64, rng: &mut Rng) -> (usize, Sample) {
        let demo = &self.demos[rng.below(self.demos.len() as u64) as usize];
        let r0 = demo.start + rng.below((demo.len() + 1 - self.k) as u64) as usize;
        let g = self.goal_row(r0, goal_p, rng);
        let (sd, ad, gd, k) = (self.sd, self.ad, self.gd, self.k);
        let sample = Sample {
            state: self.state[r0 * sd..(r0 + k) * sd].to_vec(),
            action: self.action[r0 * ad..(r0 + k) * ad].to_vec(),
            goal: self.next_goal[g * gd..(g + 1) * gd].to_vec(),
        };
        (r0, sample)
    }

    /// Object `o`'s positions over the window at `donor` replace the sample's, and its goal
    /// part becomes the donor's state after its window.
    fn swap_in(&self, s: &mut Sample, o: usize, donor: usize) {
        self.copy_window(s, &self.layout.object_state[o], donor);
        let last = donor + self.k - 1;
        for &i in &self.layout.object_goal[o] {
            s.goal[i] = self.next_goal[last * self.gd + i];
        }
    }

    /// The state dims `dims` over the window become the window's at `donor`.
    fn copy_window(&self, s: &mut Sample, dims: &[usize], donor: usize) {
        let sd = self.sd;
        for j in 0..self.k {
            for &i in dims {
                s.state[j * sd + i] = self.state[(donor + j) * sd + i];
            }
        }
    }

    /// A donor window for object `o`, uniform over its windows in the other demonstrations
    /// (none when it has none there). The pool is in row order, so the base's demonstration's
    /// windows are one block of it, skipped.
    fn donor(&self, o: usize, r0: usize, rng: &mut Rng) -> Option<usize> {
        let pool = &self.donors[o];
        let own = &self.demos[self.demo_of[r0]];
        let lo = pool.partition_point(|&r| (r as usize) < own.start);
        let hi = pool.partition_point(|&r| (r as usize) < own.end);
        let others = pool.len() - (hi - lo);
        if others == 0 {
            return None;
        }
        let i = rng.below(others as u64) as usize;
        Some(pool[if i < lo { i } else { i + hi - lo }] as usize)
    }

    /// CAIAC's counterfactual sample, drawn fresh; with `random`, the random-swap foil that
    /// swaps as many objects, drawn uniformly, from uniformly drawn windows.
    fn counterfactual_sample(&self, swap_prob: f64, goal_p: f64, random: bool, rng: &mut Rng) -> Sample {
        let (r0, mut s) = self.real_sample(goal_p, rng);
        let n = self.layout.object_names.len();
        let mut chosen = Vec::new();
        for o in 0..n {
            let controlled = (r0..r0 + self.k).any(|row| self.controlled[row * n + o]);
            if !controlled
                && rng.next_f64() < swap_prob
                && let Some(donor) = self.donor(o, r0, rng)
            {
                chosen.push((o, donor));
            }
        }
        if random {
            let mut objects: Vec<usize> = (0..n).collect();
            rng.shuffle(&mut objects);
            for &o in &objects[..chosen.len()] {
                let donor = self.uniform_window(rng);
                self.swap_in(&mut s, o, donor);
            }
        } else {
            for (o, donor) in chosen {
                self.swap_in(&mut s, o, donor);
            }
        }
        s
    }

    /// The first row of a window drawn uniformly: a demonstration, then a start in it.
    fn uniform_window(&self, rng: &mut Rng) -> usize {
        let demo = &self.demos[rng.below(self.demos.len() as u64) as usize];
        demo.start + rng.below((demo.len() + 1 - self.k) as u64) as usize
    }

    /// CoDA's counterfactual sample, drawn fresh (module docs): the window's action-free
    /// components common to all its steps, each swapped whole from a uniform donor window
    /// where it is a component at every step too.
    fn coda_sample(&self, goal_p: f64, rng: &mut Rng) -> Sample {
        let comps = self.components.as_ref().expect("loaded for coda");
        let (r0, mut s) = self.real_sample(goal_p, rng);
        let k = self.k;
        let common = |r: usize, set: u64| (r..r + k).all(|row| comps.is_component(row, set));
        for set in comps.sets(r0).into_iter().filter(|&set| common(r0, set)) {
            let donor = self.uniform_window(rng);
            if !common(donor, set) {
                continue;
            }
            for e in (0..comps.entities).filter(|e| set & (1 << e) != 0) {
                match comps.object_of[e] {
                    Some(o) => self.swap_in(&mut s, o, donor),
                    // The agent: its positions over the window (it has no goal part).
                    None => self.copy_window(&mut s, &self.layout.agent_state, donor),
                }
            }
        }
        s
    }

    /// A materialized counterfactual window (`caiac-shards`) with its base's goal, the
    /// swapped objects' goal parts their last counterfactual state.
    fn shard_sample(&self, goal_p: f64, rng: &mut Rng) -> Sample {
        let sh = self.shards.as_ref().expect("loaded for caiac-shards");
        let w = rng.below(sh.base_row.len() as u64) as usize;
        let (sd, ad, gd, k) = (self.sd, self.ad, self.gd, self.k);
        let base = sh.base_row[w] as usize;
        let g = self.goal_row(base, goal_p, rng);
        let mut goal = self.next_goal[g * gd..(g + 1) * gd].to_vec();
        for o in 0..self.layout.object_names.len() {
            if sh.swapped[w] & (1 << o) != 0 {
                for &i in &self.layout.object_goal[o] {
                    goal[i] = sh.next_goal[(w * k + k - 1) * gd + i];
                }
            }
        }
        Sample {
            state: sh.state[w * k * sd..(w + 1) * k * sd].to_vec(),
            action: sh.action[w * k * ad..(w + 1) * k * ad].to_vec(),
            goal,
        }
    }

    /// A batch: `cf` counterfactual samples of the variant, the rest real.
    fn batch(&self, cfg: &TrainPolicyConfig, cf_ratio: f64, device: Device, rng: &mut Rng) -> SkillBatch {
        let b = cfg.batch_size;
        let n_cf = if cfg.variant == Variant::None { 0 } else { (cf_ratio * b as f64).round() as usize };
        let (mut state, mut action, mut goal) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..b {
            let s = if i < n_cf {
                match cfg.variant {
                    Variant::CaiacShards => self.shard_sample(cfg.goal_p, rng),
                    Variant::RandomSwap => self.counterfactual_sample(cfg.swap_prob, cfg.goal_p, true, rng),
                    Variant::Coda => self.coda_sample(cfg.goal_p, rng),
                    _ => self.counterfactual_sample(cfg.swap_prob, cfg.goal_p, false, rng),
                }
            } else {
                self.real_sample(cfg.goal_p, rng).1
            };
            state.extend(s.state);
            action.extend(s.action);
            goal.extend(s.goal);
        }
        let (b, k) = (b as i64, self.k as i64);
        SkillBatch {
            states: Tensor::from_slice(&state).view([b, k, self.sd as i64]).to_device(device),
            actions: Tensor::from_slice(&action).view([b, k, self.ad as i64]).to_device(device),
            goals: Tensor::from_slice(&goal).view([b, self.gd as i64]).to_device(device),
        }
    }
}

/// Runs `caiac train-policy` on a kitchen spec.
pub(super) fn run(spec: &EnvSpec, cfg: &TrainPolicyConfig) -> Result<TrainPolicySummary, PolicyError> {
    crate::ensure!(cfg.skill_length >= 1, PolicyError::Config, "--skill-length must be at least 1");
    crate::ensure!(
        cfg.goal_p > 0.0 && cfg.goal_p <= 1.0,
        PolicyError::Config,
        "--goal-p is {}, expected a probability in (0, 1]",
        cfg.goal_p
    );
    crate::ensure!(
        (0.0..=1.0).contains(&cfg.swap_prob),
        PolicyError::Config,
        "--swap-prob is {}, expected [0, 1]",
        cfg.swap_prob
    );
    let inputs = super::tables_read(cfg.variant).into_iter().map(|t| cfg.dir.join(t)).collect::<Vec<PathBuf>>();
    let _lock = check_output(&cfg.out, OutputKind::Policy, &inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>())?;
    let started = std::time::Instant::now();
    let mut hashes = HashMap::new();
    let data = load(spec, cfg, &mut hashes)?;
    let cf_ratio = cfg.cf_ratio.unwrap_or(DEFAULT_CF_RATIO);
    crate::ensure!((0.0..=1.0).contains(&cf_ratio), PolicyError::Config, "--cf-ratio is {cf_ratio}, expected [0, 1]");
    // Normalizers over the demonstrations' states and goals.
    let demo_rows: Vec<usize> = data.demos.iter().flat_map(Clone::clone).collect();
    let pick =
        |v: &[f32], w: usize| demo_rows.iter().flat_map(|&r| v[r * w..(r + 1) * w].to_vec()).collect::<Vec<f32>>();
    let state_norm = Normalizer::fit(&pick(&data.state, data.sd), data.sd);
    let goal_norm = Normalizer::fit(&pick(&data.next_goal, data.gd), data.gd);
    tch::manual_seed(cfg.seed as i64);
    let settings = SkillSettings { skill_length: cfg.skill_length, ..Default::default() };
    let mut model =
        SkillModel::new(settings.clone(), state_norm.clone(), goal_norm.clone(), data.ad, cfg.device, true)?;
    let mut rng = Rng::seed_from_u64(cfg.seed ^ 0x5c1_11ed);
    let mut card = SkillCard {
        model: skill::MODEL.into(),
        env: spec.name.clone(),
        env_hash: spec.content_hash(),
        variant: cfg.variant,
        seed: cfg.seed,
        steps: cfg.steps,
        batch_size: cfg.batch_size,
        cf_ratio: if cfg.variant == Variant::None { 0.0 } else { cf_ratio },
        swap_prob: cfg.swap_prob,
        goal_p: cfg.goal_p,
        skill: settings,
        state_dims: data.layout.state_dims.clone(),
        goal_dims: data.layout.goal_dims.clone(),
        state_norm,
        goal_norm,
        data: hashes,
        demonstrations: data.demos.len(),
        windows: data.demos.iter().map(|d| d.len() + 1 - data.k).sum(),
        curve: Vec::new(),
        seconds: 0.0,
        steps_per_second: 0.0,
        weights_sha256: String::new(),
    };
    let staging = Staging::dir(&cfg.out)?;
    let tmp = staging.as_path().to_path_buf();
    let bar =
        if cfg.progress { indicatif::ProgressBar::new(cfg.steps as u64) } else { indicatif::ProgressBar::hidden() };
    let loop_start = std::time::Instant::now();
    let (mut mse, mut kl, mut logged) = (0.0, 0.0, 0usize);
    for step in 1..=cfg.steps {
        let batch = data.batch(cfg, cf_ratio, cfg.device, &mut rng);
        let l = model.train_step(&batch);
        (mse, kl, logged) = (mse + l.mse, kl + l.kl, logged + 1);
        if step % cfg.log_every.max(1) == 0 || step == cfg.steps {
            card.curve.push(SkillCurvePoint { step, mse: mse / logged as f64, kl: kl / logged as f64 });
            (mse, kl, logged) = (0.0, 0.0, 0);
        }
        if cfg.snapshot_every > 0 && step % cfg.snapshot_every == 0 && step < cfg.steps {
            let dir = tmp.join(crate::engines::td3::snapshot_path(step));
            std::fs::create_dir_all(&dir).map_err(super::io_err(&dir))?;
            let seconds = loop_start.elapsed().as_secs_f64();
            let snap = SkillCard { steps: step, seconds, steps_per_second: step as f64 / seconds, ..card.clone() };
            write_skill(&dir, &model, snap)?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let loop_seconds = loop_start.elapsed().as_secs_f64();
    card.seconds = started.elapsed().as_secs_f64();
    card.steps_per_second = cfg.steps as f64 / loop_seconds.max(1e-9);
    let last = card.curve.last().cloned();
    let summary_card = card.clone();
    write_skill(&tmp, &model, card)?;
    if let Some(parent) = cfg.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(super::io_err(parent))?;
    }
    move_into_place(&tmp, &cfg.out, OutputKind::Policy)?;
    staging.keep();
    Ok(TrainPolicySummary {
        out: cfg.out.clone(),
        variant: cfg.variant,
        steps: cfg.steps,
        seconds: summary_card.seconds,
        steps_per_second: summary_card.steps_per_second,
        final_critic_loss: last.as_ref().map_or(0.0, |p| p.mse),
        final_actor_loss: last.map_or(0.0, |p| p.kl),
    })
}

/// The kitchen's share of counterfactual samples per batch (the reference: 1:1).
pub const DEFAULT_CF_RATIO: f64 = 0.5;

fn write_skill(dir: &Path, model: &SkillModel, mut card: SkillCard) -> Result<(), PolicyError> {
    let weights = dir.join(crate::engines::td3::WEIGHTS);
    model.vs.save(&weights)?;
    card.weights_sha256 = crate::data::table::sha256_file(&weights)?;
    let path = dir.join(crate::engines::td3::CARD);
    std::fs::write(&path, serde_json::to_string_pretty(&card).expect("card serializes") + "\n")
        .map_err(super::io_err(&path))
}

/// Samples per second of the kitchen batch sampler and gradient steps per second of the skill
/// model at `cfg.batch_size` (`caiac bench policy --env kitchen-minari`), on the job
/// directory's tables.
pub fn time_steps(spec: &EnvSpec, cfg: &TrainPolicyConfig, steps: usize) -> Result<(f64, f64), PolicyError> {
    let data = load(spec, cfg, &mut HashMap::new())?;
    let cf_ratio = cfg.cf_ratio.unwrap_or(DEFAULT_CF_RATIO);
    let mut rng = Rng::seed_from_u64(cfg.seed);
    let t = std::time::Instant::now();
    let batches: Vec<SkillBatch> = (0..steps).map(|_| data.batch(cfg, cf_ratio, cfg.device, &mut rng)).collect();
    let sampling = steps as f64 / t.elapsed().as_secs_f64();
    let norm = |w: usize| Normalizer { mean: vec![0.0; w], std: vec![1.0; w] };
    let settings = SkillSettings { skill_length: cfg.skill_length, ..Default::default() };
    let mut model = SkillModel::new(settings, norm(data.sd), norm(data.gd), data.ad, cfg.device, true)?;
    let t = std::time::Instant::now();
    for b in &batches {
        model.train_step(b);
    }
    Ok((sampling, steps as f64 / t.elapsed().as_secs_f64()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three demonstrations of 12 rows, K = 4, in kitchen-minari's layout; every state value
    /// encodes its row (`1000 row + dim`) and every goal value too (`1000 row + 500 + dim`).
    /// br_burner (object 0) is controlled in rows 0..6; the light (object 4) is never calm, so
    /// it has no donor.
    fn data() -> Data {
        let spec = EnvSpec::builtin("kitchen-minari").unwrap();
        let layout = SkillLayout::of(&spec);
        let (sd, gd, ad, k, rows) = (layout.state_dims.len(), layout.goal_dims.len(), 9, 4, 36);
        let n = layout.object_names.len();
        let demos: Vec<Range<usize>> = vec![0..12, 12..24, 24..36];
        let mut demo_of = vec![0; rows];
        for (d, r) in demos.iter().enumerate() {
            for row in r.clone() {
                demo_of[row] = d;
            }
        }
        let light = layout.object_names.iter().position(|x| x == "light").unwrap();
        let controlled: Vec<bool> = (0..rows * n).map(|i| i % n == 0 && i / n < 6).collect();
        let cai: Vec<f32> =
            (0..rows * n).map(|i| if i % n == light || (i % n == 0 && i / n < 6) { 1.0 } else { 0.0 }).collect();
        let donors = donor_windows(&demos, &cai, n, k, 0.5);
        Data {
            state: (0..rows * sd).map(|i| ((i / sd) * 1000 + i % sd) as f32).collect(),
            action: (0..rows * ad).map(|i| (i / ad) as f32).collect(),
            next_goal: (0..rows * gd).map(|i| ((i / gd) * 1000 + 500 + i % gd) as f32).collect(),
            layout,
            demos,
            demo_of,
            controlled,
            donors,
            shards: None,
            components: None,
            k,
            sd,
            gd,
            ad,
            od: 59,
        }
    }

    /// `data()` with a mask's components (entity `j` is spec entity `j`: the agent, then
    /// object `j - 1`): the light is joined to the action everywhere, the agent too except in
    /// demonstration 1, where it is a set of its own; the two rear burners (objects 0 and 1)
    /// form one set in rows 0..24 and are singletons after; every other object is a singleton.
    fn coda_data() -> Data {
        let spec = EnvSpec::builtin("kitchen-minari").unwrap();
        let mut d = data();
        let entities = spec.entities.len();
        let action = crate::data::influence::ComponentBits::for_spec(&spec).action;
        let light = 1 + d.layout.object_names.iter().position(|x| x == "light").unwrap();
        let mut masks = Vec::new();
        for row in 0..36 {
            let agent_free = (12..24).contains(&row);
            let with_action = if agent_free { 1 << light | action } else { 1 | 1 << light | action };
            for j in 0..entities {
                masks.push(match j {
                    0 if agent_free => 1,
                    j if j == light || j == 0 => with_action,
                    1 | 2 if row < 24 => 0b110,
                    j => 1 << j,
                });
            }
        }
        d.components = Some(Components::of_masks(&spec, masks));
        d
    }

    #[test]
    fn coda_swaps_whole_action_free_components_common_to_both_windows() {
        let d = coda_data();
        let n = d.layout.object_names.len();
        let light = d.layout.object_names.iter().position(|x| x == "light").unwrap();
        let mut rng = Rng::seed_from_u64(9);
        let (mut pairs, mut singles, mut agents) = (0, 0, 0);
        for _ in 0..400 {
            let s = d.coda_sample(0.3, &mut rng);
            let base = s.action[0] as usize;
            let src = |o: usize| row_of(s.state[d.layout.object_state[o][0]]);
            for j in 0..d.k {
                assert_eq!(s.action[j * d.ad] as usize, base + j, "actions stay the base window's");
            }
            assert_eq!(src(light), base, "the light is joined to the action: never swapped");
            for o in (0..n).filter(|&o| src(o) != base) {
                assert_eq!(row_of(s.goal[d.layout.object_goal[o][0]]), src(o) + d.k - 1, "object {o}'s goal part");
                for j in 0..d.k {
                    for &i in &d.layout.object_state[o] {
                        assert_eq!(row_of(s.state[j * d.sd + i]), src(o) + j, "object {o}: a whole window");
                    }
                }
            }
            // The burners' pair: one set, one donor, both windows inside rows 0..24.
            if base + d.k <= 24 && src(0) != base {
                assert_eq!(src(0), src(1), "a set's members come from one donor");
                assert!(src(0) + d.k <= 24, "the pair is a component over the donor window too");
                pairs += 1;
            }
            if base >= 24 && src(0) != base {
                assert!(src(0) >= 24, "a singleton burner only where it is one: {}", src(0));
                singles += 1;
            }
            let agent = row_of(s.state[d.layout.agent_state[0]]);
            if agent != base {
                assert!((12..24).contains(&base) && (12..24).contains(&agent), "agent set {base} <- {agent}");
                assert!(d.layout.agent_state.iter().all(|&i| row_of(s.state[i]) == agent));
                agents += 1;
            }
        }
        assert!(pairs > 20 && singles > 10 && agents > 10, "{pairs} {singles} {agents}");
    }

    /// The row a state value came from.
    fn row_of(v: f32) -> usize {
        (v / 1000.0).floor() as usize
    }

    #[test]
    fn donors_are_calm_windows_inside_one_demonstration() {
        let d = data();
        let light = d.layout.object_names.iter().position(|x| x == "light").unwrap();
        assert!(d.donors[light].is_empty());
        // br_burner: calm from row 6 on; windows may not cross demonstrations.
        let want: Vec<u32> = (6..=8).chain(12..=20).chain(24..=32).collect();
        assert_eq!(d.donors[0], want);
    }

    #[test]
    fn caiac_swaps_every_uncontrolled_object_from_another_demonstration_with_its_goal_part() {
        let d = data();
        let n = d.layout.object_names.len();
        let light = d.layout.object_names.iter().position(|x| x == "light").unwrap();
        let mut rng = Rng::seed_from_u64(4);
        let (mut swapped_burner, mut kept_burner) = (0, 0);
        for _ in 0..300 {
            let s = d.counterfactual_sample(1.0, 0.3, false, &mut rng);
            let base = s.action[0] as usize;
            // The agent's positions and the actions are the base window's.
            for j in 0..d.k {
                assert_eq!(row_of(s.state[j * d.sd]), base + j);
                assert_eq!(s.action[j * d.ad] as usize, base + j);
            }
            for o in 0..n {
                let dims = &d.layout.object_state[o];
                let src = row_of(s.state[dims[0]]);
                let goal_src = row_of(s.goal[d.layout.object_goal[o][0]]);
                // Whole windows: consecutive rows of one source, every dim of the object.
                for j in 0..d.k {
                    for &i in dims {
                        assert_eq!(row_of(s.state[j * d.sd + i]), src + j);
                    }
                }
                let controlled = (base..base + d.k).any(|r| d.controlled[r * n + o]);
                if o == light || controlled {
                    assert_eq!(src, base, "object {o} stays");
                    kept_burner += (o == 0) as usize;
                } else {
                    assert_ne!(
                        d.demo_of[src], d.demo_of[base],
                        "object {o}: a donor of another demonstration: base {base} src {src} goal {goal_src}"
                    );
                    assert!(d.donors[o].contains(&(src as u32)));
                    assert_eq!(goal_src, src + d.k - 1, "object {o}: the goal part is the donor's last next state");
                    swapped_burner += (o == 0) as usize;
                }
            }
        }
        assert!(swapped_burner > 50 && kept_burner > 10, "{swapped_burner} {kept_burner}");
    }

    #[test]
    fn random_swap_swaps_as_many_objects_ignoring_influence() {
        let d = data();
        let n = d.layout.object_names.len();
        let light = d.layout.object_names.iter().position(|x| x == "light").unwrap();
        let count = |s: &Sample| {
            let base = s.action[0] as usize;
            (0..n).filter(|&o| row_of(s.state[d.layout.object_state[o][0]]) != base).count()
        };
        let (mut caiac, mut random, mut light_swapped) = (0, 0, 0);
        for seed in 0..200 {
            // The same draws up to the choice of objects: the same number of swaps (a random
            // donor may land in the base window itself, rarely).
            caiac += count(&d.counterfactual_sample(1.0, 0.3, false, &mut Rng::seed_from_u64(seed)));
            let s = d.counterfactual_sample(1.0, 0.3, true, &mut Rng::seed_from_u64(seed));
            random += count(&s);
            light_swapped += (row_of(s.state[d.layout.object_state[light][0]]) != s.action[0] as usize) as usize;
        }
        assert!((random as f64) > 0.9 * caiac as f64 && random <= caiac, "{random} {caiac}");
        assert!(light_swapped > 20, "the foil swaps the never-calm light too: {light_swapped}");
    }

    #[test]
    fn goals_lie_past_the_window_inside_the_demonstration() {
        let d = data();
        let mut rng = Rng::seed_from_u64(1);
        let mut at_window_end = 0;
        for _ in 0..500 {
            let (r0, s) = d.real_sample(0.3, &mut rng);
            let g = row_of(s.goal[0]);
            assert!(g >= r0 + d.k - 1 && g < d.demos[d.demo_of[r0]].end && d.demo_of[g] == d.demo_of[r0]);
            at_window_end += (g == r0 + d.k - 1) as usize;
        }
        // P(G = 1) = 0.3 (more where the cap binds).
        assert!(at_window_end > 120, "{at_window_end}");
        let mean = (0..20_000).map(|_| geometric(0.05, &mut rng) as f64).sum::<f64>() / 20_000.0;
        assert!((mean - 20.0).abs() < 1.0, "Geometric(0.05) has mean 20: {mean}");
    }
}
