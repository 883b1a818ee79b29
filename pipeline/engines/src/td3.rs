//! Goal-conditioned TD3 and TD3+BC (docs/METHOD.md section 9), read top to bottom:
//! normalizers, the networks, the critic target, the two losses and one update.
//!
//! - **Normalizer:** per dimension `(clip(x, -200, 200) - mean) / max(std, 0.01)`, clipped to
//!   `[-5, 5]`; mean and std come from the training data.
//! - **Networks:** actor `[obs_n, goal_n] -> 3 x 256 ReLU -> tanh * max_action`; twin critics
//!   `[obs_n, goal_n, action / max_action] -> 3 x 256 ReLU -> 1`; Xavier-uniform weights, zero
//!   biases; target copies of both.
//! - **Critic target** ([`critic_target`]): `y = clamp(r + gamma * min(Q1', Q2')(s', a'),
//!   -1/(1-gamma), 0)` with `a' = clamp(pi'(s') + clamp(N(0, 0.2), -0.5, 0.5))`; no terminal
//!   flag (the sparse reward is 0 / -1 and episodes end by time).
//! - **Critic loss:** `MSE(Q1, y) + MSE(Q2, y)`.
//! - **Actor loss** every `policy_delay` updates ([`actor_loss`]): TD3 `-mean Q1(s, pi(s))`;
//!   TD3+BC `-(alpha / mean|Q1|) * mean Q1(s, pi(s)) + MSE(pi(s), a)` (the scale detached).
//! - **Targets** soft-updated `theta' <- polyak * theta' + (1 - polyak) * theta` once every
//!   `target_every` gradient steps.

use crate::data::table::TableError;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// Observation clip before normalization and normalized-value clip (METHOD 9).
pub const OBS_CLIP: f64 = 200.0;
pub const NORM_CLIP: f64 = 5.0;
/// Floor on a normalizer's standard deviation.
pub const STD_FLOOR: f64 = 0.01;

/// TD3 hyperparameters; the defaults are the reference's (METHOD 9).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Td3Settings {
    pub hidden: Vec<usize>,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub gamma: f64,
    pub polyak: f64,
    pub target_every: usize,
    pub policy_noise: f64,
    pub noise_clip: f64,
    pub policy_delay: usize,
    /// TD3+BC's alpha; `None` is plain TD3.
    pub bc_alpha: Option<f64>,
    pub max_action: f64,
}

impl Default for Td3Settings {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256, 256],
            lr_actor: 1e-3,
            lr_critic: 1e-3,
            gamma: 0.97,
            polyak: 0.95,
            target_every: 20,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            bc_alpha: Some(2.5),
            max_action: 1.0,
        }
    }
}

/// Per-dimension normalizer (mean, std) from data.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    /// Statistics of `rows` (row-major, `dim` wide) after the observation clip.
    pub fn fit(rows: &[f32], dim: usize) -> Self {
        let n = (rows.len() / dim.max(1)).max(1) as f64;
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for row in rows.chunks_exact(dim) {
            for (k, &x) in row.iter().enumerate() {
                let x = (x as f64).clamp(-OBS_CLIP, OBS_CLIP);
                sum[k] += x;
                sq[k] += x * x;
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq.iter().zip(&mean).map(|(q, m)| ((q / n - m * m).max(0.0)).sqrt().max(STD_FLOOR) as f32).collect();
        Self { mean: mean.into_iter().map(|m| m as f32).collect(), std }
    }

    /// `clip((clip(x, -200, 200) - mean) / std, -5, 5)` on a `[batch, dim]` tensor.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        let device = x.device();
        let mean = Tensor::from_slice(&self.mean).to_device(device);
        let std = Tensor::from_slice(&self.std).to_device(device);
        ((x.clamp(-OBS_CLIP, OBS_CLIP) - mean) / std).clamp(-NORM_CLIP, NORM_CLIP)
    }
}

/// A ReLU MLP with Xavier-uniform weights and zero biases.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    pub fn new(p: &nn::Path, input: usize, hidden: &[usize], output: usize) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let bound = (6.0 / (w[0] + w[1]) as f64).sqrt();
                let cfg = nn::LinearConfig {
                    ws_init: nn::Init::Uniform { lo: -bound, up: bound },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                };
                nn::linear(p / format!("l{i}"), w[0] as i64, w[1] as i64, cfg)
            })
            .collect();
        Self { layers }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = h.apply(l);
            if i < last {
                h = h.relu();
            }
        }
        h
    }
}

