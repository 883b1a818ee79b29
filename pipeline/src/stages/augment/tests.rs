//! Property tests of the swap plan and the counterfactuals over random small datasets and
//! influence tables, checked against an independent reference of docs/METHOD.md section 4.
// A property test reads as one scenario; the length limit is for the program.
#![allow(clippy::too_many_lines)]

use super::*;
use crate::data::episodes::{Episode, episodes_to_batch, random_episode};
use crate::data::table::read_table;
use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float32Type, Float64Type, Int64Type, UInt32Type};
use caiac_schemas::TransitionsLayout;
use proptest::prelude::*;
use std::collections::{HashMap, HashSet};

/// One random dataset: episode lengths and, per (episode, t, object), `controlled`.
#[derive(Debug, Clone)]
struct Case {
    lengths: Vec<usize>,
    controlled_prob: f64,
    data_seed: u64,
    window: u32,
    stride: u32,
    copies: u32,
    swap_prob: f64,
    seed: u64,
}

impl Case {
    /// A fixed case of one-step windows, one copy, every uncontrollable entity swapped, seed 0.
    fn one_step(lengths: Vec<usize>, controlled_prob: f64, data_seed: u64) -> Case {
        Case { lengths, controlled_prob, data_seed, window: 1, stride: 1, copies: 1, swap_prob: 1.0, seed: 0 }
    }
}

fn case() -> impl Strategy<Value = Case> {
    (
        prop::collection::vec(2usize..14, 2..7),
        prop_oneof![Just(0.05), Just(0.3), Just(0.6)],
        any::<u64>(),
        1u32..4,
        1u32..4,
        1u32..3,
        prop_oneof![Just(1.0), Just(0.5)],
        any::<u64>(),
    )
        .prop_map(|(lengths, controlled_prob, data_seed, window, stride, copies, swap_prob, seed)| Case {
            lengths,
            controlled_prob,
            data_seed,
            window,
            stride,
            copies,
            swap_prob,
            seed,
        })
}

struct Data {
    _dir: tempfile::TempDir,
    root: PathBuf,
    /// Rows by (episode, t): obs, next_obs, qpos, qvel, next_qpos, next_qvel, action, desired.
    rows: HashMap<(u64, u32), Episode>,
    controlled: HashMap<(u64, u32, usize), bool>,
    lengths: HashMap<u64, u32>,
}

fn write_case(spec: &EnvSpec, c: &Case) -> Data {
    let mut rng = crate::rng::Rng::seed_from_u64(c.data_seed);
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let layout = TransitionsLayout::for_spec(spec, true);
    let schema = layout.schema_with_metadata(spec, "test");
    let mut rows = HashMap::new();
    let mut lengths = HashMap::new();
    let mut w = TableWriter::create(
        &root.join("transitions"),
        "transitions",
        schema.clone(),
        TableOptions { rows_per_file: 20, rows_per_group: 10 },
    )
    .unwrap();
    for (i, &len) in c.lengths.iter().enumerate() {
        let episode = 3 * i as u64 + 1; // ids need not be contiguous
        let ep = random_episode(&layout, episode, len, &mut rng);
        for t in 0..len {
            rows.insert((episode, t as u32), row_of(&ep, t, spec, &layout));
        }
        lengths.insert(episode, len as u32);
        w.write_episodes(&episodes_to_batch(&layout, &schema, &[ep]).unwrap()).unwrap();
    }
    let transitions = w.finish().unwrap();
    // Influence: every entity every step; the agent always controlled.
    let ischema = crate::data::influence::influence_schema(
        spec,
        "test",
        "model",
        &crate::data::influence::Theta {
            value: spec.influence.threshold,
            source: crate::data::influence::ThetaSource::Spec,
        },
        &transitions.content_hash(),
    );
    let names: Vec<String> = spec.entities.iter().map(|e| e.name.clone()).collect();
    let mut controlled = HashMap::new();
    let mut w = TableWriter::create(
        &root.join("influence"),
        "influence",
        ischema.clone(),
        TableOptions { rows_per_file: 60, rows_per_group: 30 },
    )
    .unwrap();
    let mut episodes: Vec<_> = lengths.iter().map(|(e, l)| (*e, *l)).collect();
    episodes.sort();
    for (episode, len) in episodes {
        let (mut keys, mut flags) = (vec![], vec![]);
        for t in 0..len {
            keys.push((episode, t));
            for (j, e) in spec.entities.iter().enumerate() {
                let c = e.agent || rng.next_f64() < c.controlled_prob;
                if !e.agent {
                    controlled.insert((episode, t, j - 1), c);
                }
                flags.push(c);
            }
        }
        let cai: Vec<f32> = flags.iter().map(|&c| if c { 1.0 } else { 0.0 }).collect();
        w.write_episodes(
            &crate::data::influence::influence_batch(&ischema, &names, &keys, cai.clone(), cai, flags).unwrap(),
        )
        .unwrap();
    }
    w.finish().unwrap();
    Data { _dir: dir, root, rows, controlled, lengths }
}

