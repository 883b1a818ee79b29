//! The goal-conditioned skill model of the kitchen downstream (docs/METHOD.md section 13), after
//! SPiRL as the reference's `SkillMdl` builds it, read top to bottom: the three networks, the
//! Gaussian and its KL, the loss, one update and acting.
//!
//! - **Posterior** `q(z | s_0..s_{K-1}, a_0..a_{K-1})`: an LSTM (one layer, 128 hidden) over the
//!   window's `K` pairs `[a_t, s_t]`, its last output through a linear layer to `(mu, log sigma)`
//!   of a 10-dim diagonal Gaussian.
//! - **Decoder**: an MLP (3 x 128, ReLU) from `z` to the window's `K x A` actions, `tanh`
//!   (open loop: the actions do not see the states they meet).
//! - **Prior** `p(z | s_0, g)`: an MLP (3 x 128, ReLU) from the first state and the goal to
//!   `(mu, log sigma)`. Every `log sigma` is clamped to [-10, 2].
//! - **Loss** `2 x MSE(decode(z), a) + 1 x KL_balanced(q || p)` with `z ~ q` reparameterized and
//!   the balanced KL of DreamerV2, `0.8 KL(sg(q) || p) + 0.2 KL(q || sg(p))` (`sg`: no
//!   gradient): the prior learns towards the posterior faster than the reverse.
//! - **Update**: Adam (lr 5e-4); gradients clipped to norm 0.001 over the first 100 updates
//!   (the reference's guard against early NaNs), unclipped after.
//! - **Acting**: every `K` steps, `z ~ p(z | s, g)` and the `K` decoded actions are executed.
//!
//! States and goals enter normalized ([`Normalizer`], the TD3 trainer's).

use crate::data::table::TableError;
use crate::td3::Normalizer;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use tch::nn::{self, Module, OptimizerConfig, RNN};
use tch::{Device, Kind, Tensor};

/// The skill model's shape and optimizer; the defaults are the reference's kitchen settings
/// (`causal_slr/skill_training/configs/kitchen/config.yaml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkillSettings {
    /// Skill length `K`: actions per latent.
    pub skill_length: usize,
    /// Latent width (`nz_vae`).
    pub latent: usize,
    pub lstm_hidden: usize,
    pub decoder: Vec<usize>,
    pub prior: Vec<usize>,
    /// Weight of the action MSE.
    pub mse_weight: f64,
    /// Weight of the balanced KL.
    pub kl_weight: f64,
    /// Balance: weight of `KL(sg(q) || p)`, the rest on `KL(q || sg(p))`.
    pub kl_mix: f64,
    pub lr: f64,
    /// Gradient-norm clip of the first `init_clip_steps` updates.
    pub init_clip: f64,
    pub init_clip_steps: usize,
}

impl Default for SkillSettings {
    fn default() -> Self {
        Self {
            skill_length: 10,
            latent: 10,
            lstm_hidden: 128,
            decoder: vec![128, 128, 128],
            prior: vec![128, 128, 128],
            mse_weight: 2.0,
            kl_weight: 1.0,
            kl_mix: 0.8,
            lr: 5e-4,
            init_clip: 1e-3,
            init_clip_steps: 100,
        }
    }
}

/// Clamp of every predicted `log sigma` (the reference's `Gaussian`).
const LOG_SIGMA_MIN: f64 = -10.0;
const LOG_SIGMA_MAX: f64 = 2.0;

/// A diagonal Gaussian `(mu, log sigma)`, each `[batch, latent]`.
pub struct Gaussian {
    pub mu: Tensor,
    pub log_sigma: Tensor,
}

impl Gaussian {
    /// Splits a `[batch, 2 latent]` output into `mu` and the clamped `log sigma`.
    fn from_output(out: &Tensor) -> Self {
        let parts = out.chunk(2, -1);
        Gaussian { mu: parts[0].shallow_clone(), log_sigma: parts[1].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX) }
    }

    /// `mu + sigma * eps`, `eps ~ N(0, I)` (reparameterized).
    pub fn sample(&self) -> Tensor {
        &self.mu + self.log_sigma.exp() * self.mu.randn_like()
    }

    fn detach(&self) -> Self {
        Gaussian { mu: self.mu.detach(), log_sigma: self.log_sigma.detach() }
    }

    /// `KL(self || other)` per row, summed over the latent dims:
    /// `sum log(sigma_p / sigma_q) + (sigma_q^2 + (mu_q - mu_p)^2) / (2 sigma_p^2) - 1/2`.
    pub fn kl(&self, other: &Gaussian) -> Tensor {
        let var_q = (&self.log_sigma * 2.0).exp();
        let var_p = (&other.log_sigma * 2.0).exp();
        let per_dim =
            &other.log_sigma - &self.log_sigma + (var_q + (&self.mu - &other.mu).square()) / (var_p * 2.0) - 0.5;
        per_dim.sum_dim_intlist(-1, false, Kind::Float)
    }
}

