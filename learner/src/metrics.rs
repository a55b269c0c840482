//! `metrics.jsonl` in the run directory: one JSON object per evaluation, appended and flushed so
//! a crashed run keeps every line written before the crash.

use crate::agent::UpdateStats;
use apex_envs::EvalResult;
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Record {
    pub env_steps: u64,
    pub grad_steps: u64,
    pub aux_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub grad_steps_per_s: f64,
    /// Mean return of the deterministic evaluation episodes.
    pub eval_return: f64,
    pub eval_return_std: f64,
    /// Mean return of the training episodes finished since the last record.
    pub train_return: Option<f64>,
    pub episodes: u64,
    /// `srank_δ` of the critic's penultimate features on one batch.
    pub srank: usize,
    pub critic_loss: Option<f32>,
    pub actor_loss: Option<f32>,
    pub aux_loss: Option<f32>,
    pub alpha: Option<f32>,
    pub q_mean: Option<f32>,
}

impl Record {
    /// The record of one evaluation; rates are per second of `wall_s`, losses from the last
    /// update (`None` before any). `train_return` and `episodes` are the caller's to fill.
    pub fn new(
        env_steps: u64,
        grad_steps: u64,
        aux_steps: u64,
        wall_s: f64,
        result: &EvalResult,
        srank: usize,
        stats: Option<&UpdateStats>,
    ) -> Self {
        Self {
            env_steps,
            grad_steps,
            aux_steps,
            wall_s,
            env_steps_per_s: env_steps as f64 / wall_s.max(1e-9),
            grad_steps_per_s: grad_steps as f64 / wall_s.max(1e-9),
            eval_return: result.mean,
            eval_return_std: result.std,
            train_return: None,
            episodes: 0,
            srank,
            critic_loss: stats.map(|s| s.critic_loss),
            actor_loss: stats.and_then(|s| s.actor_loss),
            aux_loss: stats.and_then(|s| s.aux_loss),
            alpha: stats.and_then(|s| s.alpha),
            q_mean: stats.map(|s| s.q_mean),
        }
    }
}

pub struct MetricsWriter {
    out: File,
    /// Bytes of whole lines in the file.
    len: u64,
}

impl MetricsWriter {
    pub fn append(path: &Path) -> std::io::Result<Self> {
        let out = OpenOptions::new().create(true).append(true).open(path)?;
        let len = out.metadata()?.len();
        Ok(Self { out, len })
    }

    /// Appends one line, or nothing: a write that fails part way (a full disk) is cut back
    /// off, so the file never holds a broken line for later lines to follow.
    pub fn write(&mut self, record: &Record) -> std::io::Result<()> {
        let mut line = serde_json::to_vec(record)?;
        line.push(b'\n');
        match self.out.write_all(&line) {
            Ok(()) => {
                self.len += line.len() as u64;
                Ok(())
            }
            Err(e) => {
                let _ = self.out.set_len(self.len);
                Err(e)
            }
        }
    }
}

/// Reads every record of a `metrics.jsonl`.
pub fn read(path: &Path) -> std::io::Result<Vec<Record>> {
    std::fs::read_to_string(path)?
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(std::io::Error::other))
        .collect()
}
