//! The entity transformer world model of the paper's baselines, CoDA and CoDA-action
//! (docs/METHOD.md section 12, "Attention masks"), and the influence mask read from its
//! attention.
//!
//! - **Tokens**: one per entity (its observation slice, in spec order) and one for the action,
//!   each standardized (the reference's `BatchNorm1d(affine=False)` in its inference form) and
//!   projected linearly to the width `W`.
//! - **Layers**: `L` post-norm encoder layers, as `torch.nn.TransformerEncoderLayer`:
//!   `x = LayerNorm(x + Attention(x))`, `x = LayerNorm(x + W2 relu(W1 x))`, with
//!   `Attention(x) = softmax(Q K^T / sqrt(d)) V` over the tokens, `H` heads of `d = W / H`.
//! - **Outputs**: each entity with predicted dims reads its own token out linearly, predicting
//!   the standardized change of its predicted dims, `(s'_D - s_D - m) / sigma`; loss: mean
//!   squared error (no variance: this model gives no likelihood, so no CAI).
//! - **Mask**: per sample, `M = A_1^T A_2^T ... A_L^T` (inputs x outputs), `A_l` layer `l`'s
//!   attention weights averaged over heads (queries x keys). `M[i, j]` sums, over every path of
//!   attention from input token `i` to output token `j`, the product of its weights; each
//!   output's column of `M` sums to 1. CoDA-action scores object `j` by `M[action, j]`.
//!
//! Reference settings (martius-lab/caiac, `causal_slr/modules/transformer.py`, the pick&lift
//! `dyna_transformer.yaml`): 5 layers, 1 head, width 128, feed-forward 128, no dropout, Adam
//! at 1e-3, batch 500, gradient clipping 5, 150k steps.

use crate::rng::Rng;
use crate::world_model::{self as wm, ModelError};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// The `arch` a transformer's model card names (Gaussian cards name none: [`wm::card_arch`]).
pub const ARCH: &str = "transformer";

/// The architecture: layers, heads, token width and feed-forward width. The flags of
/// `caiac train-model --arch transformer` and the keys of a job's `[baselines]` table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct TransformerShape {
    /// Encoder layers (transformer only).
    #[arg(long, default_value_t = TransformerShape::default().layers)]
    pub layers: usize,
    /// Attention heads per layer (transformer only; must divide --width).
    #[arg(long, default_value_t = TransformerShape::default().heads)]
    pub heads: usize,
    /// Token width (transformer only).
    #[arg(long, default_value_t = TransformerShape::default().width)]
    pub width: usize,
    /// Feed-forward width (transformer only).
    #[arg(long, default_value_t = TransformerShape::default().feed_forward)]
    pub feed_forward: usize,
}

impl Default for TransformerShape {
    /// The reference's pick&lift and push settings.
    fn default() -> Self {
        TransformerShape { layers: 5, heads: 1, width: 128, feed_forward: 128 }
    }
}

/// Where a token's values lie in the `[s, a]` input row, and where an output's lie in the
/// target row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenLayout {
    /// Per input token (entities in spec order, then the action): its name and input range.
    pub inputs: Vec<(String, std::ops::Range<usize>)>,
    /// Per output (entities with predicted dims, spec order): its input token, its input
    /// indices whose change it predicts, and its range in the target row.
    pub outputs: Vec<(usize, Vec<usize>, std::ops::Range<usize>)>,
}

impl TokenLayout {
    /// The spec's entities and action as tokens; the outputs are the entities' predicted
    /// dims in spec order (the Gaussian model's output order).
    pub fn for_spec(spec: &EnvSpec) -> TokenLayout {
        let mut inputs: Vec<(String, std::ops::Range<usize>)> =
            spec.entities.iter().map(|e| (e.name.clone(), e.obs.range())).collect();
        inputs.push(("action".into(), spec.obs_dim..spec.obs_dim + spec.action_dim));
        let mut outputs = Vec::new();
        let mut at = 0;
        for (token, e) in spec.entities.iter().enumerate() {
            let idx = e.predicted_indices();
            if !idx.is_empty() {
                outputs.push((token, idx.clone(), at..at + idx.len()));
                at += idx.len();
            }
        }
        TokenLayout { inputs, outputs }
    }

