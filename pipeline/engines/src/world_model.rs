//! The Gaussian world model used to estimate causal action influence (docs/METHOD.md section 2).
//!
//! `p(s'_D | s, a) = N(mu(s, a), diag v(s, a))` over the predicted dims `D` of every entity
//! (entities in spec order, each entity's dims in order), predicting *absolute* next values.
//!
//! - Input `[s, a]`, standardized with mean and standard deviation computed from the
//!   training data and saved with the model.
//! - ReLU MLP (push/pick&lift 3 x 256, kitchen 5 x 256: the spec's `model.hidden`).
//! - Two linear heads: mean, and variance `v = clamp(softplus(z + c) + 1e-8, 1e-8, 200)` with
//!   `c = ln(e^(1 - 1e-8) - 1)`, so the initial variance is about 1.
//! - Orthogonal init of every linear weight (heads included), zero biases.
//! - Loss: Gaussian NLL summed over dims, mean over the batch.
//! - Adam (0.9, 0.999); validation split by episode; the best-validation checkpoint is kept.
//!
//! A model directory holds `model.safetensors` (weights) and `card.json` ([`ModelCard`]:
//! spec and data hashes, hyperparameters, input statistics, validation NLL per entity).

use crate::data::columns::{finite_f32_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, TableError, read_table};
use crate::data::table::{OutputKind, check_output};
use arrow::array::RecordBatch;
use arrow::datatypes::{UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub const WEIGHTS: &str = "model.safetensors";
pub const CARD: &str = "card.json";

/// `c = ln(e^(1 - 1e-8) - 1)`: softplus(c) + 1e-8 = 1, the initial variance.
pub fn variance_offset() -> f64 {
    ((1.0f64 - 1e-8).exp() - 1.0).ln()
}
pub const VAR_MIN: f64 = 1e-8;
pub const VAR_MAX: f64 = 200.0;

/// The variance head's transform: `v = clamp(softplus(z + c) + 1e-8, 1e-8, 200)`.
pub fn variance(z: &Tensor) -> Tensor {
    ((z + variance_offset()).softplus() + VAR_MIN).clamp(VAR_MIN, VAR_MAX)
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    #[error("libtorch: {}", crate::error::torch_message(.0))]
    Torch(#[from] tch::TchError),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

impl crate::error::Blamed for ModelError {
    fn blame(&self) -> crate::error::Blame {
        use crate::error::Blame;
        match self {
            // A model directory that is missing or unreadable is the user's to fix.
            ModelError::Config(_) | ModelError::Io { .. } => Blame::User,
            ModelError::Table(e) => e.blame(),
            ModelError::Torch(_) | ModelError::Internal(_) => Blame::Internal,
        }
    }
}

/// How to train the world model: the flags of `caiac train-model` and the `[train]` table of a
/// job file, with one set of defaults ([`Default`]) for both. `None` takes the env spec's
/// `[model]` value. [`TrainConfig::settings`] resolves it into the [`TrainSettings`] the model
/// card records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Gradient steps (the reference's 100k).
    #[arg(long, default_value_t = TrainConfig::default().steps)]
    pub steps: usize,
    /// Learning rate (default: the spec's model.lr).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Batch size (default: the spec's model.batch_size).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Hidden layer widths, comma separated (default: the spec's model.hidden).
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    /// Fraction of episodes held out for validation, in (0, 1).
    #[arg(long, default_value_t = TrainConfig::default().val_fraction)]
    pub val_fraction: f64,
    /// Validate (and keep the best checkpoint) every this many steps.
    #[arg(long, default_value_t = TrainConfig::default().eval_every)]
    pub eval_every: usize,
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    pub seed: u64,
    /// Predict the absolute next value directly (the reference code's parametrization)
    /// instead of the state plus a learned change (docs/METHOD.md section 2).
    #[arg(long)]
    pub absolute_mean: bool,
    /// Keep the learning rate constant instead of the cosine decay to 0.
    #[arg(long)]
    pub constant_lr: bool,
    /// Train the mean head on raw targets (metres) instead of target standardization
    /// (docs/METHOD.md section 2; measured effect in docs/BENCHMARKS.md).
    #[arg(long)]
    pub raw_targets: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 100_000,
            lr: None,
            batch_size: None,
            hidden: None,
            val_fraction: 0.1,
            eval_every: 1000,
            seed: 0,
            absolute_mean: false,
            constant_lr: false,
            raw_targets: false,
        }
    }
}

impl TrainConfig {
    /// The settings to train with: this config over the spec's `[model]` values.
    pub fn settings(&self, spec: &EnvSpec) -> TrainSettings {
        let mut s = TrainSettings::for_spec(spec, self.steps);
        s.lr = self.lr.unwrap_or(s.lr);
        s.batch_size = self.batch_size.unwrap_or(s.batch_size);
        s.hidden = self.hidden.clone().unwrap_or(s.hidden);
        s.val_fraction = self.val_fraction;
        s.eval_every = self.eval_every;
        s.seed = self.seed;
        s.residual = !self.absolute_mean;
        s.cosine_lr = !self.constant_lr;
        s.standardize_targets = !self.raw_targets;
        s
    }
}

