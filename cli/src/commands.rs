//! One function per command: load the env spec, run the stage, print what it did.

use crate::{Command, EnvArg, Failure, job};
use caiac_pipeline::data::cluster::{self as cluster_engine, SqlEngine};
use caiac_pipeline::data::sql;
use caiac_pipeline::engines::transformer::{self, TransformerSettings};
use caiac_pipeline::engines::world_model::Arch;
use caiac_pipeline::engines::{metrics, world_model};
use caiac_pipeline::stages::{augment, calibrate, collect, ingest, oracle, report, score, validate};
use caiac_pipeline::stages::{evaluate_policy, export, train_policy};
use caiac_schemas::EnvSpec;
use std::path::Path;

pub(crate) fn load_spec(env: &EnvArg) -> Result<EnvSpec, Failure> {
    spec_by_name(&env.env)
}

pub(crate) fn spec_by_name(name: &str) -> Result<EnvSpec, Failure> {
    EnvSpec::load(name).map_err(|e| Failure::bad_input(e.to_string()))
}

/// The built-in env spec a job directory's tables were written for (its name and content
/// hash, as the transitions table's manifest records them).
fn recorded_spec(dir: &std::path::Path) -> Result<EnvSpec, Failure> {
    let table = dir.join("transitions");
    let manifest = caiac_pipeline::data::table::Manifest::load(&table)?;
    let name = manifest.metadata.get(caiac_schemas::metadata::ENV_NAME).cloned().unwrap_or_default();
    let spec = EnvSpec::builtin(&name).ok().filter(|s| manifest.check_spec(s, &table).is_ok());
    spec.ok_or_else(|| {
        Failure::bad_input(format!(
            "{}: written for env spec `{name}`, which is not a built-in spec as this caiac has it; pass --env with the spec file the job used",
            table.display()
        ))
    })
}

pub(crate) fn execute(command: Command) -> Result<(), Failure> {
    match command {
        Command::Ingest { env, config } => ingest(&load_spec(&env)?, &config),
        Command::Collect { env, config } => collect(&load_spec(&env)?, &config),
        Command::Oracle { env, config } => oracle(&load_spec(&env)?, &config),
        Command::TrainModel { env, data, out, device, arch: Arch::Gaussian, config, .. } => {
            train_model(&load_spec(&env)?, &data, &out, device, &config)
        }
        Command::TrainModel { env, data, out, device, arch: Arch::Transformer, config, shape } => {
            train_transformer(&load_spec(&env)?, &data, &out, device, &TransformerSettings::resolve(&config, shape))
        }
        Command::Score { env, config } => score(&load_spec(&env)?, &config),
        Command::Calibrate { env, model, data, oracle, actions, seed, precision } => {
            calibrate(&load_spec(&env)?, &model, &data, &oracle, actions, seed, precision)
        }
        Command::Augment { env, config } => augment(&load_spec(&env)?, &config),
        Command::Validate { env, dir, config } => validate(&load_spec(&env)?, config.in_dir(&dir)),
        Command::TrainPolicy { env, config } => train_policy(&load_spec(&env)?, config),
        Command::EvaluatePolicy { env, config } => evaluate_policy(&load_spec(&env)?, &config),
        Command::Export { env, config } => export(env, &config),
        Command::Report { env, dir } => report(&load_spec(&env)?, &dir),
        Command::Run { job, force, device } => run_job(&job, &force, device),
        Command::EvaluateInfluence { env, influence, oracle } => {
            evaluate_influence(&load_spec(&env)?, &influence, &oracle)
        }
        Command::Sql { dir, out, query, cluster, cluster_partitions, cluster_timeout } => {
            sql_query(&dir, out, &query, SqlEngine::new(cluster, cluster_partitions).with_timeout(cluster_timeout))
        }
        Command::Cluster(c) => cluster(c),
        Command::Bench(b) => crate::bench::execute(b),
        Command::Spec { spec } => print_spec(&spec_by_name(&spec)?),
        Command::Doctor => doctor(),
    }
}