    /// Index of the action token.
    pub fn action_token(&self) -> usize {
        self.inputs.len() - 1
    }
}

/// One post-norm encoder layer.
struct EncoderLayer {
    qkv: nn::Linear,
    out: nn::Linear,
    norm1: nn::LayerNorm,
    ff1: nn::Linear,
    ff2: nn::Linear,
    norm2: nn::LayerNorm,
    heads: i64,
}

impl EncoderLayer {
    fn new(p: &nn::Path, shape: &TransformerShape) -> EncoderLayer {
        let (w, f) = (shape.width as i64, shape.feed_forward as i64);
        let lin = Default::default;
        EncoderLayer {
            qkv: nn::linear(p / "qkv", w, 3 * w, lin()),
            out: nn::linear(p / "out", w, w, lin()),
            norm1: nn::layer_norm(p / "norm1", vec![w], Default::default()),
            ff1: nn::linear(p / "ff1", w, f, lin()),
            ff2: nn::linear(p / "ff2", f, w, lin()),
            norm2: nn::layer_norm(p / "norm2", vec![w], Default::default()),
            heads: shape.heads as i64,
        }
    }

    /// `x`: `[B, S, W]`. Returns the layer's output and its attention weights averaged over
    /// heads, `[B, S (queries), S (keys)]`.
    fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let (b, s, w) = x.size3().expect("[batch, tokens, width]");
        let d = w / self.heads;
        // Q, K, V per head: [B, H, S, d].
        let split = |t: Tensor| t.view([b, s, self.heads, d]).transpose(1, 2);
        let qkv = x.apply(&self.qkv).chunk(3, -1);
        let (q, k, v) = (split(qkv[0].shallow_clone()), split(qkv[1].shallow_clone()), split(qkv[2].shallow_clone()));
        // softmax(Q K^T / sqrt(d)) over the keys.
        let attention = (q.matmul(&k.transpose(-2, -1)) / (d as f64).sqrt()).softmax(-1, Kind::Float);
        let heads = attention.matmul(&v).transpose(1, 2).contiguous().view([b, s, w]);
        let x = (x + heads.apply(&self.out)).apply(&self.norm1);
        let ff = x.apply(&self.ff1).relu().apply(&self.ff2);
        ((&x + ff).apply(&self.norm2), attention.mean_dim(1, false, Kind::Float))
    }
}

/// The network with its input and target standardization.
pub struct EntityTransformer {
    pub vs: nn::VarStore,
    pub layout: TokenLayout,
    pub shape: TransformerShape,
    in_proj: Vec<nn::Linear>,
    layers: Vec<EncoderLayer>,
    out_proj: Vec<nn::Linear>,
    input_mean: Tensor,
    input_std: Tensor,
    target_mean: Tensor,
    target_std: Tensor,
}

impl EntityTransformer {
    /// A freshly initialized network (tch's default init, seeded by `tch::manual_seed`) with
    /// the given standardization of the `[s, a]` rows and of the targets.
    pub fn new(
        layout: TokenLayout,
        shape: TransformerShape,
        input: (&[f32], &[f32]),
        target: (&[f32], &[f32]),
        device: Device,
    ) -> EntityTransformer {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let w = shape.width as i64;
        let in_proj = layout
            .inputs
            .iter()
            .enumerate()
            .map(|(i, (_, r))| nn::linear(&root / format!("in{i}"), r.len() as i64, w, Default::default()))
            .collect();
        let layers = (0..shape.layers).map(|l| EncoderLayer::new(&(&root / format!("layer{l}")), &shape)).collect();
        let out_proj = layout
            .outputs
            .iter()
            .enumerate()
            .map(|(o, (_, idx, _))| nn::linear(&root / format!("out{o}"), w, idx.len() as i64, Default::default()))
            .collect();
        let t = |v: &[f32]| Tensor::from_slice(v).to_device(device);
        EntityTransformer {
            vs,
            layout,
            shape,
            in_proj,
            layers,
            out_proj,
            input_mean: t(input.0),
            input_std: t(input.1),
            target_mean: t(target.0),
            target_std: t(target.1),
        }
    }