/// The actor: `tanh(MLP([obs_n, goal_n])) * max_action`.
#[derive(Debug)]
pub struct Actor {
    pub vs: nn::VarStore,
    net: Mlp,
    max_action: f64,
}

impl Actor {
    pub fn new(input: usize, action_dim: usize, hidden: &[usize], max_action: f64, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let net = Mlp::new(&(vs.root() / "actor"), input, hidden, action_dim);
        Self { vs, net, max_action }
    }
    pub fn forward(&self, input: &Tensor) -> Tensor {
        self.net.forward(input).tanh() * self.max_action
    }
}

/// Twin critics `Q1, Q2([obs_n, goal_n, action / max_action])`.
#[derive(Debug)]
pub struct Critics {
    pub vs: nn::VarStore,
    q1: Mlp,
    q2: Mlp,
    max_action: f64,
}

impl Critics {
    pub fn new(input: usize, action_dim: usize, hidden: &[usize], max_action: f64, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let q1 = Mlp::new(&(vs.root() / "q1"), input + action_dim, hidden, 1);
        let q2 = Mlp::new(&(vs.root() / "q2"), input + action_dim, hidden, 1);
        Self { vs, q1, q2, max_action }
    }
    fn joined(&self, input: &Tensor, action: &Tensor) -> Tensor {
        Tensor::cat(&[input.shallow_clone(), action / self.max_action], 1)
    }
    pub fn q1(&self, input: &Tensor, action: &Tensor) -> Tensor {
        self.q1.forward(&self.joined(input, action))
    }
    pub fn both(&self, input: &Tensor, action: &Tensor) -> (Tensor, Tensor) {
        let x = self.joined(input, action);
        (self.q1.forward(&x), self.q2.forward(&x))
    }
}

/// The critic target `clamp(r + gamma * min(q1', q2'), -1/(1-gamma), 0)` (no terminal flag).
pub fn critic_target(reward: &Tensor, q1_next: &Tensor, q2_next: &Tensor, gamma: f64) -> Tensor {
    (reward + q1_next.minimum(q2_next) * gamma).clamp(-1.0 / (1.0 - gamma), 0.0)
}

/// The actor loss: TD3 `-mean Q`, or TD3+BC `-(alpha / mean|Q|) mean Q + MSE(pi, a)` with the
/// scale `alpha / mean|Q|` treated as a constant.
pub fn actor_loss(q: &Tensor, pi: &Tensor, data_action: &Tensor, bc_alpha: Option<f64>) -> Tensor {
    match bc_alpha {
        None => -q.mean(Kind::Float),
        Some(alpha) => {
            let lambda = alpha / q.abs().mean(Kind::Float).detach().double_value(&[]).max(1e-12);
            -q.mean(Kind::Float) * lambda + (pi - data_action).square().mean(Kind::Float)
        }
    }
}

/// One training batch on the trainer's device: raw observations and goals (the agent
/// normalizes), actions in the env's units, rewards `[batch, 1]`.
pub struct Batch {
    pub obs: Tensor,
    pub goal: Tensor,
    pub action: Tensor,
    pub next_obs: Tensor,
    pub reward: Tensor,
}

/// Losses of one update (`actor` is that of the last actor update).
#[derive(Debug, Clone, Copy, Default)]
pub struct Losses {
    pub critic: f64,
    pub actor: f64,
}

/// The agent: networks, their targets, optimizers and normalizers.
pub struct Td3 {
    pub settings: Td3Settings,
    pub obs_norm: Normalizer,
    pub goal_norm: Normalizer,
    pub actor: Actor,
    actor_target: Actor,
    critics: Critics,
    critics_target: Critics,
    actor_opt: nn::Optimizer,
    critic_opt: nn::Optimizer,
    updates: usize,
    last_actor_loss: f64,
}

