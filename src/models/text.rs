//! Instruction text → T5 token ids through the model folder's `tokenizer.json` (T5 conventions:
//! `</s>` appended, pad id 0, right padding, attention mask).

use crate::error::{Error, Result};
use std::path::Path;

pub struct TextTokenizer {
    tok: tokenizers::Tokenizer,
}

/// A right-padded batch: ids and mask are (batch, len) row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct TextBatch {
    pub ids: Vec<u32>,
    pub mask: Vec<u32>,
    pub batch: usize,
    pub len: usize,
}

impl TextTokenizer {
    pub fn load(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(Error::file(path, "tokenizer.json is missing (it comes from the HF `t5-base` folder; `moto convert` copies it)"));
        }
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        Self::from_bytes(path, &bytes)
    }

    /// From the bytes of a `tokenizer.json` (`path` names it in errors).
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let tok = tokenizers::Tokenizer::from_bytes(bytes)
            .map_err(|e| Error::file(path, format!("cannot read tokenizer: {e}")))?;
        Ok(TextTokenizer { tok })
    }

    /// Ids of one instruction, `</s>` included.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        if text.trim().is_empty() {
            return Err(Error::input("the instruction is empty"));
        }
        let enc = self
            .tok
            .encode(text, true)
            .map_err(|e| Error::input(format!("cannot tokenize `{text}`: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }

    /// Several instructions, right-padded with id 0 to the longest (mask 0 on padding).
    pub fn encode_batch(&self, texts: &[&str]) -> Result<TextBatch> {
        let seqs: Vec<Vec<u32>> = texts
            .iter()
            .map(|t| self.encode(t))
            .collect::<Result<_>>()?;
        let len = seqs.iter().map(Vec::len).max().unwrap_or(0);
        let mut ids = vec![0u32; seqs.len() * len];
        let mut mask = vec![0u32; seqs.len() * len];
        for (b, s) in seqs.iter().enumerate() {
            ids[b * len..b * len + s.len()].copy_from_slice(s);
            mask[b * len..b * len + s.len()]
                .iter_mut()
                .for_each(|m| *m = 1);
        }
        Ok(TextBatch {
            ids,
            mask,
            batch: seqs.len(),
            len,
        })
    }
}