    /// The token embeddings `[B, S, W]` of raw `[s, a]` rows `[B, obs + action]`.
    fn embed(&self, x: &Tensor) -> Tensor {
        let z = (x - &self.input_mean) / &self.input_std;
        let tokens: Vec<Tensor> = self
            .layout
            .inputs
            .iter()
            .zip(&self.in_proj)
            .map(|((_, r), proj)| z.narrow(1, r.start as i64, r.len() as i64).apply(proj))
            .collect();
        Tensor::stack(&tokens, 1)
    }

    /// The standardized predicted changes `[B, targets]` and every layer's attention.
    fn forward_standardized(&self, x: &Tensor) -> (Tensor, Vec<Tensor>) {
        let mut h = self.embed(x);
        let mut attention = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (next, a) = layer.forward(&h);
            h = next;
            attention.push(a);
        }
        let outputs: Vec<Tensor> = self
            .layout
            .outputs
            .iter()
            .zip(&self.out_proj)
            .map(|((token, _, _), proj)| h.select(1, *token as i64).apply(proj))
            .collect();
        (Tensor::cat(&outputs, 1), attention)
    }

    /// The predicted next values of the predicted dims, `[B, targets]`: `s_D + m + sigma * out`.
    pub fn predict(&self, x: &Tensor) -> Tensor {
        let (out, _) = self.forward_standardized(x);
        self.current(x) + &self.target_mean + out * &self.target_std
    }

    /// `s_D`, the current values of the predicted dims, `[B, targets]`.
    fn current(&self, x: &Tensor) -> Tensor {
        let idx: Vec<i64> = self.layout.outputs.iter().flat_map(|(_, i, _)| i.iter().map(|&v| v as i64)).collect();
        x.index_select(1, &Tensor::from_slice(&idx).to_device(x.device()))
    }

    /// The influence mask `[B, inputs, outputs]`: the product of the layers' transposed
    /// attention weights, restricted to the output tokens (see the module doc).
    pub fn mask(&self, x: &Tensor) -> Tensor {
        let (_, attention) = self.forward_standardized(x);
        let mut joint: Option<Tensor> = None;
        for a in attention {
            let t = a.transpose(1, 2);
            joint = Some(match joint {
                None => t,
                Some(m) => m.bmm(&t),
            });
        }
        let joint = joint.expect("at least one layer");
        let tokens: Vec<i64> = self.layout.outputs.iter().map(|(t, _, _)| *t as i64).collect();
        joint.index_select(2, &Tensor::from_slice(&tokens).to_device(x.device()))
    }

    /// Mean squared error of the standardized change over a batch: the training loss.
    pub fn loss(&self, x: &Tensor, y: &Tensor) -> Tensor {
        let target = (y - self.current(x) - &self.target_mean) / &self.target_std;
        let (out, _) = self.forward_standardized(x);
        (out - target).square().mean(Kind::Float)
    }
}

/// How to fit: steps, batch, learning rate (cosine decay to 0), gradient clipping, seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitSettings {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub grad_clip: Option<f64>,
    pub seed: u64,
}

/// Per column of a row-major `rows x dims` array, its mean and standard deviation (1 where a
/// column is constant, so it is left unscaled).
pub fn column_stats(values: &[f32], dims: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = values.len() / dims.max(1);
    wm::mean_std(rows, dims, 1e-8, |r, d| f64::from(values[r * dims + d]))
}