/// Resolved training hyperparameters, as the model card records them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainSettings {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    pub steps: usize,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Validate (and maybe checkpoint) every this many steps.
    pub eval_every: usize,
    pub grad_clip: Option<f64>,
    pub seed: u64,
    /// Mean parametrization `mu(s, a) = s_D + head(h)`: still the mean of the absolute next
    /// value (the NLL and variance are unchanged), but the network learns the change. A
    /// state-only shift of every component's mean leaves CAI exactly unchanged; it only
    /// makes "nothing moves" the easy default instead of an identity map the MLP must learn.
    #[serde(default)]
    pub residual: bool,
    /// Cosine decay of the learning rate to 0 over the run (constant when false, as in the
    /// reference code); decay gave a lower validation NLL and a higher CAI AUC
    /// (docs/BENCHMARKS.md).
    #[serde(default)]
    pub cosine_lr: bool,
    /// Target standardization of the mean head: `mu = [s_D +] m + sigma * head(h)`, with
    /// `m`, `sigma` the mean and standard deviation over the training rows of what the head
    /// learns (the change `s'_D - s_D` with `residual`, else `s'_D`), saved in the card. The
    /// function class is the same (a rescaled linear head); what changes is the resolution
    /// of Adam's steps: with raw targets a resting cube's change (0, to within 0.1 mm) had
    /// to come out of weights trained for metre-scale outputs, and the leftover jitter
    /// across actions read as influence. The variance head stays in raw units (its floor,
    /// cap and offset are docs/METHOD.md's).
    #[serde(default)]
    pub standardize_targets: bool,
}

impl TrainSettings {
    /// The spec's reference settings with a given number of steps.
    pub fn for_spec(spec: &EnvSpec, steps: usize) -> Self {
        TrainSettings {
            hidden: spec.model.hidden.clone(),
            lr: spec.model.lr,
            batch_size: spec.model.batch_size,
            steps,
            val_fraction: 0.1,
            eval_every: 500,
            grad_clip: spec.model.grad_clip,
            seed: 0,
            residual: true,
            cosine_lr: true,
            standardize_targets: true,
        }
    }
}

/// Everything needed to rebuild and trust a trained model.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelCard {
    pub env: String,
    pub env_hash: String,
    /// [`Manifest::content_hash`] of the training table.
    pub data_hash: String,
    pub data: String,
    pub train: TrainSettings,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Absolute observation indices the model predicts, in output order.
    pub predicted: Vec<usize>,
    /// Per entity (spec order): its name and its range in the output vector.
    pub entities: Vec<(String, usize, usize)>,
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    /// Target standardization of the mean head (see [`TrainSettings::standardize_targets`]),
    /// one per output; empty (identity) for models trained without it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub output_mean: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub output_std: Vec<f32>,
    pub train_rows: usize,
    pub val_rows: usize,
    pub best_step: usize,
    pub val_nll: f64,
    pub val_nll_per_entity: Vec<(String, f64)>,
    pub seconds: f64,
    /// SHA-256 of `model.safetensors`.
    pub weights_sha256: String,
}

impl ModelCard {
    /// The card of an untrained model of `spec`'s architecture with identity input
    /// statistics (for benchmarks and hand-built test models).
    pub fn untrained(spec: &EnvSpec) -> Self {
        let (predicted, entities) = output_layout(spec);
        let in_dim = spec.obs_dim + spec.action_dim;
        ModelCard {
            env: spec.name.clone(),
            env_hash: spec.content_hash(),
            data_hash: String::new(),
            data: String::new(),
            train: TrainSettings::for_spec(spec, 0),
            obs_dim: spec.obs_dim,
            action_dim: spec.action_dim,
            predicted,
            entities,
            input_mean: vec![0.0; in_dim],
            input_std: vec![1.0; in_dim],
            output_mean: vec![],
            output_std: vec![],
            train_rows: 0,
            val_rows: 0,
            best_step: 0,
            val_nll: 0.0,
            val_nll_per_entity: vec![],
            seconds: 0.0,
            weights_sha256: String::new(),
        }
    }

    /// Identifies the trained model in downstream tables: SHA-256 of the card's content
    /// without its wall-clock `seconds`, so that retraining with the same data and settings
    /// (bit-identical weights on CPU) gives the same hash.
    pub fn hash(&self) -> String {
        card_hash(self)
    }
}

/// SHA-256 of a model card's content without its wall-clock `seconds` (either architecture).
pub fn card_hash<C: Serialize>(card: &C) -> String {
    let mut v = serde_json::to_value(card).expect("card serializes");
    if let Some(m) = v.as_object_mut() {
        m.remove("seconds");
    }
    hex::encode(Sha256::digest(serde_json::to_vec(&v).expect("card serializes")))
}

/// The architecture a model directory's card names: `arch` in the card, absent (the Gaussian
/// MLP) in cards written before the transformer existed and in every Gaussian card, so their
/// hashes stay what they were.
pub fn card_arch(model_dir: &Path) -> Result<String, ModelError> {
    let card_path = model_dir.join(CARD);
    let text = std::fs::read_to_string(&card_path).map_err(|e| ModelError::Io {
        path: card_path.clone(),
        message: format!("{e}; is this a model directory written by `caiac train-model`?"),
    })?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| ModelError::Io { path: card_path.clone(), message: format!("not a model card: {e}") })?;
    Ok(v.get("arch").and_then(|a| a.as_str()).unwrap_or(GAUSSIAN).to_string())
}

/// The `arch` of the Gaussian MLP's model directories.
pub const GAUSSIAN: &str = "gaussian";

/// Which world model `caiac train-model` trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// The Gaussian MLP whose likelihood gives CAI (docs/METHOD.md section 2).
    #[default]
    Gaussian,
    /// The entity transformer whose attention gives the CoDA baselines' mask (section 12).
    Transformer,
}