/// One row of an episode, as a one-row `Episode`.
fn row_of(ep: &Episode, t: usize, spec: &EnvSpec, layout: &TransitionsLayout) -> Episode {
    let sim = layout.sim.unwrap();
    let g = spec.goal_dim();
    let f = |v: &Vec<f32>, d: usize| v[t * d..(t + 1) * d].to_vec();
    let d = |v: &Vec<f64>, n: usize| v[t * n..(t + 1) * n].to_vec();
    Episode {
        episode: ep.episode,
        obs: f(&ep.obs, spec.obs_dim),
        action: f(&ep.action, spec.action_dim),
        next_obs: f(&ep.next_obs, spec.obs_dim),
        reward: vec![ep.reward[t]],
        desired_goal: f(&ep.desired_goal, g),
        qpos: d(&ep.qpos, sim.nq),
        qvel: d(&ep.qvel, sim.nv),
        next_qpos: d(&ep.next_qpos, sim.nq),
        next_qvel: d(&ep.next_qvel, sim.nv),
        ..Default::default()
    }
}

fn config(data: &Data, c: &Case, seed: u64, out: &str) -> AugmentConfig {
    AugmentConfig {
        data: data.root.join("transitions"),
        influence: data.root.join("influence"),
        out: data.root.join(out),
        method: Method::Caiac,
        window: c.window,
        stride: Some(c.stride),
        copies: c.copies,
        swap_prob: c.swap_prob,
        seed,
        max_redraws: 0,
        threshold: None,
        // Random states are no physical scene: the replay is tested on collected data
        // (tests/collisions.rs).
        replay: false,
        max_replay_error: None,
        memory_mib: 64,
        plan_block_candidates: if c.seed.is_multiple_of(2) { Some(40) } else { None },
        rows_per_file: 30,
        rows_per_group: 15,
        materialize: Materializer::Arrow,
        cluster: None,
        cluster_partitions: 2,
        cluster_timeout: 60,
        progress: false,
    }
}

/// A table's rows as one batch (files concatenated).
fn table_rows(dir: &Path) -> RecordBatch {
    let (_, batches) = read_table(dir).unwrap();
    arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap()
}

/// Reference `U_j(t:t+K)` straight from docs/METHOD.md section 4.
fn uncontrollable_window(d: &Data, episode: u64, t: u32, j: usize, k: u32) -> bool {
    let len = d.lengths[&episode];
    t + k <= len
        && (t..t + k)
            .all(|tau| tau + 1 < len && !d.controlled[&(episode, tau, j)] && !d.controlled[&(episode, tau + 1, j)])
}

fn fsl_f32(b: &RecordBatch, name: &str, r: usize) -> Vec<f32> {
    b.column_by_name(name).unwrap().as_fixed_size_list().value(r).as_primitive::<Float32Type>().values().to_vec()
}
fn fsl_f64(b: &RecordBatch, name: &str, r: usize) -> Vec<f64> {
    b.column_by_name(name).unwrap().as_fixed_size_list().value(r).as_primitive::<Float64Type>().values().to_vec()
}