/// Fits a fresh transformer on `[s, a]` rows `x` and next values of the predicted dims `y`
/// (row-major, as [`crate::world_model::TrainingData`] holds them): the standardization from
/// these rows, Adam (0.9, 0.999) on [`EntityTransformer::loss`] over batches drawn uniformly
/// with replacement, the learning rate decayed by a cosine to 0. Returns the model and the
/// loss of every step.
pub fn fit(
    layout: TokenLayout,
    shape: TransformerShape,
    x: &[f32],
    y: &[f32],
    settings: &FitSettings,
    device: Device,
    progress: bool,
) -> Result<(EntityTransformer, Vec<f64>), ModelError> {
    let in_dim = layout.inputs.last().map_or(0, |(_, r)| r.end);
    let out_dim = layout.outputs.last().map_or(0, |(_, _, r)| r.end);
    let rows = x.len() / in_dim.max(1);
    let input = column_stats(x, in_dim);
    // The targets' statistics: of the change `s'_D - s_D`.
    let idx: Vec<usize> = layout.outputs.iter().flat_map(|(_, i, _)| i.iter().copied()).collect();
    let change: Vec<f32> = (0..rows)
        .flat_map(|r| idx.iter().enumerate().map(move |(o, &i)| y[r * out_dim + o] - x[r * in_dim + i]))
        .collect();
    let target = column_stats(&change, out_dim);
    tch::manual_seed(settings.seed as i64);
    let model = EntityTransformer::new(layout, shape, (&input.0, &input.1), (&target.0, &target.1), device);
    let xt = Tensor::from_slice(x).view([rows as i64, in_dim as i64]).to_device(device);
    let yt = Tensor::from_slice(y).view([rows as i64, out_dim as i64]).to_device(device);
    let mut opt =
        nn::Adam { beta1: 0.9, beta2: 0.999, wd: 0.0, eps: 1e-8, amsgrad: false }.build(&model.vs, settings.lr)?;
    let mut rng = Rng::seed_from_u64(settings.seed ^ 0x7472_616e_7366_6f72);
    let mut losses = Vec::with_capacity(settings.steps);
    let bar =
        if progress { indicatif::ProgressBar::new(settings.steps as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "train-model (transformer) {bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  loss {msg}",
        )
        .expect("template"),
    );
    for step in 0..settings.steps {
        // Cosine decay of the learning rate to 0 over the run.
        opt.set_lr(settings.lr * 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / settings.steps as f64).cos()));
        let batch: Vec<i64> = (0..settings.batch_size).map(|_| rng.below(rows as u64) as i64).collect();
        let b = Tensor::from_slice(&batch).to_device(device);
        let loss = model.loss(&xt.index_select(0, &b), &yt.index_select(0, &b));
        opt.zero_grad();
        loss.backward();
        if let Some(c) = settings.grad_clip {
            opt.clip_grad_norm(c);
        }
        opt.step();
        let loss = loss.double_value(&[]);
        if !loss.is_finite() {
            return Err(ModelError::Config(format!(
                "training diverged at step {step} (loss {loss}); nothing was written. Lower --lr (now {})",
                settings.lr
            )));
        }
        losses.push(loss);
        if step % 100 == 0 {
            bar.set_message(format!("{loss:.4}"));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((model, losses))
}

/// Everything needed to rebuild and trust a trained transformer: the Gaussian card's
/// provenance fields, the layout, shape, fit settings and standardization.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TransformerCard {
    /// Always [`ARCH`].
    pub arch: String,
    pub env: String,
    pub env_hash: String,
    /// Content hash of the training table.
    pub data_hash: String,
    pub data: String,
    pub shape: TransformerShape,
    pub fit: FitSettings,
    /// Fraction of episodes held out for the validation error.
    pub val_fraction: f64,
    pub layout: TokenLayout,
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    pub target_mean: Vec<f32>,
    pub target_std: Vec<f32>,
    pub train_rows: usize,
    pub val_rows: usize,
    /// Mean training loss over the last 100 steps (standardized MSE).
    pub final_loss: f64,
    /// Standardized MSE on the held-out episodes, at the end of training.
    pub val_mse: f64,
    pub seconds: f64,
    /// SHA-256 of `model.safetensors`.
    pub weights_sha256: String,
}

impl TransformerCard {
    /// The model's identity in downstream tables (as [`wm::ModelCard::hash`]).
    pub fn hash(&self) -> String {
        wm::card_hash(self)
    }

    /// The entities (spec order): the input tokens before the action.
    pub fn entity_names(&self) -> Vec<String> {
        self.layout.inputs[..self.layout.action_token()].iter().map(|(n, _)| n.clone()).collect()
    }
}

/// How to train a transformer: its shape and fit, resolved from `caiac train-model`'s flags.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformerSettings {
    pub shape: TransformerShape,
    pub fit: FitSettings,
    pub val_fraction: f64,
}

