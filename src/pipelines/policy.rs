//! The fine-tuned policy, as the official evaluation wrapper runs it: one call per
//! observation gives `test_chunk_size` actions (arm deltas + gripper), optionally averaged by
//! the uniform temporal ensemble.

use super::generate::{collect_steps, full_forward_in, greedy_decode_in, FullHandles, FullOut};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::models::moto_gpt::MotoGpt;
use std::path::Path;
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct PolicyOptions {
    /// Actions returned per call (test_chunk_size); `None` = all t·chunk predictions.
    pub chunk: Option<usize>,
    /// Mask-latent-motion probability at inference: 1 (official: one pass, no latent
    /// decoding) or 0 (greedy latent decoding of every step first).
    pub mlmp: u8,
    /// Map the gripper to ±1 by sign (CALVIN); raw otherwise (RT-1 / SIMPLER).
    pub binary_gripper: bool,
    pub temporal_ensemble: bool,
    pub kv_cache: bool,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            chunk: None,
            mlmp: 1,
            binary_gripper: false,
            temporal_ensemble: false,
            kv_cache: true,
        }
    }
}

/// Everything one policy call computed.
#[derive(Clone, Debug, Default)]
pub struct StepOut {
    /// (test_chunk, act_dim) actions as the wrapper returns them (or (1, act_dim) with the
    /// temporal ensemble).
    pub actions: Vec<Vec<f32>>,
    /// Raw head outputs (t·chunk, act_dim − 1) and (t·chunk, 1).
    pub arm: Vec<f32>,
    pub gripper: Vec<f32>,
    /// Latent ids decoded per step (MLMP 0), with the greedy logits.
    pub latent_ids: Vec<Vec<u32>>,
    pub latent_logits: Vec<Vec<f32>>,
    /// The ensemble average in f64 (temporal ensemble only).
    pub ensembled: Option<Vec<f64>>,
}

/// Uniform temporal ensemble state: every chunk's prediction for the current step, averaged.
struct Ensemble {
    k: usize,
    dim: usize,
    a: Vec<f64>,
    m: Vec<bool>,
}

impl Ensemble {
    fn new(k: usize, dim: usize) -> Self {
        Ensemble {
            k,
            dim,
            a: vec![0.0; k * k * dim],
            m: vec![false; k * k],
        }
    }
    /// The wrapper's update, literally: A[1:] = A[:-1]; A[:, :-1] = A[:, 1:] (same for M);
    /// M *= fliplr(triu(ones)) (row i keeps columns j ≤ K−1−i); A[0] = chunk, M[0] = true;
    /// returns Σᵢ A[i,0]·M[i,0] / Σᵢ M[i,0].
    fn push(&mut self, chunk: &[Vec<f32>]) -> Vec<f64> {
        let (k, d) = (self.k, self.dim);
        let at = |i: usize, j: usize| i * k + j;
        for i in (1..k).rev() {
            for j in 0..k {
                self.m[at(i, j)] = self.m[at(i - 1, j)];
                for c in 0..d {
                    self.a[at(i, j) * d + c] = self.a[at(i - 1, j) * d + c];
                }
            }
        }
        for i in 0..k {
            for j in 0..k.saturating_sub(1) {
                self.m[at(i, j)] = self.m[at(i, j + 1)];
                for c in 0..d {
                    self.a[at(i, j) * d + c] = self.a[at(i, j + 1) * d + c];
                }
            }
            for j in 0..k {
                if j + i > k - 1 {
                    self.m[at(i, j)] = false;
                }
            }
        }
        for (j, row) in chunk.iter().enumerate().take(k) {
            for (a, &v) in self.a[at(0, j) * d..][..d].iter_mut().zip(row) {
                *a = v as f64;
            }
            self.m[at(0, j)] = true;
        }
        let mut out = vec![0f64; d];
        let mut n = 0f64;
        for i in 0..k {
            if self.m[at(i, 0)] {
                n += 1.0;
                for (o, &a) in out.iter_mut().zip(&self.a[at(i, 0) * d..][..d]) {
                    *o += a;
                }
            }
        }
        out.iter_mut().for_each(|v| *v /= n);
        out
    }
}

/// Where a step's action outputs come from: the action rows decoding computed, or a full pass.
enum Actions {
    Rows(crate::gpu::ReadHandle, crate::gpu::ReadHandle),
    Full(FullHandles),
}