fn check(spec: &EnvSpec, d: &Data, c: &Case) -> Result<(), TestCaseError> {
    let cfg = config(d, c, c.seed, "job");
    let summary = run(spec, &cfg).unwrap();
    let objects: Vec<&caiac_schemas::env::Entity> = spec.objects().collect();
    let agent = spec.agent();
    let (_, plan) = read_table(&cfg.out.join(SWAP_PLAN)).unwrap();
    let (cf_manifest, cfs) = read_table(&cfg.out.join(COUNTERFACTUALS)).unwrap();
    prop_assert_eq!(cf_manifest.rows, summary.counterfactual_rows);
    prop_assert_eq!(summary.counterfactual_rows, summary.counterfactual_windows * c.window as u64);

    // The plan against the reference: every entry qualifies, and (P = 1) every qualifying
    // (base window, copy, entity) with another qualifying window is planned.
    let mut planned = HashSet::new();
    let mut donors_seen = HashSet::new();
    for b in &plan {
        let ep = b.column(0).as_primitive::<UInt64Type>();
        let t = b.column(1).as_primitive::<UInt32Type>();
        let copy = b.column(2).as_primitive::<UInt32Type>();
        let ent = b.column(3).as_dictionary::<Int32Type>();
        let names = ent.values().as_string::<i32>();
        let dep = b.column(4).as_primitive::<UInt64Type>();
        let dt = b.column(5).as_primitive::<UInt32Type>();
        for r in 0..b.num_rows() {
            let name = names.value(ent.keys().value(r) as usize);
            prop_assert_ne!(name, agent.name.as_str(), "the agent is never swapped");
            let j = objects.iter().position(|o| o.name == name).unwrap();
            prop_assert_eq!(t.value(r) % c.stride, 0, "base windows start every stride steps");
            prop_assert!(
                uncontrollable_window(d, ep.value(r), t.value(r), j, c.window),
                "entity {} is uncontrollable over the base window",
                name
            );
            prop_assert!(
                uncontrollable_window(d, dep.value(r), dt.value(r), j, c.window),
                "entity {} is uncontrollable over the donor window",
                name
            );
            prop_assert!((dep.value(r), dt.value(r)) != (ep.value(r), t.value(r)), "the donor is another window");
            planned.insert((ep.value(r), t.value(r), copy.value(r), j));
            donors_seen.insert((dep.value(r), dt.value(r), j));
        }
    }
    // The summary's counts against the reference: pool sizes always; with P = 1 also the
    // candidates (every qualifying base window, copy and entity) and those without a donor.
    let base_windows: u64 = d
        .lengths
        .values()
        .map(|&len| (0..len).step_by(c.stride as usize).filter(|&t| t + c.window <= len).count() as u64)
        .sum();
    prop_assert_eq!(summary.base_windows, base_windows);
    for (j, counts) in summary.entities.iter().enumerate() {
        let pool: u64 = d
            .lengths
            .iter()
            .map(|(&e, &l)| (0..l).filter(|&t| uncontrollable_window(d, e, t, j, c.window)).count() as u64)
            .sum();
        prop_assert_eq!(counts.pool_size, pool, "pool size of {}", &counts.entity);
        if c.swap_prob >= 1.0 {
            let own: u64 = d
                .lengths
                .iter()
                .map(|(&e, &l)| {
                    (0..l).step_by(c.stride as usize).filter(|&t| uncontrollable_window(d, e, t, j, c.window)).count()
                        as u64
                })
                .sum();
            prop_assert_eq!(counts.candidates, own * c.copies as u64, "candidates of {}", &counts.entity);
            prop_assert_eq!(
                counts.without_donor,
                if pool == 1 { own * c.copies as u64 } else { 0 },
                "without donor of {}",
                &counts.entity
            );
        }
    }
    if c.swap_prob >= 1.0 {
        for (&e, &len) in &d.lengths {
            for t in (0..len).step_by(c.stride as usize) {
                for j in 0..objects.len() {
                    let pool: usize = d
                        .lengths
                        .iter()
                        .map(|(&e2, &l2)| (0..l2).filter(|&t2| uncontrollable_window(d, e2, t2, j, c.window)).count())
                        .sum();
                    let qualifies = uncontrollable_window(d, e, t, j, c.window) && pool > 1;
                    for copy in 0..c.copies {
                        prop_assert_eq!(
                            planned.contains(&(e, t, copy, j)),
                            qualifies,
                            "episode {} t {} copy {} entity {}",
                            e,
                            t,
                            copy,
                            j
                        );
                    }
                }
            }
        }
    }

    // Every counterfactual row against the base and donor rows.
    for b in &cfs {
        let ep = b.column_by_name("episode").unwrap().as_primitive::<UInt64Type>();
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        let step = b.column_by_name("step").unwrap().as_primitive::<UInt32Type>();
        let swapped = b.column_by_name("swapped_entities").unwrap().as_list::<i32>();
        let dep = b.column_by_name("donor_episode").unwrap().as_list::<i32>();
        let dt = b.column_by_name("donor_t").unwrap().as_list::<i32>();
        for r in 0..b.num_rows() {
            let (e, tt, s) = (ep.value(r), t.value(r), step.value(r));
            prop_assert!(tt - s + c.window <= d.lengths[&e], "the window stays inside its episode");
            let base = &d.rows[&(e, tt)];
            prop_assert_eq!(fsl_f32(b, "action", r), base.action.clone(), "actions are the base's");
            prop_assert_eq!(fsl_f32(b, "desired_goal", r), base.desired_goal.clone());
            prop_assert_eq!(
                fsl_f64(b, "qpos", r)[..5].to_vec(),
                base.qpos[..5].to_vec(),
                "the agent's state is the base's"
            );
            let names = swapped.value(r);
            let names = names.as_string::<i32>();
            let deps = dep.value(r);
            let dts = dt.value(r);
            let (obs, next_obs) = (fsl_f32(b, "obs", r), fsl_f32(b, "next_obs", r));
            let (qpos, qvel) = (fsl_f64(b, "qpos", r), fsl_f64(b, "qvel", r));
            let (nqpos, nqvel) = (fsl_f64(b, "next_qpos", r), fsl_f64(b, "next_qvel", r));
            for ent in &spec.entities {
                let donor = (0..names.len()).find(|&i| names.value(i) == ent.name);
                let src = match donor {
                    Some(i) => {
                        let (de, dtt) =
                            (deps.as_primitive::<UInt64Type>().value(i), dts.as_primitive::<UInt32Type>().value(i));
                        prop_assert!(
                            donors_seen.contains(&(
                                de,
                                dtt - s,
                                objects.iter().position(|o| o.name == ent.name).unwrap()
                            )),
                            "donor recorded in the plan"
                        );
                        &d.rows[&(de, dtt)]
                    }
                    None => base,
                };
                let (o, qp, qv) = (ent.obs.range(), ent.qpos.unwrap().range(), ent.qvel.unwrap().range());
                prop_assert_eq!(&obs[o.clone()], &src.obs[o.clone()], "obs of {}", ent.name);
                prop_assert_eq!(&next_obs[o.clone()], &src.next_obs[o.clone()], "next_obs of {}", ent.name);
                prop_assert_eq!(&qpos[qp.clone()], &src.qpos[qp.clone()]);
                prop_assert_eq!(&nqpos[qp.clone()], &src.next_qpos[qp.clone()]);
                prop_assert_eq!(&qvel[qv.clone()], &src.qvel[qv.clone()]);
                prop_assert_eq!(&nqvel[qv.clone()], &src.next_qvel[qv.clone()]);
            }
            // Goals and rewards follow the env spec's functions on the counterfactual states.
            let achieved = spec.achieved_goal(&obs);
            let next_achieved = spec.achieved_goal(&next_obs);
            prop_assert_eq!(fsl_f32(b, "achieved_goal", r), achieved);
            prop_assert_eq!(fsl_f32(b, "next_achieved_goal", r), next_achieved.clone());
            let reward = b.column_by_name("reward").unwrap().as_primitive::<Float32Type>().value(r);
            prop_assert_eq!(Some(reward), spec.reward(&next_achieved, &base.desired_goal));
        }
    }

    // Same seed: identical tables; another seed: other donors (when there is a choice).
    let again = config(d, c, c.seed, "again");
    run(spec, &again).unwrap();
    for t in [SWAP_PLAN, COUNTERFACTUALS] {
        prop_assert_eq!(
            Manifest::load(&cfg.out.join(t)).unwrap().content_hash(),
            Manifest::load(&again.out.join(t)).unwrap().content_hash()
        );
    }
    // The blocked plan (one query per block of base files, against a spilled pool) gives the
    // same plan rows and counts as the single query.
    let mut blocked = config(d, c, c.seed, "blocked");
    blocked.plan_block_candidates = if cfg.plan_block_candidates.is_none() { Some(40) } else { None };
    let blocked_summary = run(spec, &blocked).unwrap();
    let plan_rows = |dir: &Path| {
        let (_, batches) = read_table(&dir.join(SWAP_PLAN)).unwrap();
        let mut rows = Vec::new();
        for b in &batches {
            let ent = b.column(3).as_dictionary::<Int32Type>();
            let names = ent.values().as_string::<i32>();
            for r in 0..b.num_rows() {
                rows.push((
                    b.column(0).as_primitive::<UInt64Type>().value(r),
                    b.column(1).as_primitive::<UInt32Type>().value(r),
                    b.column(2).as_primitive::<UInt32Type>().value(r),
                    names.value(ent.keys().value(r) as usize).to_string(),
                    b.column(4).as_primitive::<UInt64Type>().value(r),
                    b.column(5).as_primitive::<UInt32Type>().value(r),
                ));
            }
        }
        rows
    };
    prop_assert_eq!(plan_rows(&cfg.out), plan_rows(&blocked.out), "blocked and single-query plans agree");
    // The SQL materialization gives the Arrow path's rows, goals and rewards included (on
    // half the cases, to keep the test's time down).
    if c.data_seed.is_multiple_of(2) {
        check_sql_materialization(spec, d, c, &cfg.out, &summary)?;
    }
    check_task_materialization(spec, d, c, &cfg)?;
    prop_assert_eq!(
        serde_json::to_value(&summary.entities).unwrap(),
        serde_json::to_value(&blocked_summary.entities).unwrap()
    );
    prop_assert_eq!(summary.base_windows, blocked_summary.base_windows);
    prop_assert!(!blocked.out.join(".augment.partial").exists(), "the staging directory (pool, spill) is removed");
    if summary.swaps >= 20 && summary.entities.iter().all(|e| e.pool_size >= 5) {
        let other = config(d, c, c.seed ^ 0x5eed, "other");
        run(spec, &other).unwrap();
        let donors = |dir: &Path| {
            let (_, b) = read_table(&dir.join(SWAP_PLAN)).unwrap();
            b.iter().flat_map(|b| b.column(4).as_primitive::<UInt64Type>().values().to_vec()).collect::<Vec<_>>()
        };
        prop_assert_ne!(donors(&cfg.out), donors(&other.out), "a different seed draws different donors");
    }
    Ok(())
}