impl TransformerSettings {
    /// The Gaussian model's config fields that both architectures share (steps, seed,
    /// validation fraction; learning rate and batch size when given), over the reference's
    /// transformer values (Adam at 1e-3, batch 500, gradient clipping 5).
    pub fn resolve(cfg: &wm::TrainConfig, shape: TransformerShape) -> TransformerSettings {
        TransformerSettings {
            shape,
            fit: FitSettings {
                steps: cfg.steps,
                batch_size: cfg.batch_size.unwrap_or(500),
                lr: cfg.lr.unwrap_or(1e-3),
                grad_clip: Some(5.0),
                seed: cfg.seed,
            },
            val_fraction: cfg.val_fraction,
        }
    }

    /// Checks the settings, naming the flag.
    fn check(&self) -> Result<(), ModelError> {
        let (s, f) = (&self.shape, &self.fit);
        crate::ensure!(
            f.steps != 0 && f.batch_size != 0 && f.batch_size <= wm::MAX_BATCH,
            ModelError::Config,
            "--steps and --batch-size must be positive (and the batch at most {})",
            wm::MAX_BATCH
        );
        crate::ensure!(
            s.layers != 0 && s.heads != 0 && s.width != 0 && s.feed_forward != 0 && s.width % s.heads == 0,
            ModelError::Config,
            "--layers {}, --heads {}, --width {}, --feed-forward {}: all positive, and the heads must divide the width",
            s.layers,
            s.heads,
            s.width,
            s.feed_forward
        );
        crate::ensure!(
            f.lr.is_finite() && f.lr > 0.0,
            ModelError::Config,
            "--lr is {}, expected a positive number",
            f.lr
        );
        crate::ensure!(
            self.val_fraction > 0.0 && self.val_fraction < 1.0,
            ModelError::Config,
            "validation fraction is {}, expected a number in (0, 1)",
            self.val_fraction
        );
        Ok(())
    }
}

/// Trains the entity transformer on a transitions table and writes `model_dir` atomically
/// (`card.json` with `arch = "transformer"` and `model.safetensors`): the rows split by
/// episode as the Gaussian model splits them, [`fit`] on the training rows, the standardized
/// MSE of the held-out episodes recorded in the card.
pub fn train(
    spec: &EnvSpec,
    data_dir: &Path,
    model_dir: &Path,
    settings: &TransformerSettings,
    device: Device,
    progress: bool,
) -> Result<TransformerCard, ModelError> {
    let _lock = crate::data::table::check_output(model_dir, crate::data::table::OutputKind::Model, &[data_dir])?;
    settings.check()?;
    let started = std::time::Instant::now();
    let (manifest, data) = wm::read_training_data(spec, data_dir)?;
    let layout = TokenLayout::for_spec(spec);
    let (in_dim, out_dim) = (spec.obs_dim + spec.action_dim, layout.outputs.last().map_or(0, |(_, _, r)| r.end));
    crate::ensure!(out_dim != 0, ModelError::Config, "env spec `{}` predicts no dims: nothing to train", spec.name);
    let split = wm::split_by_episode(&data, in_dim, out_dim, (settings.val_fraction, settings.fit.seed), data_dir)?;
    let (model, losses) =
        fit(layout.clone(), settings.shape, &split.x_train, &split.y_train, &settings.fit, device, progress)?;
    let val_mse = validation_mse(&model, &split.x_val, &split.y_val, in_dim, out_dim, device);
    let tail = &losses[losses.len().saturating_sub(100)..];
    let tensor_values = |t: &Tensor| Vec::<f32>::try_from(&t.to_device(Device::Cpu)).expect("f32 vector");
    wm::write_model_dir(model_dir, &model.vs, |weights| {
        Ok(TransformerCard {
            arch: ARCH.to_string(),
            env: spec.name.clone(),
            env_hash: spec.content_hash(),
            data_hash: manifest.content_hash(),
            data: data_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            shape: settings.shape,
            fit: settings.fit.clone(),
            val_fraction: settings.val_fraction,
            layout,
            input_mean: tensor_values(&model.input_mean),
            input_std: tensor_values(&model.input_std),
            target_mean: tensor_values(&model.target_mean),
            target_std: tensor_values(&model.target_std),
            train_rows: split.n_train,
            val_rows: split.n_val,
            final_loss: tail.iter().sum::<f64>() / tail.len().max(1) as f64,
            val_mse,
            seconds: started.elapsed().as_secs_f64(),
            weights_sha256: crate::data::table::sha256_file(weights)?,
        })
    })
}

