//! Every size and constant of a model config checked before anything is allocated from it:
//! `moto convert` checks what it read from `config.yaml`, loading checks `config.json` (which a
//! user may have edited), with the same errors. Sizes have bounds as well as consistency, so that
//! no edited number can become a division by zero, an overflow or a huge allocation; the bounds
//! are far above the released models'.

use super::*;

/// Widths (hidden sizes, MLP widths, feature sizes).
const MAX_WIDTH: usize = 1 << 16;
const MAX_LAYERS: usize = 1024;
/// Image sides and patch sizes, in pixels.
const MAX_IMAGE: usize = 4096;
/// Counts of queries, steps, chunk rows, relative-position buckets.
const MAX_COUNT: usize = 4096;
const MAX_VOCAB: usize = 1 << 22;
const MAX_POSITIONS: usize = 1 << 16;
/// Motion token ids are stored as u8.
const MAX_CODES: usize = 256;

/// Collects every problem, so that one error lists them all.
struct Problems(Vec<String>);

impl Problems {
    fn size(&mut self, name: &str, v: usize, max: usize) -> bool {
        let ok = (1..=max).contains(&v);
        if !ok {
            self.0.push(format!("{name} = {v} is outside 1..={max}"));
        }
        ok
    }
    fn that(&mut self, ok: bool, msg: impl FnOnce() -> String) {
        if !ok {
            self.0.push(msg());
        }
    }
    fn eps(&mut self, name: &str, v: f64) {
        self.that(v > 0.0 && v < 1.0, || {
            format!("{name} = {v} is outside (0, 1)")
        });
    }

    fn vit(&mut self, what: &str, v: &VitStack) {
        let hidden = self.size(&format!("{what}.hidden"), v.hidden, MAX_WIDTH);
        self.size(&format!("{what}.layers"), v.layers, MAX_LAYERS);
        self.size(&format!("{what}.intermediate"), v.intermediate, MAX_WIDTH);
        if self.size(&format!("{what}.heads"), v.heads, MAX_WIDTH) && hidden {
            self.that(v.hidden.is_multiple_of(v.heads), || {
                format!(
                    "{what}: hidden size {} is not divisible by {} heads",
                    v.hidden, v.heads
                )
            });
        }
        self.eps(&format!("{what}.eps"), v.eps);
        self.that(
            ["gelu", "gelu_new", "relu"].contains(&v.act.as_str()),
            || format!("{what}: activation `{}` is not supported", v.act),
        );
    }

    fn mae(&mut self, what: &str, m: &MaeConfig) {
        self.vit(&format!("{what}.vit"), &m.vit);
        let image = self.size(&format!("{what}.image_size"), m.image_size, MAX_IMAGE);
        let patch = self.size(&format!("{what}.patch_size"), m.patch_size, MAX_IMAGE);
        if image && patch {
            self.that(m.image_size.is_multiple_of(m.patch_size), || {
                format!(
                    "{what}: image_size {} is not a multiple of patch_size {}",
                    m.image_size, m.patch_size
                )
            });
        }
        self.that(m.channels == 3, || {
            format!(
                "{what}.channels = {} (only RGB, 3, is supported)",
                m.channels
            )
        });
    }

    fn preprocess(&mut self, p: &Preprocess, image_size: usize) {
        self.that(p.size == image_size, || {
            format!(
                "preprocess.size {} differs from the encoder's image_size {image_size}",
                p.size
            )
        });
        self.that(p.mean.iter().all(|m| m.is_finite()), || {
            format!("preprocess.mean {:?} is not finite", p.mean)
        });
        self.that(p.std.iter().all(|s| s.is_finite() && *s > 0.0), || {
            format!("preprocess.std {:?} must be positive and finite", p.std)
        });
    }

    fn tokenizer(&mut self, c: &TokenizerConfig) {
        self.mae("mae", &c.mae);
        self.preprocess(&c.preprocess, c.mae.image_size);
        let mf = &c.m_former;
        self.vit("m_former.vit", &mf.vit);
        self.size("m_former.query_num", mf.query_num, MAX_COUNT);
        self.size("m_former.input_hidden", mf.input_hidden, MAX_WIDTH);
        self.size("m_former.num_patches", mf.num_patches, MAX_POSITIONS);
        if self.0.is_empty() {
            self.that(mf.input_hidden == c.mae.vit.hidden && mf.num_patches == c.mae.num_patches() + 1, || {
                format!(
                    "the MAE does not fit this tokenizer: M-Former expects {} tokens of width {}, the MAE gives {} of width {}",
                    mf.num_patches,
                    mf.input_hidden,
                    c.mae.num_patches() + 1,
                    c.mae.vit.hidden
                )
            });
        }
        self.size("codebook_size", c.codebook_size, MAX_CODES);
        self.size("codebook_dim", c.codebook_dim, MAX_WIDTH);
        let d = &c.decoder;
        self.vit("decoder.vit", &d.vit);
        self.that(d.query_num == mf.query_num, || {
            format!(
                "decoder.query_num {} differs from m_former.query_num {}",
                d.query_num, mf.query_num
            )
        });
        let (image, patch) = (
            self.size("decoder.image_size", d.image_size, MAX_IMAGE),
            self.size("decoder.patch_size", d.patch_size, MAX_IMAGE),
        );
        if image && patch {
            let g = d.image_size / d.patch_size;
            self.that(d.num_patches == g * g && d.encoder_stride == d.patch_size && d.image_size == c.mae.image_size && d.image_size.is_multiple_of(d.patch_size), || {
                "decoder image_size / patch_size / num_patches / encoder_stride are inconsistent with each other or with the MAE".into()
            });
        }
        self.that(d.channels == 3, || {
            format!(
                "decoder.channels = {} (only RGB, 3, is supported)",
                d.channels
            )
        });
    }