/// The SQL materialization of the case's plan equals the Arrow path's table in `arrow_out`.
fn check_sql_materialization(
    spec: &EnvSpec,
    d: &Data,
    c: &Case,
    arrow_out: &Path,
    summary: &AugmentSummary,
) -> Result<(), TestCaseError> {
    let sql = AugmentConfig { materialize: Materializer::Sql, ..config(d, c, c.seed, "sql") };
    let sql_summary = run(spec, &sql).unwrap();
    prop_assert_eq!(sql_summary.counterfactual_rows, summary.counterfactual_rows);
    prop_assert_eq!(sql_summary.materialize.swapped_entity_windows, summary.materialize.swapped_entity_windows);
    if summary.counterfactual_rows > 0 {
        let (arrow_rows, sql_rows) =
            (table_rows(&arrow_out.join(COUNTERFACTUALS)), table_rows(&sql.out.join(COUNTERFACTUALS)));
        prop_assert_eq!(arrow_rows.schema(), sql_rows.schema());
        for (i, f) in arrow_rows.schema().fields().iter().enumerate() {
            prop_assert_eq!(arrow_rows.column(i), sql_rows.column(i), "column {}", f.name());
        }
    }
    Ok(())
}

/// Every file of the table at `dir` (names and bytes, manifest included).
fn table_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap())
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    files.sort();
    files
}