fn calibrate(
    spec: &EnvSpec,
    model: &Path,
    data: &Path,
    oracle: &Path,
    actions: usize,
    seed: u64,
    precision: caiac_pipeline::engines::scoring::Precision,
) -> Result<(), Failure> {
    let c = calibrate::calibrate(spec, model, data, oracle, actions, seed, precision, tch::Device::Cpu)?;
    println!(
        "threshold {:.6} for {:?} scores (true positive rate {:.3}, false positive rate {:.3} over {} object pairs; AUC of the smoothed CAI {}); spec default {}",
        c.threshold,
        c.precision,
        c.tpr,
        c.fpr,
        c.pairs,
        c.auc.map_or("n/a".into(), |a| format!("{a:.4}")),
        spec.influence.threshold
    );
    Ok(())
}

fn train_policy(spec: &EnvSpec, config: train_policy::TrainPolicyConfig) -> Result<(), Failure> {
    let s = train_policy::run(spec, &train_policy::TrainPolicyConfig { progress: true, ..config })?;
    println!(
        "policy ({}) written to {}: {} steps in {:.1} s ({:.0} steps/s); final {} {:.4}, {} {:.3}",
        s.variant,
        s.out.display(),
        s.steps,
        s.seconds,
        s.steps_per_second,
        if train_policy::is_kitchen(spec) { "action MSE" } else { "critic loss" },
        s.final_critic_loss,
        if train_policy::is_kitchen(spec) { "KL to the prior" } else { "actor loss" },
        s.final_actor_loss
    );
    Ok(())
}

fn evaluate_policy(spec: &EnvSpec, config: &evaluate_policy::EvaluatePolicyConfig) -> Result<(), Failure> {
    let scores = evaluate_policy::run(spec, config)?;
    println!(
        "evaluation ({} episodes each, init {:?}) written to {}:",
        config.episodes,
        config.init,
        config.out.display()
    );
    for s in scores {
        println!(
            "  {:<24} {:<12} seed {:<3} success {:.2}  final success {:.2}  mean return {:.1}",
            s.policy, s.variant, s.seed, s.success, s.final_success, s.mean_return
        );
    }
    Ok(())
}

/// Exports with the named env spec, or without a name with the built-in spec the job
/// directory's tables record.
fn export(env: Option<String>, config: &export::ExportConfig) -> Result<(), Failure> {
    let spec = match env {
        Some(name) => spec_by_name(&name)?,
        None => recorded_spec(&config.dir)?,
    };
    let s = export::run(&spec, config)?;
    println!(
        "exported {} real and {} counterfactual episodes ({} steps, {:.1} MB) as {} dataset `{}` into {}",
        s.real_episodes,
        s.counterfactual_episodes,
        s.total_steps,
        s.bytes as f64 / 1e6,
        match config.format {
            export::ExportFormat::Minari => "Minari (HDF5)",
            export::ExportFormat::MinariArrow => "Minari (Arrow)",
            export::ExportFormat::Lerobot => "LeRobot v3.0",
        },
        s.dataset_id,
        s.out.display()
    );
    Ok(())
}

fn report(spec: &EnvSpec, dir: &Path) -> Result<(), Failure> {
    report::run(spec, &report::ReportConfig::for_dir(dir))?;
    println!("report written to {}", dir.join("report").display());
    Ok(())
}

fn run_job(job: &Path, force: &[String], device: tch::Device) -> Result<(), Failure> {
    let started = std::time::Instant::now();
    let (loaded, runs) = job::run(job, force, device)?;
    job::print_summary(&loaded, &runs, started.elapsed().as_secs_f64());
    Ok(())
}