/// A ReLU MLP with PyTorch's default initialization.
fn mlp(p: &nn::Path, input: usize, hidden: &[usize], output: usize) -> nn::Sequential {
    let mut dims = vec![input];
    dims.extend_from_slice(hidden);
    let mut seq = nn::seq();
    for (i, w) in dims.windows(2).enumerate() {
        seq =
            seq.add(nn::linear(p / format!("l{i}"), w[0] as i64, w[1] as i64, Default::default())).add_fn(|x| x.relu());
    }
    seq.add(nn::linear(
        p / format!("l{}", hidden.len()),
        dims[dims.len() - 1] as i64,
        output as i64,
        Default::default(),
    ))
}

/// One training batch, raw (the model normalizes): `states [B, K, S]`, `actions [B, K, A]`,
/// `goals [B, G]`.
pub struct SkillBatch {
    pub states: Tensor,
    pub actions: Tensor,
    pub goals: Tensor,
}

/// The losses of one update (before weighting).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct SkillLosses {
    pub mse: f64,
    pub kl: f64,
}

/// The posterior, decoder and prior with their optimizer and normalizers.
pub struct SkillModel {
    pub vs: nn::VarStore,
    posterior_lstm: nn::LSTM,
    posterior_out: nn::Linear,
    decoder: nn::Sequential,
    prior: nn::Sequential,
    opt: Option<nn::Optimizer>,
    pub settings: SkillSettings,
    pub state_norm: Normalizer,
    pub goal_norm: Normalizer,
    pub action_dim: usize,
    updates: usize,
}

impl SkillModel {
    /// A fresh model for states of `state_norm`'s width, goals of `goal_norm`'s, `action_dim`
    /// actions; with `train`, its Adam optimizer.
    pub fn new(
        settings: SkillSettings,
        state_norm: Normalizer,
        goal_norm: Normalizer,
        action_dim: usize,
        device: Device,
        train: bool,
    ) -> Result<Self, tch::TchError> {
        let (s, g, k) = (state_norm.mean.len(), goal_norm.mean.len(), settings.skill_length);
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let posterior_lstm = nn::lstm(
            &root / "posterior_lstm",
            (action_dim + s) as i64,
            settings.lstm_hidden as i64,
            nn::RNNConfig { batch_first: true, ..Default::default() },
        );
        let posterior_out = nn::linear(
            &root / "posterior_out",
            settings.lstm_hidden as i64,
            2 * settings.latent as i64,
            Default::default(),
        );
        let decoder = mlp(&(&root / "decoder"), settings.latent, &settings.decoder, k * action_dim);
        let prior = mlp(&(&root / "prior"), s + g, &settings.prior, 2 * settings.latent);
        let opt = if train { Some(nn::Adam::default().build(&vs, settings.lr)?) } else { None };
        Ok(SkillModel {
            vs,
            posterior_lstm,
            posterior_out,
            decoder,
            prior,
            opt,
            settings,
            state_norm,
            goal_norm,
            action_dim,
            updates: 0,
        })
    }

    /// `q(z | s, a)`: the LSTM over `[a_t, s_t]`, its last step to `(mu, log sigma)`.
    fn posterior(&self, states_n: &Tensor, actions: &Tensor) -> Gaussian {
        let input = Tensor::cat(&[actions, states_n], 2);
        let (out, _) = self.posterior_lstm.seq(&input);
        Gaussian::from_output(&out.select(1, -1).apply(&self.posterior_out))
    }

    /// `p(z | s_0, g)` on normalized inputs.
    fn prior_of(&self, s0_n: &Tensor, goal_n: &Tensor) -> Gaussian {
        Gaussian::from_output(&self.prior.forward(&Tensor::cat(&[s0_n, goal_n], 1)))
    }