/// The Arrow materialization as gather and splice tasks (run by DataFusion in this process,
/// over 1 to 3 tasks) writes the files of the in-process Arrow path byte for byte.
fn check_task_materialization(spec: &EnvSpec, d: &Data, c: &Case, cfg: &AugmentConfig) -> Result<(), TestCaseError> {
    let manifest = Manifest::load(&cfg.data).unwrap();
    let arrow_table = cfg.out.join(COUNTERFACTUALS);
    let arrow_manifest = Manifest::load(&arrow_table).unwrap();
    // The table's schema, metadata included, as the Arrow path wrote it.
    let schema = crate::data::table::file_schema(&arrow_table.join(&arrow_manifest.files[0].path)).unwrap();
    let out = d.root.join(format!("tasks-{}", c.seed));
    let job = materialize::MaterializeJob {
        spec,
        data: &cfg.data,
        plan_dir: &cfg.out.join(SWAP_PLAN),
        window: c.window,
        out: &out,
        schema,
        options: cfg.table(),
    };
    let engine = crate::data::cluster::SqlEngine::new(None, 1 + (c.seed % 3) as usize);
    let stats = materialize_tasks::materialize_tasks(&job, &engine, manifest.files.len(), 64 << 20).unwrap();
    prop_assert_eq!(stats.rows, arrow_manifest.rows);
    prop_assert_eq!(
        table_files(&out),
        table_files(&arrow_table),
        "the task materialization's files are the Arrow path's"
    );
    prop_assert!(
        out.parent().unwrap().read_dir().unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().starts_with('.')),
        "no staging left beside {}",
        out.display()
    );
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 8, ..ProptestConfig::default() })]
    #[test]
    fn counterfactuals_follow_the_swap_plan_and_method(c in case()) {
        let spec = EnvSpec::builtin("push2").unwrap();
        let d = write_case(&spec, &c);
        check(&spec, &d, &c)?;
    }
}

#[test]
fn a_lone_qualifying_window_has_no_donor_and_is_counted() {
    // One episode; cube0 uncontrollable only at steps 0-1, cube1 never.
    let spec = EnvSpec::builtin("push2").unwrap();
    let c = Case::one_step(vec![6], 1.0, 1);
    let d = write_case(&spec, &c);
    // Rewrite the influence table: everything controlled except cube0 at t = 0, 1.
    let ischema = crate::data::influence::influence_schema(
        &spec,
        "test",
        "model",
        &crate::data::influence::Theta {
            value: spec.influence.threshold,
            source: crate::data::influence::ThetaSource::Spec,
        },
        &Manifest::load(&d.root.join("transitions")).unwrap().content_hash(),
    );
    let names: Vec<String> = ["agent", "cube0", "cube1"].map(String::from).to_vec();
    let keys: Vec<(u64, u32)> = (0..6u32).map(|t| (1, t)).collect();
    let flags: Vec<bool> = (0..18).map(|r| !(r % 3 == 1 && r / 3 <= 1)).collect();
    let cai: Vec<f32> = flags.iter().map(|&c| c as u8 as f32).collect();
    let batch = crate::data::influence::influence_batch(&ischema, &names, &keys, cai.clone(), cai, flags).unwrap();
    let mut w =
        TableWriter::create(&d.root.join("influence"), "influence", ischema.clone(), TableOptions::default()).unwrap();
    w.write_episodes(&batch).unwrap();
    w.finish().unwrap();
    let s = run(&spec, &config(&d, &c, 0, "job")).unwrap();
    // U_cube0(0) holds (steps 0 and 1 uncontrolled); U_cube0(1) does not (step 2 controlled).
    assert_eq!(s.entities[0].pool_size, 1);
    assert_eq!(s.entities[0].candidates, 1);
    assert_eq!(s.entities[0].without_donor, 1);
    assert_eq!(s.entities[1].pool_size, 0);
    assert_eq!((s.swaps, s.counterfactual_windows), (0, 0));
    assert!(Manifest::exists(&d.root.join("job/counterfactuals")));
    // The empty table still has a schema for SQL.
    let b = crate::data::sql::query(
        &d.root.join("job"),
        "SELECT count(*) AS n, count(DISTINCT swapped_entities) AS s FROM counterfactuals",
    )
    .unwrap();
    assert_eq!(cast(b[0].column(0), &DataType::Int64).unwrap().as_primitive::<Int64Type>().value(0), 0);
}

