//! Training windows: for frame t, the current images, the future frame t+K (the vision
//! instruction of pre-training, clipped to the episode's end), the action chunk of T steps
//! with a padding mask, and the recent proprioception — normalised from `stats.json`.
//!
//! The chunk is the paper's a_{t+1..t+T}: the T commands issued from frame t on, i.e. rows
//! t..t+T-1 of the action feature, since LeRobot stores each action at the frame it was
//! issued. Steps past the episode's end repeat its last action and are marked as padding.

use crate::error::{DataError, Result};
use crate::reader::LeRobotDataset;
use crate::stats::FeatureStats;

/// How features are normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NormMode {
    /// (x - mean) / std.
    #[default]
    MeanStd,
    /// Min/max to [-1, 1].
    MinMax,
    /// Raw values.
    Identity,
}

/// Per-dimension affine normalisation of one feature.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// Subtracted first.
    pub shift: Vec<f32>,
    /// Then divided by.
    pub scale: Vec<f32>,
}

impl Normalizer {
    /// The identity on `dim` values.
    pub fn identity(dim: usize) -> Self {
        Self { shift: vec![0.0; dim], scale: vec![1.0; dim] }
    }

    /// From a feature's statistics (`dim` values); near-constant dimensions get scale 1.
    /// Statistics of another length are an error (`meta/stats.json` is validated on load, so
    /// this only meets columns info.json does not describe).
    pub fn from_stats(stats: &FeatureStats, dim: usize, mode: NormMode) -> Result<Self, String> {
        let s = stats;
        if [&s.mean, &s.std, &s.min, &s.max].iter().any(|v| v.len() != dim) {
            return Err(format!(
                "statistics of {} values (mean) / {} (std) / {} (min) / {} (max) for a feature of {dim}",
                s.mean.len(),
                s.std.len(),
                s.min.len(),
                s.max.len()
            ));
        }
        let eps = 1e-6;
        Ok(match mode {
            NormMode::Identity => Self::identity(dim),
            NormMode::MeanStd => Self {
                shift: s.mean.iter().map(|&m| m as f32).collect(),
                scale: s.std.iter().map(|&v| if v > eps { v as f32 } else { 1.0 }).collect(),
            },
            NormMode::MinMax => Self {
                shift: s.min.iter().zip(&s.max).map(|(a, b)| ((a + b) / 2.0) as f32).collect(),
                scale: s
                    .min
                    .iter()
                    .zip(&s.max)
                    .map(|(a, b)| if b - a > eps { ((b - a) / 2.0) as f32 } else { 1.0 })
                    .collect(),
            },
        })
    }

    /// Normalises one row in place.
    pub fn apply(&self, row: &mut [f32]) {
        for (i, v) in row.iter_mut().enumerate() {
            *v = (*v - self.shift[i]) / self.scale[i];
        }
    }

    /// Inverse of [`Normalizer::apply`].
    pub fn invert(&self, row: &mut [f32]) {
        for (i, v) in row.iter_mut().enumerate() {
            *v = *v * self.scale[i] + self.shift[i];
        }
    }
}

/// What a window contains.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowConfig {
    /// K: frames between the current and the future (instruction) frame.
    pub future_offset: usize,
    /// T: steps in the action chunk.
    pub chunk: usize,
    /// Frames of proprioception history (1 = current only).
    pub history: usize,
    /// Action feature.
    pub action_key: String,
    /// Proprioception features, concatenated in this order.
    pub state_keys: Vec<String>,
    /// Normalisation of actions and proprioception.
    pub norm: NormMode,
}

impl Default for WindowConfig {
    fn default() -> Self {
        Self {
            future_offset: 30,
            chunk: 20,
            history: 2,
            action_key: "action".into(),
            state_keys: vec!["observation.state".into()],
            norm: NormMode::MeanStd,
        }
    }
}