    /// `tanh(decoder(z))` as `[B, K, A]`.
    fn decode(&self, z: &Tensor) -> Tensor {
        self.decoder.forward(z).tanh().view([z.size()[0], self.settings.skill_length as i64, self.action_dim as i64])
    }

    /// Normalizes `[B, K, S]` states with the state normalizer.
    fn normalize_states(&self, states: &Tensor) -> Tensor {
        let size = states.size();
        self.state_norm.apply(&states.view([-1, size[2]])).view(size.as_slice())
    }

    /// The weighted loss of a batch and its parts: `2 MSE + 1 KL_balanced`.
    pub fn loss(&self, batch: &SkillBatch) -> (Tensor, SkillLosses) {
        let st = &self.settings;
        let states_n = self.normalize_states(&batch.states);
        let q = self.posterior(&states_n, &batch.actions);
        let p = self.prior_of(&states_n.select(1, 0), &self.goal_norm.apply(&batch.goals));
        // Reconstruction from a reparameterized posterior sample.
        let mse = (self.decode(&q.sample()) - &batch.actions).square().mean(Kind::Float);
        // Balanced KL: the prior is pulled to the posterior (mix), the posterior to the prior.
        let kl_prior = q.detach().kl(&p).mean(Kind::Float);
        let kl_posterior = q.kl(&p.detach()).mean(Kind::Float);
        let kl = &kl_prior * st.kl_mix + kl_posterior * (1.0 - st.kl_mix);
        let total = &mse * st.mse_weight + &kl * st.kl_weight;
        let losses = SkillLosses { mse: mse.double_value(&[]), kl: kl_prior.double_value(&[]) };
        (total, losses)
    }

    /// One Adam update on `batch` (norm-clipped during the first updates).
    pub fn train_step(&mut self, batch: &SkillBatch) -> SkillLosses {
        let (total, losses) = self.loss(batch);
        let clip = (self.updates < self.settings.init_clip_steps).then_some(self.settings.init_clip);
        let opt = self.opt.as_mut().expect("a model built with train = true");
        match clip {
            Some(c) => opt.backward_step_clip_norm(&total, c),
            None => opt.backward_step(&total),
        }
        self.updates += 1;
        losses
    }

    /// The next `K` actions from state `s` towards goal `g` (raw): `z ~ p(z | s, g)`, decoded.
    pub fn act(&self, state: &[f32], goal: &[f32]) -> Vec<Vec<f32>> {
        tch::no_grad(|| {
            let device = self.vs.device();
            let s = self.state_norm.apply(&Tensor::from_slice(state).view([1, -1]).to_device(device));
            let g = self.goal_norm.apply(&Tensor::from_slice(goal).view([1, -1]).to_device(device));
            let actions = self.decode(&self.prior_of(&s, &g).sample()).to_device(Device::Cpu).view([-1]);
            let flat = Vec::<f32>::try_from(&actions).unwrap_or_default();
            flat.chunks(self.action_dim).map(<[f32]>::to_vec).collect()
        })
    }
}

// ---- The saved skill model: a policy directory with the weights and its card. ----

/// The card's `model` value, which tells a skill card from a TD3 one.
pub const MODEL: &str = "skill";

/// One point of the training curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SkillCurvePoint {
    pub step: usize,
    pub mse: f64,
    pub kl: f64,
}

/// What a skill policy's `card.json` records.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SkillCard {
    /// Always [`MODEL`].
    pub model: String,
    pub env: String,
    pub env_hash: String,
    pub variant: crate::td3::Variant,
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    /// Share of each batch drawn as counterfactual samples.
    pub cf_ratio: f64,
    /// Probability an uncontrolled object is swapped in a counterfactual sample.
    pub swap_prob: f64,
    /// `p` of the goal offset's geometric distribution.
    pub goal_p: f64,
    pub skill: SkillSettings,
    /// Canonical observation indices of the state and the goal.
    pub state_dims: Vec<usize>,
    pub goal_dims: Vec<usize>,
    pub state_norm: Normalizer,
    pub goal_norm: Normalizer,
    /// Content hashes of the tables read, by table name.
    pub data: HashMap<String, String>,
    pub demonstrations: usize,
    pub windows: usize,
    pub curve: Vec<SkillCurvePoint>,
    pub seconds: f64,
    pub steps_per_second: f64,
    pub weights_sha256: String,
}