#[test]
fn sql_hash_matches_its_rust_mirror() {
    let sql = plan::sql_mix(
        "SELECT * FROM (VALUES (5, 7, 1, 0), (4294967296, 0, 2, 1)) AS v(episode, t, copy, entity_id)",
        "h",
        42,
        2,
        &["episode", "t", "copy", "entity_id"],
    );
    let batches = crate::data::sql::block_on(async move {
        datafusion::prelude::SessionContext::new()
            .sql(&format!("SELECT h FROM ({sql})"))
            .await
            .unwrap()
            .collect()
            .await
            .unwrap()
    })
    .unwrap();
    let h = cast(batches[0].column(0), &DataType::Int64).unwrap();
    let h = h.as_primitive::<Int64Type>();
    assert_eq!(h.value(0), plan::mix(42, 2, &[5, 7, 1, 0]));
    assert_eq!(h.value(1), plan::mix(42, 2, &[4294967296, 0, 2, 1]));
}

#[test]
fn bad_parameters_name_the_flag() {
    let spec = EnvSpec::builtin("push2").unwrap();
    let c = Case::one_step(vec![4], 0.5, 1);
    let d = write_case(&spec, &c);
    for (edit, flag) in [
        (Box::new(|c: &mut AugmentConfig| c.window = 0) as Box<dyn Fn(&mut AugmentConfig)>, "--window"),
        (Box::new(|c: &mut AugmentConfig| c.swap_prob = 1.5), "--swap-prob"),
        (Box::new(|c: &mut AugmentConfig| c.copies = 0), "--copies"),
        (Box::new(|c: &mut AugmentConfig| c.cluster = Some("sched:50050".into())), "--cluster"),
        (Box::new(|c: &mut AugmentConfig| c.cluster_partitions = 0), "--cluster-partitions"),
        (Box::new(|c: &mut AugmentConfig| (c.materialize, c.replay) = (Materializer::Sql, true)), "--materialize sql"),
    ] {
        let mut cfg = config(&d, &c, 0, "job");
        edit(&mut cfg);
        let msg = run(&spec, &cfg).unwrap_err().to_string();
        assert!(msg.contains(flag), "{msg}");
        assert!(!d.root.join("job").exists(), "nothing written on bad input");
    }
    let mut cfg = config(&d, &c, 0, "job");
    cfg.influence = d.root.join("transitions");
    let msg = run(&spec, &cfg).unwrap_err().to_string();
    assert!(msg.contains("expected") && msg.contains("transitions"), "{msg}");
}

/// Rewrites `d`'s influence table as a mask-scored one with random components: per step a
/// partition of the tokens (agent, cube0, cube1, action), kept from the previous step with
/// probability `keep`. Returns the components by (episode, t): per token, its bitmask.
fn write_components(spec: &EnvSpec, d: &Data, keep: f64, seed: u64) -> HashMap<(u64, u32), Vec<u64>> {
    let mut rng = crate::rng::Rng::seed_from_u64(seed);
    let dir = d.root.join("influence");
    let data_hash = Manifest::load(&d.root.join("transitions")).unwrap().content_hash();
    std::fs::remove_dir_all(&dir).unwrap();
    let theta = Theta { value: 0.2, source: ThetaSource::Reference };
    let base = crate::data::influence::influence_schema(spec, "test", "model", &theta, &data_hash);
    let schema = crate::data::influence::mask_influence_schema(&base, 0.15);
    let names: Vec<String> = spec.entities.iter().map(|e| e.name.clone()).collect();
    let tokens = spec.entities.len() + 1;
    let mut w =
        TableWriter::create(&dir, "influence", schema.clone(), TableOptions { rows_per_file: 60, rows_per_group: 30 })
            .unwrap();
    let mut all = HashMap::new();
    let mut episodes: Vec<_> = d.lengths.iter().map(|(e, l)| (*e, *l)).collect();
    episodes.sort();
    for (episode, len) in episodes {
        let mut labels: Vec<u64> = vec![];
        let (mut keys, mut comps) = (vec![], vec![]);
        for t in 0..len {
            if labels.is_empty() || rng.next_f64() >= keep {
                labels = (0..tokens).map(|_| rng.below(3)).collect();
            }
            let mask: Vec<u64> = (0..tokens)
                .map(|i| (0..tokens).filter(|&k| labels[k] == labels[i]).fold(0, |m, k| m | (1 << k)))
                .collect();
            keys.push((episode, t));
            comps.extend_from_slice(&mask[..tokens - 1]);
            all.insert((episode, t), mask);
        }
        let n = keys.len() * names.len();
        let batch = crate::data::influence::mask_influence_batch(
            &schema,
            &names,
            &keys,
            vec![0.0; n],
            vec![0.0; n],
            vec![false; n],
            comps,
        )
        .unwrap();
        w.write_episodes(&batch).unwrap();
    }
    w.finish().unwrap();
    all
}