/// The standardized MSE of held-out rows, in batches of 4096.
fn validation_mse(
    model: &EntityTransformer,
    x: &[f32],
    y: &[f32],
    in_dim: usize,
    out_dim: usize,
    device: Device,
) -> f64 {
    let rows = x.len() / in_dim;
    let (mut sum, mut n) = (0.0, 0usize);
    for start in (0..rows).step_by(4096) {
        let end = (start + 4096).min(rows);
        let xt = Tensor::from_slice(&x[start * in_dim..end * in_dim]).view([(end - start) as i64, in_dim as i64]);
        let yt = Tensor::from_slice(&y[start * out_dim..end * out_dim]).view([(end - start) as i64, out_dim as i64]);
        let loss = tch::no_grad(|| model.loss(&xt.to_device(device), &yt.to_device(device))).double_value(&[]);
        sum += loss * (end - start) as f64;
        n += end - start;
    }
    sum / n.max(1) as f64
}

/// Loads a model directory written by [`train`], checking its card against itself.
pub fn load(model_dir: &Path, device: Device) -> Result<(EntityTransformer, TransformerCard), ModelError> {
    let arch = wm::card_arch(model_dir)?;
    crate::ensure!(
        arch == ARCH,
        ModelError::Config,
        "{}: a `{arch}` model; `--scorer mask` reads the attention of a transformer (`caiac train-model --arch transformer`)",
        model_dir.display()
    );
    let card_path = model_dir.join(wm::CARD);
    let text = std::fs::read_to_string(&card_path)
        .map_err(|e| ModelError::Io { path: card_path.clone(), message: e.to_string() })?;
    let card: TransformerCard = serde_json::from_str(&text)
        .map_err(|e| ModelError::Io { path: card_path.clone(), message: format!("not a transformer card: {e}") })?;
    let in_dim = card.layout.inputs.last().map_or(0, |(_, r)| r.end);
    let out_dim = card.layout.outputs.last().map_or(0, |(_, _, r)| r.end);
    let bad = card.input_mean.len() != in_dim
        || card.input_std.len() != in_dim
        || card.target_mean.len() != out_dim
        || card.target_std.len() != out_dim
        || card
            .layout
            .outputs
            .iter()
            .any(|(t, idx, _)| *t >= card.layout.inputs.len() || idx.iter().any(|&i| i >= in_dim))
        || card.shape.heads == 0
        || !card.shape.width.is_multiple_of(card.shape.heads);
    if bad {
        return Err(ModelError::Io {
            path: card_path,
            message: "the standardization, layout or shape do not fit together; the card is damaged, retrain the model"
                .into(),
        });
    }
    let mut model = EntityTransformer::new(
        card.layout.clone(),
        card.shape,
        (&card.input_mean, &card.input_std),
        (&card.target_mean, &card.target_std),
        device,
    );
    model.vs.load(model_dir.join(wm::WEIGHTS))?;
    Ok((model, card))
}

/// The reference's mask thresholds for the baselines (martius-lab/caiac): CoDA binarizes the
/// mask at `coda`, CoDA-action thresholds the action's entry at `coda_action`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaskThresholds {
    pub coda: f64,
    pub coda_action: f64,
}

impl MaskThresholds {
    /// By task, as the reference sets them: pick&lift 0.15 (CoDA) and 0.2 (CoDA-action),
    /// push 0.2 for both, the kitchen 0.3 for both; other specs take push's.
    pub fn reference(spec: &EnvSpec) -> MaskThresholds {
        match spec.simulator.as_ref().map(|s| (s.scene.as_str(), s.task.as_str())) {
            Some(("franka_kitchen", _)) => MaskThresholds { coda: 0.3, coda_action: 0.3 },
            Some((_, "picklift")) => MaskThresholds { coda: 0.15, coda_action: 0.2 },
            _ => MaskThresholds { coda: 0.2, coda_action: 0.2 },
        }
    }
}