/// Runs the query and prints its result as a table, or writes it to `out`.
fn sql_query(dir: &Path, out: Option<std::path::PathBuf>, query: &str, engine: SqlEngine) -> Result<(), Failure> {
    // The output is checked before the query runs: a refused --out costs nothing.
    let _lock = out.as_deref().map(caiac_pipeline::data::output::check_query_output).transpose()?;
    let (schema, batches) = sql::query_with_schema(&engine, dir, query)?;
    match out {
        None => {
            let table =
                arrow::util::pretty::pretty_format_batches(&batches).map_err(|e| Failure::failed(e.to_string()))?;
            println!("{table}");
        }
        Some(path) => caiac_pipeline::data::output::write_query_result(&path, query, schema, &batches)?,
    }
    Ok(())
}

/// Prints the spec's dimensions and entities, and its source layout where it has one.
fn print_spec(spec: &EnvSpec) -> Result<(), Failure> {
    println!("{}: obs {} action {} (hash {})", spec.name, spec.obs_dim, spec.action_dim, spec.content_hash());
    for e in &spec.entities {
        println!(
            "  {:<10} obs {:<9} predicted {:?}{}{}",
            e.name,
            e.obs.to_string(),
            e.predicted_indices(),
            e.qpos.map(|s| format!(" qpos {s}")).unwrap_or_default(),
            if e.agent { " (agent)" } else { "" }
        );
    }
    if let Some(src) = &spec.source {
        print_source_layout(src);
    }
    Ok(())
}

fn print_source_layout(src: &caiac_schemas::SourceLayout) {
    let parts: Vec<String> = src
        .obs
        .iter()
        .map(|p| match p {
            caiac_schemas::SourcePart::Copy(s) => s.to_string(),
            caiac_schemas::SourcePart::Sum { from, plus } => format!("{from}+{plus}"),
        })
        .collect();
    println!("  source layout: {} dims, canonical = {}", src.obs_dim, parts.join(" "));
    for d in &src.derived {
        println!("    derived {} {} = {} - {}", d.name, d.dims, d.equals, d.minus);
    }
    for s in &src.dropped {
        println!("    dropped {s}");
    }
    if !src.goal_groups.is_empty() {
        let g: Vec<String> = src.goal_groups.iter().map(|g| format!("{} ({})", g.name, g.dim)).collect();
        println!("    goal groups: {}", g.join(", "));
    }
}

fn doctor() -> Result<(), Failure> {
    let r = caiac_pipeline::native::check().map_err(Failure::failed)?;
    println!("{}", serde_json::to_string_pretty(&r).map_err(|e| Failure::failed(e.to_string()))?);
    Ok(())
}

fn ingest(spec: &EnvSpec, config: &ingest::IngestConfig) -> Result<(), Failure> {
    let (_, s) = ingest::run(spec, config)?;
    println!(
        "ingested {} episodes, {} transitions ({} dropped) into {} ({} file{}, env spec `{}`)",
        s.episodes,
        s.rows,
        s.dropped_episodes,
        s.out.display(),
        s.files,
        if s.files == 1 { "" } else { "s" },
        s.env
    );
    Ok(())
}

fn collect(spec: &EnvSpec, config: &collect::CollectConfig) -> Result<(), Failure> {
    let s = match config.partition {
        Some(part) => {
            let (table, s) = collect::run_partition(spec, config, part)?;
            if table.is_none() {
                println!(
                    "collected partition {}/{}: {} transitions in {:.1} s ({:.0} env steps/s); the table is written when every partition has run",
                    part.0, part.1, s.transitions, s.seconds, s.env_steps_per_second
                );
                return Ok(());
            }
            s
        }
        None => collect::run(spec, config)?.1,
    };
    println!(
        "collected {} episodes, {} transitions into {} in {:.1} s ({:.0} env steps/s); expert {}/{} successful, random {}/{}",
        s.episodes,
        s.transitions,
        config.out.display(),
        s.seconds,
        s.env_steps_per_second,
        s.expert_successes,
        s.expert_episodes,
        s.random_successes,
        s.episodes - s.expert_episodes
    );
    for (task, random, expert) in &s.tasks_completed {
        println!(
            "  {task}: completed in {expert}/{} expert and {random}/{} random episodes",
            s.expert_episodes,
            s.episodes - s.expert_episodes
        );
    }
    Ok(())
}