/// Reference of CoDA's availability (docs/METHOD.md section 12): set `s` is a component free of
/// the action and the agent at every step `t..=t+K` of the episode.
fn component_window(
    comps: &HashMap<(u64, u32), Vec<u64>>,
    lengths: &HashMap<u64, u32>,
    (episode, t): (u64, u32),
    s: u64,
    k: u32,
) -> bool {
    let excluded = 0b1001; // agent (token 0) and action (token 3)
    s & excluded == 0 && t + k < lengths[&episode] && (t..=t + k).all(|tau| comps[&(episode, tau)].contains(&s))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 8, ..ProptestConfig::default() })]
    #[test]
    fn coda_swaps_whole_action_free_components_from_one_donor(c in case(), keep in prop_oneof![Just(0.5), Just(0.9)]) {
        let spec = EnvSpec::builtin("push2").unwrap();
        let d = write_case(&spec, &c);
        let comps = write_components(&spec, &d, keep, c.data_seed ^ 5);
        let cfg = AugmentConfig { method: Method::Coda, ..config(&d, &c, c.seed, "coda") };
        let summary = run(&spec, &cfg).unwrap();
        let plan = table_rows(&cfg.out.join(SWAP_PLAN));
        let plan_manifest = Manifest::load(&cfg.out.join(SWAP_PLAN)).unwrap();
        prop_assert_eq!(plan_manifest.metadata.get(METHOD).map(String::as_str), Some("coda"));
        let objects: Vec<String> = spec.objects().map(|e| e.name.clone()).collect();
        // Group the plan by (base window, copy): the swapped entities' bits and each token's donor.
        let mut swapped: HashMap<(u64, u32, u32), (u64, HashMap<usize, (u64, u32)>)> = HashMap::new();
        let ep = plan.column(0).as_primitive::<UInt64Type>();
        let t = plan.column(1).as_primitive::<UInt32Type>();
        let copy = plan.column(2).as_primitive::<UInt32Type>();
        let ent = plan.column(3).as_dictionary::<Int32Type>();
        let names = ent.values().as_string::<i32>();
        let (dep, dt) = (plan.column(4).as_primitive::<UInt64Type>(), plan.column(5).as_primitive::<UInt32Type>());
        for r in 0..plan.num_rows() {
            let name = names.value(ent.keys().value(r) as usize);
            let token = 1 + objects.iter().position(|o| o == name).unwrap();
            let e = swapped.entry((ep.value(r), t.value(r), copy.value(r))).or_default();
            e.0 |= 1 << token;
            prop_assert!(e.1.insert(token, (dep.value(r), dt.value(r))).is_none(), "one plan row per entity");
        }
        // Per set: the donor windows where it is available.
        let pool = |s: u64| -> Vec<(u64, u32)> {
            let mut v: Vec<(u64, u32)> = d
                .lengths
                .iter()
                .flat_map(|(&e, &l)| (0..l).map(move |t| (e, t)))
                .filter(|&w| component_window(&comps, &d.lengths, w, s, c.window))
                .collect();
            v.sort();
            v
        };
        for ((e, tt, _), (bits, donors)) in &swapped {
            prop_assert_eq!(tt % c.stride, 0);
            prop_assert!(tt + c.window <= d.lengths[e]);
            // The swapped entities are whole sets, each available over base and donor window.
            let sets: HashSet<u64> = comps[&(*e, *tt)].iter().copied().filter(|s| s & bits == *s && *s & bits != 0).collect();
            prop_assert_eq!(sets.iter().fold(0, |m, s| m | s), *bits, "only whole components are swapped");
            for &s in &sets {
                prop_assert!(component_window(&comps, &d.lengths, (*e, *tt), s, c.window));
                // All members of a set come from one donor window (two sets may draw the same
                // window: each set's draw is its own), where the set is available too.
                let members: HashSet<(u64, u32)> =
                    donors.iter().filter(|(token, _)| s & (1 << **token) != 0).map(|(_, dn)| *dn).collect();
                prop_assert_eq!(members.len(), 1, "one donor per set {:#b}", s);
                let dn = members.into_iter().next().unwrap();
                prop_assert!(dn != (*e, *tt), "the donor is another window");
                prop_assert!(component_window(&comps, &d.lengths, dn, s, c.window));
            }
        }
        // With P = 1, every available set with another available window is swapped.
        if c.swap_prob >= 1.0 {
            for (&e, &len) in &d.lengths {
                for tt in (0..len).step_by(c.stride as usize).filter(|&tt| tt + c.window <= len) {
                    let mut want = 0u64;
                    for &s in comps[&(e, tt)].iter().collect::<HashSet<_>>() {
                        if component_window(&comps, &d.lengths, (e, tt), s, c.window) && pool(s).len() > 1 {
                            want |= s;
                        }
                    }
                    for cp in 0..c.copies {
                        let got = swapped.get(&(e, tt, cp)).map_or(0, |x| x.0);
                        prop_assert_eq!(got, want, "episode {} t {} copy {}", e, tt, cp);
                    }
                }
            }
        }
        prop_assert_eq!(summary.counterfactual_windows, swapped.len() as u64);
        // A CAI table is refused for CoDA and a mask table for CAIAC, by name.
        let err = run(&spec, &AugmentConfig { method: Method::Caiac, ..config(&d, &c, c.seed, "x") }).unwrap_err();
        prop_assert!(err.to_string().contains("--method caiac"), "{}", err);
    }
}