/// Per row of `[s, a]` inputs, what the mask gives the influence table, per entity (spec
/// order, the input tokens before the action): `M[action, j]` (CoDA-action's score; 0 for an
/// entity without predicted dims, which is no output) and the bitmask of the input tokens in
/// its weakly connected component of the graph `i -> j` where `M[i, j] > coda` (CoDA's
/// components; bit `i` is input token `i`, the action the last).
pub struct MaskRows {
    /// `rows x entities`, row-major.
    pub action_entry: Vec<f32>,
    /// `rows x entities`, row-major.
    pub component: Vec<u64>,
}

/// Computes [`MaskRows`] for `rows` inputs in batches of `batch` rows.
pub fn mask_rows(model: &EntityTransformer, x: &[f32], batch: usize, coda: f64, device: Device) -> MaskRows {
    let in_dim = model.layout.inputs.last().map_or(0, |(_, r)| r.end);
    let rows = x.len() / in_dim.max(1);
    let (n_in, n_out) = (model.layout.inputs.len(), model.layout.outputs.len());
    let action = model.layout.action_token();
    let out_tokens: Vec<usize> = model.layout.outputs.iter().map(|(t, _, _)| *t).collect();
    // Per entity token, its output's index (None without predicted dims).
    let output_of: Vec<Option<usize>> = (0..action).map(|t| out_tokens.iter().position(|&o| o == t)).collect();
    let mut out =
        MaskRows { action_entry: Vec::with_capacity(rows * action), component: Vec::with_capacity(rows * action) };
    for start in (0..rows).step_by(batch.max(1)) {
        let end = (start + batch.max(1)).min(rows);
        let xt = Tensor::from_slice(&x[start * in_dim..end * in_dim]).view([(end - start) as i64, in_dim as i64]);
        let m = tch::no_grad(|| model.mask(&xt.to_device(device))).to_device(Device::Cpu).contiguous();
        let m: Vec<f32> = Vec::try_from(&m.flatten(0, -1)).expect("f32 mask");
        for r in 0..end - start {
            let sample = &m[r * n_in * n_out..(r + 1) * n_in * n_out];
            out.action_entry.extend(output_of.iter().map(|o| o.map_or(0.0, |o| sample[action * n_out + o])));
            let labels = components(sample, n_in, &out_tokens, coda as f32);
            out.component.extend_from_slice(&labels[..action]);
        }
    }
    out
}