    fn gpt(&mut self, c: &MotoGptConfig) {
        self.mae("mae", &c.mae);
        self.preprocess(&c.preprocess, c.mae.image_size);
        let t = &c.t5;
        for (name, v, max) in [
            ("t5.d_model", t.d_model, MAX_WIDTH),
            ("t5.d_kv", t.d_kv, MAX_WIDTH),
            ("t5.d_ff", t.d_ff, MAX_WIDTH),
            ("t5.heads", t.heads, MAX_WIDTH),
            ("t5.layers", t.layers, MAX_LAYERS),
            ("t5.vocab", t.vocab, MAX_VOCAB),
            ("t5.buckets", t.buckets, MAX_COUNT),
            ("t5.max_distance", t.max_distance, MAX_POSITIONS),
        ] {
            self.size(name, v, max);
        }
        self.eps("t5.eps", t.eps);
        self.that(t.feed_forward_proj == "relu", || {
            format!(
                "t5.feed_forward_proj `{}` is not supported (t5-base uses relu)",
                t.feed_forward_proj
            )
        });
        let g = &c.gpt;
        let embd = self.size("gpt.n_embd", g.n_embd, MAX_WIDTH);
        self.size("gpt.n_layer", g.n_layer, MAX_LAYERS);
        self.size("gpt.n_inner", g.n_inner, MAX_WIDTH);
        self.size("gpt.n_positions", g.n_positions, MAX_POSITIONS);
        if self.size("gpt.n_head", g.n_head, MAX_WIDTH) && embd {
            self.that(g.n_embd.is_multiple_of(g.n_head), || {
                format!(
                    "gpt: {} wide is not divisible by {} heads",
                    g.n_embd, g.n_head
                )
            });
        }
        self.eps("gpt.eps", g.eps);
        self.that(
            ["relu", "gelu", "gelu_new"].contains(&g.act.as_str()),
            || format!("gpt: activation `{}` is not supported", g.act),
        );
        for (name, v, max) in [
            ("hidden_size", c.hidden_size, MAX_WIDTH),
            ("act_dim", c.act_dim, MAX_COUNT),
            ("sequence_length", c.sequence_length, MAX_COUNT),
            ("chunk_size", c.chunk_size, MAX_COUNT),
            ("per_latent_motion_len", c.per_latent_motion_len, MAX_COUNT),
            ("codebook_size", c.codebook_size, MAX_CODES),
            ("img_feat_dim", c.img_feat_dim, MAX_WIDTH),
            ("patch_feat_dim", c.patch_feat_dim, MAX_WIDTH),
            ("lang_feat_dim", c.lang_feat_dim, MAX_WIDTH),
        ] {
            self.size(name, v, max);
        }
        self.that(c.act_dim >= 2, || {
            format!(
                "act_dim = {} (arm deltas and a gripper need at least 2)",
                c.act_dim
            )
        });
        self.that(
            (0.0..=1.0).contains(&c.mask_latent_motion_probability),
            || {
                format!(
                    "mask_latent_motion_probability = {} is outside [0, 1]",
                    c.mask_latent_motion_probability
                )
            },
        );
        if !self.0.is_empty() {
            return;
        }
        self.that(c.hidden_size == c.gpt.n_embd, || {
            format!(
                "hidden_size {} differs from gpt.n_embd {}",
                c.hidden_size, c.gpt.n_embd
            )
        });
        self.that(c.hidden_size >= 2, || {
            format!(
                "hidden_size = {} (the action head halves it)",
                c.hidden_size
            )
        });
        self.that(c.img_feat_dim == c.mae.vit.hidden && c.patch_feat_dim == c.mae.vit.hidden && c.lang_feat_dim == c.t5.d_model, || {
            format!(
                "the encoders do not fit this Moto-GPT: it expects image features of {} / {}, text features of {}, got MAE {} and T5 {}",
                c.img_feat_dim, c.patch_feat_dim, c.lang_feat_dim, c.mae.vit.hidden, c.t5.d_model
            )
        });
        // The shortest sequence (a one-token instruction) must fit the GPT's positions.
        let chunk = if c.act_pred { c.chunk_size } else { 0 };
        let shortest =
            1 + c.mae.num_patches() + 1 + c.sequence_length * (1 + c.per_latent_motion_len + chunk);
        self.that(shortest <= c.gpt.n_positions, || {
            format!(
                "the GPT sequence is at least {shortest} tokens, over gpt.n_positions {}",
                c.gpt.n_positions
            )
        });
    }
}

impl Converted {
    /// Checks every size and constant; `what` names the file in the error.
    pub fn validate(&self, what: &Path) -> Result<()> {
        let mut p = Problems(Vec::new());
        p.that(["f32", "f16"].contains(&self.dtype.as_str()), || {
            format!("dtype `{}` is not f32 or f16", self.dtype)
        });
        match &self.model {
            Model::LatentMotionTokenizer(c) => p.tokenizer(c),
            Model::MotoGpt(c) => {
                p.gpt(c);
                p.that(self.t5_prefix.is_some(), || {
                    "a Moto-GPT config needs t5_prefix".into()
                });
            }
        }
        if p.0.is_empty() {
            return Ok(());
        }
        Err(Error::file(
            what,
            format!("invalid model config:\n  {}", p.0.join("\n  ")),
        ))
    }
}