fn oracle(spec: &EnvSpec, config: &oracle::OracleConfig) -> Result<(), Failure> {
    let m = oracle::run(spec, config)?;
    let fractions: Vec<String> = m
        .stats
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("influenced_fraction.").map(|e| format!("{e} {:.2}", v.as_f64().unwrap_or(0.0)))
        })
        .collect();
    println!("oracle: {} rows into {}; influenced fraction: {}", m.rows, config.out.display(), fractions.join(", "));
    Ok(())
}

fn train_model(
    spec: &EnvSpec,
    data: &Path,
    out: &Path,
    device: tch::Device,
    config: &world_model::TrainConfig,
) -> Result<(), Failure> {
    let settings = config.settings(spec);
    let t = world_model::train(spec, data, out, &settings, device, true)?;
    let per: Vec<String> = t.card.val_nll_per_entity.iter().map(|(n, v)| format!("{n} {v:.3}")).collect();
    println!(
        "trained {} steps in {:.1} s on {} rows; best validation NLL {:.3} at step {} ({}); model in {}",
        settings.steps,
        t.card.seconds,
        t.card.train_rows,
        t.card.val_nll,
        t.card.best_step,
        per.join(", "),
        out.display()
    );
    Ok(())
}

fn train_transformer(
    spec: &EnvSpec,
    data: &Path,
    out: &Path,
    device: tch::Device,
    settings: &TransformerSettings,
) -> Result<(), Failure> {
    let card = transformer::train(spec, data, out, settings, device, true)?;
    println!(
        "trained the transformer ({} layers, {} heads, width {}) {} steps in {:.1} s on {} rows; final loss {:.4}, validation MSE {:.4} (standardized); model in {}",
        card.shape.layers,
        card.shape.heads,
        card.shape.width,
        card.fit.steps,
        card.seconds,
        card.train_rows,
        card.final_loss,
        card.val_mse,
        out.display()
    );
    Ok(())
}

fn score(spec: &EnvSpec, config: &score::ScoreConfig) -> Result<(), Failure> {
    let (m, s) = score::run(spec, config)?;
    println!(
        "scored {} shards ({} already current), {} transitions in {:.1} s ({:.0} transitions/s); {}",
        s.shards_scored,
        s.shards_skipped,
        s.transitions,
        s.seconds,
        s.transitions_per_second,
        match m {
            Some(m) => format!("influence table complete: {} rows in {}", m.rows, config.out.display()),
            None => "table incomplete until every partition is scored".to_string(),
        }
    );
    Ok(())
}

fn augment(spec: &EnvSpec, config: &augment::AugmentConfig) -> Result<(), Failure> {
    let s = augment::run(spec, config)?;
    println!(
        "augment at theta {} ({:?}): {} base windows, {} swaps, {} counterfactual windows ({} rows) into {} (plan {:.1} s, materialize {:.1} s)",
        s.theta.value,
        s.theta.source,
        s.base_windows,
        s.swaps,
        s.counterfactual_windows,
        s.counterfactual_rows,
        config.out.display(),
        s.plan_seconds,
        s.materialize_seconds
    );
    for e in &s.entities {
        println!(
            "  {:<10} pool {:>8}  candidates {:>8}  without donor {}",
            e.entity, e.pool_size, e.candidates, e.without_donor
        );
    }
    if let Some(r) = &s.materialize.replay {
        println!(
            "  exact replay of {} windows in {:.1} s: {:.2}% above 1 mm, {:.2}% above 1 cm{}",
            r.windows,
            r.seconds,
            100.0 * r.above_1mm,
            100.0 * r.above_1cm,
            match r.max_replay_error {
                Some(m) => format!("; {} windows above {m} m dropped", r.dropped_windows),
                None => String::new(),
            }
        );
    }
    Ok(())
}