impl Td3 {
    pub fn new(
        settings: Td3Settings,
        obs_norm: Normalizer,
        goal_norm: Normalizer,
        action_dim: usize,
        device: Device,
    ) -> Result<Self, tch::TchError> {
        let input = obs_norm.mean.len() + goal_norm.mean.len();
        let (h, m) = (&settings.hidden, settings.max_action);
        let actor = Actor::new(input, action_dim, h, m, device);
        let mut actor_target = Actor::new(input, action_dim, h, m, device);
        actor_target.vs.copy(&actor.vs)?;
        let critics = Critics::new(input, action_dim, h, m, device);
        let mut critics_target = Critics::new(input, action_dim, h, m, device);
        critics_target.vs.copy(&critics.vs)?;
        let adam = || nn::Adam { beta1: 0.9, beta2: 0.999, wd: 0.0, eps: 1e-8, amsgrad: false };
        let actor_opt = adam().build(&actor.vs, settings.lr_actor)?;
        let critic_opt = adam().build(&critics.vs, settings.lr_critic)?;
        Ok(Self {
            settings,
            obs_norm,
            goal_norm,
            actor,
            actor_target,
            critics,
            critics_target,
            actor_opt,
            critic_opt,
            updates: 0,
            last_actor_loss: 0.0,
        })
    }

    /// `[obs_n, goal_n]`.
    pub fn input(&self, obs: &Tensor, goal: &Tensor) -> Tensor {
        Tensor::cat(&[self.obs_norm.apply(obs), self.goal_norm.apply(goal)], 1)
    }

    /// One gradient step of the critics, and of the actor every `policy_delay` steps.
    pub fn update(&mut self, b: &Batch) -> Losses {
        let s = &self.settings;
        let input = self.input(&b.obs, &b.goal);
        let next_input = self.input(&b.next_obs, &b.goal);
        // Critic target (TD3: target policy smoothing, clipped double Q).
        let y = tch::no_grad(|| {
            let noise = (b.action.randn_like() * s.policy_noise).clamp(-s.noise_clip, s.noise_clip);
            let next_action = (self.actor_target.forward(&next_input) + noise).clamp(-s.max_action, s.max_action);
            let (q1n, q2n) = self.critics_target.both(&next_input, &next_action);
            critic_target(&b.reward, &q1n, &q2n, s.gamma)
        });
        // Critic loss: MSE(Q1, y) + MSE(Q2, y).
        let (q1, q2) = self.critics.both(&input, &b.action);
        let critic_loss = (q1 - &y).square().mean(Kind::Float) + (q2 - &y).square().mean(Kind::Float);
        self.critic_opt.backward_step(&critic_loss);
        self.updates += 1;
        // Delayed actor update.
        if self.updates.is_multiple_of(s.policy_delay.max(1)) {
            let pi = self.actor.forward(&input);
            let q = self.critics.q1(&input, &pi);
            let loss = actor_loss(&q, &pi, &b.action, s.bc_alpha);
            self.actor_opt.backward_step(&loss);
            self.last_actor_loss = loss.double_value(&[]);
        }
        // Soft target update.
        if self.updates.is_multiple_of(s.target_every.max(1)) {
            soft_update(&mut self.actor_target.vs, &self.actor.vs, s.polyak);
            soft_update(&mut self.critics_target.vs, &self.critics.vs, s.polyak);
        }
        Losses { critic: critic_loss.double_value(&[]), actor: self.last_actor_loss }
    }

    /// The deterministic policy's action for raw `obs` and `goal` (`[batch, dim]`).
    pub fn act(&self, obs: &Tensor, goal: &Tensor) -> Tensor {
        tch::no_grad(|| self.actor.forward(&self.input(obs, goal)))
    }
}

/// `target <- polyak * target + (1 - polyak) * online`, variable by variable.
fn soft_update(target: &mut nn::VarStore, online: &nn::VarStore, polyak: f64) {
    let online = online.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            let o = &online[&name];
            let _ = t.g_mul_scalar_(polyak);
            let _ = t.g_add_(&(o * (1.0 - polyak)));
        }
    });
}

/// A trained actor with its normalizers, for evaluation.
pub struct LoadedPolicy {
    pub actor: Actor,
    pub obs_norm: Normalizer,
    pub goal_norm: Normalizer,
}

impl LoadedPolicy {
    /// Loads actor weights saved with `actor.vs.save` into a fresh actor of the same shape.
    pub fn load(
        weights: &std::path::Path,
        settings: &Td3Settings,
        obs_norm: Normalizer,
        goal_norm: Normalizer,
        action_dim: usize,
    ) -> Result<Self, tch::TchError> {
        let input = obs_norm.mean.len() + goal_norm.mean.len();
        let mut actor = Actor::new(input, action_dim, &settings.hidden, settings.max_action, Device::Cpu);
        actor.vs.load(weights)?;
        Ok(Self { actor, obs_norm, goal_norm })
    }