/// Per-episode state: the temporal-ensemble buffers, the episode's instruction and the actions
/// of the last call not yet taken.
#[derive(Default)]
pub struct Episode {
    ensemble: Option<Ensemble>,
    instruction: Option<String>,
    /// Actions of the last call not yet taken ([`Policy::select_action`]).
    pending: std::collections::VecDeque<Vec<f32>>,
}

/// One action of the evaluation loop.
#[derive(Clone, Debug, PartialEq)]
pub struct Selected {
    pub action: Vec<f32>,
    /// Whether this frame called the model (the chunk before it was used up).
    pub called: bool,
}

pub struct Policy {
    pub gpt: MotoGpt,
    pub opts: PolicyOptions,
    episode: Episode,
}

impl Policy {
    pub fn load(gpu: &Arc<Gpu>, dir: &Path, opts: PolicyOptions) -> Result<Self> {
        Self::new(MotoGpt::load(gpu, dir)?, opts)
    }

    pub fn new(gpt: MotoGpt, opts: PolicyOptions) -> Result<Self> {
        if !gpt.cfg.act_pred {
            return Err(Error::input("this is a pre-trained Moto-GPT without action queries; the policy needs a fine-tuned checkpoint (moto_gpt_finetuned_on_*)"));
        }
        if opts.mlmp > 1 {
            return Err(Error::input("--mlmp must be 0 or 1"));
        }
        let max = gpt.cfg.sequence_length * gpt.cfg.chunk_size;
        let k = opts.chunk.unwrap_or(max);
        if k == 0 || k > max {
            return Err(Error::input(format!(
                "--chunk must be in 1..={max} (sequence_length x chunk_size of this model)"
            )));
        }
        Ok(Policy {
            gpt,
            opts,
            episode: Episode::default(),
        })
    }

    /// Actions a model call predicts and keeps: `--chunk`, or sequence_length x chunk_size.
    pub fn chunk(&self) -> usize {
        self.opts
            .chunk
            .unwrap_or(self.gpt.cfg.sequence_length * self.gpt.cfg.chunk_size)
    }

    /// Rows of actions one call returns: the chunk, or 1 with the temporal ensemble (which
    /// averages the chunks into the current step's action). A client's action horizon (openpi's
    /// `ActionChunkBroker`) is this number.
    pub fn actions_per_call(&self) -> usize {
        if self.opts.temporal_ensemble {
            1
        } else {
            self.chunk()
        }
    }

    /// Runs one throwaway step so every pipeline of the step is built and compiled (the driver
    /// compiles a kernel at its first dispatch: lavapipe takes up to a second per kernel).
    pub fn warm_up(&self) -> Result<()> {
        self.warm_up_for(&["warm up"])
    }

    /// Like [`Policy::warm_up`], with one throwaway step per token count among `instructions`
    /// (their T5 features are cached on the way). The step's kernels depend on the sequence
    /// length, which the instruction's tokens set: a matmul's row tile follows its row count,
    /// so another length may need other kernels, several seconds each on lavapipe.
    pub fn warm_up_for(&self, instructions: &[&str]) -> Result<()> {
        let s = self.gpt.image_size();
        let frame = vec![0.0; 3 * s * s];
        let mut lengths = std::collections::HashSet::new();
        for ins in instructions {
            if lengths.insert(self.gpt.text.encode(ins)?.len()) {
                self.step_in(&mut Episode::default(), &frame, ins)?;
            }
        }
        Ok(())
    }

    /// Starts a new episode (clears the temporal ensemble).
    pub fn reset(&mut self) {
        self.episode = Episode::default();
    }

    /// One action per observation, as the official evaluation loops run a policy (and LeRobot's
    /// `select_action`): a call's chunk of actions serves this frame and the frames after it,
    /// one each, and the frame after the last of them calls again. With the temporal ensemble a
    /// call returns one action, so every frame calls.
    pub fn select_action(&mut self, frame: &[f32], instruction: &str) -> Result<Selected> {
        if self.episode.instruction.as_deref() != Some(instruction) {
            self.reset();
        }
        let called = self.episode.pending.is_empty();
        if called {
            let actions = self.step(frame, instruction)?.actions;
            self.episode.pending.extend(actions);
        }
        let action = self
            .episode
            .pending
            .pop_front()
            .ok_or_else(|| Error::Gpu("a policy call returned no action".into()))?;
        Ok(Selected { action, called })
    }