/// The network: hidden ReLU layers and the two heads.
pub struct WorldModel {
    pub vs: nn::VarStore,
    pub hidden: Vec<nn::Linear>,
    pub mean_head: nn::Linear,
    pub var_head: nn::Linear,
    pub input_mean: Tensor,
    pub input_std: Tensor,
    /// Target standardization of the mean head: `mu = [s_D +] output_mean + output_std * head`
    /// (0 and 1 unless set by [`WorldModel::with_output_scale`]).
    pub output_mean: Tensor,
    pub output_std: Tensor,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Observation indices of the outputs (for the residual mean).
    pub predicted: Tensor,
    pub residual: bool,
}

fn linear(p: nn::Path, i: usize, o: usize) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain: 1.0 },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    nn::linear(p, i as i64, o as i64, cfg)
}

impl WorldModel {
    /// A freshly initialized network.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        predicted: &[usize],
        residual: bool,
        hidden: &[usize],
        mean: &[f32],
        std: &[f32],
        device: Device,
    ) -> Self {
        let out_dim = predicted.len();
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let mut layers = Vec::new();
        let mut width = obs_dim + action_dim;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(linear(&root / format!("hidden{i}"), width, h));
            width = h;
        }
        let mean_head = linear(&root / "mean", width, out_dim);
        let var_head = linear(&root / "var", width, out_dim);
        WorldModel {
            vs,
            hidden: layers,
            mean_head,
            var_head,
            input_mean: Tensor::from_slice(mean).to_device(device),
            input_std: Tensor::from_slice(std).to_device(device),
            output_mean: Tensor::zeros([out_dim as i64], (Kind::Float, device)),
            output_std: Tensor::ones([out_dim as i64], (Kind::Float, device)),
            obs_dim,
            action_dim,
            predicted: Tensor::from_slice(&predicted.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device),
            residual,
        }
    }

    /// The raw predicted dims of the state from standardized `[s, a]` rows.
    fn state_part(&self, x_std: &Tensor) -> Tensor {
        x_std.index_select(1, &self.predicted) * self.input_std.index_select(0, &self.predicted)
            + self.input_mean.index_select(0, &self.predicted)
    }

    /// Standardizes raw `[s, a]` rows.
    pub fn standardize(&self, x: &Tensor) -> Tensor {
        (x - &self.input_mean) / &self.input_std
    }

    /// Sets the target standardization of the mean head (empty slices: identity).
    pub fn with_output_scale(mut self, mean: &[f32], std: &[f32]) -> Self {
        let device = self.input_mean.device();
        if !mean.is_empty() {
            self.output_mean = Tensor::from_slice(mean).to_device(device);
            self.output_std = Tensor::from_slice(std).to_device(device);
        }
        self
    }

    /// The mean head with its target standardization folded in: `(diag(sigma) W, sigma b + m)`,
    /// the plain linear map from the last hidden activation to the (residual) mean. Scorers
    /// that run their own forward pass use these.
    pub fn mean_head_weights(&self) -> (Tensor, Tensor) {
        tch::no_grad(|| {
            let (w, b) = (self.mean_head.ws.detach(), self.mean_head.bs.as_ref().expect("bias").detach());
            (&w * self.output_std.unsqueeze(1), &b * &self.output_std + &self.output_mean)
        })
    }

    /// Heads on the last hidden activation: (mean, variance).
    pub fn heads(&self, h: &Tensor) -> (Tensor, Tensor) {
        (self.mean_head.forward(h) * &self.output_std + &self.output_mean, variance(&self.var_head.forward(h)))
    }

    /// Forward pass on standardized inputs: (mean, variance), each `rows x out_dim`.
    pub fn forward_std(&self, x: &Tensor) -> (Tensor, Tensor) {
        let mut h = x.shallow_clone();
        for l in &self.hidden {
            h = l.forward(&h).relu();
        }
        let (mu, v) = self.heads(&h);
        if self.residual { (mu + self.state_part(x), v) } else { (mu, v) }
    }
}

/// Gaussian NLL summed over dims, per row: `sum_d 1/2 [(y - mu)^2 / v + ln v + ln 2pi]`.
pub fn gaussian_nll_rows(mu: &Tensor, v: &Tensor, y: &Tensor) -> Tensor {
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    (((y - mu).square() / v + v.log() + ln2pi) * 0.5).sum_dim_intlist(-1, false, Kind::Float)
}

/// The rows of a transitions table as model inputs and targets.
pub struct TrainingData {
    /// `[s, a]` rows, row-major, `rows x (obs_dim + action_dim)`.
    pub x: Vec<f32>,
    /// Predicted dims of `s'`, `rows x out_dim`.
    pub y: Vec<f32>,
    pub episode: Vec<u64>,
    pub rows: usize,
}

/// Absolute observation indices the model predicts and each entity's output range.
pub fn output_layout(spec: &EnvSpec) -> (Vec<usize>, Vec<(String, usize, usize)>) {
    let mut predicted = Vec::new();
    let mut ranges = Vec::new();
    for e in &spec.entities {
        let start = predicted.len();
        predicted.extend(e.predicted_indices());
        ranges.push((e.name.clone(), start, predicted.len()));
    }
    (predicted, ranges)
}