/// Loads a skill policy directory's card, checking it is one and its weights are intact.
pub fn load_card(dir: &Path) -> Result<SkillCard, TableError> {
    let card_path = dir.join(crate::td3::CARD);
    let invalid = |message: String| TableError::Invalid { path: card_path.clone(), message };
    let text = std::fs::read_to_string(&card_path)
        .map_err(|e| invalid(format!("{e}; pass a policy directory written by `caiac train-policy`")))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
    if value.get("model").and_then(|m| m.as_str()) != Some(MODEL) {
        return Err(invalid("not a skill model's card (a TD3 policy? kitchen specs evaluate skill models)".into()));
    }
    let card: SkillCard = serde_json::from_value(value).map_err(|e| invalid(e.to_string()))?;
    let weights = dir.join(crate::td3::WEIGHTS);
    if crate::data::table::sha256_file(&weights)? != card.weights_sha256 {
        return Err(TableError::Invalid {
            path: weights,
            message: "differs from the card's weights_sha256: the file was changed or replaced; retrain".into(),
        });
    }
    Ok(card)
}

/// The skill model of a policy directory, on `device`, ready to act.
pub fn load(dir: &Path, card: &SkillCard, action_dim: usize, device: Device) -> Result<SkillModel, tch::TchError> {
    let mut model = SkillModel::new(
        card.skill.clone(),
        card.state_norm.clone(),
        card.goal_norm.clone(),
        action_dim,
        device,
        false,
    )?;
    model.vs.load(dir.join(crate::td3::WEIGHTS))?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(dim: usize) -> Normalizer {
        Normalizer { mean: vec![0.0; dim], std: vec![1.0; dim] }
    }

    #[test]
    fn kl_matches_the_closed_form_and_vanishes_between_equal_gaussians() {
        let q = Gaussian {
            mu: Tensor::from_slice(&[0.5f32, -1.0]).view([1, 2]),
            log_sigma: Tensor::from_slice(&[0.0f32, 0.3]).view([1, 2]),
        };
        let p = Gaussian {
            mu: Tensor::from_slice(&[0.0f32, 0.0]).view([1, 2]),
            log_sigma: Tensor::from_slice(&[0.2f32, -0.1]).view([1, 2]),
        };
        let closed = |mq: f64, lq: f64, mp: f64, lp: f64| {
            lp - lq + ((2.0 * lq).exp() + (mq - mp).powi(2)) / (2.0 * (2.0 * lp).exp()) - 0.5
        };
        let want = closed(0.5, 0.0, 0.0, 0.2) + closed(-1.0, 0.3, 0.0, -0.1);
        assert!((q.kl(&p).double_value(&[0]) - want).abs() < 1e-5);
        assert!(q.kl(&q.detach()).double_value(&[0]).abs() < 1e-6);
    }

    /// Two skills told apart by the goal: the prior must learn which one a goal asks for, and
    /// the decoder the skill's actions (the loss falls, and acting reproduces them).
    #[test]
    fn learns_goal_conditioned_skills() {
        tch::manual_seed(0);
        let settings = SkillSettings { skill_length: 4, lr: 3e-3, init_clip_steps: 0, ..Default::default() };
        let mut model = SkillModel::new(settings, norm(3), norm(1), 2, Device::Cpu, true).unwrap();
        let (b, k) = (64i64, 4i64);
        // Half the batch: goal +1, actions +0.5; the other half: goal -1, actions -0.5.
        let sign = Tensor::cat(
            &[
                Tensor::ones([b / 2, 1], (Kind::Float, Device::Cpu)),
                -Tensor::ones([b / 2, 1], (Kind::Float, Device::Cpu)),
            ],
            0,
        );
        let batch = SkillBatch {
            states: Tensor::zeros([b, k, 3], (Kind::Float, Device::Cpu)),
            actions: (&sign * 0.5).view([b, 1, 1]).expand([b, k, 2], false).contiguous(),
            goals: sign.shallow_clone(),
        };
        let first = model.train_step(&batch);
        let mut last = first;
        for _ in 0..400 {
            last = model.train_step(&batch);
        }
        assert!(last.mse < 0.1 * first.mse, "{first:?} -> {last:?}");
        for (goal, want) in [(1.0f32, 0.5f32), (-1.0, -0.5)] {
            let actions = model.act(&[0.0; 3], &[goal]);
            assert_eq!(actions.len(), 4);
            let mean: f32 = actions.iter().flatten().sum::<f32>() / 8.0;
            assert!((mean - want).abs() < 0.2, "goal {goal}: mean action {mean}");
        }
    }
}