    /// One policy call on a normalized (3, S, S) frame, in the policy's own episode.
    pub fn step(&mut self, frame: &[f32], instruction: &str) -> Result<StepOut> {
        let mut ep = std::mem::take(&mut self.episode);
        let r = self.step_in(&mut ep, frame, instruction);
        self.episode = ep;
        r
    }

    /// One policy call in episode `ep` (a server keeps one per client). A new instruction starts
    /// a new episode.
    pub fn step_in(&self, ep: &mut Episode, frame: &[f32], instruction: &str) -> Result<StepOut> {
        if ep.instruction.as_deref() != Some(instruction) {
            *ep = Episode {
                instruction: Some(instruction.to_string()),
                ..Default::default()
            };
        }
        if self.opts.temporal_ensemble && ep.ensemble.is_none() {
            ep.ensemble = Some(Ensemble::new(self.chunk(), self.gpt.cfg.act_dim));
        }
        let g = &self.gpt;
        let (t, nl) = (g.cfg.sequence_length, g.cfg.per_latent_motion_len);
        let keep = self.opts.mlmp == 0;
        // One submission for the whole step: MAE and condition tokens, (MLMP 0) greedy latent
        // decoding of every step on the GPU, the forward whose action outputs are used.
        // MLMP 1 leaves the latent slots out: the action outputs do not depend on them.
        let zeros = g.upload_ids(&vec![0u32; t * nl])?;
        let mut gr = g.gpu.graph();
        let p = g.prepare_in(&mut gr, frame, instruction, keep, !keep)?;
        let mut out = StepOut::default();
        // With the KV cache, decoding computes every action query row on the way (see
        // greedy_decode_in): the action head reads those, no second pass over the sequence.
        let decoded = if keep {
            Some(greedy_decode_in(
                g,
                &mut gr,
                &p,
                &zeros,
                0..t,
                self.opts.kv_cache,
                self.opts.kv_cache,
            )?)
        } else {
            None
        };
        let actions = match decoded.as_ref().and_then(|d| d.action_rows.as_ref()) {
            Some(rows) => {
                let (arm, grip) = g.action_head(&mut gr, rows)?;
                Actions::Rows(gr.read(&arm), gr.read(&grip))
            }
            None => Actions::Full(full_forward_in(
                g,
                &mut gr,
                &p,
                decoded.as_ref().map_or(&zeros, |d| &d.ids),
                false,
            )?),
        };
        let hid = decoded.as_ref().map(|d| gr.read(&d.ids));
        let res = gr.submit()?;
        if let (Some(h), Some(d)) = (hid, &decoded) {
            for st in collect_steps(g, &res, h, &d.logits, 0..t) {
                out.latent_ids.push(st.ids);
                out.latent_logits.push(st.logits);
            }
        }
        let f = match actions {
            Actions::Rows(arm, grip) => FullOut {
                arm: res.f32(arm),
                gripper: res.f32(grip),
                ..Default::default()
            },
            Actions::Full(fh) => fh.collect(&res),
        };
        let arm_dim = g.cfg.act_dim - 1;
        let k = self.chunk();
        let mut chunk: Vec<Vec<f32>> = (0..k)
            .map(|i| {
                let mut a = f.arm[i * arm_dim..(i + 1) * arm_dim].to_vec();
                a.push(f.gripper[i]);
                a
            })
            .collect();
        let binarize = |v: f32| if v > 0.0 { 1.0 } else { -1.0 };
        if let Some(e) = &mut ep.ensemble {
            let mut avg = e.push(&chunk);
            if self.opts.binary_gripper {
                let last = avg.len() - 1;
                avg[last] = if avg[last] > 0.0 { 1.0 } else { -1.0 };
            }
            out.actions = vec![avg.iter().map(|&v| v as f32).collect()];
            out.ensembled = Some(avg);
        } else {
            if self.opts.binary_gripper {
                for a in &mut chunk {
                    let last = a.len() - 1;
                    a[last] = binarize(a[last]);
                }
            }
            out.actions = chunk;
        }
        out.arm = f.arm;
        out.gripper = f.gripper;
        Ok(out)
    }
}