/// Turns transitions batches into model inputs `[s, a]` and targets `s'[predicted]`.
pub fn training_data(spec: &EnvSpec, batches: &[RecordBatch], table: &Path) -> Result<TrainingData, TableError> {
    let (predicted, _) = output_layout(spec);
    let (o, a) = (spec.obs_dim, spec.action_dim);
    let mut data = TrainingData { x: Vec::new(), y: Vec::new(), episode: Vec::new(), rows: 0 };
    // Checks the episode layout (unique episodes, t = 0, 1, ...) as the rows are read.
    let mut index = EpisodeIndex::new();
    for b in batches {
        // Finite values only: one NaN row would make every weight NaN.
        let (_, obs) = finite_f32_list(b, "obs", table, Some(o))?;
        let (_, act) = finite_f32_list(b, "action", table, Some(a))?;
        let (_, next) = finite_f32_list(b, "next_obs", table, Some(o))?;
        let ep = primitive::<UInt64Type>(b, "episode", table)?;
        index.extend(ep.values(), primitive::<UInt32Type>(b, "t", table)?.values(), table)?;
        for r in 0..b.num_rows() {
            data.x.extend_from_slice(&obs.values()[r * o..(r + 1) * o]);
            data.x.extend_from_slice(&act.values()[r * a..(r + 1) * a]);
            let nx = &next.values()[r * o..(r + 1) * o];
            data.y.extend(predicted.iter().map(|&i| nx[i]));
            data.episode.push(ep.value(r));
        }
        data.rows += b.num_rows();
    }
    Ok(data)
}

/// Per column `d` of `rows` rows, the mean and standard deviation of `value(row, d)` (in f64);
/// a column whose standard deviation is below `floor` gets scale 1 (left unscaled).
pub(crate) fn mean_std(
    rows: usize,
    dims: usize,
    floor: f64,
    value: impl Fn(usize, usize) -> f64,
) -> (Vec<f32>, Vec<f32>) {
    let (mut sum, mut sq) = (vec![0f64; dims], vec![0f64; dims]);
    for r in 0..rows {
        for d in 0..dims {
            let v = value(r, d);
            sum[d] += v;
            sq[d] += v * v;
        }
    }
    let n = rows.max(1) as f64;
    let mean = sum.iter().map(|s| (s / n) as f32).collect();
    let std = (0..dims)
        .map(|d| {
            let sd = (sq[d] / n - (sum[d] / n).powi(2)).max(0.0).sqrt();
            if sd < floor { 1.0 } else { sd as f32 }
        })
        .collect();
    (mean, std)
}

/// Per output dim, the mean and standard deviation over the rows of the mean head's target:
/// `y - x[predicted]` with `residual`, else `y`. A dim whose target is constant (below 1e-8,
/// e.g. fingers that never move) keeps scale 1.
pub fn target_statistics(
    x: &[f32],
    y: &[f32],
    in_dim: usize,
    predicted: &[usize],
    residual: bool,
) -> (Vec<f32>, Vec<f32>) {
    let out_dim = predicted.len();
    let rows = y.len() / out_dim.max(1);
    mean_std(rows, out_dim, 1e-8, |r, d| {
        y[r * out_dim + d] as f64 - if residual { x[r * in_dim + predicted[d]] as f64 } else { 0.0 }
    })
}

/// Whether an episode is held out for validation: a seeded hash of its id, so the split is
/// by episode and stable under reordering.
pub fn is_validation_episode(episode: u64, fraction: f64, seed: u64) -> bool {
    validation_draw(episode, seed) <= fraction
}