    /// The deterministic action for one observation and goal.
    pub fn act(&self, obs: &[f32], goal: &[f32]) -> Vec<f32> {
        tch::no_grad(|| {
            let o = Tensor::from_slice(obs).view([1, -1]);
            let g = Tensor::from_slice(goal).view([1, -1]);
            let input = Tensor::cat(&[self.obs_norm.apply(&o), self.goal_norm.apply(&g)], 1);
            let a = self.actor.forward(&input).view([-1]);
            Vec::<f32>::try_from(&a).unwrap_or_default()
        })
    }
}

// ---- The saved policy: a directory with the actor's weights and its card. ----

/// Which data a policy learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Real transitions only.
    None,
    /// Real transitions and CAIAC's counterfactuals drawn fresh per batch from the influence
    /// table (the reference's way).
    Caiac,
    /// Real transitions and CAIAC's materialized counterfactual shards (what a trainer that
    /// reads our files gets).
    CaiacShards,
    /// Real transitions and swaps that ignore influence (the foil).
    RandomSwap,
    /// Real transitions and CoDA-action's counterfactuals: CAIAC's fresh sampling on a
    /// transformer's attention-mask scores (the `influence_mask` table).
    CodaAction,
    /// Real transitions and CoDA's counterfactuals: whole action-free components of the
    /// attention mask swapped from a random sample where they are components too, fresh.
    Coda,
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Variant::None => "none",
            Variant::Caiac => "caiac",
            Variant::CaiacShards => "caiac-shards",
            Variant::RandomSwap => "random-swap",
            Variant::CodaAction => "coda-action",
            Variant::Coda => "coda",
        })
    }
}

/// Which goals the counterfactual share of a batch is trained on (docs/METHOD.md section 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum CfGoals {
    /// The reference's: always the base episode's future achieved goal (HER "future").
    #[default]
    Future,
    /// As the real rows: the future achieved goal with probability `her_ratio`, else the base
    /// row's desired goal (swapped entities' parts: their counterfactual positions).
    Mixed,
}

impl std::fmt::Display for CfGoals {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CfGoals::Future => "future",
            CfGoals::Mixed => "mixed",
        })
    }
}

/// Where the counterfactual samples' random goals come from (docs/METHOD.md section 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RandomGoalsFrom {
    /// The next achieved goal of a uniformly drawn real row.
    #[default]
    Real,
    /// The next achieved goal of another counterfactual sample of the same batch.
    Counterfactuals,
}

impl std::fmt::Display for RandomGoalsFrom {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RandomGoalsFrom::Real => "real",
            RandomGoalsFrom::Counterfactuals => "counterfactuals",
        })
    }
}

/// Weights and card file names of a policy directory.
pub const WEIGHTS: &str = "policy.safetensors";
pub const CARD: &str = "card.json";
/// The folder of a policy directory holding its snapshots (`snapshot_every`), each a policy
/// directory `step-NNNNNNN` of its own.
pub const SNAPSHOTS: &str = "snapshots";

/// The path of a policy directory's snapshot after `step` gradient steps, relative to it.
pub fn snapshot_path(step: usize) -> std::path::PathBuf {
    Path::new(SNAPSHOTS).join(format!("step-{step:07}"))
}

/// One point of the training curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurvePoint {
    pub step: usize,
    pub critic_loss: f64,
    pub actor_loss: f64,
}

/// What `card.json` records.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyCard {
    pub env: String,
    pub env_hash: String,
    pub variant: Variant,
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    pub cf_ratio: f64,
    pub her_ratio: f64,
    /// Goals of the counterfactual samples (cards written before this field: `future`).
    #[serde(default)]
    pub cf_goals: CfGoals,
    /// Share of samples with a random achieved goal (`None` on cards written before this
    /// field: 0.25 without augmentation, 0 with).
    #[serde(default)]
    pub random_goals: Option<f64>,
    /// Where the counterfactual samples' random goals come from (older cards: `real`).
    #[serde(default)]
    pub random_goals_from: RandomGoalsFrom,
    pub td3: Td3Settings,
    pub obs_norm: Normalizer,
    pub goal_norm: Normalizer,
    /// Content hashes of the tables read, by table name.
    pub data: HashMap<String, String>,
    pub real_rows: usize,
    pub counterfactual_rows: usize,
    pub curve: Vec<CurvePoint>,
    pub seconds: f64,
    pub steps_per_second: f64,
    pub weights_sha256: String,
}