/// A file with more candidates than a block is split into consecutive episode ranges that
/// cover it exactly, each under the block size when candidates are even over episodes; a
/// file within the block size, or of one episode, stays whole.
#[test]
fn plan_blocks_split_a_large_file_by_episodes() {
    let parts = split_file(100, 199, 1_000, 300);
    assert_eq!(parts.len(), 4);
    assert_eq!(parts[0].first_episode, 100);
    assert_eq!(parts.last().unwrap().last_episode, 199);
    for w in parts.windows(2) {
        assert_eq!(w[1].first_episode, w[0].last_episode + 1);
    }
    assert!(parts.iter().all(|p| p.candidates <= 300), "{:?}", parts.iter().map(|p| p.candidates).collect::<Vec<_>>());
    assert_eq!(parts.iter().map(|p| p.candidates).sum::<u64>(), 1_000);
    let whole = split_file(5, 9, 200, 300);
    assert_eq!((whole.len(), whole[0].first_episode, whole[0].last_episode, whole[0].candidates), (1, 5, 9, 200));
    let one_episode = split_file(7, 7, 1_000, 300);
    assert_eq!((one_episode.len(), one_episode[0].first_episode, one_episode[0].last_episode), (1, 7, 7));
}

/// The SQL materialization out of memory says so under its own name, with what to do (its
/// hash joins cannot spill: raise the limit or take the Arrow path), and writes nothing.
#[test]
fn sql_materialization_out_of_memory_names_itself_and_writes_nothing() {
    let spec = EnvSpec::builtin("push2").unwrap();
    let c = Case::one_step(vec![12, 9, 15], 0.2, 3);
    let d = write_case(&spec, &c);
    let cfg = config(&d, &c, 0, "job");
    let summary = run(&spec, &cfg).unwrap();
    assert!(summary.swaps > 0, "the case swaps something");
    let input =
        crate::data::table::file_schema(&cfg.data.join(&Manifest::load(&cfg.data).unwrap().files[0].path)).unwrap();
    let out = d.root.join("sql");
    let job = materialize::MaterializeJob {
        spec: &spec,
        data: &cfg.data,
        plan_dir: &cfg.out.join(SWAP_PLAN),
        window: c.window,
        out: &out,
        schema: materialize::counterfactual_schema(&input, HashMap::new(), None),
        options: cfg.table(),
    };
    let e = materialize_sql::materialize_sql(&job, &cfg.engine(), &input, 1).unwrap_err();
    assert!(matches!(e, AugmentError::MaterializeSql(_)), "{e:?}");
    let text = e.to_string();
    assert!(text.starts_with("SQL materialization query:"), "{text}");
    assert!(text.contains("--memory-mib") && text.contains("--materialize arrow"), "{text}");
    assert!(!out.join(COUNTERFACTUALS).exists(), "nothing written");
    assert!(out.read_dir().map_or(true, |mut d| d.next().is_none()), "no staging left in {}", out.display());
}

/// A spec with no object entity has nothing to swap: augment says so and writes nothing (its
/// plan's SQL had failed on an empty `VALUES` list).
#[test]
fn a_spec_without_objects_is_refused_by_name_writing_nothing() {
    let text = r#"
name = "agent-only"
obs_dim = 10
action_dim = 4
action_low = [-1.0, -1.0, -1.0, -1.0]
action_high = [1.0, 1.0, 1.0, 1.0]
episode_length = 100

[simulator]
scene = "fetch_cubes"
scene_version = 2
task = "push"
nq = 5
nv = 5

[[entities]]
name = "agent"
agent = true
obs = [0, 10]
predicted = [[0, 5]]
qpos = [0, 5]
qvel = [0, 5]

[influence]
threshold = 0.05
smoothing_width = 3

[model]
hidden = [16]
lr = 1e-4
batch_size = 50
"#;
    let spec = EnvSpec::from_toml(text, "test").unwrap();
    let c = Case::one_step(vec![8, 6], 0.0, 5);
    let d = write_case(&spec, &c);
    for materialize in [Materializer::Arrow, Materializer::Sql] {
        let cfg = AugmentConfig { materialize, ..config(&d, &c, 0, "out") };
        let e = run(&spec, &cfg).unwrap_err();
        assert!(matches!(e, AugmentError::Config(_)), "{e:?}");
        assert!(e.to_string().contains("`agent-only` has no object entity"), "{e}");
        assert!(!cfg.out.exists(), "nothing written");
    }
}