/// One sample's non-image part; frames are looked up by row in a [`crate::frames::FrameStore`].
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Dataset row of the current frame t.
    pub row: usize,
    /// Row of the future frame t+K (clipped to the episode's last frame).
    pub future_row: usize,
    /// `[chunk, action_dim]`, normalised.
    pub actions: Vec<f32>,
    /// `[chunk]`: true where the step is past the episode's end.
    pub action_pad: Vec<bool>,
    /// `[history, state_dim]`, oldest first, normalised (repeats the first frame at the start).
    pub proprio: Vec<f32>,
    /// `[history]`: true where the frame precedes the episode.
    pub proprio_pad: Vec<bool>,
}

/// Builds windows over one dataset.
pub struct WindowSampler<'a> {
    ds: &'a LeRobotDataset,
    /// The configuration.
    pub config: WindowConfig,
    actions: (&'a [f32], usize),
    states: Vec<(&'a [f32], usize)>,
    /// Normaliser of the action feature.
    pub action_norm: Normalizer,
    /// Normalisers of the proprioception features.
    pub state_norms: Vec<Normalizer>,
}

impl<'a> WindowSampler<'a> {
    /// Checks the features exist and prepares the normalisers.
    pub fn new(ds: &'a LeRobotDataset, config: WindowConfig) -> Result<Self> {
        if config.chunk == 0 || config.history == 0 {
            return Err(DataError::Usage("chunk and history must be at least 1".into()));
        }
        let get = |k: &str| {
            ds.vector(k).ok_or_else(|| {
                DataError::Usage(format!(
                    "feature '{k}' is not a float feature of {}",
                    ds.root.display()
                ))
            })
        };
        let actions = get(&config.action_key)?;
        let states = config.state_keys.iter().map(|k| get(k)).collect::<Result<Vec<_>>>()?;
        // Normalising needs the statistics: a dataset without them is refused, not read raw.
        let norm = |key: &str, dim: usize| -> Result<Normalizer> {
            if config.norm == NormMode::Identity {
                return Ok(Normalizer::identity(dim));
            }
            let stats = ds.feature_stats(key)?;
            Normalizer::from_stats(stats, dim, config.norm).map_err(|e| {
                DataError::invalid(
                    &ds.root.join("meta/stats.json"),
                    format!("feature '{key}': {e}"),
                )
            })
        };
        let action_norm = norm(&config.action_key, actions.1)?;
        let state_norms = config
            .state_keys
            .iter()
            .zip(&states)
            .map(|(k, s)| norm(k, s.1))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { ds, config, actions, states, action_norm, state_norms })
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.actions.1
    }

    /// Proprioception dimension (all state features together).
    pub fn state_dim(&self) -> usize {
        self.states.iter().map(|s| s.1).sum()
    }

    /// The window at dataset row `row`.
    pub fn window(&self, row: usize) -> Window {
        let e = &self.ds.episodes[self.ds.episode_of(row)];
        let last = e.to_index - 1;
        let future_row = (row + self.config.future_offset).min(last);
        let (a, ad) = self.actions;
        let mut actions = Vec::with_capacity(self.config.chunk * ad);
        let mut action_pad = Vec::with_capacity(self.config.chunk);
        for k in 0..self.config.chunk {
            let r = row + k;
            let pad = r > last;
            let r = r.min(last);
            let start = actions.len();
            actions.extend_from_slice(&a[r * ad..(r + 1) * ad]);
            self.action_norm.apply(&mut actions[start..]);
            action_pad.push(pad);
        }
        let sd = self.state_dim();
        let mut proprio = Vec::with_capacity(self.config.history * sd);
        let mut proprio_pad = Vec::with_capacity(self.config.history);
        for h in 0..self.config.history {
            let back = self.config.history - 1 - h;
            let pad = row < e.from_index + back;
            let r = if pad { e.from_index } else { row - back };
            for ((v, d), norm) in self.states.iter().zip(&self.state_norms) {
                let start = proprio.len();
                proprio.extend_from_slice(&v[r * d..(r + 1) * d]);
                norm.apply(&mut proprio[start..]);
            }
            proprio_pad.push(pad);
        }
        Window { row, future_row, actions, action_pad, proprio, proprio_pad }
    }
}