/// The weakly connected components of one sample's binarized mask (`n_in x outputs`, entry
/// `(i, o)` an edge from input token `i` to output token `out_tokens[o]`): per input token,
/// the bitmask of the tokens in its component.
pub fn components(mask: &[f32], n_in: usize, out_tokens: &[usize], threshold: f32) -> Vec<u64> {
    let mut parent: Vec<usize> = (0..n_in).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let n_out = out_tokens.len();
    for i in 0..n_in {
        for (o, &j) in out_tokens.iter().enumerate() {
            if mask[i * n_out + o] > threshold {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j));
                parent[a] = b;
            }
        }
    }
    let roots: Vec<usize> = (0..n_in).map(|i| root(&mut parent, i)).collect();
    (0..n_in).map(|i| (0..n_in).filter(|&k| roots[k] == roots[i]).fold(0u64, |m, k| m | (1 << k))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A toy world: an agent (2 dims) that the action moves, object `a` (1 dim) that follows
    /// the agent's first dim, object `b` (1 dim) that drifts on its own.
    fn toy(rows: usize, seed: u64) -> (TokenLayout, Vec<f32>, Vec<f32>) {
        let layout = TokenLayout {
            inputs: vec![("agent".into(), 0..2), ("a".into(), 2..3), ("b".into(), 3..4), ("action".into(), 4..6)],
            outputs: vec![(0, vec![0, 1], 0..2), (1, vec![2], 2..3), (2, vec![3], 3..4)],
        };
        let mut rng = Rng::seed_from_u64(seed);
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for _ in 0..rows {
            let s: Vec<f32> = (0..4).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            let a: Vec<f32> = (0..2).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
            x.extend(&s);
            x.extend(&a);
            y.extend([s[0] + 0.1 * a[0], s[1] + 0.1 * a[1], s[2] + 0.5 * (s[0] - s[2]), s[3] + 0.05]);
        }
        (layout, x, y)
    }

    #[test]
    fn the_mask_is_a_product_of_attention_and_each_output_column_sums_to_one() {
        let (layout, x, y) = toy(64, 1);
        let shape = TransformerShape { layers: 3, heads: 2, width: 16, feed_forward: 16 };
        let settings = FitSettings { steps: 5, batch_size: 16, lr: 1e-3, grad_clip: Some(5.0), seed: 0 };
        let (model, _) = fit(layout, shape, &x, &y, &settings, Device::Cpu, false).unwrap();
        let xt = Tensor::from_slice(&x).view([64, 6]);
        let mask = tch::no_grad(|| model.mask(&xt));
        assert_eq!(mask.size(), [64, 4, 3]);
        let sums = mask.sum_dim_intlist(1, false, Kind::Float);
        let err = (sums - 1.0).abs().max().double_value(&[]);
        assert!(err < 1e-5, "columns sum to 1 within {err}");
        assert!(mask.min().double_value(&[]) >= 0.0);
        // One layer: the mask is that layer's attention, transposed, at the output tokens.
        let one = TransformerShape { layers: 1, ..shape };
        let (layout, x, y) = toy(8, 2);
        let (m1, _) = fit(layout, one, &x, &y, &FitSettings { steps: 1, ..settings }, Device::Cpu, false).unwrap();
        let xt = Tensor::from_slice(&x).view([8, 6]);
        let (_, att) = tch::no_grad(|| m1.forward_standardized(&xt));
        let want = att[0].transpose(1, 2).narrow(2, 0, 3);
        let got = tch::no_grad(|| m1.mask(&xt));
        assert!((got - want).abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn fitting_learns_the_toy_dynamics() {
        let (layout, x, y) = toy(2000, 3);
        let shape = TransformerShape { layers: 2, heads: 1, width: 32, feed_forward: 32 };
        let settings = FitSettings { steps: 400, batch_size: 128, lr: 3e-3, grad_clip: Some(5.0), seed: 0 };
        let (model, losses) = fit(layout, shape, &x, &y, &settings, Device::Cpu, false).unwrap();
        let first: f64 = losses[..20].iter().sum::<f64>() / 20.0;
        let last: f64 = losses[losses.len() - 20..].iter().sum::<f64>() / 20.0;
        assert!(last < 0.2 * first, "standardized MSE from {first} to {last}");
        // Held-out rows: object a's predicted next value is within 0.1 of the truth.
        let (_, xv, yv) = toy(200, 4);
        let pred = tch::no_grad(|| model.predict(&Tensor::from_slice(&xv).view([200, 6])));
        let truth = Tensor::from_slice(&yv).view([200, 4]);
        let err = (pred.select(1, 2) - truth.select(1, 2)).abs().mean(Kind::Float).double_value(&[]);
        assert!(err < 0.1, "object a's mean absolute error {err}");
    }

    #[test]
    fn components_are_weakly_connected_over_inputs_with_the_action_a_node() {
        // Inputs agent 0, a 1, b 2, action 3; outputs agent, a, b (tokens 0, 1, 2).
        // Edges above 0.3: action -> agent, agent -> a; b only to itself.
        #[rustfmt::skip]
        let mask = [
            0.5, 0.4, 0.0, // from agent
            0.1, 0.6, 0.0, // from a
            0.0, 0.0, 0.9, // from b
            0.4, 0.0, 0.1, // from action
        ];
        let c = components(&mask, 4, &[0, 1, 2], 0.3);
        assert_eq!(c, vec![0b1011, 0b1011, 0b0100, 0b1011]);
        // Above 0.45 the agent -> a edge is gone: the action stays with the agent only.
        let c = components(&mask, 4, &[0, 1, 2], 0.45);
        assert_eq!(c, vec![0b0001, 0b0010, 0b0100, 0b1000]);
    }
}