fn validate(spec: &EnvSpec, config: validate::ValidateConfig) -> Result<(), Failure> {
    let s = validate::run(spec, &config)?;
    if !s.complete {
        let (i, n) = config.partition.unwrap_or((0, 1));
        println!(
            "validated partition {i}/{n} in {:.1} s; the table is written when every partition has run",
            s.seconds
        );
        return Ok(());
    }
    println!("validated windows of length {} in {:.1} s; log-likelihood of the final state:", s.window, s.seconds);
    for m in &s.methods {
        println!(
            "  {:<12} median {:>10.1}  5% {:>10.1}  95% {:>10.1}  above real 5%: {:.2} ({} windows); replay error > 1 mm {:.3}, > 1 cm {:.3}",
            m.method, m.median, m.q05, m.q95, m.above_real_q05, m.windows, m.replay_above_1mm, m.replay_above_1cm
        );
    }
    Ok(())
}

fn evaluate_influence(spec: &EnvSpec, influence: &Path, oracle: &Path) -> Result<(), Failure> {
    let e = metrics::evaluate_influence(influence, oracle, &spec.agent().name)?;
    let fmt = |a: Option<f64>| a.map(|x| format!("{x:.4}")).unwrap_or_else(|| "n/a (one class)".into());
    let manifest = caiac_pipeline::data::table::Manifest::load(influence)?;
    let mask = manifest.metadata.get(caiac_pipeline::data::influence::SCORER).is_some_and(|s| s == "mask");
    let score = if mask { "the attention mask's M[action, j] (CoDA-action)" } else { "CAI" };
    println!(
        "ROC AUC of {score} vs the simulator oracle over {} object (state, entity) pairs: {}",
        e.pairs,
        fmt(e.auc_objects)
    );
    if mask {
        let action = caiac_pipeline::data::influence::ComponentBits::for_spec(spec).action;
        let c = metrics::evaluate_influence_score(
            influence,
            oracle,
            &spec.agent().name,
            metrics::InfluenceScore::ActionComponent(action),
        )?;
        println!("ROC AUC of CoDA's judgment (the object shares the action's component): {}", fmt(c.auc_objects));
    }
    println!(
        "ROC AUC vs the paper's ground truth (gripper within {} m of the object): {}",
        metrics::PROXIMITY,
        fmt(e.auc_proximity)
    );
    for (name, auc, n) in &e.per_entity {
        println!("  {name:<10} {} ({n} pairs)", fmt(*auc));
    }
    Ok(())
}

fn cluster(command: crate::ClusterCommand) -> Result<(), Failure> {
    match command {
        crate::ClusterCommand::Scheduler {
            bind,
            port,
            external_host,
            task_max_failures,
            executor_timeout,
            shuffle_cleanup_after,
        } => {
            cluster_engine::run_scheduler(&cluster_engine::SchedulerOptions {
                bind_host: bind,
                port,
                external_host,
                task_max_failures,
                executor_timeout_seconds: executor_timeout,
                shuffle_cleanup_seconds: shuffle_cleanup_after,
            }, &caiac_pipeline::stages::cluster_extensions())
        }
        crate::ClusterCommand::Executor {
            scheduler,
            bind,
            external_host,
            port,
            grpc_port,
            vcores,
            work_dir,
            heartbeat,
        } => {
            let (host, sport) =
                cluster_engine::host_port(&scheduler).map_err(|m| Failure::bad_input(format!("--scheduler {m}")))?;
            // An unreachable scheduler is the user's to fix (exit 2), named before Ballista starts.
            cluster_engine::reachable(&host, sport).map_err(|e| {
                Failure::bad_input(format!(
                    "--scheduler {scheduler}: cannot reach a scheduler there ({e}); start `caiac cluster scheduler` on that host first, or fix the address"
                ))
            })?;
            cluster_engine::run_executor(&cluster_engine::ExecutorOptions {
                scheduler_host: host,
                scheduler_port: sport,
                bind_host: bind,
                external_host,
                port,
                grpc_port,
                vcores,
                work_dir: work_dir.map(|d| d.to_string_lossy().into_owned()),
                heartbeat_seconds: heartbeat,
            }, &caiac_pipeline::stages::cluster_extensions())
        }
    }
    .map_err(Failure::failed)
}