/// Loads a policy directory's card, checking it is one and its weights are intact.
pub fn load_card(dir: &Path) -> Result<PolicyCard, TableError> {
    let card_path = dir.join(CARD);
    let text = std::fs::read_to_string(&card_path).map_err(|e| TableError::Invalid {
        path: card_path.clone(),
        message: format!("{e}; pass a policy directory written by `caiac train-policy`"),
    })?;
    let card: PolicyCard = serde_json::from_str(&text).map_err(|e| TableError::Invalid {
        path: card_path.clone(),
        message: format!("is not a policy card ({e}); pass a policy directory written by `caiac train-policy`"),
    })?;
    let weights = dir.join(WEIGHTS);
    let found = crate::data::table::sha256_file(&weights)?;
    if found != card.weights_sha256 {
        return Err(TableError::Invalid {
            path: weights,
            message: "differs from the card's weights_sha256: the file was changed or replaced; retrain".into(),
        });
    }
    Ok(card)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([-1, 1])
    }

    #[test]
    fn critic_target_takes_the_smaller_q_and_clamps_to_the_return_range() {
        let gamma = 0.97;
        // r + gamma * min(q1, q2), by hand: -1 + 0.97 * -2 = -2.94; 0 + 0.97 * -0.5 = -0.485;
        // a positive value clamps to 0; a value below -1/(1-gamma) = -33.33 clamps to it.
        let y = critic_target(
            &t(&[-1.0, 0.0, 0.0, -1.0]),
            &t(&[-2.0, -0.5, 3.0, -50.0]),
            &t(&[-1.0, 1.0, 2.0, -40.0]),
            gamma,
        );
        let y: Vec<f32> = Vec::try_from(&y.view([-1])).unwrap();
        let want = [-2.94f32, -0.485, 0.0, -1.0 / 0.03];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-4, "{y:?} vs {want:?}");
        }
    }

    #[test]
    fn bc_actor_loss_matches_the_hand_computed_value() {
        // q = [-1, -3]: mean|q| = 2, lambda = 2.5 / 2 = 1.25, -lambda * mean q = 2.5;
        // pi - a = [[0.5, 0], [0, -1]]: MSE = (0.25 + 1) / 4 = 0.3125. Total 2.8125.
        let q = t(&[-1.0, -3.0]);
        let pi = Tensor::from_slice(&[0.5f32, 0.0, 0.0, -1.0]).view([2, 2]);
        let a = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
        let loss = actor_loss(&q, &pi, &a, Some(2.5)).double_value(&[]);
        assert!((loss - 2.8125).abs() < 1e-6, "{loss}");
        // Plain TD3: -mean q = 2.
        assert!((actor_loss(&q, &pi, &a, None).double_value(&[]) - 2.0).abs() < 1e-6);
    }

    #[test]
    fn normalizer_clips_and_floors_the_std() {
        let n = Normalizer::fit(&[1.0, 5.0, 3.0, 5.0], 2);
        assert_eq!(n.mean, vec![2.0, 5.0]);
        assert_eq!(n.std, vec![1.0, STD_FLOOR as f32]);
        let x = Tensor::from_slice(&[4.0f32, 5.5, 1000.0, 5.0]).view([2, 2]);
        let y: Vec<f32> = Vec::try_from(&n.apply(&x).view([-1])).unwrap();
        assert_eq!(y, vec![2.0, 5.0, 5.0, 0.0]);
    }

    #[test]
    fn soft_update_moves_targets_by_one_minus_polyak() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _ = vs.root().ones("w", &[2]);
        let mut target = nn::VarStore::new(Device::Cpu);
        let _ = target.root().zeros("w", &[2]);
        soft_update(&mut target, &vs, 0.95);
        let w: Vec<f32> = Vec::try_from(&target.variables()["w"]).unwrap();
        assert!(w.iter().all(|x| (x - 0.05).abs() < 1e-6), "{w:?}");
    }

    #[test]
    fn an_update_lowers_the_critic_loss_on_a_fixed_batch() {
        tch::manual_seed(0);
        let norm = |d: usize| Normalizer { mean: vec![0.0; d], std: vec![1.0; d] };
        let settings = Td3Settings { hidden: vec![32, 32], ..Default::default() };
        let mut agent = Td3::new(settings, norm(3), norm(2), 2, Device::Cpu).unwrap();
        let b = Batch {
            obs: Tensor::randn([64, 3], (Kind::Float, Device::Cpu)),
            goal: Tensor::randn([64, 2], (Kind::Float, Device::Cpu)),
            action: Tensor::randn([64, 2], (Kind::Float, Device::Cpu)).clamp(-1.0, 1.0),
            next_obs: Tensor::randn([64, 3], (Kind::Float, Device::Cpu)),
            reward: Tensor::full([64, 1], -1.0, (Kind::Float, Device::Cpu)),
        };
        let first = agent.update(&b).critic;
        let mut last = first;
        for _ in 0..200 {
            last = agent.update(&b).critic;
        }
        assert!(last < first * 0.5, "critic loss {first} -> {last}");
    }

    /// A trivially learnable goal task: a point `x` in [-1, 1] moved by `0.2 * a`, reward 0
    /// within 0.1 of the goal. Trained offline on random actions, the greedy policy must reach
    /// the goal far more often than random actions do.
    #[test]
    fn td3_bc_learns_to_reach_a_goal_from_random_data() {
        tch::manual_seed(0);
        let mut rng = crate::rng::Rng::seed_from_u64(0);
        let step = |x: f32, a: f32| (x + 0.2 * a.clamp(-1.0, 1.0)).clamp(-1.0, 1.0);
        let reward = |x: f32, g: f32| if (x - g).abs() < 0.1 { 0.0f32 } else { -1.0 };
        // Offline data: random walks; goals relabelled to a future point of the walk (HER).
        let (mut xs, mut gs, mut acts, mut nxs) = (vec![], vec![], vec![], vec![]);
        for _ in 0..400 {
            let mut walk = vec![rng.uniform(-1.0, 1.0) as f32];
            let mut actions = vec![];
            for _ in 0..10 {
                let a = rng.uniform(-1.0, 1.0) as f32;
                actions.push(a);
                walk.push(step(*walk.last().unwrap(), a));
            }
            for t in 0..10 {
                let f = t + 1 + rng.below((10 - t) as u64) as usize;
                xs.push(walk[t]);
                gs.push(walk[f.min(10)]);
                acts.push(actions[t]);
                nxs.push(walk[t + 1]);
            }
        }
        let rows = xs.len();
        let settings = Td3Settings {
            hidden: vec![64, 64],
            target_every: 2,
            polyak: 0.9,
            bc_alpha: Some(2.5),
            ..Default::default()
        };
        let unit = |_| Normalizer { mean: vec![0.0], std: vec![0.5] };
        let mut agent = Td3::new(settings, unit(()), unit(()), 1, Device::Cpu).unwrap();
        for _ in 0..1500 {
            let idx: Vec<usize> = (0..128).map(|_| rng.below(rows as u64) as usize).collect();
            let col = |v: &[f32]| Tensor::from_slice(&idx.iter().map(|&i| v[i]).collect::<Vec<_>>()).view([-1, 1]);
            let r: Vec<f32> = idx.iter().map(|&i| reward(nxs[i], gs[i])).collect();
            agent.update(&Batch {
                obs: col(&xs),
                goal: col(&gs),
                action: col(&acts),
                next_obs: col(&nxs),
                reward: Tensor::from_slice(&r).view([-1, 1]),
            });
        }
        // Evaluate: 200 episodes of 10 steps from random starts to random goals.
        let (mut learned, mut random) = (0, 0);
        for _ in 0..200 {
            let (x0, g) = (rng.uniform(-1.0, 1.0) as f32, rng.uniform(-0.9, 0.9) as f32);
            let (mut x, mut y) = (x0, x0);
            let (mut hit_l, mut hit_r) = (false, false);
            for _ in 0..10 {
                let a = agent
                    .act(&Tensor::from_slice(&[x]).view([1, 1]), &Tensor::from_slice(&[g]).view([1, 1]))
                    .double_value(&[0, 0]) as f32;
                x = step(x, a);
                y = step(y, rng.uniform(-1.0, 1.0) as f32);
                hit_l |= reward(x, g) == 0.0;
                hit_r |= reward(y, g) == 0.0;
            }
            learned += hit_l as usize;
            random += hit_r as usize;
        }
        assert!(learned > 150 && learned > 2 * random, "learned {learned}/200, random {random}/200");
    }
}