/// The episode's seeded uniform draw in [0, 1) that [`is_validation_episode`] compares with
/// the fraction.
fn validation_draw(episode: u64, seed: u64) -> f64 {
    let h = crate::rng::episode_seed(seed ^ 0x76616c, episode);
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// The held-out episodes of `episodes`: those [`is_validation_episode`] picks, but at least
/// one and never all when there are two or more (a small dataset's draw can pick none: then
/// the episode with the lowest draw is held out; or all: then the highest draw trains).
pub fn validation_episodes(episodes: &[u64], fraction: f64, seed: u64) -> std::collections::HashSet<u64> {
    let distinct: std::collections::BTreeSet<u64> = episodes.iter().copied().collect();
    let mut held: std::collections::HashSet<u64> =
        distinct.iter().copied().filter(|&e| is_validation_episode(e, fraction, seed)).collect();
    let by_draw = |a: &&u64, b: &&u64| validation_draw(**a, seed).total_cmp(&validation_draw(**b, seed));
    if distinct.len() >= 2 {
        if held.is_empty() {
            held.extend(distinct.iter().min_by(by_draw).copied());
        } else if held.len() == distinct.len()
            && let Some(e) = distinct.iter().max_by(by_draw)
        {
            held.remove(e);
        }
    }
    held
}

fn tensor2d(v: &[f32], cols: usize, device: Device) -> Tensor {
    Tensor::from_slice(v).view([(v.len() / cols) as i64, cols as i64]).to_device(device)
}

/// Result of [`train`].
pub struct Trained {
    pub model: WorldModel,
    pub card: ModelCard,
}

/// Trains the world model on a transitions table and writes `model_dir` atomically.
///
/// The steps of the module doc, in order: the rows split by episode, the input (and target)
/// standardization from the training rows, a seeded orthogonal init, Adam on the Gaussian NLL
/// keeping the best-validation checkpoint, then the model directory with its card.
pub fn train(
    spec: &EnvSpec,
    data_dir: &Path,
    model_dir: &Path,
    cfg: &TrainSettings,
    device: Device,
    progress: bool,
) -> Result<Trained, ModelError> {
    let _lock = check_output(model_dir, OutputKind::Model, &[data_dir])?;
    check_settings(cfg)?;
    let started = std::time::Instant::now();
    let (manifest, data) = read_training_data(spec, data_dir)?;
    // Outputs: the predicted dims `D` of every entity, in spec order.
    let (predicted, ranges) = output_layout(spec);
    // Validation split by episode.
    let split = split_by_episode(
        &data,
        spec.obs_dim + spec.action_dim,
        predicted.len(),
        (cfg.val_fraction, cfg.seed),
        data_dir,
    )?;
    // `[s, a]` standardized with the training rows' mean and standard deviation (and the mean
    // head's targets, with `standardize_targets`).
    let scale = Standardization::fit(&split, &predicted, cfg);
    // `p(s'_D | s, a) = N(mu(s, a), diag v(s, a))`, orthogonal init from the seed.
    tch::manual_seed(cfg.seed as i64);
    let model = WorldModel::new(
        spec.obs_dim,
        spec.action_dim,
        &predicted,
        cfg.residual,
        &cfg.hidden,
        &scale.input_mean,
        &scale.input_std,
        device,
    )
    .with_output_scale(&scale.output_mean, &scale.output_std);
    // Adam on `gaussian_nll_rows`, mean over the batch; the best-validation checkpoint is kept.
    let best = fit(&model, &split, &ranges, cfg, device, progress)?;
    let card = write_model_dir(model_dir, &model.vs, |weights| {
        Ok(ModelCard {
            env: spec.name.clone(),
            env_hash: spec.content_hash(),
            data_hash: manifest.content_hash(),
            // The directory's name, not its path: the card is hashed into downstream tables,
            // and identical jobs in different directories must write identical tables.
            data: data_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            train: cfg.clone(),
            obs_dim: spec.obs_dim,
            action_dim: spec.action_dim,
            predicted,
            entities: ranges.clone(),
            input_mean: scale.input_mean,
            input_std: scale.input_std,
            output_mean: scale.output_mean,
            output_std: scale.output_std,
            train_rows: split.n_train,
            val_rows: split.n_val,
            best_step: best.step,
            val_nll: best.val_nll,
            val_nll_per_entity: ranges.iter().map(|r| r.0.clone()).zip(best.per_entity.iter().copied()).collect(),
            seconds: started.elapsed().as_secs_f64(),
            weights_sha256: crate::data::table::sha256_file(weights)?,
        })
    })?;
    Ok(Trained { model, card })
}

/// Checks the training settings, with messages naming the flag.
fn check_settings(cfg: &TrainSettings) -> Result<(), ModelError> {
    crate::ensure!(
        !(cfg.steps == 0
            || cfg.batch_size == 0
            || cfg.hidden.is_empty()
            || cfg.hidden.contains(&0)
            || cfg.eval_every == 0),
        ModelError::Config,
        "--steps, --batch-size, --eval-every and every --hidden width must be positive"
    );
    crate::ensure!(
        cfg.batch_size <= MAX_BATCH,
        ModelError::Config,
        "--batch-size {}: at most {MAX_BATCH}",
        cfg.batch_size
    );
    crate::ensure!(
        cfg.lr.is_finite() && cfg.lr > 0.0,
        ModelError::Config,
        "--lr is {}, expected a positive number",
        cfg.lr
    );
    crate::ensure!(
        (0.0..1.0).contains(&cfg.val_fraction) && cfg.val_fraction != 0.0,
        ModelError::Config,
        "validation fraction is {}, expected a number in (0, 1)",
        cfg.val_fraction
    );
    Ok(())
}

/// Reads and checks the transitions table at `data_dir` and turns it into model inputs and
/// targets ([`training_data`]).
pub(crate) fn read_training_data(spec: &EnvSpec, data_dir: &Path) -> Result<(Manifest, TrainingData), ModelError> {
    let (manifest, batches) = read_table(data_dir)?;
    manifest.check_table("transitions", data_dir)?;
    manifest.check_spec(spec, data_dir)?;
    let data = training_data(spec, &batches, data_dir)?;
    Ok((manifest, data))
}

/// The rows split by episode ([`validation_episodes`]): training and held-out validation
/// inputs `[s, a]` and targets, row-major.
pub(crate) struct Split {
    pub(crate) x_train: Vec<f32>,
    pub(crate) y_train: Vec<f32>,
    pub(crate) x_val: Vec<f32>,
    pub(crate) y_val: Vec<f32>,
    pub(crate) n_train: usize,
    pub(crate) n_val: usize,
    /// Widths of an input row (`obs_dim + action_dim`) and a target row (the predicted dims).
    pub(crate) in_dim: usize,
    pub(crate) out_dim: usize,
}

/// Splits the rows by episode; both sides must keep at least one row.
pub(crate) fn split_by_episode(
    data: &TrainingData,
    in_dim: usize,
    out_dim: usize,
    (val_fraction, seed): (f64, u64),
    data_dir: &Path,
) -> Result<Split, ModelError> {
    let held = validation_episodes(&data.episode, val_fraction, seed);
    let (mut xt, mut yt, mut xv, mut yv) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in 0..data.rows {
        let (x, y) = (&data.x[r * in_dim..(r + 1) * in_dim], &data.y[r * out_dim..(r + 1) * out_dim]);
        if held.contains(&data.episode[r]) {
            xv.extend_from_slice(x);
            yv.extend_from_slice(y);
        } else {
            xt.extend_from_slice(x);
            yt.extend_from_slice(y);
        }
    }
    let (n_train, n_val) = (xt.len() / in_dim, xv.len() / in_dim);
    crate::ensure!(
        n_train != 0 && n_val != 0,
        ModelError::Config,
        "{}: {} training and {} validation rows after the split by episode; need both (more episodes or another --val-fraction)",
        data_dir.display(),
        n_train,
        n_val
    );
    Ok(Split { x_train: xt, y_train: yt, x_val: xv, y_val: yv, n_train, n_val, in_dim, out_dim })
}

/// The standardization saved with the model: of the inputs `[s, a]`, and (with
/// [`TrainSettings::standardize_targets`]) of what the mean head learns.
struct Standardization {
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    /// Empty (identity) without target standardization.
    output_mean: Vec<f32>,
    output_std: Vec<f32>,
}

impl Standardization {
    /// Input statistics from the training rows: constant inputs (e.g. closed fingers in push)
    /// are left unscaled. Target statistics of `y - x[predicted]` with `residual`, else `y`
    /// ([`target_statistics`]).
    fn fit(split: &Split, predicted: &[usize], cfg: &TrainSettings) -> Standardization {
        let (xt, in_dim) = (&split.x_train, split.in_dim);
        let (input_mean, input_std) = mean_std(split.n_train, in_dim, 1e-6, |r, i| xt[r * in_dim + i] as f64);
        let (output_mean, output_std) = if cfg.standardize_targets {
            target_statistics(xt, &split.y_train, in_dim, predicted, cfg.residual)
        } else {
            (vec![], vec![])
        };
        Standardization { input_mean, input_std, output_mean, output_std }
    }
}

/// The best validation so far: the NLL summed over entities, per entity, and its step.
struct Best {
    val_nll: f64,
    per_entity: Vec<f64>,
    step: usize,
}

/// The standardized training and validation rows on the device.
struct Rows {
    x_train: Tensor,
    y_train: Tensor,
    x_val: Tensor,
    y_val: Tensor,
    n_train: usize,
    n_val: usize,
}

/// Adam (0.9, 0.999) on the Gaussian NLL, summed over dims and averaged over a uniformly drawn
/// batch; the learning rate follows the cosine decay when asked. Every `eval_every` steps (and
/// at the last) the validation NLL is computed and the best checkpoint kept; the model ends
/// with the best checkpoint's weights.
fn fit(
    model: &WorldModel,
    split: &Split,
    ranges: &[(String, usize, usize)],
    cfg: &TrainSettings,
    device: Device,
    progress: bool,
) -> Result<Best, ModelError> {
    let (in_dim, out_dim) = (split.in_dim, split.out_dim);
    let rows = Rows {
        x_train: model.standardize(&tensor2d(&split.x_train, in_dim, device)),
        y_train: tensor2d(&split.y_train, out_dim, device),
        x_val: model.standardize(&tensor2d(&split.x_val, in_dim, device)),
        y_val: tensor2d(&split.y_val, out_dim, device),
        n_train: split.n_train,
        n_val: split.n_val,
    };
    let mut opt = nn::Adam { beta1: 0.9, beta2: 0.999, wd: 0.0, eps: 1e-8, amsgrad: false }.build(&model.vs, cfg.lr)?;
    let bar = if progress { indicatif::ProgressBar::new(cfg.steps as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("train {bar:30} {pos}/{len} steps {msg}").expect("template"));
    let mut best = Best { val_nll: f64::INFINITY, per_entity: Vec::new(), step: 0 };
    let mut best_weights: Option<Vec<(String, Tensor)>> = None;
    let mut train_nll = 0.0;
    for step in 1..=cfg.steps {
        if cfg.cosine_lr {
            opt.set_lr(cosine_lr(cfg, step));
        }
        // `mean_batch sum_d 1/2 [(y - mu)^2 / v + ln v + ln 2pi]`, then one Adam step.
        let loss_value = train_step(model, &mut opt, &rows, cfg, device);
        if !loss_value.is_finite() {
            return Err(diverged(step, loss_value, cfg));
        }
        // The running train NLL shown on the progress bar.
        train_nll = 0.98 * train_nll + 0.02 * loss_value;
        // Validation NLL per entity; a lower sum is the new checkpoint.
        if step % cfg.eval_every == 0 || step == cfg.steps {
            let (val, per) = validation_nll(model, &rows, ranges);
            if !val.is_finite() {
                return Err(diverged(step, val, cfg));
            }
            if val < best.val_nll {
                best = Best { val_nll: val, per_entity: per, step };
                best_weights = Some(snapshot(model));
            }
            bar.set_message(format!(
                "train NLL {train_nll:.3}  val NLL {val:.3}  best {:.3} @ {}",
                best.val_nll, best.step
            ));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Keep the best-validation checkpoint.
    if let Some(saved) = &best_weights {
        restore(model, saved);
    }
    Ok(best)
}

/// The cosine decay to 0: `lr * 1/2 (1 + cos(pi (step - 1) / steps))`.
fn cosine_lr(cfg: &TrainSettings, step: usize) -> f64 {
    let progress = (step - 1) as f64 / cfg.steps as f64;
    cfg.lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// One gradient step on a batch of `batch_size` training rows drawn uniformly (with
/// replacement): loss `mean_batch gaussian_nll_rows(mu, v, y)`, gradients clipped to
/// `grad_clip` in norm when set. Returns the loss before the step.
fn train_step(model: &WorldModel, opt: &mut nn::Optimizer, rows: &Rows, cfg: &TrainSettings, device: Device) -> f64 {
    let idx = Tensor::randint(rows.n_train as i64, [cfg.batch_size as i64], (Kind::Int64, device));
    let (mu, v) = model.forward_std(&rows.x_train.index_select(0, &idx));
    let loss = gaussian_nll_rows(&mu, &v, &rows.y_train.index_select(0, &idx)).mean(Kind::Float);
    let loss_value = loss.double_value(&[]);
    if !loss_value.is_finite() {
        return loss_value;
    }
    match cfg.grad_clip {
        Some(c) => opt.backward_step_clip_norm(&loss, c),
        None => opt.backward_step(&loss),
    }
    loss_value
}

/// The validation NLL per entity (its dims' Gaussian NLL summed, averaged over the validation
/// rows) and their sum, in chunks of rows without gradients.
fn validation_nll(model: &WorldModel, rows: &Rows, ranges: &[(String, usize, usize)]) -> (f64, Vec<f64>) {
    let n_val = rows.n_val;
    tch::no_grad(|| {
        let mut total = vec![0f64; ranges.len()];
        let chunk = 16384i64;
        let mut start = 0i64;
        while start < n_val as i64 {
            let len = chunk.min(n_val as i64 - start);
            let (mu, v) = model.forward_std(&rows.x_val.narrow(0, start, len));
            let y = rows.y_val.narrow(0, start, len);
            for (j, (_, a, b)) in ranges.iter().enumerate() {
                let w = (*b - *a) as i64;
                let nll = gaussian_nll_rows(
                    &mu.narrow(1, *a as i64, w),
                    &v.narrow(1, *a as i64, w),
                    &y.narrow(1, *a as i64, w),
                );
                total[j] += nll.sum(Kind::Double).double_value(&[]);
            }
            start += len;
        }
        let per: Vec<f64> = total.iter().map(|t| t / n_val as f64).collect();
        (per.iter().sum(), per)
    })
}

/// A copy of the model's weights, sorted by name.
fn snapshot(model: &WorldModel) -> Vec<(String, Tensor)> {
    let mut vars: Vec<(String, Tensor)> =
        model.vs.variables().into_iter().map(|(k, t)| (k, t.detach().copy())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Copies a [`snapshot`] back into the model's weights.
fn restore(model: &WorldModel, saved: &[(String, Tensor)]) {
    let vars = model.vs.variables();
    tch::no_grad(|| {
        for (name, t) in saved {
            vars[name].shallow_clone().copy_(t);
        }
    });
}

/// Writes the model directory atomically: the weights, then the card `card` builds from the
/// saved weights file (it records their hash). Both architectures' directories (the Gaussian
/// MLP's and the entity transformer's) are written by this one function.
pub(crate) fn write_model_dir<C: Serialize>(
    model_dir: &Path,
    vs: &nn::VarStore,
    card: impl FnOnce(&Path) -> Result<C, ModelError>,
) -> Result<C, ModelError> {
    let staging = crate::data::output::Staging::dir(model_dir)?;
    let tmp = staging.as_path().to_path_buf();
    let weights = tmp.join(WEIGHTS);
    vs.save(&weights)?;
    let card = card(&weights)?;
    let card_path = tmp.join(CARD);
    std::fs::write(&card_path, serde_json::to_string_pretty(&card).expect("card serializes") + "\n")
        .map_err(|e| ModelError::Io { path: card_path.clone(), message: e.to_string() })?;
    crate::data::output::move_into_place(&tmp, model_dir, OutputKind::Model)?;
    staging.keep();
    Ok(card)
}

/// The largest `--batch-size`: far above any useful batch, below what exhausts memory.
pub const MAX_BATCH: usize = 1 << 22;

/// The error of a training run whose loss stopped being finite; nothing is written.
fn diverged(step: usize, loss: f64, cfg: &TrainSettings) -> ModelError {
    ModelError::Config(format!(
        "training diverged at step {step} (loss {loss}); nothing was written. Lower --lr (now {}) or set --grad-clip",
        cfg.lr
    ))
}

/// The default `--device` of the stage configs (serde's `default` needs a function).
pub fn cpu() -> Device {
    Device::Cpu
}

/// Parses `--device`: `cpu`, or `cuda` when libtorch sees a CUDA device.
pub fn parse_device(s: &str) -> Result<Device, String> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => Err("libtorch sees no CUDA device (see the README, CUDA mode)".into()),
        other => Err(format!("`{other}`, expected cpu or cuda")),
    }
}

/// Loads a model directory written by [`train`].
pub fn load(model_dir: &Path, device: Device) -> Result<(WorldModel, ModelCard), ModelError> {
    let arch = card_arch(model_dir)?;
    crate::ensure!(
        arch == GAUSSIAN,
        ModelError::Config,
        "{}: a `{arch}` model, which gives no likelihood and so no CAI; score it with `--scorer mask`, or train a Gaussian model (`caiac train-model` without `--arch`)",
        model_dir.display()
    );
    let card_path = model_dir.join(CARD);
    let text = std::fs::read_to_string(&card_path).map_err(|e| ModelError::Io {
        path: card_path.clone(),
        message: format!("{e}; is this a model directory written by `caiac train-model`?"),
    })?;
    let card: ModelCard = serde_json::from_str(&text)
        .map_err(|e| ModelError::Io { path: card_path.clone(), message: format!("not a model card: {e}") })?;
    if card.output_mean.len() != card.output_std.len()
        || !(card.output_mean.is_empty() || card.output_mean.len() == card.predicted.len())
    {
        return Err(ModelError::Io {
            path: card_path,
            message: format!(
                "output_mean and output_std have {} and {} entries, expected {} (one per predicted dim) or none",
                card.output_mean.len(),
                card.output_std.len(),
                card.predicted.len()
            ),
        });
    }
    let in_dim = card.obs_dim + card.action_dim;
    let bad_layout = card.input_mean.len() != in_dim
        || card.input_std.len() != in_dim
        || card.predicted.iter().any(|&i| i >= card.obs_dim)
        || card.entities.iter().any(|(_, lo, hi)| lo > hi || *hi > card.predicted.len())
        || card.train.hidden.is_empty()
        || card.train.hidden.contains(&0);
    if bad_layout {
        return Err(ModelError::Io {
            path: card_path,
            message: format!(
                "input_mean/input_std have {}/{} entries for {in_dim} inputs, or the predicted dims, entity ranges or hidden widths do not fit; the card is damaged, retrain the model",
                card.input_mean.len(),
                card.input_std.len()
            ),
        });
    }
    let mut model = WorldModel::new(
        card.obs_dim,
        card.action_dim,
        &card.predicted,
        card.train.residual,
        &card.train.hidden,
        &card.input_mean,
        &card.input_std,
        device,
    )
    .with_output_scale(&card.output_mean, &card.output_std);
    model.vs.load(model_dir.join(WEIGHTS))?;
    Ok((model, card))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn initial_variance_is_about_one() {
        let c = variance_offset();
        let v = (1.0 + c.exp()).ln() + 1e-8;
        assert!((v - 1.0).abs() < 1e-12, "{v}");
        let m = WorldModel::new(3, 2, &[0, 1, 2, 2], false, &[8, 8], &[0.0; 5], &[1.0; 5], Device::Cpu);
        let x = Tensor::zeros([2, 5], (Kind::Float, Device::Cpu));
        let (_, v) = m.forward_std(&x);
        // Zero input and zero biases: heads output z = 0, so v = softplus(c) + 1e-8 = 1.
        let got: Vec<f32> = Vec::try_from(&v.flatten(0, -1)).unwrap();
        assert!(got.iter().all(|&x| (x - 1.0).abs() < 1e-6), "{got:?}");
    }

    #[test]
    fn nll_matches_the_closed_form() {
        let mu = Tensor::from_slice(&[0.0f32, 1.0]).view([1, 2]);
        let v = Tensor::from_slice(&[1.0f32, 4.0]).view([1, 2]);
        let y = Tensor::from_slice(&[1.0f32, 3.0]).view([1, 2]);
        let got = gaussian_nll_rows(&mu, &v, &y).double_value(&[0]);
        let ln2pi = (2.0 * std::f64::consts::PI).ln();
        let want = 0.5 * (1.0 + 0.0 + ln2pi) + 0.5 * (4.0 / 4.0 + 4f64.ln() + ln2pi);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn target_statistics_are_those_of_the_change() {
        // Two rows of [s0, s1, a]; outputs predict s0 and s1. Changes: s0 +1 and +3, s1 0 and 0.
        let x = [1.0f32, 5.0, 0.0, 2.0, 5.0, 0.0];
        let y = [2.0f32, 5.0, 5.0, 5.0];
        let (m, sd) = target_statistics(&x, &y, 3, &[0, 1], true);
        assert_eq!(m, vec![2.0, 0.0]);
        // Constant change: scale 1, not 0.
        assert_eq!(sd, vec![1.0, 1.0]);
        let (m, sd) = target_statistics(&x, &y, 3, &[0, 1], false);
        assert_eq!(m, vec![3.5, 5.0]);
        assert!((sd[0] - 1.5).abs() < 1e-6 && sd[1] == 1.0, "{sd:?}");
    }

    #[test]
    fn output_scale_maps_the_mean_head_and_folds_into_its_weights() {
        let m = WorldModel::new(3, 1, &[0, 2], true, &[8], &[0.0; 4], &[1.0; 4], Device::Cpu)
            .with_output_scale(&[0.5, -1.0], &[0.01, 3.0]);
        let x = Tensor::from_slice(&[0.3f32, -0.7, 1.1, 0.4, -0.2, 0.9, 0.1, -1.0]).view([2, 4]);
        let (mu, _) = m.forward_std(&x);
        let h = m.hidden[0].forward(&x).relu();
        let raw = m.mean_head.forward(&h);
        let scale = Tensor::from_slice(&[0.01f32, 3.0]);
        let shift = Tensor::from_slice(&[0.5f32, -1.0]);
        let want = &raw * &scale + &shift + m.state_part(&x);
        assert!((&mu - &want).abs().max().double_value(&[]) < 1e-6);
        let (w, b) = m.mean_head_weights();
        let folded = h.matmul(&w.tr()) + b + m.state_part(&x);
        assert!((&mu - &folded).abs().max().double_value(&[]) < 1e-5);
    }

    #[test]
    fn validation_split_is_by_episode_and_seeded() {
        let held: Vec<u64> = (0..1000).filter(|&e| is_validation_episode(e, 0.1, 0)).collect();
        assert!((70..130).contains(&held.len()), "{}", held.len());
        assert_eq!(held, (0..1000).filter(|&e| is_validation_episode(e, 0.1, 0)).collect::<Vec<_>>());
    }

    #[test]
    fn the_validation_split_holds_out_at_least_one_episode_and_trains_on_one() {
        // 20 episodes with seed 0 drew no validation episode at fraction 0.1.
        let episodes: Vec<u64> = (0..20).flat_map(|e| std::iter::repeat_n(e, 5)).collect();
        for seed in 0..20 {
            let held = validation_episodes(&episodes, 0.1, seed);
            assert!(!held.is_empty() && held.len() < 20, "seed {seed}: {} held out", held.len());
            let all = validation_episodes(&episodes, 1.0, seed);
            assert_eq!(all.len(), 19, "seed {seed}: one episode still trains");
        }
        // Where the draw picks some, the split is exactly the draw.
        let many: Vec<u64> = (0..1000).collect();
        let drawn: std::collections::HashSet<u64> =
            many.iter().copied().filter(|&e| is_validation_episode(e, 0.1, 0)).collect();
        assert_eq!(validation_episodes(&many, 0.1, 0), drawn);
    }

    #[test]
    fn weights_are_orthogonal_and_biases_zero() {
        let m = WorldModel::new(6, 2, &[0, 1, 2], true, &[8], &[0.0; 8], &[1.0; 8], Device::Cpu);
        let w = &m.hidden[0].ws; // 8 x 8
        let wwt = w.matmul(&w.tr());
        let eye = Tensor::eye(8, (Kind::Float, Device::Cpu));
        assert!((wwt - eye).abs().max().double_value(&[]) < 1e-4);
        assert_eq!(m.hidden[0].bs.as_ref().unwrap().abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
}
